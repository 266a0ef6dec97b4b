//! The continuous-time model: a pure derivative of the mechanical state under inputs that are
//! held constant over one substep.

use nalgebra::{Matrix3, Quaternion, Vector3};

use super::params::Params;
use super::payload::{Cable, CableState};
use super::state::{body_z_from_quaternion, rotation_from_quaternion, State, StateDot};

/// Constants derived once from [`Params`], in the form the derivative uses.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Model {
    /// Translational (inertial) mass of the quadrotor body; includes the payload when it is
    /// carried rigidly.
    pub(crate) mass_quad: f64,
    pub(crate) inv_mass_quad: f64,
    /// Weight of the quadrotor body (with a rigidly carried payload), N.
    pub(crate) weight_quad: f64,
    /// The free payload's acceleration under its weight, m/s² (`g` unless its inertial mass
    /// differs from its gravitational mass).
    pub(crate) payload_gravity: f64,
    pub(crate) inertia: Matrix3<f64>,
    pub(crate) inertia_inv: Matrix3<f64>,
    /// The free payload's inverse mass (1/kg) and its cable; `None` for the no-payload
    /// quadrotor.
    pub(crate) payload: Option<(f64, Cable)>,
    pub(crate) hook_body: Vector3<f64>,
    /// Whether the hook is away from the centre of mass (otherwise the cable exerts no torque).
    pub(crate) hook_offset: bool,
    /// Rotor hub positions relative to the centre of mass, body frame.
    pub(crate) rotor_arms_body: [Vector3<f64>; 4],
    pub(crate) yaw_coeffs: [f64; 4],
    pub(crate) thrust_gains: [f64; 4],
    pub(crate) quad_drag: (f64, f64),
    pub(crate) payload_drag: (f64, f64),
}

/// Inputs held constant over a substep.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Inputs {
    /// Collective thrust along body z, N.
    pub(crate) thrust: f64,
    /// Rotor moment about the centre of mass, body frame, N·m.
    pub(crate) moment_body: Vector3<f64>,
    /// External force on the quadrotor (disturbance, ground push), world frame, N.
    pub(crate) force_world: Vector3<f64>,
    /// External torque on the quadrotor, body frame, N·m.
    pub(crate) torque_body: Vector3<f64>,
}

impl Model {
    pub(crate) fn new(p: &Params) -> Self {
        let inertia = p.inertia();
        // Validated positive definite, so the inverse exists.
        let inertia_inv = inertia.try_inverse().unwrap_or_else(Matrix3::identity);
        let com = Vector3::from(p.quad.com_offset_body);
        let (quad_inertial, payload_inertial) = (p.quad_inertial_mass(), p.payload_inertial_mass());
        let payload = p.has_free_payload().then(|| {
            // The cable's stiffness and damping follow the inertial reduced mass, so its
            // stretch mode keeps its frequency whatever the weights are.
            let cable = Cable::new(
                quad_inertial,
                payload_inertial,
                p.payload.cable_length,
                p.cable.natural_frequency,
                p.cable.damping_ratio,
            );
            (1.0 / payload_inertial, cable)
        });
        let (mass_quad, weight_mass_quad) = if payload.is_some() {
            (quad_inertial, p.quad.mass)
        } else {
            (
                quad_inertial + payload_inertial,
                p.quad.mass + p.payload.mass,
            )
        };
        let payload_gravity = match p.payload.inertial_mass {
            Some(m) => p.gravity * p.payload.mass / m,
            None => p.gravity,
        };
        Self {
            mass_quad,
            inv_mass_quad: 1.0 / mass_quad,
            weight_quad: weight_mass_quad * p.gravity,
            payload_gravity,
            inertia,
            inertia_inv,
            payload,
            hook_body: p.hook_from_com_body(),
            hook_offset: p.hook_from_com_body() != Vector3::zeros(),
            rotor_arms_body: p.rotors.positions_body.map(|r| Vector3::from(r) - com),
            yaw_coeffs: p.rotors.yaw_moment_coeffs,
            thrust_gains: p.rotors.thrust_gains,
            quad_drag: (p.aero.quad_drag_linear, p.aero.quad_drag_quadratic),
            payload_drag: (p.aero.payload_drag_linear, p.aero.payload_drag_quadratic),
        }
    }

    /// Collective thrust (N) and rotor moment about the centre of mass (body frame, N·m) for the
    /// actual rotor thrusts `f` (before the per-rotor gains).
    pub(crate) fn rotor_wrench(&self, f: &[f64; 4]) -> (f64, Vector3<f64>) {
        let mut thrust = 0.0;
        let mut moment = Vector3::zeros();
        for (i, &fc) in f.iter().enumerate() {
            let fi = self.thrust_gains[i] * fc;
            let arm = &self.rotor_arms_body[i];
            thrust += fi;
            // arm × (0, 0, fi) + κ fi e3
            moment += Vector3::new(arm.y * fi, -arm.x * fi, self.yaw_coeffs[i] * fi);
        }
        (thrust, moment)
    }

    /// Hook position and velocity, world frame.
    #[inline]
    pub(crate) fn hook(&self, s: &State, rot: &Matrix3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let pos = s.pos_world + rot * self.hook_body;
        let vel = s.vel_world + rot * s.omega_body.cross(&self.hook_body);
        (pos, vel)
    }

    /// Hook position and velocity, computing the rotation only when the hook is offset.
    #[inline(always)]
    fn hook_of(&self, s: &State) -> (Vector3<f64>, Vector3<f64>) {
        if self.hook_offset {
            self.hook(s, rotation_from_quaternion(&s.attitude).matrix())
        } else {
            (s.pos_world, s.vel_world)
        }
    }

    /// The cable's condition in state `s` (`None` without a free payload).
    #[inline(always)]
    pub(crate) fn cable_state(&self, s: &State) -> Option<CableState> {
        let (_, cable) = self.payload.as_ref()?;
        let (hp, hv) = self.hook_of(s);
        Some(cable.evaluate(&hp, &hv, &s.payload_pos_world, &s.payload_vel_world))
    }
}

#[inline]
fn drag(v: &Vector3<f64>, (lin, quad): (f64, f64)) -> Vector3<f64> {
    if lin == 0.0 && quad == 0.0 {
        return Vector3::zeros();
    }
    -v * (lin + quad * v.norm())
}

/// ẋ = f(x, u): Newton–Euler for the quadrotor, the payload and the cable between them.
#[inline(always)]
pub(crate) fn derivative(m: &Model, s: &State, u: &Inputs) -> StateDot {
    if m.hook_offset {
        // One rotation serves the hook kinematics, the cable torque and the thrust direction.
        let rot = rotation_from_quaternion(&s.attitude);
        let cable = m.payload.as_ref().map(|(_, c)| {
            let (hp, hv) = m.hook(s, rot.matrix());
            c.evaluate(&hp, &hv, &s.payload_pos_world, &s.payload_vel_world)
        });
        derivative_full(m, s, u, cable, Some(rot.matrix()))
    } else {
        derivative_full(m, s, u, m.cable_state(s), None)
    }
}

/// [`derivative`] with the cable's condition in `s` already known (`None` without payload).
#[inline(always)]
pub(crate) fn derivative_with_cable(
    m: &Model,
    s: &State,
    u: &Inputs,
    cable: Option<CableState>,
) -> StateDot {
    if m.hook_offset {
        let rot = rotation_from_quaternion(&s.attitude);
        derivative_full(m, s, u, cable, Some(rot.matrix()))
    } else {
        derivative_full(m, s, u, cable, None)
    }
}

/// The derivative given the cable's condition and, when the hook is offset, the rotation.
#[inline(always)]
fn derivative_full(
    m: &Model,
    s: &State,
    u: &Inputs,
    cable: Option<CableState>,
    rot: Option<&Matrix3<f64>>,
) -> StateDot {
    let e3 = Vector3::z();
    let body_z = match rot {
        Some(r) => r.column(2).into_owned(),
        None => body_z_from_quaternion(&s.attitude),
    };
    let mut force =
        body_z * u.thrust - e3 * m.weight_quad + u.force_world + drag(&s.vel_world, m.quad_drag);
    let mut moment = u.moment_body + u.torque_body;
    let (payload_vel_world, payload_acc_world) = match (&m.payload, cable) {
        (Some((inv_mass_p, _)), Some(c)) => {
            let pull = c.direction_world * c.tension;
            force -= pull;
            if let Some(r) = rot {
                moment -= m.hook_body.cross(&(r.transpose() * pull));
            }
            let acc = (pull + drag(&s.payload_vel_world, m.payload_drag)) * *inv_mass_p
                - e3 * m.payload_gravity;
            (s.payload_vel_world, acc)
        }
        // Carried rigidly: overwritten from the hook after the substep.
        _ => (Vector3::zeros(), Vector3::zeros()),
    };
    let omega = &s.omega_body;
    let omega_dot_body = m.inertia_inv * (moment - omega.cross(&(m.inertia * omega)));
    let attitude_dot = s.attitude * Quaternion::from_parts(0.0, *omega) * 0.5;
    StateDot {
        vel_world: s.vel_world,
        acc_world: force * m.inv_mass_quad,
        attitude_dot,
        omega_dot_body,
        payload_vel_world,
        payload_acc_world,
    }
}
