//! From the policy's action to the simulator's command: clip, optional Butterworth filter,
//! delay, and (for the 3-D tvec action) the reference code's attitude/rate cascade and mixer.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::Rng;

use super::config::{DelayModel, Range, TvecConfig};
use roverfly_sim::{DelayLine, Mixer};

/// Longest action vector.
pub const MAX_ACTION_DIM: usize = 4;

/// An action padded to four entries.
pub type ActionVec = [f64; MAX_ACTION_DIM];

/// Second-order Butterworth low-pass, direct form I, one channel per action entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Butterworth {
    b: [f64; 3],
    a: [f64; 3],
    x: [ActionVec; 2],
    y: [ActionVec; 2],
}

impl Butterworth {
    /// Cut-off `fc` Hz at sample rate `fs` Hz (bilinear transform with pre-warping, as SciPy's
    /// `butter(2, fc, fs=fs)`).
    pub fn new(fc: f64, fs: f64) -> Self {
        let k = (std::f64::consts::PI * fc / fs).tan();
        let k2 = k * k;
        let s2 = std::f64::consts::SQRT_2 * k;
        let norm = 1.0 / (1.0 + s2 + k2);
        let b0 = k2 * norm;
        Self {
            b: [b0, 2.0 * b0, b0],
            a: [1.0, 2.0 * (k2 - 1.0) * norm, (1.0 - s2 + k2) * norm],
            x: [[0.0; MAX_ACTION_DIM]; 2],
            y: [[0.0; MAX_ACTION_DIM]; 2],
        }
    }

    /// Numerator and denominator coefficients (b, a), a₀ = 1.
    pub fn coefficients(&self) -> ([f64; 3], [f64; 3]) {
        (self.b, self.a)
    }

    /// Sets the filter at rest at `value` (zero: the reference's start-up ramp from 0).
    pub fn reset(&mut self, value: &ActionVec) {
        self.x = [*value; 2];
        self.y = [*value; 2];
    }

    /// Filters one sample.
    #[inline]
    pub fn apply(&mut self, input: &ActionVec) -> ActionVec {
        let mut out = [0.0; MAX_ACTION_DIM];
        for i in 0..MAX_ACTION_DIM {
            out[i] = self.b[0] * input[i] + self.b[1] * self.x[0][i] + self.b[2] * self.x[1][i]
                - self.a[1] * self.y[0][i]
                - self.a[2] * self.y[1][i];
        }
        self.x[1] = self.x[0];
        self.x[0] = *input;
        self.y[1] = self.y[0];
        self.y[0] = out;
        out
    }
}

/// The reference code's delay queue (`docs/reference-profile.md`): four entries of (time
/// written, action); at each substep the head is popped and used once it is at least `d` old
/// (then a new `d` is drawn), and used unpopped otherwise.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceQueue {
    entries: VecDeque<(u64, ActionVec)>,
    capacity: usize,
    delay_substeps: f64,
    range: Range,
    dt: f64,
    last: ActionVec,
}

impl ReferenceQueue {
    /// An empty queue of `capacity` entries drawing delays (s) from `range`, substep `dt`.
    pub fn new(capacity: usize, range: Range, dt: f64) -> Self {
        Self {
            entries: VecDeque::with_capacity(capacity + 1),
            capacity,
            delay_substeps: 0.0,
            range,
            dt,
            last: [0.0; MAX_ACTION_DIM],
        }
    }

    /// Restarts full of `initial` written at `tick`, with a fresh delay draw.
    pub fn reset<R: Rng + ?Sized>(&mut self, tick: u64, initial: &ActionVec, rng: &mut R) {
        self.entries.clear();
        for _ in 0..self.capacity {
            self.entries.push_back((tick, *initial));
        }
        self.last = *initial;
        self.draw(rng);
    }

    fn draw<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        self.delay_substeps = self.range.at(rng.random()) / self.dt;
    }

    /// Appends a new action written at `tick`, dropping the oldest when full.
    pub fn push(&mut self, tick: u64, action: &ActionVec) {
        if self.entries.len() == self.capacity {
            self.entries.pop_front();
        }
        self.entries.push_back((tick, *action));
    }

    /// The action applied at substep `tick`, and the tick it was written at.
    #[inline]
    pub fn due<R: Rng + ?Sized>(&mut self, tick: u64, rng: &mut R) -> (ActionVec, u64) {
        let Some(&(written, action)) = self.entries.front() else {
            return (self.last, tick);
        };
        // Ages are whole substeps; the 1e-9 keeps an exactly representable delay from failing
        // on round-off.
        if (tick - written) as f64 + 1e-9 >= self.delay_substeps {
            self.entries.pop_front();
            self.draw(rng);
        }
        self.last = action;
        (action, written)
    }
}

/// The delay between the filtered action and the plant.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum ActionDelay {
    /// A fixed whole number of substeps for the episode.
    Clean(DelayLine<ActionVec>),
    /// The reference queue.
    Queue(ReferenceQueue),
}

impl ActionDelay {
    pub(crate) fn new(model: DelayModel, range: Range, dt: f64) -> Self {
        match model {
            DelayModel::Clean => Self::Clean(DelayLine::new(0, [0.0; MAX_ACTION_DIM])),
            DelayModel::ReferenceQueue => Self::Queue(ReferenceQueue::new(4, range, dt)),
        }
    }
}

/// The dual-tanh thrust map g(x) = lo (1 + tanh(3x + 2))/2 + (hi − lo)(1 + tanh(3x − 2))/2.
#[inline]
pub fn dual_tanh(x: f64, lo: f64, hi: f64) -> f64 {
    0.5 * lo * (1.0 + (3.0 * x + 2.0).tanh()) + 0.5 * (hi - lo) * (1.0 + (3.0 * x - 2.0).tanh())
}

/// The desired world-frame force of a tvec action, N.
#[inline]
pub fn tvec_force(cfg: &TvecConfig, a: &ActionVec) -> Vector3<f64> {
    Vector3::new(
        cfg.lateral_max * a[0].tanh(),
        cfg.lateral_max * a[1].tanh(),
        dual_tanh(a[2], cfg.thrust_low, cfg.thrust_high),
    )
}

/// ZYX Euler angles (roll, pitch, yaw) of a rotation, R = Rz(yaw) Ry(pitch) Rx(roll).
#[inline]
pub fn euler_zyx(r: &Matrix3<f64>) -> Vector3<f64> {
    let roll = r[(2, 1)].atan2(r[(2, 2)]);
    let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let yaw = r[(1, 0)].atan2(r[(0, 0)]);
    Vector3::new(roll, pitch, yaw)
}

/// The reference code's tvec cascade: thrust vector → attitude set-point (yaw 0) → ZYX Euler
/// error → rate command → rate PD → moment, then a square mixer and the per-rotor clip.
#[derive(Debug, Clone, PartialEq)]
pub struct TvecController {
    cfg: TvecConfig,
    mixer: Mixer,
    max_thrust: f64,
    dt: f64,
    prev_rate_error: Vector3<f64>,
    /// (action, measurement key, thrust, rate error) of the last evaluation: with a held
    /// measurement and an unchanged action the set-point side is the same.
    memo: Option<(ActionVec, u64, f64, Vector3<f64>)>,
}

impl TvecController {
    /// The cascade for substep `dt` and rotor limit `max_thrust` (N).
    pub fn new(cfg: &TvecConfig, max_thrust: f64, dt: f64) -> Result<Self, crate::ParamsError> {
        let d = cfg.mixer_arm;
        let k = cfg.mixer_yaw;
        // Rotor order and signs of the reference mixer (m0..m3 at (d, d), (d, −d), (−d, −d),
        // (−d, d); yaw −κ, +κ, −κ, +κ).
        let mixer = Mixer::new(
            &[[d, d, 0.0], [d, -d, 0.0], [-d, -d, 0.0], [-d, d, 0.0]],
            &[-k, k, -k, k],
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            mixer,
            max_thrust,
            dt,
            prev_rate_error: Vector3::zeros(),
            memo: None,
        })
    }

    /// Collective thrust and rate error for action `a` at the measured state.
    #[inline]
    fn rate_error(
        &self,
        a: &ActionVec,
        rot: &Rotation3<f64>,
        omega: &Vector3<f64>,
    ) -> (f64, Vector3<f64>) {
        let force = tvec_force(&self.cfg, a);
        let norm = force.norm();
        let z = if norm < 1e-4 {
            Vector3::z()
        } else {
            force / norm
        };
        let x = (Vector3::x() - z * z.x)
            .try_normalize(1e-12)
            .unwrap_or_else(Vector3::x);
        let y = z.cross(&x);
        let r_des = Matrix3::from_columns(&[x, y, z]);
        let e_att = euler_zyx(&r_des) - euler_zyx(rot.matrix());
        let rate_cmd = e_att.component_mul(&Vector3::from(self.cfg.attitude_gain));
        (norm, rate_cmd - omega)
    }

    /// Clears the D-term memory (at episode start).
    pub fn reset(&mut self) {
        self.prev_rate_error = Vector3::zeros();
        self.memo = None;
    }

    /// The mixer (square reference geometry).
    pub fn mixer(&self) -> &Mixer {
        &self.mixer
    }

    /// Rotor thrust commands (N, clipped) for action `a` given the measured attitude and body
    /// rate. `held`: a key that is the same for as long as the measurement is held (the
    /// reference's stale inner loop), which lets an unchanged action skip the set-point maths.
    #[inline]
    pub fn rotor_commands(
        &mut self,
        a: &ActionVec,
        rot: &Rotation3<f64>,
        omega: &Vector3<f64>,
        held: Option<u64>,
    ) -> [f64; 4] {
        let (norm, e) = match (self.memo, held) {
            (Some((ma, mk, n, e)), Some(k)) if mk == k && ma == *a => (n, e),
            _ => {
                let (n, e) = self.rate_error(a, rot, omega);
                self.memo = held.map(|k| (*a, k, n, e));
                (n, e)
            }
        };
        let de = (e - self.prev_rate_error) / self.dt;
        self.prev_rate_error = e;
        let lim = Vector3::from(self.cfg.moment_limit);
        let m = (e.component_mul(&Vector3::from(self.cfg.rate_kp))
            + de.component_mul(&Vector3::from(self.cfg.rate_kd)))
        .zip_map(&lim, |v, l| v.clamp(-l, l));
        self.mixer
            .mix(norm, &m)
            .map(|t| t.clamp(0.0, self.max_thrust))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn butterworth_matches_the_reference_coefficients() {
        let f = Butterworth::new(5.0, 100.0);
        let (b, a) = f.coefficients();
        let want_b = [0.020083, 0.040167, 0.020083];
        let want_a = [1.0, -1.561018, 0.641352];
        for i in 0..3 {
            assert!((b[i] - want_b[i]).abs() < 1e-6, "b{i} = {}", b[i]);
            assert!((a[i] - want_a[i]).abs() < 1e-6, "a{i} = {}", a[i]);
        }
        // Unit DC gain: a step settles at its height.
        let mut f = f;
        let mut y = [0.0; 4];
        for _ in 0..200 {
            y = f.apply(&[1.0, -0.5, 0.25, 0.0]);
        }
        assert!(
            (y[0] - 1.0).abs() < 1e-9 && (y[1] + 0.5).abs() < 1e-9,
            "{y:?}"
        );
    }

    #[test]
    fn dual_tanh_matches_the_reference_values() {
        let (lo, hi) = (8.19135, 15.0);
        assert!((dual_tanh(-1.0, lo, hi) - 0.977).abs() < 1e-3);
        assert!((dual_tanh(0.0, lo, hi) - 8.167).abs() < 1e-3);
        assert!((dual_tanh(1.0, lo, hi) - 14.19).abs() < 1e-2);
    }

    #[test]
    fn square_mixer_matches_the_reference_numbers() {
        let c = TvecController::new(&TvecConfig::default(), 100.0, 0.002).expect("mixer");
        // f0 = 0.25T + 2.3199Mx − 2.3199My − 10Mz.
        let f = c.mixer().mix(4.0, &Vector3::new(0.1, 0.0, 0.0));
        assert!((f[0] - (1.0 + 0.23199)).abs() < 1e-4, "{f:?}");
        let f = c.mixer().mix(0.0, &Vector3::new(0.0, 0.1, 0.0));
        assert!((f[0] + 0.23199).abs() < 1e-4, "{f:?}");
        let f = c.mixer().mix(0.0, &Vector3::new(0.0, 0.0, 0.01));
        assert!(
            (f[0] + 0.1).abs() < 1e-12 && (f[1] - 0.1).abs() < 1e-12,
            "{f:?}"
        );
    }

    #[test]
    fn euler_round_trips_through_nalgebra() {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let e = euler_zyx(r.matrix());
        assert!((e - Vector3::new(0.3, -0.2, 1.1)).norm() < 1e-12, "{e}");
    }

    /// The queue's applied latency reproduces the distribution measured on the reference code:
    /// the applied action is 0/1/2/3 policy steps old 7/50/41/2 % of the time, mean ≈ 18 ms.
    #[test]
    fn reference_queue_latency_distribution() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut q = ReferenceQueue::new(4, Range::new(0.010, 0.030), 0.002);
        q.reset(0, &[0.0; 4], &mut rng);
        let mut ages = [0u64; 5];
        let mut latency = 0.0;
        let mut n = 0u64;
        for step in 0..100_000u64 {
            let tick0 = step * 5;
            q.push(tick0, &[step as f64, 0.0, 0.0, 0.0]);
            for s in 0..5 {
                let (_, written) = q.due(tick0 + s, &mut rng);
                if step > 10 {
                    let age_steps = (tick0 - written) / 5;
                    ages[age_steps.min(4) as usize] += 1;
                    latency += (tick0 + s - written) as f64 * 0.002;
                    n += 1;
                }
            }
        }
        let frac: Vec<f64> = ages.iter().map(|&a| a as f64 / n as f64).collect();
        let mean_ms = 1e3 * latency / n as f64;
        let want = [0.07, 0.50, 0.41, 0.02];
        for i in 0..4 {
            assert!((frac[i] - want[i]).abs() < 0.02, "ages {frac:?}");
        }
        assert!((mean_ms - 17.8).abs() < 0.5, "mean latency {mean_ms} ms");
    }
}
