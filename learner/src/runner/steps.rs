//! The steps after an update that keep a run: the periodic deterministic evaluation (with the
//! best policy it found) and the periodic checkpoint.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Result;
use roverfly_actor::rollout::evaluate;
use roverfly_common::env::{EnvConfig, VecEnv};
use roverfly_common::policy::{ActingPolicy, PolicySnapshot};

use crate::checkpoint::{self, BestEval, Checkpoint, RngState, TrainState};
use crate::config::{CheckpointConfig, EvalConfig};
use crate::metrics::Metrics;
use crate::ppo::Ppo;

/// One periodic evaluation's figures.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EvalFigures {
    pub mean_rmse: f64,
    pub failures: usize,
    pub episodes: usize,
}

/// Every `eval.every_updates` updates: `eval.episodes` deterministic episodes of the
/// evaluation environment, their figures in the metrics, and the policy kept as the run's best
/// when it beats the best so far.
pub(crate) struct PeriodicEval {
    cfg: EvalConfig,
    env: Arc<EnvConfig>,
    run_dir: PathBuf,
    best: Option<BestEval>,
}

impl PeriodicEval {
    pub(crate) fn new(cfg: EvalConfig, env: Arc<EnvConfig>, run_dir: &Path) -> Self {
        Self {
            best: checkpoint::read_best(run_dir),
            cfg,
            env,
            run_dir: run_dir.to_path_buf(),
        }
    }

    fn due(&self, update: u64) -> bool {
        self.cfg.every_updates > 0
            && self.cfg.episodes > 0
            && update.is_multiple_of(self.cfg.every_updates)
    }

    /// Evaluates `snap` (the policy after update `update`) when due; `wall_seconds` is the
    /// run's wall clock once it is done.
    pub(crate) fn after_update(
        &mut self,
        snap: impl FnOnce() -> Result<PolicySnapshot>,
        update: u64,
        env_steps: u64,
        wall_seconds: impl FnOnce() -> f64,
        metrics: &mut Metrics,
    ) -> Result<Option<EvalFigures>> {
        if !self.due(update) {
            return Ok(None);
        }
        let ev = &self.cfg;
        let snap = snap()?;
        let mut pol = ActingPolicy::from_snapshot(&snap)?;
        let mut envs = VecEnv::new(Arc::clone(&self.env), ev.episodes, ev.seed, 1)?;
        let e = evaluate(&mut pol, &mut envs)?;
        metrics.scalar("eval/payload_rmse", e.mean_rmse, env_steps)?;
        metrics.scalar("eval/payload_rmse_max", e.max_rmse, env_steps)?;
        metrics.scalar("eval/episodic_return", e.mean_return, env_steps)?;
        metrics.scalar(
            "eval/failure_fraction",
            e.failures as f64 / e.episodes.max(1) as f64,
            env_steps,
        )?;
        metrics.scalar("eval/wall_seconds", wall_seconds(), env_steps)?;
        metrics.flush()?;
        let this = BestEval {
            version: update,
            env_steps,
            episodes: e.episodes,
            failures: e.failures,
            mean_rmse: e.mean_rmse,
            max_rmse: e.max_rmse,
            seed: ev.seed,
        };
        if self.best.as_ref().is_none_or(|b| this.beats(b)) {
            checkpoint::write_best(&self.run_dir, &snap, &this)?;
            self.best = Some(this);
        }
        Ok(Some(EvalFigures {
            mean_rmse: e.mean_rmse,
            failures: e.failures,
            episodes: e.episodes,
        }))
    }
}

/// Every `checkpoint.every_updates` updates, and once at the end: the weights, the optimiser,
/// the training state and the configuration, `checkpoint.keep` of them kept.
pub(crate) struct Checkpointer {
    cfg: CheckpointConfig,
    run_dir: PathBuf,
    config_toml: String,
    last_update: u64,
}

impl Checkpointer {
    pub(crate) fn new(
        cfg: CheckpointConfig,
        run_dir: &Path,
        config_toml: String,
        update: u64,
    ) -> Self {
        Self {
            cfg,
            run_dir: run_dir.to_path_buf(),
            config_toml,
            last_update: update,
        }
    }

    /// Writes a checkpoint of `ppo` and `state` when one is due.
    pub(crate) fn after_update(&mut self, ppo: &Ppo, state: &mut TrainState) -> Result<()> {
        if state.update - self.last_update >= self.cfg.every_updates {
            self.write(ppo, state)?;
        }
        Ok(())
    }

    /// Writes a checkpoint of `ppo` and `state` (with the shuffle generator's state).
    pub(crate) fn write(&mut self, ppo: &Ppo, state: &mut TrainState) -> Result<()> {
        state.shuffle_rng = RngState::of(ppo.rng());
        let ck = Checkpoint {
            snapshot: ppo.snapshot()?,
            adam: ppo.opt.clone(),
            state: state.clone(),
            config_toml: self.config_toml.clone(),
        };
        checkpoint::write(&self.run_dir, &ck, self.cfg.keep)?;
        self.last_update = state.update;
        Ok(())
    }
}
