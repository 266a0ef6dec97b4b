//! The evaluation episode runner: fixed episodes (seed, stream, pinned draws) flown with a
//! deterministic policy in batches over worker threads, recording what the metrics need. The
//! evaluator's suites and the learner's periodic evaluation both fly through it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_env::{Env, EnvConfig, EpisodeOverrides, EpisodeStats};
use roverfly_policy::{ActingPolicy, PolicySnapshot};

/// A deterministic policy over batches of raw observations.
pub trait EvalPolicy: Send {
    /// Writes the actions `[n, action_dim]` for `n` observations `[n, obs_dim]` into `out`.
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> Result<()>;
}

/// Makes a fresh policy instance (one per worker thread).
pub type PolicyFactory = Arc<dyn Fn() -> Result<Box<dyn EvalPolicy>> + Send + Sync>;

/// A snapshot's deterministic policy: its frozen normaliser, then the actor's mean.
#[derive(Debug)]
pub struct SnapshotPolicy {
    policy: ActingPolicy,
    rng: ChaCha8Rng,
}

impl SnapshotPolicy {
    /// The deterministic policy of `snapshot`.
    pub fn new(snapshot: &PolicySnapshot) -> Result<Self> {
        Ok(Self {
            policy: ActingPolicy::from_snapshot(snapshot).context("cannot build the policy")?,
            // Never drawn from: the mean action takes no sample.
            rng: ChaCha8Rng::seed_from_u64(0),
        })
    }

    /// A factory of `snapshot`'s deterministic policy, checked once here.
    pub fn factory(snapshot: PolicySnapshot) -> Result<PolicyFactory> {
        Self::new(&snapshot)?;
        let snapshot = Arc::new(snapshot);
        Ok(Arc::new(move || {
            Ok(Box::new(SnapshotPolicy::new(&snapshot)?) as Box<dyn EvalPolicy>)
        }))
    }
}

impl EvalPolicy for SnapshotPolicy {
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> Result<()> {
        let o = self
            .policy
            .act(obs, n, true, &mut self.rng)
            .map_err(|e| anyhow::anyhow!("policy forward: {e}"))?;
        out.clear();
        out.extend_from_slice(&o.actions);
        Ok(())
    }
}

/// One evaluation episode: environment, generator stream and pinned draws.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    /// The environment.
    pub env: Arc<EnvConfig>,
    /// Generator seed.
    pub seed: u64,
    /// Stream of the seed (the episode's identity together with the seed).
    pub stream: u64,
    /// Pinned payload mass and cable length.
    pub overrides: EpisodeOverrides,
    /// Keep the payload and reference positions of every step.
    pub trace: bool,
    /// Batches never mix groups (a suite is a group), so a group's results do not depend on
    /// the other groups run with it.
    pub group: usize,
}

/// Positions over an episode (sample 0 is the initial state).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Trace {
    /// Sample spacing, s.
    pub dt: f64,
    /// Payload position x_P, m.
    pub payload: Vec<[f64; 3]>,
    /// Reference x_P^d, m.
    pub reference: Vec<[f64; 3]>,
}

/// What one episode produced.
#[derive(Debug, Clone)]
pub struct EpisodeResult {
    /// The environment's summary (RMSE, end, return, m_P, l).
    pub stats: EpisodeStats,
    /// ‖x_P − x_P^d‖ at every sample (sample 0 is the initial state), m.
    pub error: Vec<f64>,
    /// Per-axis payload error at every sample, m.
    pub error_axes: Vec<[f64; 3]>,
    /// The quadrotor's body-rate norm ‖Ω‖ at every sample, rad/s: how hard it wobbles.
    pub body_rate: Vec<f64>,
    /// ‖a_k − a_{k−1}‖ of the policy's raw actions at every step k ≥ 1 (one fewer than the
    /// steps flown): how much the commands chatter.
    pub action_change: Vec<f64>,
    /// Positions, when asked for.
    pub trace: Option<Trace>,
    /// The episode's seed and stream.
    pub seed: u64,
    /// Stream.
    pub stream: u64,
    /// Gravity of the episode, m/s² (for T_n).
    pub gravity: f64,
}

/// How the runner splits the episodes: batches of up to `batch` consecutive episodes of one
/// group, each flown by one thread with one batched forward pass per step, taken by `threads`
/// worker threads.
///
/// A matrix product's rounding can depend on its row count (Candle's f32 path does; the bf16
/// kernels do not), so an episode's actions can depend on how many of its batch-mates are
/// still flying. `fixed_shape` rules that out: every forward pass of a batch then has all the
/// batch's rows, a finished episode's with its last observation (its actions are dropped), at
/// the price of forwarding finished episodes. The evaluator forwards only the running episodes;
/// the learner's periodic evaluation uses the fixed shape (the rows it has always forwarded).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// Worker threads (at least 1).
    pub threads: usize,
    /// Episodes per batch (at least 1).
    pub batch: usize,
    /// Forward every episode of a batch at every step, finished or not.
    pub fixed_shape: bool,
}

impl Schedule {
    /// The evaluator's: batches of [`EVAL_BATCH`] over `threads` threads, running episodes
    /// only.
    pub fn threads(threads: usize) -> Self {
        Self {
            threads,
            batch: EVAL_BATCH,
            fixed_shape: false,
        }
    }
}

/// Episodes stepped together by one thread in the evaluator (one batched policy forward per
/// step).
pub const EVAL_BATCH: usize = 16;

/// Runs `specs` with policies from `factory` as `schedule` says, calling `progress` with the
/// number of episodes done. The results are in `specs` order and are bitwise the same for any
/// thread count.
pub fn run_episodes(
    factory: &PolicyFactory,
    specs: &[EpisodeSpec],
    schedule: Schedule,
    progress: &(dyn Fn(usize) + Sync),
    stop: &AtomicBool,
) -> Result<Vec<EpisodeResult>> {
    if specs.is_empty() {
        return Ok(Vec::new());
    }
    anyhow::ensure!(
        schedule.batch > 0,
        "the episode batch must hold at least one episode"
    );
    // Fixed batches of consecutive episodes of one group, taken by the threads from a shared
    // counter: the batches (and so every floating-point operation) are the same for any
    // thread count.
    let mut batches: Vec<&[EpisodeSpec]> = Vec::new();
    let mut start = 0;
    while start < specs.len() {
        let g = specs[start].group;
        let end = specs[start..]
            .iter()
            .position(|s| s.group != g)
            .map_or(specs.len(), |k| start + k);
        batches.extend(specs[start..end].chunks(schedule.batch));
        start = end;
    }
    let threads = schedule.threads.clamp(1, batches.len());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Result<Vec<Done>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<Vec<Done>> {
                    let mut policy = factory()?;
                    let mut done = Vec::new();
                    loop {
                        let b = next.fetch_add(1, Ordering::Relaxed);
                        let Some(batch) = batches.get(b) else {
                            return Ok(done);
                        };
                        done.push((
                            b,
                            run_batch(
                                policy.as_mut(),
                                batch,
                                schedule.fixed_shape,
                                progress,
                                stop,
                            )?,
                        ));
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation thread panicked")))
            })
            .collect()
    });
    let mut out: Vec<Option<Vec<EpisodeResult>>> = vec![None; batches.len()];
    for r in results {
        for (b, e) in r? {
            out[b] = Some(e);
        }
    }
    let mut all = Vec::with_capacity(specs.len());
    for (b, e) in out.into_iter().enumerate() {
        all.extend(e.with_context(|| format!("batch {b} produced no result"))?);
    }
    Ok(all)
}

/// A finished batch: its index and its episodes.
type Done = (usize, Vec<EpisodeResult>);

struct Live {
    env: Env,
    obs: Vec<f32>,
    result: Option<EpisodeStats>,
    error: Vec<f64>,
    axes: Vec<[f64; 3]>,
    body_rate: Vec<f64>,
    action_change: Vec<f64>,
    last_action: Vec<f32>,
    trace: Option<Trace>,
}

impl Live {
    fn record(&mut self) {
        let e = self.env.payload_error();
        self.error.push(e.norm());
        self.axes.push([e.x, e.y, e.z]);
        self.body_rate
            .push(self.env.sim().state().omega_body.norm());
        if let Some(t) = &mut self.trace {
            let p = self.env.sim().state().payload_pos_world;
            let r = self.env.current_reference().x_p;
            t.payload.push([p.x, p.y, p.z]);
            t.reference.push([r.x, r.y, r.z]);
        }
    }
}

fn run_batch(
    policy: &mut dyn EvalPolicy,
    batch: &[EpisodeSpec],
    fixed_shape: bool,
    progress: &(dyn Fn(usize) + Sync),
    stop: &AtomicBool,
) -> Result<Vec<EpisodeResult>> {
    let mut live = Vec::with_capacity(batch.len());
    for s in batch {
        let mut env = Env::new(Arc::clone(&s.env), s.seed, s.stream)
            .context("invalid evaluation environment")?;
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset_with(&s.overrides, &mut obs)?;
        let cap = s.env.episode_steps as usize + 1;
        let mut l = Live {
            obs,
            result: None,
            error: Vec::with_capacity(cap),
            axes: Vec::with_capacity(cap),
            body_rate: Vec::with_capacity(cap),
            action_change: Vec::with_capacity(cap),
            last_action: Vec::new(),
            trace: s.trace.then(|| Trace {
                dt: s.env.policy_dt(),
                ..Trace::default()
            }),
            env,
        };
        l.record();
        live.push(l);
    }
    let act_dim = live.first().map_or(0, |l| l.env.action_dim());
    let mut obs = Vec::new();
    let mut actions = Vec::new();
    let all: Vec<usize> = (0..live.len()).collect();
    let mut active = all.clone();
    while !active.is_empty() {
        if stop.load(Ordering::Relaxed) {
            anyhow::bail!("interrupted");
        }
        // The rows of this step's forward pass: the running episodes, or with a fixed shape
        // every episode of the batch (a finished one with its last observation).
        let rows: &[usize] = if fixed_shape { &all } else { &active };
        obs.clear();
        for &i in rows {
            obs.extend_from_slice(&live[i].obs);
        }
        policy.act(&obs, rows.len(), &mut actions)?;
        anyhow::ensure!(
            actions.len() == rows.len() * act_dim,
            "the policy returned {} values for {} actions of {act_dim}",
            actions.len(),
            rows.len()
        );
        for (k, &i) in rows.iter().enumerate() {
            let l = &mut live[i];
            if l.result.is_some() {
                continue;
            }
            let a = &actions[k * act_dim..(k + 1) * act_dim];
            if !l.last_action.is_empty() {
                let d2: f64 = a
                    .iter()
                    .zip(&l.last_action)
                    .map(|(x, y)| f64::from(x - y).powi(2))
                    .sum();
                l.action_change.push(d2.sqrt());
            }
            l.last_action.clear();
            l.last_action.extend_from_slice(a);
            let mut o = std::mem::take(&mut l.obs);
            let step = l.env.step(a, &mut o)?;
            l.obs = o;
            l.record();
            if let Some(f) = step.finished {
                l.result = Some(f);
            }
        }
        let before = active.len();
        active.retain(|&i| live[i].result.is_none());
        if active.len() < before {
            progress(before - active.len());
        }
    }
    live.into_iter()
        .zip(batch)
        .map(|(l, s)| {
            let gravity = l.env.episode().params.gravity;
            let stats = l.result.context("an episode did not finish")?;
            Ok(EpisodeResult {
                stats,
                error: l.error,
                error_axes: l.axes,
                body_rate: l.body_rate,
                action_change: l.action_change,
                trace: l.trace,
                seed: s.seed,
                stream: s.stream,
                gravity,
            })
        })
        .collect()
}
