//! `roverfly-sim`: the quadrotor with a cable-suspended point-mass payload, and scripted
//! controllers ([`control`]). Depends on nalgebra, serde and toml alone.
//!
//! * `params.rs` ([`Params`]): every physical constant, with TOML presets.
//! * `dynamics.rs`: the pure continuous-time derivative (Newton–Euler on SO(3), cable).
//! * `integrator.rs`: RK4 or semi-implicit Euler over one substep.
//! * `actuation.rs` ([`Command`], [`DelayLine`], [`RatePid`], [`Mixer`], [`RotorLag`]): delay,
//!   CTBR, rate PID, mixer, rotor lag.
//! * [`Simulator`]: ties them together at 500 Hz under a 100 Hz command.

mod actuation;
pub mod control;
mod disturbance;
mod dynamics;
pub mod error;
mod integrator;
mod params;
mod payload;
mod post_step;
mod simulator;
mod state;

pub use actuation::{
    ctbr_setpoint, ctbr_thrust_action, Command, DelayLine, Mixer, RatePid, RotorLag,
};
pub use disturbance::{ground_effect, Impulse};
pub use error::{ParamsError, SimError};
pub use params::{
    ActuationParams, AeroParams, CableParams, GroundEffect, IntegratorParams, LagDiscretisation,
    Params, PayloadParams, QuadParams, RateControllerParams, RotorParams, Scheme,
};
pub use payload::{Cable, CableState};
pub use simulator::{Counters, Simulator, StepReport};
pub use state::State;
