//! The traits actors and the learner talk through, and the in-process implementation local
//! mode uses. The Zenoh transport implements the same traits.

use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use crate::{LearnerProgress, TrajectoryChunk};
use roverfly_policy::PolicySnapshot;

/// The other side is gone.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("transport closed: {0}")]
pub struct TransportClosed(pub String);

/// Where an actor sends its chunks.
pub trait ChunkSink: Send {
    /// Sends a chunk, blocking while the learner's queue is full (backpressure).
    fn send(&mut self, chunk: TrajectoryChunk) -> Result<(), TransportClosed>;
}

/// Where the learner receives chunks.
pub trait ChunkSource: Send {
    /// The next chunk, or `None` after `timeout`.
    fn recv(&mut self, timeout: Duration) -> Result<Option<TrajectoryChunk>, TransportClosed>;

    /// Cumulative transport counters as `(metric name, value)` (received, refused by reason,
    /// missing); none for the in-process transport.
    fn counters(&self) -> Vec<(String, f64)> {
        Vec::new()
    }

    /// Counts a chunk the learner refused after receiving it (`stale`, `shape`, ...).
    fn reject(&mut self, _reason: &str) {}

    /// Refusals counted so far, every reason together (the in-process transport counts none).
    fn rejected_total(&self) -> u64 {
        0
    }

    /// Whether the transport reports actors joining and leaving ([`Self::take_events`]); the
    /// in-process transport's actors are the learner's own threads and it reports none.
    fn tracks_membership(&self) -> bool {
        false
    }

    /// Actors that joined or left since the last call.
    fn take_events(&mut self) -> Vec<ActorEvent> {
        Vec::new()
    }
}

/// An actor joining or leaving (Zenoh: its liveliness token).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorEvent {
    /// A token appeared.
    Joined {
        /// Actor id.
        actor: u32,
        /// Incarnation.
        incarnation: u64,
    },
    /// A token vanished (the process exited, was killed, or hung past its lease).
    Lost {
        /// Actor id.
        actor: u32,
        /// Incarnation.
        incarnation: u64,
    },
}

/// Where an actor gets weights.
pub trait WeightSource: Send {
    /// The newest snapshot, if any has been published.
    fn latest(&mut self) -> Option<Arc<PolicySnapshot>>;
    /// Waits up to `timeout` for a snapshot other than version `version` (a source holds only
    /// the newest snapshot it accepted, so "other" is newer, or from a restarted learner).
    fn wait_newer(
        &mut self,
        version: Option<u64>,
        timeout: Duration,
    ) -> Option<Arc<PolicySnapshot>>;
}

/// Where the learner publishes weights.
pub trait WeightSink: Send {
    /// Publishes a snapshot (subscribers keep only the newest).
    fn publish(&mut self, snapshot: Arc<PolicySnapshot>) -> Result<(), TransportClosed>;

    /// Publishes the learner's progress after an update, for whoever follows the run (the
    /// in-process board has no followers and drops it).
    fn publish_progress(&mut self, _progress: &LearnerProgress) {}
}

/// The in-process weight board: the newest snapshot, with a condition variable.
#[derive(Debug, Default)]
struct Board {
    latest: Mutex<Option<Arc<PolicySnapshot>>>,
    changed: Condvar,
}

/// In-process sender of chunks (a bounded channel).
#[derive(Debug, Clone)]
pub struct LocalChunkSink(SyncSender<TrajectoryChunk>);

/// In-process receiver of chunks.
#[derive(Debug)]
pub struct LocalChunkSource(Receiver<TrajectoryChunk>);

/// In-process weight subscriber.
#[derive(Debug, Clone)]
pub struct LocalWeights(Arc<Board>);

/// In-process weight publisher.
#[derive(Debug, Clone)]
pub struct LocalWeightSink(Arc<Board>);

/// A bounded chunk channel of `capacity` chunks and a weight board.
pub fn local(
    capacity: usize,
) -> (
    LocalChunkSink,
    LocalChunkSource,
    LocalWeightSink,
    LocalWeights,
) {
    let (tx, rx) = sync_channel(capacity.max(1));
    let board = Arc::new(Board::default());
    (
        LocalChunkSink(tx),
        LocalChunkSource(rx),
        LocalWeightSink(Arc::clone(&board)),
        LocalWeights(board),
    )
}

impl ChunkSink for LocalChunkSink {
    fn send(&mut self, chunk: TrajectoryChunk) -> Result<(), TransportClosed> {
        match self.0.try_send(chunk) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(c)) => self
                .0
                .send(c)
                .map_err(|_| TransportClosed("learner stopped".to_owned())),
            Err(TrySendError::Disconnected(_)) => {
                Err(TransportClosed("learner stopped".to_owned()))
            }
        }
    }
}

impl ChunkSource for LocalChunkSource {
    fn recv(&mut self, timeout: Duration) -> Result<Option<TrajectoryChunk>, TransportClosed> {
        match self.0.recv_timeout(timeout) {
            Ok(c) => Ok(Some(c)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => {
                Err(TransportClosed("all actors stopped".to_owned()))
            }
        }
    }
}

impl WeightSource for LocalWeights {
    fn latest(&mut self) -> Option<Arc<PolicySnapshot>> {
        self.0.latest.lock().ok().and_then(|g| g.clone())
    }

    fn wait_newer(
        &mut self,
        version: Option<u64>,
        timeout: Duration,
    ) -> Option<Arc<PolicySnapshot>> {
        let newer = |s: &Option<Arc<PolicySnapshot>>| {
            s.as_ref()
                .filter(|s| version.is_none_or(|v| s.version != v))
                .cloned()
        };
        let guard = self.0.latest.lock().ok()?;
        if let Some(s) = newer(&guard) {
            return Some(s);
        }
        let (guard, _) = self
            .0
            .changed
            .wait_timeout_while(guard, timeout, |s| newer(s).is_none())
            .ok()?;
        newer(&guard)
    }
}

impl WeightSink for LocalWeightSink {
    fn publish(&mut self, snapshot: Arc<PolicySnapshot>) -> Result<(), TransportClosed> {
        let mut g = self
            .0
            .latest
            .lock()
            .map_err(|_| TransportClosed("weight board poisoned".to_owned()))?;
        *g = Some(snapshot);
        self.0.changed.notify_all();
        Ok(())
    }
}
