//! The failure search (`roverfly-eval recover`) with the published reference policy, whose
//! payload episodes in the reference profile often end within the first half second.

use std::path::PathBuf;

use roverfly_common::env::RewardTerm;
use roverfly_eval::policy;
use roverfly_eval::protocol::ProtocolConfig;
use roverfly_eval::recover::{
    recover_failures, recover_failures_journaled, split_by_suite, JournalResume, OracleConfig,
    JOURNAL_FILE,
};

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
fn a_recovered_episode_is_flown_again_along_the_way_from_the_policy_to_its_correction() {
    let p = reference_policy();
    let scales = vec![0.0, 0.5, 1.0];
    let o = OracleConfig {
        iterations: 12,
        demonstrations: false,
        correction_scales: scales.clone(),
        ..oracle(2)
    };
    let (_, recs) = recover_failures(&p, &protocol(2), &o, &|_, _| {}).expect("search");
    let horizon = 1.5;
    let mut saved = 0;
    for r in &recs {
        if !r.recovered {
            assert!(r.scaled.is_empty(), "only recovered episodes: {r:?}");
            continue;
        }
        saved += 1;
        assert_eq!(r.scaled.iter().map(|f| f.scale).collect::<Vec<_>>(), scales);
        // Scale 0 is the policy alone: it fails where the evaluation's episode failed.
        let alone = &r.scaled[0];
        assert!(!alone.completed, "{r:?}");
        assert!(
            (alone.end_time - r.end_time).abs() < 1e-9,
            "{alone:?} against {r:?}"
        );
        assert!(alone.window_margin > 1.0, "{alone:?}");
        // Scale 1 is the saving correction: it completes, inside the bounds.
        let full = &r.scaled[2];
        assert!(full.completed, "{r:?}");
        assert!((full.end_time - horizon).abs() < 1e-9, "{full:?}");
        assert!(
            (full.window_margin - r.corrected_window_margin).abs() < 1e-12,
            "{full:?} against {r:?}"
        );
    }
    assert!(saved > 0, "some start is recovered");
    // Without the setting nothing is flown again, and the search's results are the same.
    let (_, plain) = recover_failures(
        &p,
        &protocol(2),
        &OracleConfig {
            correction_scales: Vec::new(),
            ..o.clone()
        },
        &|_, _| {},
    )
    .expect("search");
    for (a, b) in recs.iter().zip(&plain) {
        assert!(b.scaled.is_empty());
        assert_eq!(
            (a.stream, a.recovered, &a.correction),
            (b.stream, b.recovered, &b.correction)
        );
    }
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
        (
            OracleConfig {
                correction_scales: vec![0.5, -1.0],
                ..oracle(1)
            },
            "correction_scales",
        ),
        (
            OracleConfig {
                correction_scales: vec![f64::NAN],
                ..oracle(1)
            },
            "correction_scales",
        ),
        (
            OracleConfig {
                correction_scales: vec![1.0; 33],
                ..oracle(1)
            },
            "correction_scales",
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

/// The published policy with every action moved by 1e-6: another policy, flying the same.
struct Nudged(Box<dyn policy::EvalPolicy>);

impl policy::EvalPolicy for Nudged {
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> anyhow::Result<()> {
        self.0.act(obs, n, out)?;
        for a in out.iter_mut() {
            *a = (*a + 1e-6).clamp(-1.0, 1.0);
        }
        Ok(())
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("roverfly-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn lines_of(path: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .expect("journal")
        .lines()
        .map(str::to_owned)
        .collect()
}

/// The journaled search of `p` (the test protocol and search) on `threads` threads.
fn journaled(
    p: &policy::LoadedPolicy,
    threads: usize,
    journal: &std::path::Path,
) -> (Vec<roverfly_eval::recover::Recovery>, JournalResume) {
    let (_, recs, resume) =
        recover_failures_journaled(p, &protocol(threads), &oracle(threads), journal, &|_, _| {})
            .expect("journaled search");
    (recs, resume)
}

/// A search stopped part way (a crash leaves whole lines and perhaps a partial one) goes on
/// from its journal: the journaled failures are not searched again, the partial line is
/// searched again, and the result, demonstrations included, is the unbroken search's.
#[test]
fn a_stopped_search_goes_on_from_its_journal() {
    let p = reference_policy();
    let dir = scratch("journal");
    let journal = dir.join(JOURNAL_FILE);
    let (full, first) = journaled(&p, 2, &journal);
    assert_eq!(first, JournalResume::default());
    let (_, plain) = recover_failures(&p, &protocol(2), &oracle(2), &|_, _| {}).expect("search");
    assert_eq!(format!("{full:?}"), format!("{plain:?}"));
    let lines = lines_of(&journal);
    assert_eq!(
        lines.len(),
        full.len() + 1,
        "a header and one line per failure"
    );
    assert!(full.len() >= 2 && full.iter().any(|r| r.recovered));

    // Stopped after one failure, half way through writing the next. The kept entry is
    // marked (99 iterations, which the search never runs) to show it is not searched again.
    let mut kept: serde_json::Value = serde_json::from_str(&lines[1]).expect("entry");
    let k = kept["index"].as_u64().expect("index") as usize;
    kept["recovery"]["iterations"] = 99.into();
    let half = &lines[2][..lines[2].len() / 2];
    std::fs::write(&journal, format!("{}\n{kept}\n{half}", lines[0])).expect("write");
    let (again, resumed) = journaled(&p, 1, &journal);
    assert_eq!(
        resumed,
        JournalResume {
            resumed: 1,
            dropped_partial_line: true
        }
    );
    let mut want = full.clone();
    want[k].iterations = 99;
    assert_eq!(format!("{again:?}"), format!("{want:?}"));
    assert_eq!(
        lines_of(&journal).len(),
        full.len() + 1,
        "the partial line is gone"
    );

    // Once complete, the same command searches nothing and gives the same result.
    let (third, all) = journaled(&p, 2, &journal);
    assert_eq!(all.resumed, full.len());
    assert!(!all.dropped_partial_line);
    assert_eq!(format!("{third:?}"), format!("{want:?}"));

    // Stopped while writing its header: the start of this search's header is dropped and
    // everything searched.
    std::fs::write(&journal, &lines[0][..lines[0].len() / 2]).expect("write");
    let (fourth, header_only) = journaled(&p, 2, &journal);
    assert_eq!(
        header_only,
        JournalResume {
            resumed: 0,
            dropped_partial_line: true
        }
    );
    assert_eq!(format!("{fourth:?}"), format!("{plain:?}"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A journal of another search, or a damaged one, is refused by name, and left as it was.
#[test]
fn a_journal_of_another_search_or_a_damaged_one_is_refused_by_name() {
    let p = reference_policy();
    let dir = scratch("journal-bad");
    let journal = dir.join(JOURNAL_FILE);
    let search = oracle(2);
    let (_, full, _) = recover_failures_journaled(&p, &protocol(2), &search, &journal, &|_, _| {})
        .expect("search");
    let lines = lines_of(&journal);
    let refused = |text: String, o: &OracleConfig, pr: &ProtocolConfig| -> String {
        std::fs::write(&journal, &text).expect("write");
        let e = recover_failures_journaled(&p, pr, o, &journal, &|_, _| {}).expect_err("refused");
        assert_eq!(
            std::fs::read_to_string(&journal).expect("journal"),
            text,
            "a refused journal is left as it was"
        );
        format!("{e:#}")
    };
    let whole = lines.join("\n") + "\n";
    let other = OracleConfig {
        population: 16,
        ..search.clone()
    };
    let e = refused(whole.clone(), &other, &protocol(2));
    assert!(
        e.contains("another search") && e.contains("oracle differs"),
        "{e}"
    );
    let moved = ProtocolConfig {
        seed: 9_000_003,
        ..protocol(2)
    };
    let e = refused(whole.clone(), &search, &moved);
    assert!(e.contains("protocol differs"), "{e}");
    // Another policy with no version to tell it by (an ONNX file, as this one): told apart by
    // its actions.
    let mut nudged = reference_policy();
    let inner = nudged.factory.clone();
    nudged.factory =
        std::sync::Arc::new(move || Ok(Box::new(Nudged(inner()?)) as Box<dyn policy::EvalPolicy>));
    std::fs::write(&journal, &whole).expect("write");
    let e = recover_failures_journaled(&nudged, &protocol(2), &search, &journal, &|_, _| {})
        .expect_err("another policy");
    let e = format!("{e:#}");
    assert!(e.contains("policy differs"), "{e}");
    assert_eq!(std::fs::read_to_string(&journal).expect("journal"), whole);
    // More lines than a header and one per failure.
    let e = refused(
        format!("{whole}{}\n", lines[1..].join("\n")),
        &search,
        &protocol(2),
    );
    assert!(e.contains("more than") && e.contains("lines"), "{e}");
    // A file without one whole line that is not the start of this search's header.
    let e = refused("garbage, no newline".to_owned(), &search, &protocol(2));
    assert!(
        e.contains("line 1") && e.contains("not a recover journal's header"),
        "{e}"
    );

    let with = |n: usize, line: String| -> String {
        let mut l = lines.clone();
        l[n] = line;
        l.join("\n") + "\n"
    };
    let entry: serde_json::Value = serde_json::from_str(&lines[1]).expect("entry");
    let e = refused(with(1, "not json".to_owned()), &search, &protocol(2));
    assert!(
        e.contains("line 2") && e.contains("not a journal entry"),
        "{e}"
    );
    let e = refused(with(0, "{}".to_owned()), &search, &protocol(2));
    assert!(e.contains("not a recover journal of this version"), "{e}");
    let mut far = entry.clone();
    far["index"] = 999.into();
    let e = refused(with(1, far.to_string()), &search, &protocol(2));
    assert!(
        e.contains("line 2") && e.contains("past the evaluation's"),
        "{e}"
    );
    let mut short = entry.clone();
    if let Some(c) = short["recovery"]["correction"].as_array_mut() {
        c.pop();
    }
    let e = refused(with(1, short.to_string()), &search, &protocol(2));
    assert!(e.contains("knots"), "{e}");
    let e = refused(with(2, lines[1].clone()), &search, &protocol(2));
    assert!(e.contains("line 3") && e.contains("appears twice"), "{e}");
    let e = refused(
        format!("{}\n{}", lines[0], "x".repeat(5 << 20)),
        &search,
        &protocol(2),
    );
    assert!(e.contains("line 2") && e.contains("longer than"), "{e}");
    // A journal another search holds (locked) is not written to.
    std::fs::write(&journal, &whole).expect("write");
    let holder = std::fs::File::open(&journal).expect("open");
    holder.try_lock().expect("lock");
    let e = recover_failures_journaled(&p, &protocol(2), &search, &journal, &|_, _| {})
        .expect_err("locked");
    let e = format!("{e:#}");
    assert!(e.contains("in use by another recover search"), "{e}");
    drop(holder);
    assert_eq!(std::fs::read_to_string(&journal).expect("journal"), whole);
    assert!(!full.is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The study's committed policy of the paper profile (H = 5), which loses payload starts in
/// the first second often enough for a short protocol.
fn paper_policy() -> policy::LoadedPolicy {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/results/study/final-s1/run");
    policy::from_path(&p, false).expect("the study's final-s1 policy")
}

/// `recover --replay`: an earlier search's corrections flown again give its recoveries and
/// demonstrations to the bit without searching, and with `--record-history` the same flights
/// observed with a longer history (cut back, the very rows recorded at the policy's own) or
/// a shorter one; a report of another search, or one that does not hold this evaluation's
/// failures, is refused by name.
#[test]
fn a_replayed_search_records_the_same_flights_under_another_history() {
    use roverfly_eval::recover::{read_recoveries, replay_failures, write_report};
    let p = paper_policy();
    assert_eq!(p.env.observation.history, 5);
    let proto = ProtocolConfig {
        episodes: 24,
        suites: vec!["tracking".to_owned()],
        tracking_seconds: Some(1.0),
        seed: 7_200_001,
        threads: 2,
        ..ProtocolConfig::default()
    };
    let search = OracleConfig {
        margin_seconds: 0.3,
        settle_seconds: 0.3,
        ..oracle(2)
    };
    let (ev, recs) = recover_failures(&p, &proto, &search, &|_, _| {}).expect("search");
    assert!(
        recs.iter().filter(|r| r.recovered).count() >= 1,
        "a saved start to record: {recs:?}"
    );
    let dir = scratch("replay");
    write_report(&dir, &ev, &recs, &search, "test").expect("report");
    let report = dir.join("recoveries.json");
    let prior = read_recoveries(&report, &proto, &search).expect("the report reads back");
    let rows = |rs: &[roverfly_eval::recover::Recovery]| {
        rs.iter()
            .map(|r| r.demonstration.clone())
            .collect::<Vec<_>>()
    };
    for record_history in [None, Some(10), Some(1)] {
        let o = OracleConfig {
            record_history,
            ..search.clone()
        };
        let (_, again) = replay_failures(&p, &proto, &o, &prior, &|_, _| {}).expect("replay");
        assert_eq!(again.len(), recs.len());
        for (a, r) in again.iter().zip(&recs) {
            assert_eq!(
                (a.stream, a.recovered, &a.correction, a.correction_from),
                (r.stream, r.recovered, &r.correction, r.correction_from)
            );
        }
        match record_history {
            None => assert_eq!(rows(&again), rows(&recs)),
            Some(h) => {
                for (a, r) in again.iter().zip(&recs) {
                    let (Some(a), Some(r)) = (&a.demonstration, &r.demonstration) else {
                        assert_eq!(a.demonstration.is_some(), r.demonstration.is_some());
                        continue;
                    };
                    assert_eq!(a.layout().history, h);
                    let back = if h > 5 {
                        a.with_history(5).expect("cut")
                    } else {
                        r.with_history(h).expect("cut")
                    };
                    assert_eq!(&back, if h > 5 { r } else { a }, "stream {}", r.source());
                    let mut env = p.env.clone();
                    env.observation.history = h;
                    a.check_env(&env).expect("the longer history's contract");
                }
            }
        }
    }
    // Another search's report, or one missing a failure, is refused.
    let other = OracleConfig {
        sigma: 0.25,
        ..search.clone()
    };
    let e = read_recoveries(&report, &proto, &other)
        .expect_err("other settings")
        .to_string();
    assert!(e.contains("sigma"), "{e}");
    let e = replay_failures(&p, &proto, &search, &prior[1..], &|_, _| {})
        .expect_err("a missing failure")
        .to_string();
    assert!(e.contains("failures"), "{e}");
    let mut moved = prior.clone();
    moved[0].correction.pop();
    let e = format!(
        "{:#}",
        replay_failures(&p, &proto, &search, &moved, &|_, _| {}).expect_err("a bad correction")
    );
    assert!(e.contains("correction"), "{e}");
    let e = read_recoveries(&dir.join("absent.json"), &proto, &search)
        .expect_err("absent")
        .to_string();
    assert!(e.contains("absent.json"), "{e}");
    // A history past the bound, and a policy without history recorded with one (it would fly
    // other flights there), are refused before anything is flown.
    let far = OracleConfig {
        record_history: Some(65),
        ..search.clone()
    };
    let e = replay_failures(&p, &proto, &far, &prior, &|_, _| {})
        .expect_err("past the bound")
        .to_string();
    assert!(e.contains("record_history 65"), "{e}");
    let h0 = policy::from_path(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../docs/results/eval/ablation-final/default/runs/d-h0-s1"),
        false,
    )
    .expect("the ablation's H = 0 policy");
    assert_eq!(h0.env.observation.history, 0);
    let longer = OracleConfig {
        record_history: Some(5),
        ..search.clone()
    };
    let e = recover_failures(&h0, &proto, &longer, &|_, _| {})
        .expect_err("an H = 0 policy recorded at H = 5")
        .to_string();
    assert!(e.contains("reads no history"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The tracking search (`recover --objective track`) of the published policy: every episode of
/// the asked condition is searched, failed or not, over the start; the kept correction never
/// flies the start worse than the policy does alone (δ = 0 is its first candidate) and always
/// completes where the policy completes; the report says what was searched; a search of the
/// other objective is a different search to its journal; nonsense is refused by name.
#[test]
fn the_tracking_search_lowers_every_episodes_start_and_keeps_only_completed_corrections() {
    use roverfly_eval::recover::{transient_by_suite, write_report, Objective};
    let p = reference_policy();
    let track = |threads: usize| OracleConfig {
        objective: Objective::Track {
            window_seconds: 0.5,
        },
        only: vec!["tracking/payload".to_owned()],
        demonstrations: false,
        ..oracle(threads)
    };
    let (ev, recs) = recover_failures(&p, &protocol(2), &track(2), &|_, _| {}).expect("search");
    let payload: Vec<_> = ev
        .episodes
        .iter()
        .filter(|r| r.suite == "tracking/payload")
        .collect();
    assert_eq!(recs.len(), payload.len(), "every payload episode, no other");
    let mut lowered = 0;
    for (r, row) in recs.iter().zip(&payload) {
        assert_eq!(
            (r.suite.as_str(), r.stream),
            (row.suite.as_str(), row.stream)
        );
        assert_eq!(r.correction_from, 0.0);
        assert_eq!(r.iterations, 4, "every iteration is run: {r:?}");
        let [policy, searched] = r.horizon_rms.expect("the horizon's RMS error");
        assert!(policy.is_finite() && searched.is_finite(), "{r:?}");
        if row.end == "truncated" {
            assert!(r.recovered, "a start the policy completes completes: {r:?}");
            assert!(searched <= policy, "{r:?}");
            lowered += usize::from(searched < policy);
        }
        assert_eq!(r.recovered, r.corrected_end == "truncated", "{r:?}");
        // The training reward of both flights, each flown to its end. The policy's own
        // flight is flown alone, the evaluation's in a batch: equal up to the batched
        // matmuls' rounding where both complete. A correction of zero is the policy's flight.
        let ret = r.returns.expect("the returns");
        assert!(ret.policy.is_finite() && ret.corrected.is_finite(), "{r:?}");
        if row.end == "truncated" && r.end == "truncated" {
            assert!(
                (ret.policy - row.episode_return).abs() <= 1e-3 * row.episode_return.abs(),
                "{ret:?} against the evaluation's {}",
                row.episode_return
            );
        }
        if r.correction.iter().all(|&d| d == 0.0) {
            assert_eq!(ret.policy.to_bits(), ret.corrected.to_bits(), "{r:?}");
        }
        // The reported cost is the kept candidate's RMS error (it survives the horizon).
        if r.recovered {
            assert!((r.cost - searched).abs() < 1e-12, "{r:?}");
        }
    }
    assert!(
        lowered >= 1,
        "the search lowers some start's error: {recs:?}"
    );
    let splits = transient_by_suite(&ev, &recs);
    assert_eq!(splits.len(), 1);
    let s = &splits[0];
    assert_eq!(
        (s.suite.as_str(), s.episodes, s.completed),
        (
            "tracking/payload",
            payload.len(),
            payload.iter().filter(|r| r.end == "truncated").count()
        )
    );
    assert!(s.searched_completed >= s.completed, "{s:?}");
    assert!(s.searched_horizon_rms <= s.horizon_rms + 1e-12, "{s:?}");
    assert!(s.line().starts_with("tracking/payload: the policy"));
    // The same on one thread, to the bit.
    let (_, again) = recover_failures(&p, &protocol(1), &track(1), &|_, _| {}).expect("search");
    assert_eq!(format!("{recs:?}"), format!("{again:?}"));

    let dir = scratch("transient");
    write_report(&dir, &ev, &recs, &track(2), "test").expect("report");
    let md = std::fs::read_to_string(dir.join("recoveries.md")).expect("report");
    assert!(
        md.starts_with("# How low can the start's error go?"),
        "{md}"
    );
    assert!(md.contains("| tracking/payload | 6 |"), "{md}");
    let both = recs
        .iter()
        .filter(|r| r.recovered && r.end == "truncated")
        .count();
    assert!(both >= 1, "{recs:?}");
    assert!(
        md.contains("| suite | episodes | policy: return | searched: return | searched higher |")
            && md.lines().any(
                |l| l.starts_with(&format!("| tracking/payload | {both} | "))
                    && l.matches(" → ").count() == RewardTerm::COUNT
            ),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("recoveries.json")).expect("json"))
            .expect("json");
    assert_eq!(
        json["oracle"]["objective"],
        serde_json::json!({"track": {"window_seconds": 0.5}})
    );
    assert_eq!(json["suites"][0]["suite"], "tracking/payload");
    let csv = std::fs::read_to_string(dir.join("recoveries.csv")).expect("csv");
    assert!(
        csv.lines().next().is_some_and(|h| h.ends_with(
            "policy_horizon_rms,corrected_horizon_rms,corrected_settling_time,policy_return,\
                 corrected_return"
        )),
        "{csv}"
    );
    // Replayed by a survival search, the report names the setting that differs.
    let e = roverfly_eval::recover::read_recoveries(
        &dir.join("recoveries.json"),
        &protocol(2),
        &oracle(2),
    )
    .expect_err("another search's report");
    assert!(format!("{e:#}").contains("`objective` differs"), "{e:#}");

    // The journal of a tracking search is not a survival search's.
    let journal = dir.join(JOURNAL_FILE);
    recover_failures_journaled(&p, &protocol(2), &track(2), &journal, &|_, _| {})
        .expect("journaled");
    let e = recover_failures_journaled(&p, &protocol(2), &oracle(2), &journal, &|_, _| {})
        .expect_err("another search's journal");
    assert!(format!("{e:#}").contains("journal"), "{e:#}");

    assert!(
        recs.iter().all(|r| r.corrected_settling_time.is_none()),
        "a tracking episode is not timed to settling"
    );
    // A hover condition with a cable has its settling figures, the policy's and the searched
    // ones (T_s of each corrected episode over its T_n); a tracking condition has none.
    assert!(s.settling.is_none());
    let hover = ProtocolConfig {
        episodes: 4,
        suites: vec!["hover".to_owned()],
        hover_seconds: 3.0,
        settling_eps: 0.05,
        threads: 2,
        ..ProtocolConfig::default()
    };
    let o = OracleConfig {
        only: vec!["hover/payload".to_owned()],
        ..track(2)
    };
    let (ev, recs) = recover_failures(&p, &hover, &o, &|_, _| {}).expect("hover search");
    assert_eq!(recs.len(), 4);
    let split = transient_by_suite(&ev, &recs);
    let t = split[0]
        .settling
        .expect("a hover condition's settling figures");
    let rows: Vec<_> = ev
        .episodes
        .iter()
        .filter(|r| r.suite == "hover/payload")
        .collect();
    assert_eq!(
        t.settled,
        rows.iter().filter(|r| r.settling_time.is_some()).count()
    );
    let ratios: Vec<f64> = recs
        .iter()
        .zip(&rows)
        .filter_map(|(r, row)| {
            assert!(r.recovered || r.corrected_settling_time.is_none(), "{r:?}");
            r.corrected_settling_time
                .map(|ts| ts / row.natural_period.expect("T_n"))
        })
        .collect();
    assert!(
        !ratios.is_empty(),
        "some corrected hover settles within 5 cm: {recs:?}"
    );
    assert_eq!(t.searched_settled, ratios.len());
    assert!((t.searched_ratio - ratios.iter().sum::<f64>() / ratios.len() as f64).abs() < 1e-12);
    for r in &recs {
        if let Some(ts) = r.corrected_settling_time {
            assert!((0.0..=3.0).contains(&ts), "{r:?}");
        }
    }

    for (bad, name) in [
        (
            OracleConfig {
                objective: Objective::Track {
                    window_seconds: 0.0,
                },
                ..oracle(1)
            },
            "window_seconds",
        ),
        (
            OracleConfig {
                only: vec!["tracking/heavy".to_owned()],
                ..oracle(1)
            },
            "tracking/heavy",
        ),
    ] {
        let e = recover_failures(&p, &protocol(1), &bad, &|_, _| {}).expect_err("refused");
        assert!(format!("{e:#}").contains(name), "{e:#}");
    }
}

/// The survival search's settings read as they did before the objective and the condition
/// filter existed, so that its earlier reports and journals still match.
#[test]
fn the_default_search_settings_serialise_as_before() {
    let v = serde_json::to_value(OracleConfig::default()).expect("json");
    let keys: Vec<&str> = v
        .as_object()
        .expect("object")
        .keys()
        .map(String::as_str)
        .collect();
    assert!(
        !keys.contains(&"objective")
            && !keys.contains(&"only")
            && !keys.contains(&"correction_scales"),
        "{keys:?}"
    );
    assert!(keys.contains(&"margin_seconds"), "{keys:?}");
}
