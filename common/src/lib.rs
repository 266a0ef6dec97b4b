//! Shared library of the RoVerFly actor–learner cluster: the quadrotor–payload simulator
//! ([`sim`]), the learning problem on top of it ([`env`](mod@env)), scripted controllers ([`control`]),
//! layered TOML configuration ([`config`]), PNG charts ([`plot`]) and the error types ([`error`]).

pub mod auth;
pub mod config;
pub mod control;
pub mod env;
pub mod error;
pub mod net;
pub mod plot;
pub mod policy;
pub mod resources;
pub mod sim;
pub mod transport;
pub mod wire;

pub use error::{ConfigError, EnvError, ParamsError, SimError};
