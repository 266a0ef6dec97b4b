//! Checkpoints: weights and normaliser (the policy snapshot), optimiser state, counters, RNG
//! state and the resolved configuration, written atomically under `<run>/checkpoints/`.
//!
//! Layout: `checkpoints/update-<N>/{policy.safetensors, optimizer.safetensors, state.json,
//! config.toml}` and `checkpoints/latest` (the name of the newest). A checkpoint is written
//! into `update-<N>.tmp`, synced, renamed into place, and only then named in `latest` (itself
//! replaced by rename), so a crash at any point leaves the previous checkpoint intact.

use std::borrow::Cow;
use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use rand_chacha::ChaCha8Rng;
use roverfly_common::policy::PolicySnapshot;
use safetensors::tensor::{Dtype, View};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use crate::optim::{Adam, AdamConfig};

/// Format version of `state.json` and `optimizer.safetensors`.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;

/// A checkpoint that cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File-system failure.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// Unreadable or inconsistent content.
    #[error("checkpoint {path} is corrupt or does not match: {message}")]
    Corrupt {
        /// The path.
        path: String,
        /// What is wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn corrupt(path: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Corrupt {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// A ChaCha8 generator's position.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// Seed, hex.
    pub seed: String,
    /// Stream.
    pub stream: u64,
    /// Word position, decimal (a u128).
    pub word_pos: String,
}

impl RngState {
    /// The state of `rng`.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The generator again.
    pub fn restore(&self) -> Option<ChaCha8Rng> {
        use rand::SeedableRng;
        if self.seed.len() != 64 {
            return None;
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(self.seed.get(2 * i..2 * i + 2)?, 16).ok()?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().ok()?);
        Some(rng)
    }
}

/// Counters and generator state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Format version.
    pub format_version: u32,
    /// Updates done (= policy version).
    pub update: u64,
    /// Environment steps consumed by updates.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Training wall-clock time so far, s.
    pub wall_seconds: f64,
    /// Times this run has been resumed (new environment streams each time).
    pub resumes: u64,
    /// The minibatch-shuffling generator.
    pub shuffle_rng: RngState,
    /// Hash of the configuration the run was started with.
    pub config_hash: String,
    /// The transport's cumulative counters (`wire/...`) over every earlier learner session of
    /// the run, which this session's are added to.
    #[serde(default)]
    pub wire_counters: std::collections::BTreeMap<String, f64>,
    /// Chunks dropped by the learner over every earlier session.
    #[serde(default)]
    pub dropped_chunks: u64,
    /// SHA-256 of the demonstrations (`ppo.demonstrations`) the run trains with, from the
    /// session that first used them: a resume refuses a file that no longer holds those rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrations_digest: Option<String>,
    /// The files those rows were joined from (`ppo.demonstrations.file`, then `more_files`),
    /// as the configuration names them: a resume naming the same files refuses other rows, and
    /// one naming other files trains toward theirs from then on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub demonstrations_files: Vec<String>,
}

impl TrainState {
    /// Records the demonstrations this session trains toward (their SHA-256 and the files
    /// they were joined from); `None` (a session without them) keeps what earlier sessions
    /// recorded.
    pub fn record_demonstrations(&mut self, demos: Option<(String, Vec<String>)>) {
        if let Some((digest, files)) = demos {
            self.demonstrations_digest = Some(digest);
            self.demonstrations_files = files;
        }
    }

    /// The state of a run that has not trained yet: every counter 0, the shuffling generator
    /// at `shuffle_rng`, started with the configuration whose hash is `config_hash`.
    pub fn fresh(shuffle_rng: RngState, config_hash: &str) -> Self {
        Self {
            format_version: CHECKPOINT_FORMAT_VERSION,
            update: 0,
            env_steps: 0,
            episodes: 0,
            wall_seconds: 0.0,
            resumes: 0,
            shuffle_rng,
            config_hash: config_hash.to_owned(),
            wire_counters: std::collections::BTreeMap::new(),
            dropped_chunks: 0,
            demonstrations_digest: None,
            demonstrations_files: Vec::new(),
        }
    }
}

/// Everything a resume needs.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Weights, normaliser, version, layout.
    pub snapshot: PolicySnapshot,
    /// Optimiser moments and step.
    pub adam: Adam,
    /// Counters.
    pub state: TrainState,
    /// The resolved configuration, TOML.
    pub config_toml: String,
}

struct Raw(Vec<usize>, Vec<u8>);

impl View for &Raw {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.0
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.1)
    }
    fn data_len(&self) -> usize {
        self.1.len()
    }
}

fn optimizer_bytes(adam: &Adam, snapshot: &PolicySnapshot) -> Result<Vec<u8>, String> {
    let mut raws = Vec::new();
    for (k, (name, shape, _)) in snapshot.params.iter().enumerate() {
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        raws.push((format!("m.{name}"), Raw(shape.clone(), bytes(&adam.m[k]))));
        raws.push((format!("v.{name}"), Raw(shape.clone(), bytes(&adam.v[k]))));
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_owned(), "roverfly-optimizer".to_owned());
    meta.insert(
        "format_version".to_owned(),
        CHECKPOINT_FORMAT_VERSION.to_string(),
    );
    meta.insert("step".to_owned(), adam.step.to_string());
    meta.insert(
        "config".to_owned(),
        serde_json::to_string(&adam.config).map_err(|e| e.to_string())?,
    );
    let views: Vec<(String, &Raw)> = raws.iter().map(|(n, r)| (n.clone(), r)).collect();
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())?;
    roverfly_common::policy::canonical_safetensors(&bytes)
}

fn optimizer_from(bytes: &[u8], snapshot: &PolicySnapshot) -> Result<Adam, String> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some("roverfly-optimizer") {
        return Err("optimizer.safetensors: not a roverfly optimizer state".to_owned());
    }
    let step: u64 = meta
        .get("step")
        .and_then(|s| s.parse().ok())
        .ok_or("optimizer.safetensors: missing step")?;
    let config: AdamConfig = meta
        .get("config")
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or("optimizer.safetensors: missing config")?;
    let mut m = Vec::new();
    let mut v = Vec::new();
    for (name, shape, _) in &snapshot.params {
        for (prefix, out) in [("m", &mut m), ("v", &mut v)] {
            let key = format!("{prefix}.{name}");
            let t = st
                .tensor(&key)
                .map_err(|_| format!("optimizer.safetensors: missing `{key}`"))?;
            if t.dtype() != Dtype::F32 || t.shape() != shape.as_slice() {
                return Err(format!(
                    "optimizer.safetensors: `{key}` is {:?} {:?}, the policy has {shape:?}",
                    t.dtype(),
                    t.shape()
                ));
            }
            let data: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if data.iter().any(|x| !x.is_finite()) {
                return Err(format!(
                    "optimizer.safetensors: `{key}` has non-finite entries"
                ));
            }
            out.push(data);
        }
    }
    Ok(Adam { config, step, m, v })
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// The checkpoints folder of a run.
pub fn dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

/// Removes what a crash mid-write left in a run's checkpoint folder (`*.tmp` folders and
/// files, never a complete checkpoint); returns how many.
pub fn remove_stale(run_dir: &Path) -> Result<usize, CheckpointError> {
    let root = dir(run_dir);
    let Ok(entries) = fs::read_dir(&root) else {
        return Ok(0);
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "tmp") {
            if p.is_dir() {
                fs::remove_dir_all(&p).map_err(io(&p))?;
            } else {
                fs::remove_file(&p).map_err(io(&p))?;
            }
            removed += 1;
        }
    }
    Ok(removed)
}

/// Writes `ckpt` atomically and keeps the newest `keep`; returns its folder.
pub fn write(run_dir: &Path, ckpt: &Checkpoint, keep: usize) -> Result<PathBuf, CheckpointError> {
    let root = dir(run_dir);
    fs::create_dir_all(&root).map_err(io(&root))?;
    let name = format!("update-{:08}", ckpt.state.update);
    let tmp = root.join(format!("{name}.tmp"));
    let fin = root.join(&name);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let policy = ckpt
        .snapshot
        .to_bytes()
        .map_err(|e| corrupt(&tmp, e.to_string()))?;
    write_synced(&tmp.join("policy.safetensors"), &policy)?;
    let opt = optimizer_bytes(&ckpt.adam, &ckpt.snapshot).map_err(|e| corrupt(&tmp, e))?;
    write_synced(&tmp.join("optimizer.safetensors"), &opt)?;
    let state = serde_json::to_vec_pretty(&ckpt.state).map_err(|e| corrupt(&tmp, e.to_string()))?;
    write_synced(&tmp.join("state.json"), &state)?;
    write_synced(&tmp.join("config.toml"), ckpt.config_toml.as_bytes())?;
    if fin.exists() {
        fs::remove_dir_all(&fin).map_err(io(&fin))?;
    }
    fs::rename(&tmp, &fin).map_err(io(&fin))?;
    let latest_tmp = root.join("latest.tmp");
    write_synced(&latest_tmp, name.as_bytes())?;
    let latest = root.join("latest");
    fs::rename(&latest_tmp, &latest).map_err(io(&latest))?;
    // Prune: keep the newest `keep` complete checkpoints.
    let mut all: Vec<PathBuf> = fs::read_dir(&root)
        .map_err(io(&root))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("update-") && !n.ends_with(".tmp"))
        })
        .collect();
    all.sort();
    let excess = all.len().saturating_sub(keep.max(1));
    for p in all.into_iter().take(excess) {
        if p != fin {
            let _ = fs::remove_dir_all(&p);
        }
    }
    Ok(fin)
}

/// The checkpoint folder `latest` names in `run_dir` (checked to be a name inside
/// `checkpoints/`, not that the folder is whole).
pub fn latest_dir(run_dir: &Path) -> Result<PathBuf, CheckpointError> {
    let root = dir(run_dir);
    let latest = root.join("latest");
    let name = fs::read_to_string(&latest).map_err(io(&latest))?;
    let name = name.trim();
    if name.is_empty() || name.contains('/') || name.contains("..") {
        return Err(corrupt(
            &latest,
            format!("names `{name}`, not a checkpoint folder"),
        ));
    }
    Ok(root.join(name))
}

/// Reads the checkpoint `latest` names in `run_dir`, checking every part.
pub fn read_latest(run_dir: &Path) -> Result<Checkpoint, CheckpointError> {
    read(&latest_dir(run_dir)?)
}

/// Reads one checkpoint folder.
pub fn read(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let file = |name: &str| {
        let p = path.join(name);
        fs::read(&p).map_err(io(&p))
    };
    let (policy, optimizer, state) = (
        file("policy.safetensors")?,
        file("optimizer.safetensors")?,
        file("state.json")?,
    );
    let c = path.join("config.toml");
    let config_toml = fs::read_to_string(&c).map_err(io(&c))?;
    decode(&policy, &optimizer, &state, config_toml)
        .map_err(|(name, message)| corrupt(&path.join(name), message))
}

/// Decodes and cross-checks a checkpoint's files (untrusted bytes): the error names the file
/// at fault.
pub fn decode(
    policy: &[u8],
    optimizer: &[u8],
    state: &[u8],
    config_toml: String,
) -> Result<Checkpoint, (&'static str, String)> {
    let snapshot =
        PolicySnapshot::from_bytes(policy).map_err(|e| ("policy.safetensors", e.to_string()))?;
    let adam = optimizer_from(optimizer, &snapshot).map_err(|e| ("optimizer.safetensors", e))?;
    let state: TrainState =
        serde_json::from_slice(state).map_err(|e| ("state.json", e.to_string()))?;
    if state.format_version != CHECKPOINT_FORMAT_VERSION {
        return Err((
            "state.json",
            format!(
                "format_version {}, this build reads {CHECKPOINT_FORMAT_VERSION}",
                state.format_version
            ),
        ));
    }
    if state.update != snapshot.version {
        return Err((
            "state.json",
            format!(
                "update {} but the policy is version {}",
                state.update, snapshot.version
            ),
        ));
    }
    if state.shuffle_rng.restore().is_none() {
        return Err(("state.json", "unreadable shuffle_rng".to_owned()));
    }
    Ok(Checkpoint {
        snapshot,
        adam,
        state,
        config_toml,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn rng_state_restores_the_exact_stream_position() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        rng.set_stream(7);
        for _ in 0..1001 {
            rng.random::<u32>();
        }
        let saved = RngState::of(&rng);
        let json = serde_json::to_string(&saved).expect("json");
        let mut back = serde_json::from_str::<RngState>(&json)
            .expect("parse")
            .restore()
            .expect("restore");
        for _ in 0..100 {
            assert_eq!(rng.random::<u64>(), back.random::<u64>());
        }
        let bad = RngState {
            seed: "zz".to_owned(),
            ..saved
        };
        assert!(bad.restore().is_none());
    }
}

/// How the best policy so far was judged: fewer failed evaluation episodes first, then the
/// lower mean payload RMSE.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BestEval {
    /// Policy version.
    pub version: u64,
    /// Env steps trained on.
    pub env_steps: u64,
    /// Evaluation episodes.
    pub episodes: usize,
    /// Of which failed (terminated early).
    pub failures: usize,
    /// Mean payload RMSE, m.
    pub mean_rmse: f64,
    /// Largest episode RMSE, m.
    pub max_rmse: f64,
    /// Evaluation seed.
    pub seed: u64,
}

impl BestEval {
    /// Whether `self` beats `other`.
    pub fn beats(&self, other: &BestEval) -> bool {
        (self.failures, self.mean_rmse) < (other.failures, other.mean_rmse)
    }
}

/// The record of `checkpoints/best/`, if there is one.
pub fn read_best(run_dir: &Path) -> Option<BestEval> {
    let text = fs::read(dir(run_dir).join("best").join("eval.json")).ok()?;
    serde_json::from_slice(&text).ok()
}

/// Replaces `checkpoints/best/` (policy snapshot and `eval.json`) atomically.
pub fn write_best(
    run_dir: &Path,
    snapshot: &PolicySnapshot,
    eval: &BestEval,
) -> Result<PathBuf, CheckpointError> {
    let root = dir(run_dir);
    fs::create_dir_all(&root).map_err(io(&root))?;
    let tmp = root.join("best.tmp");
    let fin = root.join("best");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let policy = snapshot
        .to_bytes()
        .map_err(|e| corrupt(&tmp, e.to_string()))?;
    write_synced(&tmp.join("policy.safetensors"), &policy)?;
    let json = serde_json::to_vec_pretty(eval).map_err(|e| corrupt(&tmp, e.to_string()))?;
    write_synced(&tmp.join("eval.json"), &json)?;
    let old = root.join("best.old");
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    if fin.exists() {
        fs::rename(&fin, &old).map_err(io(&fin))?;
    }
    fs::rename(&tmp, &fin).map_err(io(&fin))?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(fin)
}
