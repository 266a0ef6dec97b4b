//! Learner-side throughput: batched acting forward pass and the PPO update, for the paper's
//! network and the reference code's flat MLP, on the paper profile's 372-entry observation.

use std::sync::Arc;

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{Env, EnvConfig};
use roverfly_common::policy::{ActingPolicy, PolicyConfig};
use roverfly_common::wire::TrajectoryChunk;
use roverfly_learner::ppo::{Backend, Ppo, PpoConfig, PrecisionSetting as Precision};

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn nets() -> [(&'static str, PolicyConfig); 2] {
    [
        ("paper", PolicyConfig::default()),
        ("flat256-128-64", PolicyConfig::reference()),
    ]
}

fn chunk(d: usize, a: usize, envs: usize, steps: usize) -> TrajectoryChunk {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let n = envs * steps;
    let mut f = |k: usize| {
        (0..k)
            .map(|_| rng.random::<f32>() - 0.5)
            .collect::<Vec<f32>>()
    };
    TrajectoryChunk {
        num_envs: envs,
        steps,
        obs_dim: d,
        action_dim: a,
        obs: f(n * d),
        actions: f(n * a),
        log_probs: f(n).iter().map(|x| x - 3.0).collect(),
        values: f(n),
        rewards: f(n),
        terminated: vec![false; n],
        truncated: vec![false; n],
        truncation_values: vec![0.0; n],
        last_values: vec![0.0; envs],
        ..TrajectoryChunk::default()
    }
}

fn bench(c: &mut Criterion) {
    std::env::set_var("RAYON_NUM_THREADS", "1");
    // The binaries' allocator setting (a 1 s purge delay).
    roverfly_common::cli::tune_allocator();
    let env = Env::new(Arc::new(EnvConfig::paper()), 1, 0).expect("env");
    let layout = env.layout().clone();
    let (d, a) = (layout.dim, layout.action_dim);
    for (name, policy) in nets() {
        // Useful (unpadded) FLOP of one sample × epoch of the update: forward, weight gradient
        // and input gradient of every layer but the first of each chain (no observation
        // gradient). Achieved GFLOP/s = this × the samples × epochs/s below.
        let shapes = roverfly_common::policy::ActorCritic::parameter_shapes(&policy, &layout);
        let mut flop = 0usize;
        for (n, s) in &shapes {
            if n.ends_with(".weight") {
                let macs = s[0] * s[1];
                let first = n.contains(".0.weight") && !n.contains("trunk") && !n.contains(".out.")
                    || n.contains("trunk.0.weight")
                        && policy.history_encoder.is_empty()
                        && policy.preview_encoder.is_empty();
                flop += 2 * macs * if first { 2 } else { 3 };
            }
        }
        println!(
            "{name}: {:.3} MFLOP per sample × epoch of the PPO update",
            flop as f64 / 1e6
        );
        let ppo = Ppo::new(
            PpoConfig {
                epochs: 1,
                ..PpoConfig::default()
            },
            &policy,
            &layout,
            1,
            "bench",
        )
        .expect("ppo");
        let snap = ppo.snapshot().expect("snapshot");
        let mut g = c.benchmark_group(format!("act/{name}"));
        for (batch, prec) in [32usize, 256].into_iter().flat_map(|b| {
            [
                (b, roverfly_common::policy::Precision::F32),
                (b, roverfly_common::policy::Precision::Bf16),
            ]
        }) {
            let mut snap = snap.clone();
            snap.precision = prec;
            let mut p = ActingPolicy::from_snapshot(&snap).expect("policy");
            let obs = chunk(d, a, batch, 1).obs;
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            g.throughput(Throughput::Elements(batch as u64));
            g.bench_function(format!("{}/batch{batch}", prec.name()), |b| {
                b.iter(|| black_box(p.act(black_box(&obs), batch, false, &mut rng).expect("act")))
            });
        }
        g.finish();
        let mut g = c.benchmark_group(format!("ppo_update/{name}"));
        g.sample_size(10);
        // By default one epoch over 2048 samples (32 envs × 64 steps) in minibatches of 1024;
        // BENCH_ENVS and BENCH_EPOCHS give other shapes (the default recipe's update is
        // BENCH_ENVS=64 BENCH_EPOCHS=5). Throughput in samples × epochs per second.
        let var = |name: &str, default: usize| -> usize {
            std::env::var(name)
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(default)
        };
        let (envs, epochs) = (var("BENCH_ENVS", 32), var("BENCH_EPOCHS", 1));
        let ch = chunk(d, a, envs, 64);
        g.throughput(Throughput::Elements((envs * 64 * epochs) as u64));
        drop(ppo);
        let threads = var("BENCH_PPO_THREADS", 1);
        let minibatch = var("BENCH_MINIBATCH", PpoConfig::default().minibatch_size);
        for (backend, precision) in [
            (Backend::Fused, Precision::Bf16),
            (Backend::Fused, Precision::F32),
            (Backend::Candle, Precision::F32),
        ] {
            let cfg = PpoConfig {
                epochs,
                target_kl: None,
                backend,
                precision,
                threads,
                minibatch_size: minibatch,
                ..PpoConfig::default()
            };
            let mut ppo = Ppo::new(cfg, &policy, &layout, 1, "bench").expect("ppo");
            let kernel = ppo.kernel().map_or("f32", |k| k.name());
            g.bench_function(
                format!(
                    "{backend:?}-{kernel}/{}x{epochs}epoch_mb{minibatch}_t{threads}",
                    envs * 64
                ),
                |b| {
                    b.iter(|| {
                        black_box(ppo.update(std::slice::from_ref(&ch), 0.0).expect("update"))
                    })
                },
            );
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
