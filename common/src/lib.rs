//! Shared library of the RoVerFly actor–learner cluster: the quadrotor–payload simulator
//! ([`sim`]), scripted controllers ([`control`]) and the error types ([`error`]).

pub mod control;
pub mod error;
pub mod sim;

pub use error::{ParamsError, SimError};
