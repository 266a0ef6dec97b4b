//! Helpers of the cross-process tests: the real binaries (built optimised once), a real
//! `zenohd`, free ports, processes whose output goes to log files and which die with the
//! test, and a Zenoh observer of a run's progress. Every wait has a deadline.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root().join("target"), PathBuf::from)
}

/// The cargo profile the binaries are built with: the test's own profile (`ci` in `.ci/test`,
/// so that tests and binaries share one build), or `release` when the test itself is a dev
/// build (the cross-process tests train and need optimised binaries).
fn bin_profile() -> String {
    let own = std::env::current_exe().ok().and_then(|exe| {
        // target/<profile>/deps/<test>-<hash>
        let dir = exe.parent()?.parent()?;
        Some(dir.file_name()?.to_string_lossy().into_owned())
    });
    match own.as_deref() {
        None | Some("debug") => "release".to_owned(),
        Some(p) => p.to_owned(),
    }
}

/// Path of an optimised binary of the workspace, built on first use (`cargo build --profile`,
/// the test's own profile or release).
pub fn bin(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let built = BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned());
        let mut cmd = Command::new(cargo);
        // The variables `cargo test` sets for this test process (CARGO_MANIFEST_DIR,
        // CARGO_PKG_NAME, ...) must not reach the nested cargo: build scripts that declare
        // `rerun-if-env-changed` on them (ring's) would rerun, and every crate above them
        // (rustls, zenoh, all of ours) would be rebuilt, twice per test run.
        for (k, _) in std::env::vars_os() {
            let k = k.to_string_lossy().into_owned();
            let keep = matches!(k.as_str(), "CARGO_HOME" | "CARGO_TARGET_DIR")
                || k.starts_with("CARGO_BUILD_")
                || k.starts_with("CARGO_PROFILE_")
                || k.starts_with("CARGO_TERM_");
            if (k.starts_with("CARGO_") && !keep) || k == "LD_LIBRARY_PATH" {
                cmd.env_remove(&k);
            }
        }
        let status = cmd
            .current_dir(root())
            .args([
                "build",
                "--profile",
                &bin_profile(),
                "-q",
                "-p",
                "roverfly-learner",
                "-p",
                "roverfly-actor",
                "-p",
                "roverfly-eval",
                "--bins",
            ])
            .status()
            .map_err(|e| format!("cannot run cargo: {e}"))?;
        if status.success() {
            Ok(())
        } else {
            Err(format!("cargo build failed: {status}"))
        }
    });
    if let Err(e) = built {
        panic!("{e}");
    }
    target_dir().join(bin_profile()).join(name)
}

/// The real router: `$ZENOHD`, else `target/tools/bin/zenohd` (where `.ci/test` installs
/// it), else `zenohd` on the PATH.
pub fn zenohd() -> PathBuf {
    if let Some(p) = std::env::var_os("ZENOHD") {
        return PathBuf::from(p);
    }
    let local = target_dir().join("tools/bin/zenohd");
    if local.exists() {
        return local;
    }
    let on_path = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("zenohd"))
            .find(|p| p.exists())
    });
    on_path.unwrap_or_else(|| {
        panic!(
            "zenohd not found: install it with `deploy/install-zenohd.sh` (into target/tools, \
             as .ci/test does) or set ZENOHD"
        )
    })
}

/// A TCP port nobody listens on right now.
pub fn free_port() -> u16 {
    static USED: Mutex<Vec<u16>> = Mutex::new(Vec::new());
    loop {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("bind an ephemeral port");
        let mut used = USED.lock().expect("port list");
        if !used.contains(&port) {
            used.push(port);
            return port;
        }
    }
}

/// A fresh folder under `target/e2e/`.
pub fn scratch(name: &str) -> PathBuf {
    let d = target_dir()
        .join("e2e")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create scratch folder");
    d
}

/// A key prefix no other test uses.
pub fn unique_prefix(name: &str) -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("rvtest/{name}-{}-{t}", std::process::id())
}

/// A child process with its output in a log file; killed when dropped.
#[derive(Debug)]
pub struct Proc {
    /// What it is, for messages.
    pub name: String,
    child: Option<Child>,
    /// Its combined stdout and stderr.
    pub log: PathBuf,
}

impl Proc {
    /// Starts `program args` with the binaries' default log filter (the RoVerFly crates at
    /// `info`, Zenoh and zenohd at `warn`), logging to `dir/<name>.log`.
    pub fn start(name: &str, dir: &Path, program: &Path, args: &[String]) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .expect("open log");
        let _ = writeln!(f, "==> {} {}", program.display(), args.join(" "));
        let err = f.try_clone().expect("clone log");
        let child = Command::new(program)
            .args(args)
            .current_dir(root())
            .env("RUST_LOG", roverfly_common::cli::DEFAULT_LOG_FILTER)
            .stdin(Stdio::null())
            .stdout(Stdio::from(f))
            .stderr(Stdio::from(err))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name} ({}): {e}", program.display()));
        Proc {
            name: name.to_owned(),
            child: Some(child),
            log,
        }
    }

    /// The log so far.
    pub fn output(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the log has a line containing `needle` (after `skip` bytes); returns it.
    pub fn wait_for(&mut self, needle: &str, skip: usize, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let out = self.output();
            if let Some(line) = out
                .get(skip.min(out.len())..)
                .unwrap_or("")
                .lines()
                .find(|l| l.contains(needle))
            {
                return line.to_owned();
            }
            if let Some(status) = self
                .child
                .as_mut()
                .and_then(|c| c.try_wait().ok().flatten())
            {
                panic!(
                    "{} exited ({status}) before printing `{needle}`:\n{out}",
                    self.name
                );
            }
            if Instant::now() > deadline {
                panic!(
                    "{} did not print `{needle}` within {timeout:?}:\n{out}",
                    self.name
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends a signal (`kill -<sig>`).
    pub fn signal(&self, sig: &str) {
        if let Some(c) = &self.child {
            let _ = Command::new("kill")
                .args([format!("-{sig}"), c.id().to_string()])
                .status();
        }
    }

    /// Waits for it to exit (killing it after `timeout`); returns whether it exited by itself
    /// with success.
    pub fn wait_exit(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let Some(c) = self.child.as_mut() else {
            return false;
        };
        loop {
            if let Ok(Some(st)) = c.try_wait() {
                self.child = None;
                return st.success();
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                self.child = None;
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Kills it at once (SIGKILL: a crash).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A `zenohd` router listening on `tcp/127.0.0.1:<port>`.
pub fn router(dir: &Path, port: u16) -> Proc {
    let mut p = Proc::start(
        "zenohd",
        dir,
        &zenohd(),
        &[
            "-l".to_owned(),
            format!("tcp/127.0.0.1:{port}"),
            "--no-multicast-scouting".to_owned(),
        ],
    );
    // Ready when it accepts connections.
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if Instant::now() > deadline {
            panic!("zenohd did not listen on {port}:\n{}", p.output());
        }
        if let Some(Ok(Some(st))) = p.child.as_mut().map(Child::try_wait) {
            panic!("zenohd exited ({st}):\n{}", p.output());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    p
}

/// Reads the value of `"key":<number>` from a JSON line (enough for the learner's stats).
pub fn json_u64(json: &str, key: &str) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_str(json).ok()?;
    v.get(key)?.as_u64()
}

/// Chunks per actor id from the learner's stats record.
pub fn chunks_by_actor(json: &str) -> Vec<(u32, u64)> {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(json) else {
        return Vec::new();
    };
    v.get("chunks_by_actor")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, n)| Some((k.parse().ok()?, n.as_u64()?)))
                .collect()
        })
        .unwrap_or_default()
}

/// Last value of `tag` in a run's metrics.csv.
pub fn last_metric(run_dir: &Path, tag: &str) -> Option<f64> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).ok()?;
    text.lines()
        .rev()
        .filter_map(|l| {
            let mut f = l.split(',');
            let (_, _, t, v) = (f.next()?, f.next()?, f.next()?, f.next()?);
            (t == tag).then(|| v.parse().ok()).flatten()
        })
        .next()
}

/// Watches a run over Zenoh as an outside process would: the learner's progress records.
#[derive(Debug)]
pub struct Observer {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>,
    /// The newest progress record.
    pub last: Option<String>,
    /// The session, to publish test traffic.
    pub session: zenoh::Session,
    /// The run's keys.
    pub keys: roverfly_common::wire::Keys,
}

impl Observer {
    /// Connects to `endpoint` (client mode through a router, or peer mode to a listener).
    pub fn new(endpoint: &str, client: bool, prefix: &str, run: &str) -> Observer {
        let net = roverfly_common::net::NetConfig {
            mode: if client {
                roverfly_common::net::Mode::Client
            } else {
                roverfly_common::net::Mode::Peer
            },
            connect: vec![endpoint.to_owned()],
            prefix: prefix.to_owned(),
            ..Default::default()
        };
        Self::with_net(&net, run)
    }

    /// Connects with `net` (e.g. with `[net.tls]`).
    pub fn with_net(net: &roverfly_common::net::NetConfig, run: &str) -> Observer {
        use zenoh::Wait as _;
        let session = net
            .open(roverfly_common::net::Role::Actor)
            .expect("observer session");
        let keys = net.keys(run).expect("keys");
        // A ring of the newest records: a FIFO channel that the test does not drain between
        // `wait_until`s fills up (the learner sends one record per update) and then blocks
        // the session's receive path, so its queries get no more replies.
        let sub = session
            .declare_subscriber(keys.stats_learner())
            .with(zenoh::handlers::RingChannel::new(64))
            .wait()
            .expect("subscribe to stats");
        Observer {
            sub,
            last: None,
            session,
            keys,
        }
    }

    /// Drains the records received so far; returns the newest version seen.
    pub fn version(&mut self) -> Option<u64> {
        while let Ok(Some(s)) = self.sub.try_recv() {
            self.last = Some(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
        self.last.as_deref().and_then(|j| json_u64(j, "version"))
    }

    /// Waits until the learner reports a version `>= v` and `cond` holds on the record.
    pub fn wait_until(
        &mut self,
        what: &str,
        timeout: Duration,
        mut cond: impl FnMut(u64, &str) -> bool,
    ) -> (u64, String) {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(v) = self.version() {
                let last = self.last.clone().unwrap_or_default();
                if cond(v, &last) {
                    return (v, last);
                }
            }
            if Instant::now() > deadline {
                panic!(
                    "{what}: not within {timeout:?}; last record {:?}",
                    self.last
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// The newest policy version an actor process reported (`policy vN` in its log).
pub fn actor_version(p: &Proc) -> Option<u64> {
    p.output()
        .lines()
        .rev()
        .find_map(|l| l.split("policy v").nth(1))
        .and_then(|rest| rest.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|d| d.parse().ok())
}

/// Waits until an actor reports policy `at_least` or later; returns the version.
pub fn wait_actor_version(p: &Proc, at_least: u64, timeout: Duration) -> u64 {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = actor_version(p).filter(|&v| v >= at_least) {
            return v;
        }
        if Instant::now() > deadline {
            panic!(
                "{} never reported policy v{at_least} or later:\n{}",
                p.name,
                p.output()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Writes `dir/<run>.toml`: a tiny hover run (8 envs, 150-step episodes, encoders of 16 and 8,
/// trunks of `hidden`, no periodic evaluation, no progress bar) whose seed, `[rollout]`
/// (beyond `num_envs`), `[ppo]` and `[checkpoint]` tables are `head`. The cross-process tests'
/// runs differ only there.
pub fn write_tiny_config(dir: &Path, run: &str, head: &str, hidden: &str) -> PathBuf {
    let text = format!(
        r#"run_name = "{run}"
total_env_steps = 100_000_000
{head}
[policy]
history_encoder = [16]
preview_encoder = [8]
actor_hidden = {hidden}
critic_hidden = {hidden}

[eval]
every_updates = 0

[log]
progress_bar = false

[env]
profile = "paper"
episode_steps = 150

[env.task]
kind = "hover"
"#
    );
    let p = dir.join(format!("{run}.toml"));
    std::fs::write(&p, text).expect("write config");
    p
}
