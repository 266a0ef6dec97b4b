//! Physical constants of the quadrotor, its rotors, the cable and the payload, the actuation chain
//! and the integrator. Every field is in SI units unless its name carries another unit.
//!
//! `Params::default()` is the nominal airframe of the paper's table (mass 0.835 kg, inertia
//! diag(4.01, 3.58, 6.36)e-3 kg·m², f̄ = 30 N) with the reference geometry (rotor sites at
//! (±0.095, ±0.1175) m, yaw moment coefficient 0.025 m) and a 0.1 kg payload on a 1 m cable.
//! Presets live as TOML in `configs/sim/`.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::ParamsError;

/// Everything the simulator needs to know about the physical system.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Gravitational acceleration along −z, m/s².
    pub gravity: f64,
    /// The rigid quadrotor body.
    pub quad: QuadParams,
    /// Rotor geometry, limits and motor dynamics.
    pub rotors: RotorParams,
    /// The point-mass payload.
    pub payload: PayloadParams,
    /// The massless tension-only cable between the quadrotor hook and the payload.
    pub cable: CableParams,
    /// The body-rate PID that tracks CTBR set-points.
    pub rate_controller: RateControllerParams,
    /// Command scaling and input delay.
    pub actuation: ActuationParams,
    /// Drag, ground effect and floor.
    pub aero: AeroParams,
    /// Time step and integration scheme.
    pub integrator: IntegratorParams,
}

/// The rigid quadrotor body. The body frame is FLU-like: x forward, y left, z up along the thrust.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadParams {
    /// Quadrotor mass, kg: its weight is `mass · gravity`, and it is also the inertial mass
    /// unless `inertial_mass` is set.
    pub mass: f64,
    /// Inertial (translational) mass, kg, when it differs from `mass`; absent: `mass`. Only
    /// the MuJoCo-parity randomisation sets it (the original environment changed body masses
    /// at run time without recomputing MuJoCo's mass matrix, so only the weight changed).
    pub inertial_mass: Option<f64>,
    /// Diagonal of the inertia tensor about the centre of mass, in the body frame, kg·m².
    pub inertia_diag: [f64; 3],
    /// Products of inertia (I_xy, I_xz, I_yz) about the centre of mass, body frame, kg·m².
    pub inertia_offdiag: [f64; 3],
    /// Centre of mass relative to the body origin (the geometric centre the rotors are measured
    /// from), body frame, m. The simulated position is that of the centre of mass.
    pub com_offset_body: [f64; 3],
    /// Cable attachment point relative to the body origin, body frame, m.
    pub hook_body: [f64; 3],
}

/// How the first-order rotor lag is discretised over one substep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LagDiscretisation {
    /// Exact zero-order-hold solution, `α = 1 − exp(−h/τ)`.
    Exact,
    /// The reference code's backward-Euler form, `α = h/(τ + h)`.
    BackwardEuler,
}

/// Rotor geometry, per-rotor gains and motor dynamics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RotorParams {
    /// Rotor hub positions relative to the body origin, body frame, m.
    pub positions_body: [[f64; 3]; 4],
    /// Signed yaw reaction moment per newton of thrust, m (torque about body z = coeff × thrust).
    pub yaw_moment_coeffs: [f64; 4],
    /// Dimensionless multiplier from commanded to produced thrust (1 = nominal; randomised).
    pub thrust_gains: [f64; 4],
    /// Upper clip of each rotor's thrust command, N (the paper's f̄ is four times this).
    pub max_thrust: f64,
    /// Rotor-lag time constant while thrust rises, s (0 = instantaneous).
    pub tau_up: f64,
    /// Rotor-lag time constant while thrust falls, s (0 = instantaneous).
    pub tau_down: f64,
    /// Discretisation of the rotor lag.
    pub lag_discretisation: LagDiscretisation,
}

/// The point-mass payload. `mass == 0` or a cable shorter than `cable.rigid_below` is the
/// no-payload quadrotor: the payload point is then carried rigidly at the hook, and any payload
/// mass is added to the quadrotor's translational mass (its inertia about the centre of mass is
/// neglected, which is exact when the hook is at the centre of mass, the default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PayloadParams {
    /// Payload mass, kg: its weight is `mass · gravity`, and it is also the inertial mass
    /// unless `inertial_mass` is set. Zero means no payload.
    pub mass: f64,
    /// Cable rest length, m.
    pub cable_length: f64,
    /// Inertial mass, kg, when it differs from `mass`; absent: `mass` (see
    /// [`QuadParams::inertial_mass`]). A free payload then accelerates at
    /// `g · mass / inertial_mass` under its weight.
    pub inertial_mass: Option<f64>,
}

/// Tension-only Kelvin–Voigt cable, parametrised on the reduced mass μ = m_Q m_P/(m_Q + m_P):
/// stiffness k = μ ω_c², damping c = 2 ζ_c μ ω_c.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CableParams {
    /// Natural frequency ω_c of the taut cable's stretch mode, rad/s.
    pub natural_frequency: f64,
    /// Damping ratio ζ_c of the stretch mode (1 = critically damped).
    pub damping_ratio: f64,
    /// Cables shorter than this are treated as a rigid attachment (no-payload layout), m.
    pub rigid_below: f64,
    /// With RK4, a substep in which the cable goes taut or slack is redone as this many equal
    /// micro-steps, so the kink in the tension costs the integrator little accuracy (1 = off).
    /// Semi-implicit Euler never refines: its bounded energy error relies on a fixed step.
    pub transition_refinement: u32,
}

/// Per-axis body-rate PID (roll, pitch, yaw) with anti-windup and output saturation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RateControllerParams {
    /// Proportional gains, N·m per rad/s.
    pub kp: [f64; 3],
    /// Integral gains, N·m per rad.
    pub ki: [f64; 3],
    /// Derivative gains, N·m per rad/s².
    pub kd: [f64; 3],
    /// Bound on the integral term's contribution, N·m.
    pub integral_limit: [f64; 3],
    /// Saturation of the commanded moment, N·m.
    pub moment_limit: [f64; 3],
}

/// Command scaling and delay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActuationParams {
    /// Ω̄: body-rate set-point at a normalised rate action of ±1, rad/s (roll, pitch, yaw).
    pub max_rates: [f64; 3],
    /// Input delay between a command and its use, s; quantised to the nearest whole substep.
    pub delay: f64,
}

/// Near-ground aerodynamic model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "model", deny_unknown_fields)]
pub enum GroundEffect {
    /// No ground effect.
    Off,
    /// The reference code's push: below `height`, a world force of `gain·(height − z)` along a
    /// caller-set upper-hemisphere direction (see `Simulator::set_ground_push_direction`).
    Push {
        /// Height below which the push acts, m.
        height: f64,
        /// Push per metre below `height`, N/m.
        gain: f64,
    },
    /// Cheeseman–Bennett: thrust multiplied by 1/(1 − (R/4z)²), with z clipped below at
    /// `min_height` and the effect off above `max_height`.
    CheesemanBennett {
        /// Rotor radius R, m.
        rotor_radius: f64,
        /// Lower clip of the height used in the formula, m.
        min_height: f64,
        /// Height above which the multiplier is 1, m.
        max_height: f64,
    },
}

/// Drag, ground effect and floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AeroParams {
    /// Linear drag on the quadrotor, world frame, N per m/s.
    pub quad_drag_linear: f64,
    /// Quadratic drag on the quadrotor, N per (m/s)².
    pub quad_drag_quadratic: f64,
    /// Linear drag on the payload, N per m/s.
    pub payload_drag_linear: f64,
    /// Quadratic drag on the payload, N per (m/s)².
    pub payload_drag_quadratic: f64,
    /// Near-ground effect on the quadrotor.
    pub ground_effect: GroundEffect,
    /// Whether the floor plane z = 0 exists (plastic, sticky contact).
    pub floor: bool,
}

/// Integration scheme for the rigid-body state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scheme {
    /// Classical 4th-order Runge–Kutta on (x, v, q, Ω, x_P, v_P), quaternion renormalised once
    /// per substep.
    Rk4,
    /// Semi-implicit (symplectic) Euler with an exponential-map attitude update.
    SemiImplicitEuler,
}

/// Substep length, substeps per command, and scheme.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegratorParams {
    /// Physics substep h, s.
    pub dt: f64,
    /// Substeps per policy step (5 at 500 Hz physics under a 100 Hz policy).
    pub substeps: u32,
    /// Integration scheme.
    pub scheme: Scheme,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gravity: 9.81,
            quad: QuadParams::default(),
            rotors: RotorParams::default(),
            payload: PayloadParams::default(),
            cable: CableParams::default(),
            rate_controller: RateControllerParams::default(),
            actuation: ActuationParams::default(),
            aero: AeroParams::default(),
            integrator: IntegratorParams::default(),
        }
    }
}

impl Default for QuadParams {
    fn default() -> Self {
        Self {
            mass: 0.835,
            inertial_mass: None,
            inertia_diag: [4.01e-3, 3.58e-3, 6.36e-3],
            inertia_offdiag: [0.0; 3],
            com_offset_body: [0.0; 3],
            hook_body: [0.0; 3],
        }
    }
}

impl Default for RotorParams {
    fn default() -> Self {
        // Reference sites m0..m3 (MuJoCo falcon model); yaw reaction −κf for m0, m2 and +κf for
        // m1, m3.
        Self {
            positions_body: [
                [0.095, 0.1175, 0.0125],
                [0.095, -0.1175, 0.0125],
                [-0.095, -0.1175, 0.0125],
                [-0.095, 0.1175, 0.0125],
            ],
            yaw_moment_coeffs: [-0.025, 0.025, -0.025, 0.025],
            thrust_gains: [1.0; 4],
            max_thrust: 7.5,
            tau_up: 0.2164 * 0.05,
            tau_down: 0.1644 * 0.05,
            lag_discretisation: LagDiscretisation::Exact,
        }
    }
}

impl Default for PayloadParams {
    fn default() -> Self {
        Self {
            mass: 0.1,
            cable_length: 1.0,
            inertial_mass: None,
        }
    }
}

impl Default for CableParams {
    fn default() -> Self {
        // ω_c h = 0.3 at 500 Hz: static stretch g_eff/ω_c² ≈ 0.49 mm (MuJoCo's rope limit: 0.4 mm)
        // and, critically damped, the reference's rebound ratio e⁻² ≈ 0.135.
        Self {
            natural_frequency: 150.0,
            damping_ratio: 1.0,
            rigid_below: 1e-3,
            transition_refinement: 8,
        }
    }
}

impl Default for RateControllerParams {
    fn default() -> Self {
        Self {
            kp: [0.15, 0.15, 0.05],
            ki: [0.2, 0.2, 0.05],
            kd: [1e-4, 1e-4, 0.0],
            integral_limit: [0.15, 0.15, 0.05],
            moment_limit: [2.0, 2.0, 1.0],
        }
    }
}

impl Default for ActuationParams {
    fn default() -> Self {
        Self {
            max_rates: [3.0, 3.0, 1.5],
            delay: 0.02,
        }
    }
}

impl Default for AeroParams {
    fn default() -> Self {
        Self {
            quad_drag_linear: 0.0,
            quad_drag_quadratic: 0.0,
            payload_drag_linear: 0.0,
            payload_drag_quadratic: 0.0,
            ground_effect: GroundEffect::Push {
                height: 0.5,
                gain: 1.0,
            },
            floor: true,
        }
    }
}

impl Default for IntegratorParams {
    fn default() -> Self {
        Self {
            dt: 0.002,
            substeps: 5,
            scheme: Scheme::Rk4,
        }
    }
}

fn check(
    cond: bool,
    field: &'static str,
    value: f64,
    allowed: &'static str,
) -> Result<(), ParamsError> {
    if cond && value.is_finite() {
        Ok(())
    } else {
        Err(ParamsError::OutOfRange {
            field,
            value,
            allowed,
        })
    }
}

fn check_all<const N: usize>(
    values: &[f64; N],
    field: &'static str,
    allowed: &'static str,
    pred: impl Fn(f64) -> bool,
) -> Result<(), ParamsError> {
    values
        .iter()
        .try_for_each(|&v| check(pred(v), field, v, allowed))
}

impl Params {
    /// Reads a preset from a TOML file; missing fields take their nominal defaults.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, ParamsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ParamsError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Parses and validates a TOML preset.
    pub fn from_toml_str(text: &str) -> Result<Self, ParamsError> {
        let params: Self = toml::from_str(text).map_err(|e| ParamsError::Parse {
            message: e.to_string(),
        })?;
        params.validate()?;
        Ok(params)
    }

    /// Refuses parameters outside physical sense or outside the integrator's stability region,
    /// naming the field and the allowed range.
    pub fn validate(&self) -> Result<(), ParamsError> {
        check(self.gravity >= 0.0, "gravity", self.gravity, ">= 0 m/s²")?;
        let q = &self.quad;
        check(q.mass > 0.0, "quad.mass", q.mass, "> 0 kg")?;
        if let Some(m) = q.inertial_mass {
            check(m > 0.0, "quad.inertial_mass", m, "> 0 kg")?;
        }
        check_all(&q.inertia_diag, "quad.inertia_diag", "> 0 kg·m²", |v| {
            v > 0.0
        })?;
        check_all(&q.inertia_offdiag, "quad.inertia_offdiag", "finite", |_| {
            true
        })?;
        check_all(&q.com_offset_body, "quad.com_offset_body", "finite", |_| {
            true
        })?;
        check_all(&q.hook_body, "quad.hook_body", "finite", |_| true)?;
        if self.inertia().cholesky().is_none() {
            return Err(ParamsError::OutOfRange {
                field: "quad.inertia_offdiag",
                value: q.inertia_offdiag[0],
                allowed: "an inertia tensor that is positive definite",
            });
        }
        let r = &self.rotors;
        for p in &r.positions_body {
            check_all(p, "rotors.positions_body", "finite", |_| true)?;
        }
        check_all(
            &r.yaw_moment_coeffs,
            "rotors.yaw_moment_coeffs",
            "finite",
            |_| true,
        )?;
        check_all(&r.thrust_gains, "rotors.thrust_gains", "> 0", |v| v > 0.0)?;
        check(
            r.max_thrust > 0.0,
            "rotors.max_thrust",
            r.max_thrust,
            "> 0 N",
        )?;
        check(r.tau_up >= 0.0, "rotors.tau_up", r.tau_up, ">= 0 s")?;
        check(r.tau_down >= 0.0, "rotors.tau_down", r.tau_down, ">= 0 s")?;
        let p = &self.payload;
        check(p.mass >= 0.0, "payload.mass", p.mass, ">= 0 kg")?;
        if let Some(m) = p.inertial_mass {
            check(m > 0.0, "payload.inertial_mass", m, "> 0 kg")?;
        }
        check(
            p.cable_length >= 0.0,
            "payload.cable_length",
            p.cable_length,
            ">= 0 m",
        )?;
        let c = &self.cable;
        check(
            c.natural_frequency > 0.0,
            "cable.natural_frequency",
            c.natural_frequency,
            "> 0 rad/s",
        )?;
        check(
            c.damping_ratio >= 0.0,
            "cable.damping_ratio",
            c.damping_ratio,
            ">= 0",
        )?;
        check(
            c.rigid_below >= 0.0,
            "cable.rigid_below",
            c.rigid_below,
            ">= 0 m",
        )?;
        check(
            (1..=64).contains(&c.transition_refinement),
            "cable.transition_refinement",
            f64::from(c.transition_refinement),
            "1 to 64",
        )?;
        let rc = &self.rate_controller;
        check_all(&rc.kp, "rate_controller.kp", ">= 0", |v| v >= 0.0)?;
        check_all(&rc.ki, "rate_controller.ki", ">= 0", |v| v >= 0.0)?;
        check_all(&rc.kd, "rate_controller.kd", ">= 0", |v| v >= 0.0)?;
        check_all(
            &rc.integral_limit,
            "rate_controller.integral_limit",
            ">= 0 N·m",
            |v| v >= 0.0,
        )?;
        check_all(
            &rc.moment_limit,
            "rate_controller.moment_limit",
            ">= 0 N·m",
            |v| v >= 0.0,
        )?;
        let a = &self.actuation;
        check_all(&a.max_rates, "actuation.max_rates", ">= 0 rad/s", |v| {
            v >= 0.0
        })?;
        check(
            a.delay >= 0.0 && a.delay <= 1.0,
            "actuation.delay",
            a.delay,
            "0 to 1 s",
        )?;
        self.validate_aero()?;
        self.validate_integrator()
    }

    fn validate_aero(&self) -> Result<(), ParamsError> {
        let ae = &self.aero;
        for (field, v) in [
            ("aero.quad_drag_linear", ae.quad_drag_linear),
            ("aero.quad_drag_quadratic", ae.quad_drag_quadratic),
            ("aero.payload_drag_linear", ae.payload_drag_linear),
            ("aero.payload_drag_quadratic", ae.payload_drag_quadratic),
        ] {
            check(v >= 0.0, field, v, ">= 0")?;
        }
        match ae.ground_effect {
            GroundEffect::Off => Ok(()),
            GroundEffect::Push { height, gain } => {
                check(height >= 0.0, "aero.ground_effect.height", height, ">= 0 m")?;
                check(gain >= 0.0, "aero.ground_effect.gain", gain, ">= 0 N/m")
            }
            GroundEffect::CheesemanBennett {
                rotor_radius,
                min_height,
                max_height,
            } => {
                check(
                    rotor_radius > 0.0,
                    "aero.ground_effect.rotor_radius",
                    rotor_radius,
                    "> 0 m",
                )?;
                check(
                    min_height > rotor_radius / 4.0,
                    "aero.ground_effect.min_height",
                    min_height,
                    "> rotor_radius / 4 (the multiplier is singular at z = R/4)",
                )?;
                check(
                    max_height >= min_height,
                    "aero.ground_effect.max_height",
                    max_height,
                    ">= min_height",
                )
            }
        }
    }

    fn validate_integrator(&self) -> Result<(), ParamsError> {
        let i = &self.integrator;
        check(
            i.dt > 0.0 && i.dt <= 0.05,
            "integrator.dt",
            i.dt,
            "0 to 0.05 s",
        )?;
        check(
            (1..=1000).contains(&i.substeps),
            "integrator.substeps",
            f64::from(i.substeps),
            "1 to 1000",
        )?;
        // Linear stability of the taut stretch mode x'' + 2ζωx' + ω²x = 0, with a margin.
        let zeta = self.cable.damping_ratio;
        let limit = match i.scheme {
            Scheme::SemiImplicitEuler => 2.0 * ((zeta * zeta + 1.0).sqrt() - zeta),
            Scheme::Rk4 => 2.5 / zeta.max(1.0),
        };
        let omega_h = self.cable.natural_frequency * i.dt;
        if omega_h >= 0.9 * limit {
            return Err(ParamsError::Unstable {
                omega_h,
                limit: 0.9 * limit,
            });
        }
        Ok(())
    }

    /// The inertia tensor about the centre of mass, body frame, kg·m².
    pub fn inertia(&self) -> Matrix3<f64> {
        let [ixx, iyy, izz] = self.quad.inertia_diag;
        let [ixy, ixz, iyz] = self.quad.inertia_offdiag;
        Matrix3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz)
    }

    /// The paper's f̄: the sum of the per-rotor limits, N.
    pub fn max_total_thrust(&self) -> f64 {
        4.0 * self.rotors.max_thrust
    }

    /// The quadrotor's own inertial mass, kg (`quad.inertial_mass`, else `quad.mass`).
    pub fn quad_inertial_mass(&self) -> f64 {
        self.quad.inertial_mass.unwrap_or(self.quad.mass)
    }

    /// The payload's inertial mass, kg (`payload.inertial_mass`, else `payload.mass`).
    pub fn payload_inertial_mass(&self) -> f64 {
        self.payload.inertial_mass.unwrap_or(self.payload.mass)
    }

    /// The weight the rotors must carry in hover, N: quadrotor and payload (free or rigid).
    pub fn hover_weight(&self) -> f64 {
        (self.quad.mass + self.payload.mass) * self.gravity
    }

    /// Whether the payload is simulated as a separate body on a cable (false: the no-payload
    /// quadrotor, payload point carried at the hook).
    pub fn has_free_payload(&self) -> bool {
        self.payload.mass > 0.0
            && self.payload.cable_length >= self.cable.rigid_below
            && self.payload.cable_length > 0.0
    }

    /// The input delay in whole substeps: `round(delay / dt)`, halves rounding up.
    pub fn delay_substeps(&self) -> usize {
        // The 1e-9 keeps exact halves (17 ms at 2 ms) from rounding down through representation error.
        let n = (self.actuation.delay / self.integrator.dt + 0.5 + 1e-9).floor();
        // Validated: delay <= 1 s and dt > 0, so n is finite and non-negative.
        n.max(0.0) as usize
    }

    /// Hook position relative to the centre of mass, body frame, m.
    pub fn hook_from_com_body(&self) -> Vector3<f64> {
        Vector3::from(self.quad.hook_body) - Vector3::from(self.quad.com_offset_body)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        Params::default().validate().expect("defaults are valid");
    }

    #[test]
    fn negative_mass_is_named() {
        let err = Params::from_toml_str("[quad]\nmass = -1.0\n").expect_err("must refuse");
        let msg = err.to_string();
        assert!(msg.contains("quad.mass") && msg.contains("> 0 kg"), "{msg}");
    }

    #[test]
    fn unknown_field_is_refused() {
        let err = Params::from_toml_str("[quad]\nmas = 1.0\n").expect_err("must refuse");
        assert!(err.to_string().contains("mas"), "{err}");
    }

    #[test]
    fn stiff_cable_is_refused_as_unstable() {
        let err =
            Params::from_toml_str("[cable]\nnatural_frequency = 2000.0\n").expect_err("refuse");
        assert!(matches!(err, ParamsError::Unstable { .. }), "{err}");
    }

    #[test]
    fn delay_quantisation_rounds_to_nearest_substep() {
        let mut p = Params::default();
        for (delay, n) in [
            (0.010, 5),
            (0.020, 10),
            (0.030, 15),
            (0.017, 9),
            (0.0169, 8),
            (0.0, 0),
        ] {
            p.actuation.delay = delay;
            assert_eq!(p.delay_substeps(), n, "delay {delay}");
        }
    }
}
