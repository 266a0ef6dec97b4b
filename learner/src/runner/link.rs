//! The learner's link to its actors, made of the transport traits: one chunk source, the
//! weight sinks snapshots go to, the membership the source reports, and, in local mode, the
//! actor threads the runner started. A new transport is one more way to build a [`Link`].

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{bail, Context, Result};
use roverfly_common::env::{EnvConfig, VecEnv};
use roverfly_common::net::{self, NetConfig, Role, ZenohWeightSink};
use roverfly_common::policy::PolicySnapshot;
use roverfly_common::rollout::{RolloutError, RolloutWorker};
use roverfly_common::transport::{self, ActorEvent, ChunkSource, WeightSink};
use roverfly_common::wire::{LearnerProgress, RunInfo, TrajectoryChunk};
use tracing::{info, warn};

use crate::config::TrainConfig;

/// Join and loss lines a learner logs before it only counts them.
const MEMBERSHIP_LOG_LINES: u32 = 64;

/// What the learner knows of its actors from the transport's join and loss events.
#[derive(Debug, Default)]
pub(crate) struct Membership {
    /// Live actor incarnations (a liveliness token each).
    live: BTreeSet<(u32, u64)>,
    /// Actor ids seen at least once.
    seen: BTreeSet<u32>,
    /// Actor incarnations seen (bounded; cleared when full).
    seen_incarnations: BTreeSet<(u32, u64)>,
    /// Actor incarnations that delivered a usable chunk to this learner.
    delivered: BTreeSet<(u32, u64)>,
    /// Join and loss lines still to log.
    log_budget: u32,
}

impl Membership {
    fn new() -> Self {
        Self {
            log_budget: MEMBERSHIP_LOG_LINES,
            ..Self::default()
        }
    }

    /// Applies `events`: logs joins and losses, and discards the `pending` chunks of lost
    /// actor incarnations (each counted as refused, `lost_actor`, by `source`).
    fn apply(
        &mut self,
        events: Vec<ActorEvent>,
        pending: &mut Vec<TrajectoryChunk>,
        source: &mut dyn ChunkSource,
    ) {
        for e in events {
            let say = self.log_budget > 0;
            if say {
                self.log_budget -= 1;
                if self.log_budget == 0 {
                    warn!(
                        "many actor joins and losses: further ones are only counted \
                         (charts/actor_tokens, charts/actors)"
                    );
                }
            }
            match e {
                ActorEvent::Joined { actor, incarnation } => {
                    if self.live.contains(&(actor, incarnation)) {
                        continue;
                    }
                    if !say {
                        self.seen.insert(actor);
                    } else if self.seen.insert(actor) {
                        info!("actor {actor} joined (incarnation {incarnation})");
                    } else {
                        info!(
                            "actor {actor} rejoined (incarnation {incarnation}{})",
                            if self.seen_incarnations.contains(&(actor, incarnation)) {
                                ", the same process after a link loss"
                            } else {
                                ", a restarted process"
                            }
                        );
                    }
                    if self.seen_incarnations.len() >= 4096 {
                        self.seen_incarnations.clear();
                    }
                    self.seen_incarnations.insert((actor, incarnation));
                    self.live.insert((actor, incarnation));
                }
                ActorEvent::Lost { actor, incarnation } => {
                    self.live.remove(&(actor, incarnation));
                    let before = pending.len();
                    pending.retain(|c| (c.actor, c.incarnation) != (actor, incarnation));
                    let discarded = before - pending.len();
                    for _ in 0..discarded {
                        source.reject("lost_actor");
                    }
                    if say {
                        warn!(
                            "actor {actor} (incarnation {incarnation}) lost; {} actor(s) \
                             left; discarded {discarded} pending chunk(s)",
                            self.live.len()
                        );
                    }
                }
            }
        }
    }
}

/// The actor threads of local mode.
struct ActorThreads {
    handles: Vec<JoinHandle<Result<(), RolloutError>>>,
    stop: Arc<AtomicBool>,
}

impl ActorThreads {
    /// Fails when a thread stopped (they run until told to stop).
    fn check(&mut self) -> Result<()> {
        if let Some(i) = self.handles.iter().position(|h| h.is_finished()) {
            let why = match self.handles.swap_remove(i).join() {
                Ok(Ok(())) => "it returned early".to_owned(),
                Ok(Err(e)) => e.to_string(),
                Err(_) => "it panicked".to_owned(),
            };
            bail!("an actor thread stopped: {why}");
        }
        Ok(())
    }

    fn join(self) {
        self.stop.store(true, Ordering::Relaxed);
        for h in self.handles {
            match h.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => warn!("actor stopped with an error: {e}"),
                Err(_) => warn!("an actor thread panicked"),
            }
        }
    }
}

/// Where the chunks come from and the weights go.
pub(crate) struct Link {
    source: Box<dyn ChunkSource>,
    sinks: Vec<Box<dyn WeightSink>>,
    membership: Option<Membership>,
    threads: Option<ActorThreads>,
    /// The Zenoh session the source and sinks use, if any (kept open while they are).
    _session: Option<zenoh::Session>,
}

/// The run as a learner serves it, for the links that talk to other processes.
pub(crate) struct Serving<'a> {
    pub cfg: &'a TrainConfig,
    pub info: RunInfo,
    pub learner: u64,
}

impl Link {
    /// Local mode: `cfg.rollout.actors` actor threads, started here with environment streams
    /// of `env_seed` and sampling seed `cfg.seed ^ incarnation`, feeding an in-process
    /// transport; `first` is on the board before they start. With `mirror`, the weights and
    /// progress are also served over Zenoh (`roverfly-eval follow`).
    pub(crate) fn local(
        cfg: &TrainConfig,
        env_cfg: &Arc<EnvConfig>,
        env_seed: u64,
        incarnation: u64,
        first: Arc<PolicySnapshot>,
        mirror: Option<(&NetConfig, Serving<'_>)>,
    ) -> Result<Self> {
        let r = &cfg.rollout;
        let (sink, source, mut board, weights) = transport::local(2 * r.actors);
        board.publish(Arc::clone(&first))?;
        let mut sinks: Vec<Box<dyn WeightSink>> = vec![Box::new(board)];
        let mut session = None;
        if let Some((net_cfg, serving)) = mirror {
            let s = net_cfg
                .open(Role::Learner)
                .context("cannot open the learner's Zenoh session")?;
            let mut m = net::weight_board(&s, net_cfg, &serving.info, serving.learner)
                .context("cannot set up the learner's Zenoh keys")?;
            warn_unsigned(&m);
            m.publish(first)?;
            let (connect, listen) = net_cfg.endpoints(Role::Learner);
            info!(
                "publishing weights on zenoh ({:?} mode, listen {listen:?}, connect {connect:?}), \
                 keys {}/{}/…",
                net_cfg.mode, net_cfg.prefix, serving.cfg.run_name
            );
            // The Zenoh board first: it publishes before the in-process one, as it always has.
            sinks.insert(0, Box::new(m));
            session = Some(s);
        }
        let stop = Arc::new(AtomicBool::new(false));
        let mut handles: Vec<JoinHandle<Result<(), RolloutError>>> = Vec::new();
        for k in 0..r.actors {
            let env_cfg = Arc::clone(env_cfg);
            let mut sink = sink.clone();
            let mut weights = weights.clone();
            let stop = Arc::clone(&stop);
            let (n, steps) = (r.num_envs as u64, r.steps_per_env);
            // The bounded in-process channel is the backpressure of asynchronous actors.
            let per_version = if r.synchronous { 1 } else { usize::MAX };
            let seed = cfg.seed;
            let h = std::thread::Builder::new()
                .name(format!("actor-{k}"))
                .spawn(move || -> Result<(), RolloutError> {
                    let ku = k as u64;
                    let envs = VecEnv::with_streams(env_cfg, env_seed, ku * n..(ku + 1) * n, 1)
                        .map_err(|e| RolloutError::Policy(e.to_string()))?;
                    let mut w = RolloutWorker::new(k as u32, incarnation, envs, seed ^ incarnation);
                    match w.run(steps, per_version, None, &mut sink, &mut weights, &stop) {
                        Err(RolloutError::Closed(_)) => Ok(()),
                        other => other,
                    }
                })
                .context("cannot start an actor thread")?;
            handles.push(h);
        }
        Ok(Self {
            source: Box::new(source),
            sinks,
            membership: None,
            threads: Some(ActorThreads { handles, stop }),
            _session: session,
        })
    }

    /// Distributed mode: actor processes anywhere, over Zenoh; `first` is published at once.
    pub(crate) fn zenoh(
        net_cfg: &NetConfig,
        serving: Serving<'_>,
        first: Arc<PolicySnapshot>,
    ) -> Result<Self> {
        let session = net_cfg
            .open(Role::Learner)
            .context("cannot open the learner's Zenoh session")?;
        let (source, mut board) =
            net::learner_link(&session, net_cfg, &serving.info, serving.learner)
                .context("cannot set up the learner's Zenoh keys")?;
        warn_unsigned(&board);
        board.publish(first)?;
        let (connect, listen) = net_cfg.endpoints(Role::Learner);
        info!(
            "learner on zenoh ({:?} mode, listen {listen:?}, connect {connect:?}), keys {}/{}/…",
            net_cfg.mode, net_cfg.prefix, serving.cfg.run_name
        );
        let source: Box<dyn ChunkSource> = Box::new(source);
        let membership = source.tracks_membership().then(Membership::new);
        Ok(Self {
            source,
            sinks: vec![Box::new(board)],
            membership,
            threads: None,
            _session: Some(session),
        })
    }

    /// The chunk source.
    pub(crate) fn source(&mut self) -> &mut dyn ChunkSource {
        self.source.as_mut()
    }

    /// Publishes `snap` to every sink.
    pub(crate) fn publish(&mut self, snap: PolicySnapshot) -> Result<()> {
        let snap = Arc::new(snap);
        for s in &mut self.sinks {
            s.publish(Arc::clone(&snap))?;
        }
        Ok(())
    }

    /// Publishes the learner's progress to every sink.
    pub(crate) fn publish_progress(&mut self, p: &LearnerProgress) {
        for s in &mut self.sinks {
            s.publish_progress(p);
        }
    }

    /// Fails when a local actor thread stopped; applies the transport's join and loss events
    /// (discarding the `pending` chunks of lost actor incarnations).
    pub(crate) fn check(&mut self, pending: &mut Vec<TrajectoryChunk>) -> Result<()> {
        if let Some(t) = &mut self.threads {
            t.check()?;
        }
        if let Some(m) = &mut self.membership {
            let events = self.source.take_events();
            m.apply(events, pending, self.source.as_mut());
        }
        Ok(())
    }

    /// Live actor incarnations that have delivered a usable chunk (a liveliness token alone
    /// is only a claim); `None` where the transport reports no membership.
    pub(crate) fn actors(&self) -> Option<usize> {
        self.membership
            .as_ref()
            .map(|m| m.live.intersection(&m.delivered).count())
    }

    /// Live liveliness tokens of actors.
    pub(crate) fn actor_tokens(&self) -> Option<usize> {
        self.membership.as_ref().map(|m| m.live.len())
    }

    /// Notes that `c`'s actor incarnation delivered a usable chunk.
    pub(crate) fn delivered(&mut self, c: &TrajectoryChunk) {
        if let Some(m) = &mut self.membership {
            m.delivered.insert((c.actor, c.incarnation));
        }
    }

    /// Stops and joins the local actor threads (after closing the chunk source, so none
    /// stays blocked on a full queue).
    pub(crate) fn shutdown(self) {
        let Self {
            source,
            sinks,
            threads,
            _session,
            ..
        } = self;
        if let Some(t) = threads {
            t.stop.store(true, Ordering::Relaxed);
            drop(source);
            t.join();
        }
        drop(sinks);
    }
}

fn warn_unsigned(board: &ZenohWeightSink) {
    if !board.signed() {
        warn!(
            "net.signing_key is not set: weights and run info go out unsigned, and anyone who \
             reaches the network can publish weights to the actors (`roverfly-learner --keygen`)"
        );
    }
}
