//! `roverfly-eval`: evaluates RoVerFly policies with the paper's protocol.
//!
//! - `roverfly-eval run SOURCE`: a run folder (latest checkpoint, or `--best`), a checkpoint
//!   folder, a `policy.safetensors` snapshot, or an `.onnx` policy (flown in the
//!   reference-compatible profile).
//! - `roverfly-eval ablation SOURCE...`: the history ablation table over policies trained
//!   with different H.
//! - `roverfly-eval follow --run NAME`: evaluates a live run's versions over Zenoh.
//! - `roverfly-eval recover SOURCE`: searches each failed episode, with the true simulator,
//!   for a correction that saves it (`--objective track`: each episode for the lowest error
//!   over its start).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{ensure, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use roverfly_common::config;
use roverfly_common::env::EnvConfig;
use roverfly_eval::follow::{self, FollowOptions};
use roverfly_eval::policy::{self, LoadedPolicy};
use roverfly_eval::protocol::{self, ProtocolConfig};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use roverfly_eval::report;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(
    name = "roverfly-eval",
    version,
    about = "Evaluate RoVerFly policies with the paper's protocol"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

/// The protocol's size and seeds.
#[derive(Args, Debug, Clone)]
struct ProtocolArgs {
    /// Suites to run, comma-separated: tracking, impulses, hover, grid (default: all for
    /// `run` and `recover`, tracking for `ablation` and `follow`; `roverfly-eval suites` lists
    /// them).
    #[arg(long, value_delimiter = ',')]
    suites: Vec<String>,
    /// Seed of the evaluation episodes (must differ from the training seeds).
    #[arg(long, default_value_t = 9_000_001)]
    seed: u64,
    /// Episodes per condition for tracking, impulses and hover (default 16; 4 for `follow`).
    #[arg(long)]
    episodes: Option<usize>,
    /// Episodes per (m_P, l) grid cell, for each of tracking and hover.
    #[arg(long, default_value_t = 4)]
    grid_episodes: usize,
    /// Grid payload masses, kg.
    #[arg(long, value_delimiter = ',', default_values_t = vec![0.0, 0.05, 0.1, 0.15, 0.2])]
    grid_mass: Vec<f64>,
    /// Grid cable lengths, m.
    #[arg(long, value_delimiter = ',', default_values_t = vec![0.0, 0.25, 0.5, 0.75, 1.0])]
    grid_length: Vec<f64>,
    /// Hover episode length, s.
    #[arg(long, default_value_t = 10.0)]
    hover_seconds: f64,
    /// Settling band ε, m (the paper's 0.01).
    #[arg(long, default_value_t = protocol::SETTLING_EPS)]
    settling_eps: f64,
    /// Settling window τ, s (the paper's 0.5).
    #[arg(long, default_value_t = protocol::SETTLING_TAU)]
    settling_tau: f64,
    /// Tracking episode length, s (default: the environment's, 30 s).
    #[arg(long)]
    tracking_seconds: Option<f64>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Change the evaluation environment, `env.KEY=VALUE`; with `follow`, also the Zenoh
    /// session, `net.KEY=VALUE` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

impl ProtocolArgs {
    /// The protocol these options ask for; without `--suites`, `default_suites` (`None`: all).
    fn protocol(
        &self,
        default_suites: Option<&[&str]>,
        default_episodes: usize,
    ) -> Result<ProtocolConfig> {
        let suites: Vec<String> = if self.suites.is_empty() {
            match default_suites {
                Some(names) => names.iter().map(|s| (*s).to_owned()).collect(),
                None => protocol::SUITES
                    .iter()
                    .map(|s| s.name().to_owned())
                    .collect(),
            }
        } else {
            self.suites.clone()
        };
        let mut p = ProtocolConfig {
            seed: self.seed,
            episodes: self.episodes.unwrap_or(default_episodes),
            suites,
            grid_mass: self.grid_mass.clone(),
            grid_length: self.grid_length.clone(),
            grid_episodes: self.grid_episodes,
            hover_seconds: self.hover_seconds,
            settling_eps: self.settling_eps,
            settling_tau: self.settling_tau,
            tracking_seconds: self.tracking_seconds,
            ..ProtocolConfig::default()
        };
        if let Some(t) = self.threads {
            p.threads = t;
        }
        p.validate()?;
        Ok(p)
    }

    /// The `env.*` settings (without the prefix) and the `net.*` ones (with it); anything
    /// else is refused, and `net.*` only where `net_ok`.
    fn split_sets(&self, net_ok: bool) -> Result<(Vec<String>, Vec<String>)> {
        let (mut env, mut net) = (Vec::new(), Vec::new());
        for s in &self.sets {
            if let Some(rest) = s.strip_prefix("env.") {
                env.push(rest.to_owned());
            } else if net_ok && s.starts_with("net.") {
                net.push(s.clone());
            } else {
                anyhow::bail!(
                    "--set {s}: the evaluator takes env.* keys{}",
                    if net_ok { " and net.* keys" } else { "" }
                );
            }
        }
        Ok((env, net))
    }

    fn apply_env(&self, mut policy: LoadedPolicy) -> Result<LoadedPolicy> {
        let (sets, _) = self.split_sets(false)?;
        if sets.is_empty() {
            return Ok(policy);
        }
        let env = with_env_sets(&policy.env, &sets)?;
        // Whatever `without_training_emphasis` removes, `--set` may not put back.
        ensure!(
            env == env.without_training_emphasis(),
            "--set env.training.… or the randomisation's corner and no-payload fractions: \
             training-only settings never act in an evaluation"
        );
        let layout = roverfly_common::env::Env::new(std::sync::Arc::new(env.clone()), 0, 0)
            .context("--set made the evaluation environment invalid")?
            .layout()
            .clone();
        let before = roverfly_common::env::Env::new(std::sync::Arc::new(policy.env.clone()), 0, 0)?
            .layout()
            .clone();
        ensure!(
            layout == before,
            "--set changed the observation the policy reads ({} entries, H = {}, F = {} instead of {}, {}, {})",
            layout.dim,
            layout.history,
            layout.preview,
            before.dim,
            before.history,
            before.preview
        );
        policy.env = env;
        Ok(policy)
    }
}

fn with_env_sets(env: &EnvConfig, sets: &[String]) -> Result<EnvConfig> {
    EnvConfig::from_table_with_overrides(config::to_table(env)?, sets).context("--set")
}

/// `recover --objective`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ObjectiveArg {
    /// Save the failures.
    Survive,
    /// Lower every episode's error over its start.
    Track,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Evaluate one policy: the paper's tracking, impulse, hover and grid suites.
    Run {
        /// Run folder, checkpoint folder, policy.safetensors, or an .onnx file.
        source: PathBuf,
        /// Take the run's `checkpoints/best/` instead of its latest checkpoint.
        #[arg(long)]
        best: bool,
        /// Output folder (default: `<run>/eval/<name>` for runs, `eval/<name>` otherwise).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        protocol: ProtocolArgs,
    },
    /// The history ablation: the tracking suites for policies trained with different H.
    Ablation {
        /// Run folders (or any sources `run` takes), one per H.
        #[arg(required = true)]
        sources: Vec<PathBuf>,
        /// Take each run's `checkpoints/best/`.
        #[arg(long)]
        best: bool,
        /// Output folder.
        #[arg(long, default_value = "eval/ablation")]
        out: PathBuf,
        #[command(flatten)]
        protocol: ProtocolArgs,
    },
    /// Search every failed episode of `run`'s protocol for a correction that saves it (the
    /// true simulator, the episode's own draws): which starts any controller could have
    /// recovered, which it could not, and the figures with and without the latter.
    Recover {
        /// Run folder, checkpoint folder, policy.safetensors, or an .onnx file.
        source: PathBuf,
        /// Take the run's `checkpoints/best/` instead of its latest checkpoint.
        #[arg(long)]
        best: bool,
        /// Output folder (default: `<run>/eval/<name>/recover` for runs). Each searched
        /// failure is appended to its `recoveries.journal.jsonl` as soon as it is found; the
        /// same command run again (after a crash or Ctrl-C) takes those from the journal and
        /// searches only the rest.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Discard the output folder's journal and search every failure afresh.
        #[arg(long)]
        fresh: bool,
        /// Candidates per search iteration.
        #[arg(long, default_value_t = 64)]
        population: usize,
        /// Search iterations at most.
        #[arg(long, default_value_t = 40)]
        iterations: usize,
        /// Go on for this many iterations after the first corrected episode that completes,
        /// keeping the lowest-cost correction whose episode completes (a wider margin to the
        /// bounds; recorded demonstrations are then less of a narrow escape).
        #[arg(long, default_value_t = 0)]
        refine: usize,
        /// The correction window ends this long after the policy's failure, s.
        #[arg(long, default_value_t = 1.0)]
        margin_seconds: f64,
        /// What to search for: `survive` (the failures, for a correction that saves them) or
        /// `track` (every episode, for the correction over its first `--window-seconds` with
        /// the lowest RMS payload error over the window and `--settle-seconds` after it whose
        /// episode still completes: how low the start's error can go).
        #[arg(long, value_enum, default_value_t = ObjectiveArg::Survive)]
        objective: ObjectiveArg,
        /// Search only the episodes of these conditions, comma-separated (e.g.
        /// `tracking/payload`; default: every condition the protocol flies).
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// With `--objective track`: the correction window from the episode's start, s.
        #[arg(long, default_value_t = 3.0)]
        window_seconds: f64,
        /// Candidates are scored this long past the window, the policy alone, s.
        #[arg(long, default_value_t = 2.0)]
        settle_seconds: f64,
        /// Length of one correction knot, s.
        #[arg(long, default_value_t = 0.05)]
        knot_seconds: f64,
        /// Also write the recovered episodes' corrected flights (each step's observation and
        /// the corrected action flown there, over the correction window) to this
        /// safetensors file (gzip-compressed if it ends in `.gz`), for `ppo.demonstrations`. Record them at evaluation seeds that no
        /// policy is judged by (`--seed`).
        #[arg(long)]
        demonstrations: Option<PathBuf>,
        /// Record the demonstrations with this observation history instead of the policy's
        /// (the same flights: the policy reads its own history cut from the longer one), so
        /// that rows flown by an H = 5 policy serve a policy trained with H = 10.
        #[arg(long, requires = "demonstrations")]
        record_history: Option<usize>,
        /// Take every failure's correction from this earlier search's `recoveries.json`
        /// (or `.json.gz`) of the same policy, protocol and search settings instead of
        /// searching: the evaluation and each failure's flights are flown again, for a
        /// fraction of the search's time (with `--demonstrations`, to record them anew, e.g.
        /// under `--record-history`); a saved flight that no longer completes is refused. No
        /// journal is kept.
        #[arg(long, conflicts_with = "fresh")]
        replay: Option<PathBuf>,
        /// Fly every recovered episode again with its correction times each of these
        /// factors, comma-separated (e.g. `0,0.25,0.5,0.75,1`; 0 is the policy alone), into
        /// `scaled.csv`: is the way from the policy's flight to the saving one downhill?
        #[arg(long, value_delimiter = ',')]
        correction_scales: Vec<f64>,
        /// Also write the recovered episodes' corrected flights for backplay (each
        /// episode's draws and the actions flown from its first step to the end of the
        /// correction) to this gzip-compressed file, for `env.training.backplay_file`.
        /// Record them at evaluation seeds that no policy is judged by (`--seed`).
        #[arg(long)]
        backplay: Option<PathBuf>,
        #[command(flatten)]
        protocol: ProtocolArgs,
    },
    /// From how far along recorded saving flights (`recover --backplay`) can a policy take
    /// over and still finish them? For every flight and hand-over fraction of its recorded
    /// steps: the recorded actions up to there, then the policy alone (deterministic) to the
    /// episode's end; completions per fraction, and `handover.csv` with every flight.
    Handover {
        /// Run folder, checkpoint folder, policy.safetensors or .onnx file.
        source: PathBuf,
        /// Take the run's `checkpoints/best/` instead of its latest checkpoint.
        #[arg(long)]
        best: bool,
        /// The backplay file.
        #[arg(long)]
        backplay: PathBuf,
        /// Hand-over points, fractions of each flight's recorded steps, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "0,0.25,0.5,0.75,1")]
        fractions: Vec<f64>,
        /// Count a flight as finished this long after the hand-over, s (default: the
        /// episode's end).
        #[arg(long)]
        seconds: Option<f64>,
        /// Worker threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Folder for `handover.csv` (default: print the summary only).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Merge backplay files (`recover --backplay` at several seeds, or of successive
    /// policies) into one, for `env.training.backplay_file`: the flights in the order given.
    MergeBackplay {
        /// The files to merge, two or more.
        #[arg(required = true, num_args = 2..)]
        files: Vec<PathBuf>,
        /// The file to write; it must not be one of the inputs.
        #[arg(long)]
        out: PathBuf,
    },
    /// Export a policy's deterministic action to ONNX (observation in, action and value out,
    /// the normaliser folded in as the first operation), and check the written file against
    /// the Rust forward pass.
    Export {
        /// Run folder, checkpoint folder or policy.safetensors.
        source: PathBuf,
        /// Take the run's `checkpoints/best/` instead of its latest checkpoint.
        #[arg(long)]
        best: bool,
        /// The .onnx file to write.
        #[arg(long)]
        out: PathBuf,
        /// Also write the check's observations with the Rust policy's actions and values as
        /// JSON (`{"obs_dim", "action_dim", "obs", "action", "value"}`, row-major), for checking
        /// the file in another runtime (`tests/python/onnxruntime_check.py`).
        #[arg(long)]
        check_data: Option<PathBuf>,
    },
    /// Merge demonstration files recorded under the same environment (e.g. `recover
    /// --demonstrations` at several seeds, or of successive policies) into one, for
    /// `ppo.demonstrations.file`: the rows in the order given, each file checked as it is read.
    MergeDemonstrations {
        /// The files to merge, two or more.
        #[arg(required = true, num_args = 2..)]
        files: Vec<PathBuf>,
        /// The file to write (gzip-compressed if it ends in `.gz`); it must not be one of the
        /// inputs.
        #[arg(long)]
        out: PathBuf,
    },
    /// List the evaluation suites.
    Suites,
    /// Follow a live run over Zenoh and evaluate its new versions as they appear.
    Follow {
        /// The run's name (the learner's `run_name`).
        #[arg(long)]
        run: String,
        /// Evaluate every k-th version (a version at least k after the last evaluated one).
        #[arg(long, default_value_t = 1)]
        every: u64,
        /// Stop after this many evaluations.
        #[arg(long)]
        max_evals: Option<usize>,
        /// Stop when no new version arrives for this many seconds.
        #[arg(long)]
        idle_exit: Option<f64>,
        /// Seconds to wait for the learner at the start.
        #[arg(long, default_value_t = 60.0)]
        wait: f64,
        /// Keep every version's full report (`versions/vN/`), not only the latest.
        #[arg(long)]
        keep_reports: bool,
        /// Output folder.
        #[arg(long)]
        out: Option<PathBuf>,
        /// A TOML file whose `[net]` table configures the session.
        #[arg(long)]
        config: Option<PathBuf>,
        #[command(flatten)]
        net: roverfly_common::cli::NetArgs,
        #[command(flatten)]
        protocol: ProtocolArgs,
    },
}

fn bar(total: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(total as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{elapsed_precise} [{bar:40.cyan/blue}] {pos}/{len} episodes  {per_sec}  eta {eta}",
    ) {
        b.set_style(style.progress_chars("=> "));
    }
    b
}

fn default_out(source: &std::path::Path, best: bool) -> PathBuf {
    let name = source
        .file_name()
        .map_or_else(|| "policy".to_owned(), |n| n.to_string_lossy().into_owned());
    let name = if best { format!("{name}-best") } else { name };
    if source.join("config.toml").exists() && source.join("checkpoints").is_dir() {
        source
            .join("eval")
            .join(if best { "best" } else { "latest" })
    } else {
        PathBuf::from("eval").join(name.trim_end_matches(".onnx"))
    }
}

fn evaluate_one(
    policy: &LoadedPolicy,
    p: &ProtocolConfig,
    quiet: bool,
) -> Result<protocol::Evaluation> {
    let stop = interrupt_flag();
    let b = bar(p.total_episodes(), quiet);
    b.set_message(policy.provenance.source.clone());
    let ev = protocol::evaluate(policy, p, &|n| b.inc(n as u64), &stop)?;
    b.finish_and_clear();
    Ok(ev)
}

fn print_summary(ev: &protocol::Evaluation) {
    for s in ev.tracking.iter().chain(&ev.hover) {
        let hover = s
            .settled
            .map(|n| {
                format!(
                    ", settled {n}/{}, T_s {} s, T_s/T_n {}, e_ss {} cm",
                    s.episodes,
                    s.settling_time
                        .map_or_else(|| "n/a".into(), |v| format!("{v:.2}")),
                    s.settling_ratio
                        .map_or_else(|| "n/a".into(), |v| format!("{v:.2}")),
                    s.steady_state_error
                        .map_or_else(|| "n/a".into(), |v| format!("{:.2}", v * 100.0)),
                )
            })
            .unwrap_or_default();
        println!(
            "{:<22} RMSE {:.2} cm (x {:.2}, y {:.2}, z {:.2}), {}/{} completed{hover}",
            s.suite,
            s.rmse * 100.0,
            s.rmse_axes[0] * 100.0,
            s.rmse_axes[1] * 100.0,
            s.rmse_axes[2] * 100.0,
            s.completed,
            s.episodes
        );
    }
}

/// A duration from a command-line number of seconds (finite, not negative).
fn seconds(s: f64, what: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(s)
        .with_context(|| format!("{what} {s}: a number of seconds, 0 or more"))
}

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Cmd::Suites => {
            for s in protocol::SUITES {
                println!("{:<10} {}", s.name(), s.about());
            }
        }
        Cmd::Run {
            source,
            best,
            out,
            protocol,
        } => {
            let p = protocol.protocol(None, 16)?;
            let policy = protocol.apply_env(policy::from_path(&source, best)?)?;
            let ev = evaluate_one(&policy, &p, protocol.quiet)?;
            let out = out.unwrap_or_else(|| default_out(&source, best));
            let md = report::write_evaluation(&out, &policy.provenance, &ev, &command_line())?;
            print_summary(&ev);
            println!("report: {}", md.display());
        }
        Cmd::Recover {
            source,
            best,
            out,
            fresh,
            population,
            iterations,
            refine,
            margin_seconds,
            objective,
            only,
            window_seconds,
            settle_seconds,
            knot_seconds,
            demonstrations,
            record_history,
            replay,
            correction_scales,
            backplay,
            protocol,
        } => {
            let p = protocol.protocol(None, 16)?;
            let policy = protocol.apply_env(policy::from_path(&source, best)?)?;
            let objective = match objective {
                ObjectiveArg::Survive => roverfly_eval::recover::Objective::Survive,
                ObjectiveArg::Track => roverfly_eval::recover::Objective::Track { window_seconds },
            };
            let oracle = roverfly_eval::recover::OracleConfig {
                objective,
                only,
                settle_seconds,
                knot_seconds,
                population,
                elites: (population / 8).max(1),
                iterations,
                refine_iterations: refine,
                margin_seconds,
                threads: p.threads,
                demonstrations: demonstrations.is_some(),
                record_history,
                correction_scales,
                backplay: backplay.is_some(),
                ..Default::default()
            };
            let out = out.unwrap_or_else(|| {
                default_out(&source, best).join(if objective.is_survive() {
                    "recover"
                } else {
                    "transient"
                })
            });
            let journal = out.join(roverfly_eval::recover::JOURNAL_FILE);
            if fresh && journal.exists() {
                std::fs::remove_file(&journal)
                    .with_context(|| format!("cannot remove {}", journal.display()))?;
            }
            let b = bar(0, protocol.quiet);
            let shown = |d: usize, n: usize| {
                b.set_length(n as u64);
                b.set_position(d as u64);
            };
            let (ev, recs, resume) = match &replay {
                Some(file) => {
                    let prior = roverfly_eval::recover::read_recoveries(file, &p, &oracle)?;
                    let (ev, recs) = roverfly_eval::recover::replay_failures(
                        &policy, &p, &oracle, &prior, &shown,
                    )?;
                    println!(
                        "replay: {} failures' corrections taken from {}, flown again",
                        recs.len(),
                        file.display()
                    );
                    (ev, recs, Default::default())
                }
                None => roverfly_eval::recover::recover_failures_journaled(
                    &policy, &p, &oracle, &journal, &shown,
                )?,
            };
            b.finish_and_clear();
            if resume.dropped_partial_line {
                println!(
                    "journal: dropped a partial last line (a stopped search's) from {}",
                    journal.display()
                );
            }
            if resume.resumed > 0 {
                println!(
                    "journal: {} of {} {} taken from {}, {} searched now",
                    resume.resumed,
                    recs.len(),
                    if objective.is_survive() {
                        "failures"
                    } else {
                        "episodes"
                    },
                    journal.display(),
                    recs.len() - resume.resumed
                );
            }
            let md =
                roverfly_eval::recover::write_report(&out, &ev, &recs, &oracle, &command_line())?;
            let saved = recs.iter().filter(|r| r.recovered).count();
            if objective.is_survive() {
                println!(
                    "{} failures: {saved} recovered by the search, {} not",
                    recs.len(),
                    recs.len() - saved
                );
            } else {
                for s in roverfly_eval::recover::transient_by_suite(&ev, &recs) {
                    println!("{}", s.line());
                }
            }
            println!("report: {}", md.display());
            if let Some(file) = demonstrations {
                let source = format!(
                    "roverfly-eval recover of {} at evaluation seed {}",
                    source.display(),
                    p.seed
                );
                match roverfly_eval::recover::demonstrations(&recs, &source)? {
                    Some(d) => {
                        d.write(&file)?;
                        println!(
                            "demonstrations: {} rows from {saved} corrected flights in {}",
                            d.rows(),
                            file.display()
                        );
                    }
                    None if objective.is_survive() => {
                        println!("demonstrations: none (no failure was recovered)")
                    }
                    None => println!("demonstrations: none (no searched episode completed)"),
                }
            }
            if let Some(file) = backplay {
                match roverfly_eval::recover::backplay(&recs, &policy.env)? {
                    Some(b) => {
                        b.write(&file)?;
                        println!(
                            "backplay: {} flights of {} recorded steps in {} (SHA-256 {})",
                            b.len(),
                            b.steps(),
                            file.display(),
                            b.digest()
                        );
                    }
                    None => println!("backplay: none (no failure was recovered)"),
                }
            }
        }
        Cmd::Handover {
            source,
            best,
            backplay,
            fractions,
            seconds,
            threads,
            out,
        } => {
            let policy = policy::from_path(&source, best)?;
            let b = roverfly_common::env::Backplay::read(&backplay)?;
            let rows = roverfly_eval::recover::handover(&policy, &b, &fractions, seconds, threads)?;
            println!(
                "{} flights of {} ({} recorded steps), flown by {}:",
                b.len(),
                backplay.display(),
                b.steps(),
                source.display()
            );
            for &f in &fractions {
                let of: Vec<_> = rows.iter().filter(|r| r.fraction == f).collect();
                let done = of.iter().filter(|r| r.completed).count();
                println!(
                    "  handed over at {f:>4} of the flight: {done} of {} finished",
                    of.len()
                );
            }
            if let Some(dir) = out {
                std::fs::create_dir_all(&dir)
                    .with_context(|| format!("cannot create {}", dir.display()))?;
                let mut csv = String::from("flight,source,fraction,step,completed,end,end_time\n");
                for r in &rows {
                    csv.push_str(&format!(
                        "{},{},{},{},{},{},{}\n",
                        r.flight,
                        r.source.replace(',', ";"),
                        r.fraction,
                        r.step,
                        r.completed,
                        r.end,
                        r.end_time
                    ));
                }
                let path = dir.join("handover.csv");
                std::fs::write(&path, csv)
                    .with_context(|| format!("cannot write {}", path.display()))?;
                println!("every flight: {}", path.display());
            }
        }
        Cmd::MergeBackplay { files, out } => {
            ensure!(
                !files.iter().any(|f| f == &out),
                "--out {} is one of the inputs",
                out.display()
            );
            let parts = files
                .iter()
                .map(|f| roverfly_common::env::Backplay::read(f))
                .collect::<Result<Vec<_>, _>>()?;
            let b = roverfly_common::env::Backplay::merged(&parts)?;
            b.write(&out)?;
            println!(
                "{} flights of {} steps from {} files -> {} (SHA-256 {})",
                b.len(),
                b.steps(),
                files.len(),
                out.display(),
                b.digest()
            );
        }
        Cmd::MergeDemonstrations { files, out } => {
            let d = roverfly_common::policy::Demonstrations::merge_files(&files, &out)?;
            println!(
                "{} rows from {} files -> {} (SHA-256 {})",
                d.rows(),
                files.len(),
                out.display(),
                d.digest()?
            );
        }
        Cmd::Ablation {
            sources,
            best,
            out,
            protocol,
        } => {
            let p = protocol.protocol(Some(&["tracking"]), 16)?;
            let mut evals = Vec::new();
            for s in &sources {
                let policy = protocol.apply_env(policy::from_path(s, best)?)?;
                let ev = evaluate_one(&policy, &p, protocol.quiet)?;
                println!("{} (H = {}):", s.display(), policy.provenance.history);
                print_summary(&ev);
                let name = s
                    .file_name()
                    .map_or_else(|| "policy".to_owned(), |n| n.to_string_lossy().into_owned());
                report::write_evaluation(
                    &out.join(name),
                    &policy.provenance,
                    &ev,
                    &command_line(),
                )?;
                evals.push((policy.provenance, ev));
            }
            let md = report::write_ablation(&out, &evals, &command_line())?;
            println!("ablation: {}", md.display());
        }
        Cmd::Export {
            source,
            best,
            out,
            check_data,
        } => {
            ensure!(
                out.extension().is_some_and(|e| e == "onnx"),
                "--out `{}`: an .onnx file name",
                out.display()
            );
            let (snapshot, env, provenance) = policy::read_snapshot(&source, best)?;
            let bytes = roverfly_eval::export::export_file(
                &snapshot,
                &env,
                &provenance.training_seeds,
                &out,
            )?;
            let check = roverfly_eval::export::check_file(&snapshot, &env, &out, 64, 7)?;
            ensure!(
                check.max_rel_diff <= 1e-5,
                "the exported `{}` differs from the Rust policy by {:.2e} (relative to \
                 max(1, |output|)); 1e-5 allowed",
                out.display(),
                check.max_rel_diff
            );
            if let Some(path) = &check_data {
                roverfly_eval::export::write_check_data(&snapshot, &env, path, 64, 7)?;
            }
            println!(
                "{} ({}, version {}, {} observation entries) -> {} ({bytes} bytes); our ONNX \
                 reader agrees with the Rust policy on {} observations to {:.1e} (largest \
                 |difference|, {:.1e} relative)",
                source.display(),
                provenance.kind,
                snapshot.version,
                snapshot.layout.dim,
                out.display(),
                check.rows,
                check.max_abs_diff,
                check.max_rel_diff
            );
        }
        Cmd::Follow {
            run,
            every,
            max_evals,
            idle_exit,
            wait,
            keep_reports,
            out,
            config,
            net,
            protocol,
        } => {
            let (env_sets, net_sets) = protocol.split_sets(true)?;
            let mut sets = net.overrides();
            sets.extend(net_sets);
            let net = roverfly_common::cli::net_config(config.as_ref(), &sets)?;
            let p = protocol.protocol(Some(&["tracking"]), 4)?;
            let opts = FollowOptions {
                out: out.unwrap_or_else(|| PathBuf::from("eval").join(format!("follow-{run}"))),
                run,
                net,
                every,
                max_evals,
                idle_exit: idle_exit.map(|s| seconds(s, "--idle-exit")).transpose()?,
                wait: seconds(wait, "--wait")?,
                protocol: p,
                keep_reports,
                env_sets,
            };
            let stop = interrupt_flag();
            let points = follow::follow(&opts, &stop, &|m| eprintln!("{m}"))?;
            println!(
                "evaluated {} versions; curve: {}",
                points.len(),
                opts.out.join("eval_curve.png").display()
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    roverfly_common::cli::tune_allocator();
    // The evaluator runs episodes on all cores itself; candle's own pool would oversubscribe.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    roverfly_common::cli::init_logging();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A stop flag set by Ctrl-C (installed once; later calls return the same flag).
fn interrupt_flag() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    Arc::clone(FLAG.get_or_init(|| {
        let f = Arc::new(AtomicBool::new(false));
        let g = Arc::clone(&f);
        // Without a handler (another one is installed) Ctrl-C just ends the process.
        let _ = ctrlc::set_handler(move || g.store(true, Ordering::Relaxed));
        f
    }))
}
