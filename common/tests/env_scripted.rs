//! A scripted controller that reads only the observation vector holds hover, with and without
//! payload, in both profiles: the actuation and observation conventions agree.

use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use roverfly_common::control::HoverController;
use roverfly_common::env::{
    dual_tanh, ActionKind, Env, EnvConfig, EpisodeOverrides, ObsLayout, RandomizationConfig,
    TaskKind,
};
use roverfly_common::sim::State;

/// What the controller decodes from an observation.
struct Decoded {
    x_q: Vector3<f64>,
    rot: Matrix3<f64>,
    v_q: Vector3<f64>,
    omega: Vector3<f64>,
    payload_mass: f64,
    cable_length: f64,
    /// x_P^d, reconstructed from x_P and the body-frame payload error.
    x_p_ref: Vector3<f64>,
}

fn block<'a>(layout: &ObsLayout, obs: &'a [f32], name: &str) -> &'a [f32] {
    let b = layout.block(name).expect("block exists");
    &obs[b.range()]
}

fn v3(s: &[f32], scale: f64) -> Vector3<f64> {
    Vector3::new(f64::from(s[0]), f64::from(s[1]), f64::from(s[2])) * scale
}

fn decode(cfg: &EnvConfig, layout: &ObsLayout, obs: &[f32]) -> Decoded {
    let o = &cfg.observation;
    let r = block(layout, obs, "rotation");
    let rot = Matrix3::from_fn(|i, j| f64::from(r[3 * i + j]));
    let x_p = v3(block(layout, obs, "x_p"), o.payload_position_scale);
    let e_xp = v3(block(layout, obs, "error_x_p"), 1.0);
    Decoded {
        x_q: v3(block(layout, obs, "x_q"), o.quad_position_scale),
        rot,
        v_q: v3(block(layout, obs, "v_q"), o.quad_velocity_scale),
        omega: v3(block(layout, obs, "body_rate"), o.body_rate_scale),
        payload_mass: f64::from(block(layout, obs, "payload_mass")[0]),
        cable_length: f64::from(block(layout, obs, "cable_length")[0]),
        x_p_ref: x_p - rot * e_xp,
    }
}

/// The CTBR action of the geometric controller, aiming the quadrotor a cable length above the
/// payload reference.
fn ctbr_action(cfg: &EnvConfig, d: &Decoded) -> Vec<f32> {
    let mut s = State {
        pos_world: d.x_q,
        vel_world: d.v_q,
        omega_body: d.omega,
        ..State::default()
    };
    let rot = Rotation3::from_matrix(&d.rot);
    s.set_attitude(UnitQuaternion::from_rotation_matrix(&rot));
    let ctl = HoverController::new(cfg.sim.quad.mass + d.payload_mass);
    let target = d.x_p_ref + Vector3::z() * d.cable_length;
    match ctl.command(&cfg.sim, &s, &target) {
        roverfly_common::sim::Command::Ctbr(a) => a.iter().map(|&x| x as f32).collect(),
        roverfly_common::sim::Command::RotorThrusts(_) => unreachable!("controller speaks CTBR"),
    }
}

/// The tvec action: the force a PD with gravity feed-forward asks for, through the inverse of
/// the action map.
fn tvec_action(cfg: &EnvConfig, d: &Decoded) -> Vec<f32> {
    let m = cfg.sim.quad.mass + d.payload_mass;
    let target = d.x_p_ref + Vector3::z() * d.cable_length;
    let acc = (target - d.x_q) * 2.0 - d.v_q * 2.5 + Vector3::new(0.0, 0.0, cfg.sim.gravity);
    let f = acc * m;
    let tv = &cfg.action.tvec;
    let lat = |x: f64| (x / tv.lateral_max).clamp(-0.99, 0.99).atanh();
    let (mut lo, mut hi) = (-1.0f64, 1.0f64);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if dual_tanh(mid, tv.thrust_low, tv.thrust_high) < f.z {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    vec![lat(f.x) as f32, lat(f.y) as f32, (0.5 * (lo + hi)) as f32]
}

/// Flies `seconds` of hover under the scripted controller; returns the largest payload error
/// over the last 2 s and the number of steps flown.
fn fly(cfg: EnvConfig, payload: Option<(f64, f64)>, seconds: f64) -> (f64, u32) {
    let cfg = Arc::new(cfg);
    let mut env = Env::new(Arc::clone(&cfg), 3, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    let overrides = EpisodeOverrides {
        payload_mass: payload.map(|p| p.0),
        cable_length: payload.map(|p| p.1),
        trajectory: None,
    };
    env.reset_with(&overrides, &mut obs).expect("reset");
    let layout = env.layout().clone();
    let steps = (seconds / cfg.policy_dt()).round() as u32;
    let mut worst = 0.0f64;
    for k in 0..steps {
        let d = decode(&cfg, &layout, &obs);
        let a = match cfg.action.kind {
            ActionKind::Ctbr => ctbr_action(&cfg, &d),
            ActionKind::Tvec => tvec_action(&cfg, &d),
        };
        let out = env.step(&a, &mut obs).expect("step");
        assert!(
            out.terminated.is_none(),
            "terminated at step {k}: {:?} (payload {payload:?})",
            out.terminated
        );
        if f64::from(k) * cfg.policy_dt() > seconds - 2.0 {
            let s = env.sim().state();
            let r = env.reference_point(i64::from(env.steps()));
            worst = worst.max((s.payload_pos_world - r.x_p).norm());
        }
    }
    (worst, steps)
}

fn hover_config(mut cfg: EnvConfig) -> EnvConfig {
    cfg.task.kind = TaskKind::Hover;
    cfg.randomization = RandomizationConfig {
        delay: cfg.randomization.delay,
        ..RandomizationConfig::nominal(&cfg.sim)
    };
    cfg.initial.cable_tilt = 0.0;
    cfg.initial.attitude = 0.05;
    cfg.initial.body_rate = 0.05;
    cfg
}

#[test]
fn paper_profile_hover_with_and_without_payload() {
    for payload in [Some((0.2, 1.0)), Some((0.1, 0.5)), Some((0.0, 0.0))] {
        let (worst, _) = fly(hover_config(EnvConfig::paper()), payload, 10.0);
        eprintln!("payload {payload:?}: worst {worst:.4} m");
        assert!(worst < 0.05, "payload {payload:?}: error {worst:.4} m");
    }
}

#[test]
fn reference_profile_hover_with_and_without_payload() {
    for payload in [Some((0.2, 1.0)), Some((0.0, 0.0))] {
        let (worst, _) = fly(hover_config(EnvConfig::reference()), payload, 10.0);
        eprintln!("payload {payload:?}: worst {worst:.4} m");
        assert!(worst < 0.05, "payload {payload:?}: error {worst:.4} m");
    }
}
