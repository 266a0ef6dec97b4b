//! External disturbances: force/torque impulses and the near-ground effect.

use nalgebra::Vector3;

use super::params::GroundEffect;

/// A constant external wrench on the quadrotor over a time window.
///
/// The window is quantised to whole substeps: it acts on the substeps whose start lies in
/// `[round(start/h), round(start/h) + round(duration/h))` (in units of h), so a constant force
/// is integrated exactly and Δv = F·Δt/m holds to rounding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impulse {
    /// Force on the quadrotor centre of mass, world frame, N (paper: up to ±0.5 N per axis).
    pub force_world: Vector3<f64>,
    /// Torque on the quadrotor, body frame, N·m (paper: up to ±0.005 N·m per axis).
    pub torque_body: Vector3<f64>,
    /// Start time, s of simulation time.
    pub start: f64,
    /// Duration, s (paper: up to 0.5 s).
    pub duration: f64,
}

/// An impulse converted to substep indices.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ScheduledImpulse {
    pub(crate) impulse: Impulse,
    pub(crate) first: u64,
    pub(crate) end: u64,
}

impl ScheduledImpulse {
    pub(crate) fn new(impulse: Impulse, h: f64) -> Self {
        let ticks = |t: f64| (t / h + 0.5 + 1e-9).floor().max(0.0) as u64;
        let first = ticks(impulse.start);
        Self {
            impulse,
            first,
            end: first + ticks(impulse.duration),
        }
    }

    #[inline]
    pub(crate) fn is_active(&self, tick: u64) -> bool {
        (self.first..self.end).contains(&tick)
    }
}

/// Ground-effect output at height `z` (m): an extra world force on the quadrotor (N) and a
/// multiplier on its rotor thrust.
#[inline]
pub fn ground_effect(
    model: &GroundEffect,
    z: f64,
    push_dir_world: &Vector3<f64>,
) -> (Vector3<f64>, f64) {
    match *model {
        GroundEffect::Off => (Vector3::zeros(), 1.0),
        GroundEffect::Push { height, gain } => {
            if z < height {
                (push_dir_world * (gain * (height - z)), 1.0)
            } else {
                (Vector3::zeros(), 1.0)
            }
        }
        GroundEffect::CheesemanBennett {
            rotor_radius,
            min_height,
            max_height,
        } => {
            if z >= max_height {
                (Vector3::zeros(), 1.0)
            } else {
                let zc = z.max(min_height);
                let r = rotor_radius / (4.0 * zc);
                (Vector3::zeros(), 1.0 / (1.0 - r * r))
            }
        }
    }
}
