//! `roverfly-learner`: trains the RoVerFly policy. `--local` runs actors on threads in the
//! same process; without it the learner serves actor processes over Zenoh.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;
use roverfly_common::cli::{StopSignal, StopSignals};
use roverfly_learner::checkpoint;
use roverfly_learner::config::{TrainConfig, DEFAULT_CONFIG};
use roverfly_learner::runner;
use tracing::{info, warn};

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Train the RoVerFly quadrotor-payload policy with PPO.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Run learner and actors in this process (no Zenoh). Without it, the learner waits for
    /// `roverfly-actor` processes over Zenoh.
    #[arg(long)]
    local: bool,
    /// With `--local`: also serve the weights, progress and run info over Zenoh (the `[net]`
    /// settings and the endpoint options below), so `roverfly-eval follow` can evaluate the
    /// run while it trains.
    #[arg(long, requires = "local")]
    publish: bool,
    #[command(flatten)]
    net: roverfly_common::cli::NetArgs,
    /// Training configuration (TOML); the embedded configs/default.toml when absent.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Override a configuration key, e.g. `--set ppo.lr=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Folder that holds the runs.
    #[arg(long, default_value = "runs", value_name = "DIR")]
    runs_dir: PathBuf,
    /// Continue the run in this folder from its latest checkpoint.
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<PathBuf>,
    /// Seed (shorthand for `--set seed=N`).
    #[arg(long)]
    seed: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Redraw RUN_DIR/learning_curve.png from its metrics.csv and exit.
    #[arg(long, value_name = "RUN_DIR")]
    plot: Option<PathBuf>,
    /// Make a new signing key pair in DIR (`learner.key`, readable by its owner only, never
    /// overwritten; `learner.pub`) and exit. The learner signs with `net.signing_key`; actors
    /// and evaluators pin `net.learner_key`.
    #[arg(long, value_name = "DIR")]
    keygen: Option<PathBuf>,
}

fn run(cli: Cli) -> Result<()> {
    if let Some(dir) = &cli.keygen {
        let public = roverfly_common::auth::LearnerKey::create(dir)
            .with_context(|| format!("cannot make a key pair in {}", dir.display()))?;
        let secret = dir.join(roverfly_common::auth::SECRET_KEY_FILE);
        println!(
            "secret key: {} (keep it on the learner's host; never copy it elsewhere)\n\
             public key: {} ({})\n\n\
             learner's [net]:            signing_key = \"{}\"\n\
             every actor's and evaluator's [net]: learner_key = \"{}\"",
            secret.display(),
            public.to_hex(),
            dir.join(roverfly_common::auth::PUBLIC_KEY_FILE).display(),
            secret.display(),
            public.to_hex()
        );
        return Ok(());
    }
    if let Some(dir) = &cli.plot {
        roverfly_learner::plot::learning_curve(dir)
            .with_context(|| format!("cannot draw {}/learning_curve.png", dir.display()))?;
        println!("{}", dir.join("learning_curve.png").display());
        return Ok(());
    }
    let mut sets = cli.set.clone();
    if let Some(s) = cli.seed {
        sets.push(format!("seed={s}"));
    }
    sets.extend(cli.net.overrides());
    let (cfg, run_dir, resume) = match &cli.resume {
        Some(dir) => {
            if cli.config.is_some() {
                bail!("--resume continues a run with its own config.toml; drop --config (use --set to change a key)");
            }
            let path = dir.join("config.toml");
            let cfg = TrainConfig::from_file(&path, &sets)?;
            let ck = checkpoint::read_latest(dir)
                .with_context(|| format!("cannot resume {}", dir.display()))?;
            (cfg, dir.clone(), Some(ck))
        }
        None => {
            let cfg = match &cli.config {
                Some(p) => TrainConfig::from_file(p, &sets)?,
                None => {
                    if let Some(w) = std::env::current_dir()
                        .ok()
                        .and_then(|d| roverfly_learner::config::stale_default_warning(&d))
                    {
                        warn!("{w}");
                    }
                    TrainConfig::from_toml_str(DEFAULT_CONFIG, &sets)?
                }
            };
            let dir = cli.runs_dir.join(&cfg.run_name);
            if checkpoint::dir(&dir).join("latest").exists() {
                bail!(
                    "run folder {} already holds a run: continue it with --resume {}, or pick \
                     another name with --set run_name=...",
                    dir.display(),
                    dir.display()
                );
            }
            (cfg, dir, None)
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        let signals = StopSignals::default();
        ctrlc::set_handler(move || {
            if runner::INITIALISING.load(Ordering::Relaxed) {
                warn!("interrupted while initialising: nothing to save yet; exiting");
                std::process::exit(130);
            }
            match signals.classify() {
                StopSignal::Duplicate => {}
                StopSignal::Again => {
                    warn!("second Ctrl-C: exiting without a final checkpoint");
                    std::process::exit(130);
                }
                StopSignal::First => {
                    stop.store(true, Ordering::Relaxed);
                    warn!(
                        "stopping after this update; writing a checkpoint (Ctrl-C again to abort)"
                    );
                }
            }
        })
        .context("cannot install the Ctrl-C handler")?;
    }
    let arithmetic = match cfg.ppo.precision.resolve(cfg.ppo.backend) {
        roverfly_learner::ppo::Precision::Bf16 => format!(
            "bf16 on {}",
            roverfly_kernels::Kernel::detect()
                .map_err(|e| anyhow::anyhow!(e))?
                .name()
        ),
        roverfly_learner::ppo::Precision::F32 => "f32".to_owned(),
    };
    info!(
        "run {}: {} env steps, batch {} ({} actor(s) × {} envs × {} steps), {} epochs × minibatch {}, {arithmetic}",
        run_dir.display(),
        cfg.total_env_steps,
        cfg.batch_steps(),
        cfg.rollout.actors,
        cfg.rollout.num_envs,
        cfg.rollout.steps_per_env,
        cfg.ppo.epochs,
        cfg.ppo.minibatch_size
    );
    let progress = !cli.quiet && cfg.log.progress_bar;
    let transport = if cli.local && cli.publish {
        runner::Transport::LocalPublished(cfg.net.clone())
    } else if cli.local {
        runner::Transport::Local
    } else {
        runner::Transport::Zenoh(cfg.net.clone())
    };
    let s = runner::train_with(&cfg, &run_dir, resume, &stop, progress, &transport)?;
    println!("{}", summary_line(&s));
    Ok(())
}

/// The closing line of a run: the return and RMSE as means over a window of updates at each
/// end ([`runner::window_mean`]; a twentieth of the session, 1 to 100 updates), and the
/// in-training evaluation, where the run had one, first and last.
fn summary_line(s: &runner::RunSummary) -> String {
    let k = (s.returns.len() / 20).clamp(1, 100);
    let window = |v: &[(u64, f64)], end: bool| runner::window_mean(v, k, end);
    let mut line = format!(
        "{} at update {} ({} env steps, {:.0} s this session): episodic return {:.1} → {:.1}, \
         payload RMSE {:.3} → {:.3} m (training episodes, means over the first and last {k} \
         updates)",
        if s.interrupted { "stopped" } else { "finished" },
        s.updates,
        s.env_steps,
        s.session_seconds,
        window(&s.returns, false),
        window(&s.returns, true),
        window(&s.rmse, false),
        window(&s.rmse, true),
    );
    if let (Some(a), Some(b)) = (s.evals.first(), s.evals.last()) {
        line += &format!(
            "; evaluation payload RMSE {:.3} → {:.3} m, failed {}/{} → {}/{}",
            a.1, b.1, a.2, a.3, b.2, b.3
        );
    }
    line += &format!(
        ". Metrics, learning_curve.png and checkpoints in {}",
        s.run_dir.display()
    );
    line
}

fn main() -> ExitCode {
    roverfly_common::cli::tune_allocator();
    // candle's thread pools spin on a busy 2-core machine (BENCHMARKS.md): one
    // thread unless the user asks otherwise. Set before candle reads it.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let cli = Cli::parse();
    roverfly_common::cli::init_logging();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_closing_line_averages_each_end_and_quotes_the_evaluation() {
        // 200 updates: returns climb from 2 to 1 200, but the very last update finished only
        // one failed episode (return 1.8); the line must not report the run as unlearnt.
        let mut returns: Vec<(u64, f64)> = (0..199).map(|i| (i, 2.0 + 6.0 * i as f64)).collect();
        returns.push((199, 1.8));
        let rmse: Vec<(u64, f64)> = returns.iter().map(|p| (p.0, 0.2)).collect();
        let s = runner::RunSummary {
            run_dir: PathBuf::from("runs/x"),
            updates: 200,
            env_steps: 819_200,
            session_seconds: 60.0,
            returns,
            rmse,
            evals: vec![(4096, 0.25, 16, 16), (819_200, 0.031, 1, 16)],
            interrupted: false,
        };
        let line = summary_line(&s);
        // k = 10: first window mean of 2 + 6i over i < 10 is 29, last is (sum of 2+6i for
        // i = 190..198 + 1.8) / 10.
        let last = ((190..199).map(|i| 2.0 + 6.0 * i as f64).sum::<f64>() + 1.8) / 10.0;
        assert!(
            line.contains(&format!("episodic return 29.0 → {last:.1}")),
            "{line}"
        );
        assert!(line.contains("first and last 10 updates"), "{line}");
        assert!(
            line.contains("evaluation payload RMSE 0.250 → 0.031 m, failed 16/16 → 1/16"),
            "{line}"
        );
        let empty = summary_line(&runner::RunSummary::default());
        assert!(empty.contains("return NaN → NaN"), "{empty}");
        assert!(!empty.contains("evaluation"), "{empty}");
    }
}
