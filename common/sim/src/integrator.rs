//! One substep of the mechanical state under held inputs.

use nalgebra::{Quaternion, UnitQuaternion};

use super::dynamics::{derivative, derivative_with_cable, Inputs, Model};
use super::params::Scheme;
use super::payload::CableState;
use super::state::{State, StateDot};

/// Advances `s` by `h` with the chosen scheme (the quaternion is renormalised afterwards by
/// [`super::post_step`]). `cable` is the cable's condition in `s`, which the caller usually
/// knows from the previous substep.
#[inline(always)]
pub(crate) fn integrate(
    scheme: Scheme,
    m: &Model,
    s: &State,
    cable: Option<CableState>,
    u: &Inputs,
    h: f64,
) -> State {
    match scheme {
        Scheme::Rk4 => rk4(m, s, cable, u, h),
        Scheme::SemiImplicitEuler => semi_implicit_euler(m, s, cable, u, h),
    }
}

#[inline(always)]
fn rk4(m: &Model, s: &State, cable: Option<CableState>, u: &Inputs, h: f64) -> State {
    let k1 = derivative_with_cable(m, s, u, cable);
    let k2 = derivative(m, &s.advanced(&k1, 0.5 * h), u);
    let k3 = derivative(m, &s.advanced(&k2, 0.5 * h), u);
    let k4 = derivative(m, &s.advanced(&k3, h), u);
    s.advanced(&StateDot::rk4_average(&k1, &k2, &k3, &k4), h)
}

/// v ← v + h a(x); x ← x + h v_new; Ω ← Ω + h Ω̇; q ← q ⊗ Exp(h Ω_new).
#[inline(always)]
fn semi_implicit_euler(
    m: &Model,
    s: &State,
    cable: Option<CableState>,
    u: &Inputs,
    h: f64,
) -> State {
    let d = derivative_with_cable(m, s, u, cable);
    let vel_world = s.vel_world + d.acc_world * h;
    let payload_vel_world = s.payload_vel_world + d.payload_acc_world * h;
    let omega_body = s.omega_body + d.omega_dot_body * h;
    let rotvec = omega_body * h;
    let exp = UnitQuaternion::from_scaled_axis(rotvec).into_inner();
    let attitude: Quaternion<f64> = s.attitude * exp;
    State {
        pos_world: s.pos_world + vel_world * h,
        vel_world,
        attitude,
        omega_body,
        payload_pos_world: s.payload_pos_world + payload_vel_world * h,
        payload_vel_world,
    }
}
