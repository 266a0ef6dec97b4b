//! Reference trajectories: exact derivatives, a C¹ window, the cable direction and the
//! quadrotor reference, the speed cap, and reproducible held-out sets.

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{held_out_set, EnvConfig, TaskConfig, TaskKind, Trajectory};

const G: f64 = 9.81;

fn sample(seed: u64) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Trajectory::sample(&TaskConfig::default(), 30.0, &mut rng)
}

/// Central difference of `f` at `t`.
fn fd(f: impl Fn(f64) -> Vector3<f64>, t: f64, h: f64) -> Vector3<f64> {
    (f(t + h) - f(t - h)) / (2.0 * h)
}

fn assert_close(got: Vector3<f64>, want: Vector3<f64>, tol: f64, what: &str, t: f64) {
    let err = (got - want).norm();
    let scale = want.norm().max(1.0);
    assert!(
        err <= tol * scale,
        "{what} at t = {t}: {got} vs {want} (err {err:.3e})"
    );
}

/// Times inside the motion, in the ramps and in the hover segments, away from the joints
/// where the window's third derivative jumps.
const TIMES: [f64; 9] = [1.0, 5.7, 6.5, 7.9, 12.3, 19.0, 22.4, 23.6, 28.0];

#[test]
fn payload_derivatives_match_finite_differences() {
    for seed in 0..20 {
        let tr = sample(seed);
        for t in TIMES {
            let p = tr.payload(t);
            let h = 1e-5;
            assert_close(p.vel, fd(|t| tr.payload(t).pos, t, h), 1e-7, "velocity", t);
            assert_close(
                p.acc,
                fd(|t| tr.payload(t).vel, t, h),
                1e-7,
                "acceleration",
                t,
            );
            assert_close(p.jerk, fd(|t| tr.payload(t).acc, t, h), 1e-7, "jerk", t);
            assert_close(p.snap, fd(|t| tr.payload(t).jerk, t, h), 1e-6, "snap", t);
        }
    }
}

#[test]
fn cable_direction_and_quadrotor_reference_derivatives_match_finite_differences() {
    for seed in 0..20 {
        let tr = sample(seed);
        for l in [0.0, 0.5, 1.0] {
            for t in TIMES {
                let r = tr.point(t, G, l);
                let h = 1e-5;
                assert_close(r.q_dot, fd(|t| tr.point(t, G, l).q, t, h), 1e-7, "q_dot", t);
                assert_close(
                    r.q_ddot,
                    fd(|t| tr.point(t, G, l).q_dot, t, h),
                    1e-6,
                    "q_ddot",
                    t,
                );
                assert_close(r.v_q, fd(|t| tr.point(t, G, l).x_q, t, h), 1e-7, "v_Q", t);
                assert_close(r.a_q, fd(|t| tr.point(t, G, l).v_q, t, h), 1e-6, "a_Q", t);
            }
        }
    }
}

#[test]
fn window_is_c1_at_its_joints_and_matches_the_paper() {
    let tr = sample(3);
    let (ts, te, d) = (tr.t_start, tr.t_end, tr.ramp);
    assert_eq!((ts, te, d), (5.0, 25.0, 3.0));
    for joint in [ts, ts + d, te - d, te] {
        let eps = 1e-9;
        let a = tr.window(joint - eps);
        let b = tr.window(joint + eps);
        assert!((a[0] - b[0]).abs() < 1e-8, "w jumps at {joint}");
        assert!((a[1] - b[1]).abs() < 1e-8, "w' jumps at {joint}");
    }
    // The paper's piecewise definition.
    for t in [
        0.0, 4.9, 5.0, 6.0, 7.5, 8.0, 15.0, 22.0, 23.5, 25.0, 27.0, 30.0,
    ] {
        let want = if t < ts || t > te {
            0.0
        } else if t < ts + d {
            let a = (t - ts) / d;
            3.0 * a * a - 2.0 * a * a * a
        } else if t <= te - d {
            1.0
        } else {
            let b = (te - t) / d;
            3.0 * b * b - 2.0 * b * b * b
        };
        assert!((tr.window(t)[0] - want).abs() < 1e-12, "w({t})");
    }
}

#[test]
fn q_is_unit_and_the_quadrotor_is_a_cable_length_above() {
    for seed in 0..50 {
        let tr = sample(seed);
        for l in [0.0, 0.3, 1.0] {
            for k in 0..=300 {
                let t = f64::from(k) * 0.1;
                let r = tr.point(t, G, l);
                assert!((r.q.norm() - 1.0).abs() < 1e-12, "|q| at {t}");
                assert!(
                    ((r.x_q - r.x_p).norm() - l).abs() < 1e-12,
                    "|x_Q − x_P| at {t}"
                );
                // The cable hangs below the quadrotor.
                assert!(r.q.z < 0.0);
            }
            // Hover segments: straight down, quadrotor l above the payload.
            let r = tr.point(2.0, G, l);
            assert!((r.q + Vector3::z()).norm() < 1e-15);
            assert!((r.x_q - r.x_p - Vector3::z() * l).norm() < 1e-15);
        }
    }
}

#[test]
fn ranges_phases_offset_and_speed_cap() {
    let task = TaskConfig::default();
    for seed in 0..200 {
        let tr = sample(seed);
        for i in 0..3 {
            let f = tr.angular_frequency[i] / std::f64::consts::TAU;
            assert!(task.frequency_hz[i].contains(f));
            assert!(task.amplitude[i].contains(tr.amplitude[i]));
            assert!(task.phases.contains(&tr.phase[i]));
            assert!(task.offset[i].contains(tr.offset[i]));
        }
        assert_eq!(tr.payload(0.0).pos, Vector3::from(tr.offset));
    }
    // A fast family is scaled down to the cap (dividing, unlike the reference code).
    let fast = TaskConfig {
        frequency_hz: [roverfly_common::env::Range::new(1.0, 1.0); 3],
        amplitude: [roverfly_common::env::Range::new(2.0, 2.0); 3],
        ..TaskConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let tr = Trajectory::sample(&fast, 30.0, &mut rng);
    let peak = (0..3)
        .map(|i| (tr.amplitude[i] * tr.angular_frequency[i]).abs())
        .fold(0.0, f64::max);
    assert!((peak - fast.max_speed).abs() < 1e-12, "peak {peak}");
}

#[test]
fn hover_task_holds_its_point() {
    let task = TaskConfig {
        kind: TaskKind::Hover,
        ..TaskConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let tr = Trajectory::sample(&task, 30.0, &mut rng);
    for t in [0.0, 6.0, 15.0, 29.0] {
        let r = tr.point(t, G, 1.0);
        assert_eq!(r.x_p, Vector3::from(tr.offset));
        assert_eq!(r.v_p, Vector3::zeros());
    }
}

#[test]
fn reference_quirk_zeroes_the_cable_direction_in_hover_only() {
    let cfg = EnvConfig::reference();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let tr = Trajectory::sample(&cfg.task, 30.0, &mut rng);
    let r = tr.point(2.0, G, 1.0);
    assert_eq!(r.q, Vector3::zeros());
    assert_eq!(r.x_q, r.x_p);
    let r = tr.point(12.0, G, 1.0);
    assert!((r.q.norm() - 1.0).abs() < 1e-12);
}

#[test]
fn held_out_sets_are_named_by_their_seed() {
    let task = TaskConfig::default();
    let a = held_out_set(&task, 30.0, 1_000_001, 8);
    let b = held_out_set(&task, 30.0, 1_000_001, 8);
    let c = held_out_set(&task, 30.0, 1_000_002, 8);
    assert_eq!(a, b);
    assert_ne!(a, c);
    // Every trajectory is distinct.
    for i in 0..a.len() {
        for j in 0..i {
            assert_ne!(a[i], a[j]);
        }
    }
}

/// The reference code's derivatives (`task.omit_window_curvature`): per axis, with
/// P = A(1 − cos θ), θ = ωt + φ and the cubic window w, the acceleration is w P̈ + 2 ẇ Ṗ, the
/// jerk w P⃛ + 3 ẇ P̈ and the snap w P⁗ + 4 ẇ P⃛ (the code's closed forms); position and
/// velocity are the exact ones, and in the middle of the motion (ẇ = ẅ = 0) all of it is exact.
#[test]
fn window_curvature_quirk_is_the_reference_codes_closed_form() {
    let task = TaskConfig {
        omit_window_curvature: true,
        ..TaskConfig::default()
    };
    for seed in 0..20 {
        let exact = sample(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let quirk = Trajectory::sample(&task, 30.0, &mut rng);
        assert!(quirk.omit_window_curvature && !exact.omit_window_curvature);
        for t in TIMES {
            let (e, q) = (exact.payload(t), quirk.payload(t));
            assert_eq!(e.pos, q.pos, "position at {t}");
            assert_eq!(e.vel, q.vel, "velocity at {t}");
            let [w, wd, wdd, ..] = exact.window(t);
            let axis = |i: usize| {
                let (a, om) = (quirk.amplitude[i], quirk.angular_frequency[i]);
                let (s, c) = (om * t + quirk.phase[i]).sin_cos();
                [
                    w * a * om * om * c + 2.0 * wd * a * om * s,
                    -w * a * om.powi(3) * s + 3.0 * wd * a * om * om * c,
                    -w * a * om.powi(4) * c - 4.0 * wd * a * om.powi(3) * s,
                ]
            };
            let want: [Vector3<f64>; 3] =
                std::array::from_fn(|k| Vector3::from_fn(|i, _| axis(i)[k]));
            assert_close(q.acc, want[0], 1e-12, "acceleration", t);
            assert_close(q.jerk, want[1], 1e-12, "jerk", t);
            assert_close(q.snap, want[2], 1e-12, "snap", t);
            // The omitted term is ẅ P in the acceleration: zero where the window is flat (the
            // hover segments and the middle of the motion), where the quirk is exact.
            let p = Vector3::from_fn(|i, _| {
                quirk.amplitude[i] * (1.0 - (quirk.angular_frequency[i] * t + quirk.phase[i]).cos())
            });
            assert_close(e.acc - q.acc, p * wdd, 1e-12, "the omitted term", t);
            if wd == 0.0 && wdd == 0.0 {
                assert_close(q.snap, e.snap, 1e-12, "snap where the window is flat", t);
            }
        }
    }
}
