//! The cable: a massless, tension-only Kelvin–Voigt element between the quadrotor hook and the
//! point-mass payload.
//!
//! With d = x_hook − x_P, stretch s = |d| − l and stretch rate ṡ = d̂·(v_hook − v_P), the tension
//! is T = max(0, k s + c ṡ) while s > 0 and 0 while the cable is slack. It pulls the payload
//! along +d̂ and the hook along −d̂. Stiffness and damping come from the natural frequency ω_c
//! and damping ratio ζ_c on the reduced mass μ = m_Q m_P / (m_Q + m_P): k = μ ω_c²,
//! c = 2 ζ_c μ ω_c, so the stretch mode, and hence integrator stability, does not depend on how
//! light the payload is.

use nalgebra::Vector3;

/// Cable constants derived from [`super::Params`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cable {
    /// Rest length l, m.
    pub length: f64,
    /// Stiffness k, N/m.
    pub stiffness: f64,
    /// Damping c, N·s/m.
    pub damping: f64,
}

/// The cable's instantaneous condition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CableState {
    /// Stretch s = |x_hook − x_P| − l, m (negative when slack).
    pub stretch: f64,
    /// Tension T ≥ 0, N.
    pub tension: f64,
    /// Unit vector from the payload to the hook, world frame (zero if they coincide).
    pub direction_world: Vector3<f64>,
}

impl Cable {
    /// Constants for masses `mass_quad`, `mass_payload` (kg), length (m), ω_c (rad/s), ζ_c.
    pub fn new(mass_quad: f64, mass_payload: f64, length: f64, omega: f64, zeta: f64) -> Self {
        let mu = mass_quad * mass_payload / (mass_quad + mass_payload);
        Self {
            length,
            stiffness: mu * omega * omega,
            damping: 2.0 * zeta * mu * omega,
        }
    }

    /// Tension and geometry for the hook at `hook_pos`/`hook_vel` and the payload at
    /// `payload_pos`/`payload_vel` (world frame).
    #[inline(always)]
    pub fn evaluate(
        &self,
        hook_pos: &Vector3<f64>,
        hook_vel: &Vector3<f64>,
        payload_pos: &Vector3<f64>,
        payload_vel: &Vector3<f64>,
    ) -> CableState {
        let d = hook_pos - payload_pos;
        let dist = d.norm();
        let stretch = dist - self.length;
        if stretch <= 0.0 || dist == 0.0 {
            let direction_world = if dist > 0.0 {
                d / dist
            } else {
                Vector3::zeros()
            };
            return CableState {
                stretch,
                tension: 0.0,
                direction_world,
            };
        }
        let u = d * (1.0 / dist);
        let stretch_rate = u.dot(&(hook_vel - payload_vel));
        let tension = (self.stiffness * stretch + self.damping * stretch_rate).max(0.0);
        CableState {
            stretch,
            tension,
            direction_world: u,
        }
    }

    /// Elastic energy ½ k max(0, s)², J.
    pub fn elastic_energy(&self, stretch: f64) -> f64 {
        let s = stretch.max(0.0);
        0.5 * self.stiffness * s * s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slack_cable_carries_no_tension() {
        let c = Cable::new(0.835, 0.1, 1.0, 150.0, 1.0);
        let s = c.evaluate(
            &Vector3::new(0.0, 0.0, 0.5),
            &Vector3::zeros(),
            &Vector3::zeros(),
            &Vector3::new(0.0, 0.0, -10.0),
        );
        assert_eq!(s.tension, 0.0);
        assert!((s.stretch + 0.5).abs() < 1e-15);
    }

    #[test]
    fn tension_is_never_compressive() {
        // Stretched but closing fast: k s + c ṡ < 0 must clamp to zero.
        let c = Cable::new(0.835, 0.1, 1.0, 150.0, 1.0);
        let s = c.evaluate(
            &Vector3::new(0.0, 0.0, 1.001),
            &Vector3::new(0.0, 0.0, -5.0),
            &Vector3::zeros(),
            &Vector3::zeros(),
        );
        assert_eq!(s.tension, 0.0);
        assert!(s.stretch > 0.0);
    }

    #[test]
    fn stiffness_scales_with_reduced_mass() {
        let c = Cable::new(0.835, 0.1, 1.0, 150.0, 1.0);
        let mu = 0.835 * 0.1 / 0.935;
        assert!((c.stiffness - mu * 150.0 * 150.0).abs() < 1e-9);
        assert!((c.damping - 2.0 * mu * 150.0).abs() < 1e-12);
    }
}
