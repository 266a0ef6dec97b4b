//! N environments stepped as one batch, with auto-reset.

use std::sync::Arc;

use super::{Env, EnvConfig, EpisodeStats};
use crate::error::{ConfigError, EnvError};

/// A finished episode and the environment it ran in.
#[derive(Debug, Clone, PartialEq)]
pub struct FinishedEpisode {
    /// Index of the environment in the batch.
    pub env: usize,
    /// Its summary.
    pub stats: EpisodeStats,
}

/// A batch of environments stepped together.
///
/// After [`VecEnv::step`], `observations()` holds each environment's next observation in one
/// contiguous row-major `[n, obs_dim]` buffer. An environment whose episode ended is reset at
/// once: its row is the new episode's first observation, and the last observation of the
/// ended episode (which a learner bootstraps from on truncation) is in `final_observations()`.
///
/// Environment `i` draws from stream `i` of the seed, so its episodes are the same whatever the
/// batch size and however many threads step the batch.
#[derive(Debug)]
pub struct VecEnv {
    envs: Vec<Env>,
    obs_dim: usize,
    action_dim: usize,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    finished: Vec<FinishedEpisode>,
    threads: usize,
}

/// Per-environment output slots of one chunk of the batch.
struct Slots<'a> {
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    rewards: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
}

impl VecEnv {
    /// `n` environments on `cfg` with streams `0..n` of `seed`, each reset to its first
    /// episode. `threads` (≥ 1) splits the batch into that many contiguous chunks per step.
    pub fn new(
        cfg: Arc<EnvConfig>,
        n: usize,
        seed: u64,
        threads: usize,
    ) -> Result<Self, ConfigError> {
        Self::with_streams(cfg, seed, 0..n as u64, threads)
    }

    /// Environments on the given streams of `seed` (an actor process that runs environments
    /// `k..k + n` of a larger population).
    pub fn with_streams(
        cfg: Arc<EnvConfig>,
        seed: u64,
        streams: std::ops::Range<u64>,
        threads: usize,
    ) -> Result<Self, ConfigError> {
        // The backplay file, read once for the whole batch.
        let backplay = crate::Backplay::for_env(&cfg)?.map(Arc::new);
        let envs = streams
            .map(|s| Env::with_backplay(Arc::clone(&cfg), seed, s, backplay.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        if envs.is_empty() {
            return Err(ConfigError::invalid("num_envs", 0, ">= 1"));
        }
        let obs_dim = envs[0].obs_dim();
        let action_dim = envs[0].action_dim();
        let n = envs.len();
        let mut v = Self {
            envs,
            obs_dim,
            action_dim,
            obs: vec![0.0; n * obs_dim],
            final_obs: vec![0.0; n * obs_dim],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            finished: Vec::new(),
            threads: threads.max(1),
        };
        for (env, row) in v.envs.iter_mut().zip(v.obs.chunks_exact_mut(obs_dim)) {
            env.reset(row).map_err(|e| {
                ConfigError::invalid("randomization", e, "ranges the simulator accepts")
            })?;
        }
        Ok(v)
    }

    /// Environments in the batch.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the batch is empty (never, by construction).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Observation entries per environment.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action entries per environment.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The environments (read-only).
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Current observations, `[n, obs_dim]` row-major.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }

    /// Last observations of the episodes that ended in the last step (rows of the others are
    /// stale).
    pub fn final_observations(&self) -> &[f32] {
        &self.final_obs
    }

    /// Rewards of the last step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Which environments failed in the last step.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Which environments hit the time limit in the last step.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Episodes that ended in the last step, in environment order.
    pub fn finished(&self) -> &[FinishedEpisode] {
        &self.finished
    }

    /// Tells every environment the version of the policy that flies it
    /// ([`Env::set_policy_version`], for [`crate::TrainingConfig::backplay_after_updates`]).
    pub fn set_policy_version(&mut self, version: u64) {
        for e in &mut self.envs {
            e.set_policy_version(version);
        }
    }

    /// Steps every environment with its row of `actions` (`[n, action_dim]`), resetting those
    /// whose episode ends. A batch of the wrong length or with a NaN or infinite entry is
    /// refused before any environment moves.
    pub fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.step_batch(actions, None)
    }

    /// Steps as [`VecEnv::step`] does, with each environment's observation recording its row
    /// of `observed` as the action taken ([`Env::step_observing`]): a training rollout's
    /// policy means, so that the observations do not reveal the exploration noise.
    pub fn step_observing(&mut self, actions: &[f32], observed: &[f32]) -> Result<(), EnvError> {
        self.step_batch(actions, Some(observed))
    }

    fn step_batch(&mut self, actions: &[f32], observed: Option<&[f32]>) -> Result<(), EnvError> {
        let n = self.envs.len();
        // Refuse a bad batch before any environment moves, so an error leaves the batch as it was.
        for (what, batch) in [
            ("action batch", Some(actions)),
            ("observed action batch", observed),
        ] {
            let Some(batch) = batch else { continue };
            if batch.len() != n * self.action_dim {
                return Err(EnvError::BufferLength {
                    what,
                    expected: n * self.action_dim,
                    got: batch.len(),
                });
            }
            if let Some(k) = batch.iter().position(|x| !x.is_finite()) {
                return Err(EnvError::NonFiniteAction {
                    env: k / self.action_dim,
                    index: k % self.action_dim,
                    value: batch[k],
                });
            }
        }
        self.finished.clear();
        let threads = self.threads.min(n);
        let per = n.div_ceil(threads);
        let (d, a) = (self.obs_dim, self.action_dim);
        // Chunk k's rows of `observed`, or None for every chunk.
        let seen =
            (0..).map(|k| observed.map(|o| &o[k * per * a..((k + 1) * per * a).min(o.len())]));
        let chunks = self
            .envs
            .chunks_mut(per)
            .zip(actions.chunks(per * a))
            .zip(seen)
            .zip(self.obs.chunks_mut(per * d))
            .zip(self.final_obs.chunks_mut(per * d))
            .zip(self.rewards.chunks_mut(per))
            .zip(self.terminated.chunks_mut(per))
            .zip(self.truncated.chunks_mut(per))
            .enumerate()
            .map(
                |(
                    k,
                    (((((((envs, acts), seen), obs), final_obs), rewards), terminated), truncated),
                )| {
                    (
                        k * per,
                        envs,
                        (acts, seen),
                        Slots {
                            obs,
                            final_obs,
                            rewards,
                            terminated,
                            truncated,
                        },
                    )
                },
            );
        let results: Vec<Result<Vec<FinishedEpisode>, EnvError>> = if threads == 1 {
            chunks
                .map(|(base, envs, acts, slots)| step_chunk(base, envs, acts, slots, d, a))
                .collect()
        } else {
            std::thread::scope(|scope| {
                let handles: Vec<_> = chunks
                    .map(|(base, envs, acts, slots)| {
                        scope.spawn(move || step_chunk(base, envs, acts, slots, d, a))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| match h.join() {
                        Ok(r) => r,
                        Err(panic) => std::panic::resume_unwind(panic),
                    })
                    .collect()
            })
        };
        for r in results {
            self.finished.extend(r?);
        }
        Ok(())
    }
}

fn step_chunk(
    base: usize,
    envs: &mut [Env],
    (actions, observed): (&[f32], Option<&[f32]>),
    s: Slots<'_>,
    d: usize,
    a: usize,
) -> Result<Vec<FinishedEpisode>, EnvError> {
    let mut finished = Vec::new();
    for (i, env) in envs.iter_mut().enumerate() {
        let obs = &mut s.obs[i * d..(i + 1) * d];
        let seen = observed.map(|o| &o[i * a..(i + 1) * a]);
        let out = env.step_indexed(base + i, &actions[i * a..(i + 1) * a], seen, obs)?;
        s.rewards[i] = out.reward as f32;
        s.terminated[i] = out.terminated.is_some();
        s.truncated[i] = out.truncated;
        if let Some(stats) = out.finished {
            s.final_obs[i * d..(i + 1) * d].copy_from_slice(obs);
            env.reset(obs)?;
            finished.push(FinishedEpisode {
                env: base + i,
                stats,
            });
        }
    }
    Ok(finished)
}
