//! Flies a run's latest checkpoint deterministically on held-out episodes and prints each
//! episode: `cargo run --release -p roverfly-learner --example eval_checkpoint -- RUN_DIR [N]`.
//! (The full evaluator, with the paper's protocol, is `roverfly-eval`'s job.)

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use roverfly_actor::rollout::evaluate;
use roverfly_common::env::VecEnv;
use roverfly_common::policy::ActingPolicy;
use roverfly_learner::checkpoint;
use roverfly_learner::config::TrainConfig;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .context("usage: eval_checkpoint RUN_DIR [EPISODES]")?,
    );
    let n: usize = args
        .next()
        .map_or(Ok(16), |s| s.parse())
        .context("EPISODES")?;
    let cfg = TrainConfig::from_file(&dir.join("config.toml"), &[])?;
    let ck = checkpoint::read_latest(&dir)?;
    let mut policy = ActingPolicy::from_snapshot(&ck.snapshot)?;
    let mut envs = VecEnv::new(Arc::new(cfg.env.clone()), n, cfg.eval.seed, 1)?;
    let s = evaluate(&mut policy, &mut envs)?;
    println!(
        "policy v{} ({} env steps): {} episodes, mean payload RMSE {:.3} m, max {:.3} m, {} failed",
        ck.snapshot.version, ck.state.env_steps, s.episodes, s.mean_rmse, s.max_rmse, s.failures
    );
    for (i, e) in s.per_episode.iter().enumerate() {
        println!(
            "  episode {i}: m_P {:.3} kg, l {:.3} m: {} steps, RMSE {:.3} m, {:?}",
            e.payload_mass, e.cable_length, e.length, e.payload_rmse, e.end
        );
    }
    Ok(())
}
