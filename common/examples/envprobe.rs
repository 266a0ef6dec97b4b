use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{EnvConfig, VecEnv};
use std::sync::Arc;
use std::time::Instant;
fn main() {
    for name in ["paper", "reference"] {
        let cfg = if name == "reference" {
            EnvConfig::reference()
        } else {
            EnvConfig::paper()
        };
        let n = 64;
        let mut v = VecEnv::new(Arc::new(cfg), n, 1, 1).unwrap();
        let hover: Vec<f32> = v.envs().iter().flat_map(|e| e.hover_action()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let noise: Vec<f32> = (0..1024 * hover.len())
            .map(|_| 0.1 * (2.0 * rng.random::<f32>() - 1.0))
            .collect();
        let mut actions = hover.clone();
        let mut best = f64::MAX;
        let mut hash: u64 = 0xcbf29ce484222325;
        let mut k = 0;
        for _ in 0..7 {
            let t = Instant::now();
            for _ in 0..3000 {
                let off = (k % 1024) * hover.len();
                for (i, x) in actions.iter_mut().enumerate() {
                    *x = hover[i] + noise[off + i];
                }
                k += 1;
                v.step(&actions).unwrap();
                for x in v.observations().iter().chain(v.rewards()) {
                    hash = (hash ^ u64::from(x.to_bits())).wrapping_mul(0x100000001b3);
                }
            }
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "{name}: best {:.0} steps/s, hash {hash:016x}",
            3000.0 * n as f64 / best
        );
    }
}
