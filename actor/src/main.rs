//! `roverfly-actor`: runs episodes of the simulator; `roverfly-actor run` is an actor process
//! of a distributed training run.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use roverfly_actor::{demo, remote};
use roverfly_common::sim::Params;

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(
    version,
    about = "RoVerFly actor: simulates quadrotor-payload episodes"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Join a training run over Zenoh: act with the learner's newest weights and stream
    /// trajectory chunks to it, until Ctrl-C (or SIGTERM).
    Run {
        /// Run name (the learner's `run_name`).
        #[arg(long)]
        run: String,
        /// Actor id, distinct per actor of the run.
        #[arg(long, default_value_t = 0)]
        id: u32,
        /// Environments (default: the run's `rollout.num_envs`).
        #[arg(long)]
        envs: Option<usize>,
        /// Threads stepping the environments.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// `[net]` settings (TOML file with a `[net]` table, as in the learner's config).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        #[command(flatten)]
        net: roverfly_common::cli::NetArgs,
        /// Override a `[net]` key, e.g. `--set net.lease_ms=2000` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Seconds to wait for the learner at start.
        #[arg(long, default_value_t = 600.0)]
        wait: f64,
        /// Seconds between progress lines (0: none).
        #[arg(long, default_value_t = 10.0)]
        report_every: f64,
    },
    /// Hover, release the payload slack, and watch the cable snap taut.
    DemoFlight {
        /// Simulator preset (TOML, see configs/sim/); defaults to the nominal airframe.
        #[arg(long)]
        params: Option<PathBuf>,
        /// Hover altitude, m.
        #[arg(long, default_value_t = 3.0)]
        hover_z: f64,
        /// Initial payload distance below the quadrotor, m (slack if below the cable length).
        #[arg(long, default_value_t = 0.2)]
        drop: f64,
        /// Flight duration, s.
        #[arg(long, default_value_t = 6.0)]
        seconds: f64,
    },
}

fn main() -> ExitCode {
    roverfly_common::cli::tune_allocator();
    // One gemm thread: actors share the cores with each other and the learner
    // (measured: spinning pools slow a 2-core machine, BENCHMARKS.md).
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

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Cmd::Run {
            run,
            id,
            envs,
            threads,
            config,
            net,
            set,
            wait,
            report_every,
        } => {
            let mut sets = set;
            sets.extend(net.overrides());
            let net = roverfly_common::cli::net_config(config.as_ref(), &sets)?;
            let stop = Arc::new(AtomicBool::new(false));
            {
                let stop = Arc::clone(&stop);
                let signals = roverfly_common::cli::StopSignals::default();
                ctrlc::set_handler(move || match signals.classify() {
                    roverfly_common::cli::StopSignal::Duplicate => {}
                    roverfly_common::cli::StopSignal::Again => std::process::exit(130),
                    roverfly_common::cli::StopSignal::First => {
                        stop.store(true, Ordering::Relaxed);
                        tracing::warn!("stopping after this chunk (Ctrl-C again to abort)");
                    }
                })
                .context("cannot install the Ctrl-C handler")?;
            }
            let opts = remote::ActorOptions {
                run,
                id,
                num_envs: envs,
                threads,
                net,
                wait_for_learner: Duration::from_secs_f64(wait.max(0.0)),
                sync_wait: Duration::from_secs(2),
                report_every: Duration::from_secs_f64(report_every.max(0.0)),
            };
            let r = remote::run(&opts, &stop)?;
            println!(
                "actor {id}: sent {} chunks ({} env steps, {:.1} MB), policy versions {:?}, {} \
                 weights message(s) refused",
                r.chunks,
                r.env_steps,
                r.bytes as f64 / 1e6,
                r.versions,
                r.weights_refused
            );
            Ok(())
        }
        Cmd::DemoFlight {
            params,
            hover_z,
            drop,
            seconds,
        } => {
            let p = match &params {
                Some(path) => Params::from_toml_file(path)
                    .with_context(|| format!("while loading {}", path.display()))?,
                None => Params::default(),
            };
            println!(
                "demo flight: m_Q = {} kg, m_P = {} kg, l = {} m; hover at z = {hover_z} m, payload \
                 released {drop} m below (cable slack by {:.2} m)",
                p.quad.mass,
                p.payload.mass,
                p.payload.cable_length,
                (p.payload.cable_length - drop).max(0.0)
            );
            let r = demo::fly(p, hover_z, drop, seconds).context("while flying the demo")?;
            print_report(&r);
            Ok(())
        }
    }
}

fn print_report(r: &demo::DemoReport) {
    println!(
        "{:>7} {:>9} {:>11} {:>11} {:>10}",
        "t [s]", "z_Q [m]", "z_P [m]", "vz_P [m/s]", "T [N]"
    );
    for s in &r.samples {
        println!(
            "{:>7.2} {:>9.4} {:>11.4} {:>11.4} {:>10.4}",
            s.time, s.quad_z, s.payload_z, s.payload_vz, s.tension
        );
    }
    match r.snap {
        Some((t, v)) => {
            println!("cable snapped taut at t = {t:.3} s with the payload at {v:.3} m/s")
        }
        None => println!("the cable never went taut"),
    }
    println!(
        "peak tension {:.2} N at t = {:.3} s",
        r.peak_tension.0, r.peak_tension.1
    );
    println!(
        "quadrotor dipped to z = {:.4} m (hover {:.2} m)",
        r.min_quad_z, r.hover_z
    );
    println!(
        "after the flight: quadrotor {:.4} m from its hover point; tension {:.4} N vs payload weight {:.4} N",
        r.final_quad_error, r.final_tension.0, r.final_tension.1
    );
}
