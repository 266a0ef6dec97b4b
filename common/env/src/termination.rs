//! How an episode ends: the early-termination checks and their bounds, and the time limit.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::config::{positive, Range};
use super::ReferencePoint;
use crate::error::ConfigError;

/// Why an episode ended early.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TerminationCause {
    /// The quadrotor touched the floor.
    GroundContact,
    /// ‖x_P − x_P^d‖ exceeded its bound.
    PayloadPositionError,
    /// ‖v_P − v_P^d‖ exceeded its bound.
    PayloadVelocityError,
    /// A ZYX Euler angle exceeded its bound.
    Attitude,
    /// The simulator produced a non-finite state (the message is in
    /// [`super::EpisodeStats::fault`]).
    NumericalFault,
}

impl TerminationCause {
    /// Every cause, in a fixed order (for counters).
    pub const ALL: [Self; 5] = [
        Self::GroundContact,
        Self::PayloadPositionError,
        Self::PayloadVelocityError,
        Self::Attitude,
        Self::NumericalFault,
    ];

    /// A stable snake_case name, for metrics.
    pub const fn name(self) -> &'static str {
        match self {
            Self::GroundContact => "ground_contact",
            Self::PayloadPositionError => "payload_position_error",
            Self::PayloadVelocityError => "payload_velocity_error",
            Self::Attitude => "attitude",
            Self::NumericalFault => "numerical_fault",
        }
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    /// A failure; no bootstrap.
    Terminated(TerminationCause),
    /// The time limit; the learner bootstraps from the final observation.
    Truncated,
}

/// Early-termination thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TerminationConfig {
    /// Payload position error bound, m (terminates when exceeded).
    pub max_payload_position_error: f64,
    /// Payload velocity error bound, m/s.
    pub max_payload_velocity_error: f64,
    /// Bound on |roll|, |pitch| and |yaw| (ZYX), rad.
    pub max_euler_angle: f64,
    /// Terminate on quadrotor ground contact.
    pub ground_contact: bool,
    /// Only count ground contact inside this time window, s (the reference: [5, 35]).
    pub ground_contact_window: Option<Range>,
}

impl Default for TerminationConfig {
    fn default() -> Self {
        Self {
            max_payload_position_error: 0.5,
            max_payload_velocity_error: 2.0,
            max_euler_angle: std::f64::consts::FRAC_PI_2,
            ground_contact: true,
            ground_contact_window: None,
        }
    }
}

impl TerminationConfig {
    /// Refuses bounds that are not finite and positive, and a window that is not a range of
    /// non-negative times.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive(
            "termination.max_payload_position_error",
            self.max_payload_position_error,
        )?;
        positive(
            "termination.max_payload_velocity_error",
            self.max_payload_velocity_error,
        )?;
        positive("termination.max_euler_angle", self.max_euler_angle)?;
        if let Some(w) = self.ground_contact_window {
            w.check("termination.ground_contact_window", 0.0, f64::MAX)?;
        }
        Ok(())
    }
}

/// The early-termination checks, in the reference code's order: ground contact (inside its
/// time window, if any), payload position error, payload velocity error, attitude. `euler` is
/// the true ZYX attitude, `contact` whether the quadrotor touched the floor during the step.
/// Each bound terminates when strictly exceeded.
pub fn check_termination(
    tm: &TerminationConfig,
    s: &roverfly_sim::State,
    reference: &ReferencePoint,
    euler: &Vector3<f64>,
    contact: bool,
    time: f64,
) -> Option<TerminationCause> {
    if tm.ground_contact
        && (contact || s.pos_world.z < 0.0)
        && tm.ground_contact_window.is_none_or(|w| w.contains(time))
    {
        Some(TerminationCause::GroundContact)
    } else if (s.payload_pos_world - reference.x_p).norm() > tm.max_payload_position_error {
        Some(TerminationCause::PayloadPositionError)
    } else if (s.payload_vel_world - reference.v_p).norm() > tm.max_payload_velocity_error {
        Some(TerminationCause::PayloadVelocityError)
    } else if euler.iter().any(|x| x.abs() > tm.max_euler_angle) {
        Some(TerminationCause::Attitude)
    } else {
        None
    }
}
