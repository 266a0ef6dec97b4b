//! Policy snapshots: a round trip is exact, the acting policy reproduces the network, and
//! garbage, truncated or inconsistent documents are refused with a reason.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{Env, EnvConfig};
use roverfly_common::policy::{
    ActingPolicy, ActorCritic, Normalizer, PolicyConfig, PolicySnapshot,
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
