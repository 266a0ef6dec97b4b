//! Flies one protocol episode of a policy and prints its inner state, one line per policy
//! step: the payload error, roll and pitch, the body rates, the raw action, the rate loop's
//! integral term and the rotor thrusts. A diagnostic for what the summary figures hide (the
//! hover offsets and the chatter of docs/results/study/screening/hover-bias and smooth/).
//!
//! ```sh
//! cargo run --release -p roverfly-eval --example hover_trace -- RUN GROUP STREAM [OPTION...]
//! ```
//!
//! GROUP and STREAM name the episode as `episodes.csv` does (e.g. `hover/payload 1100049`).
//! Options: `seed=N` and `episodes=N` (the protocol's, default 9500003 and 64, so that the
//! stream exists), `seconds=S` (hover length, default 10), `every=N` (print every N-th step,
//! default 1), and any `env.KEY=VALUE` change to the evaluation environment.

use std::sync::Arc;

use anyhow::{Context, Result};
use roverfly_common::env::Env;
use roverfly_eval::{policy, protocol};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run, group, stream, rest @ ..] = args.as_slice() else {
        anyhow::bail!("usage: hover_trace RUN GROUP STREAM [seed=N] [episodes=N] [seconds=S] [every=N] [env.KEY=VALUE...]");
    };
    let stream: u64 = stream.parse().context("STREAM")?;
    let mut p = protocol::ProtocolConfig {
        seed: 9_500_003,
        episodes: 64,
        ..protocol::ProtocolConfig::default()
    };
    let mut every = 1usize;
    let mut sets = Vec::new();
    for r in rest {
        let (k, v) = r
            .split_once('=')
            .with_context(|| format!("{r}: not KEY=VALUE"))?;
        match k {
            "seed" => p.seed = v.parse().context("seed")?,
            "episodes" => p.episodes = v.parse().context("episodes")?,
            "seconds" => p.hover_seconds = v.parse().context("seconds")?,
            "every" => every = v.parse::<usize>().context("every")?.max(1),
            _ => sets.push(
                r.strip_prefix("env.")
                    .with_context(|| {
                        format!("{r}: options are seed, episodes, seconds, every and env.*")
                    })?
                    .to_owned(),
            ),
        }
    }
    let mut loaded = policy::from_path(std::path::Path::new(run), false)?;
    if !sets.is_empty() {
        let t = roverfly_common::config::to_table(&loaded.env)?;
        loaded.env = roverfly_common::env::EnvConfig::from_table_with_overrides(t, &sets)?;
    }
    let spec = protocol::episode(&loaded.env, &p, group, stream)?;
    let mut pol = (loaded.factory)()?;
    let mut env = Env::new(Arc::clone(&spec.env), spec.seed, spec.stream)?;
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset_with(&spec.overrides, &mut obs)?;
    let ep = env.episode().params.clone();
    println!(
        "# com_offset_body {:?}  quad mass {:.3}  m_P {:.3} l {:.3}",
        ep.quad.com_offset_body,
        env.sim().quad_mass(),
        env.episode().payload_mass,
        env.episode().cable_length
    );
    println!("t ex ey ez roll pitch wx wy wz a0 a1 a2 a3 ix iy iz T0 T1 T2 T3");
    let mut act = Vec::new();
    for k in 0.. {
        pol.act(&obs, 1, &mut act)?;
        let s = *env.sim().state();
        let e = env.payload_error();
        let (roll, pitch, _) = nalgebra::UnitQuaternion::new_normalize(s.attitude).euler_angles();
        let i = *env.sim().rate_pid().integral_term();
        let t = env.sim().rotor_thrusts();
        if k % every == 0 {
            println!(
                "{:.2} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.3} {:.3} {:.3} {:.3} {:.4} {:.4} {:.4} {:.3} {:.3} {:.3} {:.3}",
                env.sim().time(), e.x, e.y, e.z, roll, pitch, s.omega_body.x, s.omega_body.y,
                s.omega_body.z, act[0], act[1], act[2], act[3], i.x, i.y, i.z, t[0], t[1], t[2], t[3]
            );
        }
        let mut o = std::mem::take(&mut obs);
        let step = env.step(&act, &mut o)?;
        obs = o;
        if let Some(f) = step.finished {
            println!("# end {:?}", f.end);
            break;
        }
    }
    Ok(())
}
