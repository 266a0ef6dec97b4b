//! Weight snapshots: the safetensors document that carries a policy between processes, to
//! disk, and to other languages.
//!
//! Tensors (all little-endian; shapes as in [`ActorCritic::parameter_shapes`]):
//! * `actor.<part>.<k>.weight` f32 `[out, in]`, `actor.<part>.<k>.bias` f32 `[out]`, and the
//!   same under `critic.`; `<part>` ∈ {`history_encoder`, `preview_encoder`, `trunk`, `out`}.
//!   A layer computes `y = x Wᵀ + b`; every layer but `out` is followed by SiLU.
//! * `actor.log_std` f32 `[A]`.
//! * `normalizer.mean`, `normalizer.var` f64 `[obs_dim]`; `normalizer.count` f64 `[1]`.
//!   The network's input is `clip((obs − mean)/sqrt(var + 1e-8), ±clip)`.
//!
//! Metadata (strings): `format` = `roverfly-policy`, `format_version` = `1`, `policy_version`,
//! `obs_dim`, `action_dim`, `obs_layout` (JSON of [`ObsLayout`]: how the input splits into the
//! present, history and preview blocks), `policy_config` (JSON of [`PolicyConfig`]),
//! `normalizer_clip`, `config_hash` (of the training configuration).

use std::borrow::Cow;
use std::collections::HashMap;

use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, View};
use safetensors::SafeTensors;

use super::{ActorCritic, Normalizer, PolicyConfig, Precision};
use roverfly_env::ObsLayout;

/// The `format` metadata value.
pub const SNAPSHOT_FORMAT: &str = "roverfly-policy";
/// The `format_version` this code writes and reads.
pub const SNAPSHOT_FORMAT_VERSION: u32 = 1;

/// A snapshot that cannot be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SnapshotError {
    /// Not a safetensors document.
    #[error("not a safetensors document: {0}")]
    Format(String),
    /// A metadata field is missing or malformed.
    #[error("snapshot metadata `{field}`: {message}")]
    Metadata {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// Tensors that do not fit the declared configuration, or non-finite values.
    #[error("invalid snapshot: {0}")]
    Invalid(String),
}

/// A policy at one version: weights, normaliser and the contract they were trained under.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySnapshot {
    /// Monotone policy version (the learner's update count).
    pub version: u64,
    /// Network configuration.
    pub policy: PolicyConfig,
    /// Observation layout the network reads.
    pub layout: ObsLayout,
    /// Hash of the training configuration.
    pub config_hash: String,
    /// Named parameters with their shapes, in [`ActorCritic::parameter_shapes`] order.
    pub params: Vec<(String, Vec<usize>, Vec<f32>)>,
    /// The observation normaliser.
    pub normalizer: Normalizer,
    /// The arithmetic the policy was trained with, which actors use to act (metadata key
    /// `precision`; absent means f32).
    pub precision: Precision,
}

pub(crate) struct Raw<'a> {
    pub(crate) dtype: Dtype,
    pub(crate) shape: Vec<usize>,
    pub(crate) bytes: Cow<'a, [u8]>,
}

impl View for Raw<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn json<T: serde::Serialize>(v: &T) -> Result<String, SnapshotError> {
    serde_json::to_string(v).map_err(|e| SnapshotError::Format(e.to_string()))
}

pub(crate) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn meta<'a>(m: &'a HashMap<String, String>, field: &'static str) -> Result<&'a str, SnapshotError> {
    m.get(field)
        .map(String::as_str)
        .ok_or(SnapshotError::Metadata {
            field,
            message: "missing".to_owned(),
        })
}

fn parse<T: std::str::FromStr>(
    m: &HashMap<String, String>,
    field: &'static str,
) -> Result<T, SnapshotError> {
    meta(m, field)?
        .parse()
        .map_err(|_| SnapshotError::Metadata {
            field,
            message: "not a number".to_owned(),
        })
}

/// The same safetensors document with its JSON header in a fixed order: top-level keys and
/// the `__metadata__` entries sorted by name (the `safetensors` crate writes metadata in a hash
/// map's order, so two equal snapshots made different files). The header is padded with
/// spaces to a multiple of 8 bytes, as the format asks; tensor data is untouched (its offsets
/// are relative to the data, which does not move relative to itself).
pub fn canonical_safetensors(bytes: &[u8]) -> Result<Vec<u8>, String> {
    use std::collections::BTreeMap;
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or("safetensors document shorter than its 8-byte header length")?;
    let n = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|e| e.to_string())?;
    let header = bytes
        .get(8..8usize.saturating_add(n))
        .ok_or("safetensors header runs past the document")?;
    let mut top: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| format!("safetensors header: {e}"))?;
    if let Some(meta) = top.remove("__metadata__") {
        let sorted: BTreeMap<String, String> =
            serde_json::from_value(meta).map_err(|e| format!("safetensors metadata: {e}"))?;
        top.insert(
            "__metadata__".to_owned(),
            serde_json::to_value(sorted).map_err(|e| e.to_string())?,
        );
    }
    let mut h = serde_json::to_vec(&top).map_err(|e| e.to_string())?;
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

impl PolicySnapshot {
    /// A snapshot of `net`'s current parameters.
    pub fn capture(
        net: &ActorCritic,
        layout: &ObsLayout,
        normalizer: &Normalizer,
        version: u64,
        config_hash: &str,
    ) -> Result<Self, candle_core::Error> {
        let mut params = Vec::new();
        for (name, t) in net.named_parameters() {
            params.push((name, t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?));
        }
        Ok(Self {
            version,
            policy: net.config().clone(),
            layout: layout.clone(),
            config_hash: config_hash.to_owned(),
            params,
            normalizer: normalizer.clone(),
            precision: Precision::F32,
        })
    }

    /// The network (plain tensors) of this snapshot.
    pub fn network(&self) -> Result<ActorCritic, SnapshotError> {
        let tensors = self
            .params
            .iter()
            .map(|(n, shape, data)| {
                Tensor::from_slice(data, shape.as_slice(), &Device::Cpu).map(|t| (n.clone(), t))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| SnapshotError::Invalid(e.to_string()))?;
        ActorCritic::from_tensors(&self.policy, &self.layout, tensors)
            .map_err(|e| SnapshotError::Invalid(e.to_string()))
    }

    /// The safetensors document.
    pub fn to_bytes(&self) -> Result<Vec<u8>, SnapshotError> {
        let mut m = HashMap::new();
        m.insert("format".to_owned(), SNAPSHOT_FORMAT.to_owned());
        m.insert(
            "format_version".to_owned(),
            SNAPSHOT_FORMAT_VERSION.to_string(),
        );
        m.insert("policy_version".to_owned(), self.version.to_string());
        m.insert("obs_dim".to_owned(), self.layout.dim.to_string());
        m.insert("action_dim".to_owned(), self.layout.action_dim.to_string());
        m.insert("obs_layout".to_owned(), json(&self.layout)?);
        m.insert("policy_config".to_owned(), json(&self.policy)?);
        m.insert(
            "normalizer_clip".to_owned(),
            self.normalizer.clip.to_string(),
        );
        m.insert("config_hash".to_owned(), self.config_hash.clone());
        if self.precision != Precision::F32 {
            m.insert("precision".to_owned(), self.precision.name().to_owned());
        }
        let mut views: Vec<(String, Raw<'_>)> = self
            .params
            .iter()
            .map(|(n, shape, data)| {
                (
                    n.clone(),
                    Raw {
                        dtype: Dtype::F32,
                        shape: shape.clone(),
                        bytes: Cow::Owned(f32_bytes(data)),
                    },
                )
            })
            .collect();
        let d = self.normalizer.dim();
        views.push((
            "normalizer.mean".to_owned(),
            Raw {
                dtype: Dtype::F64,
                shape: vec![d],
                bytes: Cow::Owned(f64_bytes(&self.normalizer.mean)),
            },
        ));
        views.push((
            "normalizer.var".to_owned(),
            Raw {
                dtype: Dtype::F64,
                shape: vec![d],
                bytes: Cow::Owned(f64_bytes(&self.normalizer.var)),
            },
        ));
        views.push((
            "normalizer.count".to_owned(),
            Raw {
                dtype: Dtype::F64,
                shape: vec![1],
                bytes: Cow::Owned(f64_bytes(&[self.normalizer.count])),
            },
        ));
        let bytes = safetensors::serialize(views, Some(m))
            .map_err(|e| SnapshotError::Format(e.to_string()))?;
        canonical_safetensors(&bytes).map_err(SnapshotError::Format)
    }

    /// Parses and checks a safetensors document: format and version, metadata, every
    /// parameter's presence, dtype and shape against the declared configuration and layout,
    /// and finiteness. Never panics on garbage.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, SnapshotError> {
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| SnapshotError::Format(e.to_string()))?;
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| SnapshotError::Format(e.to_string()))?;
        let m = header.metadata().clone().unwrap_or_default();
        let format = meta(&m, "format")?;
        if format != SNAPSHOT_FORMAT {
            return Err(SnapshotError::Metadata {
                field: "format",
                message: format!("`{format}`, expected `{SNAPSHOT_FORMAT}`"),
            });
        }
        let fv: u32 = parse(&m, "format_version")?;
        if fv != SNAPSHOT_FORMAT_VERSION {
            return Err(SnapshotError::Metadata {
                field: "format_version",
                message: format!("{fv}; this build reads {SNAPSHOT_FORMAT_VERSION}"),
            });
        }
        let version: u64 = parse(&m, "policy_version")?;
        let layout: ObsLayout =
            serde_json::from_str(meta(&m, "obs_layout")?).map_err(|e| SnapshotError::Metadata {
                field: "obs_layout",
                message: e.to_string(),
            })?;
        if ObsLayout::checked(layout.history, layout.preview, layout.action_dim).as_ref()
            != Some(&layout)
        {
            return Err(SnapshotError::Metadata {
                field: "obs_layout",
                message: "sizes out of bounds, or blocks that do not match the layout of its \
                          (history, preview, action_dim)"
                    .to_owned(),
            });
        }
        let policy: PolicyConfig =
            serde_json::from_str(meta(&m, "policy_config")?).map_err(|e| {
                SnapshotError::Metadata {
                    field: "policy_config",
                    message: e.to_string(),
                }
            })?;
        policy
            .validate()
            .map_err(|e| SnapshotError::Invalid(e.to_string()))?;
        let clip: f64 = parse(&m, "normalizer_clip")?;
        let config_hash = meta(&m, "config_hash")?.to_owned();
        let precision = match m.get("precision").map(String::as_str) {
            None | Some("f32") => Precision::F32,
            Some("bf16") => Precision::Bf16,
            Some(other) => {
                return Err(SnapshotError::Metadata {
                    field: "precision",
                    message: format!("`{other}`, expected `f32` or `bf16`"),
                })
            }
        };

        let read = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Vec<u8>, SnapshotError> {
            let t = st
                .tensor(name)
                .map_err(|_| SnapshotError::Invalid(format!("missing tensor `{name}`")))?;
            if t.dtype() != dtype || t.shape() != shape {
                return Err(SnapshotError::Invalid(format!(
                    "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data().to_vec())
        };
        let mut params = Vec::new();
        let shapes = ActorCritic::parameter_shapes(&policy, &layout);
        for (name, shape) in &shapes {
            let bytes = read(name, Dtype::F32, shape)?;
            let data: Vec<f32> = bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                return Err(SnapshotError::Invalid(format!(
                    "tensor `{name}` entry {i} is not finite"
                )));
            }
            params.push((name.clone(), shape.clone(), data));
        }
        let expected = shapes.len() + 3;
        if st.len() != expected {
            return Err(SnapshotError::Invalid(format!(
                "{} tensors, expected {expected} for this configuration",
                st.len()
            )));
        }
        let f64s = |b: Vec<u8>| -> Vec<f64> {
            b.chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()
        };
        let d = layout.dim;
        let normalizer = Normalizer {
            mean: f64s(read("normalizer.mean", Dtype::F64, &[d])?),
            var: f64s(read("normalizer.var", Dtype::F64, &[d])?),
            count: f64s(read("normalizer.count", Dtype::F64, &[1])?)[0],
            clip,
        };
        if !normalizer.is_valid() {
            return Err(SnapshotError::Invalid(
                "normaliser statistics are not finite or negative".to_owned(),
            ));
        }
        Ok(Self {
            version,
            policy,
            layout,
            config_hash,
            params,
            normalizer,
            precision,
        })
    }
}
