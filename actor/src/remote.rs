//! An actor process of a distributed run: finds the learner of a run over Zenoh, builds the
//! run's environments from the learner's [`RunInfo`](roverfly_common::wire::RunInfo), and streams trajectory chunks to it
//! with the newest weights it holds.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use roverfly_common::env::{EnvConfig, VecEnv};
use roverfly_common::net::{self, NetConfig, Role, SnapshotFit, ZenohChunkSink, ZenohWeights};
use roverfly_common::transport::{ChunkSink, TransportClosed, WeightSource};
use roverfly_common::wire::TrajectoryChunk;
use tracing::{info, info_span, warn};

use roverfly_common::rollout::{RolloutError, RolloutWorker};

/// How one actor process runs.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// Run to join.
    pub run: String,
    /// Actor id (distinct per actor of a run: it picks the environment streams).
    pub id: u32,
    /// Environments (default: the run's `rollout.num_envs`).
    pub num_envs: Option<usize>,
    /// Threads stepping the environments.
    pub threads: usize,
    /// Zenoh.
    pub net: NetConfig,
    /// How long to wait for the learner at start.
    pub wait_for_learner: Duration,
    /// In synchronous runs, collect again with the held policy after this long without a new
    /// version.
    pub sync_wait: Duration,
    /// Print a progress line this often (zero: never).
    pub report_every: Duration,
}

/// What an actor process did.
#[derive(Debug, Clone, Default)]
pub struct ActorReport {
    /// Chunks sent.
    pub chunks: u64,
    /// Env steps sent.
    pub env_steps: u64,
    /// Bytes sent.
    pub bytes: u64,
    /// Policy versions it acted with (first, last).
    pub versions: Option<(u64, u64)>,
    /// Weights messages refused (bad signature, another learner, a misfit snapshot...).
    pub weights_refused: u64,
}

/// Counts and reports what goes through.
struct Reporting<'a> {
    inner: ZenohChunkSink,
    report: ActorReport,
    id: u32,
    every: Duration,
    last: Instant,
    stop: &'a AtomicBool,
    refused: Arc<AtomicU64>,
}

impl ChunkSink for Reporting<'_> {
    fn send(&mut self, chunk: TrajectoryChunk) -> Result<(), TransportClosed> {
        let (steps, v) = (chunk.len() as u64, chunk.policy_version);
        self.inner.send(chunk)?;
        let r = &mut self.report;
        r.chunks += 1;
        r.env_steps += steps;
        r.bytes = self.inner.bytes_sent;
        r.versions = Some(r.versions.map_or((v, v), |(a, _)| (a, v)));
        r.weights_refused = self.refused.load(Ordering::Relaxed);
        if !self.every.is_zero() && self.last.elapsed() >= self.every {
            self.last = Instant::now();
            info!(
                "actor {}: {} chunks, {} env steps, {:.1} MB sent, policy v{v}, {} weights \
                 message(s) refused",
                self.id,
                r.chunks,
                r.env_steps,
                r.bytes as f64 / 1e6,
                r.weights_refused
            );
        }
        if self.stop.load(Ordering::Relaxed) {
            return Err(TransportClosed("stopping".to_owned()));
        }
        Ok(())
    }
}

/// A new incarnation id (distinct across restarts of the same actor id).
fn incarnation_id() -> u64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    t ^ (u64::from(std::process::id()) << 40)
}

/// Joins run `opts.run` and acts until `stop`.
pub fn run(opts: &ActorOptions, stop: &Arc<AtomicBool>) -> Result<ActorReport> {
    let _span = info_span!("actor", id = opts.id, run = %opts.run).entered();
    opts.net.validate().context("invalid [net] settings")?;
    let keys = opts.net.keys(&opts.run)?;
    let session = opts
        .net
        .open(Role::Actor)
        .context("cannot open the actor's Zenoh session")?;
    let (connect, _) = opts.net.endpoints(Role::Actor);
    info!(
        "actor {}: looking for the learner of run `{}` (connect {connect:?})",
        opts.id, opts.run
    );
    if opts.net.learner_key.is_none() {
        warn!(
            "actor {}: net.learner_key is not set: weights and run info are not authenticated \
             (anyone who reaches the network can steer this actor)",
            opts.id
        );
    }
    let Some(info) = net::fetch_run_info(
        &session,
        &opts.net,
        &keys,
        &opts.run,
        opts.wait_for_learner,
        stop,
    )?
    else {
        info!("actor {}: stopped before a learner answered", opts.id);
        return Ok(ActorReport::default());
    };
    let env_cfg = EnvConfig::from_toml_str(&info.env_toml)
        .map_err(|e| anyhow!("the learner's [env] does not parse here: {e}"))?;
    let n = opts.num_envs.unwrap_or(info.num_envs).max(1);
    // A chunk being collected and one being sent, each env's state: refused by name when the
    // host cannot hold them.
    let layout = env_cfg.layout();
    let obs_dim = layout.dim;
    let per_step = TrajectoryChunk::bytes_per_env_step(obs_dim, layout.action_dim);
    let need = (n as u64 * info.steps_per_env as u64)
        .saturating_mul(per_step)
        .saturating_mul(2)
        .saturating_add(n as u64 * 65_536);
    roverfly_common::resources::check_memory(
        &format!(
            "{n} environments × {} steps per chunk of {obs_dim} observation entries",
            info.steps_per_env
        ),
        need,
    )
    .map_err(|m| anyhow!("{m} (--envs, or the run's rollout.num_envs)"))?;
    let incarnation = incarnation_id();
    let _token = net::actor_token(&session, &keys, opts.id, incarnation)?;
    let sink = ZenohChunkSink::new(&session, &keys, &opts.run, opts.id)?;
    let mut weights = ZenohWeights::new(&session, &opts.net, &keys, &opts.run)?;
    let id = u64::from(opts.id);
    let streams = id * n as u64..(id + 1) * n as u64;
    // Environment streams: the run's seed, this actor's block, this incarnation.
    let env_seed = info.seed ^ incarnation.rotate_left(17);
    let envs = VecEnv::with_streams(Arc::new(env_cfg), env_seed, streams, opts.threads.max(1))
        .context("cannot build the environments")?;
    weights.expect(
        SnapshotFit {
            layout: envs.envs()[0].layout().clone(),
            policy: info.policy.clone(),
        },
        info.learner,
    );
    let mut worker = RolloutWorker::new(opts.id, incarnation, envs, info.seed ^ incarnation);
    info!(
        "actor {} (incarnation {incarnation}): {n} envs × {} steps per chunk, {}",
        opts.id,
        info.steps_per_env,
        if info.synchronous {
            "synchronous"
        } else {
            "asynchronous"
        }
    );
    // The first weights: the learner's queryable answers at once, even between publishes.
    let t0 = Instant::now();
    let first = loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(ActorReport::default());
        }
        if let Some(s) = weights.wait_newer(None, Duration::from_millis(500)) {
            break s;
        }
    };
    worker
        .set_policy(&first)
        .context("the learner's weights do not fit its own environment")?;
    info!(
        "actor {}: policy v{} in hand {:.1} ms after joining",
        opts.id,
        first.version,
        t0.elapsed().as_secs_f64() * 1e3
    );
    let mut sink = Reporting {
        inner: sink,
        report: ActorReport::default(),
        id: opts.id,
        every: opts.report_every,
        last: Instant::now(),
        stop,
        refused: weights.refusals(),
    };
    let per_version = if info.synchronous {
        1
    } else {
        usize::try_from(info.max_policy_lag)
            .unwrap_or(usize::MAX)
            .saturating_add(1)
    };
    let result = worker.run(
        info.steps_per_env,
        per_version,
        Some(opts.sync_wait),
        &mut sink,
        &mut weights,
        stop,
    );
    match result {
        Ok(()) => {}
        Err(RolloutError::Closed(_)) if stop.load(Ordering::Relaxed) => {}
        Err(e) => return Err(e).context("the rollout stopped"),
    }
    let mut report = sink.report;
    report.weights_refused = sink.refused.load(Ordering::Relaxed);
    Ok(report)
}
