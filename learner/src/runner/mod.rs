//! The training runner, in its two deployments: local mode (actor workers on threads feed the
//! learner through the in-process transport, in one process) and distributed mode (actor
//! processes on any host, over Zenoh: [`roverfly_common::net`]). Everything except the link
//! (`link.rs`) is the same code.
//!
//! A run is set up once ([`train_with`]: run folder, resume, network, metrics, link), then a
//! short loop composes the steps, each its own type: batch assembly with its admission policy
//! (`batch.rs`) → the PPO update → publish → the update's metrics rows and progress
//! (`record.rs`) → the periodic evaluation → the periodic checkpoint (`steps.rs`).

mod batch;
mod link;
mod record;
mod steps;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use roverfly_common::env::EpisodeStats;
use roverfly_common::net::NetConfig;
use roverfly_common::transport::ChunkSource;
use roverfly_common::wire::{LearnerProgress, RunInfo};
use tracing::{info, info_span, warn};

use crate::checkpoint::{self, Checkpoint, RngState, TrainState};
use crate::config::TrainConfig;
use crate::metrics::Metrics;
use crate::plot;
use crate::ppo::{Ppo, Precision, PrecisionSetting};
use batch::{Admission, BatchAssembler};
use link::{Link, Serving};
use record::{episode_means, ProgressView, UpdateRecord};
use steps::{Checkpointer, PeriodicEval};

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

/// The mean value of a [`RunSummary`] series over its first (`from_end` false) or last `k`
/// entries; NaN when it has none. One update's finished episodes are few, and late in a run
/// mostly its failures (a completed episode ends once per episode length of flight), so a
/// single update's mean says little.
pub fn window_mean(series: &[(u64, f64)], k: usize, from_end: bool) -> f64 {
    let w = if from_end {
        &series[series.len().saturating_sub(k)..]
    } else {
        &series[..k.min(series.len())]
    };
    if w.is_empty() {
        return f64::NAN;
    }
    w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64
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

/// Set while [`train_with`] builds the network, environments and transport, cleared when its
/// loop starts: a signal handler exits at once during initialisation (nothing to save yet)
/// instead of waiting for an update that is minutes away.
pub static INITIALISING: AtomicBool = AtomicBool::new(true);

/// The seed of this session's environment streams: each resume draws fresh ones, so a resumed
/// run does not replay episodes.
fn session_seed(cfg: &TrainConfig, state: &TrainState) -> u64 {
    cfg.seed ^ state.resumes.wrapping_mul(0x9E37_79B9_7F4A_7C15)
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
        seed: session_seed(cfg, state),
        config_hash: hash.to_owned(),
        learner,
        policy: cfg.policy.clone(),
    })
}

/// The transport's counters of this session added to those of earlier sessions.
fn cumulative(
    prior: &BTreeMap<String, f64>,
    source: &mut dyn ChunkSource,
) -> BTreeMap<String, f64> {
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

/// The network, from scratch or from `resume` (which must fit the configuration), and the
/// training state to continue from.
fn build_learner(
    cfg: &TrainConfig,
    layout: &roverfly_common::env::ObsLayout,
    hash: &str,
    resume: Option<Checkpoint>,
) -> Result<(Ppo, TrainState)> {
    let mut ppo_cfg = cfg.ppo.clone();
    if let (PrecisionSetting::Auto, Some(ck)) = (ppo_cfg.precision, &resume) {
        // `auto` continues a run in the arithmetic its checkpoint was trained in.
        ppo_cfg.precision = match ck.snapshot.precision {
            Precision::F32 => PrecisionSetting::F32,
            Precision::Bf16 => PrecisionSetting::Bf16,
        };
        if ppo_cfg.precision.resolve(ppo_cfg.backend) != cfg.ppo.precision.resolve(cfg.ppo.backend)
        {
            info!(
                "ppo.precision = \"auto\": continuing in {}, the checkpoint's arithmetic",
                ck.snapshot.precision.name()
            );
        }
    }
    let mut ppo = Ppo::new(ppo_cfg, &cfg.policy, layout, cfg.seed, hash)
        .map_err(|e| anyhow!("cannot build the network: {e}"))?;
    let mut demo_digest = None;
    if let Some(dc) = &cfg.ppo.demonstrations {
        let files = dc.files();
        let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
        let file = names.join(", ");
        if let Some(missing) = files.iter().find(|f| !f.exists()) {
            let field = if *missing == dc.file {
                "ppo.demonstrations.file"
            } else {
                "ppo.demonstrations.more_files"
            };
            let cwd = std::env::current_dir()
                .map(|d| d.display().to_string())
                .unwrap_or_else(|_| "?".to_owned());
            let hint = if missing.starts_with("docs/results/study/demos") {
                ". The default configuration imitates files committed in the repository \
                 under docs/results/study/demos/: run from the repository root, or train \
                 without behaviour cloning from configs/ppo.toml"
            } else {
                ""
            };
            bail!(
                "{field}: {} does not exist (relative paths are taken from the working \
                 directory, {cwd}){hint}",
                missing.display()
            );
        }
        // Each file is cut to the policy's history as it is read, so files recorded with
        // different histories (each at least the policy's) are imitated together.
        let (d, recorded) = roverfly_common::policy::Demonstrations::read_joined_for_env(
            &files,
            roverfly_common::policy::MAX_DEMONSTRATION_BYTES,
            &cfg.env,
        )
        .map_err(|e| match e {
            // Rows that read but do not fit this run: say what they fix and the ways out.
            roverfly_common::policy::DemonstrationError::Mismatch(_) => anyhow!(
                "ppo.demonstrations.file {file}: {e} (the rows fix the observation layout, \
                 [env.action] and [env.observation], except that rows recorded with a longer \
                 history serve a shorter one: to change the rest, train without behaviour \
                 cloning from configs/ppo.toml, or record rows under the new settings with \
                 `roverfly-eval recover --demonstrations`)"
            ),
            // A file that cannot be read, or is no demonstration file: the error says which.
            _ => anyhow!("ppo.demonstrations.file {file}: {e}"),
        })?;
        let cut: Vec<String> = files
            .iter()
            .zip(&recorded)
            .filter(|(_, &h)| h != d.layout().history)
            .map(|(f, h)| format!("{} (H {h})", f.display()))
            .collect();
        if !cut.is_empty() {
            info!(
                "ppo.demonstrations: rows recorded with a longer history, cut to the policy's \
                 H {} (the newest rows of each history block): {}",
                d.layout().history,
                cut.join(", ")
            );
        }
        let digest = d
            .digest()
            .map_err(|e| anyhow!("ppo.demonstrations.file {file}: {e}"))?;
        let held = resume.as_ref().and_then(|ck| {
            let digest = ck.state.demonstrations_digest.as_ref()?;
            // A checkpoint from before `more_files` recorded no names: it read `file` alone.
            let names = if ck.state.demonstrations_files.is_empty() {
                vec![dc.file.display().to_string()]
            } else {
                ck.state.demonstrations_files.clone()
            };
            Some((digest, names))
        });
        if let Some((held, held_names)) = held.filter(|(held, _)| **held != digest) {
            if held_names == names {
                bail!(
                    "ppo.demonstrations.file {file} changed since the run started: it held \
                     demonstrations with SHA-256 {held}, it now holds {digest} (to imitate \
                     other rows from here on, name their files: a new file or \
                     ppo.demonstrations.more_files)"
                );
            }
            warn!(
                "ppo.demonstrations: the resumed run imitated {} (SHA-256 {held}); from here on \
                 it imitates {file} (SHA-256 {digest})",
                held_names.join(", ")
            );
        }
        let rows = d.rows();
        ppo.set_demonstrations(d)
            .map_err(|e| anyhow!("ppo.demonstrations.file {file}: {e}"))?;
        info!(
            "behaviour cloning toward {rows} demonstration rows from {file} (coef {}, {:?}{}, \
             SHA-256 {digest})",
            dc.coef,
            dc.schedule,
            if dc.action_weights.is_empty() {
                String::new()
            } else {
                format!(", action weights {:?}", dc.action_weights)
            }
        );
        demo_digest = Some((digest, names));
    }
    if let Some(file) = &cfg.env.training.backplay_file {
        // Read here once to refuse a file that does not fit before anything starts (every
        // process that runs environments reads and checks it again).
        let hint = if file.starts_with("docs/results/study/demos") {
            ". The default configuration starts training episodes from flights committed in \
             the repository under docs/results/study/demos/: run from the repository root, or \
             train without backplay from configs/ppo.toml"
        } else {
            ""
        };
        let b = roverfly_common::env::Backplay::for_env(&cfg.env)
            .map_err(|e| anyhow!("env.training.backplay_file: {e}{hint}"))?
            .with_context(|| format!("env.training.backplay_file {file}: not read"))?;
        let from = match cfg.env.training.backplay_after_updates {
            Some(u) if u > 0 => {
                // The run updates while its env steps are short of the total; its last batch
                // is flown by the policy of the update before the last.
                let updates = cfg
                    .total_env_steps
                    .div_ceil(cfg.batch_steps().max(1) as u64);
                if u >= updates {
                    warn!(
                        "env.training.backplay_after_updates = {u}: the run's last batch is \
                         flown by the policy of update {} ({} env steps in all), so no \
                         training episode will backplay",
                        updates.saturating_sub(1),
                        cfg.total_env_steps
                    );
                }
                format!(" from update {u} on")
            }
            _ => String::new(),
        };
        info!(
            "backplay: {} of the training episodes{from} start along {} recorded flights ({} \
             steps) from {file} (SHA-256 {})",
            cfg.env.training.backplay_fraction.unwrap_or(0.0),
            b.len(),
            b.steps(),
            b.digest()
        );
    }
    let Some(ck) = resume else {
        let mut state = TrainState::fresh(RngState::of(ppo.rng()), hash);
        state.record_demonstrations(demo_digest);
        return Ok((ppo, state));
    };
    if ck.snapshot.layout != *layout {
        bail!(
            "checkpoint observation layout {} does not match the configured environment's {}",
            ck.snapshot.layout,
            layout
        );
    }
    // The exploration settings are named, with the value that resumes; the rest of [policy]
    // is the network's shape.
    let (trained, configured) = (&ck.snapshot.policy, &cfg.policy);
    for (field, held, asked) in [
        (
            "exploration_correlation",
            trained.exploration_correlation.to_string(),
            configured.exploration_correlation.to_string(),
        ),
        (
            "observe_mean_action",
            trained.observe_mean_action.to_string(),
            configured.observe_mean_action.to_string(),
        ),
    ] {
        if held != asked {
            bail!(
                "the checkpoint was trained with policy.{field} = {held}, the configuration has \
                 {asked}: a resumed run keeps its checkpoint's (--set policy.{field}={held})"
            );
        }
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
    let mut state = ck.state;
    state.resumes += 1;
    state.record_demonstrations(demo_digest);
    Ok((ppo, state))
}

/// The link `transport` names, with the first snapshot on it.
fn open_link(
    cfg: &TrainConfig,
    transport: &Transport,
    state: &TrainState,
    hash: &str,
    ppo: &Ppo,
) -> Result<Link> {
    let serving = || -> Result<Serving<'_>> {
        let learner = incarnation_id();
        Ok(Serving {
            cfg,
            info: run_info(cfg, state, hash, learner)?,
            learner,
        })
    };
    let first = Arc::new(ppo.snapshot()?);
    match transport {
        Transport::Local => Link::local(
            cfg,
            &Arc::new(cfg.env.clone()),
            session_seed(cfg, state),
            state.resumes,
            first,
            None,
        ),
        Transport::LocalPublished(net_cfg) => Link::local(
            cfg,
            &Arc::new(cfg.env.clone()),
            session_seed(cfg, state),
            state.resumes,
            first,
            Some((net_cfg, serving()?)),
        ),
        Transport::Zenoh(net_cfg) => Link::zenoh(net_cfg, serving()?, first),
    }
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
    let _span = info_span!("learner", run = %cfg.run_name).entered();
    let config_toml = cfg.to_toml()?;
    let hash = cfg.hash();
    let eval_env_cfg = Arc::new(cfg.eval_env()?);
    let layout = cfg.env.layout();
    cfg.check_resources(&layout, matches!(transport, Transport::Zenoh(_)))?;
    let resumed = resume.is_some();
    let (mut ppo, mut state) = build_learner(cfg, &layout, &hash, resume)?;
    // The transport too (the signing key, the TLS files, the Zenoh session) before anything
    // in the run folder changes.
    let mut link = open_link(cfg, transport, &state, &hash, &ppo)?;
    // Only now that a resume's checkpoint is known to fit and the link is up: a refused
    // `--resume --set …` leaves the run's config.toml and metrics.csv as they were. Written
    // atomically (temporary file, then rename). A run refused before this point (a bad
    // demonstration file, a resources bound) leaves no folder behind.
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("cannot create run folder {}", run_dir.display()))?;
    let tmp = run_dir.join("config.toml.tmp");
    std::fs::write(&tmp, &config_toml)
        .and_then(|()| std::fs::rename(&tmp, run_dir.join("config.toml")))
        .with_context(|| format!("cannot write {}/config.toml", run_dir.display()))?;

    let stale = checkpoint::remove_stale(run_dir)?;
    if stale > 0 {
        warn!("removed {stale} unfinished checkpoint write(s) (*.tmp) left by a crash");
    }
    let (mut metrics, removed) = Metrics::open_at(run_dir, resumed.then_some(state.env_steps))
        .with_context(|| format!("cannot open metrics in {}", run_dir.display()))?;
    if removed > 0 {
        info!(
            "resuming at env step {}: removed {removed} metrics.csv row(s) written after that \
             checkpoint (their updates are redone)",
            state.env_steps
        );
    }
    // Counters of earlier sessions, which this session's add to.
    let prior_counters = state.wire_counters.clone();
    let prior_dropped = state.dropped_chunks;

    let mut view = ProgressView::new(progress, cfg.total_env_steps, state.env_steps);
    let mut assembler = BatchAssembler::new(
        Admission::for_layout(&layout, cfg.rollout.max_policy_lag),
        cfg.batch_steps(),
    );
    let mut periodic_eval = PeriodicEval::new(cfg.eval.clone(), eval_env_cfg, run_dir);
    let mut checkpointer =
        Checkpointer::new(cfg.checkpoint.clone(), run_dir, config_toml, state.update);
    let start = Instant::now();
    let wall0 = state.wall_seconds;
    let steps0 = state.env_steps;
    let mut summary = RunSummary {
        run_dir: run_dir.to_path_buf(),
        ..RunSummary::default()
    };
    let mut by_actor: BTreeMap<u32, u64> = BTreeMap::new();
    INITIALISING.store(false, Ordering::Relaxed);
    let result: Result<()> = (|| {
        while state.env_steps < cfg.total_env_steps {
            if stop.load(Ordering::Relaxed) {
                summary.interrupted = true;
                break;
            }
            // A batch of `batch_steps` env steps from whichever actors deliver, none older
            // than max_policy_lag versions (local mode: one chunk from every actor thread).
            let Some(batch) =
                assembler.assemble(&mut link, ppo.version, stop, &mut metrics, state.env_steps)?
            else {
                summary.interrupted = true;
                break;
            };
            let t_update = Instant::now();
            let st = ppo
                .update(
                    &batch.chunks,
                    state.env_steps as f64 / cfg.total_env_steps as f64,
                )
                .map_err(|e| anyhow!("PPO update failed: {e}"))?;
            let update_seconds = t_update.elapsed().as_secs_f64();
            state.env_steps += batch.env_steps();
            state.update = ppo.version;
            let t_publish = Instant::now();
            link.publish(ppo.snapshot()?)?;
            let publish_seconds = t_publish.elapsed().as_secs_f64();
            for c in &batch.chunks {
                *by_actor.entry(c.actor).or_default() += 1;
            }
            let eps: Vec<EpisodeStats> = batch
                .chunks
                .iter()
                .flat_map(|c| c.episodes.clone())
                .collect();
            state.episodes += eps.len() as u64;
            let sps = (state.env_steps - steps0) as f64 / start.elapsed().as_secs_f64().max(1e-9);
            if let Some((ret, _, rmse)) = episode_means(&eps) {
                summary.returns.push((state.env_steps, ret));
                summary.rmse.push((state.env_steps, rmse));
            }
            if state.update.is_multiple_of(cfg.log.every_updates) {
                UpdateRecord {
                    env_steps: state.env_steps,
                    stats: &st,
                    episodes: &eps,
                    sps,
                    lags: &batch.lags,
                    dropped: prior_dropped + assembler.dropped,
                    wait_seconds: batch.wait_seconds,
                    update_seconds,
                    publish_seconds,
                    counters: cumulative(&prior_counters, link.source()),
                    actors: link.actors(),
                    actor_tokens: link.actor_tokens(),
                    imitating: cfg.ppo.demonstrations.is_some(),
                }
                .write(&mut metrics)
                .context("cannot write metrics")?;
            }
            link.publish_progress(&LearnerProgress {
                version: state.update,
                env_steps: state.env_steps,
                sps,
                episodes: state.episodes,
                chunks_by_actor: by_actor.clone(),
            });
            // The progress line's return and RMSE: over the last 20 updates that finished an
            // episode.
            let (ret, rmse) = (
                window_mean(&summary.returns, 20, true),
                window_mean(&summary.rmse, 20, true),
            );
            view.update(state.env_steps, state.update, sps, ret, rmse);
            if let Some(e) = periodic_eval.after_update(
                || Ok(ppo.snapshot()?),
                state.update,
                state.env_steps,
                || wall0 + start.elapsed().as_secs_f64(),
                &mut metrics,
            )? {
                summary
                    .evals
                    .push((state.env_steps, e.mean_rmse, e.failures, e.episodes));
            }
            state.wall_seconds = wall0 + start.elapsed().as_secs_f64();
            state.wire_counters = cumulative(&prior_counters, link.source());
            state.dropped_chunks = prior_dropped + assembler.dropped;
            checkpointer.after_update(&ppo, &mut state)?;
        }
        Ok(())
    })();

    // Always: stop the actors, write the final checkpoint, the plot.
    state.wire_counters = cumulative(&prior_counters, link.source());
    state.dropped_chunks = prior_dropped + assembler.dropped;
    link.shutdown();
    view.finish();
    state.wall_seconds = wall0 + start.elapsed().as_secs_f64();
    if state.update > 0 {
        checkpointer.write(&ppo, &mut state)?;
    }
    metrics.flush().context("cannot flush metrics")?;
    if let Err(e) = plot::learning_curve(run_dir) {
        warn!("could not draw the learning curve: {e}");
    }
    result?;
    summary.updates = state.update;
    summary.env_steps = state.env_steps;
    summary.session_seconds = start.elapsed().as_secs_f64();
    Ok(summary)
}
