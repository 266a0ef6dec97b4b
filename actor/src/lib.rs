//! RoVerFly actors: rollout workers and the evaluator run episodes of the simulator. Until the
//! learner lands, this crate carries the demo flight that the README's first command runs.

pub mod demo;
