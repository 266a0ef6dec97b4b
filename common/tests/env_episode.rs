//! Episodes: termination at each threshold, truncation, reward by hand, randomisation ranges
//! and their effect on the dynamics, determinism, and refused input.

use std::f64::consts::FRAC_PI_2;
use std::sync::Arc;

use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{
    check_termination, sample_episode, Env, EnvConfig, EpisodeEnd, EpisodeOverrides,
    RandomizationConfig, Range, RewardTerm, TaskKind, TerminationCause, TerminationConfig, VecEnv,
};
use roverfly_common::sim::State;
use roverfly_common::EnvError;

fn reference_at(x_p: Vector3<f64>) -> roverfly_common::env::ReferencePoint {
    let tr = roverfly_common::env::Trajectory::hover([x_p.x, x_p.y, x_p.z], 30.0);
    tr.point(1.0, 9.81, 1.0)
}

#[test]
fn each_termination_fires_exactly_at_its_threshold() {
    let tm = TerminationConfig::default();
    let origin = Vector3::new(0.0, 0.0, 3.0);
    let r = reference_at(origin);
    let base = State::at_rest(origin + Vector3::z(), 1.0);
    let level = Vector3::zeros();
    let eps = 1e-9;
    assert_eq!(check_termination(&tm, &base, &r, &level, false, 1.0), None);

    // Payload position error.
    for (d, want) in [
        (0.5 - eps, None),
        (0.5 + eps, Some(TerminationCause::PayloadPositionError)),
    ] {
        let mut s = base;
        s.payload_pos_world += Vector3::new(d, 0.0, 0.0);
        assert_eq!(
            check_termination(&tm, &s, &r, &level, false, 1.0),
            want,
            "{d}"
        );
    }
    // Payload velocity error.
    for (d, want) in [
        (2.0 - eps, None),
        (2.0 + eps, Some(TerminationCause::PayloadVelocityError)),
    ] {
        let mut s = base;
        s.payload_vel_world = Vector3::new(0.0, d, 0.0);
        assert_eq!(
            check_termination(&tm, &s, &r, &level, false, 1.0),
            want,
            "{d}"
        );
    }
    // Euler angles: roll, pitch and yaw each.
    for axis in 0..3 {
        for (a, want) in [
            (FRAC_PI_2 - eps, None),
            (FRAC_PI_2 + eps, Some(TerminationCause::Attitude)),
            (-FRAC_PI_2 - eps, Some(TerminationCause::Attitude)),
        ] {
            let mut e = Vector3::zeros();
            e[axis] = a;
            assert_eq!(check_termination(&tm, &base, &r, &e, false, 1.0), want);
        }
    }
    // Ground contact, and the reference's time window for it.
    assert_eq!(
        check_termination(&tm, &base, &r, &level, true, 1.0),
        Some(TerminationCause::GroundContact)
    );
    let mut below = base;
    below.pos_world.z = -1e-12;
    below.payload_pos_world = origin;
    assert_eq!(
        check_termination(&tm, &below, &r, &level, false, 1.0),
        Some(TerminationCause::GroundContact)
    );
    let windowed = EnvConfig::reference().termination;
    assert_eq!(
        check_termination(&windowed, &base, &r, &level, true, 4.99),
        None
    );
    assert_eq!(
        check_termination(&windowed, &base, &r, &level, true, 5.0),
        Some(TerminationCause::GroundContact)
    );
}

/// `cfg` hovering from rest: nominal parameters, no initial perturbation, no sensor noise.
fn calm(mut cfg: EnvConfig) -> EnvConfig {
    cfg.randomization = RandomizationConfig::nominal(&cfg.sim);
    cfg.initial.position = 0.0;
    cfg.initial.velocity = 0.0;
    cfg.initial.attitude = 0.0;
    cfg.initial.body_rate = 0.0;
    cfg.initial.cable_tilt = 0.0;
    cfg.initial.cable_slack = 0.0;
    cfg.task.kind = TaskKind::Hover;
    cfg.noise.enabled = false;
    cfg
}

#[test]
fn a_crash_terminates_and_the_time_limit_truncates() {
    // Zero thrust: in free fall the velocity error reaches 2 m/s (t ≈ 0.2 s) before the
    // position error reaches 0.5 m (t ≈ 0.32 s).
    let mut cfg = EnvConfig::paper();
    cfg.episode_steps = 50;
    let cfg = Arc::new(cfg);
    let mut env = Env::new(Arc::clone(&cfg), 2, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let mut end = None;
    for _ in 0..50 {
        let out = env.step(&[-1.0, 0.0, 0.0, 0.0], &mut obs).expect("step");
        if let Some(stats) = out.finished {
            assert!(!out.truncated);
            end = Some((stats, out.terminated));
            break;
        }
    }
    let (stats, cause) = end.expect("the fall ends the episode");
    assert_eq!(cause, Some(TerminationCause::PayloadVelocityError));
    assert_eq!(
        stats.end,
        EpisodeEnd::Terminated(TerminationCause::PayloadVelocityError)
    );
    assert!((18..=26).contains(&stats.length), "{}", stats.length);

    // Scripted hover to the limit: truncated, not terminated, after exactly 50 steps.
    let mut env = Env::new(Arc::new(calm((*cfg).clone())), 2, 0).expect("env");
    env.reset(&mut obs).expect("reset");
    let hover = env.hover_action();
    for k in 1..=50 {
        let out = env.step(&hover, &mut obs).expect("step");
        assert!(out.terminated.is_none());
        assert_eq!(out.truncated, k == 50, "step {k}");
        if k == 50 {
            let stats = out.finished.expect("finished");
            assert_eq!(stats.end, EpisodeEnd::Truncated);
            assert_eq!(stats.length, 50);
            assert!(stats.payload_rmse < 0.01, "{}", stats.payload_rmse);
        }
    }
}

#[test]
fn reward_matches_a_hand_computation() {
    let mut cfg = EnvConfig::paper();
    cfg.noise.enabled = false;
    let cfg = Arc::new(cfg);
    let mut env = Env::new(Arc::clone(&cfg), 8, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let initial: Vec<f64> = env.hover_action().iter().map(|&x| f64::from(x)).collect();
    let action = [0.1f32, 0.2, -0.3, 0.05];
    let out = env.step(&action, &mut obs).expect("step");
    let s = *env.sim().state();
    let r = env.reference_point(1);
    let w_sum = 1.0 + 0.25 + 0.25 + 0.1 + 0.25 + 0.25;
    let a: Vec<f64> = action.iter().map(|&x| f64::from(x)).collect();
    let e_x = (s.payload_pos_world - r.x_p).norm();
    let yaw = s.rotation().euler_angles().2;
    let e_w = s.omega_body.norm();
    let l = env.episode().cable_length;
    let e_dq = if l > 0.0 {
        (s.vel_world - s.payload_vel_world).norm() / l
    } else {
        0.0
    };
    let e_a = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    // The window holds five copies of the initial action: only the newest change is non-zero,
    // and under newest-first weighting it carries weight exp(0) = 1 of Σ exp(−i/4).
    let w: Vec<f64> = (0..5).map(|i| (-f64::from(i) / 4.0).exp()).collect();
    let newest = a
        .iter()
        .zip(&initial)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt();
    let e_da = w[0] * newest / w.iter().sum::<f64>();
    let t = |wk: f64, ak: f64, ek: f64| wk / w_sum * (-ak * ek).exp();
    let rx = t(1.0, 10.0, e_x);
    let ry = t(0.25, 4.0 / std::f64::consts::PI, yaw.abs());
    let rw = t(0.25, 4.0, e_w);
    let rq = t(0.1, 2.5, e_dq);
    let ra = t(0.25, 2.0, e_a);
    let rda = t(0.25, 10.0, e_da);
    let want = rx * (1.0 + ry + rw + rq) + ra + rda;
    // The env's initial action is f64; the copy read back here went through f32.
    assert!((out.reward - want).abs() < 1e-8, "{} vs {want}", out.reward);
    assert!((out.terms[RewardTerm::ActionRate] - rda).abs() < 1e-8);
    assert!((out.terms[RewardTerm::PayloadPosition] - rx).abs() < 1e-12);
}

#[test]
fn randomised_parameters_stay_in_their_ranges() {
    let cfg = EnvConfig::paper();
    let d = &cfg.randomization;
    let nominal = &cfg.sim;
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut masses = Vec::new();
    for _ in 0..500 {
        let ep = sample_episode(&cfg, &EpisodeOverrides::default(), &mut rng);
        let p = &ep.params;
        assert!(d.quad_mass_scale.contains(p.quad.mass / nominal.quad.mass));
        // The trace is invariant under the tilt: each principal moment was scaled in range.
        let tr: f64 = p.quad.inertia_diag.iter().sum();
        let tr0: f64 = nominal.quad.inertia_diag.iter().sum();
        assert!(tr >= 0.9 * tr0 - 1e-12 && tr <= 1.1 * tr0 + 1e-12);
        let tilted = p.quad.inertia_offdiag.iter().any(|x| *x != 0.0);
        assert!(tilted, "inertia frame tilted");
        for c in p.quad.com_offset_body {
            assert!(d.com_offset.contains(c));
        }
        for (g, k) in p
            .rotors
            .thrust_gains
            .iter()
            .zip(&p.rotors.yaw_moment_coeffs)
        {
            assert!(d.thrust_gain_scale.contains(*g));
            assert!(d.yaw_coeff_scale.contains(k.abs() / 0.025));
        }
        assert!(d.tau_up.contains(p.rotors.tau_up));
        assert!(d.tau_down.contains(p.rotors.tau_down));
        assert!(d.delay.contains(ep.delay));
        assert!(d.payload_mass.contains(p.payload.mass));
        assert!(d.cable_length.contains(p.payload.cable_length));
        p.validate().expect("every draw is a valid plant");
        masses.push(p.quad.mass);
    }
    let spread = masses.iter().cloned().fold(f64::MIN, f64::max)
        - masses.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.15, "the mass is actually drawn: spread {spread}");
}

#[test]
fn a_complete_observation_table_from_before_quad_point_keeps_the_centre_of_mass() {
    use roverfly_common::env::QuadPoint;
    // A run's config.toml written before the option: every other observation field.
    let mut full = roverfly_common::config::to_table(&EnvConfig::paper()).expect("table");
    if let Some(toml::Value::Table(o)) = full.get_mut("observation") {
        o.remove("quad_point");
    }
    let old = EnvConfig::from_table_with_overrides(full.clone(), &[]).expect("old");
    assert_eq!(old.observation.quad_point, QuadPoint::CentreOfMass);
    // A hand-written partial table, or none, takes the preset's body origin.
    let partial = EnvConfig::from_toml_str("[observation]\nhistory = 10\n").expect("partial");
    assert_eq!(partial.observation.quad_point, QuadPoint::BodyOrigin);
    assert_eq!(
        EnvConfig::paper().observation.quad_point,
        QuadPoint::BodyOrigin
    );
    // Named, it is what it says.
    let named = EnvConfig::from_table_with_overrides(
        full,
        &["observation.quad_point=\"body_origin\"".to_owned()],
    )
    .expect("named");
    assert_eq!(named.observation.quad_point, QuadPoint::BodyOrigin);
}

/// 2 000 episodes drawn in a row from one seeded generator.
fn draw_2000(cfg: &EnvConfig, seed: u64) -> Vec<roverfly_common::env::Episode> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..2000)
        .map(|_| sample_episode(cfg, &EpisodeOverrides::default(), &mut rng))
        .collect()
}

#[test]
fn the_corner_emphasis_draws_that_share_of_heavy_long_payloads_and_nothing_else_moves() {
    let mut cfg = EnvConfig::paper();
    let in_corner = |e: &roverfly_common::env::Episode| {
        e.params.payload.mass >= 0.15 && e.params.payload.cable_length >= 0.75
    };
    // Off: 1/16 of the uniform (m_P, l) square is the corner.
    let plain = draw_2000(&cfg, 5);
    let share = |eps: &[roverfly_common::env::Episode]| {
        eps.iter().filter(|e| in_corner(e)).count() as f64 / eps.len() as f64
    };
    assert!(
        (share(&plain) - 1.0 / 16.0).abs() < 0.02,
        "{}",
        share(&plain)
    );
    cfg.randomization.payload_corner_fraction = 0.4;
    cfg.validate().expect("valid");
    let emphasised = draw_2000(&cfg, 5);
    // 0.4 in the corner for sure, plus the corner's 1/16 of the other 0.6.
    let want = 0.4 + 0.6 / 16.0;
    assert!(
        (share(&emphasised) - want).abs() < 0.03,
        "{}",
        share(&emphasised)
    );
    for e in &emphasised {
        assert!(cfg
            .randomization
            .payload_mass
            .contains(e.params.payload.mass));
        assert!(cfg
            .randomization
            .cable_length
            .contains(e.params.payload.cable_length));
    }
    // The first episode's draws before the payload are the same: the option only adds a
    // draw after them.
    assert_eq!(plain[0].params.quad.mass, emphasised[0].params.quad.mass);
    assert_eq!(plain[0].delay, emphasised[0].delay);
    cfg.randomization.payload_corner_fraction = 1.0;
    assert!(draw_2000(&cfg, 6).iter().all(in_corner));
}

#[test]
fn the_no_payload_emphasis_draws_that_share_of_payload_free_episodes_and_nothing_else_moves() {
    // The reference profile, whose parity keeps the inertial masses fixed: a no-payload
    // episode here is the evaluation's no-payload condition exactly.
    let mut cfg = EnvConfig::reference();
    let payload_free = |e: &roverfly_common::env::Episode| {
        e.payload_mass == 0.0
            && e.cable_length == 0.0
            && e.params.payload.mass == 0.0
            && e.params.payload.cable_length == 0.0
            && !e.params.has_free_payload()
    };
    let share = |eps: &[roverfly_common::env::Episode]| {
        eps.iter().filter(|e| payload_free(e)).count() as f64 / eps.len() as f64
    };
    // Off, the uniform draw never lands on m_P = 0, l = 0 exactly.
    let plain = draw_2000(&cfg, 7);
    assert_eq!(share(&plain), 0.0);
    cfg.randomization.no_payload_fraction = 0.3;
    cfg.validate().expect("valid");
    let emphasised = draw_2000(&cfg, 7);
    // Binomial(2000, 0.3): the standard deviation of the share is 0.010.
    assert!(
        (share(&emphasised) - 0.3).abs() < 0.04,
        "{}",
        share(&emphasised)
    );
    // The first episode's draws before the payload are the same: the option only adds a draw
    // after them. The episodes with a payload draw it from the configured ranges.
    assert_eq!(plain[0].params.quad.mass, emphasised[0].params.quad.mass);
    assert_eq!(plain[0].delay, emphasised[0].delay);
    for e in emphasised.iter().filter(|e| !payload_free(e)) {
        assert!(cfg.randomization.payload_mass.contains(e.payload_mass));
        assert!(cfg.randomization.cable_length.contains(e.cable_length));
    }
    // A payload-free episode flies as the evaluation's no-payload condition does: the same
    // plant and start as the one drawn with the payload overridden to nothing.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    cfg.randomization.no_payload_fraction = 1.0;
    let forced = sample_episode(&cfg, &EpisodeOverrides::default(), &mut rng);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    cfg.randomization.no_payload_fraction = 0.0;
    let overridden = sample_episode(
        &cfg,
        &EpisodeOverrides {
            payload_mass: Some(0.0),
            cable_length: Some(0.0),
            ..EpisodeOverrides::default()
        },
        &mut rng,
    );
    assert!(payload_free(&forced));
    assert_eq!(forced.params.quad.mass, overridden.params.quad.mass);
    assert_eq!(
        forced.params.quad.inertial_mass,
        overridden.params.quad.inertial_mass
    );
    // Every draw after the extra one is offset by one number, so the starts differ; the
    // payload the start is placed for does not.
    assert_eq!(forced.payload_mass, overridden.payload_mass);
    assert_eq!(forced.cable_length, overridden.cable_length);
    // Evaluations fly without it.
    cfg.randomization.no_payload_fraction = 0.5;
    assert_eq!(
        cfg.without_training_emphasis()
            .randomization
            .no_payload_fraction,
        0.0
    );
}

/// Mean total rotor thrust while a calm episode hovers under the env's hover action for the
/// given quadrotor mass scale.
fn hover_thrust(mass_scale: f64, payload: f64) -> f64 {
    hover_thrust_on(mass_scale, payload, 1.0)
}

/// [`hover_thrust`] on a cable of `length` m (0: the payload rides rigidly at the hook).
fn hover_thrust_on(mass_scale: f64, payload: f64, length: f64) -> f64 {
    let mut cfg = EnvConfig::paper();
    cfg.randomization = RandomizationConfig {
        quad_mass_scale: Range::fixed(mass_scale),
        payload_mass: Range::fixed(payload),
        cable_length: Range::fixed(length),
        ..RandomizationConfig::nominal(&cfg.sim)
    };
    cfg.task.kind = TaskKind::Hover;
    cfg.noise.enabled = false;
    cfg.initial.cable_tilt = 0.0;
    cfg.initial.cable_slack = 0.0;
    cfg.initial.attitude = 0.0;
    cfg.initial.body_rate = 0.0;
    cfg.initial.velocity = 0.0;
    let mut env = Env::new(Arc::new(cfg), 4, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let a = env.hover_action();
    let mut sum = 0.0;
    for _ in 0..50 {
        env.step(&a, &mut obs).expect("step");
        let t = env.sim().rotor_thrusts();
        sum += t.iter().sum::<f64>();
    }
    let z_drift = (env.sim().state().vel_world.z).abs();
    assert!(
        z_drift < 0.05,
        "hover action holds altitude ({z_drift} m/s)"
    );
    sum / 50.0
}

#[test]
fn a_payload_carried_rigidly_is_in_the_hover_thrust() {
    let rigid = hover_thrust_on(1.0, 0.2, 0.0);
    assert!((rigid - (0.835 + 0.2) * 9.81).abs() < 0.05, "{rigid}");
}

#[test]
fn a_heavier_randomised_quadrotor_needs_more_hover_thrust() {
    let light = hover_thrust(0.9, 0.1);
    let heavy = hover_thrust(1.1, 0.1);
    let m = 0.835;
    assert!((light - (0.9 * m + 0.1) * 9.81).abs() < 0.05, "{light}");
    assert!((heavy - (1.1 * m + 0.1) * 9.81).abs() < 0.05, "{heavy}");
    assert!(heavy - light > 1.5);
}

#[test]
fn randomised_com_and_inertia_change_the_response() {
    // The same seed and action with and without CoM/inertia randomisation: the attitude
    // trajectories differ, so both act on the physics.
    let run = |rand_com: bool| {
        let mut cfg = EnvConfig::paper();
        let nominal = RandomizationConfig::nominal(&cfg.sim);
        cfg.randomization = RandomizationConfig {
            com_offset: if rand_com {
                Range::new(0.02, 0.02)
            } else {
                Range::fixed(0.0)
            },
            inertia_tilt_deg: if rand_com {
                Range::fixed(5.0)
            } else {
                Range::fixed(0.0)
            },
            ..nominal
        };
        cfg.noise.enabled = false;
        let mut env = Env::new(Arc::new(cfg), 4, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let a = env.hover_action();
        for _ in 0..20 {
            env.step(&a, &mut obs).expect("step");
        }
        env.sim().state().omega_body
    };
    let d = (run(true) - run(false)).norm();
    assert!(d > 1e-2, "CoM offset changes the body rates: {d}");
}

fn rollout(n: usize, threads: usize, steps: usize) -> (Vec<f32>, Vec<f32>, usize) {
    let cfg = Arc::new(EnvConfig::paper());
    let mut v = VecEnv::new(cfg, n, 123, threads).expect("vec env");
    let a = v.action_dim();
    let mut obs_log = Vec::new();
    let mut rew_log = Vec::new();
    let mut finished = 0;
    for k in 0..steps {
        let acts: Vec<f32> = (0..n * a)
            .map(|i| (0.3 * ((k * 7 + i) as f32).sin()) - if i % a == 0 { 0.4 } else { 0.0 })
            .collect();
        v.step(&acts).expect("step");
        // Env 0 and 1 are in every batch; log them.
        obs_log.extend_from_slice(&v.observations()[..2 * v.obs_dim()]);
        rew_log.extend_from_slice(&v.rewards()[..2]);
        finished += v.finished().iter().filter(|f| f.env < 2).count();
    }
    (obs_log, rew_log, finished)
}

#[test]
fn same_seed_is_bitwise_identical_whatever_the_batch_size_or_threads() {
    let (o1, r1, f1) = rollout(2, 1, 300);
    let (o2, r2, f2) = rollout(7, 1, 300);
    let (o3, r3, f3) = rollout(7, 3, 300);
    assert!(f1 > 0, "episodes ended and reset during the rollout");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&o1), bits(&o2));
    assert_eq!(bits(&o1), bits(&o3));
    assert_eq!(bits(&r1), bits(&r2));
    assert_eq!(bits(&r1), bits(&r3));
    assert_eq!((f1, f1), (f2, f3));
    // A different seed differs.
    let cfg = Arc::new(EnvConfig::paper());
    let v = VecEnv::new(Arc::clone(&cfg), 2, 124, 1).expect("vec env");
    let w = VecEnv::new(cfg, 2, 123, 1).expect("vec env");
    assert_ne!(v.observations(), w.observations());
}

#[test]
fn vec_env_reports_final_observations_and_episode_stats() {
    let mut cfg = EnvConfig::paper();
    cfg.episode_steps = 20;
    let mut v = VecEnv::new(Arc::new(cfg), 3, 9, 1).expect("vec env");
    let a = v.action_dim();
    let hover: Vec<f32> = v.envs().iter().flat_map(|e| e.hover_action()).collect();
    for k in 1..=20 {
        v.step(&hover).expect("step");
        if k < 20 {
            assert!(v
                .finished()
                .iter()
                .all(|f| f.stats.end != EpisodeEnd::Truncated));
        }
    }
    let truncated: Vec<_> = v
        .finished()
        .iter()
        .filter(|f| f.stats.end == EpisodeEnd::Truncated)
        .collect();
    assert!(!truncated.is_empty(), "hover survives 20 steps in some env");
    for f in truncated {
        assert!(v.truncated()[f.env]);
        assert_eq!(f.stats.length, 20);
        let d = v.obs_dim();
        let final_row = &v.final_observations()[f.env * d..(f.env + 1) * d];
        let new_row = &v.observations()[f.env * d..(f.env + 1) * d];
        assert_ne!(final_row, new_row, "reset wrote a fresh first observation");
        assert!(f.stats.payload_rmse.is_finite() && f.stats.episode_return > 0.0);
    }
    // Wrong batch shapes and NaN actions are refused with their names.
    let err = v.step(&hover[..a]).expect_err("short batch");
    assert!(matches!(err, EnvError::BufferLength { .. }), "{err}");
    let mut bad = hover.clone();
    bad[a + 1] = f32::NAN;
    let err = v.step(&bad).expect_err("NaN");
    assert!(
        matches!(err, EnvError::NonFiniteAction { env: 1, index: 1, value } if value.is_nan()),
        "{err}"
    );
    assert!(err.to_string().contains("environment 1"), "{err}");
    // The refused batch moved nothing.
    let steps: Vec<u32> = v.envs().iter().map(|e| e.steps()).collect();
    assert!(v.step(&bad).is_err());
    assert_eq!(
        steps,
        v.envs().iter().map(|e| e.steps()).collect::<Vec<_>>()
    );
    // So is a bad observed batch, by its own name, before anything moves.
    let err = v
        .step_observing(&hover, &hover[..a])
        .expect_err("short batch");
    assert!(
        matches!(
            err,
            EnvError::BufferLength {
                what: "observed action batch",
                ..
            }
        ),
        "{err}"
    );
    let err = v.step_observing(&hover, &bad).expect_err("NaN");
    assert!(
        matches!(
            err,
            EnvError::NonFiniteAction {
                env: 1,
                index: 1,
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(
        steps,
        v.envs().iter().map(|e| e.steps()).collect::<Vec<_>>()
    );
}

#[test]
fn overrides_pin_payload_and_trajectory() {
    let cfg = Arc::new(EnvConfig::paper());
    let mut env = Env::new(cfg, 1, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    let tr = roverfly_common::env::Trajectory::hover([1.0, 2.0, 4.0], 30.0);
    let o = EpisodeOverrides {
        payload_mass: Some(0.2),
        cable_length: Some(1.0),
        trajectory: Some(tr),
    };
    env.reset_with(&o, &mut obs).expect("reset");
    assert_eq!(env.episode().payload_mass, 0.2);
    assert_eq!(env.episode().cable_length, 1.0);
    assert_eq!(env.episode().trajectory, tr);
    let b = env.layout().block("payload_mass").expect("block").offset;
    assert_eq!((obs[b], obs[b + 1]), (0.2, 1.0));
    // No payload: m_P = 0 or l = 0 both mean the quadrotor alone, reported as (0, 0).
    for (m, l) in [(0.0, 0.7), (0.15, 0.0)] {
        let o = EpisodeOverrides {
            payload_mass: Some(m),
            cable_length: Some(l),
            trajectory: None,
        };
        env.reset_with(&o, &mut obs).expect("reset");
        assert_eq!((obs[b], obs[b + 1]), (0.0, 0.0), "({m}, {l})");
        let s = env.sim().state();
        let q = UnitQuaternion::from_quaternion(s.attitude);
        let hook = s.pos_world + q * env.sim().params().hook_from_com_body();
        assert!((s.payload_pos_world - hook).norm() < 1e-12);
    }
}

#[test]
fn bad_configurations_are_refused_with_the_field_and_range() {
    let cases: [(&str, &str); 11] = [
        (
            "[randomization]\npayload_corner_fraction = 1.5\n",
            "randomization.payload_corner_fraction",
        ),
        (
            "[randomization]\nno_payload_fraction = -0.1\n",
            "randomization.no_payload_fraction",
        ),
        (
            "[randomization]\npayload_mass = [0.3, 0.2]\n",
            "randomization.payload_mass",
        ),
        (
            "[randomization]\ncable_length = [-1.0, 1.0]\n",
            "randomization.cable_length",
        ),
        ("[observation]\nhistory = 100\n", "observation.history"),
        ("[observation]\npreview = 0\n", "observation.preview"),
        ("[sim.quad]\nmass = -0.5\n", "quad.mass"),
        (
            "profile = \"reference\"\n[observation]\nhistory = 10\n",
            "observation.history",
        ),
        (
            "profile = \"reference\"\n[action]\nkind = \"ctbr\"\n",
            "action.kind",
        ),
        ("[task]\nramp = 0.0\n", "task.ramp"),
        ("profile = \"nonsense\"\n", "profile"),
    ];
    for (text, field) in cases {
        let err = EnvConfig::from_toml_str(text).expect_err(text);
        let msg = err.to_string();
        assert!(msg.contains(field), "{text:?}: {msg}");
    }
    let err = EnvConfig::from_toml_str("[observation]\nhistroy = 5\n").expect_err("typo");
    assert!(err.to_string().contains("histroy"), "{err}");
    let err = EnvConfig::from_toml_str("[randomization]\npayload_mass = [0.3, 0.2]\n")
        .expect_err("empty range");
    assert!(err.to_string().contains("lo <= hi"), "{err}");
}

#[test]
fn profiles_load_from_toml_and_from_the_shipped_files() {
    let paper = EnvConfig::from_toml_str("").expect("empty is the paper preset");
    assert_eq!(paper, EnvConfig::paper());
    let reference = EnvConfig::from_toml_str("profile = \"reference\"\n").expect("reference");
    assert_eq!(reference, EnvConfig::reference());
    let tweaked =
        EnvConfig::from_toml_str("[observation]\nhistory = 10\npreview = 3\n").expect("tweaked");
    assert_eq!(
        (tweaked.observation.history, tweaked.observation.preview),
        (10, 3)
    );
    assert_eq!(tweaked.reward, EnvConfig::paper().reward);
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/env");
    for name in ["paper.toml", "reference.toml", "hover.toml"] {
        let cfg = EnvConfig::from_toml_file(format!("{root}/{name}")).expect(name);
        Env::new(Arc::new(cfg), 0, 0).expect(name);
    }
    assert_eq!(
        EnvConfig::from_toml_file(format!("{root}/reference.toml")).expect("file"),
        EnvConfig::reference()
    );
    let err = EnvConfig::from_toml_file(format!("{root}/missing.toml")).expect_err("missing");
    assert!(err.to_string().contains("missing.toml"), "{err}");
}

#[test]
fn impulse_disturbances_push_the_quadrotor() {
    let run = |enabled: bool| {
        let mut cfg = EnvConfig::paper();
        cfg.randomization = RandomizationConfig::nominal(&cfg.sim);
        cfg.noise.enabled = false;
        cfg.initial = roverfly_common::env::InitialStateConfig {
            position: 0.0,
            velocity: 0.0,
            attitude: 0.0,
            body_rate: 0.0,
            cable_tilt: 0.0,
            cable_tilt_min: 0.0,
            cable_slack: 0.0,
        };
        cfg.task.kind = TaskKind::Hover;
        cfg.disturbances.enabled = enabled;
        cfg.disturbances.duration = Range::fixed(0.3);
        let mut env = Env::new(Arc::new(cfg), 6, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let a = env.hover_action();
        for _ in 0..30 {
            env.step(&a, &mut obs).expect("step");
        }
        (env.sim().state().vel_world, env.episode().params.quad.mass)
    };
    let (calm, _) = run(false);
    let (pushed, m) = run(true);
    assert!(calm.norm() < 1e-3, "{calm}");
    // |F| ≤ 0.5 N per axis for 0.3 s on ~0.94 kg: at most ~0.16 m/s per axis, and clearly
    // non-zero.
    let dv = pushed - calm;
    assert!(dv.norm() > 1e-3, "{dv}");
    assert!(dv.amax() < 0.5 * 0.3 / m + 0.02, "{dv}");
}

#[test]
fn training_settings_act_in_training_and_evaluations_fly_without_them() {
    // Zero thrust as above: the protocol's 2 m/s velocity bound ends the fall after 18–26
    // steps. With the training table's looser bounds (4 m/s, 2 m) the same fall runs until
    // v = 4 m/s (≈ 0.41 s) and ends on the velocity bound again.
    let fall = |cfg: EnvConfig| {
        let mut env = Env::new(Arc::new(cfg), 2, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        for _ in 0..200 {
            let out = env.step(&[-1.0, 0.0, 0.0, 0.0], &mut obs).expect("step");
            if let Some(stats) = out.finished {
                return (stats.length, out.terminated);
            }
        }
        panic!("the fall never ended");
    };
    let mut cfg = EnvConfig::paper();
    cfg.episode_steps = 200;
    let protocol = fall(cfg.clone());
    cfg.training.max_payload_velocity_error = Some(4.0);
    cfg.training.max_payload_position_error = Some(2.0);
    cfg.validate().expect("valid");
    let trained = fall(cfg.clone());
    assert_eq!(protocol.1, Some(TerminationCause::PayloadVelocityError));
    assert!((18..=26).contains(&protocol.0), "{}", protocol.0);
    assert_eq!(trained.1, Some(TerminationCause::PayloadVelocityError));
    assert!((38..=48).contains(&trained.0), "{}", trained.0);
    // Evaluations strip the table: the same draws give the protocol's episode bit for bit.
    assert!(cfg.without_training_emphasis().training.is_empty());
    assert_eq!(fall(cfg.without_training_emphasis()), protocol);
    // The position bound alone: 2 m/s is still the bound, so the fall ends as before.
    let mut pos_only = EnvConfig::paper();
    pos_only.episode_steps = 200;
    pos_only.training.max_payload_position_error = Some(2.0);
    assert_eq!(fall(pos_only), protocol);

    // A shorter training episode truncates there; evaluations fly the full length.
    let mut short = calm(EnvConfig::paper());
    short.episode_steps = 40;
    short.training.episode_steps = Some(15);
    let length = |cfg: EnvConfig| {
        let mut env = Env::new(Arc::new(cfg), 2, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let hover = env.hover_action();
        for k in 1..=40u32 {
            let out = env.step(&hover, &mut obs).expect("step");
            assert!(out.terminated.is_none());
            if out.truncated {
                return k;
            }
        }
        panic!("no truncation");
    };
    assert_eq!(length(short.clone()), 15);
    assert_eq!(length(short.without_training_emphasis()), 40);
}

#[test]
fn a_training_cable_tilt_replaces_the_start_tilt_only_in_training() {
    // Horizontal distance between the hook and the payload at each reset.
    let offsets = |cfg: EnvConfig| {
        let mut env = Env::new(Arc::new(cfg), 7, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        (0..40)
            .map(|_| {
                env.reset(&mut obs).expect("reset");
                let s = env.sim().state();
                let q = UnitQuaternion::from_quaternion(s.attitude);
                let hook = s.pos_world + q * env.sim().params().hook_from_com_body();
                let d = hook - s.payload_pos_world;
                (d.x * d.x + d.y * d.y).sqrt()
            })
            .collect::<Vec<f64>>()
    };
    let mut cfg = EnvConfig::paper();
    cfg.randomization.payload_mass = Range::fixed(0.2);
    cfg.randomization.cable_length = Range::fixed(1.0);
    cfg.training.cable_tilt = Some(0.0);
    assert!(offsets(cfg.clone()).iter().all(|d| *d < 1e-9));
    // The protocol's starts tilt up to 30°: up to l·sin 30° = 0.5 m to the side.
    let eval = offsets(cfg.without_training_emphasis());
    assert!(eval.iter().any(|d| *d > 0.3), "{eval:?}");
    assert!(eval.iter().all(|d| *d <= 0.5 + 1e-9), "{eval:?}");
}

#[test]
fn the_training_table_is_read_checked_and_kept() {
    let cfg = EnvConfig::from_toml_str(
        "[training]\nepisode_steps = 1500\nmax_payload_position_error = 1.0\ncable_tilt = 0.6\n",
    )
    .expect("parses");
    assert_eq!(cfg.training.episode_steps, Some(1500));
    assert_eq!(cfg.training.max_payload_position_error, Some(1.0));
    assert_eq!(cfg.training.max_payload_velocity_error, None);
    let trained = cfg.as_trained();
    assert_eq!(trained.episode_steps, 1500);
    assert_eq!(trained.termination.max_payload_position_error, 1.0);
    assert_eq!(trained.termination.max_payload_velocity_error, 2.0);
    assert_eq!(trained.initial.cable_tilt, 0.6);
    assert!(trained.training.is_empty());
    // A saved run's configuration keeps the table.
    let table = roverfly_common::env::layered::to_table(&cfg).expect("table");
    let back = EnvConfig::from_table_with_overrides(table, &[]).expect("reads back");
    assert_eq!(back, cfg);
    for (text, field) in [
        (
            "[training]\nmax_payload_position_error = -1.0",
            "training.max_payload_position_error",
        ),
        (
            "[training]\nmax_payload_velocity_error = 0.0",
            "training.max_payload_velocity_error",
        ),
        ("[training]\nepisode_steps = 0", "training.episode_steps"),
        ("[training]\ncable_tilt = 4.0", "training.cable_tilt"),
    ] {
        let e = EnvConfig::from_toml_str(text).expect_err(text).to_string();
        assert!(e.contains(field), "{text}: {e}");
    }
    let e = EnvConfig::from_toml_str("[training]\ntermination = 1.0")
        .expect_err("unknown key")
        .to_string();
    assert!(e.contains("termination"), "{e}");
}

#[test]
fn training_flies_a_failed_start_again_up_to_the_retry_limit() {
    // Zero thrust fails every start on the velocity bound after 18–26 steps (0.18–0.26 s).
    // Each entry: the episode flown and how many times in a row its start had been retried.
    let falls = |cfg: EnvConfig, n: usize| {
        let mut env = Env::new(Arc::new(cfg), 4, 1).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let mut flown = Vec::new();
        for _ in 0..n {
            flown.push((env.episode().clone(), env.start_retries()));
            let mut ended = false;
            for _ in 0..200 {
                let out = env.step(&[-1.0, 0.0, 0.0, 0.0], &mut obs).expect("step");
                if out.finished.is_some() {
                    assert!(out.terminated.is_some());
                    ended = true;
                    break;
                }
            }
            assert!(ended, "the fall ends the episode");
            env.reset(&mut obs).expect("reset");
        }
        flown
    };
    let mut cfg = EnvConfig::paper();
    cfg.episode_steps = 200;
    cfg.training.failed_start_retries = Some(2);
    cfg.validate().expect("valid");
    let f = falls(cfg.clone(), 7);
    assert_eq!(
        f.iter().map(|(_, r)| *r).collect::<Vec<_>>(),
        [0, 1, 2, 0, 1, 2, 0]
    );
    assert!(
        f[0].0 == f[1].0 && f[1].0 == f[2].0,
        "the same start, flown again"
    );
    assert!(f[3].0 == f[4].0 && f[4].0 == f[5].0);
    assert!(
        f[2].0 != f[3].0 && f[5].0 != f[6].0,
        "a new start after the limit"
    );
    // A failure after the window is not retried (the falls end after 0.18 s).
    cfg.training.retry_failures_within = Some(0.1);
    let late = falls(cfg.clone(), 4);
    assert!(late.iter().all(|(_, r)| *r == 0));
    assert!(late.windows(2).all(|w| w[0].0 != w[1].0));
    cfg.training.retry_failures_within = Some(0.5);
    assert_eq!(falls(cfg.clone(), 3)[1].1, 1);
    // Evaluations never retry; without the setting the draws are the plain run's.
    let eval = falls(cfg.without_training_emphasis(), 4);
    let mut plain = EnvConfig::paper();
    plain.episode_steps = 200;
    let plain = falls(plain, 4);
    assert!(eval.iter().all(|(_, r)| *r == 0));
    assert_eq!(
        eval.iter().map(|(e, _)| e.clone()).collect::<Vec<_>>(),
        plain.iter().map(|(e, _)| e.clone()).collect::<Vec<_>>()
    );

    // A batch retries inside its automatic reset: the failed environment starts again
    // from the same draws.
    let mut batch = EnvConfig::paper();
    batch.episode_steps = 30;
    batch.training.failed_start_retries = Some(1);
    let mut v = VecEnv::new(Arc::new(batch), 2, 3, 1).expect("envs");
    let first: Vec<_> = v.envs().iter().map(|e| e.episode().clone()).collect();
    let hover = v.envs()[1].hover_action();
    let a = v.action_dim();
    let mut acts = vec![0.0f32; 2 * a];
    acts[0] = -1.0;
    acts[a..].copy_from_slice(&hover);
    let mut failed = false;
    for _ in 0..30 {
        v.step(&acts).expect("step");
        if v.terminated()[0] {
            failed = true;
            break;
        }
    }
    assert!(failed, "the falling environment fails");
    assert_eq!(v.envs()[0].episode(), &first[0]);
    assert_eq!(v.envs()[0].start_retries(), 1);

    // Checked by name.
    for (text, field) in [
        (
            "[training]\nfailed_start_retries = 5000",
            "training.failed_start_retries",
        ),
        (
            "[training]\nretry_failures_within = 1.0",
            "training.retry_failures_within",
        ),
        (
            "[training]\nfailed_start_retries = 2\nretry_failures_within = -1.0",
            "training.retry_failures_within",
        ),
    ] {
        let e = EnvConfig::from_toml_str(text).expect_err(text).to_string();
        assert!(e.contains(field), "{text}: {e}");
    }
}

#[test]
fn a_termination_penalty_lowers_only_the_terminating_step_and_only_in_training() {
    // The same start flown with zero thrust (it fails on the velocity bound after 18–26 steps)
    // and with the hover action (it reaches the time limit): with the penalty, the step that
    // terminates earns exactly `penalty` less, every other step and every truncation the same.
    let fly = |cfg: &EnvConfig, action: &[f32]| {
        let mut env = Env::new(Arc::new(cfg.clone()), 4, 1).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let act = if action.is_empty() {
            env.hover_action()
        } else {
            action.to_vec()
        };
        let mut rewards = Vec::new();
        loop {
            let out = env.step(&act, &mut obs).expect("step");
            rewards.push(out.reward);
            if let Some(stats) = out.finished {
                return (rewards, out.terminated, stats.episode_return);
            }
        }
    };
    let mut plain = EnvConfig::paper();
    plain.episode_steps = 60;
    let mut penalised = plain.clone();
    penalised.training.termination_penalty = Some(25.0);
    penalised.validate().expect("valid");

    let fall = [-1.0f32, 0.0, 0.0, 0.0];
    let (r0, end0, ret0) = fly(&plain, &fall);
    let (r1, end1, ret1) = fly(&penalised, &fall);
    assert!(end0.is_some() && end0 == end1, "both fall the same way");
    assert_eq!(r0.len(), r1.len());
    let n = r0.len();
    assert_eq!(
        r0[..n - 1],
        r1[..n - 1],
        "the steps before the end are untouched"
    );
    assert_eq!(r1[n - 1], r0[n - 1] - 25.0);
    assert!((ret1 - (ret0 - 25.0)).abs() < 1e-9, "{ret0} {ret1}");

    let (h0, hend0, _) = fly(&plain, &[]);
    let (h1, hend1, _) = fly(&penalised, &[]);
    assert!(
        hend0.is_none() && hend1.is_none(),
        "the hover reaches the time limit"
    );
    assert_eq!(h0, h1, "a truncation is not penalised");

    // Evaluations fly without it.
    let (e, _, _) = fly(&penalised.without_training_emphasis(), &fall);
    assert_eq!(e, r0);

    for text in [
        "[training]\ntermination_penalty = -1.0",
        "[training]\ntermination_penalty = nan",
        "[training]\ntermination_penalty = 1e7",
    ] {
        let err = EnvConfig::from_toml_str(text).expect_err(text).to_string();
        assert!(
            err.contains("training.termination_penalty"),
            "{text}: {err}"
        );
    }
}

#[test]
fn training_starts_can_be_drawn_from_the_hard_end_of_the_cable_tilt() {
    // The cable's tilt at the start, from the payload to the hook (where the sampler puts
    // the quadrotor a cable length away), of `n` training starts of stream 1.
    let tilts = |cfg: &EnvConfig, n: usize| {
        let mut env = Env::new(Arc::new(cfg.clone()), 11, 1).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        let mut out = Vec::new();
        for _ in 0..n {
            env.reset(&mut obs).expect("reset");
            let ep = env.episode();
            let s = &ep.initial;
            let hook = s.pos_world + s.rotation() * ep.params.hook_from_com_body();
            let d = hook - s.payload_pos_world;
            if d.norm() > 0.05 {
                out.push(d.x.hypot(d.y).atan2(d.z));
            }
        }
        out
    };
    let plain = EnvConfig::paper();
    let max = plain.initial.cable_tilt;
    let mut hard = plain.clone();
    hard.training.cable_tilt_min = Some(0.4);
    hard.validate().expect("valid");

    let t = tilts(&hard, 300);
    assert!(t.len() > 250, "most starts have a cable: {}", t.len());
    assert!(
        t.iter().all(|&x| (0.4 - 1e-9..=max + 1e-9).contains(&x)),
        "every tilt in [0.4, π/6]: {t:?}"
    );
    let plain_t = tilts(&plain, 300);
    assert!(
        plain_t.iter().filter(|&&x| x < 0.4).count() > 150,
        "the plain draw is U(0, π/6)"
    );
    // The same number of draws: everything but the tilt is the plain run's.
    let first = |cfg: &EnvConfig| {
        Env::new(Arc::new(cfg.clone()), 11, 1)
            .expect("env")
            .episode()
            .clone()
    };
    let (a, b) = (first(&plain), first(&hard));
    assert_eq!(a.params, b.params);
    assert_eq!(a.trajectory, b.trajectory);
    assert_eq!(a.initial.payload_pos_world, b.initial.payload_pos_world);
    assert_ne!(a.initial.pos_world, b.initial.pos_world);
    // A zero minimum is the plain draw to the bit, and evaluations fly without the setting.
    let mut zero = plain.clone();
    zero.training.cable_tilt_min = Some(0.0);
    assert_eq!(first(&zero), a);
    assert_eq!(first(&hard.without_training_emphasis()), a);

    for text in [
        "[training]\ncable_tilt_min = -0.1",
        "[training]\ncable_tilt_min = 0.6",
        "[training]\ncable_tilt = 0.3\ncable_tilt_min = 0.4",
        "[initial]\ncable_tilt_min = 0.4\n[training]\ncable_tilt = 0.3",
    ] {
        let err = EnvConfig::from_toml_str(text).expect_err(text).to_string();
        assert!(err.contains("training.cable_tilt_min"), "{text}: {err}");
    }
    let err = EnvConfig::from_toml_str("[initial]\ncable_tilt_min = 0.6")
        .expect_err("above the largest tilt")
        .to_string();
    assert!(err.contains("initial.cable_tilt_min"), "{err}");
}
