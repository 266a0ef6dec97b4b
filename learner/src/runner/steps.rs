//! The steps after an update that keep a run: the periodic deterministic evaluation (with the
//! best policy it found) and the periodic checkpoint.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Result;
use roverfly_common::env::{EnvConfig, EpisodeEnd, EpisodeOverrides, EpisodeStats};
use roverfly_common::policy::PolicySnapshot;
use roverfly_common::rollout::{run_episodes, EpisodeSpec, Schedule, SnapshotPolicy};

use crate::checkpoint::{self, BestEval, Checkpoint, RngState, TrainState};
use crate::config::{CheckpointConfig, EvalConfig};
use crate::metrics::Metrics;
use crate::ppo::Ppo;

/// One periodic evaluation's figures.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EvalFigures {
    /// Mean payload RMSE, m.
    pub mean_rmse: f64,
    /// Largest episode payload RMSE, m.
    pub max_rmse: f64,
    /// Mean return.
    pub mean_return: f64,
    /// Episodes that ended early.
    pub failures: usize,
    /// Episodes flown.
    pub episodes: usize,
}

impl EvalFigures {
    /// The figures of `stats`' episodes (mean and largest payload RMSE, mean return, early
    /// ends).
    fn of(stats: &[EpisodeStats]) -> Self {
        let k = stats.len().max(1) as f64;
        Self {
            mean_rmse: stats.iter().map(|e| e.payload_rmse).sum::<f64>() / k,
            max_rmse: stats.iter().map(|e| e.payload_rmse).fold(0.0, f64::max),
            mean_return: stats.iter().map(|e| e.episode_return).sum::<f64>() / k,
            failures: stats
                .iter()
                .filter(|e| e.end != EpisodeEnd::Truncated)
                .count(),
            episodes: stats.len(),
        }
    }
}

/// Every `eval.every_updates` updates: `eval.episodes` deterministic episodes of the
/// evaluation environment (streams `0..episodes` of `eval.seed`, flown by the evaluator's
/// episode runner), their figures in the metrics, and the policy kept as the run's best when it
/// beats the best so far.
pub(crate) struct PeriodicEval {
    cfg: EvalConfig,
    specs: Vec<EpisodeSpec>,
    run_dir: PathBuf,
    best: Option<BestEval>,
}

impl PeriodicEval {
    pub(crate) fn new(cfg: EvalConfig, env: Arc<EnvConfig>, run_dir: &Path) -> Self {
        let specs = (0..cfg.episodes as u64)
            .map(|stream| EpisodeSpec {
                env: Arc::clone(&env),
                seed: cfg.seed,
                stream,
                overrides: EpisodeOverrides::default(),
                trace: false,
                group: 0,
            })
            .collect();
        Self {
            best: checkpoint::read_best(run_dir),
            cfg,
            specs,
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
        let snap = snap()?;
        // One batch of every episode on this thread (local mode's actors have the other
        // threads), each forward pass the whole batch.
        let schedule = Schedule {
            threads: 1,
            batch: self.specs.len(),
            fixed_shape: true,
        };
        let factory = SnapshotPolicy::factory(snap.clone())?;
        let never = AtomicBool::new(false);
        let results = run_episodes(&factory, &self.specs, schedule, &|_| {}, &never)?;
        let stats: Vec<_> = results.into_iter().map(|r| r.stats).collect();
        let e = EvalFigures::of(&stats);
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
            seed: self.cfg.seed,
        };
        if self.best.as_ref().is_none_or(|b| this.beats(b)) {
            checkpoint::write_best(&self.run_dir, &snap, &this)?;
            self.best = Some(this);
        }
        Ok(Some(e))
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
