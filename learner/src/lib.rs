//! The RoVerFly PPO learner: GAE, PPO with a checkpointable Adam, and (next) local mode,
//! metrics and checkpoints.

pub mod gae;
pub mod optim;
pub mod ppo;

pub use roverfly_common as common;
