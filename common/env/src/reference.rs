//! Reference trajectories (paper, "Reference Trajectory Generation").
//!
//! The payload reference is, per axis, `x_i(t) = o_i + w(t) A_i (1 − cos(ω_i t + φ_i))` with a
//! smooth window `w` that is 0 in the hover segments and 1 in the middle. Its derivatives are
//! exact up to the fourth (snap), window derivatives included. The cable direction follows from
//! the payload's required force, `T_P = −m_P (a_P + g e₃)`, `q = T_P/‖T_P‖` (m_P cancels), with
//! q̇ and q̈ from the quotient rule, and the quadrotor reference is `x_Q = x_P − l q`.
//!
//! A trajectory is a small record ([`Trajectory`]) drawn from a seeded generator, so a held-out
//! set is named by its seed ([`held_out_set`]).

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::{TaskConfig, TaskKind};

/// One trajectory of the family: everything needed to evaluate it at any time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Trajectory {
    /// Per-axis amplitude A_i, m (after the speed cap).
    pub amplitude: [f64; 3],
    /// Per-axis angular frequency ω_i = 2π f_i, rad/s.
    pub angular_frequency: [f64; 3],
    /// Per-axis phase φ_i, rad.
    pub phase: [f64; 3],
    /// Offset of the whole reference, m.
    pub offset: [f64; 3],
    /// Start of the motion t_s, s.
    pub t_start: f64,
    /// End of the motion t_e, s.
    pub t_end: f64,
    /// Ramp duration Δ, s.
    pub ramp: f64,
    /// The reference quirk: zero derivatives and cable direction in the hover segments.
    pub hover_zero_derivatives: bool,
    /// The reference quirk: acceleration, jerk and snap without the window's ẅ and w⃛ terms
    /// ([`TaskConfig::omit_window_curvature`]). Absent (false) in files written before it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub omit_window_curvature: bool,
}

/// The payload reference and its time derivatives at one instant (world frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PayloadReference {
    /// Position, m.
    pub pos: Vector3<f64>,
    /// Velocity, m/s.
    pub vel: Vector3<f64>,
    /// Acceleration, m/s².
    pub acc: Vector3<f64>,
    /// Jerk, m/s³.
    pub jerk: Vector3<f64>,
    /// Snap, m/s⁴.
    pub snap: Vector3<f64>,
}

/// The full reference at one instant, for a cable of length l.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePoint {
    /// Payload position x_P^d, m.
    pub x_p: Vector3<f64>,
    /// Payload velocity v_P^d, m/s.
    pub v_p: Vector3<f64>,
    /// Payload acceleration a_P^d, m/s².
    pub a_p: Vector3<f64>,
    /// Cable direction q^d (unit, from quadrotor to payload; −e₃ in hover).
    pub q: Vector3<f64>,
    /// q̇^d, 1/s.
    pub q_dot: Vector3<f64>,
    /// q̈^d, 1/s².
    pub q_ddot: Vector3<f64>,
    /// Quadrotor position x_Q^d = x_P^d − l q^d, m.
    pub x_q: Vector3<f64>,
    /// Quadrotor velocity v_Q^d = v_P^d − l q̇^d, m/s.
    pub v_q: Vector3<f64>,
    /// Quadrotor acceleration a_Q^d = a_P^d − l q̈^d, m/s².
    pub a_q: Vector3<f64>,
}

/// A smoothstep 3s² − 2s³ of `s = (t − t0)/Δ` clamped to [0, 1], and its first four time
/// derivatives; `sign` = −1 gives the falling step in `s = (t0 − t)/Δ`.
#[inline]
fn smoothstep(t: f64, t0: f64, ramp: f64, sign: f64) -> [f64; 5] {
    let s = sign * (t - t0) / ramp;
    if s <= 0.0 {
        [0.0; 5]
    } else if s >= 1.0 {
        [1.0, 0.0, 0.0, 0.0, 0.0]
    } else {
        let d = sign / ramp;
        [
            s * s * (3.0 - 2.0 * s),
            6.0 * s * (1.0 - s) * d,
            (6.0 - 12.0 * s) * d * d,
            -12.0 * d * d * d,
            0.0,
        ]
    }
}

impl Trajectory {
    /// A trajectory that holds `point` (the hover task).
    pub fn hover(point: [f64; 3], horizon: f64) -> Self {
        Self {
            amplitude: [0.0; 3],
            angular_frequency: [0.0; 3],
            phase: [0.0; 3],
            offset: point,
            t_start: 0.0,
            t_end: horizon,
            ramp: 1.0,
            hover_zero_derivatives: false,
            omit_window_curvature: false,
        }
    }

    /// Refuses a trajectory that cannot be evaluated (one read from a file): every number
    /// finite, amplitudes and offsets within 1 km, frequencies within 1000 rad/s and a positive
    /// ramp (a short episode's motion may start after it ends: it is all hover).
    pub fn check(&self) -> Result<(), String> {
        let all = self
            .amplitude
            .iter()
            .chain(&self.angular_frequency)
            .chain(&self.phase)
            .chain(&self.offset)
            .chain([&self.t_start, &self.t_end, &self.ramp]);
        if let Some(x) = all.clone().find(|x| !x.is_finite()) {
            return Err(format!("a number that is not finite ({x})"));
        }
        if let Some(x) = self
            .amplitude
            .iter()
            .chain(&self.offset)
            .find(|x| x.abs() > 1000.0)
        {
            return Err(format!("an amplitude or offset of {x} m, at most 1000 m"));
        }
        if let Some(w) = self.angular_frequency.iter().find(|w| w.abs() > 1000.0) {
            return Err(format!(
                "an angular frequency of {w} rad/s, at most 1000 in size"
            ));
        }
        if self.ramp <= 0.0 {
            return Err(format!("ramp {} s: a positive ramp", self.ramp));
        }
        Ok(())
    }

    /// Draws a trajectory of `task`'s family for an episode of `horizon` seconds.
    pub fn sample<R: Rng + ?Sized>(task: &TaskConfig, horizon: f64, rng: &mut R) -> Self {
        let mut amplitude = [0.0; 3];
        let mut angular_frequency = [0.0; 3];
        let mut phase = [0.0; 3];
        for i in 0..3 {
            amplitude[i] = task.amplitude[i].at(rng.random());
            angular_frequency[i] = std::f64::consts::TAU * task.frequency_hz[i].at(rng.random());
            phase[i] = task.phases[rng.random_range(0..task.phases.len())];
        }
        let offset = [
            task.offset[0].at(rng.random()),
            task.offset[1].at(rng.random()),
            task.offset[2].at(rng.random()),
        ];
        if task.kind == TaskKind::Hover {
            amplitude = [0.0; 3];
            angular_frequency = [0.0; 3];
        }
        // The cap on the nominal peak speed |A_i ω_i|, applied by dividing (the reference code
        // multiplies, which would make fast draws faster).
        let peak = (0..3)
            .map(|i| (amplitude[i] * angular_frequency[i]).abs())
            .fold(0.0, f64::max);
        if peak > task.max_speed {
            let k = task.max_speed / peak;
            amplitude.iter_mut().for_each(|a| *a *= k);
        }
        Self {
            amplitude,
            angular_frequency,
            phase,
            offset,
            t_start: task.hover_start,
            t_end: horizon - task.hover_end,
            ramp: task.ramp,
            hover_zero_derivatives: task.hover_zero_derivatives,
            omit_window_curvature: task.omit_window_curvature,
        }
    }

    /// The window w(t) and its first four derivatives: the product of a rising smoothstep at
    /// t_s and a falling one at t_e, which is the paper's piecewise w whenever
    /// t_s + Δ ≤ t_e − Δ and stays C¹ when an episode is too short for that.
    #[inline]
    pub fn window(&self, t: f64) -> [f64; 5] {
        let u = smoothstep(t, self.t_start, self.ramp, 1.0);
        let v = smoothstep(t, self.t_end, self.ramp, -1.0);
        [
            u[0] * v[0],
            u[1] * v[0] + u[0] * v[1],
            u[2] * v[0] + 2.0 * u[1] * v[1] + u[0] * v[2],
            u[3] * v[0] + 3.0 * (u[2] * v[1] + u[1] * v[2]) + u[0] * v[3],
            u[4] * v[0] + 4.0 * (u[3] * v[1] + u[1] * v[3]) + 6.0 * u[2] * v[2] + u[0] * v[4],
        ]
    }

    /// Whether `t` lies in a hover segment (w = 0).
    pub fn in_hover(&self, t: f64) -> bool {
        t <= self.t_start || t >= self.t_end
    }

    /// The payload reference at time `t` (exact derivatives, see the module docs, unless
    /// [`Self::omit_window_curvature`]).
    #[inline]
    pub fn payload(&self, t: f64) -> PayloadReference {
        let w = self.window(t);
        let mut r = PayloadReference {
            pos: Vector3::from(self.offset),
            vel: Vector3::zeros(),
            acc: Vector3::zeros(),
            jerk: Vector3::zeros(),
            snap: Vector3::zeros(),
        };
        if w == [0.0; 5] {
            return r;
        }
        // The window's curvature terms, or none under the reference quirk.
        let (w2, w3, w4) = if self.omit_window_curvature {
            (0.0, 0.0, 0.0)
        } else {
            (w[2], w[3], w[4])
        };
        for i in 0..3 {
            let a = self.amplitude[i];
            let om = self.angular_frequency[i];
            let (s, c) = (om * t + self.phase[i]).sin_cos();
            // P = A(1 − cos θ) and its derivatives.
            let p = [
                a * (1.0 - c),
                a * om * s,
                a * om * om * c,
                -a * om * om * om * s,
                -a * om * om * om * om * c,
            ];
            r.pos[i] += w[0] * p[0];
            r.vel[i] = w[1] * p[0] + w[0] * p[1];
            r.acc[i] = w2 * p[0] + 2.0 * w[1] * p[1] + w[0] * p[2];
            r.jerk[i] = w3 * p[0] + 3.0 * (w2 * p[1] + w[1] * p[2]) + w[0] * p[3];
            r.snap[i] = w4 * p[0] + 4.0 * (w3 * p[1] + w[1] * p[3]) + 6.0 * w2 * p[2] + w[0] * p[4];
        }
        r
    }

    /// The full reference at time `t` for gravity `g` and cable length `l`.
    #[inline]
    pub fn point(&self, t: f64, g: f64, l: f64) -> ReferencePoint {
        let p = self.payload(t);
        if self.hover_zero_derivatives && self.in_hover(t) {
            // The reference quirk: q = q̇ = 0, so x_Q^d = x_P^d.
            let z = Vector3::zeros();
            return ReferencePoint {
                x_p: p.pos,
                v_p: z,
                a_p: z,
                q: z,
                q_dot: z,
                q_ddot: z,
                x_q: p.pos,
                v_q: z,
                a_q: z,
            };
        }
        let (q, q_dot, q_ddot) = cable_direction(&p.acc, &p.jerk, &p.snap, g);
        ReferencePoint {
            x_p: p.pos,
            v_p: p.vel,
            a_p: p.acc,
            q,
            q_dot,
            q_ddot,
            x_q: p.pos - q * l,
            v_q: p.vel - q_dot * l,
            a_q: p.acc - q_ddot * l,
        }
    }
}

/// q = −u/‖u‖ with u = a + g e₃ (the direction of T_P = −m_P u), and its first two derivatives
/// from u̇ = jerk, ü = snap.
#[inline]
pub fn cable_direction(
    acc: &Vector3<f64>,
    jerk: &Vector3<f64>,
    snap: &Vector3<f64>,
    g: f64,
) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let u = acc + Vector3::new(0.0, 0.0, g);
    let r = u.norm();
    if r < 1e-9 {
        // Free fall: the cable carries nothing and has no direction; report hanging.
        return (-Vector3::z(), Vector3::zeros(), Vector3::zeros());
    }
    let n = u / r;
    let n_dot = (jerk - n * n.dot(jerk)) / r;
    let n_ddot = (snap - n * n.dot(snap) - n * n_dot.dot(jerk) - n_dot * (2.0 * n.dot(jerk))) / r;
    (-n, -n_dot, -n_ddot)
}

/// A named, reproducible set of `count` trajectories: the same `(task, horizon, seed)` always
/// gives the same list. Evaluators use seeds disjoint from training's (training draws from
/// per-environment streams of the training seed; see [`crate::Env::new`]).
pub fn held_out_set(task: &TaskConfig, horizon: f64, seed: u64, count: usize) -> Vec<Trajectory> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| Trajectory::sample(task, horizon, &mut rng))
        .collect()
}
