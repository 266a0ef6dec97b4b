//! Backplay (`env.training.backplay_file`): training episodes started part of the way along a
//! recorded flight. The replayed start is the recorded flight's physics to the bit, the draws
//! are the seed's, and a file that is damaged, bounded out or recorded under another
//! environment is refused by name.

use std::io::Write as _;
use std::path::PathBuf;
use std::sync::Arc;

use roverfly_common::env::{
    ActionKind, Backplay, BackplayError, BackplayFlight, DelayModel, Env, EnvConfig,
    EpisodeOverrides, VecEnv, MAX_BACKPLAY_AFTER_UPDATES,
};
use roverfly_common::sim::State;
use roverfly_common::ConfigError;

/// An evaluation-like environment: the paper profile without impulse disturbances, from
/// gentle starts (the test's open-loop flights must not end).
fn recorded_env() -> EnvConfig {
    let mut c = EnvConfig::paper();
    c.disturbances.enabled = false;
    c.initial.velocity = 0.0;
    c.initial.body_rate = 0.0;
    c.initial.attitude = 0.0;
    c.initial.cable_tilt = 0.05;
    c
}

/// `cfg` trained with backplay at `fraction` from `file`, impulses on.
fn training_env(mut cfg: EnvConfig, file: &str, fraction: f64) -> EnvConfig {
    cfg.disturbances.enabled = true;
    cfg.training.backplay_file = Some(file.to_owned());
    cfg.training.backplay_fraction = Some(fraction);
    cfg
}

/// A flight of `steps` steps from stream `stream`'s payload start (l = 1 m, m_P = 0.2 kg),
/// flown with a hover action and a slow roll wobble; each step's true state after it.
fn flight(cfg: &EnvConfig, stream: u64, steps: usize) -> (BackplayFlight, Vec<State>) {
    let mut env = Env::new(Arc::new(cfg.clone()), 11, stream).expect("env");
    let mut obs = vec![0.0; env.obs_dim()];
    let overrides = EpisodeOverrides {
        payload_mass: Some(0.2),
        cable_length: Some(1.0),
        trajectory: None,
    };
    env.reset_with(&overrides, &mut obs).expect("reset");
    let episode = env.episode().clone();
    let hover = env.hover_action();
    let mut actions = Vec::new();
    let mut states = Vec::new();
    for t in 0..steps {
        let mut a = hover.clone();
        a[1] = 0.02 * (t as f32 * 0.1).sin();
        let out = env.step(&a, &mut obs).expect("step");
        assert!(
            out.finished.is_none(),
            "the recorded flight ended at step {t}"
        );
        actions.extend_from_slice(&a);
        states.push(*env.sim().state());
    }
    (
        BackplayFlight::new(&format!("test stream {stream}"), &episode, actions),
        states,
    )
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("roverfly-backplay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

#[test]
fn a_backplay_start_is_the_recorded_flight_to_the_bit_at_the_drawn_step() {
    let rec = recorded_env();
    let (f0, s0) = flight(&rec, 3, 80);
    let (f1, s1) = flight(&rec, 4, 70);
    let flights = [(f0.clone(), s0), (f1.clone(), s1)];
    let b = Arc::new(Backplay::new(&rec, vec![f0, f1]).expect("flights"));
    assert_eq!((b.len(), b.steps(), b.action_dim()), (2, 150, 4));
    let cfg = Arc::new(training_env(rec.clone(), "in memory", 1.0));
    let mut env = Env::with_backplay(Arc::clone(&cfg), 5, 0, Some(Arc::clone(&b))).expect("env");
    let mut obs = vec![0.0; env.obs_dim()];
    let mut seen = std::collections::BTreeSet::new();
    let mut late = 0;
    for _ in 0..40 {
        env.reset(&mut obs).expect("reset");
        let (i, k) = env
            .backplayed()
            .expect("every reset backplays at fraction 1");
        let (want_flight, states) = &flights[i];
        assert!(k as usize <= want_flight.actions.len() / 4);
        assert_eq!(env.steps(), k, "the episode goes on from step k");
        assert_eq!(env.episode(), &want_flight.episode());
        let want = match k {
            0 => want_flight.episode().initial,
            k => states[k as usize - 1],
        };
        // Impulses are on in this environment, but none is drawn while replaying.
        assert_eq!(*env.sim().state(), want, "flight {i}, step {k}");
        assert!(obs.iter().all(|x| x.is_finite()));
        seen.insert(i);
        late += usize::from(k > 40);
        // The policy flies on from there.
        let hover = env.hover_action();
        env.step(&hover, &mut obs)
            .expect("a step after the hand-over");
    }
    assert_eq!(seen.len(), 2, "both flights are drawn");
    assert!(
        late > 5,
        "steps are drawn along the whole flight ({late} past step 40)"
    );
}

#[test]
fn backplay_draws_are_the_seeds_and_a_fraction_of_the_resets_backplays() {
    let rec = recorded_env();
    let (f, _) = flight(&rec, 3, 60);
    let b = Arc::new(Backplay::new(&rec, vec![f]).expect("flights"));
    let cfg = Arc::new(training_env(rec, "in memory", 0.25));
    let run = |seed: u64| {
        let mut env =
            Env::with_backplay(Arc::clone(&cfg), seed, 2, Some(Arc::clone(&b))).expect("env");
        let mut obs = vec![0.0; env.obs_dim()];
        let mut out = Vec::new();
        for _ in 0..400 {
            env.reset(&mut obs).expect("reset");
            out.push((env.backplayed(), obs.clone()));
        }
        out
    };
    let (a, again, other) = (run(9), run(9), run(10));
    assert_eq!(a, again, "the same seed gives the same starts, bit for bit");
    assert_ne!(a, other);
    let n = a.iter().filter(|(bp, _)| bp.is_some()).count();
    assert!(
        (60..=140).contains(&n),
        "{n} of 400 backplayed at fraction 0.25"
    );
}

#[test]
fn backplay_waits_for_the_policy_version_it_is_set_to_start_at() {
    let rec = recorded_env();
    let (f, _) = flight(&rec, 3, 60);
    let b = Arc::new(Backplay::new(&rec, vec![f]).expect("flights"));
    let mut cfg = training_env(rec.clone(), "in memory", 1.0);
    cfg.training.backplay_after_updates = Some(50);
    cfg.validate().expect("valid");
    let mut env = Env::with_backplay(Arc::new(cfg), 4, 1, Some(Arc::clone(&b))).expect("env");
    let mut plain = Env::new(Arc::new(rec), 4, 1).expect("env");
    let mut obs = vec![0.0; env.obs_dim()];
    let mut plain_obs = obs.clone();
    // Before update 50 every reset is the configured start, the same draws as without backplay.
    for version in [0, 1, 49] {
        env.set_policy_version(version);
        env.reset(&mut obs).expect("reset");
        plain.reset(&mut plain_obs).expect("reset");
        assert_eq!(env.backplayed(), None, "version {version}");
        assert_eq!(
            obs, plain_obs,
            "version {version}: the configured start, to the bit"
        );
    }
    // From update 50 on, the fraction (here every reset) starts along the flight.
    for version in [50, 51, 10_000] {
        env.set_policy_version(version);
        env.reset(&mut obs).expect("reset");
        assert!(env.backplayed().is_some(), "version {version}");
    }
    // A batch on a file: its first episodes are configured starts, and it passes the version
    // to each of its environments.
    let path = scratch("after").join("flights.json.gz");
    b.write(&path).expect("write");
    let mut c = training_env(recorded_env(), &path.display().to_string(), 1.0);
    c.training.backplay_after_updates = Some(3);
    let mut v = VecEnv::new(Arc::new(c), 1, 4, 1).expect("envs");
    assert!(v.envs().iter().all(|e| e.backplayed().is_none()));
    v.set_policy_version(3);
    assert!(v.envs().iter().all(|e| e.policy_version() == 3));
}

#[test]
fn a_vec_env_reads_the_file_once_checks_its_digest_and_refuses_what_does_not_fit() {
    let rec = recorded_env();
    let (f, _) = flight(&rec, 3, 50);
    let b = Backplay::new(&rec, vec![f.clone()]).expect("flights");
    let dir = scratch("file");
    let path = dir.join("flights.json.gz");
    b.write(&path).expect("write");
    let back = Backplay::read(&path).expect("read back");
    assert_eq!(back, b);
    assert_eq!(back.digest(), b.digest());
    let file = path.display().to_string();

    let cfg = training_env(rec.clone(), &file, 1.0);
    let v = VecEnv::new(Arc::new(cfg.clone()), 3, 1, 1).expect("a batch on the file");
    assert!(v.envs().iter().all(|e| e.backplayed().is_some()));

    // A pinned digest is checked; a wrong one is refused with both digests.
    let mut pinned = cfg.clone();
    pinned.training.backplay_sha256 = Some(b.digest().to_uppercase());
    VecEnv::new(Arc::new(pinned.clone()), 1, 1, 1).expect("the pinned digest");
    pinned.training.backplay_sha256 = Some("0".repeat(64));
    let e = VecEnv::new(Arc::new(pinned), 1, 1, 1)
        .expect_err("another digest")
        .to_string();
    assert!(
        e.contains(b.digest()) && e.contains("backplay_sha256"),
        "{e}"
    );

    // A missing file names the field and the working directory.
    let e = Env::new(
        Arc::new(training_env(rec.clone(), "no/such/flights.json.gz", 0.5)),
        1,
        0,
    )
    .expect_err("a missing file")
    .to_string();
    assert!(
        e.contains("no/such/flights.json.gz") && e.contains("working directory"),
        "{e}"
    );

    // Flights of another action contract, policy step or episode length are refused.
    let mut tvec = training_env(rec.clone(), &file, 1.0);
    tvec.action.kind = ActionKind::Tvec;
    let e = Env::new(Arc::new(tvec), 1, 0)
        .expect_err("tvec")
        .to_string();
    assert!(e.contains("[env.action]"), "{e}");
    let mut fast = training_env(rec.clone(), &file, 1.0);
    fast.sim.integrator.substeps += 1;
    let e = Env::new(Arc::new(fast), 1, 0)
        .expect_err("step")
        .to_string();
    assert!(e.contains("policy step"), "{e}");
    let mut short = training_env(rec.clone(), &file, 1.0);
    short.episode_steps = 40;
    let e = Env::new(Arc::new(short), 1, 0)
        .expect_err("short")
        .to_string();
    assert!(
        e.contains("50 steps") && e.contains("40-step episode"),
        "{e}"
    );

    // Garbage on disk: not gzip, gzip of garbage, a truncated file.
    let junk = dir.join("junk.json.gz");
    std::fs::write(&junk, b"not a gzip stream at all").expect("junk");
    let e = Backplay::read(&junk).expect_err("junk").to_string();
    assert!(e.contains("junk.json.gz") && e.contains("gzip"), "{e}");
    let mut z = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    z.write_all(b"{\"format\": 3}").expect("gz");
    std::fs::write(&junk, z.finish().expect("gz")).expect("junk");
    let e = Backplay::read(&junk).expect_err("gzip of junk").to_string();
    assert!(e.contains("not a backplay document"), "{e}");
    let whole = std::fs::read(&path).expect("file");
    std::fs::write(&junk, &whole[..whole.len() / 2]).expect("truncated");
    assert!(Backplay::read(&junk).is_err(), "a truncated file");
    std::fs::remove_dir_all(&dir).ok();
}

/// The document `b` with its first flight edited by `edit`, as bytes.
fn edited(b: &Backplay, edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
    let dir = scratch("edit");
    let path = dir.join("f.json.gz");
    b.write(&path).expect("write");
    let gz = std::fs::read(&path).expect("read");
    let mut text = String::new();
    use std::io::Read as _;
    flate2::read::GzDecoder::new(&gz[..])
        .read_to_string(&mut text)
        .expect("gunzip");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");
    edit(&mut v["flights"][0]);
    std::fs::remove_dir_all(&dir).ok();
    serde_json::to_vec(&v).expect("json")
}

/// An edit of a flight's JSON.
type Edit = Box<dyn Fn(&mut serde_json::Value)>;

#[test]
fn a_flight_out_of_bounds_is_refused_by_name() {
    let rec = recorded_env();
    let (f, _) = flight(&rec, 3, 20);
    let b = Backplay::new(&rec, vec![f]).expect("flights");
    let cases: [(&str, Edit); 7] = [
        (
            "action entry 5",
            Box::new(|f| f["actions"][5] = serde_json::json!(1.5)),
        ),
        (
            "whole number",
            Box::new(|f| {
                f["actions"].as_array_mut().map(|a| a.pop());
            }),
        ),
        (
            "delay 5 s",
            Box::new(|f| f["delay"] = serde_json::json!(5.0)),
        ),
        (
            "quaternion",
            Box::new(|f| f["initial"][6] = serde_json::json!(2.0)),
        ),
        (
            "its plant says",
            Box::new(|f| f["payload_mass"] = serde_json::json!(0.05)),
        ),
        (
            "ramp",
            Box::new(|f| f["trajectory"]["ramp"] = serde_json::json!(0.0)),
        ),
        (
            "the plant is refused",
            Box::new(|f| f["params"]["quad"]["mass"] = serde_json::json!(-1.0)),
        ),
    ];
    for (want, edit) in cases {
        let bytes = edited(&b, edit);
        let e = Backplay::from_bytes("edited", &bytes)
            .expect_err(want)
            .to_string();
        assert!(e.contains(want) && e.contains("flight 0"), "{want}: {e}");
    }
    // An empty file and an unknown field.
    let none = Backplay::new(&rec, Vec::new())
        .expect_err("no flights")
        .to_string();
    assert!(none.contains("0 flights"), "{none}");
    let bytes = edited(&b, |f| f["extra"] = serde_json::json!(1));
    let e = Backplay::from_bytes("edited", &bytes)
        .expect_err("extra")
        .to_string();
    assert!(e.contains("extra"), "{e}");
    assert!(matches!(
        Backplay::from_bytes("edited", b"[1, 2"),
        Err(BackplayError::Format { .. })
    ));
}

#[test]
fn backplay_settings_are_refused_by_name_when_they_do_not_go_together() {
    let set = |file: Option<&str>, fraction: Option<f64>, sha: Option<&str>| {
        let mut c = EnvConfig::paper();
        c.training.backplay_file = file.map(str::to_owned);
        c.training.backplay_fraction = fraction;
        c.training.backplay_sha256 = sha.map(str::to_owned);
        c.validate()
    };
    let field = |r: Result<(), ConfigError>| match r {
        Err(ConfigError::Invalid { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    set(Some("f.json.gz"), Some(0.2), None).expect("file and fraction");
    assert_eq!(field(set(Some("f"), None, None)), "training.backplay_file");
    assert_eq!(
        field(set(None, Some(0.2), None)),
        "training.backplay_fraction"
    );
    let mut c = EnvConfig::paper();
    c.training.backplay_seconds = Some(1.0);
    assert_eq!(field(c.validate()), "training.backplay_seconds");
    c.training.backplay_seconds = None;
    c.training.backplay_until = Some(0.5);
    assert_eq!(field(c.validate()), "training.backplay_until");
    c.training.backplay_until = None;
    c.training.backplay_after_updates = Some(1000);
    assert_eq!(field(c.validate()), "training.backplay_after_updates");
    let mut late = EnvConfig::paper();
    late.training.backplay_file = Some("f".to_owned());
    late.training.backplay_fraction = Some(0.5);
    late.training.backplay_after_updates = Some(1000);
    late.validate().expect("with a file");
    for edge in [0, MAX_BACKPLAY_AFTER_UPDATES] {
        late.training.backplay_after_updates = Some(edge);
        late.validate().expect("at the bounds");
    }
    late.training.backplay_after_updates = Some(MAX_BACKPLAY_AFTER_UPDATES + 1);
    assert_eq!(field(late.validate()), "training.backplay_after_updates");
    for bad in [0.0, -0.1, 1.5, f64::NAN] {
        assert_eq!(
            field(set(Some("f"), Some(bad), None)),
            "training.backplay_fraction",
            "{bad}"
        );
    }
    assert_eq!(
        field(set(Some("f"), Some(0.2), Some("abc"))),
        "training.backplay_sha256"
    );
    assert_eq!(
        field(set(None, None, Some(&"a".repeat(64)))),
        "training.backplay_sha256"
    );
    // The reference queue redraws its delays: a flight would not fly again as recorded.
    let mut q = EnvConfig::paper();
    q.action.delay = DelayModel::ReferenceQueue;
    q.training.backplay_file = Some("f".to_owned());
    q.training.backplay_fraction = Some(0.2);
    assert_eq!(field(q.validate()), "training.backplay_file");
    // The settings read from TOML as any other training field.
    let c = EnvConfig::from_toml_str(
        "[training]\nbackplay_file = \"f.json.gz\"\nbackplay_fraction = 0.3\n",
    )
    .expect("toml");
    assert_eq!(c.training.backplay_fraction, Some(0.3));
    // Flights given to an environment that was not configured for them are refused.
    let rec = recorded_env();
    let (f, _) = flight(&rec, 3, 10);
    let b = Arc::new(Backplay::new(&rec, vec![f]).expect("flights"));
    assert!(Env::with_backplay(Arc::new(rec), 1, 0, Some(b)).is_err());
}

#[test]
fn a_backplay_episode_ends_its_set_time_after_the_hand_over_and_hands_over_early_when_asked() {
    let rec = recorded_env();
    let (f, states) = flight(&rec, 3, 80);
    let b = Arc::new(Backplay::new(&rec, vec![f]).expect("flights"));
    let mut cfg = training_env(rec.clone(), "in memory", 1.0);
    cfg.training.backplay_seconds = Some(0.2);
    cfg.training.backplay_until = Some(0.25);
    cfg.validate().expect("valid");
    let dt = cfg.policy_dt();
    let limit = (0.2 / dt).round() as u32;
    let mut env = Env::with_backplay(Arc::new(cfg), 7, 0, Some(Arc::clone(&b))).expect("env");
    let mut obs = vec![0.0; env.obs_dim()];
    let mut most = 0;
    for _ in 0..30 {
        env.reset(&mut obs).expect("reset");
        let (_, k) = env.backplayed().expect("backplayed");
        assert!(k <= 20, "hand-over at {k}, past a quarter of 80 steps");
        most = most.max(k);
        let hover = env.hover_action();
        let mut n = 0;
        loop {
            let out = env.step(&hover, &mut obs).expect("step");
            n += 1;
            if out.finished.is_some() {
                assert!(
                    out.truncated,
                    "a gentle start ends by the limit, not a bound"
                );
                break;
            }
        }
        assert_eq!(n, limit, "{limit} steps after the hand-over at {k}");
    }
    assert!(
        most > 10,
        "hand-overs spread over the first quarter ({most})"
    );

    // A chosen hand-over, as `roverfly-eval handover` flies it; past the end it is the end.
    let mut plain = Env::new(Arc::new(rec), 1, 0).expect("env");
    assert!(plain.start_along(&b, 0, 30, &mut obs).expect("start"));
    assert_eq!(*plain.sim().state(), states[29]);
    assert!(plain.start_along(&b, 0, 1000, &mut obs).expect("start"));
    assert_eq!(plain.steps(), 80);
    assert!(
        plain.start_along(&b, 1, 0, &mut obs).is_err(),
        "no flight 1"
    );
}

#[test]
fn merged_files_hold_every_flight_in_order_and_only_of_one_contract() {
    let rec = recorded_env();
    let (f0, _) = flight(&rec, 3, 10);
    let (f1, _) = flight(&rec, 4, 12);
    let a = Backplay::new(&rec, vec![f0.clone()]).expect("a");
    let b = Backplay::new(&rec, vec![f1.clone(), f0.clone()]).expect("b");
    let m = Backplay::merged(&[a.clone(), b]).expect("merged");
    assert_eq!((m.len(), m.steps()), (3, 32));
    let sources: Vec<_> = (0..3)
        .map(|i| m.flight(i).expect("flight").0.actions.len())
        .collect();
    assert_eq!(sources, [40, 48, 40]);
    let mut tvec = rec.clone();
    tvec.action.kind = ActionKind::Tvec;
    let t = Backplay::new(
        &tvec,
        vec![BackplayFlight {
            actions: vec![0.0; 9],
            ..f0
        }],
    )
    .expect("a tvec file");
    let e = Backplay::merged(&[a, t])
        .expect_err("two contracts")
        .to_string();
    assert!(e.contains("part 1"), "{e}");
    assert!(Backplay::merged(&[]).is_err());
}
