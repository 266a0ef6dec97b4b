//! The RoVerFly PPO learner: GAE, PPO with a checkpointable Adam, checkpoints, metrics
//! (CSV and TensorBoard), the learning-curve plot, and the training runner (local and
//! distributed).

pub mod checkpoint;
pub mod config;
pub mod fused;
pub mod gae;
pub mod metrics;
pub mod optim;
pub mod plot;
pub mod ppo;
pub mod runner;

pub use roverfly_common as common;
