//! Scripted controllers that speak the same CTBR command as the policy: used by the demo
//! flight, by tests that check the actuation conventions, and as baselines.

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::{ctbr_thrust_action, Command, Params, State};

/// A geometric position controller (Lee et al. style) for the quadrotor's centre of mass that
/// outputs normalised CTBR actions: a PD on position with gravity feed-forward for the total
/// mass sets the thrust direction; the attitude error on SO(3) sets body-rate set-points.
#[derive(Debug, Clone, PartialEq)]
pub struct HoverController {
    /// Position gain, 1/s².
    pub kp: f64,
    /// Velocity gain, 1/s.
    pub kd: f64,
    /// Attitude gain: body-rate set-point per radian of attitude error, 1/s.
    pub k_att: f64,
    /// Mass whose weight the thrust must carry (quadrotor plus payload), kg.
    pub mass: f64,
}

impl HoverController {
    /// Gains that hold hover steadily for the nominal airframe, carrying `mass` kg in total.
    pub fn new(mass: f64) -> Self {
        Self {
            kp: 4.0,
            kd: 3.0,
            k_att: 8.0,
            mass,
        }
    }

    /// The CTBR command that drives the centre of mass to `target_world` (at rest, yaw 0).
    pub fn command(&self, p: &Params, s: &State, target_world: &Vector3<f64>) -> Command {
        let acc = (target_world - s.pos_world) * self.kp - s.vel_world * self.kd
            + Vector3::new(0.0, 0.0, p.gravity);
        let force = acc * self.mass;
        let rot = s.rotation();
        let body_z = rot.matrix().column(2).into_owned();
        let thrust = force.dot(&body_z).max(0.0);
        let z_des = force.try_normalize(1e-9).unwrap_or_else(Vector3::z);
        let y_des = z_des
            .cross(&Vector3::x())
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::y);
        let x_des = y_des.cross(&z_des);
        let r_des = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_des, y_des, z_des]));
        let e = (r_des.transpose() * rot).matrix() - (rot.transpose() * r_des).matrix();
        let e_rot = 0.5 * Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        let rates = -e_rot * self.k_att;
        let r = &p.actuation.max_rates;
        let norm = |v: f64, m: f64| {
            if m > 0.0 {
                (v / m).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        Command::Ctbr([
            ctbr_thrust_action(p, thrust).clamp(-1.0, 1.0),
            norm(rates.x, r[0]),
            norm(rates.y, r[1]),
            norm(rates.z, r[2]),
        ])
    }
}
