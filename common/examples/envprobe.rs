use std::sync::Arc;
use std::time::Instant;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{EnvConfig, VecEnv};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut cfg = if args.get(1).map(String::as_str) == Some("reference") { EnvConfig::reference() } else { EnvConfig::paper() };
    if let Some(r) = args.get(2) { cfg.sim.cable.transition_refinement = r.parse().unwrap(); }
    let n = 64;
    let mut v = VecEnv::new(Arc::new(cfg), n, 1, 1).unwrap();
    let a = v.action_dim();
    let hover: Vec<f32> = v.envs().iter().flat_map(|e| e.hover_action()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut actions = hover.clone();
    let (mut eps, mut len) = (0usize, 0u64);
    let t = Instant::now();
    let steps = 5000;
    for _ in 0..steps {
        for (i, x) in actions.iter_mut().enumerate() { *x = hover[i] + 0.1 * (2.0 * rng.random::<f32>() - 1.0); }
        v.step(&actions).unwrap();
        for f in v.finished() { eps += 1; len += u64::from(f.stats.length); }
    }
    let dt = t.elapsed().as_secs_f64();
    let taut: u64 = v.envs().iter().map(|e| e.sim().counters().taut_substeps).sum();
    let sub: u64 = v.envs().iter().map(|e| e.sim().counters().substeps).sum();
    let mut env = roverfly_common::env::Env::new(Arc::new(EnvConfig::paper()), 1, 0).unwrap();
    let mut obs = vec![0.0f32; env.obs_dim()];
    let t2 = Instant::now();
    for _ in 0..20000 { env.reset(&mut obs).unwrap(); }
    println!("reset {:.2} us", t2.elapsed().as_secs_f64() / 20000.0 * 1e6);
    println!("{:.0} steps/s, episodes {eps}, mean len {:.1}, a={a}, taut frac (last eps) {:.2}", (steps * n) as f64 / dt, len as f64 / eps.max(1) as f64, taut as f64 / sub.max(1) as f64);
}
#[allow(dead_code)]
fn unused() {}
