//! `roverfly-actor`: runs episodes of the simulator.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use roverfly_actor::demo;
use roverfly_common::sim::Params;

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
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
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
