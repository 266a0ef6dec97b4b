//! The learner binary end to end: the smoke run learns, writes its metrics, plot and
//! checkpoints, resumes with continuous counters, and refuses bad input with clear messages.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_roverfly-learner")
}

fn smoke() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml")
}

fn run(args: &[&str]) -> Output {
    Command::new(bin())
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("the learner binary runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn series(csv: &str, tag: &str) -> Vec<(u64, f64)> {
    csv.lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            if f.get(2) != Some(&tag) {
                return None;
            }
            Some((f[0].parse::<u64>().ok()?, f.get(3)?.parse::<f64>().ok()?))
        })
        .collect()
}

/// The policy of a run folder's latest checkpoint.
fn latest_snapshot(run: &Path) -> roverfly_common::policy::PolicySnapshot {
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).expect("latest");
    let path = run
        .join("checkpoints")
        .join(latest.trim())
        .join("policy.safetensors");
    roverfly_common::policy::PolicySnapshot::from_bytes(&std::fs::read(path).expect("policy"))
        .expect("checkpoint parses")
}

/// Every TFRecord in an event file has a valid length and masked CRC-32C.
fn check_event_file(path: &Path) -> usize {
    fn crc32c(data: &[u8]) -> u32 {
        let mut c = !0u32;
        for &b in data {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let masked = |d: &[u8]| crc32c(d).rotate_right(15).wrapping_add(0xa282_ead8);
    let b = std::fs::read(path).expect("event file");
    let mut i = 0;
    let mut n = 0;
    while i < b.len() {
        let len_bytes = &b[i..i + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(b[i + 8..i + 12].try_into().expect("4 bytes"));
        assert_eq!(crc, masked(len_bytes), "length CRC of record {n}");
        let data = &b[i + 12..i + 12 + len];
        let dcrc = u32::from_le_bytes(b[i + 12 + len..i + 16 + len].try_into().expect("4"));
        assert_eq!(dcrc, masked(data), "data CRC of record {n}");
        i += 16 + len;
        n += 1;
    }
    n
}

#[test]
fn smoke_run_learns_resumes_and_refuses_bad_input() {
    let tmp = std::env::temp_dir().join(format!("roverfly-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let runs = tmp.to_str().expect("utf-8 path");
    let cfg = smoke();
    let cfg = cfg.to_str().expect("utf-8 path");

    let o = run(&["--local", "--config", cfg, "--runs-dir", runs, "--quiet"]);
    assert!(o.status.success(), "{}", text(&o));
    let dir = tmp.join("smoke");
    // A batch no machine holds is refused by name at start, before anything is allocated
    // (it used to abort with a backtrace), and no config.toml is written for it.
    let o = run(&[
        "--local",
        "--config",
        cfg,
        "--runs-dir",
        runs,
        "--set",
        "run_name=\"huge\"",
        "--set",
        "rollout.num_envs=65536",
        "--set",
        "rollout.steps_per_env=4096",
        "--quiet",
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("rollout.actors × num_envs × steps_per_env"),
        "{t}"
    );
    assert!(t.contains("memory"), "{t}");
    assert!(!t.contains("panicked"), "{t}");
    assert!(!tmp.join("huge").join("config.toml").exists());
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    let ret = series(&csv, "charts/episodic_return");
    assert!(ret.len() >= 30, "{} return points", ret.len());
    // The mean of the first 3 points against the last 10: the smoke run's returns scatter by
    // ±0.8 from update to update. It learns by 1.29× in f32 (an AVX2-only CPU, 5.98 → 7.70);
    // a run that does not learn stays within about 10 % of where it started.
    let first = ret[..3].iter().map(|p| p.1).sum::<f64>() / 3.0;
    let last = ret[ret.len() - 10..].iter().map(|p| p.1).sum::<f64>() / 10.0;
    eprintln!("smoke: episodic return {first:.2} at the start, {last:.2} at the end");
    assert!(
        last > 1.2 * first,
        "return {first:.2} → {last:.2}: it did not learn"
    );
    for tag in [
        "charts/SPS",
        "losses/approx_kl",
        "losses/value_loss",
        "charts/payload_rmse",
        "reward/payload_position",
        "eval/payload_rmse",
    ] {
        assert!(!series(&csv, tag).is_empty(), "metric {tag} missing");
    }
    let png = std::fs::read(dir.join("learning_curve.png")).expect("plot");
    assert_eq!(&png[1..4], b"PNG");
    let events: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("run dir")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().contains("tfevents"))
        .collect();
    assert_eq!(events.len(), 1);
    assert!(check_event_file(&events[0]) > 100);
    let latest = std::fs::read_to_string(dir.join("checkpoints/latest")).expect("latest");
    assert_eq!(latest.trim(), "update-00000040");
    // The best-evaluated policy so far, with its evaluation.
    let best: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("checkpoints/best/eval.json")).expect("best/eval.json"),
    )
    .expect("eval.json parses");
    let v = best["version"].as_u64().expect("version");
    assert!((1..=40).contains(&v), "{best}");
    let snap = roverfly_common::policy::PolicySnapshot::from_bytes(
        &std::fs::read(dir.join("checkpoints/best/policy.safetensors")).expect("best policy"),
    )
    .expect("best policy parses");
    assert_eq!(snap.version, v);

    // The same run name again is refused rather than overwritten.
    let o = run(&["--local", "--config", cfg, "--runs-dir", runs, "--quiet"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--resume"), "{}", text(&o));

    // A crash mid-write leaves a `.tmp` folder: the resume removes it and says so.
    let stale = dir.join("checkpoints/update-00000050.tmp");
    std::fs::create_dir_all(&stale).expect("stale folder");
    std::fs::write(stale.join("policy.safetensors"), b"half a file").expect("stale file");

    // Resume for 20 more updates: counters and the metrics log continue.
    let d = dir.to_str().expect("utf-8");
    let o = run(&[
        "--local",
        "--resume",
        d,
        "--set",
        "total_env_steps=61440",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        !stale.exists(),
        "the stale .tmp checkpoint folder is still there"
    );
    assert!(
        text(&o).contains("removed 1 unfinished checkpoint write"),
        "{}",
        text(&o)
    );
    let latest = std::fs::read_to_string(dir.join("checkpoints/latest")).expect("latest");
    assert_eq!(latest.trim(), "update-00000060");
    let csv2 = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    let sps = series(&csv2, "charts/SPS");
    assert_eq!(
        sps.len(),
        60,
        "one SPS point per update across both sessions"
    );
    assert!(
        sps.windows(2).all(|w| w[1].0 > w[0].0),
        "steps increase across the resume"
    );
    assert_eq!(sps.last().map(|p| p.0), Some(61_440));
    let state =
        std::fs::read_to_string(dir.join("checkpoints/update-00000060/state.json")).expect("state");
    assert!(state.contains("\"resumes\": 1"), "{state}");

    // A mismatched resume is refused, and leaves the run's config.toml as it was (it used to
    // be overwritten with the refused overrides, after which a plain --resume failed).
    let config_before = std::fs::read(dir.join("config.toml")).expect("config.toml");
    let o = run(&[
        "--local",
        "--resume",
        d,
        "--set",
        "env.observation.history=3",
        "--set",
        "total_env_steps=81920",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("layout"), "{}", text(&o));
    let o = run(&[
        "--local",
        "--resume",
        d,
        "--set",
        "policy.actor_hidden=[32]",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("network configuration"), "{}", text(&o));
    // The exploration settings are refused by name, with the value that resumes.
    for (set, needle) in [
        (
            "policy.exploration_correlation=0.9",
            "policy.exploration_correlation=0",
        ),
        (
            "policy.observe_mean_action=true",
            "policy.observe_mean_action=false",
        ),
    ] {
        let o = run(&["--local", "--resume", d, "--set", set, "--quiet"]);
        assert!(!o.status.success());
        assert!(text(&o).contains(needle), "{set}: {}", text(&o));
    }
    // Refused by the transport (a signing key that is not there), after the checkpoint
    // checks: the run folder is untouched too (config.toml used to be written before the
    // link was opened).
    let metrics_before = std::fs::read(dir.join("metrics.csv")).expect("metrics.csv");
    let missing_key = tmp.join("no-such-learner.key");
    let o = run(&[
        "--local",
        "--publish",
        "--listen",
        "tcp/127.0.0.1:0",
        "--resume",
        d,
        "--set",
        &format!("net.signing_key={:?}", missing_key.display().to_string()),
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("no-such-learner.key"), "{}", text(&o));
    assert_eq!(
        std::fs::read(dir.join("config.toml")).expect("config.toml"),
        config_before,
        "a refused resume left config.toml untouched"
    );
    assert_eq!(
        std::fs::read(dir.join("metrics.csv")).expect("metrics.csv"),
        metrics_before,
        "a refused resume left metrics.csv untouched"
    );

    // A corrupt checkpoint is refused with the file named.
    let policy = dir.join("checkpoints/update-00000060/policy.safetensors");
    let bytes = std::fs::read(&policy).expect("policy");
    std::fs::write(&policy, &bytes[..bytes.len() / 2]).expect("truncate");
    let o = run(&[
        "--local",
        "--resume",
        d,
        "--set",
        "total_env_steps=81920",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("policy.safetensors"), "{}", text(&o));

    // Bad configuration values and unknown keys are named.
    for (set, needle) in [
        ("ppo.lr=-1", "ppo.lr"),
        ("ppo.lrr=1", "lrr"),
        (
            "env.randomization.payload_mass=[0.3, 0.1]",
            "env.randomization.payload_mass",
        ),
        ("rollout.num_envs=0", "rollout.num_envs"),
    ] {
        let o = run(&[
            "--local",
            "--config",
            cfg,
            "--runs-dir",
            runs,
            "--set",
            set,
            "--set",
            "run_name=bad",
            "--quiet",
        ]);
        assert!(!o.status.success(), "{set}");
        assert!(text(&o).contains(needle), "{set}: {}", text(&o));
    }
    // The distributed mode refuses a malformed endpoint before it opens anything.
    let o = run(&["--config", cfg, "--runs-dir", runs, "--connect", "7447"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("net.connect"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn asynchronous_actors_train_with_bounded_policy_lag() {
    let tmp = std::env::temp_dir().join(format!("roverfly-cli-async-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let runs = tmp.to_str().expect("utf-8 path");
    let cfg = smoke();
    let cfg = cfg.to_str().expect("utf-8 path");
    let o = run(&[
        "--local",
        "--config",
        cfg,
        "--runs-dir",
        runs,
        "--set",
        "rollout.synchronous=false",
        "--set",
        "rollout.actors=2",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(tmp.join("smoke/metrics.csv")).expect("metrics.csv");
    let lag = series(&csv, "charts/policy_lag_max");
    assert_eq!(
        lag.len(),
        20,
        "two actors' chunks make one batch of 2048: 20 updates"
    );
    assert!(lag.iter().all(|p| p.1 <= 1.0), "max_policy_lag = 1 holds");
    let mean = series(&csv, "charts/policy_lag_mean");
    assert!(
        mean.iter().any(|p| p.1 > 0.0),
        "actors acted ahead of the learner"
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The deployment's configs are valid training configs.
#[test]
fn deploy_configs_parse() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg =
        roverfly_learner::config::TrainConfig::from_file(&root.join("deploy/learner.toml"), &[])
            .expect("deploy/learner.toml");
    assert_eq!(cfg.run_name, "cluster");
    assert_eq!(cfg.net.mode, roverfly_common::net::Mode::Client);
}

/// The bf16 learner on every kernel this CPU runs, each forced through
/// `ROVERFLY_BF16_KERNEL` (the fallbacks run here as they would on a CPU without AMX): the
/// smoke run trains, names its kernel, records the precision in its checkpoint, and its
/// actors act on the same arithmetic (the first minibatch's ratio is 1 to rounding). A kernel
/// the CPU lacks or an unknown name is refused by name.
#[test]
fn bf16_learner_trains_on_every_kernel_and_refuses_a_bad_one() {
    use roverfly_kernels::Kernel;
    let tmp = std::env::temp_dir().join(format!("roverfly-cli-bf16-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let runs = tmp.to_str().expect("utf-8 path");
    let cfg = smoke();
    let cfg = cfg.to_str().expect("utf-8 path");
    let go = |kernel: &str, name: &str| {
        Command::new(bin())
            .args(["--local", "--config", cfg, "--runs-dir", runs, "--quiet"])
            .args([
                "--set",
                "ppo.precision=bf16",
                "--set",
                &format!("run_name={name}"),
            ])
            .args([
                "--set",
                "total_env_steps=10240",
                "--set",
                "eval.every_updates=0",
            ])
            .env("ROVERFLY_BF16_KERNEL", kernel)
            .output()
            .expect("the learner binary runs")
    };
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let name = format!("bf16-{}", kernel.name());
        let o = go(kernel.name(), &name);
        assert!(o.status.success(), "{}: {}", kernel.name(), text(&o));
        assert!(
            text(&o).contains(&format!("bf16 on {}", kernel.name())),
            "the log names the kernel: {}",
            text(&o)
        );
        let dir = tmp.join(&name);
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
        let dev = series(&csv, "losses/first_ratio_dev_max");
        assert_eq!(dev.len(), 10, "{}: one point per update", kernel.name());
        for (step, d) in &dev {
            assert!(
                *d < 1e-4,
                "{}: |ratio - 1| = {d} at the first minibatch (step {step})",
                kernel.name()
            );
        }
        let skipped: f64 = series(&csv, "losses/skipped_steps")
            .iter()
            .map(|p| p.1)
            .sum();
        assert_eq!(skipped, 0.0, "{}: no skipped steps", kernel.name());
        let snap = latest_snapshot(&dir);
        assert_eq!(snap.precision, roverfly_common::policy::Precision::Bf16);
        let toml = std::fs::read_to_string(dir.join("config.toml")).expect("config.toml");
        assert!(
            toml.contains("precision = \"bf16\""),
            "the run config records it"
        );
    }
    // `auto` resumes a run in its checkpoint's arithmetic: an f32 run stays f32.
    let o = run(&[
        "--local",
        "--config",
        cfg,
        "--runs-dir",
        runs,
        "--quiet",
        "--set",
        "run_name=f32-then-auto",
        "--set",
        "ppo.precision=f32",
        "--set",
        "total_env_steps=5120",
        "--set",
        "eval.every_updates=0",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let dir = tmp.join("f32-then-auto");
    let o = run(&[
        "--local",
        "--resume",
        dir.to_str().expect("utf-8"),
        "--quiet",
        "--set",
        "ppo.precision=auto",
        "--set",
        "total_env_steps=10240",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    if Kernel::best() != Kernel::Portable {
        assert!(text(&o).contains("continuing in f32"), "{}", text(&o));
    }
    let snap = latest_snapshot(&dir);
    assert_eq!(snap.precision, roverfly_common::policy::Precision::F32);
    let o = go("tpu", "bf16-bad");
    assert!(!o.status.success());
    assert!(
        text(&o).contains("ROVERFLY_BF16_KERNEL=\"tpu\""),
        "{}",
        text(&o)
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// `[ppo.demonstrations]` end to end: a file of real observations drives the imitation term
/// (its error is logged and falls), and a missing, corrupt or mismatched file is refused by
/// name before training starts.
#[test]
fn demonstrations_drive_the_imitation_term_and_bad_files_are_refused() {
    use roverfly_common::env::Env;
    use roverfly_common::policy::Demonstrations;
    let tmp = std::env::temp_dir().join(format!("roverfly-cli-demos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).expect("tmp");
    let runs = tmp.to_str().expect("utf-8 path");
    let cfg = smoke();
    let env_cfg = roverfly_learner::config::TrainConfig::from_file(&cfg, &[])
        .expect("smoke config")
        .env;
    // Rows from a real episode of the smoke run's environment: cut the collective thrust.
    let record = |env_cfg: roverfly_common::env::EnvConfig, thrust: f32| {
        let mut d = Demonstrations::new(&env_cfg, "cli test");
        let mut env = Env::new(std::sync::Arc::new(env_cfg), 5, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        for _ in 0..64 {
            let a = [thrust, 0.0, 0.0, 0.0];
            d.push(&obs, &a).expect("row");
            if env.step(&a, &mut obs).expect("step").finished.is_some() {
                env.reset(&mut obs).expect("reset");
            }
        }
        d
    };
    let good = tmp.join("demos.safetensors.gz");
    record(env_cfg.clone(), -1.0).write(&good).expect("write");
    let cfg = cfg.to_str().expect("utf-8 path");
    let train_with = |name: &str, file: &Path, extra: &[&str]| {
        let run_name = format!("run_name=\"{name}\"");
        let demos = format!("ppo.demonstrations.file=\"{}\"", file.display());
        let mut args = vec![
            "--local",
            "--config",
            cfg,
            "--runs-dir",
            runs,
            "--set",
            &run_name,
            "--set",
            "total_env_steps=10240",
            "--set",
            "checkpoint.every_updates=5",
            "--set",
            &demos,
            "--quiet",
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    let train =
        |name: &str, file: &Path| train_with(name, file, &["--set", "ppo.demonstrations.coef=2.0"]);
    let o = train("demos", &good);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(tmp.join("demos/metrics.csv")).expect("metrics");
    let err = series(&csv, "losses/imitation_error");
    assert_eq!(err.len(), 10, "one point per update: {err:?}");
    assert!(err.iter().all(|p| p.1.is_finite()));
    assert!(
        err[err.len() - 1].1 < 0.5 * err[0].1,
        "the imitation error falls: {err:?}"
    );
    assert!(series(&csv, "losses/imitation_coef")
        .iter()
        .all(|p| (p.1 - 2.0).abs() < 1e-12));
    // The section is part of the run's written configuration, which a resume reads: the
    // resumed run goes on imitating the same rows.
    let written = std::fs::read_to_string(tmp.join("demos/config.toml")).expect("config");
    assert!(written.contains("[ppo.demonstrations]"), "{written}");
    let resume_run = |name: &str, steps: &str, extra: &[&str]| {
        let dir = tmp.join(name);
        let mut args = vec![
            "--local",
            "--resume",
            dir.to_str().expect("utf-8 path"),
            "--set",
            steps,
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    let resume = |extra: &[&str]| {
        let mut args = vec!["--quiet"];
        args.extend_from_slice(extra);
        resume_run("demos", "total_env_steps=14336", &args)
    };
    let o = resume(&[]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(tmp.join("demos/metrics.csv")).expect("metrics");
    let again = series(&csv, "losses/imitation_error");
    assert_eq!(again.len(), 14, "four more updates: {again:?}");
    // Other rows under the same name: the resume refuses them rather than train on them.
    record(
        roverfly_learner::config::TrainConfig::from_file(&smoke(), &[])
            .expect("smoke config")
            .env,
        0.5,
    )
    .write(&good)
    .expect("write");
    let o = resume(&["--set", "total_env_steps=18432"]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("changed since the run started"), "{t}");
    assert!(!t.contains("panicked"), "{t}");

    // The same rows again as a second file: one run imitates both (twice the rows), and a
    // resume refuses a change to either.
    record(env_cfg.clone(), -1.0).write(&good).expect("write");
    let second = tmp.join("second.safetensors");
    record(env_cfg.clone(), -0.5).write(&second).expect("write");
    let joined = |name: &str, more: &Path| {
        let more = format!("ppo.demonstrations.more_files=[\"{}\"]", more.display());
        train_with(name, &good, &["--set", &more])
    };
    let o = joined("joined", &second);
    assert!(o.status.success(), "{}", text(&o));
    let written = std::fs::read_to_string(tmp.join("joined/config.toml")).expect("config");
    assert!(written.contains("more_files"), "{written}");
    record(env_cfg.clone(), 0.5).write(&second).expect("write");
    let o = resume_run("joined", "total_env_steps=14336", &["--quiet"]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("changed since the run started"),
        "{}",
        text(&o)
    );
    // Naming other files is a change asked for (a DAgger round adds its file): the resume
    // trains toward the new rows and says so, and the next resume holds it to them.
    let more = format!(
        "ppo.demonstrations.more_files=[\"{}\", \"{}\"]",
        second.display(),
        good.display()
    );
    let o = resume_run("joined", "total_env_steps=14336", &["--set", &more]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("from here on it imitates"),
        "{}",
        text(&o)
    );
    std::fs::write(&second, b"not any more").expect("w");
    let o = resume_run("joined", "total_env_steps=18432", &["--quiet"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("second.safetensors"), "{}", text(&o));
    let o = joined("joined-missing", &tmp.join("absent.safetensors"));
    assert!(!o.status.success());
    assert!(text(&o).contains("absent.safetensors"), "{}", text(&o));
    assert!(!text(&o).contains("panicked"), "{}", text(&o));

    let missing = tmp.join("missing.safetensors");
    let garbage = tmp.join("garbage.safetensors");
    std::fs::write(
        &garbage,
        b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}",
    )
    .expect("w");
    let other = tmp.join("other-layout.safetensors");
    let mut h1 = env_cfg.clone();
    h1.observation.history = 1;
    record(h1, -1.0).write(&other).expect("write");
    // Files recorded with different histories serve a run whose history none of them is
    // shorter than: an H = 1 run imitates the H = 5 rows beside the H = 1 ones, each file cut
    // as it is read; the H = 5 smoke run refuses the H = 1 file by name (below, "other").
    let mixed = format!("ppo.demonstrations.more_files=[\"{}\"]", other.display());
    let o = train_with(
        "mixed",
        &good,
        &["--set", "env.observation.history=1", "--set", &mixed],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("cut to the policy's H 1")
            && text(&o).contains("demos.safetensors.gz (H 5)"),
        "{}",
        text(&o)
    );
    let filtered = tmp.join("filtered-action.safetensors");
    let mut f = env_cfg;
    f.action.filter_cutoff_hz = Some(10.0);
    record(f, -1.0).write(&filtered).expect("write");
    for (name, file, want) in [
        ("missing", &missing, "missing.safetensors"),
        ("garbage", &garbage, "not a demonstration file"),
        ("other", &other, "layout"),
        ("filtered", &filtered, "[env.action]"),
    ] {
        let o = train(name, file);
        assert!(!o.status.success(), "{name}");
        let t = text(&o);
        assert!(t.contains("ppo.demonstrations.file"), "{name}: {t}");
        assert!(t.contains(want), "{name}: {t}");
        assert!(!t.contains("panicked"), "{name}: {t}");
        assert!(
            !tmp.join(name).join("checkpoints").exists(),
            "{name}: nothing was trained"
        );
    }
    std::fs::remove_dir_all(&tmp).ok();
}

/// The default configuration imitates files committed in the repository, named relative to
/// its root: run from elsewhere it is refused before anything trains, naming the file, the
/// working directory and the plain recipe that needs no files.
#[test]
fn the_default_away_from_the_repository_names_its_demonstrations_and_the_way_out() {
    let tmp = std::env::temp_dir().join(format!("roverfly-cli-cwd-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("dir");
    // The message names the working directory as the process sees it (symbolic links
    // resolved).
    let tmp = std::fs::canonicalize(&tmp).expect("canonical");
    // The default refused from `cwd` with `sets`: its whole output, checked for `wants`, and
    // no run folder left in `tmp`.
    let refused = |cwd: &Path, sets: &[&str], wants: &[&str]| {
        let mut c = Command::new(bin());
        c.args(["--local", "--quiet", "--runs-dir"])
            .arg(tmp.join("runs"));
        for set in sets {
            c.args(["--set", set]);
        }
        let o = c
            .current_dir(cwd)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .expect("the learner binary runs");
        assert!(!o.status.success());
        let t = text(&o);
        for want in wants {
            assert!(t.contains(want), "{want}: {t}");
        }
        assert!(!t.contains("panicked"), "{t}");
        assert!(!tmp.join("runs").exists(), "a refused run leaves no folder");
    };
    refused(
        &tmp,
        &[],
        &[
            "ppo.demonstrations.file",
            "recipe-s1-seed7200001.safetensors.gz does not exist",
            "configs/ppo.toml",
            &tmp.display().to_string(),
        ],
    );
    // From the repository root the rows are there; a backplay file that is not is named with
    // the same way out.
    refused(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join(".."),
        &["env.training.backplay_file=docs/results/study/demos/absent.backplay.json.gz"],
        &[
            "env.training.backplay_file",
            "absent.backplay.json.gz",
            "configs/ppo.toml",
        ],
    );
    std::fs::remove_dir_all(&tmp).ok();
}
