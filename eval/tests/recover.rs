//! The failure search (`roverfly-eval recover`) with the published reference policy, whose
//! payload episodes in the reference profile often end within the first half second.

use std::path::PathBuf;

use roverfly_eval::policy;
use roverfly_eval::protocol::ProtocolConfig;
use roverfly_eval::recover::{recover_failures, split_by_suite, OracleConfig};

fn reference_policy() -> policy::LoadedPolicy {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/payload_tvec_filter_11.onnx");
    policy::from_path(&p, false).expect("the reference policy")
}

fn protocol(threads: usize) -> ProtocolConfig {
    ProtocolConfig {
        episodes: 6,
        suites: vec!["tracking".to_owned()],
        tracking_seconds: Some(1.5),
        threads,
        ..ProtocolConfig::default()
    }
}

fn oracle(threads: usize) -> OracleConfig {
    OracleConfig {
        population: 12,
        elites: 3,
        iterations: 4,
        margin_seconds: 0.5,
        settle_seconds: 0.5,
        threads,
        demonstrations: true,
        ..OracleConfig::default()
    }
}

#[test]
fn every_failure_is_searched_and_the_split_figures_add_up_for_any_thread_count() {
    let p = reference_policy();
    let (ev, recs) = recover_failures(&p, &protocol(2), &oracle(2), &|_, _| {}).expect("search");
    let failed: Vec<_> = ev
        .episodes
        .iter()
        .filter(|r| r.end != "truncated")
        .collect();
    assert!(
        !failed.is_empty(),
        "the reference policy is expected to lose some payload starts"
    );
    assert_eq!(recs.len(), failed.len());
    for (r, row) in recs.iter().zip(&failed) {
        assert_eq!(
            (r.suite.as_str(), r.stream),
            (row.suite.as_str(), row.stream)
        );
        assert_eq!(r.end, row.end);
        assert!((r.end_time - row.end_time).abs() < 1e-9);
        // A recovered episode completes; an unrecovered one ends early.
        assert_eq!(r.recovered, r.corrected_end == "truncated", "{r:?}");
        if r.recovered {
            assert!((r.corrected_end_time - 1.5).abs() < 1e-9, "{r:?}");
        } else {
            assert!(r.corrected_end_time < 1.5, "{r:?}");
        }
        assert!(r.start.payload_error.is_finite() && r.start.payload_error >= 0.0);
        assert!((0.0..=40.0).contains(&r.start.cable_tilt_deg), "{r:?}");
        assert!(r.iterations >= 1 && r.iterations <= 4);
    }
    for s in split_by_suite(&ev, &recs) {
        let unsaved = recs
            .iter()
            .filter(|r| r.suite == s.suite && !r.recovered)
            .count();
        assert_eq!(s.episodes_saveable, s.episodes - unsaved);
        assert_eq!(s.failures_saveable, s.failures - unsaved);
        assert_eq!(s.failures - s.recovered, unsaved);
    }
    // Each recovered episode carries its corrected flight over the window; flown open loop
    // from the episode's start, its actions reproduce its observations bit for bit.
    let mut replayed = 0;
    for r in &recs {
        let Some(d) = &r.demonstration else {
            assert!(!r.recovered, "a recovered episode has its flight: {r:?}");
            continue;
        };
        assert!(r.recovered);
        let dt = p.env.policy_dt();
        let end = (r.end_time + 0.5).min(1.5);
        let rows = ((end - r.correction_from) / dt).round() as usize;
        assert_eq!(d.rows(), rows, "{} stream {}", r.suite, r.stream);
        assert!(d.actions().iter().all(|a| (-1.0..=1.0).contains(a)));
        let spec = roverfly_eval::protocol::episode(&p.env, &protocol(2), &r.suite, r.stream)
            .expect("the episode's spec");
        d.check_env(&spec.env)
            .expect("recorded in the episode's environment");
        if r.correction_from > 0.0 {
            continue;
        }
        let mut env =
            roverfly_common::env::Env::new(spec.env.clone(), spec.seed, spec.stream).expect("env");
        let (od, ad) = (d.layout().dim, d.layout().action_dim);
        let mut obs = vec![0.0f32; od];
        env.reset_with(&spec.overrides, &mut obs).expect("reset");
        for k in 0..d.rows() {
            assert_eq!(
                obs.as_slice(),
                &d.observations()[k * od..(k + 1) * od],
                "stream {} row {k}",
                r.stream
            );
            let step = env
                .step(&d.actions()[k * ad..(k + 1) * ad], &mut obs)
                .expect("step");
            assert!(step.finished.is_none() || k + 1 == d.rows(), "row {k}");
        }
        replayed += 1;
    }
    assert!(replayed > 0, "at least one saved start is replayed");
    let all = roverfly_eval::recover::demonstrations(&recs, "test")
        .expect("merge")
        .expect("some rows");
    assert_eq!(
        all.rows(),
        recs.iter()
            .filter_map(|r| r.demonstration.as_ref())
            .map(|d| d.rows())
            .sum::<usize>()
    );
    // The search's draws are its own: one thread finds exactly the same.
    let (_, again) = recover_failures(&p, &protocol(1), &oracle(1), &|_, _| {}).expect("search");
    assert_eq!(format!("{recs:?}"), format!("{again:?}"));
    // Without the option nothing is recorded; the search is the same.
    let quiet = OracleConfig {
        demonstrations: false,
        ..oracle(1)
    };
    let (_, bare) = recover_failures(&p, &protocol(1), &quiet, &|_, _| {}).expect("search");
    assert_eq!(bare.len(), recs.len());
    for (b, r) in bare.iter().zip(&recs) {
        assert!(b.demonstration.is_none());
        assert_eq!(
            (b.stream, b.recovered, &b.correction),
            (r.stream, r.recovered, &r.correction)
        );
    }
}

#[test]
fn refining_goes_on_past_the_first_completed_episode_and_keeps_only_completed_ones() {
    let p = reference_policy();
    let first = OracleConfig {
        iterations: 12,
        demonstrations: false,
        ..oracle(2)
    };
    let refined = OracleConfig {
        refine_iterations: 3,
        ..first.clone()
    };
    let (_, a) = recover_failures(&p, &protocol(2), &first, &|_, _| {}).expect("search");
    let (_, b) = recover_failures(&p, &protocol(2), &refined, &|_, _| {}).expect("search");
    assert_eq!(a.len(), b.len());
    let mut went_on = 0;
    for (a, b) in a.iter().zip(&b) {
        assert_eq!(a.stream, b.stream);
        if a.recovered {
            // The same search up to the first completion, then exactly 3 iterations more
            // (or the cap); the kept correction completes and costs no more.
            assert!(b.recovered, "{b:?}");
            assert_eq!(b.iterations, (a.iterations + 3).min(12), "{b:?}");
            assert!(b.cost <= a.cost, "{} > {}", b.cost, a.cost);
            assert!(b.corrected_window_margin < 1.0, "{b:?}");
            went_on += 1;
        } else {
            // Nothing completed: the refinement never started.
            assert_eq!(format!("{a:?}"), format!("{b:?}"));
        }
    }
    assert!(went_on > 0, "some start is recovered and refined");
}

#[test]
fn a_start_already_outside_the_bounds_is_not_recovered() {
    let mut p = reference_policy();
    // The payload starts up to 17 cm from its reference: a 1 mm bound is broken before any
    // action can act, whatever the controller does.
    p.env.termination.max_payload_position_error = 0.001;
    let (ev, recs) = recover_failures(&p, &protocol(2), &oracle(2), &|_, _| {}).expect("search");
    assert_eq!(recs.len(), ev.episodes.len(), "every episode fails");
    for r in &recs {
        assert!(!r.recovered, "{r:?}");
        assert!(r.corrected_window_margin > 1.0, "{r:?}");
        assert!(r.end_time <= 0.02 + 1e-9, "{r:?}");
    }
}

#[test]
fn nonsense_search_settings_are_refused_by_name() {
    let p = reference_policy();
    for (bad, name) in [
        (
            OracleConfig {
                elites: 12,
                ..oracle(1)
            },
            "elites",
        ),
        (
            OracleConfig {
                knot_seconds: 0.0,
                ..oracle(1)
            },
            "knot_seconds",
        ),
        (
            OracleConfig {
                sigma: f64::NAN,
                ..oracle(1)
            },
            "sigma",
        ),
    ] {
        let e = recover_failures(&p, &protocol(1), &bad, &|_, _| {}).expect_err("refused");
        assert!(format!("{e:#}").contains(name), "{e:#}");
    }
}

/// The published policy, with its actions nudged whenever it acts for more than one
/// observation at once: a policy whose arithmetic depends on the batch, as a matmul's rounding
/// does at different batch sizes.
struct BatchDependent(Box<dyn policy::EvalPolicy>);

impl policy::EvalPolicy for BatchDependent {
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> anyhow::Result<()> {
        self.0.act(obs, n, out)?;
        if n > 1 {
            for a in out.iter_mut() {
                *a = (*a + 0.02).clamp(-1.0, 1.0);
            }
        }
        Ok(())
    }
}

/// A failure that comes at another step, or not at all, when the policy flies alone than in
/// the batched evaluation is searched where it fails alone, instead of stopping the search.
#[test]
fn a_failure_that_moves_when_flown_alone_is_still_searched() {
    let mut p = reference_policy();
    let inner = p.factory.clone();
    p.factory = std::sync::Arc::new(move || {
        Ok(Box::new(BatchDependent(inner()?)) as Box<dyn policy::EvalPolicy>)
    });
    let (ev, recs) = recover_failures(&p, &protocol(1), &oracle(1), &|_, _| {}).expect("search");
    let failed = ev.episodes.iter().filter(|r| r.end != "truncated").count();
    assert!(failed > 0);
    assert_eq!(recs.len(), failed);
    for r in &recs {
        assert_eq!(r.recovered, r.corrected_end == "truncated", "{r:?}");
    }
}
