//! Could any controller have saved a failed episode? For every episode the policy loses, a
//! privileged search with the true simulator (the episode's own draws, its exact state, no
//! sensor noise in the decision) looks for a correction that keeps it alive, and the start is
//! described by the quantities that decide it (initial payload error, cable tilt, the time
//! before the first action acts).
//!
//! The search is the cross-entropy method over an additive, piecewise-constant correction δ
//! of the policy's own closed-loop action, `a_t = clip(π(o_t) + δ_⌊(t − t₀)/K⌋, −1, 1)`, over a
//! window from t₀ (the start, or a look-back before a later failure) to a margin past the
//! policy's failure; outside the window the policy flies alone. δ is not bounded (the clip is the action's own), so over the window the searched
//! family contains every open-loop action sequence at the knot resolution, and δ = 0 is the
//! policy itself. A candidate is scored on the window plus a settling span; the best one is then
//! flown to the episode's end. "Recovered" means that the corrected episode completes: a
//! controller that saves it exists (this one). "Not recovered" is evidence, not proof, that none
//! does: the search is finite.
//!
//! Under [`Objective::Track`] the same search asks another question of every episode, failed
//! or not: how low can the payload's error over the start go? The window is the episode's
//! first seconds, a candidate's cost is its RMS payload error over the window and the settling
//! span after it, and the best correction is kept only if its episode still completes. The
//! corrected episode's whole-episode RMSE is then a figure some controller reaches from that
//! start (this one: the correction over the start, the policy after it): an upper bound on
//! the best possible, so a protocol figure below the search's is not ruled out, and one above
//! it is within reach of a better policy.

use std::io::{BufRead as _, Read as _, Seek as _, Write as _};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{bail, ensure, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{
    Backplay, BackplayFlight, Env, EpisodeEnd, EpisodeStats, RewardTerm, RewardTerms,
};
use roverfly_common::policy::Demonstrations;
use serde::{Deserialize, Serialize};

use crate::policy::{EvalPolicy, LoadedPolicy};
use crate::protocol::{self, EpisodeRow, Evaluation, ProtocolConfig};
use roverfly_common::rollout::EpisodeSpec;

/// What the search looks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Save the failed episodes: every failure is searched, over a window around it, for a
    /// correction whose episode completes (cost: survival first, then the mean error and the
    /// margin to the bounds), stopping at the first that does.
    #[default]
    Survive,
    /// Lower the start's error: every episode of the protocol is searched, over its first
    /// `window_seconds`, for the correction with the lowest RMS payload error over the
    /// window and the settling span after it whose episode still completes (where none is
    /// found, the lowest-cost correction, flown to its end); all iterations are run.
    Track {
        /// Length of the correction window from the episode's start, s.
        window_seconds: f64,
    },
}

impl Objective {
    /// The default, which reports and journals leave out (so that their settings read as
    /// before the objective existed).
    pub fn is_survive(&self) -> bool {
        matches!(self, Self::Survive)
    }
}

/// The search's settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OracleConfig {
    /// What the search looks for (default: corrections that save the failures).
    #[serde(skip_serializing_if = "Objective::is_survive")]
    pub objective: Objective,
    /// Search only the episodes of these conditions (`tracking/payload`, …; empty: all the
    /// protocol's). The evaluation still flies every condition of its suites.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub only: Vec<String>,
    /// The correction window ends this long after the policy's failure, s.
    pub margin_seconds: f64,
    /// The correction window starts this long before the policy's failure (or at the start),
    /// s: a failure late in an episode is searched where it is decided.
    pub lookback_seconds: f64,
    /// Candidates are scored this long past the window (the policy alone), s.
    pub settle_seconds: f64,
    /// Length of one correction knot, s.
    pub knot_seconds: f64,
    /// Candidates per iteration.
    pub population: usize,
    /// Best candidates the next distribution is fitted to.
    pub elites: usize,
    /// Iterations at most (the search stops early once a candidate's corrected episode
    /// completes, or [`Self::refine_iterations`] later).
    pub iterations: usize,
    /// Iterations the search goes on for after its first completed episode, to lower the
    /// cost further (a wider margin to the bounds, a smaller error); a later best replaces
    /// the completed one only if its own episode completes too. 0 stops at the first.
    pub refine_iterations: usize,
    /// Initial standard deviation of each knot's correction (action units; the action spans
    /// [−1, 1]).
    pub sigma: f64,
    /// Seed of the search's own draws.
    pub seed: u64,
    /// Worker threads (failures are searched in parallel).
    pub threads: usize,
    /// Record each recovered episode's corrected flight ([`Recovery::demonstration`]).
    pub demonstrations: bool,
    /// Record the demonstrations with this observation history instead of the policy's: the
    /// same flights (the policy reads its own history, cut from the longer one by
    /// [`roverfly_common::env::ObsLayout::project_history`], so it acts to the bit as it
    /// does alone), observed as an environment with this history observes them. `None`: the
    /// policy's own.
    pub record_history: Option<usize>,
    /// Fly each recovered episode again with its correction scaled by each of these factors
    /// (0: the policy alone, 1: the saving correction; [`Recovery::scaled`]): whether the
    /// way from the policy's flight to the saving one is downhill, which is what a
    /// gradient-following learner needs. Empty: none.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub correction_scales: Vec<f64>,
    /// Record each recovered episode's corrected flight for backplay ([`Recovery::backplay`]):
    /// its draws and the actions flown from its first step to the correction window's end.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub backplay: bool,
}

/// The most [`OracleConfig::correction_scales`].
pub const MAX_CORRECTION_SCALES: usize = 32;

/// A recovered episode flown with its correction scaled ([`OracleConfig::correction_scales`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScaledFlight {
    /// The factor on the correction.
    pub scale: f64,
    /// The flight completed the episode.
    pub completed: bool,
    /// When it ended, s (the episode's length if it completed).
    pub end_time: f64,
    /// Largest ratio of a termination quantity to its bound over the correction window.
    pub window_margin: f64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        Self {
            objective: Objective::Survive,
            only: Vec::new(),
            margin_seconds: 1.0,
            lookback_seconds: 2.0,
            settle_seconds: 2.0,
            knot_seconds: 0.05,
            population: 64,
            elites: 8,
            iterations: 40,
            refine_iterations: 0,
            sigma: 0.5,
            seed: 1,
            threads: std::thread::available_parallelism().map_or(1, usize::from),
            demonstrations: false,
            record_history: None,
            correction_scales: Vec::new(),
            backplay: false,
        }
    }
}

impl OracleConfig {
    /// Refuses settings the search cannot run with.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("margin_seconds", self.margin_seconds),
            ("lookback_seconds", self.lookback_seconds),
            ("settle_seconds", self.settle_seconds),
        ] {
            ensure!(
                v.is_finite() && v >= 0.0,
                "oracle {name} {v}: 0 or more seconds"
            );
        }
        ensure!(
            self.knot_seconds.is_finite() && self.knot_seconds > 0.0,
            "oracle knot_seconds {}: a positive number of seconds",
            self.knot_seconds
        );
        ensure!(
            self.elites >= 1 && self.population > self.elites,
            "oracle population {} and elites {}: at least one elite, fewer than the population",
            self.population,
            self.elites
        );
        ensure!(self.iterations >= 1, "oracle iterations: at least 1");
        ensure!(
            self.sigma.is_finite() && self.sigma > 0.0,
            "oracle sigma {}: positive",
            self.sigma
        );
        ensure!(self.threads >= 1, "oracle threads: at least 1");
        if let Objective::Track { window_seconds } = self.objective {
            ensure!(
                window_seconds.is_finite() && window_seconds > 0.0,
                "oracle window_seconds {window_seconds}: a positive number of seconds"
            );
        }
        ensure!(
            self.correction_scales.len() <= MAX_CORRECTION_SCALES,
            "oracle correction_scales: {} factors, at most {MAX_CORRECTION_SCALES}",
            self.correction_scales.len()
        );
        for &a in &self.correction_scales {
            ensure!(
                a.is_finite() && (0.0..=4.0).contains(&a),
                "oracle correction_scales {a}: a factor in 0..=4"
            );
        }
        if let Some(h) = self.record_history {
            ensure!(
                h <= roverfly_common::env::MAX_HISTORY,
                "oracle record_history {h}: at most {}",
                roverfly_common::env::MAX_HISTORY
            );
        }
        Ok(())
    }
}

/// The quantities of a start that decide whether it can be saved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StartFacts {
    /// ‖x_P − x_P^d‖ at the start, m.
    pub payload_error: f64,
    /// ‖v_P − v_P^d‖ at the start, m/s.
    pub payload_speed_error: f64,
    /// Angle of the cable from the vertical, degrees (0 without a free payload).
    pub cable_tilt_deg: f64,
    /// Horizontal distance of the quadrotor from above the payload, m.
    pub quad_horizontal_offset: f64,
    /// The episode's action delay: nothing the controller does acts before it, s.
    pub action_delay: f64,
}

/// The training reward (the run's own reward configuration) of one episode flown by the
/// policy alone and with its searched correction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReturns {
    /// The policy's episode: the sum of its rewards.
    pub policy: f64,
    /// The corrected episode: the sum of its rewards.
    pub corrected: f64,
    /// The policy's episode: each weighted reward term's mean over its steps.
    pub policy_terms: RewardTerms,
    /// The corrected episode: the same.
    pub corrected_terms: RewardTerms,
}

/// One failed episode, and what the search found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Recovery {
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
    /// How the policy's episode ended.
    pub end: String,
    /// When, s.
    pub end_time: f64,
    /// The start.
    pub start: StartFacts,
    /// The correction window's start, s (0, or the look-back before a later failure).
    pub correction_from: f64,
    /// The corrected episode completed.
    pub recovered: bool,
    /// How the best corrected episode ended.
    pub corrected_end: String,
    /// When, s (the episode's length if it completed).
    pub corrected_end_time: f64,
    /// Its total payload RMSE, m.
    pub corrected_rmse: f64,
    /// Largest ratio of a termination quantity (payload position or velocity error) to its
    /// bound over the correction window of the best candidate (below 1: inside the bounds).
    pub corrected_window_margin: f64,
    /// Largest |δ| of the best candidate, action units.
    pub correction_max: f64,
    /// The best candidate's correction δ, `knots × action_dim` row-major: knot `k` adds its
    /// row to the policy's action over the knot's policy steps (`knot_seconds` rounded to
    /// whole steps, the last knot cut at the window's end) from `correction_from`; the sum is
    /// clamped to the action's [−1, 1].
    pub correction: Vec<f32>,
    /// Search iterations run.
    pub iterations: usize,
    /// The search's cost of the best candidate (lower is better; below 1000 it survives the
    /// scoring horizon): the mean payload error plus half the window margin plus the errors
    /// at the horizon ([`Objective::Survive`]), or the RMS payload error over the scoring
    /// horizon ([`Objective::Track`]).
    pub cost: f64,
    /// [`Objective::Track`]: the RMS payload error over the scoring horizon (the window and
    /// the settling span) of the policy alone and of the best correction, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizon_rms: Option<[f64; 2]>,
    /// [`Objective::Track`], a hover episode: the settling time of the corrected episode,
    /// when it completes and settles (the protocol's ε and τ on ‖x_P − x_P^d‖), s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrected_settling_time: Option<f64>,
    /// The training reward of the policy's own episode and of the corrected one, each flown
    /// to its end: does the reward the policy was trained on prefer the searched flight?
    /// (Absent from journals written before it was recorded.)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub returns: Option<EpisodeReturns>,
    /// For a recovered episode, when [`OracleConfig::demonstrations`] asks, the corrected
    /// flight over the correction window: each step's observation and the corrected action
    /// flown there (for `ppo.demonstrations`; written by `recover --demonstrations`, not part
    /// of the report).
    #[serde(skip)]
    pub demonstration: Option<Demonstrations>,
    /// For a recovered episode, when [`OracleConfig::backplay`] asks, the corrected flight
    /// from its first step to the correction window's end, for `env.training.backplay_file`
    /// (written by `recover --backplay`, not part of the report).
    #[serde(skip)]
    pub backplay: Option<BackplayFlight>,
    /// For a recovered episode, when [`OracleConfig::correction_scales`] asks: the episode
    /// flown with its correction times each factor, in the factors' order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scaled: Vec<ScaledFlight>,
}

/// Every failure of `policy` under the protocol `p`, with the searched recovery; in the
/// protocol's episode order.
pub fn recover_failures(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Evaluation, Vec<Recovery>)> {
    let (ev, recoveries, _) = recover(policy, p, oracle, None, None, progress)?;
    Ok((ev, recoveries))
}

/// [`recover_failures`] without the search: each failure's correction is taken from `prior`,
/// the results of an earlier search of the same policy under the same protocol and search
/// settings (`recoveries.json`, [`read_recoveries`]), and only flown again, so that its
/// demonstrations can be recorded anew (under another [`OracleConfig::record_history`])
/// for the cost of the evaluation and two flights per failure instead of the search's.
/// Refused unless `prior` holds exactly this evaluation's failures, each with a correction
/// that fits its window; every recovered episode is flown again to its end (recorded or not),
/// and one that no longer completes (another build's arithmetic, another policy) is refused
/// by name.
pub fn replay_failures(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
    prior: &[Recovery],
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Evaluation, Vec<Recovery>)> {
    let (ev, recoveries, _) = recover(policy, p, oracle, None, Some(prior), progress)?;
    Ok((ev, recoveries))
}

/// The largest `recoveries.json` read, decompressed (bytes).
pub const MAX_RECOVERIES_BYTES: u64 = 256 << 20;

/// Reads an earlier search's `recoveries.json` (gzip-compressed if it ends in `.gz`) for
/// [`replay_failures`]: its recoveries, after checking that it ran under `p` and `oracle`
/// (the settings that decide the search's results, not the thread counts or what it
/// recorded). Bounded before it is read past [`MAX_RECOVERIES_BYTES`].
pub fn read_recoveries(
    path: &Path,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
) -> Result<Vec<Recovery>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader: Box<dyn std::io::Read> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(flate2::read::MultiGzDecoder::new(f))
    } else {
        Box::new(f)
    };
    let mut text = String::new();
    reader
        .take(MAX_RECOVERIES_BYTES + 1)
        .read_to_string(&mut text)
        .with_context(|| format!("cannot read {}", path.display()))?;
    ensure!(
        text.len() as u64 <= MAX_RECOVERIES_BYTES,
        "{}: more than {MAX_RECOVERIES_BYTES} bytes",
        path.display()
    );
    #[derive(Deserialize)]
    struct Report {
        oracle: serde_json::Value,
        protocol: serde_json::Value,
        recoveries: Vec<Recovery>,
    }
    let r: Report = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a `recover` report", path.display()))?;
    let (protocol, search) = deciding_settings(p, oracle)?;
    for (what, found, want) in [
        (
            "search settings",
            decisive(r.oracle, ORACLE_INCIDENTAL),
            search,
        ),
        (
            "protocol",
            decisive(r.protocol, PROTOCOL_INCIDENTAL),
            protocol,
        ),
    ] {
        if found != want {
            // A field either side leaves out (a default objective, no `only`) differs too.
            let differs = want
                .as_object()
                .into_iter()
                .chain(found.as_object())
                .flatten()
                .find(|(k, _)| found.get(k.as_str()) != want.get(k.as_str()))
                .map_or_else(|| "its fields".to_owned(), |(k, _)| format!("`{k}`"));
            bail!(
                "{}: the earlier search ran under other {what} ({differs} differs): found \
                 {found}, this command has {want}",
                path.display()
            );
        }
    }
    Ok(r.recoveries)
}

/// [`recover_failures`], keeping a journal at `journal`: each searched failure is appended to
/// it as soon as its search ends, and the failures a journal of the same search already holds
/// are taken from it instead of searched again, so a stopped search (a crash, Ctrl-C, a lost
/// machine) goes on where it stopped. The result is the one an unbroken search gives. A
/// journal of another search (another policy, protocol, environment or search setting, or an
/// evaluation whose failures differ) is refused by name, as is a damaged one; a partial last
/// line, which a stopped search leaves, is dropped and searched again.
pub fn recover_failures_journaled(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
    journal: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Evaluation, Vec<Recovery>, JournalResume)> {
    recover(policy, p, oracle, Some(journal), None, progress)
}

/// What a journaled search found in its journal.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct JournalResume {
    /// Failures taken from the journal instead of searched.
    pub resumed: usize,
    /// A partial last line (a stopped search's) was dropped.
    pub dropped_partial_line: bool,
}

/// A failed episode to search: its suite, spec and the evaluation's length in steps.
type Failure = (String, EpisodeSpec, u32);

/// What the search found for one failure, and its correction window in policy steps.
type Searched = (Recovery, Range<usize>);

fn recover(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
    journal: Option<&Path>,
    prior: Option<&[Recovery]>,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Evaluation, Vec<Recovery>, JournalResume)> {
    oracle.validate()?;
    ensure!(
        !oracle.backplay
            || policy.env.action.delay != roverfly_common::env::DelayModel::ReferenceQueue,
        "--backplay: this policy's environment delays actions through the reference queue, which \
         redraws its delays at every step, so a recorded flight would not fly again as recorded \
         (backplay needs action.delay = \"clean\")"
    );
    let own = policy.env.observation.history;
    if let Some(h) = oracle.record_history.filter(|&h| h > own) {
        ensure!(
            own > 0,
            "record_history {h}: the policy reads no history, and an environment with history \
             draws one more measurement at the start, so the policy would fly another flight \
             in it (record H = {h} rows with a policy that reads some history)"
        );
        let mut env = policy.env.clone();
        env.observation.history = h;
        env.validate()
            .with_context(|| format!("record_history {h}: the environment with that history"))?;
    }
    // The evaluation's rows are in the plan's episode order.
    let batches = protocol::plan(&policy.env, p)?;
    // The hover conditions, whose corrected episodes the tracking search times to settling.
    let hover: Vec<&str> = batches
        .iter()
        .filter(|b| b.group.flight == protocol::Flight::Hover)
        .map(|b| b.group.name.as_str())
        .collect();
    for c in &oracle.only {
        ensure!(
            batches.iter().any(|b| b.group.name == *c),
            "--only {c}: not a condition this protocol flies (it flies {})",
            batches
                .iter()
                .map(|b| b.group.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let ev = protocol::evaluate(
        policy,
        p,
        &|_| {},
        &std::sync::atomic::AtomicBool::new(false),
    )?;
    let specs = batches
        .iter()
        .flat_map(|b| b.specs.iter().map(move |s| (&b.group.name, s)));
    let mut failed: Vec<Failure> = Vec::new();
    for ((suite, spec), row) in specs.zip(&ev.episodes) {
        ensure!(
            row.suite == *suite && row.stream == spec.stream,
            "the evaluation's episode {} stream {} is not the plan's {suite} stream {}",
            row.suite,
            row.stream,
            spec.stream
        );
        // The survival search takes the failures; the tracking search every episode.
        let wanted = oracle.only.is_empty() || oracle.only.iter().any(|c| c == suite);
        if wanted && (row.end != "truncated" || !oracle.objective.is_survive()) {
            failed.push((suite.clone(), spec.clone(), row.steps));
        }
    }
    if let Some(prior) = prior {
        ensure!(
            prior.len() == failed.len(),
            "the earlier search holds {} results, this evaluation has {} failures (another \
             policy, protocol or environment?)",
            prior.len(),
            failed.len()
        );
    }
    let (journal, earlier, resume) = match journal {
        Some(path) => {
            let header = journal_header(policy, p, oracle, &failed)?;
            let (j, earlier, resume) = Journal::open(path, &header, &failed, oracle)?;
            (Some(j), earlier, resume)
        }
        None => (None, vec![None; failed.len()], JournalResume::default()),
    };
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let threads = oracle.threads.clamp(1, failed.len().max(1));
    let mut out: Vec<Option<Recovery>> = vec![None; failed.len()];
    let results: Vec<Result<Vec<(usize, Recovery)>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<Vec<(usize, Recovery)>> {
                    let mut pol = (policy.factory)()?;
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some((suite, spec, steps)) = failed.get(i) else {
                            return Ok(mine);
                        };
                        let context = || format!("{suite} stream {}", spec.stream);
                        let (mut r, window) = match (&earlier[i], prior) {
                            (Some(e), _) => e.clone(),
                            (None, Some(prior)) => {
                                replayed(pol.as_mut(), i, &failed, prior, oracle)
                                    .with_context(context)?
                            }
                            (None, None) => {
                                let found = search(
                                    pol.as_mut(),
                                    suite,
                                    spec,
                                    *steps,
                                    oracle,
                                    hover
                                        .contains(&suite.as_str())
                                        .then_some((p.settling_eps, p.settling_tau)),
                                )
                                .with_context(context)?;
                                if let Some(j) = &journal {
                                    j.append(i, &found.0, &found.1).with_context(context)?;
                                }
                                found
                            }
                        };
                        // A replayed correction is flown again whether or not it is
                        // recorded: it must still complete. One flight records both the
                        // demonstration rows and the backplay actions.
                        if r.recovered
                            && (oracle.demonstrations || oracle.backplay || prior.is_some())
                        {
                            let mut actions = oracle.backplay.then(Vec::new);
                            let d = record_flight(
                                pol.as_mut(),
                                suite,
                                spec,
                                &r.correction,
                                oracle,
                                window.clone(),
                                actions.as_mut(),
                            )
                            .with_context(context)?;
                            if let Some(actions) = actions {
                                let mut o = Vec::new();
                                let episode = new_env(spec, &mut o)?.episode().clone();
                                r.backplay =
                                    Some(BackplayFlight::new(d.source(), &episode, actions));
                            }
                            r.demonstration = oracle.demonstrations.then_some(d);
                        }
                        if r.recovered && !oracle.correction_scales.is_empty() {
                            r.scaled =
                                scaled_flights(pol.as_mut(), spec, &r.correction, oracle, window)
                                    .with_context(context)?;
                        }
                        mine.push((i, r));
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, failed.len());
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an oracle thread panicked")))
            })
            .collect()
    });
    for r in results {
        for (i, rec) in r? {
            out[i] = Some(rec);
        }
    }
    let recoveries = out
        .into_iter()
        .enumerate()
        .map(|(i, r)| r.with_context(|| format!("failure {i} was not searched")))
        .collect::<Result<Vec<_>>>()?;
    Ok((ev, recoveries, resume))
}

/// The journal's name in `recover`'s output folder.
pub const JOURNAL_FILE: &str = "recoveries.journal.jsonl";
/// The first line's `format`.
const JOURNAL_FORMAT: &str = "roverfly-eval recover journal, version 1";
/// The search's own version, in every journal header: raise it whenever a change to the
/// search (or to what it records) gives other results from the same inputs, so that journals
/// of the older search are refused instead of mixed with the new one's results.
const SEARCH_VERSION: u32 = 1;
/// The tracking search's own version, in the headers of its journals only (the survival
/// search's stay as they were): 2 since a start the policy completes is flown to its end at
/// once, so it counts as completed even when no later best does.
const TRACK_SEARCH_VERSION: u32 = 2;
/// No journal line is longer: a correction is a few thousand numbers at most.
const MAX_JOURNAL_LINE: u64 = 4 << 20;

/// One searched failure in the journal: its index among the evaluation's failures, the
/// correction window in policy steps, and the search's result (without the demonstration,
/// which a resumed search records again by flying the correction).
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JournalEntry {
    index: usize,
    window: [usize; 2],
    recovery: Recovery,
}

/// An open journal, appended to under a lock (one whole line at a time).
struct Journal {
    path: PathBuf,
    file: Mutex<std::fs::File>,
}

/// The policy's deterministic actions on a batch of two observations: a fixed start of its
/// environment (seed 0, stream 0, whatever the protocol) and the same halved. Two policies that
/// agree here to the bit are taken as the same (this tells apart ONNX files and snapshots,
/// whose provenance carries no version).
fn policy_probe(policy: &LoadedPolicy) -> Result<Vec<f64>> {
    let mut env =
        Env::new(Arc::new(policy.env.clone()), 0, 0).context("invalid evaluation environment")?;
    let mut obs = vec![0.0; env.obs_dim()];
    env.reset(&mut obs)?;
    let half: Vec<f32> = obs.iter().map(|v| 0.5 * v).collect();
    obs.extend_from_slice(&half);
    let mut out = Vec::new();
    (policy.factory)()?
        .act(&obs, 2, &mut out)
        .context("the policy does not run on its environment's observation")?;
    Ok(out.into_iter().map(f64::from).collect())
}

/// Protocol fields that change nothing a search finds.
const PROTOCOL_INCIDENTAL: &[&str] = &["threads", "traces"];
/// Search settings that change nothing it finds (what it records is not what it finds).
const ORACLE_INCIDENTAL: &[&str] = &[
    "threads",
    "demonstrations",
    "record_history",
    "correction_scales",
    "backplay",
];

/// `v` (a JSON object) without the `incidental` fields.
fn decisive(mut v: serde_json::Value, incidental: &[&str]) -> serde_json::Value {
    if let Some(m) = v.as_object_mut() {
        for k in incidental {
            m.remove(*k);
        }
    }
    v
}

/// The protocol and the search settings as JSON, without the fields that change nothing a
/// search finds: what a journal header and a replayed report are matched on.
fn deciding_settings(
    p: &ProtocolConfig,
    oracle: &OracleConfig,
) -> Result<(serde_json::Value, serde_json::Value)> {
    let protocol = serde_json::to_value(p).context("cannot encode the protocol")?;
    let search = serde_json::to_value(oracle).context("cannot encode the search")?;
    Ok((
        decisive(protocol, PROTOCOL_INCIDENTAL),
        decisive(search, ORACLE_INCIDENTAL),
    ))
}

/// What identifies a search: the search's version, the policy (its provenance and its actions
/// on two observations), the environment, the protocol and the search's settings (not the
/// thread counts, which change nothing) and the evaluation's failures.
fn journal_header(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    oracle: &OracleConfig,
    failed: &[Failure],
) -> Result<serde_json::Value> {
    let (protocol, search) = deciding_settings(p, oracle)?;
    let pv = &policy.provenance;
    Ok(serde_json::json!({
        "format": JOURNAL_FORMAT,
        "search_version": SEARCH_VERSION,
        "track_search_version": (!oracle.objective.is_survive()).then_some(TRACK_SEARCH_VERSION),
        "policy": {
            "probe": policy_probe(policy)?,
            "kind": pv.kind,
            "version": pv.version,
            "env_steps": pv.env_steps,
            "config_hash": pv.config_hash,
            "obs_dim": pv.obs_dim,
            "history": pv.history,
        },
        "env": serde_json::to_value(&policy.env).context("cannot encode the environment")?,
        "protocol": protocol,
        "oracle": search,
        "failures": failed
            .iter()
            .map(|(suite, spec, steps)| serde_json::json!([suite, spec.stream, steps]))
            .collect::<Vec<_>>(),
    }))
}

/// One journal line's bytes.
type Line = Vec<u8>;

/// The journal's lines: each whole line (without its newline), and the partial last line that
/// followed, if any. Refuses a line longer than [`MAX_JOURNAL_LINE`] before reading it all,
/// and more than `max_lines` whole lines.
fn journal_lines(path: &Path, max_lines: usize) -> Result<(Vec<Line>, Option<Line>)> {
    let file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut reader = std::io::BufReader::new(file);
    let mut lines = Vec::new();
    loop {
        let mut line = Vec::new();
        let n = (&mut reader)
            .take(MAX_JOURNAL_LINE + 1)
            .read_until(b'\n', &mut line)
            .with_context(|| format!("cannot read {}", path.display()))?;
        if n == 0 {
            return Ok((lines, None));
        }
        if line.last() != Some(&b'\n') {
            ensure!(
                n as u64 <= MAX_JOURNAL_LINE,
                "{} line {}: longer than {MAX_JOURNAL_LINE} bytes; not a recover journal",
                path.display(),
                lines.len() + 1
            );
            return Ok((lines, Some(line)));
        }
        ensure!(
            lines.len() < max_lines,
            "{}: more than {max_lines} lines (a header and one line per failure); not this \
             search's journal",
            path.display()
        );
        line.pop();
        lines.push(line);
    }
}

impl Journal {
    /// Opens (or starts) the journal at `path` for the search `header`, and returns what it
    /// already holds, by failure index.
    fn open(
        path: &Path,
        header: &serde_json::Value,
        failed: &[Failure],
        oracle: &OracleConfig,
    ) -> Result<(Self, Vec<Option<Searched>>, JournalResume)> {
        let mut earlier: Vec<Option<Searched>> = vec![None; failed.len()];
        let mut resume = JournalResume::default();
        let (lines, partial) = if path.exists() {
            journal_lines(path, failed.len() + 1)?
        } else {
            (Vec::new(), None)
        };
        let mut header_line = serde_json::to_string(header).context("cannot encode the header")?;
        header_line.push('\n');
        if let Some(bytes) = &partial {
            // A file without one whole line is a stopped search's only if it is the start of
            // the header this search writes; anything else is refused and left as it is.
            ensure!(
                !lines.is_empty() || header_line.as_bytes().starts_with(bytes),
                "{} line 1: not a recover journal's header (no whole line, and not the start \
                 of this search's header); remove it (or pass --fresh) to search afresh, or \
                 choose another --out",
                path.display()
            );
        }
        resume.dropped_partial_line = partial.is_some();
        let mut keep = 0u64;
        if let Some(first) = lines.first() {
            let found: serde_json::Value = serde_json::from_slice(first).with_context(|| {
                format!("{} line 1: not a recover journal's header", path.display())
            })?;
            check_header(path, &found, header)?;
            keep += first.len() as u64 + 1;
            for (n, line) in lines.iter().enumerate().skip(1) {
                let at = || format!("{} line {}", path.display(), n + 1);
                let e: JournalEntry = serde_json::from_slice(line)
                    .with_context(|| format!("{}: not a journal entry", at()))?;
                let i = e.index;
                let window = check_entry(&e, failed, oracle).with_context(at)?;
                ensure!(
                    earlier[i].is_none(),
                    "{}: failure {i} ({} stream {}) appears twice",
                    at(),
                    e.recovery.suite,
                    e.recovery.stream
                );
                earlier[i] = Some((e.recovery, window));
                resume.resumed += 1;
                keep += line.len() as u64 + 1;
            }
        }
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
        if let Some(dir) = dir {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        let created = !path.exists();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("cannot open {} for writing", path.display()))?;
        // One search at a time: a second one would interleave its lines with this one's.
        file.try_lock().map_err(|e| match e {
            std::fs::TryLockError::WouldBlock => anyhow::anyhow!(
                "{} is in use by another recover search; wait for it, or choose another --out",
                path.display()
            ),
            std::fs::TryLockError::Error(e) => {
                anyhow::Error::new(e).context(format!("cannot lock {}", path.display()))
            }
        })?;
        // The file may have grown between the read above and the lock: read under the lock.
        let len = file
            .metadata()
            .with_context(|| format!("cannot read {}", path.display()))?
            .len();
        ensure!(
            len == keep + partial.as_ref().map_or(0, |p| p.len() as u64),
            "{} changed while it was read (another recover search?); run again",
            path.display()
        );
        // Drop a partial last line, then go on at the end.
        file.set_len(keep)
            .and_then(|()| file.seek(std::io::SeekFrom::End(0)).map(|_| ()))
            .with_context(|| format!("cannot truncate {}", path.display()))?;
        if keep == 0 {
            file.write_all(header_line.as_bytes())
                .and_then(|()| file.sync_data())
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        if let (true, Some(dir)) = (created, dir) {
            // The new file's name, on disk too (best effort: not every platform syncs folders).
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok((
            Self {
                path: path.to_owned(),
                file: Mutex::new(file),
            },
            earlier,
            resume,
        ))
    }

    /// Appends one searched failure as one line, and syncs it to disk.
    fn append(&self, index: usize, recovery: &Recovery, window: &Range<usize>) -> Result<()> {
        let entry = JournalEntry {
            index,
            window: [window.start, window.end],
            recovery: Recovery {
                demonstration: None,
                ..recovery.clone()
            },
        };
        let mut line = serde_json::to_string(&entry).context("cannot encode a journal entry")?;
        line.push('\n');
        let mut file = self
            .file
            .lock()
            .map_err(|_| anyhow::anyhow!("the journal's lock is poisoned"))?;
        file.write_all(line.as_bytes())
            .and_then(|()| file.sync_data())
            .with_context(|| format!("cannot append to {}", self.path.display()))
    }
}

/// Refuses a journal written by another search, naming what differs.
fn check_header(path: &Path, found: &serde_json::Value, want: &serde_json::Value) -> Result<()> {
    ensure!(
        found.get("format") == want.get("format"),
        "{}: not a recover journal of this version (format {}, expected {})",
        path.display(),
        found.get("format").unwrap_or(&serde_json::Value::Null),
        JOURNAL_FORMAT
    );
    for key in [
        "search_version",
        "policy",
        "env",
        "protocol",
        "oracle",
        "failures",
    ] {
        let (a, b) = (found.get(key), want.get(key));
        if a == b {
            continue;
        }
        let detail = match key {
            "search_version" | "policy" | "protocol" | "oracle" => format!(
                ": {} there, {} here",
                a.unwrap_or(&serde_json::Value::Null),
                b.unwrap_or(&serde_json::Value::Null)
            ),
            "failures" => {
                let (x, y) = (
                    a.and_then(serde_json::Value::as_array),
                    b.and_then(serde_json::Value::as_array),
                );
                let (x, y) = (
                    x.map_or(&[][..], Vec::as_slice),
                    y.map_or(&[][..], Vec::as_slice),
                );
                match x.iter().zip(y).position(|(u, v)| u != v) {
                    Some(i) => format!(
                        ": failure {i} is {} there, {} in this evaluation ([suite, stream, steps])",
                        x[i], y[i]
                    ),
                    None => format!(
                        ": {} failures there, {} in this evaluation",
                        x.len(),
                        y.len()
                    ),
                }
            }
            _ => String::new(),
        };
        bail!(
            "{} is the journal of another search: its {key} differs{detail}; remove it (or pass \
             --fresh) to search afresh, or choose another --out",
            path.display()
        );
    }
    Ok(())
}

/// Checks one journal entry against the failure it names; returns its window.
fn check_entry(
    e: &JournalEntry,
    failed: &[Failure],
    oracle: &OracleConfig,
) -> Result<Range<usize>> {
    let r = &e.recovery;
    let (suite, spec, _) = failed.get(e.index).with_context(|| {
        format!(
            "failure index {} past the evaluation's {} failures",
            e.index,
            failed.len()
        )
    })?;
    ensure!(
        r.suite == *suite && r.stream == spec.stream && r.seed == spec.seed,
        "failure {} is {suite} seed {} stream {}, but the entry is {} seed {} stream {}",
        e.index,
        spec.seed,
        spec.stream,
        r.suite,
        r.seed,
        r.stream
    );
    let episode_steps = spec.env.episode_steps as usize;
    let [from, to] = e.window;
    ensure!(
        from < to && to <= episode_steps,
        "window {from}..{to} outside the episode's {episode_steps} steps"
    );
    let dt = spec.env.policy_dt();
    ensure!(
        (r.correction_from - from as f64 * dt).abs() < 1e-9,
        "correction_from {} s is not the window's start at step {from}",
        r.correction_from
    );
    let mut obs = Vec::new();
    let act_dim = new_env(spec, &mut obs)?.action_dim();
    let knots = (to - from).div_ceil(knot_steps(spec, oracle));
    ensure!(
        r.correction.len() == knots * act_dim,
        "a correction of {} values, but the window has {knots} knots of {act_dim}",
        r.correction.len()
    );
    ensure!(
        r.correction.iter().all(|x| x.is_finite())
            && [
                r.mass,
                r.length,
                r.end_time,
                r.corrected_end_time,
                r.corrected_rmse,
                r.corrected_window_margin,
                r.correction_max,
                r.cost,
            ]
            .iter()
            .all(|x| x.is_finite()),
        "a value that is not a finite number"
    );
    ensure!(
        oracle.objective.is_survive()
            || r.horizon_rms
                .is_some_and(|h| h.iter().all(|x| x.is_finite())),
        "a tracking search's entry without finite errors over the horizon"
    );
    ensure!(
        r.corrected_settling_time
            .is_none_or(|t| t.is_finite() && t >= 0.0),
        "a settling time that is not a finite, non-negative number"
    );
    Ok(from..to)
}

/// Failure `index`'s result taken from an earlier search's `prior` (the one of the same
/// suite, seed and stream) instead of searched: its window placed again by the policy alone,
/// and checked as a journal entry is.
fn replayed(
    policy: &mut dyn EvalPolicy,
    index: usize,
    failed: &[Failure],
    prior: &[Recovery],
    oracle: &OracleConfig,
) -> Result<Searched> {
    let (suite, spec, steps) = failed.get(index).context("no such failure")?;
    let r = prior
        .iter()
        .find(|r| r.suite == *suite && r.seed == spec.seed && r.stream == spec.stream)
        .with_context(|| {
            format!(
                "the earlier search has no result for {suite} seed {} stream {} (another \
                 policy, protocol or environment?)",
                spec.seed, spec.stream
            )
        })?;
    let (_, window) = correction_window(policy, spec, *steps, oracle)?;
    let entry = JournalEntry {
        index,
        window: [window.start, window.end],
        recovery: r.clone(),
    };
    let window = check_entry(&entry, failed, oracle)
        .context("the earlier search's result does not fit this failure")?;
    Ok((entry.recovery, window))
}

/// Policy steps per correction knot.
fn knot_steps(spec: &EpisodeSpec, oracle: &OracleConfig) -> usize {
    ((oracle.knot_seconds / spec.env.policy_dt()).round() as usize).max(1)
}

/// A policy that reads a shorter history than its environment observes: each observation
/// cut to the policy's history before it acts ([`roverfly_common::env::ObsLayout::project_history`]).
struct ShorterHistory<'a> {
    inner: &'a mut dyn EvalPolicy,
    layout: roverfly_common::env::ObsLayout,
    history: usize,
    cut: Vec<f32>,
    row: Vec<f32>,
}

impl EvalPolicy for ShorterHistory<'_> {
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> Result<()> {
        self.cut.clear();
        for o in obs.chunks(self.layout.dim.max(1)) {
            self.layout
                .project_history(o, self.history, &mut self.row)
                .context("an observation of the wrong length")?;
            self.cut.extend_from_slice(&self.row);
        }
        self.inner.act(&self.cut, n, out)
    }
}

/// The corrected flight over `window` (each step's observation and the action flown there),
/// flown again from the episode's start: the episode is deterministic given its draws. With
/// [`OracleConfig::record_history`], flown in an environment with the longer of the two
/// histories (the policy reading its own cut from it) and recorded with the asked one. With
/// `actions`, every action flown from the first step to the window's end is appended there
/// too (for backplay: the same flight at any history).
fn record_flight(
    policy: &mut dyn EvalPolicy,
    suite: &str,
    spec: &EpisodeSpec,
    correction: &[f32],
    oracle: &OracleConfig,
    window: Range<usize>,
    actions: Option<&mut Vec<f32>>,
) -> Result<Demonstrations> {
    let own = spec.env.observation.history;
    let want = oracle.record_history.unwrap_or(own);
    let mut flown = spec.clone();
    if want > own {
        let mut env = (*spec.env).clone();
        // `recover` checked up front that this environment is valid.
        env.observation.history = want;
        flown.env = Arc::new(env);
    }
    let mut d = Demonstrations::new(
        &flown.env,
        &format!("{suite} seed {} stream {}", spec.seed, spec.stream),
    );
    let mut cut;
    let policy: &mut dyn EvalPolicy = if want > own {
        cut = ShorterHistory {
            inner: policy,
            layout: flown.env.layout(),
            history: own,
            cut: Vec::new(),
            row: Vec::new(),
        };
        &mut cut
    } else {
        policy
    };
    let flights = fly(
        policy,
        &flown,
        &[correction.to_vec()],
        knot_steps(spec, oracle),
        window.clone(),
        spec.env.episode_steps as usize,
        Keep::Flight {
            rows: &mut d,
            actions,
        },
    )?;
    flown_again_completes(&flights)?;
    Ok(if want < own { d.with_history(want)? } else { d })
}

/// Flown to the episode's end, a recovered episode's corrected flight must complete as the
/// search found.
fn flown_again_completes(flights: &[Flight]) -> Result<()> {
    let end = flights
        .first()
        .and_then(|f| f.finished.as_ref())
        .map(|f| end_name(f.end));
    ensure!(
        end.as_deref() == Some("truncated"),
        "the recovered episode flown again ends {}, not as the search found (completed)",
        end.as_deref().unwrap_or("unfinished")
    );
    Ok(())
}

/// The recovered episodes' backplay flights, in the recoveries' order, under `env` (`None`
/// when nothing was recovered).
pub fn backplay(
    recoveries: &[Recovery],
    env: &roverfly_common::env::EnvConfig,
) -> Result<Option<Backplay>> {
    let flights: Vec<BackplayFlight> = recoveries
        .iter()
        .filter_map(|r| r.backplay.clone())
        .collect();
    if flights.is_empty() {
        return Ok(None);
    }
    Ok(Some(Backplay::new(env, flights)?))
}

/// The episode of `spec` flown to its end with `correction` (over `window`) times each of
/// [`OracleConfig::correction_scales`], all in lockstep.
fn scaled_flights(
    policy: &mut dyn EvalPolicy,
    spec: &EpisodeSpec,
    correction: &[f32],
    oracle: &OracleConfig,
    window: Range<usize>,
) -> Result<Vec<ScaledFlight>> {
    let corrections: Vec<Vec<f32>> = oracle
        .correction_scales
        .iter()
        .map(|&a| {
            correction
                .iter()
                .map(|&c| (f64::from(c) * a) as f32)
                .collect()
        })
        .collect();
    let flights = fly(
        policy,
        spec,
        &corrections,
        knot_steps(spec, oracle),
        window,
        spec.env.episode_steps as usize,
        Keep::Nothing,
    )?;
    let dt = spec.env.policy_dt();
    Ok(oracle
        .correction_scales
        .iter()
        .zip(&flights)
        .map(|(&scale, f)| ScaledFlight {
            scale,
            completed: !f.failed(),
            end_time: f.steps as f64 * dt,
            window_margin: f.window_margin,
        })
        .collect())
}

/// [`Recovery::scaled`] as CSV: one row per recovered episode and factor.
fn scaled_csv(recoveries: &[Recovery]) -> String {
    use std::fmt::Write as _;
    let mut csv = String::from(
        "suite,seed,stream,cable_tilt_deg,quad_horizontal_offset,scale,completed,end_time,\
         window_margin\n",
    );
    for r in recoveries {
        for f in &r.scaled {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{}",
                r.suite,
                r.seed,
                r.stream,
                r.start.cable_tilt_deg,
                r.start.quad_horizontal_offset,
                f.scale,
                f.completed,
                f.end_time,
                f.window_margin
            );
        }
    }
    csv
}

/// What a flown candidate did.
#[derive(Debug, Clone)]
struct Flight {
    /// Steps flown before the end or the scoring horizon.
    steps: usize,
    /// The episode's summary if it ended within the horizon.
    finished: Option<EpisodeStats>,
    /// Mean ‖x_P − x_P^d‖ over the steps flown, m.
    mean_error: f64,
    /// RMS ‖x_P − x_P^d‖ over the steps flown, m.
    rms_error: f64,
    /// Largest bound ratio within the correction window.
    window_margin: f64,
    /// Payload position and velocity error at the last step, m and m/s.
    last_errors: (f64, f64),
    /// ‖x_P − x_P^d‖ at every sample (sample 0 the initial state), when asked for, m.
    errors: Vec<f64>,
}

impl Flight {
    fn failed(&self) -> bool {
        matches!(
            self.finished.as_ref().map(|f| f.end),
            Some(EpisodeEnd::Terminated(_))
        )
    }

    /// Lower is better; every surviving candidate beats every failing one, and a later failure
    /// beats an earlier one.
    fn cost(&self, horizon: usize) -> f64 {
        self.fail_penalty(horizon)
            + self.mean_error
            + 0.5 * self.window_margin
            + self.last_errors.0
            + 0.2 * self.last_errors.1
    }

    /// [`Objective::Track`]'s cost: as [`Self::cost`], every surviving candidate beats every
    /// failing one and a later failure an earlier one; among the survivors, the lower RMS
    /// payload error over the horizon wins.
    fn track_cost(&self, horizon: usize) -> f64 {
        self.fail_penalty(horizon) + self.rms_error
    }

    /// Both costs' first term: 0 for a candidate that survives the horizon, else 1000 plus up
    /// to 10 the earlier it fails, so that every survivor beats every failure.
    fn fail_penalty(&self, horizon: usize) -> f64 {
        if self.failed() {
            1000.0 + 10.0 * (horizon - self.steps.min(horizon)) as f64 / horizon.max(1) as f64
        } else {
            0.0
        }
    }
}

fn new_env(spec: &EpisodeSpec, obs: &mut Vec<f32>) -> Result<Env> {
    let mut env = Env::new(Arc::clone(&spec.env), spec.seed, spec.stream)
        .context("invalid evaluation environment")?;
    obs.clear();
    obs.resize(env.obs_dim(), 0.0);
    env.reset_with(&spec.overrides, obs)?;
    Ok(env)
}

fn start_facts(env: &Env) -> StartFacts {
    let s = env.sim().state();
    let r = env.current_reference();
    let ep = env.episode();
    let (tilt, offset) = if ep.cable_length > 0.0 {
        let d = s.pos_world - s.payload_pos_world;
        let horizontal = d.x.hypot(d.y);
        (horizontal.atan2(d.z).to_degrees(), horizontal)
    } else {
        (0.0, 0.0)
    };
    StartFacts {
        payload_error: (s.payload_pos_world - r.x_p).norm(),
        payload_speed_error: (s.payload_vel_world - r.v_p).norm(),
        cable_tilt_deg: tilt,
        quad_horizontal_offset: offset,
        action_delay: ep.delay,
    }
}

/// What [`fly`] keeps besides each flight's figures.
enum Keep<'a> {
    /// Nothing.
    Nothing,
    /// Each flight's error series ([`Flight::errors`]).
    Errors,
    /// The first candidate's flight over the window, as demonstrations, and, with
    /// `actions`, its flown actions from the first step to the window's end.
    Flight {
        rows: &'a mut Demonstrations,
        actions: Option<&'a mut Vec<f32>>,
    },
}

/// Flies `n` candidates of one episode in lockstep (one batched policy call per step), each
/// with its correction (`knots × action_dim`, row-major; knot `k` covers steps
/// `window.start + k·knot_steps ..`, within `window`), for at most `horizon` steps. With
/// [`Keep::Flight`], the first candidate's observation and flown action at each step inside
/// the window are appended to the demonstrations (and, with its `actions`, every action it
/// flies before the window's end to those); with [`Keep::Errors`], each flight keeps its error
/// series.
fn fly(
    policy: &mut dyn EvalPolicy,
    spec: &EpisodeSpec,
    corrections: &[Vec<f32>],
    knot_steps: usize,
    window: std::ops::Range<usize>,
    horizon: usize,
    keep: Keep<'_>,
) -> Result<Vec<Flight>> {
    let keep_errors = matches!(keep, Keep::Errors);
    let (mut record, mut flown) = match keep {
        Keep::Flight { rows, actions } => (Some(rows), actions),
        Keep::Nothing | Keep::Errors => (None, None),
    };
    let tm = spec.env.termination.clone();
    let mut envs = Vec::with_capacity(corrections.len());
    let mut obs_of = Vec::with_capacity(corrections.len());
    for _ in corrections {
        let mut o = Vec::new();
        envs.push(new_env(spec, &mut o)?);
        obs_of.push(o);
    }
    let act_dim = envs.first().map_or(0, Env::action_dim);
    let mut flights: Vec<Flight> = vec![
        Flight {
            steps: 0,
            finished: None,
            mean_error: 0.0,
            rms_error: 0.0,
            window_margin: 0.0,
            last_errors: (0.0, 0.0),
            errors: Vec::new(),
        };
        corrections.len()
    ];
    if keep_errors {
        for (f, env) in flights.iter_mut().zip(&envs) {
            let s = env.sim().state();
            f.errors
                .push((s.payload_pos_world - env.current_reference().x_p).norm());
        }
    }
    let mut active: Vec<usize> = (0..corrections.len()).collect();
    let mut obs = Vec::new();
    let mut actions = Vec::new();
    let mut a = vec![0.0f32; act_dim];
    for t in 0..horizon {
        if active.is_empty() {
            break;
        }
        obs.clear();
        for &i in &active {
            obs.extend_from_slice(&obs_of[i]);
        }
        policy.act(&obs, active.len(), &mut actions)?;
        ensure!(
            actions.len() == active.len() * act_dim,
            "the policy returned {} values for {} actions of {act_dim}",
            actions.len(),
            active.len()
        );
        let inside = window.contains(&t);
        let knot = t.saturating_sub(window.start) / knot_steps;
        for (k, &i) in active.iter().enumerate() {
            a.copy_from_slice(&actions[k * act_dim..(k + 1) * act_dim]);
            if inside {
                let d = &corrections[i][knot * act_dim..(knot + 1) * act_dim];
                for (x, dx) in a.iter_mut().zip(d) {
                    *x = (*x + dx).clamp(-1.0, 1.0);
                }
            }
            if let (true, 0, Some(rec)) = (inside, i, record.as_deref_mut()) {
                rec.push(&obs_of[i], &a)
                    .with_context(|| format!("step {t} of the corrected flight"))?;
            }
            if let (true, 0, Some(out)) = (t < window.end, i, flown.as_deref_mut()) {
                // The action as the environment flies it (it clips what the policy asks).
                out.extend(a.iter().map(|x| x.clamp(-1.0, 1.0)));
            }
            let mut o = std::mem::take(&mut obs_of[i]);
            let step = envs[i].step(&a, &mut o)?;
            obs_of[i] = o;
            let env = &envs[i];
            let s = env.sim().state();
            let r = env.current_reference();
            let ep = (s.payload_pos_world - r.x_p).norm();
            let ev = (s.payload_vel_world - r.v_p).norm();
            let f = &mut flights[i];
            f.steps = t + 1;
            f.mean_error += ep;
            f.rms_error += ep * ep;
            f.last_errors = (ep, ev);
            if keep_errors {
                f.errors.push(ep);
            }
            if inside {
                f.window_margin = f
                    .window_margin
                    .max(ep / tm.max_payload_position_error)
                    .max(ev / tm.max_payload_velocity_error);
            }
            f.finished = step.finished;
        }
        active.retain(|&i| flights[i].finished.is_none());
    }
    for f in &mut flights {
        f.mean_error /= f.steps.max(1) as f64;
        f.rms_error = (f.rms_error / f.steps.max(1) as f64).sqrt();
    }
    Ok(flights)
}

fn end_name(e: EpisodeEnd) -> String {
    match e {
        EpisodeEnd::Truncated => "truncated".to_owned(),
        EpisodeEnd::Terminated(c) => c.name().to_owned(),
    }
}

/// Standard normal draw (Box–Muller; the search's own generator).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The policy alone on an episode: how it ends, and the correction window the search
/// corrects over: for [`Objective::Survive`], from the look-back before the failure (or the
/// start) to the margin past it; for [`Objective::Track`], the episode's first
/// `window_seconds`.
fn correction_window(
    policy: &mut dyn EvalPolicy,
    spec: &EpisodeSpec,
    evaluated_steps: u32,
    cfg: &OracleConfig,
) -> Result<(EpisodeStats, Range<usize>)> {
    let dt = spec.env.policy_dt();
    let episode_steps = spec.env.episode_steps as usize;
    let steps_of = |s: f64| (s / dt).round() as usize;
    // The policy alone: where and how it fails.
    let plain = fly(
        policy,
        spec,
        &[Vec::new()],
        1,
        0..0,
        episode_steps,
        Keep::Nothing,
    )?;
    let plain = plain.first().context("no flight")?;
    let Some(stats) = plain.finished.clone() else {
        bail!("the episode did not finish");
    };
    // The search flies the policy alone and in batches of candidates, and a policy's matmuls
    // round differently at different batch sizes: over a long flight a marginal failure can
    // come a few steps earlier or later than in the batched evaluation, or not at all. The
    // window is placed at the failure flown alone, or at the evaluation's where alone the
    // policy completes (its δ = 0 candidate then saves it at once).
    let fail_step = match stats.end {
        EpisodeEnd::Terminated(_) => stats.length as usize,
        EpisodeEnd::Truncated => evaluated_steps as usize,
    };
    let window = match cfg.objective {
        Objective::Survive => {
            let end = (fail_step + steps_of(cfg.margin_seconds)).min(episode_steps);
            fail_step.saturating_sub(steps_of(cfg.lookback_seconds))..end
        }
        Objective::Track { window_seconds } => 0..steps_of(window_seconds).clamp(1, episode_steps),
    };
    Ok((stats, window))
}

/// Searches one episode under `cfg`'s objective; `settling` is the protocol's (ε, τ) for a
/// hover episode, whose corrected episode the tracking search times to settling (`None`
/// for the others).
fn search(
    policy: &mut dyn EvalPolicy,
    suite: &str,
    spec: &EpisodeSpec,
    evaluated_steps: u32,
    cfg: &OracleConfig,
    settling: Option<(f64, f64)>,
) -> Result<Searched> {
    let mut obs = Vec::new();
    let env = new_env(spec, &mut obs)?;
    let start = start_facts(&env);
    let act_dim = env.action_dim();
    let dt = spec.env.policy_dt();
    let episode_steps = spec.env.episode_steps as usize;
    let steps_of = |s: f64| (s / dt).round() as usize;
    let knot_steps = knot_steps(spec, cfg);

    let (stats, window) = correction_window(policy, spec, evaluated_steps, cfg)?;
    let end = window.end;
    let horizon = (end + steps_of(cfg.settle_seconds)).min(episode_steps);
    let knots = window.len().div_ceil(knot_steps);
    let dim = knots * act_dim;

    let track = !cfg.objective.is_survive();
    // One candidate, corrected over the window, flown to the episode's end.
    let fly_whole = |policy: &mut dyn EvalPolicy, correction: &Vec<f32>| -> Result<Flight> {
        fly(
            policy,
            spec,
            std::slice::from_ref(correction),
            knot_steps,
            window.clone(),
            episode_steps,
            if track { Keep::Errors } else { Keep::Nothing },
        )?
        .into_iter()
        .next()
        .context("no flight")
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ spec.stream.rotate_left(17));
    let mut mean = vec![0.0f64; dim];
    let mut sigma = vec![cfg.sigma; dim];
    let mut best: Option<(f64, Vec<f32>, Flight)> = None;
    let mut iterations = 0;
    let mut full: Option<Flight> = None;
    // The best candidate whose whole episode completes: (cost, correction, window flight,
    // episode).
    let mut completed: Option<(f64, Vec<f32>, Flight, Flight)> = None;
    let mut refine_left: Option<usize> = None;
    // The tracking search runs every iteration.
    let refine = if track {
        cfg.iterations
    } else {
        cfg.refine_iterations
    };
    let cost_of = |f: &Flight| {
        if track {
            f.track_cost(horizon)
        } else {
            f.cost(horizon)
        }
    };
    // The policy's own RMS error over the horizon: the first iteration's first candidate is
    // δ = 0.
    let mut policy_horizon_rms = f64::NAN;
    for it in 0..cfg.iterations {
        iterations = it + 1;
        let mut cands: Vec<Vec<f32>> = Vec::with_capacity(cfg.population);
        // The current mean itself (δ = 0 first: the policy) and the best so far.
        cands.push(mean.iter().map(|&m| m as f32).collect());
        if let Some((_, b, _)) = &best {
            cands.push(b.clone());
        }
        while cands.len() < cfg.population {
            cands.push(
                mean.iter()
                    .zip(&sigma)
                    .map(|(&m, &s)| (m + s * normal(&mut rng)) as f32)
                    .collect(),
            );
        }
        let flights = fly(
            policy,
            spec,
            &cands,
            knot_steps,
            window.clone(),
            horizon,
            Keep::Nothing,
        )?;
        let mut scored: Vec<(f64, usize)> = flights
            .iter()
            .enumerate()
            .map(|(i, f)| (cost_of(f), i))
            .collect();
        scored.sort_by(|x, y| x.0.total_cmp(&y.0));
        let (c0, i0) = scored[0];
        if it == 0 {
            policy_horizon_rms = flights.first().map_or(f64::NAN, |f| f.rms_error);
            // The policy itself is the tracking search's first completed candidate where it
            // completes: flown to the end now if it is not this iteration's best (the best is
            // flown below), so that a later best that crashes after the horizon cannot leave
            // a start the policy completes without a completed correction.
            if let (true, true, Some(f)) = (track, i0 != 0, flights.first()) {
                if !f.failed() {
                    let whole = fly_whole(policy, &cands[0])?;
                    if !whole.failed() {
                        completed = Some((cost_of(f), cands[0].clone(), f.clone(), whole));
                        refine_left.get_or_insert(refine);
                    }
                }
            }
        }
        let improved = best.as_ref().is_none_or(|(c, _, _)| c0 < *c);
        if improved {
            best = Some((c0, cands[i0].clone(), flights[i0].clone()));
        }
        // Fit the next distribution to the elites.
        let elites: Vec<&Vec<f32>> = scored[..cfg.elites]
            .iter()
            .map(|&(_, i)| &cands[i])
            .collect();
        for j in 0..dim {
            let m = elites.iter().map(|e| f64::from(e[j])).sum::<f64>() / elites.len() as f64;
            let v = elites
                .iter()
                .map(|e| (f64::from(e[j]) - m).powi(2))
                .sum::<f64>()
                / elites.len() as f64;
            mean[j] = m;
            sigma[j] = v.sqrt().max(0.02);
        }
        // A new best that survives the scoring horizon: fly it to the episode's end.
        if let (true, Some((c, b, f))) = (improved, &best) {
            if !f.failed() {
                let whole = fly_whole(policy, b)?;
                if whole.failed() {
                    full = Some(whole);
                } else {
                    completed = Some((*c, b.clone(), f.clone(), whole));
                    refine_left.get_or_insert(refine);
                }
            }
        }
        match refine_left {
            Some(0) => break,
            Some(n) => refine_left = Some(n - 1),
            None => {}
        }
    }
    let (cost, correction, window_flight, whole) = match completed {
        Some(c) => c,
        None => {
            let (cost, correction, window_flight) = best.context("no candidate was flown")?;
            // `full`, when set, is the final best's (it is flown whenever a surviving best
            // appears).
            let whole = match full {
                Some(f) => f,
                None => fly_whole(policy, &correction)?,
            };
            (cost, correction, window_flight, whole)
        }
    };
    let corrected = whole
        .finished
        .clone()
        .context("the corrected episode did not finish")?;
    let recovered = matches!(corrected.end, EpisodeEnd::Truncated);
    let recovery = Recovery {
        suite: suite.to_owned(),
        seed: spec.seed,
        stream: spec.stream,
        mass: stats.payload_mass,
        length: stats.cable_length,
        end: end_name(stats.end),
        end_time: stats.length as f64 * dt,
        start,
        correction_from: window.start as f64 * dt,
        recovered,
        corrected_end: end_name(corrected.end),
        corrected_end_time: corrected.length as f64 * dt,
        corrected_rmse: corrected.payload_rmse,
        corrected_window_margin: window_flight.window_margin,
        correction_max: correction
            .iter()
            .fold(0.0f64, |m, &x| m.max(f64::from(x).abs())),
        correction,
        iterations,
        cost,
        horizon_rms: track.then_some([policy_horizon_rms, window_flight.rms_error]),
        corrected_settling_time: settling
            .filter(|_| track && recovered)
            .and_then(|(eps, tau)| crate::metrics::settling_time(&whole.errors, dt, eps, tau)),
        returns: Some(EpisodeReturns {
            policy: stats.episode_return,
            corrected: corrected.episode_return,
            policy_terms: stats.reward_terms,
            corrected_terms: corrected.reward_terms,
        }),
        demonstration: None,
        backplay: None,
        scaled: Vec::new(),
    };
    Ok((recovery, window))
}

/// The corrected flights of every recovered episode, in the recoveries' order, as one set of
/// demonstrations named `source` (`None` when nothing was recovered).
pub fn demonstrations(recoveries: &[Recovery], source: &str) -> Result<Option<Demonstrations>> {
    let mut all: Option<Demonstrations> = None;
    for d in recoveries.iter().filter_map(|r| r.demonstration.as_ref()) {
        match &mut all {
            None => all = Some(d.clone().renamed(source)),
            Some(out) => out.extend(d)?,
        }
    }
    Ok(all)
}

/// A CSV cell: the number, or empty.
fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| x.to_string())
}

/// The mean of `v` (NaN when empty).
fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// One suite's figures with every episode, and without the starts the search could not save.
#[derive(Debug, Clone, Serialize)]
pub struct SuiteSplit {
    /// Suite.
    pub suite: String,
    /// Episodes.
    pub episodes: usize,
    /// Failures of the policy.
    pub failures: usize,
    /// Failures the search saved.
    pub recovered: usize,
    /// Mean total RMSE over all episodes, m.
    pub rmse: f64,
    /// Episodes left when the unsaved starts are set aside.
    pub episodes_saveable: usize,
    /// Policy failures among them (= failures − unsaved).
    pub failures_saveable: usize,
    /// Mean total RMSE over them, m.
    pub rmse_saveable: f64,
}

/// The evaluation's episodes and the search's results of each suite, in the evaluation's
/// order of suites.
fn by_suite<'a>(
    ev: &'a Evaluation,
    recoveries: &'a [Recovery],
) -> Vec<(String, Vec<&'a EpisodeRow>, Vec<&'a Recovery>)> {
    let mut suites: Vec<String> = Vec::new();
    for r in &ev.episodes {
        if !suites.contains(&r.suite) {
            suites.push(r.suite.clone());
        }
    }
    suites
        .into_iter()
        .map(|suite| {
            let rows = ev.episodes.iter().filter(|r| r.suite == suite).collect();
            let recs = recoveries.iter().filter(|r| r.suite == suite).collect();
            (suite, rows, recs)
        })
        .collect()
}

/// Per suite (in the evaluation's order), the figures with and without the unsaved starts.
pub fn split_by_suite(ev: &Evaluation, recoveries: &[Recovery]) -> Vec<SuiteSplit> {
    by_suite(ev, recoveries)
        .into_iter()
        .map(|(suite, rows, recs)| {
            let unsaved = |stream: u64| recs.iter().any(|r| r.stream == stream && !r.recovered);
            let kept: Vec<_> = rows.iter().filter(|r| !unsaved(r.stream)).collect();
            SuiteSplit {
                episodes: rows.len(),
                failures: rows.iter().filter(|r| r.end != "truncated").count(),
                recovered: recs.iter().filter(|r| r.recovered).count(),
                rmse: mean(&rows.iter().map(|r| r.rmse).collect::<Vec<_>>()),
                episodes_saveable: kept.len(),
                failures_saveable: kept.iter().filter(|r| r.end != "truncated").count(),
                rmse_saveable: mean(&kept.iter().map(|r| r.rmse).collect::<Vec<_>>()),
                suite,
            }
        })
        .collect()
}

/// One suite's figures under [`Objective::Track`]: the policy alone (the evaluation's
/// episodes) against each episode flown with its searched correction over the start.
#[derive(Debug, Clone, Serialize)]
pub struct TransientSplit {
    /// Suite.
    pub suite: String,
    /// Episodes.
    pub episodes: usize,
    /// Episodes the policy completes.
    pub completed: usize,
    /// The policy's mean total RMSE over all episodes, m.
    pub rmse: f64,
    /// The policy's mean total RMSE over the episodes it completes, m.
    pub rmse_completed: f64,
    /// The policy's mean RMS payload error over the scoring horizon, m.
    pub horizon_rms: f64,
    /// Episodes that complete with the searched correction.
    pub searched_completed: usize,
    /// Mean total RMSE over all episodes with the searched corrections, m.
    pub searched_rmse: f64,
    /// The same over the episodes that complete with it, m.
    pub searched_rmse_completed: f64,
    /// Mean RMS payload error over the scoring horizon with the searched corrections, m.
    pub searched_horizon_rms: f64,
    /// Hover conditions with a cable (the episodes have a natural period T_n): the episodes
    /// the policy settles (the protocol's ε for τ, completed episodes only), and their mean
    /// T_s/T_n; `None` elsewhere.
    pub settling: Option<SettlingSplit>,
}

/// Settled episodes and their mean T_s/T_n, the policy's and with the searched corrections.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SettlingSplit {
    /// Episodes the policy settles.
    pub settled: usize,
    /// Their mean T_s/T_n (NaN when none settles).
    pub ratio: f64,
    /// Episodes that settle with the searched corrections.
    pub searched_settled: usize,
    /// Their mean T_s/T_n.
    pub searched_ratio: f64,
}

impl TransientSplit {
    /// One line for the terminal.
    pub fn line(&self) -> String {
        let settling = self.settling.map_or_else(String::new, |s| {
            format!(
                "; settled {} → {}, T_s/T_n {:.2} → {:.2}",
                s.settled, s.searched_settled, s.ratio, s.searched_ratio
            )
        });
        format!(
            "{}: the policy {:.2} cm ({}/{} completed; over the start {:.2} cm), with the \
             searched start {:.2} cm ({}/{}; over the start {:.2} cm){settling}",
            self.suite,
            100.0 * self.rmse,
            self.completed,
            self.episodes,
            100.0 * self.horizon_rms,
            100.0 * self.searched_rmse,
            self.searched_completed,
            self.episodes,
            100.0 * self.searched_horizon_rms
        )
    }
}

/// Per suite (in the evaluation's order) of a [`Objective::Track`] search, the policy's
/// figures against the searched ones. Suites without searched episodes are left out.
pub fn transient_by_suite(ev: &Evaluation, recoveries: &[Recovery]) -> Vec<TransientSplit> {
    by_suite(ev, recoveries)
        .into_iter()
        .filter_map(|(suite, rows, recs)| {
            if recs.is_empty() {
                return None;
            }
            let done: Vec<_> = rows.iter().filter(|r| r.end == "truncated").collect();
            let saved: Vec<_> = recs.iter().filter(|r| r.recovered).collect();
            let horizon = |i: usize| {
                mean(
                    &recs
                        .iter()
                        .filter_map(|r| r.horizon_rms.map(|h| h[i]))
                        .collect::<Vec<_>>(),
                )
            };
            Some(TransientSplit {
                episodes: rows.len(),
                completed: done.len(),
                rmse: mean(&rows.iter().map(|r| r.rmse).collect::<Vec<_>>()),
                rmse_completed: mean(&done.iter().map(|r| r.rmse).collect::<Vec<_>>()),
                horizon_rms: horizon(0),
                searched_completed: saved.len(),
                searched_rmse: mean(&recs.iter().map(|r| r.corrected_rmse).collect::<Vec<_>>()),
                searched_rmse_completed: mean(
                    &saved.iter().map(|r| r.corrected_rmse).collect::<Vec<_>>(),
                ),
                searched_horizon_rms: horizon(1),
                settling: settling_split(&rows, &recs),
                suite,
            })
        })
        .collect()
}

/// The settling figures of one condition's episodes (`rows`, the policy's) and their searched
/// counterparts, for a hover condition with a cable; `None` otherwise.
fn settling_split(rows: &[&EpisodeRow], recs: &[&Recovery]) -> Option<SettlingSplit> {
    if rows.iter().all(|r| r.natural_period.is_none()) {
        return None;
    }
    let policy: Vec<f64> = rows.iter().filter_map(|r| r.settling_ratio).collect();
    let searched: Vec<f64> = recs
        .iter()
        .filter_map(|r| {
            let tn = rows
                .iter()
                .find(|row| row.stream == r.stream)?
                .natural_period?;
            r.corrected_settling_time.map(|ts| ts / tn)
        })
        .collect();
    Some(SettlingSplit {
        settled: policy.len(),
        ratio: mean(&policy),
        searched_settled: searched.len(),
        searched_ratio: mean(&searched),
    })
}

/// Writes `recoveries.csv`, `recoveries.json` and `recoveries.md` into `dir`; returns the
/// Markdown file's path.
pub fn write_report(
    dir: &std::path::Path,
    ev: &Evaluation,
    recoveries: &[Recovery],
    oracle: &OracleConfig,
    command: &str,
) -> Result<std::path::PathBuf> {
    use std::fmt::Write as _;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut csv = String::from(
        "suite,seed,stream,mass,length,end,end_time,payload_error,payload_speed_error,\
         cable_tilt_deg,quad_horizontal_offset,action_delay,correction_from,recovered,corrected_end,\
         corrected_end_time,corrected_rmse,corrected_window_margin,correction_max,iterations,\
         policy_horizon_rms,corrected_horizon_rms,corrected_settling_time,policy_return,\
         corrected_return\n",
    );
    for r in recoveries {
        let s = &r.start;
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.suite,
            r.seed,
            r.stream,
            r.mass,
            r.length,
            r.end,
            r.end_time,
            s.payload_error,
            s.payload_speed_error,
            s.cable_tilt_deg,
            s.quad_horizontal_offset,
            s.action_delay,
            r.correction_from,
            r.recovered,
            r.corrected_end,
            r.corrected_end_time,
            r.corrected_rmse,
            r.corrected_window_margin,
            r.correction_max,
            r.iterations,
            opt(r.horizon_rms.map(|h| h[0])),
            opt(r.horizon_rms.map(|h| h[1])),
            opt(r.corrected_settling_time),
            opt(r.returns.map(|x| x.policy)),
            opt(r.returns.map(|x| x.corrected))
        );
    }
    write_file(dir, "recoveries.csv", csv.as_bytes())?;
    if recoveries.iter().any(|r| !r.scaled.is_empty()) {
        write_file(dir, "scaled.csv", scaled_csv(recoveries).as_bytes())?;
    }
    let splits = split_by_suite(ev, recoveries);
    let transient = match oracle.objective {
        Objective::Survive => None,
        Objective::Track { window_seconds } => {
            Some((window_seconds, transient_by_suite(ev, recoveries)))
        }
    };
    let suites = match &transient {
        None => serde_json::to_value(&splits),
        Some((_, t)) => serde_json::to_value(t),
    }
    .context("cannot encode the suites' figures")?;
    let json = serde_json::json!({
        "oracle": oracle,
        "protocol": ev.protocol,
        "recoveries": recoveries,
        "suites": suites,
    });
    write_file(
        dir,
        "recoveries.json",
        serde_json::to_string_pretty(&json)
            .context("cannot encode the recoveries")?
            .as_bytes(),
    )?;
    if let Some((window_seconds, t)) = transient {
        return write_transient_report(dir, ev, recoveries, &t, oracle, window_seconds, command);
    }

    let mut md = String::new();
    let saved = recoveries.iter().filter(|r| r.recovered).count();
    let _ = writeln!(
        md,
        "# Failed episodes: could any controller have saved them?\n"
    );
    let _ = writeln!(md, "Command: `{command}`\n");
    let _ = writeln!(
        md,
        "Every episode the policy loses is searched with the true simulator (the episode's own \
         draws and state): the cross-entropy method over an additive correction of the policy's \
         action, piecewise constant over {:.0} ms knots, from the start (or {:.1} s before a later \
         failure) to {:.1} s past the failure, scored over a further {:.1} s with the policy \
         alone; {} candidates × up to {} \
         iterations, stopping {} a corrected episode completes. *Recovered*: the corrected \
         episode completes, so a controller that saves the start exists. *Not recovered*: the \
         search found none (evidence, not proof).\n",
        oracle.knot_seconds * 1000.0,
        oracle.lookback_seconds,
        oracle.margin_seconds,
        oracle.settle_seconds,
        oracle.population,
        oracle.iterations,
        if oracle.refine_iterations == 0 {
            "once".to_owned()
        } else {
            format!(
                "{} iterations after (refining the best whose episode completes)",
                oracle.refine_iterations
            )
        }
    );
    let _ = writeln!(
        md,
        "{} failures, {saved} recovered, {} not.\n",
        recoveries.len(),
        recoveries.len() - saved
    );
    let _ = writeln!(
        md,
        "| suite | episodes | failures | recovered | RMSE all [cm] | without unsaved starts: episodes | failures | RMSE [cm] |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for s in &splits {
        if s.failures == 0 {
            continue;
        }
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.2} | {} | {} | {:.2} |",
            s.suite,
            s.episodes,
            s.failures,
            s.recovered,
            100.0 * s.rmse,
            s.episodes_saveable,
            s.failures_saveable,
            100.0 * s.rmse_saveable
        );
    }
    let _ = writeln!(
        md,
        "\n| suite | stream | m_P | l | end | t [s] | e₀ [cm] | ‖v_P − v_P^d‖₀ [m/s] | cable tilt [°] | quad offset [cm] | delay [ms] | window from [s] | recovered | corrected end | t [s] | window margin | max δ |"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in recoveries {
        let s = &r.start;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {:.2} | {:.1} | {:.2} | {:.1} | {:.1} | {:.0} | {:.2} | {} | {} | {:.2} | {:.2} | {:.2} |",
            r.suite,
            r.stream,
            r.mass,
            r.length,
            r.end,
            r.end_time,
            100.0 * s.payload_error,
            s.payload_speed_error,
            s.cable_tilt_deg,
            100.0 * s.quad_horizontal_offset,
            1000.0 * s.action_delay,
            r.correction_from,
            if r.recovered { "yes" } else { "**no**" },
            r.corrected_end,
            r.corrected_end_time,
            r.corrected_window_margin,
            r.correction_max
        );
    }
    write_file(dir, "recoveries.md", md.as_bytes())?;
    Ok(dir.join("recoveries.md"))
}

/// The training reward of the policy's flights against the searched ones, per suite, over the
/// episodes that both complete (the searched objective is the payload error alone; the reward
/// the policy was trained on weighs more than that): the Markdown section of
/// [`write_transient_report`]. Nothing where no recovery carries its returns (journals
/// written before they were recorded).
fn write_returns(md: &mut String, recoveries: &[Recovery], splits: &[TransientSplit]) {
    use std::fmt::Write as _;
    let suites: Vec<&str> = splits.iter().map(|s| s.suite.as_str()).collect();
    let both = |suite: &str| -> Vec<EpisodeReturns> {
        recoveries
            .iter()
            .filter(|r| r.suite == suite && r.recovered && r.end == "truncated")
            .filter_map(|r| r.returns)
            .collect()
    };
    if suites.iter().all(|s| both(s).is_empty()) {
        return;
    }
    let _ = writeln!(
        md,
        "\nThe training reward (the run's reward configuration, undiscounted sum over the episode) \
         of the episodes both the policy and its searched correction complete; then each \
         weighted reward term's mean per step, the policy's → the searched flight's.\n"
    );
    let terms = RewardTerm::ALL
        .iter()
        .map(|t| format!(" {} |", t.name()))
        .collect::<String>();
    let _ = writeln!(
        md,
        "| suite | episodes | policy: return | searched: return | searched higher |{terms}"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---|---|{}",
        "---|".repeat(RewardTerm::COUNT)
    );
    for suite in suites {
        let rs = both(suite);
        if rs.is_empty() {
            continue;
        }
        let avg = |f: &dyn Fn(&EpisodeReturns) -> f64| mean(&rs.iter().map(f).collect::<Vec<_>>());
        let cells = RewardTerm::ALL
            .iter()
            .map(|&t| {
                format!(
                    " {:.4} → {:.4} |",
                    avg(&|x| x.policy_terms[t]),
                    avg(&|x| x.corrected_terms[t])
                )
            })
            .collect::<String>();
        let _ = writeln!(
            md,
            "| {suite} | {} | {:.1} | {:.1} | {} |{cells}",
            rs.len(),
            avg(&|x| x.policy),
            avg(&|x| x.corrected),
            rs.iter().filter(|x| x.corrected > x.policy).count()
        );
    }
}

/// Writes `bytes` to `dir/name`.
fn write_file(dir: &std::path::Path, name: &str, bytes: &[u8]) -> Result<()> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))
}

/// [`write_report`]'s Markdown for a [`Objective::Track`] search, whose per-suite figures are
/// `splits`.
fn write_transient_report(
    dir: &std::path::Path,
    ev: &Evaluation,
    recoveries: &[Recovery],
    splits: &[TransientSplit],
    oracle: &OracleConfig,
    window_seconds: f64,
    command: &str,
) -> Result<std::path::PathBuf> {
    use std::fmt::Write as _;
    let mut md = String::new();
    let _ = writeln!(md, "# How low can the start's error go?\n");
    let _ = writeln!(md, "Command: `{command}`\n");
    let _ = writeln!(
        md,
        "Every episode is searched with the true simulator (the episode's own draws and state): \
         the cross-entropy method over an additive correction of the policy's action, piecewise \
         constant over {:.0} ms knots, over the episode's first {window_seconds:.1} s; a candidate \
         scores its RMS payload error over those seconds and a further {:.1} s with the policy \
         alone (surviving first); {} candidates × {} iterations; the best correction is kept only \
         if its episode, flown to the end with the policy after the window, completes (where \
         none does, the lowest-cost correction is flown to its end). *Searched*: the episodes \
         flown so. Each searched figure is one that a controller reaches from the same starts \
         (the correction over the start, the policy after it): it bounds the best possible \
         from above, not from below.\n",
        oracle.knot_seconds * 1000.0,
        oracle.settle_seconds,
        oracle.population,
        oracle.iterations,
    );
    let horizon = window_seconds + oracle.settle_seconds;
    let _ = writeln!(
        md,
        "| suite | episodes | policy: completed | RMSE all [cm] | RMSE completed [cm] | RMS over the first {horizon:.1} s [cm] | searched: completed | RMSE all [cm] | RMSE completed [cm] | RMS over the first {horizon:.1} s [cm] |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for s in splits {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {} | {:.2} | {:.2} | {:.2} |",
            s.suite,
            s.episodes,
            s.completed,
            100.0 * s.rmse,
            100.0 * s.rmse_completed,
            100.0 * s.horizon_rms,
            s.searched_completed,
            100.0 * s.searched_rmse,
            100.0 * s.searched_rmse_completed,
            100.0 * s.searched_horizon_rms
        );
    }
    if splits.iter().any(|s| s.settling.is_some()) {
        let _ = writeln!(
            md,
            "\nHover conditions: episodes settled within ε = {:.0} cm for τ = {:.1} s (completed \
             ones), and their mean T_s/T_n.\n",
            100.0 * ev.protocol.settling_eps,
            ev.protocol.settling_tau
        );
        let _ = writeln!(
            md,
            "| suite | policy: settled | T_s/T_n | searched: settled | T_s/T_n |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|");
        for (s, t) in splits.iter().filter_map(|s| s.settling.map(|t| (s, t))) {
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} | {} | {:.2} |",
                s.suite, t.settled, t.ratio, t.searched_settled, t.searched_ratio
            );
        }
    }
    write_returns(&mut md, recoveries, splits);
    let _ = writeln!(
        md,
        "\nPer episode (the RMS over the first {horizon:.1} s covers the steps flown, for an episode \
         that ends sooner):\n\n| suite | stream | m_P | l | e₀ [cm] | cable tilt [°] | quad offset [cm] | policy: end | t [s] | RMSE [cm] | RMS over the first {horizon:.1} s [cm] | T_s [s] | searched: end | t [s] | RMSE [cm] | RMS over the first {horizon:.1} s [cm] | T_s [s] | max δ |"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in recoveries {
        let s = &r.start;
        let row = ev
            .episodes
            .iter()
            .find(|e| e.suite == r.suite && e.stream == r.stream);
        let policy_rmse = row.map_or(f64::NAN, |e| e.rmse);
        let ts = |t: Option<f64>| t.map_or_else(|| "—".to_owned(), |t| format!("{t:.2}"));
        let [hp, hs] = r.horizon_rms.unwrap_or([f64::NAN; 2]);
        let _ = writeln!(
            md,
"| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {:.2} | {:.2} | {:.2} | {} | {} | {:.2} | {:.2} | {:.2} | {} | {:.2} |",
            r.suite,
            r.stream,
            r.mass,
            r.length,
            100.0 * s.payload_error,
            s.cable_tilt_deg,
            100.0 * s.quad_horizontal_offset,
            r.end,
            r.end_time,
            100.0 * policy_rmse,
            100.0 * hp,
            ts(row.and_then(|e| e.settling_time)),
            r.corrected_end,
            r.corrected_end_time,
            100.0 * r.corrected_rmse,
            100.0 * hs,
            ts(r.corrected_settling_time),
            r.correction_max
        );
    }
    write_file(dir, "recoveries.md", md.as_bytes())?;
    Ok(dir.join("recoveries.md"))
}

/// One flight of a backplay file handed to the policy at one point ([`handover`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Handover {
    /// The flight's index in the file.
    pub flight: usize,
    /// Where it came from.
    pub source: String,
    /// The hand-over point as a fraction of the flight's recorded steps.
    pub fraction: f64,
    /// The recorded steps flown before the hand-over.
    pub step: usize,
    /// The episode completed (truncated at its end, or `seconds` after the hand-over).
    pub completed: bool,
    /// How it ended.
    pub end: String,
    /// When, s from the episode's start.
    pub end_time: f64,
}

/// From how far along a recorded saving flight can the policy take over and still finish
/// it? For every flight of `b` and every fraction `f` of its recorded steps, the recorded
/// actions are flown up to `round(f · steps)` in the policy's environment as evaluations fly
/// it (no training settings, no impulse disturbances), then the policy's deterministic
/// action to the episode's end, or `seconds` past the hand-over. The flights of one fraction
/// fly in lockstep, one batched policy call per step, split over `threads`.
pub fn handover(
    policy: &LoadedPolicy,
    b: &Backplay,
    fractions: &[f64],
    seconds: Option<f64>,
    threads: usize,
) -> Result<Vec<Handover>> {
    ensure!(!fractions.is_empty(), "handover: no fractions");
    for &f in fractions {
        ensure!(
            f.is_finite() && (0.0..=1.0).contains(&f),
            "handover fraction {f}: a fraction in 0..=1"
        );
    }
    if let Some(t) = seconds {
        ensure!(
            t.is_finite() && t > 0.0,
            "handover seconds {t}: a positive time"
        );
    }
    let mut env_cfg = policy.env.without_training_emphasis();
    env_cfg.disturbances.enabled = false;
    b.check_env(&env_cfg, "handover")?;
    let env_cfg = Arc::new(env_cfg);
    let dt = env_cfg.policy_dt();
    let limit = seconds.map(|t| (t / dt).round() as usize);
    let jobs: Vec<(usize, f64)> = fractions
        .iter()
        .flat_map(|&f| (0..b.len()).map(move |i| (i, f)))
        .collect();
    let threads = threads.clamp(1, jobs.len().max(1));
    let per = jobs.len().div_ceil(threads);
    let out: Vec<Result<Vec<Handover>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = jobs
            .chunks(per.max(1))
            .map(|chunk| {
                let env_cfg = Arc::clone(&env_cfg);
                scope.spawn(move || -> Result<Vec<Handover>> {
                    let mut pol = (policy.factory)()?;
                    let mut envs = Vec::with_capacity(chunk.len());
                    let mut obs_of = Vec::with_capacity(chunk.len());
                    let mut rows = Vec::with_capacity(chunk.len());
                    for &(i, f) in chunk {
                        let mut env = Env::new(Arc::clone(&env_cfg), 0, i as u64)
                            .context("the evaluation environment")?;
                        let mut o = vec![0.0; env.obs_dim()];
                        let (flight, _) = b.flight(i).context("no such flight")?;
                        let k = (f * b.flight_steps(i) as f64).round() as usize;
                        let alive = env.start_along(b, i, k, &mut o)?;
                        rows.push(Handover {
                            flight: i,
                            source: flight.source.clone(),
                            fraction: f,
                            step: k,
                            completed: false,
                            end: if alive {
                                String::new()
                            } else {
                                "replay".to_owned()
                            },
                            end_time: env.steps() as f64 * dt,
                        });
                        envs.push(env);
                        obs_of.push(o);
                    }
                    let mut active: Vec<usize> = (0..envs.len())
                        .filter(|&j| rows[j].end.is_empty())
                        .collect();
                    let mut obs = Vec::new();
                    let mut actions = Vec::new();
                    while !active.is_empty() {
                        obs.clear();
                        for &j in &active {
                            obs.extend_from_slice(&obs_of[j]);
                        }
                        pol.act(&obs, active.len(), &mut actions)?;
                        let a = b.action_dim();
                        ensure!(
                            actions.len() == active.len() * a,
                            "the policy returned {} values for {} actions of {a}",
                            actions.len(),
                            active.len()
                        );
                        for (n, &j) in active.iter().enumerate() {
                            let step =
                                envs[j].step(&actions[n * a..(n + 1) * a], &mut obs_of[j])?;
                            let t = envs[j].steps() as usize;
                            let row = &mut rows[j];
                            if let Some(done) = step.finished {
                                row.end = end_name(done.end);
                                row.completed = row.end == "truncated";
                                row.end_time = t as f64 * dt;
                            } else if limit.is_some_and(|l| t >= row.step + l) {
                                row.end = "handover_limit".to_owned();
                                row.completed = true;
                                row.end_time = t as f64 * dt;
                            }
                        }
                        active.retain(|&j| rows[j].end.is_empty());
                    }
                    Ok(rows)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a handover thread panicked")))
            })
            .collect()
    });
    let mut all = Vec::with_capacity(jobs.len());
    for r in out {
        all.extend(r?);
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `recover --backplay`: each recovered episode's flight is recorded from its first step
    /// to the correction window's end, and it is the saving flight to the bit: its draws are
    /// the evaluation episode's, and its actions flown open-loop in that episode's own
    /// environment (the same sensor noise), then the policy alone, complete the episode.
    #[test]
    fn a_flight_recorded_for_backplay_is_the_saving_flight() {
        let p = crate::policy::from_path(
            &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/results/study/final-s1/run"),
            false,
        )
        .expect("the study's final-s1 policy");
        let proto = ProtocolConfig {
            episodes: 24,
            suites: vec!["tracking".to_owned()],
            tracking_seconds: Some(1.0),
            seed: 7_200_001,
            threads: 2,
            ..ProtocolConfig::default()
        };
        let search = OracleConfig {
            population: 12,
            elites: 3,
            iterations: 4,
            margin_seconds: 0.3,
            settle_seconds: 0.3,
            threads: 2,
            demonstrations: true,
            backplay: true,
            ..OracleConfig::default()
        };
        let (_, recs) = recover_failures(&p, &proto, &search, &|_, _| {}).expect("search");
        let saved: Vec<&Recovery> = recs.iter().filter(|r| r.recovered).collect();
        assert!(!saved.is_empty(), "a saved start to record: {recs:?}");
        for r in &recs {
            assert_eq!(r.backplay.is_some(), r.recovered, "stream {}", r.stream);
        }
        let b = backplay(&recs, &p.env)
            .expect("the flights")
            .expect("some flights");
        assert_eq!(b.len(), saved.len());
        let batches = protocol::plan(&p.env, &proto).expect("plan");
        let mut pol = (p.factory)().expect("policy");
        let dt = p.env.policy_dt();
        for (i, r) in saved.iter().enumerate() {
            let (f, episode) = b.flight(i).expect("flight");
            let spec = batches
                .iter()
                .filter(|x| x.group.name == r.suite)
                .flat_map(|x| &x.specs)
                .find(|s| s.stream == r.stream)
                .expect("the episode's spec");
            let mut obs = Vec::new();
            let mut env = new_env(spec, &mut obs).expect("env");
            assert_eq!(env.episode(), episode, "stream {}", r.stream);
            // The same flight recorded both: the demonstration's actions are the backplay
            // flight's over the correction window.
            let d = r.demonstration.as_ref().expect("the demonstration rows");
            let from = (r.correction_from / dt).round() as usize * 4;
            assert_eq!(d.actions(), &f.actions[from..from + d.actions().len()]);
            let steps = f.actions.len() / env.action_dim();
            assert!(
                steps as f64 * dt + 1e-9 >= r.end_time,
                "the flight covers the policy's failure at {} s ({steps} steps)",
                r.end_time
            );
            let mut out = Vec::new();
            let mut end = None;
            for t in 0..spec.env.episode_steps as usize {
                let a: Vec<f32> = if t < steps {
                    f.actions[t * 4..(t + 1) * 4].to_vec()
                } else {
                    pol.act(&obs, 1, &mut out).expect("act");
                    out.clone()
                };
                let step = env.step(&a, &mut obs).expect("step");
                if let Some(done) = step.finished {
                    end = Some(end_name(done.end));
                    break;
                }
            }
            assert_eq!(end.as_deref(), Some("truncated"), "stream {}", r.stream);
        }
        // The hand-over probe flies every flight at every fraction from the asked step.
        let rows = handover(&p, &b, &[0.0, 0.5, 1.0], Some(0.5), 2).expect("handover");
        assert_eq!(rows.len(), 3 * b.len());
        for r in &rows {
            let (f, _) = b.flight(r.flight).expect("flight");
            let steps = f.actions.len() / 4;
            assert_eq!(r.step, (r.fraction * steps as f64).round() as usize);
            assert!(r.end_time + 1e-9 >= r.step as f64 * dt, "{r:?}");
            assert!(r.end_time <= r.step as f64 * dt + 0.5 + 1e-9, "{r:?}");
            assert_eq!(
                r.completed,
                r.end == "handover_limit" || r.end == "truncated"
            );
        }
        for bad in [-0.1, 1.5, f64::NAN] {
            assert!(handover(&p, &b, &[bad], None, 1).is_err(), "{bad}");
        }
        assert!(handover(&p, &b, &[0.5], Some(0.0), 1).is_err());
        // What was recorded under the reference queue could not be flown again as recorded.
        let mut queue = p.env.clone();
        queue.action.delay = roverfly_common::env::DelayModel::ReferenceQueue;
        let e = b.check_env(&queue, "test").expect_err("queue").to_string();
        assert!(e.contains("clean"), "{e}");
    }
}
