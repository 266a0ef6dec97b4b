//! Demonstrations: observations paired with the actions a controller took there, for a
//! behaviour-cloning term in the learner (`ppo.demonstrations`). `roverfly-eval recover
//! --demonstrations FILE` writes them from the corrected flights that save failed starts.
//!
//! The file is a safetensors document:
//! * `observations` f32 `[N, obs_dim]`: raw observations, as the environment produced them
//!   (the learner normalises them with its own running normaliser);
//! * `actions` f32 `[N, action_dim]`: the action flown there, in [−1, 1].
//!
//! Metadata (strings): `format` = `roverfly-demonstrations`, `format_version` = `1`,
//! `obs_layout` (JSON of [`ObsLayout`]: a demonstration only means something to a policy that
//! reads the same observation), `env_contract` (JSON of the recording environment's `action`
//! and `observation` tables: what an action entry does and what an observation entry means),
//! `rows`, and `source` (free text: what flew them). Exactly the two tensors above.

use std::borrow::Cow;
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

use crate::snapshot::{canonical_safetensors, f32_bytes, Raw};
use roverfly_env::{EnvConfig, ObsLayout};
use sha2::{Digest, Sha256};

/// The `format` metadata value.
pub const DEMONSTRATIONS_FORMAT: &str = "roverfly-demonstrations";
/// The `format_version` this code writes and reads.
pub const DEMONSTRATIONS_FORMAT_VERSION: u32 = 1;
/// The largest demonstration file read (bytes), on disk and decompressed: about 700 k rows of
/// the paper's 372-entry observation.
pub const MAX_DEMONSTRATION_BYTES: u64 = 1 << 30;

/// A demonstration file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DemonstrationError {
    /// The file cannot be read.
    #[error("demonstrations {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file, or what it decompresses to, is larger than [`MAX_DEMONSTRATION_BYTES`].
    #[error("demonstrations {path}: {what} more than the {MAX_DEMONSTRATION_BYTES} bytes read")]
    TooLarge {
        /// The file.
        path: String,
        /// Its size on disk (`None`: it decompresses past the bound).
        bytes: Option<u64>,
        /// What was too large, in words.
        what: String,
    },
    /// Not a demonstration document, or one whose contents do not fit its own header.
    #[error("not a demonstration file: {0}")]
    Format(String),
    /// Well formed, but not for this policy.
    #[error("demonstrations: {0}")]
    Mismatch(String),
}

/// Observation–action pairs (row-major), with the layout of the observation and the contract
/// of the environment they were recorded in. Rows only come in checked ([`Self::push`],
/// [`Self::extend`], [`Self::from_bytes`]), so every value holds a whole number of valid rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstrations {
    layout: ObsLayout,
    contract: String,
    observations: Vec<f32>,
    actions: Vec<f32>,
    source: String,
}

/// The recording environment's contract: its `action` and `observation` tables as JSON.
fn contract_of(env: &EnvConfig) -> String {
    serde_json::json!({ "action": &env.action, "observation": &env.observation }).to_string()
}

fn format_err(m: impl Into<String>) -> DemonstrationError {
    DemonstrationError::Format(m.into())
}

impl Demonstrations {
    /// No rows yet, recorded in `env` (its observation layout and contract).
    pub fn new(env: &EnvConfig, source: &str) -> Self {
        Self {
            layout: env.layout(),
            contract: contract_of(env),
            observations: Vec::new(),
            actions: Vec::new(),
            source: source.to_owned(),
        }
    }

    /// No rows yet, for observations laid out as `layout` that come from no [`EnvConfig`]
    /// (another simulator, a test): their contract is empty, so [`Self::check_env`] refuses
    /// them for any environment, and only [`Self::check_layout`] applies.
    pub fn with_layout(layout: ObsLayout, source: &str) -> Self {
        Self {
            layout,
            contract: String::new(),
            observations: Vec::new(),
            actions: Vec::new(),
            source: source.to_owned(),
        }
    }

    /// The same rows under another `source`.
    pub fn renamed(mut self, source: &str) -> Self {
        self.source = source.to_owned();
        self
    }

    /// Rows held.
    pub fn rows(&self) -> usize {
        self.actions.len() / self.layout.action_dim.max(1)
    }

    /// The observation layout the rows were recorded under.
    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }

    /// The `rows × layout.dim` raw observations, row-major.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }

    /// The `rows × layout.action_dim` actions, each in [−1, 1], row-major.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }

    /// Row `i`'s observation and action (`None` past the last row).
    pub fn row(&self, i: usize) -> Option<(&[f32], &[f32])> {
        let (d, a) = (self.layout.dim, self.layout.action_dim);
        Some((
            self.observations.get(i * d..(i + 1) * d)?,
            self.actions.get(i * a..(i + 1) * a)?,
        ))
    }

    /// What flew them (free text).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// SHA-256 of the document ([`Self::to_bytes`]), hex: names these exact rows (a resumed
    /// run checks it).
    pub fn digest(&self) -> Result<String, DemonstrationError> {
        let h = Sha256::digest(self.to_bytes()?);
        Ok(h.iter().map(|b| format!("{b:02x}")).collect())
    }

    /// Appends `other`'s rows; refused unless it was recorded under the same layout and
    /// contract.
    pub fn extend(&mut self, other: &Demonstrations) -> Result<(), DemonstrationError> {
        if other.layout != self.layout || other.contract != self.contract {
            return Err(DemonstrationError::Mismatch(format!(
                "rows of `{}` were recorded in another environment than `{}`'s",
                other.source, self.source
            )));
        }
        self.observations.extend_from_slice(&other.observations);
        self.actions.extend_from_slice(&other.actions);
        Ok(())
    }

    /// Appends one row. Refuses a row of the wrong length, a non-finite entry or an action
    /// outside [−1, 1], so every value (and the file it writes) holds valid rows only.
    pub fn push(&mut self, obs: &[f32], action: &[f32]) -> Result<(), DemonstrationError> {
        self.check_row(obs, action, self.rows())
            .map_err(DemonstrationError::Mismatch)?;
        self.observations.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        Ok(())
    }

    fn check_row(&self, obs: &[f32], action: &[f32], row: usize) -> Result<(), String> {
        let (d, a) = (self.layout.dim, self.layout.action_dim);
        if obs.len() != d || action.len() != a {
            return Err(format!(
                "row {row}: {} observation and {} action entries, the layout has {d} and {a}",
                obs.len(),
                action.len()
            ));
        }
        if let Some(j) = obs.iter().position(|x| !x.is_finite()) {
            return Err(format!("row {row}: observation entry {j} is not finite"));
        }
        if let Some(j) = action
            .iter()
            .position(|x| !(x.is_finite() && (-1.0..=1.0).contains(x)))
        {
            return Err(format!(
                "row {row}: action entry {j} = {} is outside [-1, 1]",
                action[j]
            ));
        }
        Ok(())
    }

    /// The safetensors document.
    pub fn to_bytes(&self) -> Result<Vec<u8>, DemonstrationError> {
        let n = self.rows();
        let mut m = HashMap::new();
        m.insert("format".to_owned(), DEMONSTRATIONS_FORMAT.to_owned());
        m.insert(
            "format_version".to_owned(),
            DEMONSTRATIONS_FORMAT_VERSION.to_string(),
        );
        m.insert(
            "obs_layout".to_owned(),
            serde_json::to_string(&self.layout).map_err(|e| format_err(e.to_string()))?,
        );
        m.insert("env_contract".to_owned(), self.contract.clone());
        m.insert("rows".to_owned(), n.to_string());
        m.insert("source".to_owned(), self.source.clone());
        let views = vec![
            (
                "observations".to_owned(),
                Raw {
                    dtype: Dtype::F32,
                    shape: vec![n, self.layout.dim],
                    bytes: Cow::Owned(f32_bytes(&self.observations)),
                },
            ),
            (
                "actions".to_owned(),
                Raw {
                    dtype: Dtype::F32,
                    shape: vec![n, self.layout.action_dim],
                    bytes: Cow::Owned(f32_bytes(&self.actions)),
                },
            ),
        ];
        let bytes =
            safetensors::serialize(views, Some(m)).map_err(|e| format_err(e.to_string()))?;
        canonical_safetensors(&bytes).map_err(format_err)
    }

    /// Parses and checks a document: format and version, the layout (a consistent one), both
    /// tensors' dtype and shape against it and the declared row count, and every row (finite,
    /// actions in [−1, 1]). Never panics on garbage.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, DemonstrationError> {
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| format_err(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| format_err(e.to_string()))?;
        let m = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            m.get(k)
                .map(String::as_str)
                .ok_or_else(|| format_err(format!("metadata `{k}` is missing")))
        };
        let format = get("format")?;
        if format != DEMONSTRATIONS_FORMAT {
            return Err(format_err(format!(
                "metadata `format` is `{format}`, expected `{DEMONSTRATIONS_FORMAT}`"
            )));
        }
        let fv = get("format_version")?;
        if fv != DEMONSTRATIONS_FORMAT_VERSION.to_string() {
            return Err(format_err(format!(
                "metadata `format_version` is {fv}; this build reads \
                 {DEMONSTRATIONS_FORMAT_VERSION}"
            )));
        }
        let layout: ObsLayout = serde_json::from_str(get("obs_layout")?)
            .map_err(|e| format_err(format!("metadata `obs_layout`: {e}")))?;
        if ObsLayout::checked(layout.history, layout.preview, layout.action_dim).as_ref()
            != Some(&layout)
        {
            return Err(format_err(
                "metadata `obs_layout`: sizes out of bounds, or blocks that do not match the \
                 layout of its (history, preview, action_dim)",
            ));
        }
        let contract = get("env_contract")?.to_owned();
        if !contract.is_empty() {
            serde_json::from_str::<serde_json::Value>(&contract)
                .map_err(|e| format_err(format!("metadata `env_contract`: {e}")))?;
        }
        let rows_text = get("rows")?;
        let rows: usize = rows_text
            .parse()
            .ok()
            .filter(|n: &usize| n.to_string() == rows_text)
            .ok_or_else(|| format_err(format!("metadata `rows` is `{rows_text}`, not a count")))?;
        let source = get("source")?.to_owned();
        let mut names: Vec<String> = st.names().into_iter().map(str::to_owned).collect();
        names.sort();
        if names != ["actions", "observations"] {
            return Err(format_err(format!(
                "tensors {names:?}, expected exactly `actions` and `observations`"
            )));
        }
        let read = |name: &str, width: usize| -> Result<Vec<f32>, DemonstrationError> {
            let t = st
                .tensor(name)
                .map_err(|_| format_err(format!("tensor `{name}` is missing")))?;
            if t.dtype() != Dtype::F32 || t.shape() != [rows, width] {
                return Err(format_err(format!(
                    "tensor `{name}` is {:?} {:?}, expected F32 [{rows}, {width}]",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let d = Self {
            observations: read("observations", layout.dim)?,
            actions: read("actions", layout.action_dim)?,
            layout,
            contract,
            source,
        };
        let (od, ad) = (d.layout.dim, d.layout.action_dim);
        for r in 0..rows {
            d.check_row(
                &d.observations[r * od..(r + 1) * od],
                &d.actions[r * ad..(r + 1) * ad],
                r,
            )
            .map_err(DemonstrationError::Format)?;
        }
        Ok(d)
    }

    /// Whether `path` names a gzip-compressed file (`.gz`).
    fn gzipped(path: &Path) -> bool {
        path.extension().is_some_and(|e| e == "gz")
    }

    /// Writes the document to `path`, gzip-compressed if it ends in `.gz` (the observations
    /// compress about 8:1), through a temporary file renamed into place.
    pub fn write(&self, path: &Path) -> Result<(), DemonstrationError> {
        let io = |source| DemonstrationError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut bytes = self.to_bytes()?;
        if Self::gzipped(path) {
            use std::io::Write as _;
            let mut z = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
            z.write_all(&bytes).map_err(io)?;
            bytes = z.finish().map_err(io)?;
        }
        // Nothing half-written is left under either name.
        roverfly_env::write_replacing(path, &bytes).map_err(io)
    }

    /// Reads and checks the file at `path` (gzip-compressed if it ends in `.gz`), refusing one
    /// larger than [`MAX_DEMONSTRATION_BYTES`], on disk or decompressed, before reading past
    /// the bound.
    pub fn read(path: &Path) -> Result<Self, DemonstrationError> {
        let io = |source| DemonstrationError::Io {
            path: path.display().to_string(),
            source,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        let bytes = f.metadata().map_err(io)?.len();
        if bytes > MAX_DEMONSTRATION_BYTES {
            return Err(DemonstrationError::TooLarge {
                path: path.display().to_string(),
                bytes: Some(bytes),
                what: format!("{bytes} bytes on disk,"),
            });
        }
        let mut buf = Vec::with_capacity(usize::try_from(bytes).unwrap_or(0));
        // The bound holds even if the file grows while it is read, or inflates.
        let reader: Box<dyn Read> = if Self::gzipped(path) {
            Box::new(flate2::read::GzDecoder::new(f))
        } else {
            Box::new(f)
        };
        reader
            .take(MAX_DEMONSTRATION_BYTES + 1)
            .read_to_end(&mut buf)
            .map_err(io)?;
        if buf.len() as u64 > MAX_DEMONSTRATION_BYTES {
            return Err(DemonstrationError::TooLarge {
                path: path.display().to_string(),
                bytes: None,
                what: if Self::gzipped(path) {
                    "it decompresses to".to_owned()
                } else {
                    "it grew while read to".to_owned()
                },
            });
        }
        Self::from_bytes(&buf).map_err(|e| match e {
            DemonstrationError::Format(m) => {
                DemonstrationError::Format(format!("{}: {m}", path.display()))
            }
            other => other,
        })
    }

    /// Reads `files` in order and writes their rows, concatenated, to `out` (gzip-compressed
    /// if it ends in `.gz`). Refused, with nothing written: fewer than two files, a file that
    /// does not read, one recorded under another layout or contract than the first (by
    /// name), an `out` that is one of the inputs, or a merge larger than
    /// [`MAX_DEMONSTRATION_BYTES`] (it could not be read back). The inputs are never touched.
    pub fn merge_files(
        files: &[std::path::PathBuf],
        out: &Path,
    ) -> Result<Self, DemonstrationError> {
        Self::merge_files_within(files, out, MAX_DEMONSTRATION_BYTES)
    }

    /// [`Self::merge_files`] under a tighter bound: refused once the merged tensors pass
    /// `max_bytes` (at most [`MAX_DEMONSTRATION_BYTES`]), before the next input is read, or
    /// when the whole document would.
    pub fn merge_files_within(
        files: &[std::path::PathBuf],
        out: &Path,
        max_bytes: u64,
    ) -> Result<Self, DemonstrationError> {
        let max_bytes = max_bytes.min(MAX_DEMONSTRATION_BYTES);
        if files.len() < 2 {
            return Err(DemonstrationError::Mismatch(format!(
                "a merge takes two files or more, not {}",
                files.len()
            )));
        }
        let same = |a: &Path| match (std::fs::canonicalize(a), std::fs::canonicalize(out)) {
            (Ok(x), Ok(y)) => x == y,
            _ => a == out,
        };
        if let Some(f) = files.iter().find(|f| same(f)) {
            return Err(DemonstrationError::Mismatch(format!(
                "the merge's output {} is also an input ({}): write it to a new file",
                out.display(),
                f.display()
            )));
        }
        let mut merged = Self::read_joined(files, max_bytes)?;
        let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
        merged.source = format!("merge of {}", names.join(", "));
        let bytes = merged.to_bytes()?.len() as u64;
        if bytes > max_bytes {
            return Err(DemonstrationError::TooLarge {
                path: out.display().to_string(),
                bytes: Some(bytes),
                what: format!("the merge would be {bytes} bytes,"),
            });
        }
        merged.write(out)?;
        Ok(merged)
    }

    /// Reads `files` in order and joins their rows; the first file's source names the result,
    /// so one file reads as [`Self::read`] reads it (the same [`Self::digest`]). A file may
    /// repeat, which gives its rows more weight. Refused: no files, a file that does not read,
    /// one recorded under another layout or contract than the first (both named), or rows
    /// whose tensors pass `max_bytes` (at most [`MAX_DEMONSTRATION_BYTES`]), as soon as they
    /// do and before the next file is read.
    pub fn read_joined(
        files: &[std::path::PathBuf],
        max_bytes: u64,
    ) -> Result<Self, DemonstrationError> {
        Self::join_read(files, max_bytes, Self::read)
    }

    /// [`Self::read_joined`] for `env`: each file is made fit for `env` by [`Self::for_env`]
    /// as it is read, before it is joined, so files recorded with different histories (each
    /// at least `env`'s) serve one policy together, e.g. an H = 1 policy's own DAgger round
    /// beside rows recorded at H = 5. Where every file has the same layout, the rows (and
    /// their [`Self::digest`]) are `read_joined(files)?.for_env(env)`'s. Also returns the
    /// history each file was recorded with, in order. Refused as `read_joined` is, and a file
    /// `for_env` refuses, by name.
    pub fn read_joined_for_env(
        files: &[std::path::PathBuf],
        max_bytes: u64,
        env: &EnvConfig,
    ) -> Result<(Self, Vec<usize>), DemonstrationError> {
        let mut recorded = Vec::with_capacity(files.len());
        let joined = Self::join_read(files, max_bytes, |f| {
            let d = Self::read(f)?;
            recorded.push(d.layout.history);
            d.for_env(env).map_err(|e| match e {
                DemonstrationError::Mismatch(why) => {
                    DemonstrationError::Mismatch(format!("{}: {why}", f.display()))
                }
                other => other,
            })
        })?;
        Ok((joined, recorded))
    }

    /// Reads each of `files` with `read` and joins the rows in order, bounding them by
    /// `max_bytes` (at most [`MAX_DEMONSTRATION_BYTES`]) as soon as they pass it, before the
    /// next file is read.
    fn join_read(
        files: &[std::path::PathBuf],
        max_bytes: u64,
        mut read: impl FnMut(&Path) -> Result<Self, DemonstrationError>,
    ) -> Result<Self, DemonstrationError> {
        let max_bytes = max_bytes.min(MAX_DEMONSTRATION_BYTES);
        let Some((first, rest)) = files.split_first() else {
            return Err(DemonstrationError::Mismatch(
                "no demonstration files to read".to_owned(),
            ));
        };
        let bounded = |joined: &Self, f: &Path| {
            let tensors = 4 * (joined.observations.len() + joined.actions.len()) as u64;
            if tensors > max_bytes {
                return Err(DemonstrationError::TooLarge {
                    path: f.display().to_string(),
                    bytes: Some(tensors),
                    what: format!("with this file the rows read hold {tensors} bytes,"),
                });
            }
            Ok(())
        };
        let mut joined = read(first)?;
        bounded(&joined, first)?;
        for f in rest {
            joined.extend(&read(f)?).map_err(|_| {
                DemonstrationError::Mismatch(format!(
                    "{} was recorded under another observation layout or environment contract \
                     than {}",
                    f.display(),
                    first.display()
                ))
            })?;
            bounded(&joined, f)?;
        }
        Ok(joined)
    }

    /// Refuses demonstrations recorded under another observation layout than `layout`.
    pub fn check_layout(&self, layout: &ObsLayout) -> Result<(), DemonstrationError> {
        if self.layout != *layout {
            return Err(DemonstrationError::Mismatch(format!(
                "recorded under the observation layout {}, the policy reads {}",
                self.layout, layout
            )));
        }
        Ok(())
    }

    /// These rows as an environment with history `h` ≤ the recorded one would have observed
    /// them: each observation cut by [`ObsLayout::project_history`] (the `h` newest rows of
    /// every history block), the actions as they are, and the contract's
    /// `observation.history` set to `h`. Rows recorded at H = 5 thereby serve a policy that
    /// reads H = 0, 1 or 5 (for H ≥ 1 exactly what its own environment observes on the same
    /// flight; at H = 0 the recorded flight's observations without history, a flight an
    /// environment without history would draw differently). Refused for an `h` past the
    /// recorded history.
    pub fn with_history(&self, h: usize) -> Result<Self, DemonstrationError> {
        let from = self.layout.history;
        if h > from {
            return Err(DemonstrationError::Mismatch(format!(
                "rows recorded with history H {from} cannot give observations with H {h}: \
                 the older rows were never observed (record them again with `roverfly-eval \
                 recover --demonstrations FILE --record-history {h}`, after `--replay` of the \
                 search that found them to skip the search)"
            )));
        }
        let layout = ObsLayout::new(h, self.layout.preview, self.layout.action_dim);
        let contract = if self.contract.is_empty() {
            String::new()
        } else {
            let mut v: serde_json::Value = serde_json::from_str(&self.contract)
                .map_err(|e| format_err(format!("metadata `env_contract`: {e}")))?;
            let slot = v
                .get_mut("observation")
                .and_then(|o| o.get_mut("history"))
                .ok_or_else(|| format_err("metadata `env_contract` has no observation.history"))?;
            *slot = serde_json::Value::from(h);
            v.to_string()
        };
        let mut observations = Vec::with_capacity(self.rows() * layout.dim);
        let mut cut = Vec::with_capacity(layout.dim);
        for obs in self.observations.chunks_exact(self.layout.dim.max(1)) {
            self.layout
                .project_history(obs, h, &mut cut)
                .ok_or_else(|| {
                    format_err("an observation row that does not fit the recorded layout")
                })?;
            observations.extend_from_slice(&cut);
        }
        Ok(Self {
            layout,
            contract,
            observations,
            actions: self.actions.clone(),
            source: self.source.clone(),
        })
    }

    /// These rows for `env`: as they are if they were recorded under its layout, cut to its
    /// history ([`Self::with_history`]) if they were recorded with a longer one and are
    /// otherwise its layout (a shorter one is refused with the way to record them); then
    /// [`Self::check_env`].
    pub fn for_env(self, env: &EnvConfig) -> Result<Self, DemonstrationError> {
        let want = env.layout();
        let d = if self.layout.history != want.history
            && self.layout.preview == want.preview
            && self.layout.action_dim == want.action_dim
        {
            self.with_history(want.history)?
        } else {
            self
        };
        d.check_env(env)?;
        Ok(d)
    }

    /// Refuses demonstrations recorded in an environment whose observation layout, action
    /// table or observation table differs from `env`'s: their actions would do something
    /// else there, or their observations mean something else.
    pub fn check_env(&self, env: &EnvConfig) -> Result<(), DemonstrationError> {
        self.check_layout(&env.layout())?;
        let here = contract_of(env);
        if self.contract != here {
            return Err(DemonstrationError::Mismatch(format!(
                "recorded under [env.action] and [env.observation] {}, the configuration has {here}",
                self.contract
            )));
        }
        Ok(())
    }
}
