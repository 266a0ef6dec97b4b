//! The distributed mode with real processes: a `zenohd` router, a learner and actors in client
//! mode on loopback (and peer mode without a router). Each test has its own ports, key prefix
//! and run folder; every wait has a deadline.

use std::path::Path;
use std::time::{Duration, Instant};

use roverfly_tests::{
    bin, chunks_by_actor, free_port, last_metric, router, scratch, unique_prefix,
    wait_actor_version, write_tiny_config, Observer, Proc,
};
use zenoh::Wait as _;

/// A small, fast run: a tiny network, short chunks, asynchronous actors.
fn write_config(dir: &Path, run: &str, actors: usize) -> std::path::PathBuf {
    write_config_with(dir, run, actors, "[32, 32]")
}

/// The same with trunk sizes `hidden` (e.g. `[640, 640]` makes 4.4 MB snapshots).
fn write_config_with(dir: &Path, run: &str, actors: usize, hidden: &str) -> std::path::PathBuf {
    let head = format!(
        r#"seed = 11

[rollout]
num_envs = 8
actors = {actors}
steps_per_env = 32
max_policy_lag = 2
synchronous = false

[ppo]
lr = 1e-3
epochs = 2
minibatch_size = 256
threads = 1

[checkpoint]
every_updates = 5
keep = 2
"#
    );
    write_tiny_config(dir, run, &head, hidden)
}

fn learner_args(config: &Path, runs: &Path, prefix: &str, net: &[String]) -> Vec<String> {
    let mut a = vec![
        "--config".to_owned(),
        config.display().to_string(),
        "--runs-dir".to_owned(),
        runs.display().to_string(),
        "--quiet".to_owned(),
        "--set".to_owned(),
        format!("net.prefix=\"{prefix}\""),
    ];
    a.extend_from_slice(net);
    a
}

fn actor_args(run: &str, id: u32, prefix: &str, net: &[String]) -> Vec<String> {
    let mut a = vec![
        "run".to_owned(),
        "--run".to_owned(),
        run.to_owned(),
        "--id".to_owned(),
        id.to_string(),
        "--report-every".to_owned(),
        "0.5".to_owned(),
        "--wait".to_owned(),
        "60".to_owned(),
        "--set".to_owned(),
        format!("net.prefix=\"{prefix}\""),
    ];
    a.extend_from_slice(net);
    a
}

const T: Duration = Duration::from_secs(60);

/// Learner + router + two actors; an actor killed mid-run; a late actor; garbage on the
/// trajectory keys; the learner killed and resumed from its checkpoint while actors run; the
/// router killed and restarted.
#[test]
fn router_learner_and_actors_survive_kills_restarts_and_garbage() {
    let dir = scratch("router");
    let port = free_port();
    let prefix = unique_prefix("router");
    let run = "e2e";
    let ep = format!("tcp/127.0.0.1:{port}");
    let net = vec![
        "--mode".to_owned(),
        "client".to_owned(),
        "--connect".to_owned(),
        ep.clone(),
    ];
    let mut zenohd = router(&dir, port);
    let config = write_config(&dir, run, 2);
    let runs = dir.join("runs");
    let (learner_bin, actor_bin) = (bin("roverfly-learner"), bin("roverfly-actor"));

    // Actors first: start order does not matter.
    let a0 = Proc::start(
        "actor0",
        &dir,
        &actor_bin,
        &actor_args(run, 0, &prefix, &net),
    );
    let mut a1 = Proc::start(
        "actor1",
        &dir,
        &actor_bin,
        &actor_args(run, 1, &prefix, &net),
    );
    std::thread::sleep(Duration::from_millis(500));
    let mut big = vec![
        "--set".to_owned(),
        "net.max_message_bytes=4000000".to_owned(),
    ];
    big.extend_from_slice(&net);
    let mut learner = Proc::start(
        "learner",
        &dir,
        &learner_bin,
        &learner_args(&config, &runs, &prefix, &big),
    );
    let mut obs = Observer::new(&ep, true, &prefix, run);

    // Versions advance and both actors contribute.
    let (v, rec) = obs.wait_until("both actors contribute", T, |v, rec| {
        let by = chunks_by_actor(rec);
        v >= 5 && by.len() == 2 && by.iter().all(|&(_, n)| n > 0)
    });
    eprintln!("v{v}: {rec}");
    // Actors receive each new version.
    wait_actor_version(&a0, v, T);
    wait_actor_version(&a1, v, T);

    // Kill an actor: the learner notices, training continues on the other.
    a1.kill();
    learner.wait_for("actor 1 (incarnation", 0, T);
    let (v_kill, _) = obs.wait_until("versions after the kill", T, |_, _| true);
    let (v_after, _) = obs.wait_until("training continues", T, |v, _| v >= v_kill + 5);
    assert!(v_after >= v_kill + 5);
    // The same actor id started again is a new incarnation.
    let skip = learner.output().len();
    let a1b = Proc::start(
        "actor1-again",
        &dir,
        &actor_bin,
        &actor_args(run, 1, &prefix, &net),
    );
    let line = learner.wait_for("actor 1 rejoined", skip, T);
    assert!(line.contains("a restarted process"), "{line}");
    wait_actor_version(&a1b, v_after, T);

    // A late actor has the current weights at once.
    let (v_now, _) = obs.wait_until("a version", T, |_, _| true);
    let mut a2 = Proc::start(
        "actor2",
        &dir,
        &actor_bin,
        &actor_args(run, 2, &prefix, &net),
    );
    let line = a2.wait_for("in hand", 0, T);
    let first: u64 = line
        .split("policy v")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|d| d.parse().ok())
        .expect("version in the line");
    assert!(
        first >= v_now,
        "late actor started at v{first}, learner was at v{v_now}: {line}"
    );
    let ms: f64 = line
        .split("in hand ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|d| d.parse().ok())
        .expect("ms in the line");
    assert!(ms < 5000.0, "{line}");
    obs.wait_until("the late actor contributes", T, |_, rec| {
        chunks_by_actor(rec).iter().any(|&(a, n)| a == 2 && n > 0)
    });

    // Garbage, truncated and oversized messages on the trajectory keys are refused and
    // counted; training goes on.
    let k = obs.keys.traj(999);
    let mut valid_header = b"RVFT".to_vec();
    valid_header.extend_from_slice(&roverfly_common::wire::WIRE_FORMAT_VERSION.to_le_bytes());
    valid_header.extend_from_slice(&roverfly_common::wire::EPISODE_STATS_SCHEMA.to_le_bytes());
    for payload in [
        b"definitely not a chunk".to_vec(),
        vec![0u8; 3],
        valid_header.clone(),
        [valid_header.clone(), vec![0xff; 64]].concat(),
        // Over the learner's 4 MB bound, under Zenoh's (ours plus 64 KiB for headers): counted.
        vec![7u8; 4_030_000],
        // Over Zenoh's receive bound too: Zenoh drops it before it is reassembled.
        vec![7u8; 10_000_000],
    ] {
        obs.session
            .put(k.clone(), payload)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .expect("publish garbage");
    }
    let (v_g, _) = obs.wait_until("a version", T, |_, _| true);
    obs.wait_until("training after garbage", T, |v, _| v >= v_g + 3);
    let run_dir = runs.join(run);
    let deadline = Instant::now() + T;
    loop {
        let r = last_metric(&run_dir, "wire/rejected").unwrap_or(0.0);
        let o = last_metric(&run_dir, "wire/rejected_oversized").unwrap_or(0.0);
        let u = last_metric(&run_dir, "wire/rejected_undecodable").unwrap_or(0.0);
        let t = last_metric(&run_dir, "wire/rejected_truncated").unwrap_or(0.0);
        let m = last_metric(&run_dir, "wire/rejected_bad_magic").unwrap_or(0.0);
        if r >= 5.0 && o >= 1.0 && u >= 2.0 && t >= 1.0 && m >= 1.0 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "rejections not counted: total {r}, oversized {o}, undecodable {u}, truncated {t}, \
             magic {m}\n{}",
            learner.output()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(learner
        .output()
        .contains("refused a 4030000-byte trajectory message"));

    // Crash the learner; resume it from its checkpoint; the running actors follow.
    let v_old = obs.version().expect("a version");
    learner.kill();
    let ckpt = std::fs::read_to_string(run_dir.join("checkpoints/latest")).expect("latest");
    let v_ckpt: u64 = ckpt
        .trim()
        .trim_start_matches("update-")
        .parse()
        .expect("checkpoint name");
    eprintln!("learner killed at v{v_old}; latest checkpoint {ckpt}");
    let mut resume = vec![
        "--resume".to_owned(),
        run_dir.display().to_string(),
        "--quiet".to_owned(),
        "--set".to_owned(),
        format!("net.prefix=\"{prefix}\""),
    ];
    resume.extend_from_slice(&net);
    let mut learner2 = Proc::start("learner-resumed", &dir, &learner_bin, &resume);
    let mut obs2 = Observer::new(&ep, true, &prefix, run);
    let (v_res, _) = obs2.wait_until("the resumed learner trains", T, |_, _| true);
    assert!(v_res > v_ckpt, "resumed at v{v_res}, checkpoint v{v_ckpt}");
    // Past anything the killed learner published, so the actors' versions prove they follow
    // the new learner.
    let (v_res2, _) = obs2.wait_until("the resumed learner advances", T, |v, _| v >= v_old + 5);
    wait_actor_version(&a0, v_res2, T);
    wait_actor_version(&a2, v_res2, T);

    // Restart the router: the learner and the actors reconnect by themselves (they retry
    // their endpoint forever) and training goes on; the chunks the outage cost are counted.
    let missing_before = last_metric(&run_dir, "wire/missing_chunks").unwrap_or(0.0);
    let (v_down, _) = obs2.wait_until("a version", T, |_, _| true);
    drop(obs2);
    zenohd.kill();
    std::thread::sleep(Duration::from_secs(2));
    let _zenohd = router(&dir, port);
    let mut obs3 = Observer::new(&ep, true, &prefix, run);
    let (v_up, _) = obs3.wait_until("training after the router restart", T, |v, rec| {
        let by = chunks_by_actor(rec);
        v >= v_down + 5 && by.iter().filter(|&&(_, n)| n > 0).count() >= 2
    });
    wait_actor_version(&a0, v_up, T);
    wait_actor_version(&a2, v_up, T);
    let missing_after = last_metric(&run_dir, "wire/missing_chunks").unwrap_or(0.0);
    eprintln!(
        "router restarted at v{v_down}; v{v_up} after it; wire/missing_chunks {missing_before} \
         -> {missing_after}"
    );
    // A few seconds without a router cost each of the three actors at most what it sends
    // without new weights (max_policy_lag + 1 = 3 chunks, then one per 2 s): counted, not the
    // actors' whole histories.
    assert!(
        missing_after - missing_before <= 30.0,
        "wire/missing_chunks {missing_before} -> {missing_after} over a router restart"
    );
    learner2.signal("INT");
    assert!(
        learner2.wait_exit(T),
        "learner did not stop cleanly:\n{}",
        learner2.output()
    );
    let out = learner2.output();
    assert!(out.contains("stopped at update"), "{out}");
    // Honest counters across the restart: gaps are counted from the first chunk the new
    // learner sees of each running actor (before, the running actors' whole histories counted
    // as missing: hundreds to thousands of chunks).
    // (Read before the router restart, which may lose a chunk or two more.)
    let missing = missing_before;
    assert!(
        missing <= 10.0,
        "wire/missing_chunks {missing} after a resume"
    );
    // The counters of the killed session's last checkpoint carry over.
    let rejected = last_metric(&run_dir, "wire/rejected").unwrap_or(0.0);
    assert!(
        rejected >= 5.0,
        "wire/rejected {rejected}: the garbage refusals were forgotten"
    );
    assert_no_duplicate_rows(&run_dir);
}

/// A learner still initialising (here: its client session waiting for a router that is not
/// there) exits at SIGTERM, and leaves no config.toml behind.
#[test]
fn a_learner_still_initialising_exits_at_sigterm() {
    let dir = scratch("init-term");
    let prefix = unique_prefix("init-term");
    let run = "init-term";
    let config = write_config(&dir, run, 1);
    let runs = dir.join("runs");
    let net = vec![
        "--mode".to_owned(),
        "client".to_owned(),
        "--connect".to_owned(),
        format!("tcp/127.0.0.1:{}", free_port()),
    ];
    let mut learner = Proc::start(
        "learner",
        &dir,
        &bin("roverfly-learner"),
        &learner_args(&config, &runs, &prefix, &net),
    );
    learner.wait_for("env steps, batch", 0, T);
    std::thread::sleep(Duration::from_secs(1));
    let asked = Instant::now();
    learner.signal("TERM");
    let clean = learner.wait_exit(Duration::from_secs(20));
    let out = learner.output();
    assert!(
        asked.elapsed() < Duration::from_secs(15),
        "no exit at SIGTERM:\n{out}"
    );
    assert!(!clean, "an interrupted start is not a success:\n{out}");
    assert!(out.contains("interrupted while initialising"), "{out}");
    assert!(
        !runs.join(run).join("config.toml").exists(),
        "a start that never trained wrote config.toml"
    );
}

/// Every (env step, tag) of metrics.csv once: a resumed run's redone updates replace the
/// rows the crashed session wrote after its checkpoint instead of appearing twice.
fn assert_no_duplicate_rows(run_dir: &Path) {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).expect("metrics.csv");
    let mut seen = std::collections::BTreeSet::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        assert!(
            seen.insert((f[0].to_owned(), f[2].to_owned())),
            "metrics.csv has step {} of `{}` twice",
            f[0],
            f[2]
        );
    }
}

/// Peer mode, no router: the learner listens, two actors connect; both contribute.
#[test]
fn peer_mode_learner_and_two_actors() {
    let dir = scratch("peer");
    let port = free_port();
    let prefix = unique_prefix("peer");
    let run = "peer";
    let ep = format!("tcp/127.0.0.1:{port}");
    let config = write_config(&dir, run, 2);
    let runs = dir.join("runs");
    let learner_net = vec!["--listen".to_owned(), ep.clone()];
    let actor_net = vec!["--connect".to_owned(), ep.clone()];
    let learner = Proc::start(
        "learner",
        &dir,
        &bin("roverfly-learner"),
        &learner_args(&config, &runs, &prefix, &learner_net),
    );
    let actor_bin = bin("roverfly-actor");
    let a0 = Proc::start(
        "actor0",
        &dir,
        &actor_bin,
        &actor_args(run, 0, &prefix, &actor_net),
    );
    let a1 = Proc::start(
        "actor1",
        &dir,
        &actor_bin,
        &actor_args(run, 1, &prefix, &actor_net),
    );
    let mut obs = Observer::new(&ep, false, &prefix, run);
    let (v, _) = obs.wait_until("both peers contribute", T, |v, rec| {
        let by = chunks_by_actor(rec);
        v >= 5 && by.len() == 2 && by.iter().all(|&(_, n)| n > 0)
    });
    wait_actor_version(&a0, v, T);
    wait_actor_version(&a1, v, T);
    // Without [net.tls] every process says that its links are neither authenticated nor
    // encrypted.
    for p in [&learner, &a0, &a1] {
        let out = p.output();
        assert!(
            out.contains("plain TCP") && out.contains("neither authenticated nor encrypted"),
            "{} does not say that it runs unauthenticated:\n{out}",
            p.name
        );
    }
}

/// An actor still waiting for its learner stops at SIGTERM within one run-info query, not
/// after its `--wait` (systemd's stop would otherwise end in SIGKILL).
#[test]
fn an_actor_waiting_for_its_learner_stops_at_sigterm() {
    let dir = scratch("waiting");
    let prefix = unique_prefix("waiting");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut args = actor_args("nobody", 0, &prefix, &["--listen".to_owned(), ep]);
    let wait = args.iter().position(|a| a == "--wait").expect("--wait") + 1;
    args[wait] = "600".to_owned();
    let mut actor = Proc::start("actor", &dir, &bin("roverfly-actor"), &args);
    actor.wait_for("looking for the learner", 0, T);
    std::thread::sleep(Duration::from_secs(1));
    let asked = Instant::now();
    actor.signal("TERM");
    assert!(
        actor.wait_exit(Duration::from_secs(15)),
        "the actor did not stop cleanly:\n{}",
        actor.output()
    );
    assert!(asked.elapsed() < Duration::from_secs(15));
    assert!(
        actor.output().contains("stopped before a learner answered"),
        "{}",
        actor.output()
    );
}

/// Multi-megabyte weights and a subscriber that stops reading: an actor frozen (SIGSTOP) past
/// Zenoh's `wait_before_close` neither stalls the learner for good nor ends up behind; once it
/// runs again it holds the newest weights.
#[test]
fn frozen_actor_with_large_weights_catches_up() {
    let dir = scratch("frozen");
    let port = free_port();
    let prefix = unique_prefix("frozen");
    let run = "frozen";
    let ep = format!("tcp/127.0.0.1:{port}");
    let config = write_config_with(&dir, run, 1, "[640, 640]");
    let runs = dir.join("runs");
    let _learner = Proc::start(
        "learner",
        &dir,
        &bin("roverfly-learner"),
        &learner_args(
            &config,
            &runs,
            &prefix,
            &["--listen".to_owned(), ep.clone()],
        ),
    );
    let actor_bin = bin("roverfly-actor");
    let net = vec!["--connect".to_owned(), ep.clone()];
    let a0 = Proc::start(
        "actor0",
        &dir,
        &actor_bin,
        &actor_args(run, 0, &prefix, &net),
    );
    let a1 = Proc::start(
        "actor1",
        &dir,
        &actor_bin,
        &actor_args(run, 1, &prefix, &net),
    );
    let mut obs = Observer::new(&ep, false, &prefix, run);
    let (v, _) = obs.wait_until("training with 4 MB weights", T, |v, _| v >= 3);
    wait_actor_version(&a1, v, T);
    // The learner's pace with both actors running, over as long as the freeze will last: the
    // freeze is judged against it, so that a loaded machine (slower in both windows) does not
    // read as a stall.
    let (v_before, _) = obs.wait_until("a version", T, |_, _| true);
    std::thread::sleep(Duration::from_secs(7));
    let (v_stop, _) = obs.wait_until("a version", T, |_, _| true);
    wait_actor_version(&a1, v_stop, T);
    a1.signal("STOP");
    let (v_stop, _) = obs.wait_until("a version", T, |_, _| true);
    std::thread::sleep(Duration::from_secs(7));
    let (v_during, _) = obs.wait_until("the learner goes on", T, |_, _| true);
    a1.signal("CONT");
    let (paced, frozen) = (
        v_stop.saturating_sub(v_before),
        v_during.saturating_sub(v_stop),
    );
    eprintln!(
        "7 s with both actors: {paced} versions; 7 s with actor 1 frozen: v{v_stop} → v{v_during}"
    );
    // Stalled behind the frozen actor, the learner would publish next to nothing; with one of
    // its two actors it keeps its pace or better (measured on the 2-core VM beside a CI run:
    // 12 versions in the 7 s before, 27 during), so a quarter of it is the bar.
    assert!(
        frozen >= 4 && 4 * frozen >= paced,
        "the learner stalled behind the frozen actor: v{v_stop} → v{v_during} in 7 s, against \
         {paced} versions in 7 s before the freeze"
    );
    // Both actors end up with the newest weights.
    let (v_now, _) = obs.wait_until("a version", T, |_, _| true);
    wait_actor_version(&a1, v_now, T);
    wait_actor_version(&a0, v_now, T);
}
