//! Batch assembly: chunks from whichever actors deliver, each admitted or refused by the
//! admission policy, until the batch holds `batch_steps` env steps.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use roverfly_common::env::ObsLayout;
use roverfly_common::transport::TransportClosed;
use roverfly_common::wire::TrajectoryChunk;
use tracing::{info, warn};

use super::link::Link;
use crate::metrics::Metrics;

/// How long the learner refuses everything it receives before it says so.
const REFUSING_WARN_AFTER: Duration = Duration::from_secs(5);

/// How long the learner waits without a chunk before it says it is waiting.
const IDLE_NOTE_AFTER: Duration = Duration::from_secs(10);

/// Which chunks the learner trains on: the run's shapes, acted on by this learner's policy
/// versions (none from the future: a previous incarnation's), at most `max_policy_lag`
/// versions old.
#[derive(Debug, Clone)]
pub(crate) struct Admission {
    pub obs_dim: usize,
    pub action_dim: usize,
    pub max_policy_lag: u64,
}

/// Why a chunk was refused: the reason counted by the transport, and a line to log (if any).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Refusal {
    pub reason: &'static str,
    pub message: Option<String>,
}

impl Admission {
    /// The policy lag of `c` under the learner's `version`, or why it is refused.
    pub(crate) fn admit(&self, c: &TrajectoryChunk, version: u64) -> Result<u64, Refusal> {
        if let Err(e) = c.validate() {
            return Err(Refusal {
                reason: "invalid",
                message: Some(format!(
                    "dropped a malformed chunk from actor {}: {e}",
                    c.actor
                )),
            });
        }
        if c.obs_dim != self.obs_dim || c.action_dim != self.action_dim {
            return Err(Refusal {
                reason: "shape",
                message: Some(format!(
                    "dropped a chunk of actor {} with obs {} / action {} entries; this run has \
                     {} / {}",
                    c.actor, c.obs_dim, c.action_dim, self.obs_dim, self.action_dim
                )),
            });
        }
        if c.policy_version > version {
            // Acted with a previous learner incarnation's newer weights.
            return Err(Refusal {
                reason: "future",
                message: None,
            });
        }
        let lag = version - c.policy_version;
        if lag > self.max_policy_lag {
            return Err(Refusal {
                reason: "stale",
                message: None,
            });
        }
        Ok(lag)
    }
}

impl Admission {
    /// The policy of a run with observation `layout`.
    pub(crate) fn for_layout(layout: &ObsLayout, max_policy_lag: u64) -> Self {
        Self {
            obs_dim: layout.dim,
            action_dim: layout.action_dim,
            max_policy_lag,
        }
    }
}

/// A batch ready for an update.
#[derive(Debug)]
pub(crate) struct Batch {
    pub chunks: Vec<TrajectoryChunk>,
    /// The policy lag of each chunk.
    pub lags: Vec<u64>,
    /// Seconds spent assembling it.
    pub wait_seconds: f64,
}

impl Batch {
    /// Env steps in the batch.
    pub(crate) fn env_steps(&self) -> u64 {
        self.chunks.iter().map(|c| c.len() as u64).sum()
    }
}

/// Assembles batches and watches the stream's health: refusals, and silence.
#[derive(Debug)]
pub(crate) struct BatchAssembler {
    admission: Admission,
    target_steps: usize,
    /// Chunks this session refused (the in-process transport counts none itself).
    pub dropped: u64,
    last_accepted: Instant,
    refused_at_accept: u64,
    last_refusal_warning: Instant,
}

impl BatchAssembler {
    pub(crate) fn new(admission: Admission, target_steps: usize) -> Self {
        Self {
            admission,
            target_steps,
            dropped: 0,
            last_accepted: Instant::now(),
            refused_at_accept: 0,
            last_refusal_warning: Instant::now() - REFUSING_WARN_AFTER,
        }
    }

    /// Refusals so far: the transport's (which include the learner's own when it counts
    /// them) or, for the in-process transport, the learner's.
    pub(crate) fn refused_total(&self, link: &mut Link) -> u64 {
        link.source().rejected_total().max(self.dropped)
    }

    /// The next batch from `link` for a learner at policy `version`, or `None` when `stop` was
    /// set first. While every chunk is refused for [`REFUSING_WARN_AFTER`] it says so and
    /// writes `health/refusing_all_seconds` at `env_steps`.
    pub(crate) fn assemble(
        &mut self,
        link: &mut Link,
        version: u64,
        stop: &AtomicBool,
        metrics: &mut Metrics,
        env_steps: u64,
    ) -> Result<Option<Batch>> {
        let t_wait = Instant::now();
        let mut chunks: Vec<TrajectoryChunk> = Vec::new();
        let mut lags = Vec::new();
        let mut idle_since = Instant::now();
        while chunks.iter().map(TrajectoryChunk::len).sum::<usize>() < self.target_steps {
            if stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            link.check(&mut chunks)?;
            match link.source().recv(Duration::from_millis(100)) {
                Ok(Some(c)) => {
                    idle_since = Instant::now();
                    match self.admission.admit(&c, version) {
                        Ok(lag) => {
                            lags.push(lag);
                            link.delivered(&c);
                            self.last_accepted = Instant::now();
                            self.refused_at_accept = self.refused_total(link);
                            chunks.push(c);
                        }
                        Err(r) => {
                            self.dropped += 1;
                            link.source().reject(r.reason);
                            if let Some(m) = r.message {
                                warn!("{m}");
                            }
                        }
                    }
                }
                Ok(None) => {
                    self.note_refusals(link, version, metrics, env_steps)?;
                    if idle_since.elapsed() > IDLE_NOTE_AFTER {
                        idle_since = Instant::now();
                        match link.actors() {
                            Some(n) => info!(
                                "waiting for trajectories ({n} actor(s) alive, update {version})"
                            ),
                            None => info!("waiting for the actor threads"),
                        }
                    }
                }
                Err(TransportClosed(m)) => bail!("transport closed: {m}"),
            }
        }
        Ok(Some(Batch {
            chunks,
            lags,
            wait_seconds: t_wait.elapsed().as_secs_f64(),
        }))
    }

    fn note_refusals(
        &mut self,
        link: &mut Link,
        version: u64,
        metrics: &mut Metrics,
        env_steps: u64,
    ) -> Result<()> {
        let refused = self.refused_total(link);
        if self.last_accepted.elapsed() >= REFUSING_WARN_AFTER
            && refused > self.refused_at_accept
            && self.last_refusal_warning.elapsed() >= REFUSING_WARN_AFTER
        {
            self.last_refusal_warning = Instant::now();
            let secs = self.last_accepted.elapsed().as_secs_f64();
            warn!(
                "the learner has refused every one of the {} trajectory chunk(s) it received in \
                 the last {secs:.0} s (update {version}); refusals by reason are in metrics.csv \
                 as wire/rejected_*",
                refused - self.refused_at_accept,
            );
            metrics
                .scalar("health/refusing_all_seconds", secs, env_steps)
                .and_then(|()| metrics.flush())
                .context("cannot write metrics")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(version: u64, obs_dim: usize) -> TrajectoryChunk {
        TrajectoryChunk {
            policy_version: version,
            num_envs: 1,
            steps: 1,
            obs_dim,
            action_dim: 2,
            obs: vec![0.0; obs_dim],
            actions: vec![0.0; 2],
            log_probs: vec![0.0],
            values: vec![0.0],
            rewards: vec![0.0],
            terminated: vec![false],
            truncated: vec![false],
            truncation_values: vec![0.0],
            last_values: vec![0.0],
            ..TrajectoryChunk::default()
        }
    }

    #[test]
    fn admission_refuses_by_reason() {
        let a = Admission {
            obs_dim: 3,
            action_dim: 2,
            max_policy_lag: 2,
        };
        assert_eq!(a.admit(&chunk(5, 3), 5), Ok(0));
        assert_eq!(a.admit(&chunk(3, 3), 5), Ok(2));
        let reason = |c: &TrajectoryChunk| a.admit(c, 5).map_err(|r| r.reason);
        assert_eq!(reason(&chunk(2, 3)), Err("stale"));
        assert_eq!(reason(&chunk(6, 3)), Err("future"));
        assert_eq!(reason(&chunk(5, 4)), Err("shape"));
        let mut bad = chunk(5, 3);
        bad.rewards[0] = f32::NAN;
        let r = a.admit(&bad, 5).expect_err("non-finite");
        assert_eq!(r.reason, "invalid");
        assert!(r.message.is_some_and(|m| m.contains("rewards")));
    }
}
