//! The RoVerFly PPO learner. Training lands with the learner issue; the crate already depends
//! on the shared library so the workspace layout is final.

pub use roverfly_common as common;
