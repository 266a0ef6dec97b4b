//! The observation contract: lengths for every (H, F), the reference profile's 306 entries
//! index by index, the paper layout, and clipped sensor noise.

use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use roverfly_common::env::{
    euler_zyx, ActionKind, Butterworth, Env, EnvConfig, ObsLayout, QuadPoint,
};

#[test]
fn length_matches_the_formula_for_every_h_and_f() {
    for kind in [ActionKind::Ctbr, ActionKind::Tvec] {
        for h in [0, 1, 5, 10] {
            for f in [1, 5, 10, 20] {
                let mut cfg = EnvConfig::paper();
                cfg.action.kind = kind;
                cfg.observation.history = h;
                cfg.observation.preview = f;
                let a = cfg.action.dim();
                let mut env = Env::new(Arc::new(cfg), 1, 0).expect("env");
                assert_eq!(env.obs_dim(), ObsLayout::formula(h, f, a));
                assert_eq!(env.obs_dim(), 26 + 12 + a + h * (38 + a) + 12 * f);
                let mut obs = vec![f32::NAN; env.obs_dim()];
                env.reset(&mut obs).expect("reset");
                let hover = env.hover_action();
                env.step(&hover, &mut obs).expect("step");
                assert!(
                    obs.iter().all(|x| x.is_finite()),
                    "every entry written (H {h}, F {f})"
                );
                // Blocks tile the vector.
                let layout = env.layout();
                let mut next = 0;
                for b in &layout.blocks {
                    assert_eq!(b.offset, next, "{}", b.name);
                    next += b.len();
                }
                assert_eq!(next, layout.dim);
            }
        }
    }
}

#[test]
fn reference_profile_has_the_306_entry_layout() {
    let env = Env::new(Arc::new(EnvConfig::reference()), 1, 0).expect("env");
    let l = env.layout();
    assert_eq!(l.dim, 306);
    let want: [(&str, usize, usize); 20] = [
        ("x_q", 0, 3),
        ("rotation", 3, 9),
        ("x_p", 12, 3),
        ("v_q", 15, 3),
        ("body_rate", 18, 3),
        ("v_p", 21, 3),
        ("payload_mass", 24, 1),
        ("cable_length", 25, 1),
        ("error_x_p", 26, 3),
        ("error_v_p", 29, 3),
        ("error_x_q", 32, 3),
        ("error_v_q", 35, 3),
        ("previous_action", 38, 3),
        ("history_state", 41, 130),
        ("history_reference", 171, 60),
        ("history_action", 231, 15),
        ("preview_x_p", 246, 15),
        ("preview_v_p", 261, 15),
        ("preview_x_q", 276, 15),
        ("preview_v_q", 291, 15),
    ];
    for (name, offset, len) in want {
        let b = l.block(name).expect(name);
        assert_eq!((b.offset, b.len()), (offset, len), "{name}");
    }
    assert_eq!(l.entry_name(0).as_deref(), Some("x_q[0]"));
    assert_eq!(l.entry_name(42).as_deref(), Some("history_state[0][1]"));
    assert_eq!(l.entry_name(305).as_deref(), Some("preview_v_q[4][2]"));
}

fn v(x: Vector3<f64>) -> [f64; 3] {
    [x.x, x.y, x.z]
}

/// Rebuilds the expected observation from the true state (noise off), the reference points and
/// the recorded past, entry by entry, and compares.
fn check_layout(mut cfg: EnvConfig, steps: usize) {
    // Start the motion at once, so the checked steps see moving references (and, in the
    // reference profile, the cable-direction terms the hover quirk would zero).
    cfg.task.hover_start = 0.0;
    let cfg = Arc::new(cfg);
    let mut env = Env::new(Arc::clone(&cfg), 11, 0).expect("env");
    let d = env.obs_dim();
    let a_dim = env.action_dim();
    let (h, f) = (cfg.observation.history, cfg.observation.preview);
    let o = cfg.observation.clone();
    let lag = i64::from(o.reference_lag);
    let mut obs = vec![0.0f32; d];
    env.reset(&mut obs).expect("reset");
    let mut filter = cfg.action.filter_cutoff_hz.map(|fc| {
        let mut b = Butterworth::new(fc, 100.0);
        b.reset(&[0.0; 4]);
        b
    });
    // Past rows: (state entries, reference index, raw action before the observation).
    let initial: Vec<f64> = if cfg.action.initial_rotor_thrust.is_some() {
        vec![0.0; a_dim]
    } else {
        env.hover_action().iter().map(|&x| f64::from(x)).collect()
    };
    let first_state: Vec<f32> = obs[..26].to_vec();
    let mut rows: Vec<(Vec<f32>, i64, Vec<f64>)> = vec![(first_state, 0, initial.clone()); h];
    rows.push((obs[..26].to_vec(), 0, initial.clone()));
    let mut prev_applied = initial.clone();
    for n in 1..=steps {
        let raw: Vec<f64> = (0..a_dim)
            .map(|i| 0.3 * ((n as f64) * 0.7 + i as f64).sin())
            .collect();
        let base: Vec<f32> = env.hover_action();
        let act: Vec<f32> = base
            .iter()
            .zip(&raw)
            .map(|(b, r)| (f64::from(*b) + *r) as f32)
            .collect();
        let raw_used: Vec<f64> = act.iter().map(|&x| f64::from(x).clamp(-1.0, 1.0)).collect();
        let applied: Vec<f64> = match &mut filter {
            Some(b) => {
                let mut x = [0.0; 4];
                x[..a_dim].copy_from_slice(&raw_used);
                b.apply(&x)[..a_dim].to_vec()
            }
            None => raw_used.clone(),
        };
        let out = env.step(&act, &mut obs).expect("step");
        assert!(out.terminated.is_none(), "{:?} at {n}", out.terminated);

        let mut s = *env.sim().state();
        let rot = s.rotation();
        let r: Matrix3<f64> = *rot.matrix();
        if o.quad_point == QuadPoint::BodyOrigin {
            // The body origin, −c from the centre of mass in the body frame.
            let com = Vector3::from(env.episode().params.quad.com_offset_body);
            s.pos_world -= r * com;
            s.vel_world -= r * s.omega_body.cross(&com);
        }
        let rt = r.transpose();
        let ep = env.episode();
        let c = n as i64 - lag;
        let cur = env.reference_point(c);
        let mut want: Vec<f64> = Vec::with_capacity(d);
        let state = |w: &mut Vec<f64>| {
            w.extend(v(s.pos_world / o.quad_position_scale));
            for i in 0..3 {
                for j in 0..3 {
                    w.push(r[(i, j)]);
                }
            }
            w.extend(v(s.payload_pos_world / o.payload_position_scale));
            w.extend(v(s.vel_world / o.quad_velocity_scale));
            w.extend(v(s.omega_body / o.body_rate_scale));
            w.extend(v(s.payload_vel_world / o.payload_velocity_scale));
            w.push(ep.payload_mass);
            w.push(ep.cable_length);
        };
        state(&mut want);
        want.extend(v(rt * (s.payload_pos_world - cur.x_p)));
        want.extend(v(rt * (s.payload_vel_world - cur.v_p)));
        want.extend(v(rt * (s.pos_world - cur.x_q)));
        want.extend(v(rt * (s.vel_world - cur.v_q)));
        want.extend(&applied);
        let past = &rows[rows.len() - h..];
        for (st, _, _) in past {
            want.extend(st.iter().map(|&x| f64::from(x)));
        }
        for (_, k, _) in past {
            let p = env.reference_point(*k);
            want.extend(v(p.x_q / o.quad_position_scale));
            want.extend(v(p.x_p / o.payload_position_scale));
            want.extend(v(p.v_q / o.quad_velocity_scale));
            want.extend(v(p.v_p / o.payload_velocity_scale));
        }
        for (_, _, act) in past {
            want.extend(act);
        }
        let j0 = c + i64::from(!o.preview_from_current);
        let pts: Vec<_> = (0..f as i64).map(|i| env.reference_point(j0 + i)).collect();
        for p in &pts {
            want.extend(v(rt * (s.payload_pos_world - p.x_p)));
        }
        for p in &pts {
            want.extend(v(rt * (s.payload_vel_world - p.v_p)));
        }
        for p in &pts {
            let xq = if o.preview_quad_omits_length {
                p.x_p - p.q
            } else {
                p.x_q
            };
            want.extend(v(rt * (s.pos_world - xq)));
        }
        for p in &pts {
            let vq = if o.preview_quad_omits_length {
                p.v_p - p.q_dot
            } else {
                p.v_q
            };
            want.extend(v(rt * (s.vel_world - vq)));
        }
        assert_eq!(want.len(), d);
        for (i, (&got, &w)) in obs.iter().zip(&want).enumerate() {
            let tol = 1e-6 * w.abs().max(1.0);
            assert!(
                (f64::from(got) - w).abs() <= tol,
                "step {n}: entry {i} ({}) is {got}, expected {w}",
                env.layout().entry_name(i).unwrap_or_default()
            );
        }
        rows.push((obs[..26].to_vec(), c.max(0), raw_used.clone()));
        prev_applied = applied;
    }
    let _ = prev_applied;
}

#[test]
fn reference_profile_obs_index_by_index() {
    let mut cfg = EnvConfig::reference();
    cfg.noise.enabled = false;
    check_layout(cfg, 40);
}

#[test]
fn paper_profile_obs_index_by_index() {
    let mut cfg = EnvConfig::paper();
    cfg.noise.enabled = false;
    check_layout(cfg.clone(), 40);
    cfg.observation.history = 0;
    cfg.observation.preview = 3;
    check_layout(cfg, 10);
}

#[test]
fn the_body_origin_is_observed_c_from_the_centre_of_mass() {
    let mut cfg = EnvConfig::paper();
    cfg.noise.enabled = false;
    cfg.observation.quad_point = QuadPoint::BodyOrigin;
    // Entry by entry, with the randomised CoM offset of the paper profile.
    check_layout(cfg.clone(), 40);
    // The same episode observed at the centre of mass differs in x_Q by R c exactly, and
    // not at all without an offset.
    let first = |cfg: &EnvConfig| {
        let mut env = Env::new(Arc::new(cfg.clone()), 3, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let s = *env.sim().state();
        let com = Vector3::from(env.episode().params.quad.com_offset_body);
        (obs, s.rotation() * com)
    };
    let (origin, rc) = first(&cfg);
    cfg.observation.quad_point = QuadPoint::CentreOfMass;
    let (centre, _) = first(&cfg);
    assert!(
        rc.norm() > 1e-3,
        "the paper profile draws an offset: {rc:?}"
    );
    let scale = cfg.observation.quad_position_scale;
    for i in 0..3 {
        let d = f64::from(centre[i]) - f64::from(origin[i]);
        assert!(
            (d - rc[i] / scale).abs() < 1e-6,
            "x_Q[{i}]: {d} vs {}",
            rc[i] / scale
        );
    }
    cfg.randomization.com_offset = roverfly_common::env::Range::fixed(0.0);
    let (a, _) = first(&cfg);
    cfg.observation.quad_point = QuadPoint::BodyOrigin;
    let (b, _) = first(&cfg);
    assert_eq!(
        a, b,
        "without an offset the two points are the same, bitwise"
    );
}

#[test]
fn noise_is_clipped_at_the_stated_bounds() {
    let cfg = Arc::new(EnvConfig::paper());
    let n = &cfg.noise;
    let mut env = Env::new(Arc::clone(&cfg), 5, 0).expect("env");
    let l = env.layout().clone();
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let hover = env.hover_action();
    let mut worst = [0.0f64; 4];
    let mut samples = 0;
    for _ in 0..3000 {
        let out = env.step(&hover, &mut obs).expect("step");
        if out.terminated.is_some() || out.truncated {
            env.reset(&mut obs).expect("reset");
            continue;
        }
        let s = env.sim().state();
        // The observed quadrotor point is the body origin, −c from the centre of mass.
        let com = Vector3::from(env.episode().params.quad.com_offset_body);
        let rot = *s.rotation().matrix();
        let origin = s.pos_world - rot * com;
        let origin_vel = s.vel_world - rot * s.omega_body.cross(&com);
        let get = |name: &str, scale: f64| {
            let b = l.block(name).expect(name);
            Vector3::from_fn(|i, _| f64::from(obs[b.offset + i]) * scale)
        };
        let o = &cfg.observation;
        let dp = (get("x_q", o.quad_position_scale) - origin)
            .amax()
            .max((get("x_p", o.payload_position_scale) - s.payload_pos_world).amax());
        let dv = (get("v_q", o.quad_velocity_scale) - origin_vel)
            .amax()
            .max((get("v_p", o.payload_velocity_scale) - s.payload_vel_world).amax());
        let rb = l.block("rotation").expect("rotation");
        let r = Matrix3::from_fn(|i, j| f64::from(obs[rb.offset + 3 * i + j]));
        let da = (euler_zyx(&r) - euler_zyx(s.rotation().matrix())).amax();
        let dw = (get("body_rate", o.body_rate_scale) - s.omega_body).amax();
        for (w, x) in worst.iter_mut().zip([dp, dv, da, dw]) {
            *w = w.max(x);
        }
        samples += 1;
    }
    assert!(samples > 1000);
    let clips = [
        n.position.clip,
        n.velocity.clip,
        n.attitude.clip,
        n.body_rate.clip,
    ];
    for (name, (w, c)) in ["position", "velocity", "attitude", "body rate"]
        .iter()
        .zip(worst.iter().zip(clips))
    {
        // Never beyond the clip (f32 rounding of the stored value aside), and the clip is
        // reached: σ is four (or two) times the clip, so most draws saturate.
        let f32_slack = 1e-6 * 20.0;
        assert!(*w <= c + f32_slack, "{name}: {w} > clip {c}");
        assert!(
            *w >= 0.98 * c,
            "{name}: largest deviation {w} never reaches the clip {c}"
        );
    }
}

/// `step_observing` flies the taken action and writes the observed one into the observation's
/// action entries, clipped and (in the reference profile) filtered the way the taken one is;
/// everything else is the plain step's, bit for bit, and observing the taken action is `step`.
#[test]
fn step_observing_records_the_observed_action_and_flies_the_taken_one() {
    for cfg in [EnvConfig::paper(), EnvConfig::reference()] {
        let filtered = cfg.action.filter_cutoff_hz;
        let fs = 1.0 / cfg.policy_dt();
        let cfg = Arc::new(cfg);
        let mut plain = Env::new(Arc::clone(&cfg), 7, 3).expect("env");
        let mut same = Env::new(Arc::clone(&cfg), 7, 3).expect("env");
        let mut seen = Env::new(Arc::clone(&cfg), 7, 3).expect("env");
        let d = plain.obs_dim();
        let (mut o_plain, mut o_same, mut o_seen) = (vec![0.0; d], vec![0.0; d], vec![0.0; d]);
        plain.reset(&mut o_plain).expect("reset");
        same.reset(&mut o_same).expect("reset");
        seen.reset(&mut o_seen).expect("reset");
        let layout = plain.layout().clone();
        let prev = layout.block("previous_action").expect("block").clone();
        let hist = layout.block("history_action").expect("block").clone();
        let a = plain.action_dim();
        let initial: Vec<f64> = o_seen[prev.range()].iter().map(|&x| f64::from(x)).collect();
        let mut shadow = filtered.map(|fc| Butterworth::new(fc, fs));
        let mut init = [0.0; 4];
        init[..a].copy_from_slice(&initial);
        if let Some(f) = &mut shadow {
            f.reset(&init);
        }
        let hover = plain.hover_action();
        let mut last_clipped: Option<Vec<f64>> = None;
        for t in 0..60 {
            let taken: Vec<f32> = (0..a)
                .map(|i| hover[i] + 0.2 * ((t * 7 + i * 3) as f32 * 0.37).sin())
                .collect();
            // Off by a noise-sized amount, and out of range on one entry every few steps.
            let observed: Vec<f32> = (0..a)
                .map(|i| match (t + i) % 5 {
                    0 => 1.7,
                    _ => taken[i] - 0.3 * ((t + 2 * i) as f32 * 0.91).cos(),
                })
                .collect();
            let r_plain = plain.step(&taken, &mut o_plain).expect("step");
            let r_same = same
                .step_observing(&taken, &taken, &mut o_same)
                .expect("step");
            let r_seen = seen
                .step_observing(&taken, &observed, &mut o_seen)
                .expect("step");
            assert_eq!(
                o_same, o_plain,
                "observing the taken action is step (t {t})"
            );
            assert_eq!(r_same.reward.to_bits(), r_plain.reward.to_bits());
            assert_eq!(r_seen.reward.to_bits(), r_plain.reward.to_bits(), "t {t}");
            assert_eq!(r_seen.terminated, r_plain.terminated);
            assert_eq!(
                seen.sim().state(),
                plain.sim().state(),
                "the taken action flies"
            );
            let clipped: Vec<f64> = observed
                .iter()
                .map(|&x| f64::from(x).clamp(-1.0, 1.0))
                .collect();
            let mut c = [0.0; 4];
            c[..a].copy_from_slice(&clipped);
            let applied = match &mut shadow {
                Some(f) => f.apply(&c),
                None => c,
            };
            for i in 0..a {
                assert_eq!(
                    o_seen[prev.offset + i],
                    applied[i] as f32,
                    "t {t} entry {i}"
                );
            }
            if let (true, Some(last)) = (hist.rows > 0, &last_clipped) {
                // The newest history row is the last observation's, with the observed action
                // that led to it.
                let newest = hist.offset + (hist.rows - 1) * a;
                for i in 0..a {
                    assert_eq!(o_seen[newest + i], last[i] as f32, "t {t} entry {i}");
                }
            }
            last_clipped = Some(clipped.clone());
            for k in 0..d {
                if !prev.range().contains(&k) && !hist.range().contains(&k) {
                    assert_eq!(
                        o_seen[k].to_bits(),
                        o_plain[k].to_bits(),
                        "entry {k}, t {t}"
                    );
                }
            }
            assert!(r_plain.terminated.is_none() && !r_plain.truncated, "t {t}");
        }
        // A bad observed action is refused by name, before the step.
        let e = seen
            .step_observing(&hover, &vec![f32::NAN; a], &mut o_seen)
            .expect_err("NaN");
        assert!(
            e.to_string().contains("NaN") || e.to_string().contains("finite"),
            "{e}"
        );
        let e = seen
            .step_observing(&hover, &hover[..a - 1], &mut o_seen)
            .expect_err("short");
        assert!(e.to_string().contains("action"), "{e}");
    }
}

/// `ObsLayout::project_history`: an observation with a long history, cut to `h`, is what an
/// environment built with history `h` observes at the same step (same seed, same actions),
/// to the bit for `h` ≥ 1; at `h` = 0 too once the sensor noise is off (with it, an
/// environment without history draws one measurement fewer at the start).
#[test]
fn a_long_history_cut_short_is_the_short_historys_observation() {
    for kind in [ActionKind::Ctbr, ActionKind::Tvec] {
        let profile = format!("paper, {kind:?}");
        let mut base = EnvConfig::paper();
        base.action.kind = kind;
        for noise in [true, false] {
            let with = |h: usize| {
                let mut cfg = base.clone();
                cfg.observation.history = h;
                cfg.noise.enabled = noise;
                Env::new(Arc::new(cfg), 11, 2).expect("env")
            };
            let mut long = with(10);
            let layout = long.layout().clone();
            let mut short: Vec<(usize, Env)> =
                [0, 1, 3, 5, 10].into_iter().map(|h| (h, with(h))).collect();
            let mut o_long = vec![0.0; long.obs_dim()];
            long.reset(&mut o_long).expect("reset");
            let mut o_short: Vec<Vec<f32>> = short
                .iter_mut()
                .map(|(_, e)| {
                    let mut o = vec![0.0; e.obs_dim()];
                    e.reset(&mut o).expect("reset");
                    o
                })
                .collect();
            let hover = long.hover_action();
            let mut cut = Vec::new();
            let mut noise_apart = false;
            for t in 0..40 {
                for ((h, _), o) in short.iter().zip(&o_short) {
                    layout
                        .project_history(&o_long, *h, &mut cut)
                        .expect("a shorter history");
                    if *h > 0 || !noise {
                        assert_eq!(
                            cut.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                            o.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                            "{profile}, noise {noise}, H {h}, step {t}"
                        );
                    } else {
                        assert_eq!(cut.len(), o.len(), "{profile}, H 0, step {t}");
                        noise_apart |= cut != *o;
                    }
                }
                let a: Vec<f32> = hover
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| (x + 0.3 * ((t as f32) * 0.4 + i as f32).sin()).clamp(-1.0, 1.0))
                    .collect();
                long.step(&a, &mut o_long).expect("step");
                for ((_, e), o) in short.iter_mut().zip(&mut o_short) {
                    e.step(&a, o).expect("step");
                }
            }
            assert_eq!(noise_apart, noise, "{profile}: H 0's noise draws run apart");
            assert!(layout.project_history(&o_long, 11, &mut cut).is_none());
            assert!(layout.project_history(&o_long[1..], 5, &mut cut).is_none());
        }
    }
}
