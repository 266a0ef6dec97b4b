//! ONNX export of a policy snapshot's deterministic action.
//!
//! The graph takes the raw observation `obs` `[batch, obs_dim]` (float32) and gives
//! `action` `[batch, action_dim]` (the Gaussian mean, before the environment's clip to ±1) and
//! `value` `[batch, 1]`. The snapshot's frozen normaliser is the graph's first operation,
//! `Clip((obs − mean) · 1/√(var + ε), −c, c)`; each head then runs as in
//! [`roverfly_common::policy::ActorCritic`]: the present block with the history and preview
//! blocks through their encoders (sliced out of the normalised observation; a flat MLP uses
//! it whole), the SiLU trunk (`Gemm → Sigmoid → Mul`), and the output layer. Opset 17, IR 8,
//! only operators every runtime has (Sub, Mul, Clip, Slice, Concat, Gemm, Sigmoid).
//!
//! The metadata carries what a user needs to fly the model in the right environment:
//! `roverfly.env_config` (the training environment as TOML, which `roverfly-eval run` uses),
//! `roverfly.obs_layout` and `roverfly.policy_config` (JSON), `roverfly.policy_version`,
//! `roverfly.config_hash`, `roverfly.training_seeds` (which the evaluator refuses as evaluation
//! seeds), and the input and output names.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use prost::Message;
use roverfly_common::env::EnvConfig;
use roverfly_common::policy::{PolicySnapshot, NORMALIZER_EPS};

use crate::onnx::proto;

/// The graph input's name.
pub const INPUT: &str = "obs";
/// The action output's name (the first output).
pub const ACTION_OUTPUT: &str = "action";
/// The value output's name.
pub const VALUE_OUTPUT: &str = "value";
/// Metadata key of the training environment (TOML).
pub const META_ENV_CONFIG: &str = "roverfly.env_config";
/// Metadata key of the seeds the policy was trained and selected with (JSON list), which the
/// evaluator refuses as evaluation seeds.
pub const META_TRAINING_SEEDS: &str = "roverfly.training_seeds";
/// The default-domain opset the exported graph declares.
pub const OPSET: i64 = 17;

const FLOAT: i32 = 1;
const INT64: i32 = 7;

/// Builds the graph node by node, naming every value uniquely.
struct Builder {
    nodes: Vec<proto::NodeProto>,
    init: Vec<proto::TensorProto>,
    counter: usize,
}

impl Builder {
    fn fresh(&mut self, stem: &str) -> String {
        self.counter += 1;
        format!("{stem}_{}", self.counter)
    }

    fn float(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        self.init.push(proto::TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: FLOAT,
            raw_data: data.iter().flat_map(|x| x.to_le_bytes()).collect(),
            name: name.to_owned(),
            ..Default::default()
        });
        name.to_owned()
    }

    fn ints(&mut self, name: &str, data: &[i64]) -> String {
        self.init.push(proto::TensorProto {
            dims: vec![data.len() as i64],
            data_type: INT64,
            int64_data: data.to_vec(),
            name: name.to_owned(),
            ..Default::default()
        });
        name.to_owned()
    }

    fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        output: String,
        attribute: Vec<proto::AttributeProto>,
    ) -> String {
        self.nodes.push(proto::NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![output.clone()],
            name: format!("{op}_{}", self.nodes.len()),
            op_type: op.to_owned(),
            attribute,
            domain: String::new(),
        });
        output
    }

    /// `x[:, start..start + len]`.
    fn slice(&mut self, x: &str, start: usize, len: usize, stem: &str) -> String {
        let s = self.ints(&format!("{stem}.slice_start"), &[start as i64]);
        let e = self.ints(&format!("{stem}.slice_end"), &[(start + len) as i64]);
        let a = self.ints(&format!("{stem}.slice_axis"), &[1]);
        let out = self.fresh(stem);
        self.node("Slice", &[x, &s, &e, &a], out, Vec::new())
    }

    /// `x Wᵀ + b` with the snapshot's parameters `<prefix>.weight` and `<prefix>.bias`, then
    /// SiLU when `silu`.
    fn linear(
        &mut self,
        snap: &PolicySnapshot,
        x: &str,
        prefix: &str,
        silu: bool,
    ) -> Result<String> {
        let w = param(snap, &format!("{prefix}.weight"))?;
        let b = param(snap, &format!("{prefix}.bias"))?;
        ensure!(
            w.1.len() == 2 && b.1.len() == 1,
            "`{prefix}` is not a linear layer"
        );
        let wn = self.float(&format!("{prefix}.weight"), &w.1, w.2.clone());
        let bn = self.float(&format!("{prefix}.bias"), &b.1, b.2.clone());
        let out = self.fresh(prefix);
        let trans_b = proto::AttributeProto {
            name: "transB".to_owned(),
            i: 1,
            r#type: 2,
            ..Default::default()
        };
        let y = self.node("Gemm", &[x, &wn, &bn], out, vec![trans_b]);
        if !silu {
            return Ok(y);
        }
        let sig = self.fresh(&format!("{prefix}.sigmoid"));
        let s = self.node("Sigmoid", &[&y], sig, Vec::new());
        let act = self.fresh(&format!("{prefix}.silu"));
        Ok(self.node("Mul", &[&y, &s], act, Vec::new()))
    }
}

fn param<'a>(snap: &'a PolicySnapshot, name: &str) -> Result<&'a (String, Vec<usize>, Vec<f32>)> {
    snap.params
        .iter()
        .find(|(n, _, _)| n == name)
        .with_context(|| format!("the snapshot has no parameter `{name}`"))
}

/// One head's graph from the normalised observation `x`: encoders, trunk of `hidden` layers,
/// output layer.
fn head(
    b: &mut Builder,
    snap: &PolicySnapshot,
    x: &str,
    head: &str,
    hidden: usize,
) -> Result<String> {
    let layout = &snap.layout;
    let cfg = &snap.policy;
    let (present, history, preview) = (
        layout.present_len(),
        layout.history_len(),
        layout.preview_len(),
    );
    let encoders = [
        (
            "history_encoder",
            present,
            history,
            cfg.history_encoder.len(),
        ),
        (
            "preview_encoder",
            present + history,
            preview,
            cfg.preview_encoder.len(),
        ),
    ];
    let mut z = if encoders.iter().all(|e| e.2 == 0 || e.3 == 0) {
        // No encoder acts: the trunk reads the normalised observation whole, in order.
        x.to_owned()
    } else {
        let mut parts = vec![b.slice(x, 0, present, &format!("{head}.present"))];
        for (part, start, len, layers) in encoders {
            if len == 0 {
                continue;
            }
            let mut h = b.slice(x, start, len, &format!("{head}.{part}.input"));
            for k in 0..layers {
                h = b.linear(snap, &h, &format!("{head}.{part}.{k}"), true)?;
            }
            parts.push(h);
        }
        let axis = proto::AttributeProto {
            name: "axis".to_owned(),
            i: 1,
            r#type: 2,
            ..Default::default()
        };
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        let out = b.fresh(&format!("{head}.trunk.input"));
        b.node("Concat", &refs, out, vec![axis])
    };
    for k in 0..hidden {
        z = b.linear(snap, &z, &format!("{head}.trunk.{k}"), true)?;
    }
    b.linear(snap, &z, &format!("{head}.out.0"), false)
}

fn value_info(name: &str, dims: [Option<usize>; 2]) -> proto::ValueInfoProto {
    proto::ValueInfoProto {
        name: name.to_owned(),
        r#type: Some(proto::TypeProto {
            tensor_type: Some(proto::TensorTypeProto {
                elem_type: FLOAT,
                shape: Some(proto::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|d| match d {
                            Some(v) => proto::Dimension {
                                dim_value: Some(*v as i64),
                                dim_param: None,
                            },
                            None => proto::Dimension {
                                dim_value: None,
                                dim_param: Some("batch".to_owned()),
                            },
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

/// The ONNX model of `snap`'s deterministic policy, with `env` (the environment it was trained
/// in) in its metadata.
pub fn export_model(
    snap: &PolicySnapshot,
    env: &EnvConfig,
    training_seeds: &[u64],
) -> Result<proto::ModelProto> {
    // The network must be what the configuration says (the same check acting makes).
    snap.network()
        .map_err(|e| anyhow::anyhow!("the snapshot does not build a network: {e}"))?;
    let n = &snap.normalizer;
    let d = snap.layout.dim;
    ensure!(
        n.dim() == d,
        "the normaliser has {} entries and the observation {d}",
        n.dim()
    );
    if !n.is_valid() {
        bail!("the snapshot's normaliser is not finite");
    }
    let mut b = Builder {
        nodes: Vec::new(),
        init: Vec::new(),
        counter: 0,
    };
    let mean = b.float(
        "normalizer.mean",
        &[d],
        n.mean.iter().map(|&m| m as f32).collect(),
    );
    let scale = b.float(
        "normalizer.inv_std",
        &[d],
        n.var
            .iter()
            .map(|&v| (1.0 / (v + NORMALIZER_EPS).sqrt()) as f32)
            .collect(),
    );
    let lo = b.float("normalizer.clip_min", &[], vec![-n.clip as f32]);
    let hi = b.float("normalizer.clip_max", &[], vec![n.clip as f32]);
    let centred = b.fresh("obs.centred");
    let centred = b.node("Sub", &[INPUT, &mean], centred, Vec::new());
    let scaled = b.fresh("obs.scaled");
    let scaled = b.node("Mul", &[&centred, &scale], scaled, Vec::new());
    let x = b.node(
        "Clip",
        &[&scaled, &lo, &hi],
        "obs.normalised".to_owned(),
        Vec::new(),
    );
    let action = head(&mut b, snap, &x, "actor", snap.policy.actor_hidden.len())?;
    let value = head(&mut b, snap, &x, "critic", snap.policy.critic_hidden.len())?;
    b.node("Identity", &[&action], ACTION_OUTPUT.to_owned(), Vec::new());
    b.node("Identity", &[&value], VALUE_OUTPUT.to_owned(), Vec::new());

    let env_toml = toml::to_string(env).context("the environment configuration as TOML")?;
    let meta = [
        (META_ENV_CONFIG, env_toml),
        ("roverfly.obs_layout", serde_json::to_string(&snap.layout)?),
        ("roverfly.policy_config", serde_json::to_string(&snap.policy)?),
        ("roverfly.policy_version", snap.version.to_string()),
        ("roverfly.config_hash", snap.config_hash.clone()),
        (META_TRAINING_SEEDS, serde_json::to_string(training_seeds)?),
        ("roverfly.input", INPUT.to_owned()),
        (
            "roverfly.outputs",
            format!("{ACTION_OUTPUT} [batch, action_dim] (deterministic, before the ±1 clip), {VALUE_OUTPUT} [batch, 1]"),
        ),
    ];
    Ok(proto::ModelProto {
        ir_version: 8,
        producer_name: "roverfly-rs".to_owned(),
        producer_version: env!("CARGO_PKG_VERSION").to_owned(),
        doc_string: "RoVerFly policy: observation in, deterministic action out; the observation \
                     normaliser is folded in as the first operation."
            .to_owned(),
        graph: Some(proto::GraphProto {
            node: b.nodes,
            name: "roverfly_policy".to_owned(),
            initializer: b.init,
            input: vec![value_info(INPUT, [None, Some(d)])],
            output: vec![
                value_info(ACTION_OUTPUT, [None, Some(snap.layout.action_dim)]),
                value_info(VALUE_OUTPUT, [None, Some(1)]),
            ],
        }),
        opset_import: vec![proto::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        metadata_props: meta
            .into_iter()
            .map(|(key, value)| proto::StringStringEntryProto {
                key: key.to_owned(),
                value,
            })
            .collect(),
    })
}

/// Writes `snap`'s ONNX model to `path` (atomically: a temporary file renamed into place).
pub fn export_file(
    snap: &PolicySnapshot,
    env: &EnvConfig,
    training_seeds: &[u64],
    path: &Path,
) -> Result<usize> {
    let bytes = export_model(snap, env, training_seeds)?.encode_to_vec();
    let tmp = path.with_extension("onnx.tmp");
    std::fs::write(&tmp, &bytes).with_context(|| format!("cannot write `{}`", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move `{}` to `{}`", tmp.display(), path.display()))?;
    Ok(bytes.len())
}

/// How an exported file compared with the Rust policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportCheck {
    /// Observations compared.
    pub rows: usize,
    /// Largest |ONNX − Rust| over every action and value entry.
    pub max_abs_diff: f64,
    /// Largest |ONNX − Rust| / max(1, |Rust|).
    pub max_rel_diff: f64,
}

/// Observations the policy actually meets: `rows` steps of `env` flown by the policy's own
/// deterministic action from seed `seed` (new episodes as old ones end), plus noise-free
/// extremes (all zeros, and ±1e3 entries that the normaliser's clip must hold).
pub fn sample_observations(
    snap: &PolicySnapshot,
    env: &EnvConfig,
    rows: usize,
    seed: u64,
) -> Result<Vec<f32>> {
    let mut policy = f32_policy(snap)?;
    let mut e = roverfly_common::env::Env::new(std::sync::Arc::new(env.clone()), seed, 0)?;
    let d = e.obs_dim();
    ensure!(
        d == snap.layout.dim,
        "the environment makes {d} observation entries and the policy reads {}",
        snap.layout.dim
    );
    let mut obs = vec![0.0f32; d];
    e.reset(&mut obs)?;
    let mut out = Vec::with_capacity((rows + 3) * d);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
    for _ in 0..rows {
        out.extend_from_slice(&obs);
        let a = policy.act(&obs, 1, true, &mut rng)?;
        let step = e.step(&a.actions, &mut obs)?;
        if step.terminated.is_some() || step.truncated {
            e.reset(&mut obs)?;
        }
    }
    out.extend(std::iter::repeat_n(0.0, d));
    out.extend((0..d).map(|i| if i % 2 == 0 { 1e3 } else { -1e3 }));
    out.extend((0..d).map(|i| if i % 2 == 0 { -1e3 } else { 1e3 }));
    Ok(out)
}

/// Runs the ONNX file at `path` through this crate's reader on [`sample_observations`] and
/// compares its action and value outputs with the Rust policy's.
pub fn check_file(
    snap: &PolicySnapshot,
    env: &EnvConfig,
    path: &Path,
    rows: usize,
    seed: u64,
) -> Result<ExportCheck> {
    let obs = sample_observations(snap, env, rows, seed)?;
    let d = snap.layout.dim;
    let n = obs.len() / d;
    let model = crate::onnx::OnnxModel::load(path)?;
    let outs = model.run(&[(INPUT, crate::onnx::Tensor::f32(vec![n, d], obs.clone()))])?;
    ensure!(
        outs.len() == 2,
        "the model has {} outputs, 2 expected",
        outs.len()
    );
    let mut policy = f32_policy(snap)?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let want = policy.act(&obs, n, true, &mut rng)?;
    let (mut max_abs_diff, mut max_rel_diff) = (0.0f64, 0.0f64);
    for (out, reference, what) in [
        (&outs[0], &want.actions, ACTION_OUTPUT),
        (&outs[1], &want.values, VALUE_OUTPUT),
    ] {
        let got = out
            .as_f32()
            .with_context(|| format!("output `{what}` is not float"))?;
        ensure!(
            got.len() == reference.len(),
            "output `{what}` has {} entries, {} expected",
            got.len(),
            reference.len()
        );
        for (g, r) in got.iter().zip(reference.iter()) {
            let diff = (f64::from(*g) - f64::from(*r)).abs();
            max_abs_diff = max_abs_diff.max(diff);
            max_rel_diff = max_rel_diff.max(diff / f64::from(r.abs()).max(1.0));
        }
    }
    Ok(ExportCheck {
        rows: n,
        max_abs_diff,
        max_rel_diff,
    })
}

/// Writes [`sample_observations`] with the Rust policy's deterministic actions and values as
/// JSON: `{"obs_dim", "action_dim", "obs": [..], "action": [..], "value": [..]}`, row-major.
pub fn write_check_data(
    snap: &PolicySnapshot,
    env: &EnvConfig,
    path: &Path,
    rows: usize,
    seed: u64,
) -> Result<()> {
    let obs = sample_observations(snap, env, rows, seed)?;
    let n = obs.len() / snap.layout.dim;
    let mut policy = f32_policy(snap)?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let want = policy.act(&obs, n, true, &mut rng)?;
    let doc = serde_json::json!({
        "obs_dim": snap.layout.dim,
        "action_dim": snap.layout.action_dim,
        "obs": obs,
        "action": want.actions,
        "value": want.values,
    });
    std::fs::write(path, serde_json::to_vec(&doc)?)
        .with_context(|| format!("cannot write `{}`", path.display()))
}

/// The snapshot's policy on f32 arithmetic, whatever it was trained in: what the exported
/// graph computes (ONNX runtimes run it in f32), so the check compares like with like.
fn f32_policy(snap: &PolicySnapshot) -> Result<roverfly_common::policy::ActingPolicy> {
    let mut s = snap.clone();
    s.precision = roverfly_common::policy::Precision::F32;
    Ok(roverfly_common::policy::ActingPolicy::from_snapshot(&s)?)
}
