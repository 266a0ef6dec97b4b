//! The paper's evaluation protocol ("Tasks and Evaluation Protocol" and the results
//! sections): tracking at the two ends of the payload domain, with and without impulse
//! disturbances; hover stabilisation (settling time, T_s/T_n, steady-state error); the
//! (m_P, l) grid; failure statistics.
//!
//! Every episode is stream `s` of one seed; each suite takes the next block of streams, and
//! the report lists the blocks, so any figure can be rerun episode by episode.

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use roverfly_common::env::{EnvConfig, EpisodeEnd, EpisodeOverrides, TaskKind};
use serde::Serialize;

use crate::metrics;
use crate::policy::LoadedPolicy;
use roverfly_common::rollout::{run_episodes, EpisodeResult, EpisodeSpec, Schedule, Trace};

/// The paper's settling band ε, m.
pub const SETTLING_EPS: f64 = 0.01;
/// The paper's settling window τ, s.
pub const SETTLING_TAU: f64 = 0.5;
/// The steady-state window, s.
pub const STEADY_WINDOW: f64 = 0.5;

/// A payload condition: pinned mass and cable length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Condition {
    /// Name in files and tables.
    pub name: &'static str,
    /// Payload mass m_P, kg.
    pub mass: f64,
    /// Cable length l, m.
    pub length: f64,
}

/// The paper's two ends of the domain.
pub const CONDITIONS: [Condition; 2] = [
    Condition {
        name: "no_payload",
        mass: 0.0,
        length: 0.0,
    },
    Condition {
        name: "payload",
        mass: 0.2,
        length: 1.0,
    },
];

/// Which suites to run and how large.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProtocolConfig {
    /// Seed of every evaluation episode (streams are allocated per suite).
    pub seed: u64,
    /// Tracking and hover episodes per condition.
    pub episodes: usize,
    /// The suites to run, by name (see [`SUITES`]); each runs once, in the list's order.
    pub suites: Vec<String>,
    /// Grid payload masses, kg.
    pub grid_mass: Vec<f64>,
    /// Grid cable lengths, m.
    pub grid_length: Vec<f64>,
    /// Episodes per grid cell (each of tracking and hover).
    pub grid_episodes: usize,
    /// Length of a hover episode, s.
    pub hover_seconds: f64,
    /// Settling band ε, m (the paper: 0.01).
    pub settling_eps: f64,
    /// Settling window τ, s (the paper: 0.5).
    pub settling_tau: f64,
    /// Length of a tracking episode, s (`None`: the environment's own).
    pub tracking_seconds: Option<f64>,
    /// Episodes with position traces kept for the plots, per condition.
    pub traces: usize,
    /// Worker threads.
    pub threads: usize,
}

impl Default for ProtocolConfig {
    fn default() -> Self {
        Self {
            seed: 9_000_001,
            episodes: 16,
            suites: SUITES.iter().map(|s| s.name().to_owned()).collect(),
            grid_mass: vec![0.0, 0.05, 0.1, 0.15, 0.2],
            grid_length: vec![0.0, 0.25, 0.5, 0.75, 1.0],
            grid_episodes: 4,
            hover_seconds: 10.0,
            settling_eps: SETTLING_EPS,
            settling_tau: SETTLING_TAU,
            tracking_seconds: None,
            traces: 1,
            threads: std::thread::available_parallelism().map_or(1, usize::from),
        }
    }
}

impl ProtocolConfig {
    /// Whether the suite named `name` runs.
    pub fn runs(&self, name: &str) -> bool {
        self.suites.iter().any(|s| s == name)
    }

    /// The selected suites, in [`SUITES`] order.
    fn selected(&self) -> impl Iterator<Item = &'static dyn Suite> + '_ {
        SUITES.iter().copied().filter(|s| self.runs(s.name()))
    }

    /// Episodes the configuration runs (for the progress bar).
    pub fn total_episodes(&self) -> usize {
        self.selected()
            .flat_map(|s| s.groups(self))
            .map(|g| g.episodes)
            .sum()
    }

    /// Refuses empty or out-of-domain settings.
    pub fn validate(&self) -> Result<()> {
        ensure!(!self.suites.is_empty(), "no suite selected");
        for (k, name) in self.suites.iter().enumerate() {
            ensure!(
                suite(name).is_some(),
                "unknown suite `{name}`; the suites are {}",
                suite_names()
            );
            ensure!(
                !self.suites[..k].contains(name),
                "suite `{name}` is selected twice"
            );
        }
        ensure!(
            (1..=MAX_EPISODES).contains(&self.episodes),
            "episodes must be 1 to {MAX_EPISODES}"
        );
        ensure!(
            self.settling_eps > 0.0 && self.settling_tau > 0.0,
            "the settling band and window must be positive"
        );
        ensure!(
            self.hover_seconds >= 2.0 * self.settling_tau,
            "hover_seconds must be at least twice the settling window ({} s)",
            2.0 * self.settling_tau
        );
        if let Some(s) = self.tracking_seconds {
            ensure!(s > 0.0, "tracking_seconds must be positive");
        }
        if self.runs(Grid.name()) {
            ensure!(
                !self.grid_mass.is_empty()
                    && !self.grid_length.is_empty()
                    && self.grid_episodes > 0,
                "the grid needs masses, lengths and episodes"
            );
            for &m in &self.grid_mass {
                ensure!(
                    (0.0..=10.0).contains(&m),
                    "grid payload mass {m} kg is out of range"
                );
            }
            for &l in &self.grid_length {
                ensure!(
                    (0.0..=10.0).contains(&l),
                    "grid cable length {l} m is out of range"
                );
            }
        }
        ensure!(self.threads > 0, "threads must be at least 1");
        Ok(())
    }
}

/// One episode in a table.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRow {
    /// Suite.
    pub suite: String,
    /// Seed.
    pub seed: u64,
    /// Stream.
    pub stream: u64,
    /// m_P, kg.
    pub mass: f64,
    /// l, m.
    pub length: f64,
    /// Policy steps flown.
    pub steps: u32,
    /// How it ended (`truncated` is the time limit: a completed episode).
    pub end: String,
    /// When it ended, s (policy steps flown × the policy step).
    pub end_time: f64,
    /// Return.
    pub episode_return: f64,
    /// Per-axis payload RMSE, m.
    pub rmse_axes: [f64; 3],
    /// Total payload RMSE, m.
    pub rmse: f64,
    /// Settling time T_s, s (hover episodes that settle).
    pub settling_time: Option<f64>,
    /// T_n, s (hover episodes).
    pub natural_period: Option<f64>,
    /// T_s / T_n (hover episodes with a cable that settle).
    pub settling_ratio: Option<f64>,
    /// Steady-state error over the last 0.5 s, m (hover episodes).
    pub steady_state_error: Option<f64>,
    /// Total payload RMSE after the reference's initial hover segment (`task.hover_start`,
    /// where the initial perturbation plays out), m (completed tracking episodes).
    pub rmse_after_start: Option<f64>,
    /// Mean signed payload error x_P − x_P^d per axis over the last 0.5 s, m (completed hover
    /// episodes): a bias where its norm is near e_ss, a swing where it is much smaller.
    pub steady_state_offset: Option<[f64; 3]>,
    /// RMS of the quadrotor's body-rate norm ‖Ω‖ after the start segment, rad/s (completed
    /// episodes): how hard the airframe wobbles while the payload is held or tracked.
    pub body_rate_rms: Option<f64>,
    /// Mean ‖a_k − a_{k−1}‖ of the raw policy actions after the start segment (completed
    /// episodes): how much the commands chatter from one policy step to the next.
    pub action_change: Option<f64>,
}

/// A group of episodes summarised.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Suite name.
    pub suite: String,
    /// m_P, kg.
    pub mass: f64,
    /// l, m.
    pub length: f64,
    /// Seed.
    pub seed: u64,
    /// First stream; the episodes are streams `first_stream ..  first_stream + episodes`.
    pub first_stream: u64,
    /// Episodes.
    pub episodes: usize,
    /// Completed (reached the time limit).
    pub completed: usize,
    /// Early terminations by cause.
    pub failures: BTreeMap<String, usize>,
    /// Mean over all episodes of the per-axis RMSE, m.
    pub rmse_axes: [f64; 3],
    /// Mean over all episodes of the total RMSE, m.
    pub rmse: f64,
    /// Its sample standard deviation, m.
    pub rmse_std: f64,
    /// Mean total RMSE of the completed episodes, m (`None`: none completed).
    pub rmse_completed: Option<f64>,
    /// Largest episode RMSE, m.
    pub rmse_max: f64,
    /// Hover: completed episodes that settled.
    pub settled: Option<usize>,
    /// Hover: mean T_s of the settled episodes, s.
    pub settling_time: Option<f64>,
    /// Hover: T_n, s.
    pub natural_period: Option<f64>,
    /// Hover: mean T_s / T_n of the settled episodes.
    pub settling_ratio: Option<f64>,
    /// Hover: median T_s / T_n of the settled episodes.
    pub settling_ratio_median: Option<f64>,
    /// Hover: mean steady-state error, m.
    pub steady_state_error: Option<f64>,
    /// Tracking: mean over the completed episodes of the RMSE after the initial hover
    /// segment, m.
    pub rmse_after_start: Option<f64>,
    /// Hover: mean norm of the steady-state offset (the part of e_ss that is a bias, not a
    /// swing), m.
    pub steady_state_bias: Option<f64>,
    /// Mean of the episodes' body-rate RMS after the start segment, rad/s.
    pub body_rate_rms: Option<f64>,
    /// Mean of the episodes' mean action change after the start segment.
    pub action_change: Option<f64>,
}

/// An episode's position trace and per-axis error, for plots.
#[derive(Debug, Clone, Serialize)]
pub struct TraceRecord {
    /// Suite.
    pub suite: String,
    /// Stream.
    pub stream: u64,
    /// m_P, kg.
    pub mass: f64,
    /// l, m.
    pub length: f64,
    /// Positions.
    pub trace: Trace,
    /// Per-axis error, m.
    pub error_axes: Vec<[f64; 3]>,
}

/// Everything one policy's evaluation produced.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    /// The settings.
    pub protocol: ProtocolConfig,
    /// Tracking summaries (clean and with impulses).
    pub tracking: Vec<Summary>,
    /// Hover summaries.
    pub hover: Vec<Summary>,
    /// Grid tracking cells.
    pub grid_tracking: Vec<Summary>,
    /// Grid hover cells.
    pub grid_hover: Vec<Summary>,
    /// Every episode.
    pub episodes: Vec<EpisodeRow>,
    /// Traces for the plots.
    #[serde(skip)]
    pub traces: Vec<TraceRecord>,
    /// Early terminations by cause over all episodes.
    pub failures: BTreeMap<String, usize>,
}

/// Most episodes per suite (the stream blocks are this far apart).
pub const MAX_EPISODES: usize = 100_000;

/// The environment a group of episodes flies in, derived from the policy's evaluation
/// environment (see `variants`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flight {
    /// Tracking a reference trajectory, no disturbances.
    Tracking,
    /// Tracking under the impulse disturbances.
    Impulses,
    /// Hover stabilisation from a perturbed start.
    Hover,
}

/// Where a group's summary goes in an [`Evaluation`] (and so in the report and the files).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    /// [`Evaluation::tracking`].
    Tracking,
    /// [`Evaluation::hover`].
    Hover,
    /// [`Evaluation::grid_tracking`].
    GridTracking,
    /// [`Evaluation::grid_hover`].
    GridHover,
}

/// One group of a suite: episodes at one (m_P, l) point on consecutive streams of the
/// evaluation seed, summarised together.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// Name in files and tables, `suite/point`.
    pub name: String,
    /// Its environment.
    pub flight: Flight,
    /// Where its summary goes.
    pub section: Section,
    /// Pinned payload mass m_P, kg.
    pub mass: f64,
    /// Pinned cable length l, m.
    pub length: f64,
    /// First stream; the episodes are streams `first_stream .. first_stream + episodes`.
    pub first_stream: u64,
    /// Episodes.
    pub episodes: usize,
    /// Of them, the first this many keep their position traces (for the plots).
    pub traces: usize,
    /// The payload point's place in the plan: groups are listed by point (the conditions, then
    /// the grid's cells), then by suite.
    pub point: usize,
}

/// An evaluation suite: a named set of groups. Every suite is in [`SUITES`]; adding one is a
/// type implementing this and a line in that list.
pub trait Suite: Sync {
    /// Name on the command line and first part of its groups' names.
    fn name(&self) -> &'static str;
    /// One line for the help and the errors.
    fn about(&self) -> &'static str;
    /// Its groups under `p` (streams fixed per group, so a group's episodes do not depend on
    /// which other suites run).
    fn groups(&self, p: &ProtocolConfig) -> Vec<Group>;
}

/// Every suite, in the order they run.
pub static SUITES: &[&dyn Suite] = &[
    &AtConditions {
        name: "tracking",
        about: "tracking a reference trajectory at the paper's two conditions",
        flight: Flight::Tracking,
        section: Section::Tracking,
        block: Block::Tracking,
        min_traces: 0,
    },
    &AtConditions {
        name: "impulses",
        about: "the same tracking episodes under impulse disturbances",
        flight: Flight::Impulses,
        section: Section::Tracking,
        // The clean tracking suite's streams: the same references and draws, impulses on top.
        block: Block::Tracking,
        min_traces: 0,
    },
    &AtConditions {
        name: "hover",
        about: "hover stabilisation (settling time, T_s/T_n, steady-state error) at the two \
                conditions",
        flight: Flight::Hover,
        section: Section::Hover,
        block: Block::Hover,
        min_traces: 3,
    },
    &Grid,
];

/// The suite named `name`.
pub fn suite(name: &str) -> Option<&'static dyn Suite> {
    SUITES.iter().copied().find(|s| s.name() == name)
}

/// The suites' names, comma-separated.
pub fn suite_names() -> String {
    let names: Vec<&str> = SUITES.iter().map(|s| s.name()).collect();
    names.join(", ")
}

/// A suite flown at each of the paper's [`CONDITIONS`].
#[derive(Debug)]
pub struct AtConditions {
    name: &'static str,
    about: &'static str,
    flight: Flight,
    section: Section,
    block: Block,
    /// Traces kept per condition at least (hover plots show three).
    min_traces: usize,
}

impl Suite for AtConditions {
    fn name(&self) -> &'static str {
        self.name
    }

    fn about(&self) -> &'static str {
        self.about
    }

    fn groups(&self, p: &ProtocolConfig) -> Vec<Group> {
        CONDITIONS
            .iter()
            .enumerate()
            .map(|(ci, c)| Group {
                name: format!("{}/{}", self.name, c.name),
                flight: self.flight,
                section: self.section,
                mass: c.mass,
                length: c.length,
                first_stream: stream_base(self.block, ci),
                episodes: p.episodes,
                traces: p.traces.max(self.min_traces),
                point: ci,
            })
            .collect()
    }
}

/// The (m_P, l) grid: tracking and hover in every cell.
#[derive(Debug)]
pub struct Grid;

impl Suite for Grid {
    fn name(&self) -> &'static str {
        "grid"
    }

    fn about(&self) -> &'static str {
        "tracking and hover over the (m_P, l) grid"
    }

    fn groups(&self, p: &ProtocolConfig) -> Vec<Group> {
        let mut out = Vec::new();
        let cells = p
            .grid_mass
            .iter()
            .flat_map(|&m| p.grid_length.iter().map(move |&l| (m, l)));
        for (k, (m, l)) in cells.enumerate() {
            let cell = grid_cell(m, l);
            for (kind, flight, section, block) in [
                (
                    "grid_tracking",
                    Flight::Tracking,
                    Section::GridTracking,
                    Block::GridTracking,
                ),
                (
                    "grid_hover",
                    Flight::Hover,
                    Section::GridHover,
                    Block::GridHover,
                ),
            ] {
                out.push(Group {
                    name: format!("{kind}/m{m}_l{l}"),
                    flight,
                    section,
                    mass: m,
                    length: l,
                    first_stream: stream_base(block, cell),
                    episodes: p.grid_episodes,
                    traces: 0,
                    point: CONDITIONS.len() + k,
                });
            }
        }
        out
    }
}

#[derive(Debug, Clone, Copy)]
enum Block {
    Tracking,
    Hover,
    GridTracking,
    GridHover,
}

/// First stream of a suite's block of [`MAX_EPISODES`] streams: tracking condition `c` at
/// `c · 10⁵`, hover at `10⁶ + c · 10⁵`, grid tracking cell `k` at `10⁷ + k · 10⁵` and grid hover
/// at `2 · 10¹¹ + k · 10⁵` (cells are below 2²⁰, so the ranges never meet). Impulse tracking
/// shares the clean tracking block (the same references and draws, with impulses on top).
fn stream_base(kind: Block, index: usize) -> u64 {
    let block = MAX_EPISODES as u64;
    let index = index as u64 & 0xF_FFFF;
    match kind {
        Block::Tracking => index * block,
        Block::Hover => 1_000_000 + index * block,
        Block::GridTracking => 10_000_000 + index * block,
        Block::GridHover => 200_000_000_000 + index * block,
    }
}

/// A grid cell's index from its (m_P, l) in units of 1 g and 1 mm (so the same cell gets the
/// same streams in any grid).
fn grid_cell(mass: f64, length: f64) -> usize {
    let g = (mass * 1000.0).round() as usize;
    let mm = (length * 1000.0).round() as usize;
    ((g & 0x3FF) << 10) | (mm & 0x3FF)
}

/// One group's episodes.
pub(crate) struct Batch {
    pub(crate) group: Group,
    pub(crate) specs: Vec<EpisodeSpec>,
}

impl Batch {
    fn hover(&self) -> bool {
        self.group.flight == Flight::Hover
    }
}

fn end_name(e: &EpisodeEnd) -> String {
    match e {
        EpisodeEnd::Truncated => "truncated".to_owned(),
        EpisodeEnd::Terminated(c) => c.name().to_owned(),
    }
}

fn row(
    suite: &str,
    r: &EpisodeResult,
    hover: bool,
    start_seconds: f64,
    dt: f64,
    p: &ProtocolConfig,
) -> EpisodeRow {
    let s = &r.stats;
    // Sample k is the state after k steps; the tracking phase starts after the hover segment.
    let first = (start_seconds / dt).round() as usize + 1;
    let completed = s.end == EpisodeEnd::Truncated;
    let rmse_after_start = r
        .error
        .get(first..)
        .filter(|_| !hover && completed)
        .and_then(metrics::rms);
    // Smoothness over the same samples (hover episodes too: their start segment is where the
    // perturbation plays out). Action change j is between the actions of steps j and j + 1.
    let body_rate_rms = r
        .body_rate
        .get(first..)
        .filter(|_| completed)
        .and_then(metrics::rms);
    let action_change = r
        .action_change
        .get(first - 1..)
        .filter(|_| completed)
        .and_then(|t| metrics::mean_std(t).map(|m| m.0));
    // T_n belongs to the episode; the settling figures only to completed ones (a crash after
    // settling is not a settling).
    let tn =
        Some(metrics::natural_period(s.cable_length, r.gravity)).filter(|t| hover && *t > 1e-9);
    let (ts, ratio, ess, offset) = if hover && s.end == EpisodeEnd::Truncated {
        let ts = metrics::settling_time(&r.error, dt, p.settling_eps, p.settling_tau);
        (
            ts,
            metrics::normalized_settling(ts, s.cable_length, r.gravity),
            metrics::steady_state_error(&r.error, dt, STEADY_WINDOW),
            metrics::steady_state_offset(&r.error_axes, dt, STEADY_WINDOW),
        )
    } else {
        (None, None, None, None)
    };
    EpisodeRow {
        suite: suite.to_owned(),
        seed: r.seed,
        stream: r.stream,
        mass: s.payload_mass,
        length: s.cable_length,
        steps: s.length,
        end: end_name(&s.end),
        end_time: f64::from(s.length) * dt,
        episode_return: s.episode_return,
        rmse_axes: s.payload_rmse_axes,
        rmse: s.payload_rmse,
        settling_time: ts,
        natural_period: tn,
        settling_ratio: ratio,
        steady_state_error: ess,
        rmse_after_start,
        steady_state_offset: offset,
        body_rate_rms,
        action_change,
    }
}

fn summarise(b: &Batch, rows: &[EpisodeRow]) -> Summary {
    let n = rows.len().max(1) as f64;
    let mut failures = BTreeMap::new();
    for r in rows.iter().filter(|r| r.end != "truncated") {
        *failures.entry(r.end.clone()).or_insert(0) += 1;
    }
    let rmse: Vec<f64> = rows.iter().map(|r| r.rmse).collect();
    let completed: Vec<f64> = rows
        .iter()
        .filter(|r| r.end == "truncated")
        .map(|r| r.rmse)
        .collect();
    let mut axes = [0.0; 3];
    for r in rows {
        for (a, x) in axes.iter_mut().zip(r.rmse_axes) {
            *a += x / n;
        }
    }
    let (mean, std) = metrics::mean_std(&rmse).unwrap_or((f64::NAN, f64::NAN));
    let settled: Vec<f64> = rows.iter().filter_map(|r| r.settling_time).collect();
    let ratios: Vec<f64> = rows.iter().filter_map(|r| r.settling_ratio).collect();
    let ess: Vec<f64> = rows.iter().filter_map(|r| r.steady_state_error).collect();
    let after: Vec<f64> = rows.iter().filter_map(|r| r.rmse_after_start).collect();
    let bias: Vec<f64> = rows
        .iter()
        .filter_map(|r| r.steady_state_offset)
        .map(|o| o.iter().map(|x| x * x).sum::<f64>().sqrt())
        .collect();
    let mean_of = |v: &[f64]| metrics::mean_std(v).map(|m| m.0);
    Summary {
        suite: b.group.name.clone(),
        mass: b.group.mass,
        length: b.group.length,
        seed: rows.first().map_or(0, |r| r.seed),
        first_stream: b.group.first_stream,
        episodes: rows.len(),
        completed: completed.len(),
        failures,
        rmse_axes: axes,
        rmse: mean,
        rmse_std: std,
        rmse_completed: mean_of(&completed),
        rmse_max: rmse.iter().copied().fold(0.0, f64::max),
        settled: b.hover().then_some(settled.len()),
        settling_time: mean_of(&settled),
        natural_period: rows.first().and_then(|r| r.natural_period),
        settling_ratio: mean_of(&ratios),
        settling_ratio_median: metrics::median(&ratios),
        steady_state_error: mean_of(&ess),
        rmse_after_start: mean_of(&after),
        steady_state_bias: mean_of(&bias),
        body_rate_rms: mean_of(
            &rows
                .iter()
                .filter_map(|r| r.body_rate_rms)
                .collect::<Vec<_>>(),
        ),
        action_change: mean_of(
            &rows
                .iter()
                .filter_map(|r| r.action_change)
                .collect::<Vec<_>>(),
        ),
    }
}

/// The environments of the [`Flight`]s, derived from the policy's.
struct Variants {
    tracking: Arc<EnvConfig>,
    impulses: Arc<EnvConfig>,
    hover: Arc<EnvConfig>,
}

impl Variants {
    fn of(base: &EnvConfig, p: &ProtocolConfig) -> Result<Self> {
        let dt = base.policy_dt();
        let mut tracking = base.without_training_emphasis();
        tracking.task.kind = TaskKind::Tracking;
        tracking.disturbances.enabled = false;
        if let Some(s) = p.tracking_seconds {
            tracking.episode_steps = (s / dt).round().max(1.0) as u32;
        }
        let mut impulses = tracking.clone();
        impulses.disturbances.enabled = true;
        let mut hover = tracking.clone();
        hover.task.kind = TaskKind::Hover;
        hover.disturbances.enabled = false;
        hover.episode_steps = (p.hover_seconds / dt).round() as u32;
        // The paper's hover protocol perturbs quadrotor and payload together (no cable tilt).
        hover.initial.cable_tilt = 0.0;
        hover.initial.cable_tilt_min = 0.0;
        for e in [&tracking, &impulses, &hover] {
            e.validate()?;
        }
        Ok(Self {
            tracking: Arc::new(tracking),
            impulses: Arc::new(impulses),
            hover: Arc::new(hover),
        })
    }

    fn get(&self, flight: Flight) -> &Arc<EnvConfig> {
        match flight {
            Flight::Tracking => &self.tracking,
            Flight::Impulses => &self.impulses,
            Flight::Hover => &self.hover,
        }
    }
}

/// The selected suites' groups for a policy trained in `base`, each with its episodes, in a
/// fixed order (by payload point, then suite) and on fixed streams.
pub(crate) fn plan(base: &EnvConfig, p: &ProtocolConfig) -> Result<Vec<Batch>> {
    let envs = Variants::of(base, p)?;
    let mut groups: Vec<Group> = p.selected().flat_map(|s| s.groups(p)).collect();
    // Stable: within a point the suites keep their order.
    groups.sort_by_key(|g| g.point);
    Ok(groups
        .into_iter()
        .enumerate()
        .map(|(index, g)| {
            let env = envs.get(g.flight);
            let specs = (0..g.episodes)
                .map(|k| EpisodeSpec {
                    env: Arc::clone(env),
                    seed: p.seed,
                    stream: g.first_stream + k as u64,
                    overrides: EpisodeOverrides {
                        payload_mass: Some(g.mass),
                        cable_length: Some(g.length),
                        trajectory: None,
                    },
                    trace: k < g.traces,
                    group: index,
                })
                .collect();
            Batch { group: g, specs }
        })
        .collect())
}

/// The episode `stream` of group `group` (a suite or grid cell name, as in an evaluation's
/// rows) under the protocol `p` for a policy trained in `base`: what the evaluation flies
/// there, to fly it again.
pub fn episode(
    base: &EnvConfig,
    p: &ProtocolConfig,
    group: &str,
    stream: u64,
) -> Result<EpisodeSpec> {
    plan(base, p)?
        .into_iter()
        .filter(|b| b.group.name == group)
        .flat_map(|b| b.specs)
        .find(|s| s.stream == stream)
        .with_context(|| format!("the protocol has no episode {group} stream {stream}"))
}

/// Runs the protocol for `policy`; `progress` gets the episodes finished.
pub fn evaluate(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    progress: &(dyn Fn(usize) + Sync),
    stop: &AtomicBool,
) -> Result<Evaluation> {
    p.validate()?;
    ensure!(
        !policy.provenance.training_seeds.contains(&p.seed),
        "evaluation seed {} is one the policy trained or was selected with ({:?}); pick another \
         with --seed",
        p.seed,
        policy.provenance.training_seeds
    );
    let batches = plan(&policy.env, p)?;
    // One run over every episode keeps all threads busy until the end.
    let specs: Vec<EpisodeSpec> = batches
        .iter()
        .flat_map(|b| b.specs.iter().cloned())
        .collect();
    let results = run_episodes(
        &policy.factory,
        &specs,
        Schedule::threads(p.threads),
        progress,
        stop,
    )?;
    let dt = policy.env.policy_dt();
    let mut ev = Evaluation {
        protocol: p.clone(),
        tracking: Vec::new(),
        hover: Vec::new(),
        grid_tracking: Vec::new(),
        grid_hover: Vec::new(),
        episodes: Vec::new(),
        traces: Vec::new(),
        failures: BTreeMap::new(),
    };
    let mut it = results.into_iter();
    for b in &batches {
        let rs: Vec<EpisodeResult> = it.by_ref().take(b.specs.len()).collect();
        let start = b.specs.first().map_or(0.0, |s| s.env.task.hover_start);
        let rows: Vec<EpisodeRow> = rs
            .iter()
            .map(|r| row(&b.group.name, r, b.hover(), start, dt, p))
            .collect();
        for (r, spec) in rs.into_iter().zip(&b.specs) {
            if let (true, Some(t)) = (spec.trace, r.trace) {
                ev.traces.push(TraceRecord {
                    suite: b.group.name.clone(),
                    stream: r.stream,
                    mass: r.stats.payload_mass,
                    length: r.stats.cable_length,
                    trace: t,
                    error_axes: r.error_axes,
                });
            }
        }
        let s = summarise(b, &rows);
        for (k, v) in &s.failures {
            *ev.failures.entry(k.clone()).or_insert(0) += v;
        }
        match b.group.section {
            Section::Tracking => ev.tracking.push(s),
            Section::Hover => ev.hover.push(s),
            Section::GridTracking => ev.grid_tracking.push(s),
            Section::GridHover => ev.grid_hover.push(s),
        }
        ev.episodes.extend(rows);
    }
    Ok(ev)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> ProtocolConfig {
        ProtocolConfig {
            episodes: 3,
            grid_mass: vec![0.0, 0.2],
            grid_length: vec![0.5],
            grid_episodes: 2,
            ..ProtocolConfig::default()
        }
    }

    #[test]
    fn suites_have_distinct_names_and_every_name_finds_its_suite() {
        let names: Vec<&str> = SUITES.iter().map(|s| s.name()).collect();
        assert_eq!(names, ["tracking", "impulses", "hover", "grid"]);
        for s in SUITES {
            assert_eq!(suite(s.name()).map(|f| f.name()), Some(s.name()));
            assert!(!s.about().is_empty());
        }
        assert!(suite("bogus").is_none());
        assert_eq!(suite_names(), "tracking, impulses, hover, grid");
    }

    #[test]
    fn the_plan_lists_groups_by_point_then_suite_on_fixed_streams() {
        let p = small();
        let plan = plan(&EnvConfig::default(), &p).expect("plan");
        let names: Vec<&str> = plan.iter().map(|b| b.group.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "tracking/no_payload",
                "impulses/no_payload",
                "hover/no_payload",
                "tracking/payload",
                "impulses/payload",
                "hover/payload",
                "grid_tracking/m0_l0.5",
                "grid_hover/m0_l0.5",
                "grid_tracking/m0.2_l0.5",
                "grid_hover/m0.2_l0.5",
            ]
        );
        assert_eq!(
            p.total_episodes(),
            plan.iter().map(|b| b.specs.len()).sum::<usize>()
        );
        assert_eq!(p.total_episodes(), 6 * 3 + 4 * 2);
        for (k, b) in plan.iter().enumerate() {
            assert_eq!(b.specs.len(), b.group.episodes);
            for (i, s) in b.specs.iter().enumerate() {
                assert_eq!(s.group, k, "{}", b.group.name);
                assert_eq!(s.stream, b.group.first_stream + i as u64);
                assert_eq!(s.overrides.payload_mass, Some(b.group.mass));
                assert_eq!(s.overrides.cable_length, Some(b.group.length));
                assert_eq!(s.trace, i < b.group.traces);
            }
            assert_eq!(
                b.specs[0].env.task.kind,
                match b.group.flight {
                    Flight::Hover => TaskKind::Hover,
                    Flight::Tracking | Flight::Impulses => TaskKind::Tracking,
                }
            );
            assert_eq!(
                b.specs[0].env.disturbances.enabled,
                b.group.flight == Flight::Impulses
            );
        }
        // Only the impulse suite shares streams (with clean tracking, on purpose).
        let mut seen = std::collections::BTreeMap::new();
        for b in &plan {
            for s in &b.specs {
                if let Some(other) = seen.insert(s.stream, b.group.name.clone()) {
                    assert_eq!(
                        other.replace("tracking/", "impulses/"),
                        b.group.name,
                        "stream {}",
                        s.stream
                    );
                }
            }
        }
    }

    #[test]
    fn a_suite_plans_the_same_groups_alone_as_with_the_others() {
        let all = plan(&EnvConfig::default(), &small()).expect("plan");
        for s in SUITES {
            let alone = ProtocolConfig {
                suites: vec![s.name().to_owned()],
                ..small()
            };
            let some = plan(&EnvConfig::default(), &alone).expect("plan");
            assert!(!some.is_empty());
            for b in &some {
                let same = all
                    .iter()
                    .find(|a| a.group.name == b.group.name)
                    .expect("in the full plan");
                let streams = |x: &Batch| x.specs.iter().map(|s| s.stream).collect::<Vec<_>>();
                assert_eq!(streams(same), streams(b));
                assert_eq!(
                    same.group,
                    Group {
                        point: same.group.point,
                        ..b.group.clone()
                    }
                );
            }
        }
    }

    #[test]
    fn refuses_unknown_repeated_and_missing_suites() {
        let with = |names: &[&str]| ProtocolConfig {
            suites: names.iter().map(|s| (*s).to_owned()).collect(),
            ..small()
        };
        let e = with(&["tracking", "hoover"])
            .validate()
            .expect_err("unknown");
        assert!(e.to_string().contains("unknown suite `hoover`"), "{e}");
        let e = with(&["hover", "hover"]).validate().expect_err("twice");
        assert!(e.to_string().contains("`hover` is selected twice"), "{e}");
        let e = with(&[]).validate().expect_err("none");
        assert!(e.to_string().contains("no suite"), "{e}");
        with(&["grid", "tracking"]).validate().expect("valid");
    }
}
