//! Shared library of the RoVerFly actor–learner cluster, one name for its layers (each its own
//! crate under `common/`, depending only on those above it):
//!
//! * [`sim`] (`roverfly-sim`): the quadrotor–payload simulator and the scripted controllers
//!   ([`control`]); nalgebra, serde and toml alone.
//! * [`env`](mod@env) (`roverfly-env`): the learning problem on top of it, layered TOML
//!   configuration ([`config`]) and the error types ([`error`]).
//! * [`policy`] (`roverfly-policy`): the actor–critic network, normaliser and snapshots.
//! * [`wire`] (`roverfly-wire`): messages, codec and key expressions, the transport traits and
//!   the in-process transport ([`transport`]), the learner's signatures ([`auth`]).
//! * [`net`] (`roverfly-zenoh`): the Zenoh transport.
//! * [`plot`] (`roverfly-plot`): PNG charts.
//! * [`rollout`] (`roverfly-rollout`): the training rollout worker and the evaluation episode
//!   runner.
//!
//! Two modules live here: [`resources`] (the memory budget) and [`cli`] (what the binaries
//! share: Zenoh options, logging, stop signals, the allocator's tuning).

pub use roverfly_env as env;
pub use roverfly_env::{error, layered as config};
pub use roverfly_plot as plot;
pub use roverfly_policy as policy;
pub use roverfly_rollout as rollout;
pub use roverfly_sim as sim;
pub use roverfly_sim::control;
pub use roverfly_wire as wire;
pub use roverfly_wire::{auth, transport};
pub use roverfly_zenoh as net;

pub mod cli;
pub mod resources;

pub use error::{ConfigError, EnvError, ParamsError, SimError};
