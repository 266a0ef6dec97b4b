//! The training loop, in its two deployments: local mode (actor workers on threads feed the
//! learner through the in-process transport, in one process) and distributed mode (actor
//! processes on any host, over Zenoh: [`roverfly_common::net`]). Everything except the
//! transport is the same code.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use roverfly_actor::rollout::{evaluate, RolloutError, RolloutWorker};
use roverfly_common::env::{Env, EpisodeEnd, EpisodeStats, TerminationCause, VecEnv};
use roverfly_common::net::{self, ActorEvent, NetConfig, Role, ZenohChunkSource, ZenohWeightSink};
use roverfly_common::policy::ActingPolicy;
use roverfly_common::policy::PolicySnapshot;
use roverfly_common::transport::{
    self, ChunkSource, LocalChunkSource, LocalWeightSink, TransportClosed, WeightSink,
};
use roverfly_common::wire::{RunInfo, TrajectoryChunk};

use crate::checkpoint::{self, Checkpoint, RngState, TrainState, CHECKPOINT_FORMAT_VERSION};
use crate::config::TrainConfig;
use crate::metrics::Metrics;
use crate::plot;
use crate::ppo::{Ppo, Precision, PrecisionSetting, UpdateStats};

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Updates done in total (the policy version).
    pub updates: u64,
    /// Environment steps trained on in total.
    pub env_steps: u64,
    /// Wall-clock seconds of this session.
    pub session_seconds: f64,
    /// Mean episodic return per update in this session: (env steps, return).
    pub returns: Vec<(u64, f64)>,
    /// Mean payload RMSE of finished episodes per update: (env steps, m).
    pub rmse: Vec<(u64, f64)>,
    /// Deterministic evaluations: (env steps, mean payload RMSE m, failures, episodes).
    pub evals: Vec<(u64, f64, usize, usize)>,
    /// Whether the run stopped early (Ctrl-C).
    pub interrupted: bool,
}

/// Mean of the finished episodes' stats.
fn episode_means(eps: &[EpisodeStats]) -> Option<(f64, f64, f64)> {
    if eps.is_empty() {
        return None;
    }
    let n = eps.len() as f64;
    Some((
        eps.iter().map(|e| e.episode_return).sum::<f64>() / n,
        eps.iter().map(|e| f64::from(e.length)).sum::<f64>() / n,
        eps.iter().map(|e| e.payload_rmse).sum::<f64>() / n,
    ))
}

#[allow(clippy::too_many_arguments)]
fn log_update(
    m: &mut Metrics,
    step: u64,
    st: &UpdateStats,
    eps: &[EpisodeStats],
    sps: f64,
    lags: &[u64],
    dropped: u64,
) -> std::io::Result<()> {
    m.scalar("charts/SPS", sps, step)?;
    m.scalar("charts/learning_rate", st.lr, step)?;
    m.scalar("charts/clip_range", st.clip, step)?;
    m.scalar("charts/action_std", st.std, step)?;
    m.scalar("losses/policy_loss", st.policy_loss, step)?;
    m.scalar("losses/value_loss", st.value_loss, step)?;
    m.scalar("losses/entropy", st.entropy, step)?;
    m.scalar("losses/approx_kl", st.approx_kl, step)?;
    m.scalar("losses/clipfrac", st.clipfrac, step)?;
    m.scalar("losses/explained_variance", st.explained_variance, step)?;
    m.scalar("losses/grad_norm", st.grad_norm, step)?;
    m.scalar("losses/epochs", st.epochs as f64, step)?;
    m.scalar("losses/first_ratio_dev_mean", st.first_ratio_dev.0, step)?;
    m.scalar("losses/first_ratio_dev_max", st.first_ratio_dev.1, step)?;
    m.scalar("losses/skipped_steps", st.skipped_steps as f64, step)?;
    if let Some((ret, len, rmse)) = episode_means(eps) {
        m.scalar("charts/episodic_return", ret, step)?;
        m.scalar("charts/episodic_length", len, step)?;
        m.scalar("charts/payload_rmse", rmse, step)?;
        let n = eps.len() as f64;
        let mean = |f: fn(&EpisodeStats) -> f64| eps.iter().map(f).sum::<f64>() / n;
        m.scalar(
            "reward/payload_position",
            mean(|e| e.reward_terms.payload_position),
            step,
        )?;
        m.scalar("reward/yaw", mean(|e| e.reward_terms.yaw), step)?;
        m.scalar("reward/body_rate", mean(|e| e.reward_terms.body_rate), step)?;
        m.scalar(
            "reward/cable_rate",
            mean(|e| e.reward_terms.cable_rate),
            step,
        )?;
        m.scalar("reward/action", mean(|e| e.reward_terms.action), step)?;
        m.scalar(
            "reward/action_rate",
            mean(|e| e.reward_terms.action_rate),
            step,
        )?;
        let truncated = eps
            .iter()
            .filter(|e| e.end == EpisodeEnd::Truncated)
            .count();
        m.scalar("charts/truncated_fraction", truncated as f64 / n, step)?;
        for cause in TerminationCause::ALL {
            let k = eps
                .iter()
                .filter(|e| e.end == EpisodeEnd::Terminated(cause))
                .count();
            m.scalar(
                &format!("terminations/{}", cause.name()),
                k as f64 / n,
                step,
            )?;
        }
    }
    if !lags.is_empty() {
        let mean = lags.iter().sum::<u64>() as f64 / lags.len() as f64;
        m.scalar("charts/policy_lag_mean", mean, step)?;
        m.scalar(
            "charts/policy_lag_max",
            lags.iter().copied().max().unwrap_or(0) as f64,
            step,
        )?;
        m.scalar(
            "charts/policy_lag_min",
            lags.iter().copied().min().unwrap_or(0) as f64,
            step,
        )?;
    }
    m.scalar("charts/dropped_chunks", dropped as f64, step)?;
    m.flush()
}

/// Where the chunks come from.
#[derive(Debug, Clone)]
pub enum Transport {
    /// Actor threads in this process (`rollout.actors` of them).
    Local,
    /// Actor threads in this process, with the weights, progress records and run info also
    /// served over Zenoh (as a distributed learner serves them), so evaluators can follow
    /// the run (`roverfly-eval follow`). Trajectories stay in-process.
    LocalPublished(NetConfig),
    /// Actor processes over Zenoh (any number; the batch is `rollout.actors × num_envs ×
    /// steps_per_env` env steps from whoever delivers).
    Zenoh(NetConfig),
}

/// What actors and evaluators learn about the run from the learner.
fn run_info(cfg: &TrainConfig, state: &TrainState, hash: &str, learner: u64) -> Result<RunInfo> {
    let r = &cfg.rollout;
    Ok(RunInfo {
        run: cfg.run_name.clone(),
        env_toml: toml::to_string(&cfg.env).context("cannot encode [env]")?,
        num_envs: r.num_envs,
        steps_per_env: r.steps_per_env,
        synchronous: r.synchronous,
        max_policy_lag: r.max_policy_lag,
        seed: cfg.seed ^ state.resumes.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        config_hash: hash.to_owned(),
        learner,
        policy: cfg.policy.clone(),
    })
}

/// The learner's link to its actors.
enum Link {
    Local {
        source: LocalChunkSource,
        board: LocalWeightSink,
        handles: Vec<JoinHandle<Result<(), RolloutError>>>,
        actor_stop: Arc<AtomicBool>,
        /// The Zenoh side of [`Transport::LocalPublished`].
        mirror: Option<(Box<ZenohWeightSink>, zenoh::Session)>,
    },
    Zenoh {
        source: Box<ZenohChunkSource>,
        board: Box<ZenohWeightSink>,
        live: std::collections::BTreeSet<(u32, u64)>,
        seen: std::collections::BTreeSet<u32>,
        seen_incarnations: std::collections::BTreeSet<(u32, u64)>,
        /// Actor incarnations that delivered a usable chunk to this learner.
        delivered: std::collections::BTreeSet<(u32, u64)>,
        /// Join and loss lines still to print (then they are only counted).
        log_budget: u32,
        _session: zenoh::Session,
    },
}

impl Link {
    fn source(&mut self) -> &mut dyn ChunkSource {
        match self {
            Link::Local { source, .. } => source,
            Link::Zenoh { source, .. } => source.as_mut(),
        }
    }

    fn publish(&mut self, snap: PolicySnapshot) -> Result<()> {
        let snap = Arc::new(snap);
        match self {
            Link::Local { board, mirror, .. } => {
                if let Some((m, _)) = mirror {
                    m.publish(Arc::clone(&snap))?;
                }
                board.publish(snap)?;
            }
            Link::Zenoh { board, .. } => board.publish(snap)?,
        }
        Ok(())
    }

    /// Local: fails when an actor thread stopped. Zenoh: logs joins and losses and discards
    /// the pending chunks of lost actor incarnations.
    fn check(&mut self, pending: &mut Vec<TrajectoryChunk>) -> Result<()> {
        match self {
            Link::Local { handles, .. } => {
                if let Some(i) = handles.iter().position(|h| h.is_finished()) {
                    let why = match handles.swap_remove(i).join() {
                        Ok(Ok(())) => "it returned early".to_owned(),
                        Ok(Err(e)) => e.to_string(),
                        Err(_) => "it panicked".to_owned(),
                    };
                    bail!("an actor thread stopped: {why}");
                }
            }
            Link::Zenoh {
                source,
                live,
                seen,
                seen_incarnations,
                log_budget,
                ..
            } => {
                for e in source.take_events() {
                    let say = *log_budget > 0;
                    if say {
                        *log_budget -= 1;
                        if *log_budget == 0 {
                            eprintln!(
                                "many actor joins and losses: further ones are only counted \
                                 (charts/actor_tokens, charts/actors)"
                            );
                        }
                    }
                    match e {
                        ActorEvent::Joined { actor, incarnation } => {
                            if live.contains(&(actor, incarnation)) {
                                continue;
                            }
                            if !say {
                                seen.insert(actor);
                            } else if seen.insert(actor) {
                                eprintln!("actor {actor} joined (incarnation {incarnation})");
                            } else {
                                eprintln!(
                                    "actor {actor} rejoined (incarnation {incarnation}{})",
                                    if seen_incarnations.contains(&(actor, incarnation)) {
                                        ", the same process after a link loss"
                                    } else {
                                        ", a restarted process"
                                    }
                                );
                            }
                            if seen_incarnations.len() >= 4096 {
                                seen_incarnations.clear();
                            }
                            seen_incarnations.insert((actor, incarnation));
                            live.insert((actor, incarnation));
                        }
                        ActorEvent::Lost { actor, incarnation } => {
                            live.remove(&(actor, incarnation));
                            let before = pending.len();
                            pending.retain(|c| (c.actor, c.incarnation) != (actor, incarnation));
                            let discarded = before - pending.len();
                            for _ in 0..discarded {
                                source.reject("lost_actor");
                            }
                            if !say {
                                continue;
                            }
                            eprintln!(
                                "actor {actor} (incarnation {incarnation}) lost; {} actor(s) \
                                 left; discarded {discarded} pending chunk(s)",
                                live.len()
                            );
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Live actor incarnations that have delivered a usable chunk (a liveliness token alone
    /// is only a claim).
    fn actors(&self) -> Option<usize> {
        match self {
            Link::Local { .. } => None,
            Link::Zenoh {
                live, delivered, ..
            } => Some(live.intersection(delivered).count()),
        }
    }

    /// Live liveliness tokens of actors.
    fn actor_tokens(&self) -> Option<usize> {
        match self {
            Link::Local { .. } => None,
            Link::Zenoh { live, .. } => Some(live.len()),
        }
    }

    /// Notes that `c`'s actor incarnation delivered a usable chunk.
    fn delivered(&mut self, c: &TrajectoryChunk) {
        if let Link::Zenoh { delivered, .. } = self {
            delivered.insert((c.actor, c.incarnation));
        }
    }

    fn stats(&self, json: &str) {
        match self {
            Link::Zenoh { board, .. } => board.publish_stats(json),
            Link::Local {
                mirror: Some((m, _)),
                ..
            } => m.publish_stats(json),
            Link::Local { .. } => {}
        }
    }

    fn shutdown(self) {
        if let Link::Local {
            source,
            handles,
            actor_stop,
            ..
        } = self
        {
            actor_stop.store(true, Ordering::Relaxed);
            drop(source);
            for h in handles {
                match h.join() {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => eprintln!("actor stopped with an error: {e}"),
                    Err(_) => eprintln!("an actor thread panicked"),
                }
            }
        }
    }
}

/// Set while [`train_with`] builds the network, environments and transport, cleared when its
/// loop starts: a signal handler exits at once during initialisation (nothing to save yet)
/// instead of waiting for an update that is minutes away.
pub static INITIALISING: AtomicBool = AtomicBool::new(true);

/// How long the learner refuses everything it receives before it says so.
const REFUSING_WARN_AFTER: Duration = Duration::from_secs(5);

/// Refusals so far: the transport's (which include the learner's own when it counts them)
/// or, for the in-process transport, the learner's.
fn refused_total(link: &mut Link, dropped: u64) -> u64 {
    link.source().rejected_total().max(dropped)
}

/// The transport's counters of this session added to those of earlier sessions.
fn cumulative(
    prior: &std::collections::BTreeMap<String, f64>,
    source: &mut dyn ChunkSource,
) -> std::collections::BTreeMap<String, f64> {
    let mut out = prior.clone();
    for (tag, v) in source.counters() {
        *out.entry(tag).or_default() += v;
    }
    out
}

/// A learner incarnation id: its start time in Unix nanoseconds, so a restarted learner's is
/// larger than its predecessor's (actors follow only later incarnations; see
/// `roverfly_common::net::ZenohWeights`).
fn incarnation_id() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn warn_unsigned(board: &ZenohWeightSink) {
    if !board.signed() {
        eprintln!(
            "net.signing_key is not set: weights and run info go out unsigned, and anyone who \
             reaches the network can publish weights to the actors (`roverfly-learner --keygen`)"
        );
    }
}

/// Trains `cfg` in one process into `run_dir`, from scratch or from `resume`. Stops at
/// `total_env_steps` or when `stop` is set (Ctrl-C), writing a checkpoint either way.
pub fn train(
    cfg: &TrainConfig,
    run_dir: &Path,
    resume: Option<Checkpoint>,
    stop: &Arc<AtomicBool>,
    progress: bool,
) -> Result<RunSummary> {
    train_with(cfg, run_dir, resume, stop, progress, &Transport::Local)
}

/// [`train`], with the chunks coming over `transport`.
pub fn train_with(
    cfg: &TrainConfig,
    run_dir: &Path,
    resume: Option<Checkpoint>,
    stop: &Arc<AtomicBool>,
    progress: bool,
    transport: &Transport,
) -> Result<RunSummary> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("cannot create run folder {}", run_dir.display()))?;
    let config_toml = cfg.to_toml()?;
    let hash = cfg.hash();
    let env_cfg = Arc::new(cfg.env.clone());
    let eval_env_cfg = Arc::new(cfg.eval_env()?);
    let layout = Env::new(Arc::clone(&env_cfg), cfg.seed, 0)?
        .layout()
        .clone();
    cfg.check_resources(&layout, matches!(transport, Transport::Zenoh(_)))?;
    let mut ppo_cfg = cfg.ppo.clone();
    if let (PrecisionSetting::Auto, Some(ck)) = (ppo_cfg.precision, &resume) {
        // `auto` continues a run in the arithmetic its checkpoint was trained in.
        ppo_cfg.precision = match ck.snapshot.precision {
            Precision::F32 => PrecisionSetting::F32,
            Precision::Bf16 => PrecisionSetting::Bf16,
        };
        if ppo_cfg.precision.resolve(ppo_cfg.backend) != cfg.ppo.precision.resolve(cfg.ppo.backend)
        {
            eprintln!(
                "ppo.precision = \"auto\": continuing in {}, the checkpoint's arithmetic",
                ck.snapshot.precision.name()
            );
        }
    }
    let mut ppo = Ppo::new(ppo_cfg, &cfg.policy, &layout, cfg.seed, &hash)
        .map_err(|e| anyhow!("cannot build the network: {e}"))?;

    let mut state = TrainState {
        format_version: CHECKPOINT_FORMAT_VERSION,
        update: 0,
        env_steps: 0,
        episodes: 0,
        wall_seconds: 0.0,
        resumes: 0,
        shuffle_rng: RngState::of(ppo.rng()),
        config_hash: hash.clone(),
        wire_counters: std::collections::BTreeMap::new(),
        dropped_chunks: 0,
    };
    let resumed = resume.is_some();
    if let Some(ck) = resume {
        if ck.snapshot.layout != layout {
            bail!(
                "checkpoint observation layout {} does not match the configured environment's {}",
                ck.snapshot.layout,
                layout
            );
        }
        if ck.snapshot.policy != cfg.policy {
            bail!("checkpoint network configuration does not match the configured [policy]");
        }
        ppo.load_snapshot(&ck.snapshot)
            .map_err(|e| anyhow!("cannot load checkpoint weights: {e}"))?;
        ppo.opt = ck.adam;
        ppo.opt.config = cfg.ppo.adam;
        ppo.set_rng(
            ck.state
                .shuffle_rng
                .restore()
                .ok_or_else(|| anyhow!("checkpoint shuffle RNG unreadable"))?,
        );
        state = ck.state;
        state.resumes += 1;
    }
    // Only now that a resume's checkpoint is known to fit: a refused `--resume --set …` leaves
    // the run's config.toml as it was. Written atomically (temporary file, then rename).
    let tmp = run_dir.join("config.toml.tmp");
    std::fs::write(&tmp, &config_toml)
        .and_then(|()| std::fs::rename(&tmp, run_dir.join("config.toml")))
        .with_context(|| format!("cannot write {}/config.toml", run_dir.display()))?;

    let stale = checkpoint::remove_stale(run_dir)?;
    if stale > 0 {
        eprintln!("removed {stale} unfinished checkpoint write(s) (*.tmp) left by a crash");
    }
    let (mut metrics, removed) = Metrics::open_at(run_dir, resumed.then_some(state.env_steps))
        .with_context(|| format!("cannot open metrics in {}", run_dir.display()))?;
    if removed > 0 {
        eprintln!(
            "resuming at env step {}: removed {removed} metrics.csv row(s) written after that \
             checkpoint (their updates are redone)",
            state.env_steps
        );
    }
    // Counters of earlier sessions, which this session's add to.
    let prior_counters = state.wire_counters.clone();
    let prior_dropped = state.dropped_chunks;
    let r = &cfg.rollout;
    let mut link = match transport {
        Transport::Local | Transport::LocalPublished(_) => {
            let (sink, source, mut board, weights) = transport::local(2 * r.actors);
            let first = Arc::new(ppo.snapshot()?);
            board.publish(Arc::clone(&first))?;
            let mirror = match transport {
                Transport::LocalPublished(net_cfg) => {
                    let session = net_cfg
                        .open(Role::Learner)
                        .context("cannot open the learner's Zenoh session")?;
                    let incarnation = incarnation_id();
                    let info = run_info(cfg, &state, &hash, incarnation)?;
                    let mut m = net::weight_board(&session, net_cfg, &info, incarnation)
                        .context("cannot set up the learner's Zenoh keys")?;
                    warn_unsigned(&m);
                    m.publish(first)?;
                    let (connect, listen) = net_cfg.endpoints(Role::Learner);
                    eprintln!(
                        "publishing weights on zenoh ({:?} mode, listen {listen:?}, connect {connect:?}), keys {}/{}/…",
                        net_cfg.mode, net_cfg.prefix, cfg.run_name
                    );
                    Some((Box::new(m), session))
                }
                _ => None,
            };
            // Each resume draws fresh environment streams, so a resumed run does not replay
            // episodes.
            let env_seed = cfg.seed ^ state.resumes.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let actor_stop = Arc::new(AtomicBool::new(false));
            let mut handles: Vec<JoinHandle<Result<(), RolloutError>>> = Vec::new();
            for k in 0..r.actors {
                let env_cfg = Arc::clone(&env_cfg);
                let mut sink = sink.clone();
                let mut weights = weights.clone();
                let stop = Arc::clone(&actor_stop);
                let (n, steps) = (r.num_envs as u64, r.steps_per_env);
                // The bounded in-process channel is the backpressure of asynchronous actors.
                let per_version = if r.synchronous { 1 } else { usize::MAX };
                let seed = cfg.seed;
                let incarnation = state.resumes;
                let h = std::thread::Builder::new()
                    .name(format!("actor-{k}"))
                    .spawn(move || -> Result<(), RolloutError> {
                        let ku = k as u64;
                        let envs = VecEnv::with_streams(env_cfg, env_seed, ku * n..(ku + 1) * n, 1)
                            .map_err(|e| RolloutError::Policy(e.to_string()))?;
                        let mut w =
                            RolloutWorker::new(k as u32, incarnation, envs, seed ^ incarnation);
                        match w.run(steps, per_version, None, &mut sink, &mut weights, &stop) {
                            Err(RolloutError::Closed(_)) => Ok(()),
                            other => other,
                        }
                    })
                    .context("cannot start an actor thread")?;
                handles.push(h);
            }
            Link::Local {
                source,
                board,
                handles,
                actor_stop,
                mirror,
            }
        }
        Transport::Zenoh(net_cfg) => {
            let session = net_cfg
                .open(Role::Learner)
                .context("cannot open the learner's Zenoh session")?;
            let incarnation = incarnation_id();
            let info = run_info(cfg, &state, &hash, incarnation)?;
            let (source, mut board) = net::learner_link(&session, net_cfg, &info, incarnation)
                .context("cannot set up the learner's Zenoh keys")?;
            warn_unsigned(&board);
            board.publish(Arc::new(ppo.snapshot()?))?;
            let (connect, listen) = net_cfg.endpoints(Role::Learner);
            eprintln!(
                "learner on zenoh ({:?} mode, listen {listen:?}, connect {connect:?}), keys {}/{}/…",
                net_cfg.mode, net_cfg.prefix, cfg.run_name
            );
            Link::Zenoh {
                source: Box::new(source),
                board: Box::new(board),
                live: std::collections::BTreeSet::new(),
                seen: std::collections::BTreeSet::new(),
                seen_incarnations: std::collections::BTreeSet::new(),
                delivered: std::collections::BTreeSet::new(),
                log_budget: 64,
                _session: session,
            }
        }
    };

    let bar = progress.then(|| {
        let b = indicatif::ProgressBar::new(cfg.total_env_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.set_position(state.env_steps);
        b
    });

    let start = Instant::now();
    let wall0 = state.wall_seconds;
    let steps0 = state.env_steps;
    let mut summary = RunSummary {
        run_dir: run_dir.to_path_buf(),
        ..RunSummary::default()
    };
    let mut dropped = 0u64;
    let mut last_accepted = Instant::now();
    let mut refused_at_accept = 0u64;
    let mut last_refusal_warning = Instant::now() - REFUSING_WARN_AFTER;
    let mut by_actor: std::collections::BTreeMap<u32, u64> = std::collections::BTreeMap::new();
    let mut last_ckpt = state.update;
    let mut best = checkpoint::read_best(run_dir);
    INITIALISING.store(false, Ordering::Relaxed);
    let result: Result<()> = (|| {
        while state.env_steps < cfg.total_env_steps {
            if stop.load(Ordering::Relaxed) {
                summary.interrupted = true;
                break;
            }
            // A batch of `batch_steps` env steps from whichever actors deliver, none older
            // than max_policy_lag versions (local mode: one chunk from every actor thread).
            let target = cfg.batch_steps();
            let t_wait = Instant::now();
            let mut chunks: Vec<TrajectoryChunk> = Vec::with_capacity(r.actors);
            let mut lags = Vec::new();
            let mut idle_since = Instant::now();
            while chunks.iter().map(TrajectoryChunk::len).sum::<usize>() < target {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                link.check(&mut chunks)?;
                match link.source().recv(Duration::from_millis(100)) {
                    Ok(Some(c)) => {
                        idle_since = Instant::now();
                        if let Err(e) = c.validate() {
                            dropped += 1;
                            link.source().reject("invalid");
                            eprintln!("dropped a malformed chunk from actor {}: {e}", c.actor);
                            continue;
                        }
                        if c.obs_dim != layout.dim || c.action_dim != layout.action_dim {
                            dropped += 1;
                            link.source().reject("shape");
                            eprintln!(
                                "dropped a chunk of actor {} with obs {} / action {} entries; \
                                 this run has {} / {}",
                                c.actor, c.obs_dim, c.action_dim, layout.dim, layout.action_dim
                            );
                            continue;
                        }
                        if c.policy_version > ppo.version {
                            // Acted with a previous learner incarnation's newer weights.
                            dropped += 1;
                            link.source().reject("future");
                            continue;
                        }
                        let lag = ppo.version - c.policy_version;
                        if lag > r.max_policy_lag {
                            dropped += 1;
                            link.source().reject("stale");
                            continue;
                        }
                        lags.push(lag);
                        link.delivered(&c);
                        last_accepted = Instant::now();
                        refused_at_accept = refused_total(&mut link, dropped);
                        chunks.push(c);
                    }
                    Ok(None) => {
                        let refused = refused_total(&mut link, dropped);
                        if last_accepted.elapsed() >= REFUSING_WARN_AFTER
                            && refused > refused_at_accept
                            && last_refusal_warning.elapsed() >= REFUSING_WARN_AFTER
                        {
                            last_refusal_warning = Instant::now();
                            let secs = last_accepted.elapsed().as_secs_f64();
                            eprintln!(
                                "the learner has refused every one of the {} trajectory chunk(s) \
                                 it received in the last {secs:.0} s (update {}); refusals by \
                                 reason are in metrics.csv as wire/rejected_*",
                                refused - refused_at_accept,
                                ppo.version
                            );
                            metrics
                                .scalar("health/refusing_all_seconds", secs, state.env_steps)
                                .and_then(|()| metrics.flush())
                                .context("cannot write metrics")?;
                        }
                        if idle_since.elapsed() > Duration::from_secs(10) {
                            idle_since = Instant::now();
                            match link.actors() {
                                Some(n) => eprintln!(
                                    "waiting for trajectories ({n} actor(s) alive, update {})",
                                    ppo.version
                                ),
                                None => eprintln!("waiting for the actor threads"),
                            }
                        }
                    }
                    Err(TransportClosed(m)) => bail!("transport closed: {m}"),
                }
            }
            if chunks.iter().map(TrajectoryChunk::len).sum::<usize>() < target {
                summary.interrupted = true;
                break;
            }
            let progress = state.env_steps as f64 / cfg.total_env_steps as f64;
            let t_update = Instant::now();
            let wait_seconds = (t_update - t_wait).as_secs_f64();
            let st = ppo
                .update(&chunks, progress)
                .map_err(|e| anyhow!("PPO update failed: {e}"))?;
            let update_seconds = t_update.elapsed().as_secs_f64();
            let batch: u64 = chunks.iter().map(|c| c.len() as u64).sum();
            state.env_steps += batch;
            state.update = ppo.version;
            let t_publish = Instant::now();
            link.publish(ppo.snapshot()?)?;
            let publish_seconds = t_publish.elapsed().as_secs_f64();
            for c in &chunks {
                *by_actor.entry(c.actor).or_default() += 1;
            }
            let eps: Vec<EpisodeStats> = chunks.iter().flat_map(|c| c.episodes.clone()).collect();
            state.episodes += eps.len() as u64;
            let elapsed = start.elapsed().as_secs_f64();
            let sps = (state.env_steps - steps0) as f64 / elapsed.max(1e-9);
            if let Some((ret, _, rmse)) = episode_means(&eps) {
                summary.returns.push((state.env_steps, ret));
                summary.rmse.push((state.env_steps, rmse));
            }
            if state.update.is_multiple_of(cfg.log.every_updates) {
                log_update(
                    &mut metrics,
                    state.env_steps,
                    &st,
                    &eps,
                    sps,
                    &lags,
                    prior_dropped + dropped,
                )
                .context("cannot write metrics")?;
                // Where this update's wall time went: waiting for the batch (acting and env
                // steps in synchronous local mode), the PPO update, publishing the weights.
                for (tag, v) in [
                    ("time/wait_seconds", wait_seconds),
                    ("time/update_seconds", update_seconds),
                    ("time/publish_seconds", publish_seconds),
                ] {
                    metrics
                        .scalar(tag, v, state.env_steps)
                        .context("cannot write metrics")?;
                }
                for (tag, v) in cumulative(&prior_counters, link.source()) {
                    metrics
                        .scalar(&tag, v, state.env_steps)
                        .context("cannot write metrics")?;
                }
                for (tag, n) in [
                    ("charts/actors", link.actors()),
                    ("charts/actor_tokens", link.actor_tokens()),
                ] {
                    if let Some(n) = n {
                        metrics
                            .scalar(tag, n as f64, state.env_steps)
                            .context("cannot write metrics")?;
                    }
                }
            }
            link.stats(
                &serde_json::json!({
                    "version": state.update,
                    "env_steps": state.env_steps,
                    "sps": sps,
                    "episodes": state.episodes,
                    "chunks_by_actor": by_actor,
                })
                .to_string(),
            );
            if let Some(b) = &bar {
                b.set_position(state.env_steps.min(cfg.total_env_steps));
                let (ret, rmse) = summary
                    .returns
                    .last()
                    .zip(summary.rmse.last())
                    .map_or((f64::NAN, f64::NAN), |(a, b)| (a.1, b.1));
                b.set_message(format!(
                    "{sps:.0} steps/s  return {ret:.1}  payload RMSE {rmse:.3} m  v{}",
                    state.update
                ));
            }
            let ev = &cfg.eval;
            if ev.every_updates > 0
                && ev.episodes > 0
                && state.update.is_multiple_of(ev.every_updates)
            {
                let snap = ppo.snapshot()?;
                let mut pol = ActingPolicy::from_snapshot(&snap)?;
                let mut envs = VecEnv::new(Arc::clone(&eval_env_cfg), ev.episodes, ev.seed, 1)?;
                let e = evaluate(&mut pol, &mut envs)?;
                metrics.scalar("eval/payload_rmse", e.mean_rmse, state.env_steps)?;
                metrics.scalar("eval/payload_rmse_max", e.max_rmse, state.env_steps)?;
                metrics.scalar("eval/episodic_return", e.mean_return, state.env_steps)?;
                metrics.scalar(
                    "eval/failure_fraction",
                    e.failures as f64 / e.episodes.max(1) as f64,
                    state.env_steps,
                )?;
                metrics.scalar(
                    "eval/wall_seconds",
                    wall0 + start.elapsed().as_secs_f64(),
                    state.env_steps,
                )?;
                metrics.flush()?;
                summary
                    .evals
                    .push((state.env_steps, e.mean_rmse, e.failures, e.episodes));
                let this = checkpoint::BestEval {
                    version: state.update,
                    env_steps: state.env_steps,
                    episodes: e.episodes,
                    failures: e.failures,
                    mean_rmse: e.mean_rmse,
                    max_rmse: e.max_rmse,
                    seed: ev.seed,
                };
                if best.as_ref().is_none_or(|b| this.beats(b)) {
                    checkpoint::write_best(run_dir, &snap, &this)?;
                    best = Some(this);
                }
            }
            if state.update - last_ckpt >= cfg.checkpoint.every_updates {
                state.wall_seconds = wall0 + start.elapsed().as_secs_f64();
                state.shuffle_rng = RngState::of(ppo.rng());
                state.wire_counters = cumulative(&prior_counters, link.source());
                state.dropped_chunks = prior_dropped + dropped;
                let ck = Checkpoint {
                    snapshot: ppo.snapshot()?,
                    adam: ppo.opt.clone(),
                    state: state.clone(),
                    config_toml: config_toml.clone(),
                };
                checkpoint::write(run_dir, &ck, cfg.checkpoint.keep)?;
                last_ckpt = state.update;
            }
        }
        Ok(())
    })();

    // Always: stop the actors, write the final checkpoint, the plot.
    state.wire_counters = cumulative(&prior_counters, link.source());
    state.dropped_chunks = prior_dropped + dropped;
    link.shutdown();
    if let Some(b) = &bar {
        b.finish();
    }
    state.wall_seconds = wall0 + start.elapsed().as_secs_f64();
    state.shuffle_rng = RngState::of(ppo.rng());
    if state.update > 0 {
        let ck = Checkpoint {
            snapshot: ppo.snapshot()?,
            adam: ppo.opt.clone(),
            state: state.clone(),
            config_toml,
        };
        checkpoint::write(run_dir, &ck, cfg.checkpoint.keep)?;
    }
    metrics.flush().context("cannot flush metrics")?;
    if let Err(e) = plot::learning_curve(run_dir) {
        eprintln!("could not draw the learning curve: {e}");
    }
    result?;
    summary.updates = state.update;
    summary.env_steps = state.env_steps;
    summary.session_seconds = start.elapsed().as_secs_f64();
    Ok(summary)
}
