//! `roverfly-eval` with real processes: the whole protocol on a checkpoint the learner just
//! wrote, bad sources, following a live `--local --publish` run over Zenoh, the Python
//! example reading live snapshots and agreeing with Rust's action, and ONNX export checked in
//! onnxruntime.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use roverfly_tests::{bin, free_port, root, scratch, unique_prefix, Observer, Proc};

/// Trains `configs/smoke.toml` into `runs/smoke` (a few seconds) and returns the run folder.
fn smoke_run(dir: &Path) -> PathBuf {
    smoke_run_with(dir, "smoke", &[])
}

/// Trains `configs/smoke.toml` with `--set` overrides `sets` into `runs/<name>`.
fn smoke_run_with(dir: &Path, name: &str, sets: &[&str]) -> PathBuf {
    let runs = dir.join("runs");
    let mut cmd = Command::new(bin("roverfly-learner"));
    cmd.current_dir(root())
        .args([
            "--local",
            "--config",
            "configs/smoke.toml",
            "--quiet",
            "--set",
            &format!("run_name={name}"),
            "--runs-dir",
        ])
        .arg(&runs);
    for s in sets {
        cmd.args(["--set", s]);
    }
    let out = cmd.output().expect("run the learner");
    assert!(
        out.status.success(),
        "smoke training failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    runs.join(name)
}

fn eval(args: &[&str]) -> std::process::Output {
    Command::new(bin("roverfly-eval"))
        .current_dir(root())
        .args(args)
        .output()
        .expect("run roverfly-eval")
}

fn ok(out: &std::process::Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "roverfly-eval failed:\n{text}");
    text
}

/// `roverfly-eval COMMAND SOURCES EXTRA --out OUT` at the small protocol size; its output.
fn eval_small(command: &str, sources: &[&Path], extra: &[&str], out: &Path) -> String {
    let mut args: Vec<String> = vec![command.to_owned()];
    args.extend(sources.iter().map(|p| p.display().to_string()));
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args.extend(["--out".to_owned(), out.display().to_string()]);
    args.extend(SMALL.iter().map(|s| (*s).to_owned()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&eval(&refs))
}

/// The `results.json` an evaluation wrote into `out`.
fn results(out: &Path) -> serde_json::Value {
    let bytes = std::fs::read(out.join("results.json")).expect("results.json");
    serde_json::from_slice(&bytes).expect("valid JSON")
}

fn failed(out: &std::process::Output) -> String {
    let text = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success(),
        "roverfly-eval should have failed:\n{text}"
    );
    text
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.len() > 1000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

const SMALL: [&str; 13] = [
    "--episodes",
    "2",
    "--grid-episodes",
    "1",
    "--grid-mass",
    "0,0.2",
    "--grid-length",
    "0,1",
    "--tracking-seconds",
    "4",
    "--hover-seconds",
    "3",
    "--quiet",
];

#[test]
fn evaluates_a_trained_checkpoint_with_the_whole_protocol() {
    let dir = scratch("eval-run");
    let run = smoke_run(&dir);
    let out1 = dir.join("out1");
    let text = eval_small("run", &[&run], &["--threads", "2"], &out1);
    assert!(
        text.contains("tracking/no_payload") && text.contains("hover/payload"),
        "{text}"
    );

    // Every figure in JSON, with the seed and the stream blocks.
    let json: serde_json::Value = results(&out1);
    assert_eq!(json["format"], "roverfly-eval/1");
    assert_eq!(json["policy"]["kind"], "checkpoint");
    let ev = &json["evaluation"];
    assert_eq!(ev["protocol"]["seed"], 9_000_001);
    let tracking = ev["tracking"].as_array().expect("tracking");
    assert_eq!(tracking.len(), 4, "clean and impulses at both conditions");
    assert_eq!(ev["hover"].as_array().map(Vec::len), Some(2));
    assert_eq!(ev["grid_tracking"].as_array().map(Vec::len), Some(4));
    assert_eq!(ev["grid_hover"].as_array().map(Vec::len), Some(4));
    let episodes = ev["episodes"].as_array().expect("episodes");
    // 2 conditions x (tracking, impulses, hover) x 2 + 4 cells x 2 x 1.
    assert_eq!(episodes.len(), 20);
    // Each suite has its own streams, except that impulses fly the clean tracking references.
    let streams_of = |prefix: &str| -> Vec<u64> {
        episodes
            .iter()
            .filter(|e| e["suite"].as_str().is_some_and(|s| s.starts_with(prefix)))
            .map(|e| e["stream"].as_u64().expect("stream"))
            .collect()
    };
    assert_eq!(streams_of("tracking/"), streams_of("impulses/"));
    let mut streams: Vec<u64> = episodes
        .iter()
        .filter(|e| {
            e["suite"]
                .as_str()
                .is_some_and(|s| !s.starts_with("impulses/"))
        })
        .map(|e| e["stream"].as_u64().expect("stream"))
        .collect();
    streams.sort_unstable();
    streams.dedup();
    assert_eq!(streams.len(), 16, "every other episode has its own stream");
    for s in tracking {
        let rmse = s["rmse"].as_f64().expect("rmse");
        assert!(rmse.is_finite() && rmse > 0.0, "{s}");
        let axes: Vec<f64> = s["rmse_axes"]
            .as_array()
            .expect("axes")
            .iter()
            .filter_map(|v| v.as_f64())
            .collect();
        assert_eq!(axes.len(), 3);
    }
    // Hover figures exist; T_n is 2π sqrt(l/g).
    let hover_payload = &ev["hover"][1];
    assert_eq!(hover_payload["length"], 1.0);
    let tn = hover_payload["natural_period"].as_f64().expect("T_n");
    assert!(
        (tn - 2.0 * std::f64::consts::PI * (1.0f64 / 9.81).sqrt()).abs() < 0.01,
        "{tn}"
    );
    let failures: u64 = ev["failures"]
        .as_object()
        .expect("failures")
        .values()
        .filter_map(|v| v.as_u64())
        .sum();
    let ended_early = episodes.iter().filter(|e| e["end"] != "truncated").count() as u64;
    assert_eq!(failures, ended_early);

    // CSV, plots and the report.
    let csv = std::fs::read_to_string(out1.join("episodes.csv")).expect("episodes.csv");
    assert_eq!(csv.lines().count(), 21);
    assert!(std::fs::read_to_string(out1.join("summary.csv")).is_ok_and(|s| s.lines().count() == 7));
    assert!(std::fs::read_to_string(out1.join("grid.csv")).is_ok_and(|s| s.lines().count() == 9));
    for png in [
        "tracking_no_payload.png",
        "tracking_payload.png",
        "impulses_payload.png",
        "hover_no_payload.png",
        "hover_payload.png",
        "heatmap_rmse.png",
        "heatmap_settling.png",
    ] {
        assert!(is_png(&out1.join(png)), "{png}");
    }
    let md = std::fs::read_to_string(out1.join("report.md")).expect("report.md");
    for needle in [
        "seed 9000001",
        "paper total",
        "1.60",
        "3.40",
        "T_s/T_n",
        "heatmap_rmse.png",
        "Failures by cause",
    ] {
        assert!(md.contains(needle), "report.md lacks {needle:?}:\n{md}");
    }

    // The same seed gives the same episodes, whatever the thread count.
    let out2 = dir.join("out2");
    eval_small("run", &[&run], &["--threads", "1"], &out2);
    assert_eq!(
        std::fs::read_to_string(out2.join("episodes.csv")).expect("episodes.csv"),
        csv,
        "episodes differ between 2 threads and 1"
    );
    // A suite's episodes do not depend on which other suites run.
    let out4 = dir.join("out4");
    eval_small("run", &[&run], &["--suites", "tracking"], &out4);
    let alone = std::fs::read_to_string(out4.join("episodes.csv")).expect("episodes.csv");
    let tracking_rows = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| l.starts_with("tracking/"))
            .map(str::to_owned)
            .collect()
    };
    assert_eq!(tracking_rows(&alone).len(), 4);
    assert_eq!(tracking_rows(&alone), tracking_rows(&csv));
    // Another seed gives other episodes.
    let out3 = dir.join("out3");
    eval_small(
        "run",
        &[&run],
        &["--seed", "12345", "--suites", "tracking"],
        &out3,
    );
    let other = std::fs::read_to_string(out3.join("episodes.csv")).expect("episodes.csv");
    assert_eq!(other.lines().count(), 5);
    assert_ne!(other.lines().nth(1), csv.lines().nth(1));

    // `--best` and an ablation table over two sources (the same H here).
    let abl = dir.join("abl");
    eval_small("ablation", &[&run, &run], &["--best"], &abl);
    let table = std::fs::read_to_string(abl.join("ablation.csv")).expect("ablation.csv");
    assert_eq!(table.lines().count(), 5, "{table}");
    assert!(
        table.lines().skip(1).all(|l| l.contains(",5,")),
        "H = 5 rows:\n{table}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn refuses_bad_sources_and_training_seeds_by_name() {
    let dir = scratch("eval-bad");
    let run = smoke_run(&dir);
    let r = run.to_str().expect("utf-8");
    // The smoke run trained with seed 3.
    let e = failed(&eval(&["run", r, "--seed", "3", "--quiet"]));
    assert!(e.contains("evaluation seed 3"), "{e}");
    let e = failed(&eval(&["run", r, "--suites", "tracking,dance", "--quiet"]));
    assert!(e.contains("unknown suite `dance`"), "{e}");
    let e = failed(&eval(&["run", r, "--set", "ppo.lr=1", "--quiet"]));
    assert!(e.contains("env.*"), "{e}");
    // Training emphases never act in an evaluation: an extra draw would shift every episode.
    for set in [
        "env.randomization.no_payload_fraction=0.2",
        "env.randomization.payload_corner_fraction=0.25",
        "env.training.max_payload_position_error=0.35",
    ] {
        let e = failed(&eval(&["run", r, "--set", set, "--quiet"]));
        assert!(e.contains("training-only settings"), "{set}: {e}");
    }
    let e = failed(&eval(&["run", "/nonexistent/run", "--quiet"]));
    assert!(e.contains("/nonexistent/run"), "{e}");
    // A corrupt snapshot is refused with its file named.
    let ck = std::fs::read_dir(run.join("checkpoints"))
        .expect("checkpoints")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("update-"))
        })
        .expect("an update-* checkpoint");
    let ck_version: u64 = ck
        .file_name()
        .and_then(|n| {
            n.to_string_lossy()
                .trim_start_matches("update-")
                .parse()
                .ok()
        })
        .expect("a version in the name");
    let bad = dir.join("bad");
    std::fs::create_dir_all(&bad).expect("dir");
    std::fs::copy(run.join("config.toml"), bad.join("config.toml")).expect("copy");
    let mut bytes = std::fs::read(ck.join("policy.safetensors")).expect("policy");
    bytes.truncate(bytes.len() / 3);
    std::fs::write(bad.join("policy.safetensors"), bytes).expect("write");
    let e = failed(&eval(&["run", bad.to_str().expect("utf-8"), "--quiet"]));
    assert!(
        e.contains("policy.safetensors") && e.contains("not a policy snapshot"),
        "{e}"
    );
    // A snapshot file alone is evaluated with the run's configuration above it.
    std::fs::create_dir_all(run.join("loose")).expect("dir");
    let snap = run.join("loose").join("policy.safetensors");
    std::fs::copy(ck.join("policy.safetensors"), &snap).expect("copy");
    let out = dir.join("snap");
    eval_small("run", &[&snap], &["--suites", "tracking"], &out);
    let json: serde_json::Value = results(&out);
    assert_eq!(json["policy"]["kind"], "snapshot");
    assert_eq!(json["policy"]["version"].as_u64(), Some(ck_version));
    // A run folder whose latest checkpoint keeps only its policy (how runs are committed) is
    // evaluated from that policy; without the policy it is refused as before.
    let kept = dir.join("kept");
    let ck_name = ck.file_name().expect("a name");
    std::fs::create_dir_all(kept.join("checkpoints").join(ck_name)).expect("dir");
    std::fs::copy(run.join("config.toml"), kept.join("config.toml")).expect("copy");
    std::fs::write(
        kept.join("checkpoints/latest"),
        ck_name.to_string_lossy().as_bytes(),
    )
    .expect("latest");
    let e = failed(&eval(&["run", kept.to_str().expect("utf-8"), "--quiet"]));
    assert!(e.contains("latest checkpoint"), "{e}");
    std::fs::copy(
        ck.join("policy.safetensors"),
        kept.join("checkpoints")
            .join(ck_name)
            .join("policy.safetensors"),
    )
    .expect("copy");
    let out = dir.join("kept-eval");
    eval_small("run", &[&kept], &["--suites", "tracking"], &out);
    let json: serde_json::Value = results(&out);
    assert_eq!(json["policy"]["version"].as_u64(), Some(ck_version));
    // The checkpoint folder itself is a checkpoint, with its env steps.
    let out = dir.join("ck");
    eval_small("run", &[&ck], &["--suites", "tracking"], &out);
    let json: serde_json::Value = results(&out);
    assert_eq!(json["policy"]["kind"], "checkpoint");
    assert_eq!(
        json["policy"]["env_steps"].as_u64(),
        Some(ck_version * 1024),
        "smoke batches are 1024 steps"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `recover` keeps a journal in its output folder: run again, it searches nothing and writes
/// the same report; `--fresh` searches afresh; a damaged journal is refused by name.
#[test]
fn recover_goes_on_from_its_journal_and_refuses_a_damaged_one() {
    let dir = scratch("eval-recover");
    let out = dir.join("recover");
    let o = out.to_str().expect("utf-8");
    let args = [
        "recover",
        "eval/tests/fixtures/payload_tvec_filter_11.onnx",
        "--suites",
        "tracking",
        "--episodes",
        "6",
        "--tracking-seconds",
        "1.5",
        "--population",
        "12",
        "--iterations",
        "4",
        "--margin-seconds",
        "0.5",
        "--threads",
        "2",
        "--quiet",
        "--out",
        o,
    ];
    let first = ok(&eval(&args));
    assert!(
        first.contains("failures:") && !first.contains("journal:"),
        "{first}"
    );
    let report = std::fs::read(out.join("recoveries.csv")).expect("report");
    let journal = out.join("recoveries.journal.jsonl");
    let lines = std::fs::read_to_string(&journal)
        .expect("journal")
        .lines()
        .count();
    assert!(lines >= 2, "a header and the searched failures");
    let again = ok(&eval(&args));
    let n = lines - 1;
    assert!(
        again.contains(&format!("journal: {n} of {n} failures taken from")),
        "{again}"
    );
    assert_eq!(
        std::fs::read(out.join("recoveries.csv")).expect("report"),
        report
    );
    let mut fresh = args.to_vec();
    fresh.push("--fresh");
    let afresh = ok(&eval(&fresh));
    assert!(!afresh.contains("journal:"), "{afresh}");
    assert_eq!(
        std::fs::read(out.join("recoveries.csv")).expect("report"),
        report
    );
    std::fs::write(&journal, b"\x00garbage\n").expect("write");
    let e = failed(&eval(&args));
    assert!(
        e.contains("recoveries.journal.jsonl line 1") && e.contains("not a recover journal"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A `--local --publish` learner on a free port, with a key prefix of its own.
fn publishing_learner(dir: &Path, name: &str) -> (Proc, String, String) {
    let port = free_port();
    let prefix = unique_prefix(name);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let learner = Proc::start(
        "learner",
        dir,
        &bin("roverfly-learner"),
        &[
            "--local".into(),
            "--publish".into(),
            "--listen".into(),
            endpoint.clone(),
            "--config".into(),
            "configs/smoke.toml".into(),
            "--set".into(),
            "total_env_steps=100_000_000".into(),
            "--set".into(),
            format!("net.prefix=\"{prefix}\""),
            "--runs-dir".into(),
            dir.join("runs").display().to_string(),
            "--quiet".into(),
        ],
    );
    (learner, endpoint, prefix)
}

#[test]
fn follow_evaluates_versions_of_a_live_local_run() {
    let dir = scratch("eval-follow");
    let (mut learner, endpoint, prefix) = publishing_learner(&dir, "follow");
    learner.wait_for("publishing weights on zenoh", 0, Duration::from_secs(60));
    // Start late: the learner is past version 5 before the evaluator connects.
    let mut obs = Observer::new(&endpoint, false, &prefix, "smoke");
    let (late, _) = obs.wait_until("learner version 5", Duration::from_secs(60), |v, _| v >= 5);
    drop(obs);
    let out = dir.join("follow");
    let started = Instant::now();
    let res = Command::new(bin("roverfly-eval"))
        .current_dir(root())
        .args([
            "follow",
            "--run",
            "smoke",
            "--connect",
            &endpoint,
            "--every",
            "2",
            "--max-evals",
            "3",
        ])
        .args([
            "--episodes",
            "2",
            "--tracking-seconds",
            "3",
            "--wait",
            "60",
            "--quiet",
        ])
        .arg("--set")
        .arg(format!("net.prefix=\"{prefix}\""))
        .arg("--out")
        .arg(&out)
        .output()
        .expect("run roverfly-eval follow");
    let text = ok(&res);
    assert!(
        started.elapsed() < Duration::from_secs(120),
        "took {:?}",
        started.elapsed()
    );
    let curve = std::fs::read_to_string(out.join("curve.csv")).expect("curve.csv");
    let versions: Vec<u64> = curve
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect();
    assert_eq!(versions.len(), 3, "{curve}\n{text}");
    assert!(
        versions.windows(2).all(|w| w[1] >= w[0] + 2),
        "every 2nd version at least: {versions:?}"
    );
    assert!(
        versions[0] >= late,
        "a late start evaluates the latest at once: {versions:?} vs v{late}"
    );
    assert!(is_png(&out.join("eval_curve.png")));
    let latest: serde_json::Value = results(&out.join("latest"));
    assert_eq!(latest["policy"]["kind"], "live");
    assert_eq!(
        latest["policy"]["version"].as_u64(),
        versions.last().copied()
    );
    // The learner kept training meanwhile and stops cleanly.
    learner.signal("INT");
    assert!(
        learner.wait_exit(Duration::from_secs(60)),
        "the learner did not stop:\n{}",
        learner.output()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `target/pylib` (where `.ci/test` installs the Python packages) on the path.
fn python() -> Command {
    let mut c = Command::new("python3");
    c.current_dir(root())
        .env("PYTHONPATH", root().join("target/pylib"));
    c
}

/// Fails the test unless `modules` import from `target/pylib`.
fn require_python(modules: &str, who: &str) {
    let probe = python()
        .args(["-c", &format!("import {modules}")])
        .output()
        .expect("python3");
    assert!(
        probe.status.success(),
        "{who} needs {modules} in target/pylib (bash .ci/test installs them): {}",
        String::from_utf8_lossy(&probe.stderr)
    );
}

#[test]
fn python_follows_live_snapshots_and_agrees_with_rust() {
    require_python("zenoh, safetensors, numpy", "the Python example");
    let dir = scratch("eval-python");
    let (mut learner, endpoint, prefix) = publishing_learner(&dir, "python");
    learner.wait_for("publishing weights on zenoh", 0, Duration::from_secs(60));
    // A real observation of the run's environment.
    let text = std::fs::read_to_string(root().join("configs/smoke.toml")).expect("smoke.toml");
    let table: toml::Table = text.parse().expect("toml");
    let env_toml = toml::to_string(table.get("env").expect("[env]")).expect("toml");
    let cfg = roverfly_common::env::EnvConfig::from_toml_str(&env_toml).expect("env config");
    let mut env = roverfly_common::env::Env::new(std::sync::Arc::new(cfg), 77, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let hover = env.hover_action();
    for _ in 0..20 {
        env.step(&hover, &mut obs).expect("step");
    }
    let obs_file = dir.join("obs.json");
    std::fs::write(&obs_file, serde_json::to_string(&obs).expect("json")).expect("write obs");
    let snap_file = dir.join("snapshot.safetensors");
    let out = python()
        .arg("deploy/python/follow_policy.py")
        .args([
            "--mode",
            "peer",
            "--connect",
            &endpoint,
            "--run",
            "smoke",
            "--prefix",
            &prefix,
            "--count",
            "2",
        ])
        .arg("--obs")
        .arg(&obs_file)
        .arg("--save")
        .arg(&snap_file)
        .output()
        .expect("run the Python example");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "the Python example failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last: serde_json::Value =
        serde_json::from_str(stdout.lines().last().expect("a line")).expect("json line");
    let lines = stdout.lines().count();
    assert_eq!(lines, 2, "two snapshots:\n{stdout}");
    let py: Vec<f64> = last["action"]
        .as_array()
        .expect("action")
        .iter()
        .filter_map(|v| v.as_f64())
        .collect();
    // Rust on the same bytes and observation.
    let bytes = std::fs::read(&snap_file).expect("saved snapshot");
    let mut snap = roverfly_common::policy::PolicySnapshot::from_bytes(&bytes).expect("a snapshot");
    assert_eq!(Some(snap.version), last["version"].as_u64());
    // The Python example is the f32 forward pass of the snapshot's weights (whatever the
    // arithmetic the run trains and acts in): compare it with Rust's f32 pass.
    snap.precision = roverfly_common::policy::Precision::F32;
    let mut policy = roverfly_common::policy::ActingPolicy::from_snapshot(&snap).expect("policy");
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let rust = policy.act(&obs, 1, true, &mut rng).expect("act").actions;
    assert_eq!(rust.len(), py.len());
    for (r, p) in rust.iter().zip(&py) {
        assert!(
            (f64::from(*r) - p).abs() <= 1e-5,
            "Rust {rust:?} vs Python {py:?}"
        );
    }
    learner.signal("INT");
    assert!(learner.wait_exit(Duration::from_secs(60)));
    std::fs::remove_dir_all(&dir).ok();
}

/// `roverfly-eval export` of freshly trained policies (the paper network in the paper profile,
/// the reference's flat MLP in the reference profile): the written file runs in onnxruntime
/// (PyPI) with outputs equal to Rust's to 1e-5, and the evaluator flies it in the environment
/// its metadata names, with the same episodes as the checkpoint it came from.
#[test]
fn exported_onnx_policies_run_in_onnxruntime_and_fly_like_their_checkpoints() {
    require_python("onnxruntime, numpy", "the export check");
    let dir = scratch("eval-export");
    // f32 training: the checkpoint then flies on the same arithmetic as the exported graph, so
    // "the same episodes" holds to f32 rounding (a bf16 policy's export is checked against its
    // f32 weights in eval/tests/export.rs).
    let paper = smoke_run_with(&dir, "smoke", &["ppo.precision=\"f32\""]);
    let reference = smoke_run_with(
        &dir,
        "smoke-ref",
        &[
            "ppo.precision=\"f32\"",
            "env.profile=\"reference\"",
            "policy.history_encoder=[]",
            "policy.preview_encoder=[]",
            "policy.actor_hidden=[64,32]",
            "policy.critic_hidden=[64,32]",
        ],
    );
    for (run, obs_dim) in [(&paper, None), (&reference, Some(306))] {
        let onnx = dir.join(format!(
            "{}.onnx",
            run.file_name().and_then(|n| n.to_str()).expect("name")
        ));
        let data = onnx.with_extension("json");
        let text = ok(&eval(&[
            "export",
            &run.display().to_string(),
            "--out",
            &onnx.display().to_string(),
            "--check-data",
            &data.display().to_string(),
        ]));
        assert!(text.contains("our ONNX reader agrees"), "{text}");
        if let Some(d) = obs_dim {
            assert!(text.contains(&format!("{d} observation entries")), "{text}");
        }
        let out = python()
            .arg("tests/python/onnxruntime_check.py")
            .arg(&onnx)
            .arg(&data)
            .arg("1e-5")
            .output()
            .expect("run the onnxruntime check");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "onnxruntime disagrees with Rust for {}:\n{stdout}{}",
            run.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            stdout.contains("max_rel_diff=") && stdout.contains("outputs=action,value"),
            "{stdout}"
        );
        // The exported file flies in its own environment, as its checkpoint does: the same
        // episodes up to the float rounding of the two forward passes.
        let (from_ck, from_onnx) = (dir.join("eval-ck"), dir.join("eval-onnx"));
        let args = ["--suites", "tracking,hover"];
        eval_small("run", &[run.as_path()], &args, &from_ck);
        eval_small("run", &[onnx.as_path()], &args, &from_onnx);
        let (a, b) = (results(&from_ck), results(&from_onnx));
        assert_eq!(b["policy"]["kind"], "onnx");
        assert_eq!(a["policy"]["obs_dim"], b["policy"]["obs_dim"]);
        let (ea, eb) = (
            a["evaluation"]["episodes"].as_array().expect("episodes"),
            b["evaluation"]["episodes"].as_array().expect("episodes"),
        );
        assert_eq!(ea.len(), eb.len());
        for (x, y) in ea.iter().zip(eb) {
            assert_eq!(x["stream"], y["stream"]);
            assert_eq!(x["steps"], y["steps"], "{x} / {y}");
            let (rx, ry) = (
                x["rmse"].as_f64().expect("rmse"),
                y["rmse"].as_f64().expect("rmse"),
            );
            assert!((rx - ry).abs() <= 1e-3 * rx.max(1e-3), "{rx} / {ry}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
