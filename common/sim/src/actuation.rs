//! The actuation chain, in the order a command passes through it: input delay, CTBR mapping,
//! body-rate PID, mixer, per-rotor clip and first-order rotor lag.

use nalgebra::{Matrix4, Vector3, Vector4};

use super::params::{LagDiscretisation, Params, RateControllerParams};
use crate::error::{ParamsError, SimError};

/// What the plant is told to do at a policy step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// The paper's normalised CTBR action a ∈ [−1, 1]⁴ (entries outside are clipped):
    /// collective thrust f = f̄/2 (1 + a_c) and body-rate set-points Ω̄ ⊙ (a_p, a_q, a_r).
    Ctbr([f64; 4]),
    /// Per-rotor thrust commands in newtons, bypassing the rate controller and mixer (still
    /// clipped to [0, f_max], delayed and lagged).
    RotorThrusts([f64; 4]),
}

impl Command {
    /// Refuses NaN or infinite entries.
    pub fn check_finite(&self) -> Result<(), SimError> {
        let (Self::Ctbr(v) | Self::RotorThrusts(v)) = self;
        match v.iter().position(|x| !x.is_finite()) {
            Some(index) => Err(SimError::NonFiniteCommand {
                index,
                value: v[index],
            }),
            None => Ok(()),
        }
    }
}

/// A pure delay of a whole number of substeps: the value read at substep n is the one
/// written at substep n − d.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayLine<T = Command> {
    buf: Vec<T>,
    head: usize,
}

impl<T: Copy> DelayLine<T> {
    /// A delay of `substeps`, initially full of `initial`.
    pub fn new(substeps: usize, initial: T) -> Self {
        Self {
            buf: vec![initial; substeps + 1],
            head: 0,
        }
    }

    /// Delay in substeps.
    pub fn substeps(&self) -> usize {
        self.buf.len() - 1
    }

    /// Fills the line with `initial`.
    pub fn fill(&mut self, initial: T) {
        self.buf.fill(initial);
        self.head = 0;
    }

    /// Writes this substep's value and returns the one due now.
    #[inline]
    pub fn push(&mut self, command: T) -> T {
        self.buf[self.head] = command;
        self.head += 1;
        if self.head == self.buf.len() {
            self.head = 0;
        }
        self.buf[self.head]
    }
}

/// The static mixer: `alloc` maps rotor thrusts to (f, M_x, M_y, M_z) about the body origin,
/// built from the same rotor positions and yaw coefficients as the force model; the mixer is
/// its inverse.
#[derive(Debug, Clone, PartialEq)]
pub struct Mixer {
    alloc: Matrix4<f64>,
    inverse: Matrix4<f64>,
}

impl Mixer {
    /// Builds the mixer from rotor positions (body frame, m) and yaw coefficients (m).
    pub fn new(positions_body: &[[f64; 3]; 4], yaw_coeffs: &[f64; 4]) -> Result<Self, ParamsError> {
        let mut alloc = Matrix4::zeros();
        for i in 0..4 {
            let [x, y, _] = positions_body[i];
            alloc[(0, i)] = 1.0;
            alloc[(1, i)] = y;
            alloc[(2, i)] = -x;
            alloc[(3, i)] = yaw_coeffs[i];
        }
        let inverse = alloc.try_inverse().ok_or(ParamsError::OutOfRange {
            field: "rotors.positions_body",
            value: alloc.determinant(),
            allowed: "a rotor layout whose allocation matrix is invertible",
        })?;
        Ok(Self { alloc, inverse })
    }

    /// The mixer of a parameter set's rotors.
    pub fn from_params(p: &Params) -> Result<Self, ParamsError> {
        Self::new(&p.rotors.positions_body, &p.rotors.yaw_moment_coeffs)
    }

    /// Allocation matrix A⁻¹ (thrusts → wrench).
    pub fn allocation(&self) -> &Matrix4<f64> {
        &self.alloc
    }

    /// Mixer matrix A (wrench → thrusts).
    pub fn matrix(&self) -> &Matrix4<f64> {
        &self.inverse
    }

    /// Unclipped rotor thrusts for collective thrust `f` (N) and moment `m` (N·m).
    #[inline]
    pub fn mix(&self, f: f64, m: &Vector3<f64>) -> [f64; 4] {
        let t = self.inverse * Vector4::new(f, m.x, m.y, m.z);
        [t[0], t[1], t[2], t[3]]
    }

    /// Wrench (f, M) of rotor thrusts `t`.
    pub fn wrench(&self, t: &[f64; 4]) -> (f64, Vector3<f64>) {
        let w = self.alloc * Vector4::from(*t);
        (w[0], Vector3::new(w[1], w[2], w[3]))
    }
}

/// Per-axis body-rate PID with conditional-integration anti-windup, a bound on the integral
/// term and output saturation.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RatePid {
    /// The integral term k_i ∫e dt, N·m (kept as a moment so its bound needs no division).
    integral_term: Vector3<f64>,
    prev_error: Option<Vector3<f64>>,
}

impl RatePid {
    /// Clears the integral and derivative memory.
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// The integral term k_i ∫e dt, N·m.
    pub fn integral_term(&self) -> &Vector3<f64> {
        &self.integral_term
    }

    /// Moment command (N·m) for set-point and measured body rates, over a substep of `h` s.
    #[inline(always)]
    pub fn update(
        &mut self,
        g: &RateControllerParams,
        setpoint: &Vector3<f64>,
        measured: &Vector3<f64>,
        h: f64,
    ) -> Vector3<f64> {
        let e = setpoint - measured;
        let de = self
            .prev_error
            .map_or_else(Vector3::zeros, |p| (e - p) * (1.0 / h));
        self.prev_error = Some(e);
        let mut m = Vector3::zeros();
        for k in 0..3 {
            let pd = g.kp[k] * e[k] + g.kd[k] * de[k];
            let lim = g.moment_limit[k];
            let unsat = pd + self.integral_term[k];
            // Stop integrating while the output saturates in the error's direction.
            let winding = unsat.abs() > lim && unsat * e[k] > 0.0;
            if !winding {
                let ilim = g.integral_limit[k];
                self.integral_term[k] =
                    (self.integral_term[k] + g.ki[k] * e[k] * h).clamp(-ilim, ilim);
            }
            m[k] = (pd + self.integral_term[k]).clamp(-lim, lim);
        }
        m
    }
}

/// First-order rotor lag with separate rise and fall time constants, applied per rotor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotorLag {
    alpha_up: f64,
    alpha_down: f64,
}

impl RotorLag {
    /// Discretises τ_up, τ_down (s) over a substep `h` (s).
    pub fn new(tau_up: f64, tau_down: f64, h: f64, kind: LagDiscretisation) -> Self {
        let alpha = |tau: f64| {
            if tau == 0.0 {
                1.0
            } else {
                match kind {
                    LagDiscretisation::Exact => -(-h / tau).exp_m1(),
                    LagDiscretisation::BackwardEuler => h / (tau + h),
                }
            }
        };
        Self {
            alpha_up: alpha(tau_up),
            alpha_down: alpha(tau_down),
        }
    }

    /// The per-substep gains (α_up, α_down).
    pub fn alphas(&self) -> (f64, f64) {
        (self.alpha_up, self.alpha_down)
    }

    /// Moves `actual` toward `command`, rotor by rotor.
    #[inline]
    pub fn apply(&self, actual: &mut [f64; 4], command: &[f64; 4]) {
        let alphas = [self.alpha_down, self.alpha_up];
        for (a, &c) in actual.iter_mut().zip(command) {
            // An index, not a branch: rising and falling rotors alternate unpredictably.
            let alpha = alphas[usize::from(c > *a)];
            *a += alpha * (c - *a);
        }
    }
}

/// CTBR → (collective thrust N, body-rate set-point rad/s), with the action clipped to [−1, 1].
#[inline]
pub fn ctbr_setpoint(p: &Params, a: &[f64; 4]) -> (f64, Vector3<f64>) {
    let c = a.map(|x| x.clamp(-1.0, 1.0));
    let thrust = 0.5 * p.max_total_thrust() * (1.0 + c[0]);
    let r = &p.actuation.max_rates;
    (thrust, Vector3::new(r[0] * c[1], r[1] * c[2], r[2] * c[3]))
}

/// The normalised collective a_c that gives total thrust `f` (N).
pub fn ctbr_thrust_action(p: &Params, f: f64) -> f64 {
    2.0 * f / p.max_total_thrust() - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delay_line_returns_command_from_d_substeps_ago() {
        let mut d = DelayLine::new(3, Command::RotorThrusts([0.0; 4]));
        let out: Vec<f64> = (1..=6)
            .map(|i| match d.push(Command::RotorThrusts([f64::from(i); 4])) {
                Command::RotorThrusts(t) => t[0],
                Command::Ctbr(_) => f64::NAN,
            })
            .collect();
        assert_eq!(out, vec![0.0, 0.0, 0.0, 1.0, 2.0, 3.0]);
    }

    #[test]
    fn zero_delay_is_passthrough() {
        let mut d = DelayLine::new(0, Command::Ctbr([0.0; 4]));
        assert_eq!(d.push(Command::Ctbr([0.5; 4])), Command::Ctbr([0.5; 4]));
    }

    #[test]
    fn pid_integral_is_bounded() {
        let g = RateControllerParams {
            kp: [0.0; 3],
            ki: [1.0; 3],
            kd: [0.0; 3],
            integral_limit: [0.1; 3],
            moment_limit: [2.0; 3],
        };
        let mut pid = RatePid::default();
        let mut m = Vector3::zeros();
        for _ in 0..10_000 {
            m = pid.update(&g, &Vector3::new(1.0, -1.0, 0.0), &Vector3::zeros(), 0.002);
        }
        assert!(
            (m.x - 0.1).abs() < 1e-15 && (m.y + 0.1).abs() < 1e-15 && m.z == 0.0,
            "{m}"
        );
    }

    #[test]
    fn pid_does_not_wind_up_while_saturated() {
        let g = RateControllerParams {
            kp: [10.0; 3],
            ki: [1.0; 3],
            kd: [0.0; 3],
            integral_limit: [1.0; 3],
            moment_limit: [0.5; 3],
        };
        let mut pid = RatePid::default();
        for _ in 0..100 {
            pid.update(&g, &Vector3::new(1.0, 0.0, 0.0), &Vector3::zeros(), 0.01);
        }
        // kp·e = 10 saturates the 0.5 limit from the first step: nothing may accumulate.
        assert_eq!(pid.integral_term().x, 0.0);
    }
}
