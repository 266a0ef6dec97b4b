//! Impulse disturbances on the quadrotor: a random world force and body torque for a random
//! duration, then a quiet time, repeated through the episode.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::config::{non_negative, Range};
use crate::error::ConfigError;
use roverfly_sim::Impulse;

/// Impulse disturbances on the quadrotor (paper ranges by default; off for training, as in the
/// paper's domain randomisation, and on for the disturbance evaluation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisturbanceConfig {
    /// Impulses on or off.
    pub enabled: bool,
    /// World force per axis U(±h), N.
    pub force: f64,
    /// Body torque per axis U(±h), N·m.
    pub torque: f64,
    /// Duration of each impulse, s.
    pub duration: Range,
    /// Quiet time after each impulse, s.
    pub rest: f64,
}

impl Default for DisturbanceConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            force: 0.5,
            torque: 0.005,
            duration: Range::new(0.0, 0.5),
            rest: 1.0,
        }
    }
}

impl DisturbanceConfig {
    /// Refuses negative or non-finite magnitudes and times.
    pub fn validate(&self) -> Result<(), ConfigError> {
        non_negative("disturbances.force", self.force)?;
        non_negative("disturbances.torque", self.torque)?;
        self.duration.check("disturbances.duration", 0.0, 1e3)?;
        non_negative("disturbances.rest", self.rest)
    }

    /// Draws the next impulse, starting at `start` s, and the number of simulator ticks of
    /// `dt` s until the one after it may start (its duration and the rest, at least 1). Seven
    /// draws from `rng`: force x, y, z, torque x, y, z, duration.
    pub fn draw(&self, rng: &mut impl Rng, start: f64, dt: f64) -> (Impulse, u64) {
        let force =
            nalgebra::Vector3::from_fn(|_, _| self.force * (2.0 * rng.random::<f64>() - 1.0));
        let torque =
            nalgebra::Vector3::from_fn(|_, _| self.torque * (2.0 * rng.random::<f64>() - 1.0));
        let duration = self.duration.at(rng.random());
        let ticks = ((duration + self.rest) / dt).round().max(1.0) as u64;
        (
            Impulse {
                force_world: force,
                torque_body: torque,
                start,
                duration,
            },
            ticks,
        )
    }
}
