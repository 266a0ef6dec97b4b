//! Simulator throughput (one policy step: 5 substeps, full actuation chain) and batched
//! environment throughput (sim + observation + reward, resets included).

use std::sync::Arc;

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{EnvConfig, VecEnv};
use roverfly_common::sim::{Command, Params, Scheme, Simulator, State};

fn hover_command(p: &Params) -> Command {
    let f = (p.quad.mass + p.payload.mass) * p.gravity;
    Command::Ctbr([2.0 * f / p.max_total_thrust() - 1.0, 0.05, -0.03, 0.01])
}

fn swinging_sim(p: Params) -> Simulator {
    let mut sim = Simulator::new(p.clone()).expect("nominal params are valid");
    let mut s = State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0);
    s.payload_pos_world = Vector3::new(0.3, 0.0, 5.0 - (1.0f64 - 0.09).sqrt());
    sim.reset(s, hover_command(&p));
    sim
}

fn bench_sim(c: &mut Criterion) {
    for scheme in [Scheme::Rk4, Scheme::SemiImplicitEuler] {
        let mut p = Params::default();
        p.integrator.scheme = scheme;
        let cmd = hover_command(&p);
        let mut group = c.benchmark_group(format!("sim_policy_step/{scheme:?}"));
        group.throughput(Throughput::Elements(1));
        group.bench_function("single", |b| {
            let mut sim = swinging_sim(p.clone());
            b.iter(|| {
                if sim.time() > 20.0 {
                    sim = swinging_sim(p.clone());
                }
                black_box(sim.step(black_box(cmd)).expect("finite"))
            })
        });
        let n = 64;
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function("batch64", |b| {
            let mut sims: Vec<Simulator> = (0..n).map(|_| swinging_sim(p.clone())).collect();
            b.iter(|| {
                for sim in &mut sims {
                    if sim.time() > 20.0 {
                        *sim = swinging_sim(p.clone());
                    }
                    black_box(sim.step(black_box(cmd)).expect("finite"));
                }
            })
        });
        group.finish();
    }
}

/// A batch of 64 environments under the hover action plus ±0.1 uniform action noise (an
/// untrained policy's actions): episodes end within seconds, so resets are part of the figure.
fn bench_env(c: &mut Criterion) {
    for (name, cfg) in [
        ("paper", EnvConfig::paper()),
        ("reference", EnvConfig::reference()),
    ] {
        let n = 64;
        let cfg = Arc::new(cfg);
        let mut group = c.benchmark_group(format!("env_step/{name}"));
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function("batch64", |b| {
            let mut v = VecEnv::new(Arc::clone(&cfg), n, 1, 1).expect("env");
            let a = v.action_dim();
            let hover: Vec<f32> = v.envs().iter().flat_map(|e| e.hover_action()).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let noise: Vec<f32> = (0..1024 * n * a)
                .map(|_| 0.1 * (2.0 * rng.random::<f32>() - 1.0))
                .collect();
            let mut actions = hover.clone();
            let mut k = 0usize;
            b.iter(|| {
                let off = (k % 1024) * n * a;
                for (i, x) in actions.iter_mut().enumerate() {
                    *x = hover[i] + noise[off + i];
                }
                k += 1;
                v.step(black_box(&actions)).expect("step");
                black_box(v.observations()[0])
            })
        });
        group.finish();
    }
}

criterion_group!(benches, bench_sim, bench_env);
criterion_main!(benches);
