//! What happens after every substep: quaternion renormalisation, the rigidly carried payload,
//! floor contact and the health check.

use nalgebra::Vector3;

use super::dynamics::Model;
use super::state::{rotation_from_quaternion, State};

/// Contacts seen in one substep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Contacts {
    pub(crate) quad_on_floor: bool,
    pub(crate) payload_on_floor: bool,
}

/// Renormalises the attitude and, without a free payload, places the payload point at the hook.
#[inline(always)]
pub(crate) fn normalise(m: &Model, s: &mut State) {
    s.attitude *= 1.0 / s.attitude.norm();
    if m.payload.is_none() {
        let rot = rotation_from_quaternion(&s.attitude);
        let (pos, vel) = m.hook(s, rot.matrix());
        s.payload_pos_world = pos;
        s.payload_vel_world = vel;
    }
}

/// Plastic floor at z = 0. The quadrotor's downward velocity is removed (the caller is told);
/// a free payload that reaches the floor stops there (plastic and sticky) and may rest on it.
pub(crate) fn floor(m: &Model, s: &mut State) -> Contacts {
    let mut c = Contacts::default();
    if s.pos_world.z <= 0.0 {
        c.quad_on_floor = true;
        s.pos_world.z = 0.0;
        s.vel_world.z = s.vel_world.z.max(0.0);
    }
    if m.payload.is_some() && s.payload_pos_world.z <= 0.0 {
        c.payload_on_floor = true;
        s.payload_pos_world.z = 0.0;
        let vz = s.payload_vel_world.z.max(0.0);
        s.payload_vel_world = if vz > 0.0 {
            Vector3::new(0.0, 0.0, vz)
        } else {
            Vector3::zeros()
        };
    }
    c
}
