//! RoVerFly actors: the actor process of a distributed run (a rollout worker, from
//! `roverfly_common::rollout`, joined to a learner over Zenoh) and the demo flight.

pub mod demo;
pub mod remote;
