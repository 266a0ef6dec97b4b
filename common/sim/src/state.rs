//! The rigid-body state and its time derivative.

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Mechanical state of the quadrotor and payload, f64, world frame z up.
///
/// The layout is the same with and without a payload: in the no-payload configuration the
/// payload point is the hook, carried rigidly by the quadrotor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// Quadrotor centre-of-mass position, world frame, m.
    pub pos_world: Vector3<f64>,
    /// Quadrotor centre-of-mass velocity, world frame, m/s.
    pub vel_world: Vector3<f64>,
    /// Attitude, body to world. Stored as a quaternion kept at unit norm by renormalisation
    /// after every substep.
    pub attitude: Quaternion<f64>,
    /// Body angular velocity Ω, body frame, rad/s.
    pub omega_body: Vector3<f64>,
    /// Payload position, world frame, m.
    pub payload_pos_world: Vector3<f64>,
    /// Payload velocity, world frame, m/s.
    pub payload_vel_world: Vector3<f64>,
}

impl Default for State {
    fn default() -> Self {
        Self {
            pos_world: Vector3::zeros(),
            vel_world: Vector3::zeros(),
            attitude: Quaternion::identity(),
            omega_body: Vector3::zeros(),
            payload_pos_world: Vector3::zeros(),
            payload_vel_world: Vector3::zeros(),
        }
    }
}

impl State {
    /// A quadrotor at rest at `pos_world`, level, with the payload hanging `drop` metres below
    /// the centre of mass (the hook offset is the caller's business).
    pub fn at_rest(pos_world: Vector3<f64>, drop: f64) -> Self {
        Self {
            pos_world,
            payload_pos_world: pos_world - Vector3::new(0.0, 0.0, drop),
            ..Self::default()
        }
    }

    /// Attitude as a unit quaternion.
    pub fn unit_attitude(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::new_normalize(self.attitude)
    }

    /// Rotation matrix R (body to world).
    pub fn rotation(&self) -> Rotation3<f64> {
        rotation_from_quaternion(&self.attitude)
    }

    /// Sets the attitude from a unit quaternion.
    pub fn set_attitude(&mut self, attitude: UnitQuaternion<f64>) {
        self.attitude = attitude.into_inner();
    }

    /// The first component that is not finite, if any.
    #[must_use]
    pub fn first_non_finite(&self) -> Option<&'static str> {
        // Fast path: a NaN or infinity anywhere makes the sum non-finite (inf − inf is NaN).
        let sum = self.pos_world.sum()
            + self.vel_world.sum()
            + self.attitude.coords.sum()
            + self.omega_body.sum()
            + self.payload_pos_world.sum()
            + self.payload_vel_world.sum();
        if sum.is_finite() {
            return None;
        }
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if !finite(&self.pos_world) {
            Some("quadrotor position")
        } else if !finite(&self.vel_world) {
            Some("quadrotor velocity")
        } else if !self.attitude.coords.iter().all(|x| x.is_finite()) {
            Some("attitude")
        } else if !finite(&self.omega_body) {
            Some("body rate")
        } else if !finite(&self.payload_pos_world) {
            Some("payload position")
        } else if !finite(&self.payload_vel_world) {
            Some("payload velocity")
        } else {
            None
        }
    }
}

/// Rotation matrix of a quaternion that need not be exactly unit (RK4 stage states): the
/// rotation of q/|q|, computed with one division and no square root.
#[inline]
pub(crate) fn rotation_from_quaternion(q: &Quaternion<f64>) -> Rotation3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let s = 2.0 / (w * w + x * x + y * y + z * z);
    let (xx, yy, zz) = (s * x * x, s * y * y, s * z * z);
    let (xy, xz, yz) = (s * x * y, s * x * z, s * y * z);
    let (wx, wy, wz) = (s * w * x, s * w * y, s * w * z);
    Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0 - (yy + zz),
        xy - wz,
        xz + wy,
        xy + wz,
        1.0 - (xx + zz),
        yz - wx,
        xz - wy,
        yz + wx,
        1.0 - (xx + yy),
    ))
}

/// Third column of [`rotation_from_quaternion`]: the body z axis in the world frame.
#[inline]
pub(crate) fn body_z_from_quaternion(q: &Quaternion<f64>) -> Vector3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let s = 2.0 / (w * w + x * x + y * y + z * z);
    Vector3::new(
        s * (x * z + w * y),
        s * (y * z - w * x),
        1.0 - s * (x * x + y * y),
    )
}

/// Time derivative of [`State`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StateDot {
    pub(crate) vel_world: Vector3<f64>,
    pub(crate) acc_world: Vector3<f64>,
    pub(crate) attitude_dot: Quaternion<f64>,
    pub(crate) omega_dot_body: Vector3<f64>,
    pub(crate) payload_vel_world: Vector3<f64>,
    pub(crate) payload_acc_world: Vector3<f64>,
}

impl State {
    /// `self + h·d`, the RK4 stage combination.
    #[inline]
    pub(crate) fn advanced(&self, d: &StateDot, h: f64) -> Self {
        Self {
            pos_world: self.pos_world + d.vel_world * h,
            vel_world: self.vel_world + d.acc_world * h,
            attitude: self.attitude + d.attitude_dot * h,
            omega_body: self.omega_body + d.omega_dot_body * h,
            payload_pos_world: self.payload_pos_world + d.payload_vel_world * h,
            payload_vel_world: self.payload_vel_world + d.payload_acc_world * h,
        }
    }
}

impl StateDot {
    /// (k1 + 2 k2 + 2 k3 + k4) / 6.
    #[inline]
    pub(crate) fn rk4_average(k1: &Self, k2: &Self, k3: &Self, k4: &Self) -> Self {
        // Multiplications, not divisions by 6: 19 divisions per substep are measurable.
        const SIXTH: f64 = 1.0 / 6.0;
        let avg3 = |a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, d: Vector3<f64>| {
            (a + (b + c) * 2.0 + d) * SIXTH
        };
        Self {
            vel_world: avg3(k1.vel_world, k2.vel_world, k3.vel_world, k4.vel_world),
            acc_world: avg3(k1.acc_world, k2.acc_world, k3.acc_world, k4.acc_world),
            attitude_dot: Quaternion::from(
                (k1.attitude_dot.coords
                    + (k2.attitude_dot.coords + k3.attitude_dot.coords) * 2.0
                    + k4.attitude_dot.coords)
                    * SIXTH,
            ),
            omega_dot_body: avg3(
                k1.omega_dot_body,
                k2.omega_dot_body,
                k3.omega_dot_body,
                k4.omega_dot_body,
            ),
            payload_vel_world: avg3(
                k1.payload_vel_world,
                k2.payload_vel_world,
                k3.payload_vel_world,
                k4.payload_vel_world,
            ),
            payload_acc_world: avg3(
                k1.payload_acc_world,
                k2.payload_acc_world,
                k3.payload_acc_world,
                k4.payload_acc_world,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_matches_nalgebra_for_non_unit_quaternions() {
        let q = Quaternion::new(0.9, -0.3, 0.2, 0.4) * 1.7;
        let ours = rotation_from_quaternion(&q);
        let reference = UnitQuaternion::new_normalize(q).to_rotation_matrix();
        assert!((ours.matrix() - reference.matrix()).norm() < 1e-15);
        assert!((body_z_from_quaternion(&q) - reference.matrix().column(2)).norm() < 1e-15);
    }
}
