//! Flying a policy in the environment, the two ways the cluster does it:
//!
//! - [`worker`]: the training rollout. A batch of environments under one batched, stochastic
//!   policy, cut into trajectory chunks and sent through a transport's [`ChunkSink`], with new
//!   weights taken from its [`WeightSource`]. Actor processes and local mode's actor threads
//!   run it.
//! - [`episodes`]: the evaluation runner. Fixed episodes (seed, stream, pinned draws) flown to
//!   their end with a deterministic policy, in batches over worker threads, with the error
//!   series and traces the metrics need. The evaluator's suites and the learner's periodic
//!   evaluation run it.
//!
//! [`ChunkSink`]: roverfly_wire::transport::ChunkSink
//! [`WeightSource`]: roverfly_wire::transport::WeightSource

pub mod episodes;
pub mod worker;

pub use episodes::{
    run_episodes, EpisodeResult, EpisodeSpec, EvalPolicy, PolicyFactory, Schedule, SnapshotPolicy,
    Trace, EVAL_BATCH,
};
pub use worker::{RolloutError, RolloutWorker};
