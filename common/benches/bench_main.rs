//! Simulator throughput: one policy step (5 substeps, full actuation chain).

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use nalgebra::Vector3;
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

criterion_group!(benches, bench_sim);
criterion_main!(benches);
