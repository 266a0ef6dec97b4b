//! Flies a run's checkpoint deterministically on held-out episodes and prints each episode:
//! `cargo run --release -p roverfly-learner --example eval_checkpoint -- RUN_DIR [EPISODES]
//! [--best] [--seed S] [--set env.KEY=VALUE ...]`. `--best` takes `checkpoints/best/` instead of
//! the latest; `--seed` picks the held-out streams (default 7000001, disjoint from the training
//! run's own evaluation seed); `--set` changes the evaluation environment (e.g. pin
//! `env.randomization.payload_mass=[0.2, 0.2]`). The run's `eval.env` changes apply first.
//! (The full evaluator, with the paper's protocol, is `roverfly-eval`'s job.)

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use roverfly_actor::rollout::evaluate;
use roverfly_common::env::{EnvConfig, VecEnv};
use roverfly_common::policy::{ActingPolicy, PolicySnapshot};
use roverfly_learner::checkpoint;
use roverfly_learner::config::TrainConfig;

fn main() -> Result<()> {
    let mut dir = None;
    let mut n = 16usize;
    let mut best = false;
    let mut seed = 7_000_001u64;
    let mut sets = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--best" => best = true,
            "--seed" => seed = args.next().context("--seed N")?.parse().context("--seed")?,
            "--set" => {
                let s = args.next().context("--set env.KEY=VALUE")?;
                let s = s
                    .strip_prefix("env.")
                    .context("--set takes env.* keys")?
                    .to_owned();
                sets.push(s);
            }
            _ if dir.is_none() => dir = Some(PathBuf::from(a)),
            _ => n = a.parse().context("EPISODES")?,
        }
    }
    let Some(dir) = dir else {
        bail!(
            "usage: eval_checkpoint RUN_DIR [EPISODES] [--best] [--seed S] [--set env.KEY=VALUE]"
        );
    };
    let cfg = TrainConfig::from_file(&dir.join("config.toml"), &[])?;
    let (snapshot, steps) = if best {
        let p = checkpoint::dir(&dir).join("best");
        let s = PolicySnapshot::from_bytes(&std::fs::read(p.join("policy.safetensors"))?)?;
        let e = checkpoint::read_best(&dir).context("checkpoints/best/eval.json")?;
        (s, e.env_steps)
    } else {
        let ck = checkpoint::read_latest(&dir)?;
        (ck.snapshot, ck.state.env_steps)
    };
    let env = cfg.eval_env()?;
    let env =
        EnvConfig::from_table_with_overrides(roverfly_common::config::to_table(&env)?, &sets)?;
    let mut policy = ActingPolicy::from_snapshot(&snapshot)?;
    let mut envs = VecEnv::new(Arc::new(env), n, seed, 1)?;
    let s = evaluate(&mut policy, &mut envs)?;
    println!(
        "policy v{} ({steps} env steps), seed {seed}: {} episodes, mean payload RMSE {:.4} m, max {:.4} m, {} failed",
        snapshot.version, s.episodes, s.mean_rmse, s.max_rmse, s.failures
    );
    for (i, e) in s.per_episode.iter().enumerate() {
        println!(
            "  episode {i}: m_P {:.3} kg, l {:.3} m: {} steps, RMSE {:.4} m (x {:.4}, y {:.4}, z {:.4}), {:?}",
            e.payload_mass,
            e.cable_length,
            e.length,
            e.payload_rmse,
            e.payload_rmse_axes[0],
            e.payload_rmse_axes[1],
            e.payload_rmse_axes[2],
            e.end
        );
    }
    Ok(())
}
