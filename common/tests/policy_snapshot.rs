//! Policy snapshots: a round trip is exact, the acting policy reproduces the network, and
//! garbage, truncated or inconsistent documents are refused with a reason.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{Env, EnvConfig};
use roverfly_common::policy::{
    ActingPolicy, ActorCritic, ExplorationNoise, Normalizer, PolicyConfig, PolicySnapshot,
};

fn snapshot() -> PolicySnapshot {
    let env = Env::new(Arc::new(EnvConfig::paper()), 1, 0).expect("env");
    let cfg = PolicyConfig::default();
    let (net, _) = ActorCritic::init(&cfg, env.layout(), 3).expect("init");
    let mut norm = Normalizer::new(env.obs_dim(), 10.0);
    norm.update(&vec![0.5f32; 4 * env.obs_dim()]);
    PolicySnapshot::capture(&net, env.layout(), &norm, 7, "abc").expect("capture")
}

#[test]
fn round_trip_is_exact_and_acting_matches_the_network() {
    let s = snapshot();
    let bytes = s.to_bytes().expect("bytes");
    let back = PolicySnapshot::from_bytes(&bytes).expect("parse");
    assert_eq!(back, s);
    assert_eq!(back.version, 7);
    // Sizes of the paper network on the 372-entry observation.
    let n: usize = s
        .params
        .iter()
        .map(|(_, sh, _)| sh.iter().product::<usize>())
        .sum();
    assert_eq!(s.layout.dim, 372);
    assert_eq!(n, 294_217, "parameters of the paper network");

    let mut p = ActingPolicy::from_snapshot(&back).expect("policy");
    let obs: Vec<f32> = (0..2 * 372)
        .map(|i| ((i % 17) as f32) * 0.1 - 0.8)
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let out = p.act(&obs, 2, true, &mut rng).expect("act");
    // The same through the network directly, with the normaliser applied by hand.
    let net = s.network().expect("net");
    let mut x = vec![0.0f32; obs.len()];
    s.normalizer.normalize_into(&obs, &mut x);
    let xt = Tensor::from_vec(x, (2, 372), &Device::Cpu).expect("x");
    let mean: Vec<f32> = net
        .actor_mean(&xt)
        .and_then(|m| m.flatten_all())
        .and_then(|m| m.to_vec1())
        .expect("mean");
    assert_eq!(out.actions, mean, "deterministic action is the mean");
    let v: Vec<f32> = net.value(&xt).and_then(|v| v.to_vec1()).expect("value");
    assert_eq!(out.values, v);
}

#[test]
fn garbage_and_inconsistent_snapshots_are_refused() {
    let s = snapshot();
    let bytes = s.to_bytes().expect("bytes");
    for bad in [
        Vec::new(),
        b"not a safetensors file at all".to_vec(),
        bytes[..bytes.len() / 2].to_vec(),
        bytes[..7].to_vec(),
    ] {
        assert!(
            PolicySnapshot::from_bytes(&bad).is_err(),
            "{} bytes",
            bad.len()
        );
    }
    // A header claiming a huge length does not allocate it.
    let mut huge = (u64::MAX / 2).to_le_bytes().to_vec();
    huge.extend_from_slice(b"{}");
    assert!(PolicySnapshot::from_bytes(&huge).is_err());
    // NaN weights.
    let mut nan = s.clone();
    nan.params[0].2[3] = f32::NAN;
    let err = PolicySnapshot::from_bytes(&nan.to_bytes().expect("bytes")).expect_err("NaN");
    assert!(err.to_string().contains("not finite"), "{err}");
    // A layout whose blocks disagree with its sizes, and a wrong-shaped tensor.
    let mut lay = s.clone();
    lay.layout.blocks[1].offset += 1;
    let err = PolicySnapshot::from_bytes(&lay.to_bytes().expect("bytes")).expect_err("layout");
    assert!(err.to_string().contains("obs_layout"), "{err}");
    let mut shape = s.clone();
    shape.params[0].1 = vec![shape.params[0].1[1], shape.params[0].1[0]];
    let err = PolicySnapshot::from_bytes(&shape.to_bytes().expect("bytes")).expect_err("shape");
    assert!(err.to_string().contains("expected"), "{err}");
}

/// Equal snapshots are equal files: the safetensors header is written in a fixed order
/// (before, the metadata followed a hash map's iteration order, which differs between maps).
#[test]
fn equal_snapshots_serialise_to_identical_bytes() {
    let s = snapshot();
    let first = s.to_bytes().expect("bytes");
    for _ in 0..20 {
        assert_eq!(
            s.to_bytes().expect("bytes"),
            first,
            "the same snapshot twice"
        );
    }
    let back = PolicySnapshot::from_bytes(&first).expect("parses");
    assert_eq!(back.to_bytes().expect("bytes"), first, "after a round trip");
    // The header length is a multiple of 8 and the header is valid, sorted JSON.
    let n = u64::from_le_bytes(first[..8].try_into().expect("8 bytes")) as usize;
    assert_eq!(n % 8, 0);
    let header = std::str::from_utf8(&first[8..8 + n])
        .expect("utf-8")
        .trim_end();
    let v: serde_json::Value = serde_json::from_str(header).expect("json");
    let meta = v["__metadata__"].as_object().expect("metadata");
    assert_eq!(meta["format"], roverfly_common::policy::SNAPSHOT_FORMAT);
}

#[test]
fn correlated_exploration_keeps_each_action_gaussian_and_white_noise_unchanged() {
    let mut s = snapshot();
    let n = 3;
    let obs: Vec<f32> = (0..n * 372)
        .map(|i| ((i % 13) as f32) * 0.1 - 0.6)
        .collect();
    let mean = ActingPolicy::from_snapshot(&s)
        .expect("policy")
        .act(&obs, n, true, &mut ChaCha8Rng::seed_from_u64(0))
        .expect("act")
        .actions;
    let a = mean.len() / n;

    // ρ = 0: the same bits as white-noise acting, step after step.
    let mut white = ActingPolicy::from_snapshot(&s).expect("policy");
    let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(4), ChaCha8Rng::seed_from_u64(4));
    let mut noise = ExplorationNoise::default();
    for _ in 0..5 {
        let x = white.act(&obs, n, false, &mut r1).expect("act");
        let y = white
            .act_exploring(&obs, n, &mut noise, &mut r2)
            .expect("act");
        assert_eq!(x.actions, y.actions);
        assert_eq!(x.log_probs, y.log_probs);
    }

    // ρ = 0.9: each ε is standard normal with lag-one correlation ρ, and the log-probability
    // is the Gaussian's of the action taken.
    s.policy.exploration_correlation = 0.9;
    s.policy.validate().expect("valid");
    let mut p = ActingPolicy::from_snapshot(&s).expect("policy");
    let std: Vec<f32> = s
        .network()
        .expect("net")
        .log_std()
        .exp()
        .and_then(|t| t.to_vec1())
        .expect("std");
    let log_norm: f32 = std.iter().map(|v| v.ln()).sum::<f32>()
        + 0.5 * a as f32 * (2.0 * std::f32::consts::PI).ln();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut noise = ExplorationNoise::default();
    let steps = 4_000;
    // One series per environment and action entry.
    let mut eps = vec![Vec::with_capacity(steps); n * a];
    for _ in 0..steps {
        let out = p.act_exploring(&obs, n, &mut noise, &mut rng).expect("act");
        for i in 0..n {
            let q: f32 = (0..a)
                .map(|j| ((out.actions[i * a + j] - mean[i * a + j]) / std[j]).powi(2))
                .sum();
            let lp = -0.5 * q - log_norm;
            assert!(
                (out.log_probs[i] - lp).abs() < 1e-3,
                "{} vs {lp}",
                out.log_probs[i]
            );
        }
        for (series, e) in eps.iter_mut().zip(noise.draws()) {
            series.push(f64::from(*e));
        }
    }
    let all = (n * a * steps) as f64;
    let m = eps.iter().flatten().sum::<f64>() / all;
    let var = eps.iter().flatten().map(|e| (e - m).powi(2)).sum::<f64>() / all;
    let lag1 = eps
        .iter()
        .flat_map(|x| x.windows(2).map(|w| (w[0] - m) * (w[1] - m)))
        .sum::<f64>()
        / ((n * a * (steps - 1)) as f64 * var);
    assert!(m.abs() < 0.1, "mean {m}");
    assert!((var - 1.0).abs() < 0.1, "variance {var}");
    assert!((lag1 - 0.9).abs() < 0.02, "lag-one correlation {lag1}");

    // A restarted environment draws afresh: its actions are a new noise state's.
    let mut fresh = ExplorationNoise::default();
    let mut continued = noise.clone();
    for i in 0..n {
        noise.restart(i);
    }
    let (mut r1, mut r2, mut r3) = (
        ChaCha8Rng::seed_from_u64(5),
        ChaCha8Rng::seed_from_u64(5),
        ChaCha8Rng::seed_from_u64(5),
    );
    let x = p.act_exploring(&obs, n, &mut noise, &mut r1).expect("act");
    let y = p.act_exploring(&obs, n, &mut fresh, &mut r2).expect("act");
    let z = p
        .act_exploring(&obs, n, &mut continued, &mut r3)
        .expect("act");
    assert_eq!(x.actions, y.actions);
    assert_ne!(x.actions, z.actions);

    // The setting travels in the snapshot (to remote actors), and is left out at 0, so
    // snapshots without it read and hash as before.
    let back = PolicySnapshot::from_bytes(&s.to_bytes().expect("bytes")).expect("parse");
    assert_eq!(back.policy.exploration_correlation, 0.9);
    let white = snapshot();
    let json = serde_json::to_string(&white.policy).expect("json");
    assert!(!json.contains("exploration_correlation"), "{json}");
    assert!(serde_json::to_string(&s.policy)
        .expect("json")
        .contains("exploration_correlation"));

    // The means come with every sample: they are the deterministic actions.
    let mut r = ChaCha8Rng::seed_from_u64(3);
    let sampled = p.act_exploring(&obs, n, &mut noise, &mut r).expect("act");
    let det = p.act(&obs, n, true, &mut r).expect("act");
    assert_eq!(sampled.means, det.actions);
    assert_eq!(det.means, det.actions);
    assert_ne!(sampled.actions, sampled.means);

    // observe_mean_action travels in the snapshot too, and is left out when off.
    assert!(!p.observes_mean_action());
    assert!(!json.contains("observe_mean_action"), "{json}");
    s.policy.observe_mean_action = true;
    let back = PolicySnapshot::from_bytes(&s.to_bytes().expect("bytes")).expect("parse");
    assert!(back.policy.observe_mean_action);
    assert!(ActingPolicy::from_snapshot(&back)
        .expect("policy")
        .observes_mean_action());

    // Out of range is refused by name.
    for bad in [1.0, 0.9995, -0.1, f64::NAN] {
        s.policy.exploration_correlation = bad;
        let e = s.policy.validate().expect_err("refused").to_string();
        assert!(e.contains("policy.exploration_correlation"), "{e}");
    }
}
