//! Episode sampling: domain randomisation, the reference trajectory and the initial state,
//! all drawn from the environment's own generator in a fixed order.

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::config::{ActionKind, DelayModel, EnvConfig};
use super::reference::Trajectory;
use roverfly_sim::{Params, State};

/// What an evaluator may pin instead of drawing (the draws are still made, so the rest of the
/// episode is the same as without the override).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeOverrides {
    /// Payload mass, kg.
    pub payload_mass: Option<f64>,
    /// Cable length, m.
    pub cable_length: Option<f64>,
    /// The reference trajectory.
    pub trajectory: Option<Trajectory>,
}

/// One episode's draws.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Randomised plant parameters (`actuation.delay` is the episode's delay for CTBR under
    /// the clean delay model, and 0 otherwise: the environment then delays the action itself).
    pub params: Params,
    /// Input delay, s (for the clean delay model; the reference queue redraws per action).
    pub delay: f64,
    /// The reference trajectory.
    pub trajectory: Trajectory,
    /// The initial state.
    pub initial: State,
    /// Effective payload mass: 0 when the plant has no free payload.
    pub payload_mass: f64,
    /// Effective cable length: 0 when the plant has no free payload.
    pub cable_length: f64,
}

#[inline]
fn sym<R: Rng + ?Sized>(rng: &mut R, h: f64) -> f64 {
    h * (2.0 * rng.random::<f64>() - 1.0)
}

fn sym3<R: Rng + ?Sized>(rng: &mut R, h: f64) -> Vector3<f64> {
    let x = sym(rng, h);
    let y = sym(rng, h);
    let z = sym(rng, h);
    Vector3::new(x, y, z)
}

/// Draws an episode from `cfg`.
pub fn sample_episode<R: Rng + ?Sized>(
    cfg: &EnvConfig,
    overrides: &EpisodeOverrides,
    rng: &mut R,
) -> Episode {
    let d = &cfg.randomization;
    let mut p = cfg.sim.clone();
    let parity = d.mujoco_parity;

    // Under MuJoCo parity the drawn mass is the weight only; the inertial mass stays nominal.
    if parity {
        p.quad.inertial_mass = Some(cfg.sim.quad.mass);
    }
    p.quad.mass *= d.quad_mass_scale.at(rng.random());
    let mut scale = [1.0; 3];
    for k in &mut scale {
        *k = d.inertia_scale.at(rng.random());
    }
    // Tilt of the principal frame about an axis uniform on the sphere.
    let z: f64 = 2.0 * rng.random::<f64>() - 1.0;
    let phi = std::f64::consts::TAU * rng.random::<f64>();
    let rho = (1.0 - z * z).max(0.0).sqrt();
    let axis = Unit::new_normalize(Vector3::new(rho * phi.cos(), rho * phi.sin(), z));
    let angle = d.inertia_tilt_deg.at(rng.random()).to_radians();
    let tilt = Rotation3::from_axis_angle(&axis, angle);
    // Scale each axis (S^½ J S^½, which is the per-axis scaling of a diagonal J and keeps any J
    // positive definite), then rotate the principal frame: J' = R J_s Rᵀ.
    let half = Matrix3::from_diagonal(&Vector3::from(scale).map(f64::sqrt));
    let scaled = half * p.inertia() * half;
    let j = tilt.matrix() * scaled * tilt.matrix().transpose();
    let mut com = p.quad.com_offset_body;
    for c in &mut com {
        *c += d.com_offset.at(rng.random());
    }
    // Under MuJoCo parity the inertia, its frame and the centre of mass stay as compiled (the
    // draws above are still made, so every later draw is the same with parity on or off).
    if !parity {
        p.quad.inertia_diag = [j[(0, 0)], j[(1, 1)], j[(2, 2)]];
        p.quad.inertia_offdiag = [j[(0, 1)], j[(0, 2)], j[(1, 2)]];
        p.quad.com_offset_body = com;
    }
    for g in &mut p.rotors.thrust_gains {
        *g *= d.thrust_gain_scale.at(rng.random());
    }
    for k in &mut p.rotors.yaw_moment_coeffs {
        *k *= d.yaw_coeff_scale.at(rng.random());
    }
    p.rotors.tau_up = d.tau_up.at(rng.random());
    p.rotors.tau_down = d.tau_down.at(rng.random());
    let delay = d.delay.at(rng.random());
    // CTBR under a clean delay uses the simulator's own delay line; every other combination
    // delays the action in the environment and runs the simulator undelayed.
    p.actuation.delay =
        if cfg.action.kind == ActionKind::Ctbr && cfg.action.delay == DelayModel::Clean {
            delay
        } else {
            0.0
        };
    let mut u_mass: f64 = rng.random();
    let mut u_length: f64 = rng.random();
    // The corner emphasis draws one more number only when it is on.
    if d.payload_corner_fraction > 0.0 && rng.random::<f64>() < d.payload_corner_fraction {
        u_mass = 0.75 + 0.25 * u_mass;
        u_length = 0.75 + 0.25 * u_length;
    }
    let mut mass = d.payload_mass.at(u_mass);
    let mut length = d.cable_length.at(u_length);
    // So does the no-payload emphasis.
    if d.no_payload_fraction > 0.0 && rng.random::<f64>() < d.no_payload_fraction {
        mass = 0.0;
        length = 0.0;
    }
    p.payload.mass = overrides.payload_mass.unwrap_or(mass);
    p.payload.cable_length = overrides.cable_length.unwrap_or(length);
    if parity {
        p.payload.inertial_mass = Some(cfg.sim.payload.mass);
    }
    let (payload_mass, cable_length) = if p.has_free_payload() {
        (p.payload.mass, p.payload.cable_length)
    } else {
        (0.0, 0.0)
    };

    let drawn = Trajectory::sample(&cfg.task, cfg.horizon(), rng);
    let trajectory = overrides.trajectory.unwrap_or(drawn);
    let initial = sample_initial_state(cfg, &p, &trajectory, cable_length, rng);
    Episode {
        params: p,
        delay,
        trajectory,
        initial,
        payload_mass,
        cable_length,
    }
}

/// The initial state (reference §5): payload near the reference start, the quadrotor a nearly
/// taut cable length above it at a random tilt, random attitude, common velocity and body rate.
fn sample_initial_state<R: Rng + ?Sized>(
    cfg: &EnvConfig,
    p: &Params,
    trajectory: &Trajectory,
    cable_length: f64,
    rng: &mut R,
) -> State {
    let i = &cfg.initial;
    let start = trajectory.point(0.0, p.gravity, cable_length);
    let x_p = start.x_p + sym3(rng, i.position);
    let psi = std::f64::consts::TAU * rng.random::<f64>();
    let tilt = i.cable_tilt_min + (i.cable_tilt - i.cable_tilt_min) * rng.random::<f64>();
    let dist = (cable_length - i.cable_slack * rng.random::<f64>()).max(0.0);
    let dir = Vector3::new(psi.cos() * tilt.sin(), psi.sin() * tilt.sin(), tilt.cos());
    let roll = sym(rng, i.attitude);
    let pitch = sym(rng, i.attitude);
    let yaw = sym(rng, i.attitude);
    let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
    let v = sym3(rng, i.velocity);
    let omega = sym3(rng, i.body_rate);
    // Place the centre of mass so that the hook, not the centre of mass, is `dist` from the
    // payload: a randomised CoM offset must not pre-stretch the cable.
    let hook = q * p.hook_from_com_body();
    let x_q = x_p + dir * dist - hook;
    let mut s = State {
        pos_world: x_q,
        vel_world: v,
        omega_body: omega,
        payload_pos_world: x_p,
        payload_vel_world: v,
        ..State::default()
    };
    s.set_attitude(q);
    s
}
