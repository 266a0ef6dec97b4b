//! RoVerFly actors: rollout workers (batched environments under one batched policy, cut into
//! trajectory chunks), the actor process of a distributed run, and the demo flight.

pub mod cli;
pub mod demo;
pub mod remote;
pub mod rollout;
