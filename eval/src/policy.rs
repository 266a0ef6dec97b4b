//! What the evaluator flies: a deterministic policy (the Gaussian mean) and the environment
//! it was trained for, from a checkpoint folder, a policy snapshot or an ONNX file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use roverfly_common::env::{EnvConfig, Profile};
use roverfly_common::policy::PolicySnapshot;
pub use roverfly_common::rollout::{EvalPolicy, PolicyFactory, SnapshotPolicy};
use roverfly_learner::checkpoint;
use roverfly_learner::config::TrainConfig;

use crate::onnx::{OnnxModel, Tensor};

/// An ONNX policy: observation in, the chosen output's first `action_dim` columns out.
#[derive(Debug, Clone)]
pub struct OnnxPolicy {
    model: Arc<OnnxModel>,
    input: String,
    output: usize,
    obs_dim: usize,
    action_dim: usize,
}

impl EvalPolicy for OnnxPolicy {
    fn act(&mut self, obs: &[f32], n: usize, out: &mut Vec<f32>) -> Result<()> {
        ensure!(
            obs.len() == n * self.obs_dim,
            "{} observations of {} entries expected, got {} values",
            n,
            self.obs_dim,
            obs.len()
        );
        let x = Tensor::f32(vec![n, self.obs_dim], obs.to_vec());
        let mut outs = self
            .model
            .run_outputs(&[(self.input.as_str(), x)], &[self.output])?;
        let y = outs.swap_remove(0);
        let v = y.as_f32().context("the ONNX action output is not float")?;
        ensure!(
            v.len() == n * self.action_dim,
            "ONNX output `{}` has shape {:?}; [{n}, {}] expected",
            self.model.outputs[self.output],
            y.shape,
            self.action_dim
        );
        out.clear();
        out.extend_from_slice(v);
        Ok(())
    }
}

/// Where a policy came from.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Provenance {
    /// What the user named (a path, or `zenoh:<run>`).
    pub source: String,
    /// Checkpoint, best, snapshot, onnx or live.
    pub kind: String,
    /// Policy version, when known.
    pub version: Option<u64>,
    /// Env steps it was trained on, when known.
    pub env_steps: Option<u64>,
    /// Training seed and the in-training evaluation seed, when known (evaluation seeds must
    /// differ from both).
    pub training_seeds: Vec<u64>,
    /// History length H of its observation.
    pub history: usize,
    /// Observation entries.
    pub obs_dim: usize,
    /// Hash of its training configuration, when known.
    pub config_hash: Option<String>,
}

/// A policy to evaluate and the environment it flies in.
#[derive(Clone)]
pub struct LoadedPolicy {
    /// Where it came from.
    pub provenance: Provenance,
    /// The evaluation environment (the run's, with its `eval.env` changes).
    pub env: EnvConfig,
    /// Instances.
    pub factory: PolicyFactory,
}

impl std::fmt::Debug for LoadedPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedPolicy")
            .field("provenance", &self.provenance)
            .finish_non_exhaustive()
    }
}

/// The snapshot's policy in `env`, checked against the environment's observation layout.
pub fn from_snapshot(
    snapshot: PolicySnapshot,
    env: EnvConfig,
    mut provenance: Provenance,
) -> Result<LoadedPolicy> {
    let layout = roverfly_common::env::Env::new(Arc::new(env.clone()), 0, 0)
        .context("the evaluation environment is invalid")?
        .layout()
        .clone();
    ensure!(
        layout == snapshot.layout,
        "the policy reads a {}-entry observation (H = {}, F = {}), but its environment makes {} \
         (H = {}, F = {})",
        snapshot.layout.dim,
        snapshot.layout.history,
        snapshot.layout.preview,
        layout.dim,
        layout.history,
        layout.preview
    );
    provenance.version = Some(snapshot.version);
    provenance.history = layout.history;
    provenance.obs_dim = layout.dim;
    provenance.config_hash = Some(snapshot.config_hash.clone());
    Ok(LoadedPolicy {
        provenance,
        env,
        // Checked here, not in a worker.
        factory: SnapshotPolicy::factory(snapshot)?,
    })
}

/// A run folder (its latest checkpoint, or `checkpoints/best/` with `best`), a checkpoint
/// folder (`checkpoints/update-…`, `checkpoints/best`), or a snapshot file
/// (`policy.safetensors`, next to or under a run's `config.toml`).
pub fn from_path(path: &Path, best: bool) -> Result<LoadedPolicy> {
    if path.extension().is_some_and(|e| e == "onnx") {
        ensure!(!best, "--best applies to run folders, not ONNX files");
        return from_onnx(path);
    }
    let (snapshot, env, provenance) = read_snapshot(path, best)?;
    from_snapshot(snapshot, env, provenance)
}

/// The folder `checkpoints/latest` names in `run_dir` when it holds a policy but no optimiser
/// state (a run committed with its last policy only), so that policy can be evaluated alone.
fn latest_policy_only(run_dir: &Path) -> Option<PathBuf> {
    let dir = checkpoint::latest_dir(run_dir).ok()?;
    (dir.join("policy.safetensors").is_file() && !dir.join("optimizer.safetensors").exists())
        .then_some(dir)
}

/// The snapshot a run folder, checkpoint folder or snapshot file names (see [`from_path`]),
/// with its evaluation environment (the run's training environment with its `eval.env`
/// changes) and where it came from.
pub fn read_snapshot(path: &Path, best: bool) -> Result<(PolicySnapshot, EnvConfig, Provenance)> {
    ensure!(path.exists(), "`{}` does not exist", path.display());
    let (run_dir, snapshot, env_steps, kind) = if path.join("config.toml").exists()
        && path.join("checkpoints").is_dir()
    {
        if best {
            let (s, e) = read_best(path)?;
            (path.to_path_buf(), s, e, "best")
        } else {
            let ck = match checkpoint::read_latest(path) {
                Ok(ck) => ck,
                // A committed run may keep only its last policy, without the optimiser state
                // training would need: the evaluation needs only the policy.
                Err(e) => match latest_policy_only(path) {
                    Some(dir) => return read_snapshot(&dir, false),
                    None => {
                        return Err(anyhow::Error::new(e).context(format!(
                            "cannot read the latest checkpoint of `{}`",
                            path.display()
                        )))
                    }
                },
            };
            (
                path.to_path_buf(),
                ck.snapshot,
                Some(ck.state.env_steps),
                "checkpoint",
            )
        }
    } else {
        ensure!(
            !best,
            "--best applies to run folders (with config.toml and checkpoints/)"
        );
        let (dir, file) = if path.is_dir() {
            (path.to_path_buf(), path.join("policy.safetensors"))
        } else {
            (
                path.parent()
                    .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
                path.to_path_buf(),
            )
        };
        let bytes =
            std::fs::read(&file).with_context(|| format!("cannot read `{}`", file.display()))?;
        let s = PolicySnapshot::from_bytes(&bytes)
            .with_context(|| format!("`{}` is not a policy snapshot", file.display()))?;
        // A checkpoint folder has state.json, `checkpoints/best/` has eval.json; both name the
        // env steps.
        let steps_in = |f: &str| {
            std::fs::read(dir.join(f))
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .and_then(|v| v.get("env_steps").and_then(serde_json::Value::as_u64))
        };
        let steps = steps_in("state.json").or_else(|| steps_in("eval.json"));
        let kind = if dir.join("state.json").exists() {
            "checkpoint"
        } else if dir.join("eval.json").exists() {
            "best"
        } else {
            "snapshot"
        };
        let run = find_run_dir(&dir).with_context(|| {
            format!(
                "no config.toml next to or above `{}`: the evaluator needs the training configuration",
                file.display()
            )
        })?;
        (run, s, steps, kind)
    };
    let cfg_path = run_dir.join("config.toml");
    let cfg = TrainConfig::from_file_for_evaluation(&cfg_path).with_context(|| {
        format!(
            "cannot read the training configuration `{}`",
            cfg_path.display()
        )
    })?;
    let env = cfg.eval_env()?;
    Ok((
        snapshot,
        env,
        Provenance {
            source: path.display().to_string(),
            kind: kind.to_owned(),
            version: None,
            env_steps,
            training_seeds: vec![cfg.seed, cfg.eval.seed],
            history: 0,
            obs_dim: 0,
            config_hash: None,
        },
    ))
}

fn read_best(run: &Path) -> Result<(PolicySnapshot, Option<u64>)> {
    let dir = checkpoint::dir(run).join("best");
    let file = dir.join("policy.safetensors");
    let bytes = std::fs::read(&file).with_context(|| {
        format!(
            "cannot read `{}` (has the run evaluated yet?)",
            file.display()
        )
    })?;
    let s = PolicySnapshot::from_bytes(&bytes)
        .with_context(|| format!("`{}` is not a policy snapshot", file.display()))?;
    Ok((s, checkpoint::read_best(run).map(|b| b.env_steps)))
}

/// The nearest folder at or above `dir` (three levels at most) with a `config.toml`.
fn find_run_dir(dir: &Path) -> Option<PathBuf> {
    let mut d = Some(dir);
    for _ in 0..4 {
        let here = d?;
        if here.join("config.toml").exists() {
            return Some(here.to_path_buf());
        }
        d = here.parent();
    }
    None
}

/// The metadata value under `key`, parsed; `None` when the model has none.
fn onnx_metadata<T>(
    model: &OnnxModel,
    path: &Path,
    key: &str,
    parse: impl FnOnce(&str) -> Result<T>,
) -> Result<Option<T>> {
    model
        .metadata_value(key)
        .map(|text| {
            parse(text).with_context(|| format!("`{}`: its `{key}` metadata", path.display()))
        })
        .transpose()
}

/// An ONNX policy with one input whose first output is the action: one this project exported
/// flies in the environment its metadata names, any other (the published reference policy) in
/// the reference profile.
pub fn from_onnx(path: &Path) -> Result<LoadedPolicy> {
    let model = OnnxModel::load(path)?;
    // A model this project exported names its environment and training seeds; any other flies
    // in the reference profile (the published policy's contract).
    let env = onnx_metadata(&model, path, crate::export::META_ENV_CONFIG, |t| {
        Ok(EnvConfig::from_toml_str(t)?)
    })?
    .unwrap_or_else(|| EnvConfig::preset(Profile::Reference));
    let training_seeds: Vec<u64> =
        onnx_metadata(&model, path, crate::export::META_TRAINING_SEEDS, |t| {
            Ok(serde_json::from_str(t)?)
        })?
        .unwrap_or_default();
    let e = roverfly_common::env::Env::new(Arc::new(env.clone()), 0, 0)?;
    let (obs_dim, action_dim, history) = (e.obs_dim(), e.action_dim(), e.layout().history);
    let Some((input, dims)) = model.inputs.first().cloned() else {
        bail!("`{}` has no graph input", path.display());
    };
    ensure!(
        model.inputs.len() == 1,
        "`{}` has {} inputs; a policy takes one observation",
        path.display(),
        model.inputs.len()
    );
    if let Some(Some(d)) = dims.last() {
        ensure!(
            *d == obs_dim,
            "`{}` takes {d} observation entries; its environment makes {obs_dim}",
            path.display()
        );
    }
    let policy = OnnxPolicy {
        model: Arc::new(model),
        input,
        output: 0,
        obs_dim,
        action_dim,
    };
    // Fail now on a model that does not run, or not on batches (the evaluator batches
    // episodes): two zero observations.
    let mut probe = policy.clone();
    let mut out = Vec::new();
    probe
        .act(&vec![0.0; 2 * obs_dim], 2, &mut out)
        .with_context(|| {
            format!(
                "`{}` does not run on a {obs_dim}-entry observation",
                path.display()
            )
        })?;
    Ok(LoadedPolicy {
        provenance: Provenance {
            source: path.display().to_string(),
            kind: "onnx".to_owned(),
            version: None,
            env_steps: None,
            training_seeds,
            history,
            obs_dim,
            config_hash: None,
        },
        env,
        factory: Arc::new(move || Ok(Box::new(policy.clone()) as Box<dyn EvalPolicy>)),
    })
}
