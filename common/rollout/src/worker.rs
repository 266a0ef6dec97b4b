//! The training rollout: a batch of environments stepped by one batched, stochastic policy,
//! cut into trajectory chunks for the learner.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_env::VecEnv;
use roverfly_policy::{ActingPolicy, ExplorationNoise, PolicySnapshot};
use roverfly_wire::transport::{ChunkSink, TransportClosed, WeightSource};
use roverfly_wire::TrajectoryChunk;

/// A rollout that could not continue.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The environment refused a step (a policy bug: NaN actions, wrong shapes).
    #[error("environment: {0}")]
    Env(#[from] roverfly_env::EnvError),
    /// The network failed.
    #[error("policy forward pass: {0}")]
    Policy(String),
    /// A snapshot does not fit the environment.
    #[error("snapshot {version} does not fit this environment: {message}")]
    Mismatch {
        /// Its version.
        version: u64,
        /// What differs.
        message: String,
    },
    /// The transport closed.
    #[error(transparent)]
    Closed(#[from] TransportClosed),
}

/// One actor's environments and policy.
#[derive(Debug)]
pub struct RolloutWorker {
    id: u32,
    incarnation: u64,
    envs: VecEnv,
    policy: Option<ActingPolicy>,
    rng: ChaCha8Rng,
    /// Each environment's exploration draw, continued across chunks and policy versions and
    /// restarted with each episode (the policy's `exploration_correlation`).
    noise: ExplorationNoise,
}

impl RolloutWorker {
    /// A worker over `envs`; `seed` drives action sampling.
    pub fn new(id: u32, incarnation: u64, envs: VecEnv, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(u64::from(id));
        Self {
            id,
            incarnation,
            envs,
            policy: None,
            rng,
            noise: ExplorationNoise::default(),
        }
    }

    /// The environments.
    pub fn envs(&self) -> &VecEnv {
        &self.envs
    }

    /// Version of the policy in use.
    pub fn policy_version(&self) -> Option<u64> {
        self.policy.as_ref().map(ActingPolicy::version)
    }

    /// Switches to `snapshot` after checking it reads this environment's observations.
    pub fn set_policy(&mut self, snapshot: &PolicySnapshot) -> Result<(), RolloutError> {
        let env = &self.envs.envs()[0];
        if snapshot.layout != *env.layout() {
            return Err(RolloutError::Mismatch {
                version: snapshot.version,
                message: format!(
                    "observation layout {} vs the environment's {}",
                    snapshot.layout,
                    env.layout()
                ),
            });
        }
        let p = ActingPolicy::from_snapshot(snapshot).map_err(|e| RolloutError::Mismatch {
            version: snapshot.version,
            message: e.to_string(),
        })?;
        self.envs.set_policy_version(p.version());
        self.policy = Some(p);
        Ok(())
    }

    /// Collects `steps` steps of every environment with the current policy.
    pub fn collect(&mut self, steps: usize) -> Result<TrajectoryChunk, RolloutError> {
        let policy = self
            .policy
            .as_mut()
            .ok_or_else(|| RolloutError::Policy("no policy yet".to_owned()))?;
        let n = self.envs.len();
        let d = self.envs.obs_dim();
        let a = self.envs.action_dim();
        let mut c = TrajectoryChunk {
            actor: self.id,
            incarnation: self.incarnation,
            policy_version: policy.version(),
            num_envs: n,
            steps,
            obs_dim: d,
            action_dim: a,
            obs: Vec::with_capacity(steps * n * d),
            actions: Vec::with_capacity(steps * n * a),
            log_probs: Vec::with_capacity(steps * n),
            values: Vec::with_capacity(steps * n),
            rewards: Vec::with_capacity(steps * n),
            terminated: Vec::with_capacity(steps * n),
            truncated: Vec::with_capacity(steps * n),
            truncation_values: Vec::with_capacity(steps * n),
            last_values: Vec::new(),
            episodes: Vec::new(),
        };
        for _ in 0..steps {
            let out = policy
                .act_exploring(self.envs.observations(), n, &mut self.noise, &mut self.rng)
                .map_err(pe)?;
            c.obs.extend_from_slice(self.envs.observations());
            if policy.observes_mean_action() {
                self.envs.step_observing(&out.actions, &out.means)?;
            } else {
                self.envs.step(&out.actions)?;
            }
            for i in 0..n {
                if self.envs.terminated()[i] || self.envs.truncated()[i] {
                    self.noise.restart(i);
                }
            }
            c.actions.extend_from_slice(&out.actions);
            c.log_probs.extend_from_slice(&out.log_probs);
            c.values.extend_from_slice(&out.values);
            c.rewards.extend_from_slice(self.envs.rewards());
            c.terminated.extend_from_slice(self.envs.terminated());
            c.truncated.extend_from_slice(self.envs.truncated());
            let mut tv = vec![0.0f32; n];
            let trunc: Vec<usize> = (0..n).filter(|&i| self.envs.truncated()[i]).collect();
            if !trunc.is_empty() {
                let fin = self.envs.final_observations();
                let rows: Vec<f32> = trunc
                    .iter()
                    .flat_map(|&i| fin[i * d..(i + 1) * d].iter().copied())
                    .collect();
                let v = policy.values(&rows, trunc.len()).map_err(pe)?;
                for (k, &i) in trunc.iter().enumerate() {
                    tv[i] = v[k];
                }
            }
            c.truncation_values.extend_from_slice(&tv);
            c.episodes
                .extend(self.envs.finished().iter().map(|f| f.stats.clone()));
        }
        c.last_values = policy.values(self.envs.observations(), n).map_err(pe)?;
        Ok(c)
    }

    /// The worker loop: waits for weights, then collects and sends chunks until `stop`.
    ///
    /// Flow control: after `per_version` chunks acted with one policy version it waits for
    /// another version (`per_version = 1` is the synchronous, on-policy schedule; a learner
    /// drops chunks more than `max_policy_lag` versions old, so more than `max_policy_lag + 1`
    /// chunks per version would be wasted work and a flood on the wire). `sync_wait` bounds
    /// that wait: when no new version arrives in time (the learner is waiting for data another
    /// actor will not deliver, or a weights message was lost), it collects one more chunk with
    /// the policy it holds. A "new" policy is any version other than the held one, so a
    /// learner restarted from an older checkpoint is followed.
    pub fn run(
        &mut self,
        steps: usize,
        per_version: usize,
        sync_wait: Option<Duration>,
        sink: &mut dyn ChunkSink,
        weights: &mut dyn WeightSource,
        stop: &Arc<AtomicBool>,
    ) -> Result<(), RolloutError> {
        let tick = Duration::from_millis(50);
        let mut waiting_since = std::time::Instant::now();
        let mut sent = 0usize;
        while !stop.load(Ordering::Relaxed) {
            let current = self.policy_version();
            let must_wait = current.is_none() || sent >= per_version.max(1);
            let newer = if must_wait {
                weights.wait_newer(current, tick)
            } else {
                weights.latest().filter(|s| Some(s.version) != current)
            };
            if let Some(s) = newer {
                self.set_policy(&s)?;
                sent = 0;
            } else if current.is_none()
                || (must_wait && sync_wait.is_none_or(|w| waiting_since.elapsed() < w))
            {
                continue;
            }
            let chunk = self.collect(steps)?;
            sink.send(chunk)?;
            sent += 1;
            waiting_since = std::time::Instant::now();
        }
        Ok(())
    }
}

/// A failed forward pass as a rollout error.
fn pe(e: impl std::fmt::Display) -> RolloutError {
    RolloutError::Policy(e.to_string())
}
