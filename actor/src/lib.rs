//! RoVerFly actors: rollout workers (batched environments under one batched policy, cut into
//! trajectory chunks) and the demo flight.

pub mod demo;
pub mod rollout;
