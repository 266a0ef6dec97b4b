//! ONNX export round trip: snapshots of the paper network (history and preview encoders) and
//! of the reference's flat MLP, with weights and normaliser statistics far from their
//! initial values, exported and run through this crate's ONNX reader, against the Rust
//! (Candle) forward pass. (The same files in onnxruntime: `tests/tests/onnx_export.rs`.)

use std::sync::Arc;

use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{Env, EnvConfig};
use roverfly_common::policy::{
    ActingPolicy, ActorCritic, Normalizer, PolicyConfig, PolicySnapshot,
};
use roverfly_eval::export::{self, ACTION_OUTPUT, INPUT, META_ENV_CONFIG, VALUE_OUTPUT};
use roverfly_eval::onnx::{OnnxModel, Tensor};

/// A snapshot of `cfg` in `env` with every parameter perturbed by U(±0.03) (about a third of the initial hidden weights) and a normaliser
/// with non-trivial means and variances (some tiny, so the clip acts).
fn snapshot(cfg: &PolicyConfig, env: &EnvConfig, seed: u64) -> PolicySnapshot {
    let e = Env::new(Arc::new(env.clone()), 0, 0).expect("valid env");
    let layout = e.layout().clone();
    let (net, _) = ActorCritic::init(cfg, &layout, seed).expect("init");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut norm = Normalizer::new(layout.dim, 10.0);
    for i in 0..layout.dim {
        norm.mean[i] = rng.random_range(-1.0..1.0);
        norm.var[i] = if i % 17 == 0 {
            1e-6
        } else {
            rng.random_range(0.01..4.0)
        };
    }
    let mut s = PolicySnapshot::capture(&net, &layout, &norm, 42, "test").expect("capture");
    for (_, _, v) in &mut s.params {
        for x in v.iter_mut() {
            *x += rng.random_range(-0.03f32..0.03);
        }
    }
    s
}

fn flat() -> PolicyConfig {
    PolicyConfig::reference()
}

/// Runs `model` on `obs` and returns (action, value).
fn run(model: &OnnxModel, obs: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let n = obs.len() / d;
    let outs = model
        .run(&[(INPUT, Tensor::f32(vec![n, d], obs.to_vec()))])
        .expect("the exported model runs");
    let a = outs[0].as_f32().expect("float").to_vec();
    let v = outs[1].as_f32().expect("float").to_vec();
    (a, v)
}

fn max_rel(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(g, w)| (f64::from(*g) - f64::from(*w)).abs() / f64::from(w.abs()).max(1.0))
        .fold(0.0, f64::max)
}

fn round_trip(cfg: &PolicyConfig, env: &EnvConfig, seed: u64) -> f64 {
    let snap = snapshot(cfg, env, seed);
    let bytes = export::export_model(&snap, env, &[1, 2])
        .expect("export")
        .encode_to_vec();
    let model = OnnxModel::from_bytes(&bytes, "exported").expect("our reader loads it");
    assert_eq!(model.outputs, [ACTION_OUTPUT, VALUE_OUTPUT]);
    assert_eq!(model.opset, export::OPSET);
    assert_eq!(model.producer, "roverfly-rs");
    let (name, dims) = &model.inputs[0];
    assert_eq!(name, INPUT);
    assert_eq!(dims, &[None, Some(snap.layout.dim)]);
    // The environment travels in the metadata and parses back to the same configuration.
    let env_text = model.metadata_value(META_ENV_CONFIG).expect("env metadata");
    assert_eq!(&EnvConfig::from_toml_str(env_text).expect("valid"), env);

    let obs = export::sample_observations(&snap, env, 40, seed).expect("observations");
    let d = snap.layout.dim;
    let n = obs.len() / d;
    let (a, v) = run(&model, &obs, d);
    let mut policy = ActingPolicy::from_snapshot(&snap).expect("policy");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let want = policy.act(&obs, n, true, &mut rng).expect("act");
    // The actions are not trivially small: the perturbed network really acts.
    assert!(
        want.actions.iter().any(|x| x.abs() > 0.1),
        "{:?}",
        &want.actions[..4]
    );
    let worst = max_rel(&a, &want.actions).max(max_rel(&v, &want.values));
    assert!(worst <= 1e-5, "ONNX against Rust: {worst:e}");
    // A batch of one gives each row its own answer.
    for row in [0, n / 2, n - 1] {
        let (a1, _) = run(&model, &obs[row * d..(row + 1) * d], d);
        let want_row = &want.actions[row * snap.layout.action_dim..][..snap.layout.action_dim];
        assert!(max_rel(&a1, want_row) <= 1e-5);
    }
    worst
}

#[test]
fn the_paper_network_exports_and_runs_as_in_rust() {
    let worst = round_trip(&PolicyConfig::default(), &EnvConfig::paper(), 11);
    eprintln!("paper network: max relative difference {worst:e}");
}

#[test]
fn the_flat_reference_mlp_exports_and_runs_as_in_rust() {
    let worst = round_trip(&flat(), &EnvConfig::reference(), 12);
    eprintln!("flat MLP: max relative difference {worst:e}");
}

#[test]
fn one_encoder_and_no_history_export_too() {
    let mut cfg = PolicyConfig::default();
    cfg.history_encoder.clear();
    let mut env = EnvConfig::paper();
    env.observation.history = 0;
    round_trip(&cfg, &env, 13);
}

#[test]
fn the_exported_file_flies_in_its_own_environment() {
    let dir = std::env::temp_dir().join(format!("roverfly-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let env = EnvConfig::paper();
    let snap = snapshot(&PolicyConfig::default(), &env, 14);
    let path = dir.join("policy.onnx");
    let bytes = export::export_file(&snap, &env, &[5, 6], &path).expect("write");
    assert!(bytes > 100_000, "{bytes} bytes");
    assert!(!dir.join("policy.onnx.tmp").exists());
    let check = export::check_file(&snap, &env, &path, 10, 3).expect("check");
    assert!(check.max_rel_diff <= 1e-5, "{check:?}");
    // The evaluator takes its environment from the metadata (the paper profile's 4-D CTBR
    // action here), not the reference profile it assumes for foreign models.
    let loaded = roverfly_eval::policy::from_path(&path, false).expect("load");
    assert_eq!(loaded.env, env);
    assert_eq!(loaded.provenance.training_seeds, [5, 6]);
    assert_eq!(loaded.provenance.obs_dim, snap.layout.dim);
    let mut p = (loaded.factory)().expect("instance");
    let mut out = Vec::new();
    let obs = export::sample_observations(&snap, &env, 3, 5).expect("obs");
    p.act(&obs, obs.len() / snap.layout.dim, &mut out)
        .expect("act");
    assert_eq!(out.len(), (obs.len() / snap.layout.dim) * 4);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_snapshot_that_does_not_fit_its_configuration_is_refused() {
    let env = EnvConfig::paper();
    let mut snap = snapshot(&PolicyConfig::default(), &env, 15);
    snap.params.retain(|(n, _, _)| n != "critic.trunk.1.weight");
    let err = export::export_model(&snap, &env, &[]).expect_err("missing parameter");
    assert!(
        format!("{err:#}").contains("critic.trunk.1.weight"),
        "{err:#}"
    );
    let mut snap = snapshot(&PolicyConfig::default(), &env, 15);
    snap.normalizer.mean[3] = f64::NAN;
    let err = export::export_model(&snap, &env, &[]).expect_err("NaN normaliser");
    assert!(format!("{err:#}").contains("normaliser"), "{err:#}");
}

#[test]
fn a_model_with_a_bad_environment_in_its_metadata_is_refused_by_name() {
    let env = EnvConfig::paper();
    let snap = snapshot(&PolicyConfig::default(), &env, 16);
    let mut model = export::export_model(&snap, &env, &[]).expect("export");
    for e in &mut model.metadata_props {
        if e.key == META_ENV_CONFIG {
            e.value = "episode_steps = -3\n".to_owned();
        }
    }
    let dir = std::env::temp_dir().join(format!("roverfly-export-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("bad.onnx");
    std::fs::write(&path, model.encode_to_vec()).expect("write");
    let err = roverfly_eval::policy::from_path(&path, false).expect_err("bad metadata");
    let msg = format!("{err:#}");
    assert!(
        msg.contains(META_ENV_CONFIG) && msg.contains("bad.onnx"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A policy trained in bf16 exports its f32 master weights: the file check compares the
/// graph with the f32 forward pass (what ONNX runtimes compute), and the bf16 forward the
/// policy flies with here stays within bf16 rounding of it.
#[test]
fn a_bf16_policy_exports_its_f32_weights() {
    let env = EnvConfig::paper();
    let mut snap = snapshot(&PolicyConfig::default(), &env, 17);
    snap.precision = roverfly_common::policy::Precision::Bf16;
    let dir = std::env::temp_dir().join(format!("roverfly-export-bf16-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("bf16.onnx");
    export::export_file(&snap, &env, &[3], &path).expect("export");
    let model = OnnxModel::load(&path).expect("loads");
    let obs = export::sample_observations(&snap, &env, 40, 17).expect("observations");
    let d = snap.layout.dim;
    let n = obs.len() / d;
    let (a, _) = run(&model, &obs, d);
    let mut bf = ActingPolicy::from_snapshot(&snap).expect("policy");
    assert_eq!(bf.precision(), roverfly_common::policy::Precision::Bf16);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let got = bf.act(&obs, n, true, &mut rng).expect("act");
    let worst = max_rel(&got.actions, &a);
    eprintln!("bf16 forward against the exported f32 graph: {worst:e}");
    assert!(worst > 0.0 && worst < 0.02, "bf16 against f32: {worst:e}");
    let _ = std::fs::remove_dir_all(&dir);
}
