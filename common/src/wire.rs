//! Messages between actors and the learner. The in-process transport moves them as values;
//! the Zenoh transport will encode them (bincode, versioned header) on the same types.

use crate::env::EpisodeStats;

/// `steps` consecutive policy steps of `num_envs` environments, collected by one actor with
/// one policy version. Arrays are time-major: entry `[t, e]` of a per-step array is at
/// `t * num_envs + e`; observations and actions carry a trailing feature axis.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrajectoryChunk {
    /// Actor id.
    pub actor: u32,
    /// Actor incarnation (changes when an actor restarts).
    pub incarnation: u64,
    /// Policy version the actions were drawn from.
    pub policy_version: u64,
    /// Environments.
    pub num_envs: usize,
    /// Steps.
    pub steps: usize,
    /// Observation entries.
    pub obs_dim: usize,
    /// Action entries.
    pub action_dim: usize,
    /// Raw observations the actions were chosen on, `[steps, num_envs, obs_dim]`.
    pub obs: Vec<f32>,
    /// Actions as sampled (before the env's clip), `[steps, num_envs, action_dim]`.
    pub actions: Vec<f32>,
    /// Behaviour log-probabilities of those actions, `[steps, num_envs]`.
    pub log_probs: Vec<f32>,
    /// Behaviour value estimates, `[steps, num_envs]`.
    pub values: Vec<f32>,
    /// Rewards, `[steps, num_envs]`.
    pub rewards: Vec<f32>,
    /// The step ended the episode in failure (no bootstrap), `[steps, num_envs]`.
    pub terminated: Vec<bool>,
    /// The step hit the time limit, `[steps, num_envs]`.
    pub truncated: Vec<bool>,
    /// For truncated steps, the behaviour value of the final observation (else 0),
    /// `[steps, num_envs]`.
    pub truncation_values: Vec<f32>,
    /// The behaviour value of the observation after the last step, `[num_envs]`.
    pub last_values: Vec<f32>,
    /// Episodes that ended inside the chunk.
    pub episodes: Vec<EpisodeStats>,
}

impl TrajectoryChunk {
    /// Env steps in the chunk.
    pub fn len(&self) -> usize {
        self.steps * self.num_envs
    }

    /// Whether the chunk holds no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks that every array has the length its sizes promise and every float is finite.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.len();
        let checks = [
            ("obs", self.obs.len(), n * self.obs_dim),
            ("actions", self.actions.len(), n * self.action_dim),
            ("log_probs", self.log_probs.len(), n),
            ("values", self.values.len(), n),
            ("rewards", self.rewards.len(), n),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("truncation_values", self.truncation_values.len(), n),
            ("last_values", self.last_values.len(), self.num_envs),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(format!("`{name}` has {got} entries, expected {want}"));
            }
        }
        for (name, v) in [
            ("obs", &self.obs),
            ("actions", &self.actions),
            ("log_probs", &self.log_probs),
            ("values", &self.values),
            ("rewards", &self.rewards),
            ("truncation_values", &self.truncation_values),
            ("last_values", &self.last_values),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("`{name}` entry {i} is not finite"));
            }
        }
        Ok(())
    }
}
