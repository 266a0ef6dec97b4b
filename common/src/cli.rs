//! What the binaries share: Zenoh command-line options, the log subscriber, stop signals and
//! the allocator's tuning.

use std::path::PathBuf;

use anyhow::Context;

use crate::config;
use crate::net::NetConfig;

/// Zenoh endpoints and mode; each given option replaces the matching `[net]` key.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NetArgs {
    /// Zenoh mode, `peer` or `client` (`net.mode`).
    #[arg(long)]
    pub mode: Option<String>,
    /// Zenoh endpoint to connect to, e.g. `tcp/10.0.0.1:7447` (repeatable; replaces
    /// `net.connect`; peer-mode default: the learner's `tcp/127.0.0.1:7447`).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable; replaces
    /// `net.listen`).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
}

impl NetArgs {
    /// The options as `net.KEY=VALUE` overrides.
    pub fn overrides(&self) -> Vec<String> {
        let list = |v: &[String]| {
            let quoted: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
            format!("[{}]", quoted.join(","))
        };
        let mut out = Vec::new();
        if let Some(m) = &self.mode {
            out.push(format!("net.mode={m:?}"));
        }
        if !self.connect.is_empty() {
            out.push(format!("net.connect={}", list(&self.connect)));
        }
        if !self.listen.is_empty() {
            out.push(format!("net.listen={}", list(&self.listen)));
        }
        out
    }
}

/// The `[net]` table of `file` (if any) with the `net.*` overrides on top (actors and
/// evaluators: the run decides everything else).
pub fn net_config(file: Option<&PathBuf>, sets: &[String]) -> anyhow::Result<NetConfig> {
    let mut table = match file {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            let mut t = config::parse_table(&text).with_context(|| p.display().to_string())?;
            match t.remove("net") {
                Some(toml::Value::Table(n)) => n,
                Some(_) => anyhow::bail!("{}: `net` is not a table", p.display()),
                None => toml::Table::new(),
            }
        }
        None => toml::Table::new(),
    };
    for s in sets {
        let s = s.strip_prefix("net.").ok_or_else(|| {
            anyhow::anyhow!(
                "--set {s}: an actor only takes `net.*` keys (the run decides the rest)"
            )
        })?;
        config::apply_override(&mut table, s)?;
    }
    let mut base = config::to_table(&NetConfig::default())?;
    config::merge(&mut base, table);
    let cfg: NetConfig = config::from_table(base).map_err(|e| anyhow::anyhow!("[net]: {e}"))?;
    cfg.validate()?;
    Ok(cfg)
}

/// Keeps freed memory mapped for a second instead of mimalloc's default 10 ms. The PPO update
/// frees and reallocates megabyte-sized buffers every ~20 ms minibatch; with the default they
/// go back to the OS in between and come back as page faults and zeroing (about 4 % of the
/// end-to-end rate, BENCHMARKS.md). Call first thing in `main`.
pub fn tune_allocator() {
    // `mi_option_purge_delay` is entry 15 of `mi_option_e` in the mimalloc v2 and v3 headers
    // that libmimalloc-sys 0.1.49 bundles; the crate names no constant for it.
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: sets a plain integer option; mimalloc reads it when it next decides to purge.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, 1000) };
}

/// The binaries' log filter when `RUST_LOG` is unset: the RoVerFly crates at `info`, everything
/// else (Zenoh) at `warn`.
pub const DEFAULT_LOG_FILTER: &str = "warn,roverfly_sim=info,roverfly_env=info,\
    roverfly_policy=info,roverfly_rollout=info,roverfly_wire=info,roverfly_zenoh=info,roverfly_common=info,\
    roverfly_actor=info,roverfly_learner=info,roverfly_eval=info";

/// The binaries' log subscriber: `tracing` events of the RoVerFly crates at `info` and of
/// everything else (Zenoh) at `warn`, to stderr, with the time and the span (learner, actor)
/// they come from; colour only on a terminal. `RUST_LOG` replaces the filter
/// (`RUST_LOG=roverfly_common=debug,zenoh=info`). Call once, first thing in `main`.
pub fn init_logging() {
    use std::io::IsTerminal as _;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_LOG_FILTER));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .init();
}

/// How a stop signal (SIGINT, SIGTERM) relates to the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopSignal {
    /// The first: stop after the current unit of work, saving what there is.
    First,
    /// The same signal delivered twice: GNU `timeout` sends SIGTERM to the process and then to
    /// its process group, so the process gets it twice within microseconds. Ignored.
    Duplicate,
    /// A deliberate second signal: exit now.
    Again,
}

/// Signals this soon after the first are duplicates of it, not a second Ctrl-C.
pub const DUPLICATE_SIGNAL_WINDOW: std::time::Duration = std::time::Duration::from_millis(250);

/// Classifies stop signals for a Ctrl-C handler (one per process).
#[derive(Debug, Default)]
pub struct StopSignals {
    first: std::sync::OnceLock<std::time::Instant>,
}

impl StopSignals {
    /// Classifies a signal arriving now.
    pub fn classify(&self) -> StopSignal {
        let now = std::time::Instant::now();
        let mut is_first = false;
        let first = *self.first.get_or_init(|| {
            is_first = true;
            now
        });
        if is_first {
            StopSignal::First
        } else if now.duration_since(first) < DUPLICATE_SIGNAL_WINDOW {
            StopSignal::Duplicate
        } else {
            StopSignal::Again
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_repeated_signal_is_a_duplicate_and_a_later_one_a_second_ctrl_c() {
        let s = StopSignals::default();
        assert_eq!(s.classify(), StopSignal::First);
        assert_eq!(s.classify(), StopSignal::Duplicate);
        std::thread::sleep(DUPLICATE_SIGNAL_WINDOW + std::time::Duration::from_millis(20));
        assert_eq!(s.classify(), StopSignal::Again);
    }
}
