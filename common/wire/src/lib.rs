//! Messages between actors and the learner, their byte encoding, and the Zenoh key
//! expressions they travel on.
//!
//! The in-process transport moves [`TrajectoryChunk`]s as values; the Zenoh transport encodes
//! them with [`encode_chunk`] / [`decode_chunk`]: a 4-byte magic, a little-endian `u16` format
//! version, for chunks the episode statistics' schema ([`EPISODE_STATS_SCHEMA`], a little-endian
//! `u32`), then the bincode body (fixed-width integers, little-endian). Weights travel as the
//! snapshot's safetensors bytes (readable by Python's `safetensors` as they are), with a small
//! [`WeightsHeader`] as the Zenoh attachment. Decoding untrusted bytes never panics, bounds
//! every length by the message size before allocating, and names what is wrong.

pub mod auth;
pub mod transport;

use bincode::Options as _;
use serde::{Deserialize, Serialize};

use roverfly_env::{EpisodeStats, RewardTerm, TerminationCause};
use roverfly_policy::PolicyConfig;

/// Magic of a trajectory message.
pub const CHUNK_MAGIC: [u8; 4] = *b"RVFT";
/// Magic of a weights attachment.
pub const WEIGHTS_MAGIC: [u8; 4] = *b"RVFW";
/// Format version of trajectory messages and weight attachments (2: weights headers carry the
/// snapshot's SHA-256 and the learner's signature; run info names the learner incarnation and
/// the network; 3: chunks carry the episode statistics' schema).
pub const WIRE_FORMAT_VERSION: u16 = 3;

/// Layout version of [`EpisodeStats`]' own fields. Bump it when a field is added, removed or
/// changes type (`tests/wire.rs` pins the encoded size to catch a forgotten bump); the reward
/// terms and termination causes are hashed into [`EPISODE_STATS_SCHEMA`] by themselves.
pub const EPISODE_STATS_LAYOUT: u32 = 1;

/// Fingerprint of the episode statistics every chunk carries: FNV-1a over
/// [`EPISODE_STATS_LAYOUT`], the names of [`RewardTerm::ALL`] and of [`TerminationCause::ALL`]
/// in order. A learner refuses chunks from an actor whose environment has other reward terms or
/// termination causes by name, instead of misreading their statistics.
pub const EPISODE_STATS_SCHEMA: u32 = episode_stats_schema();

const fn fnv1a(mut h: u32, bytes: &[u8]) -> u32 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u32;
        h = h.wrapping_mul(0x0100_0193);
        i += 1;
    }
    h
}

const fn episode_stats_schema() -> u32 {
    let mut h = fnv1a(0x811c_9dc5, &EPISODE_STATS_LAYOUT.to_le_bytes());
    let mut i = 0;
    while i < RewardTerm::COUNT {
        h = fnv1a(h, RewardTerm::ALL[i].name().as_bytes());
        h = fnv1a(h, b",");
        i += 1;
    }
    h = fnv1a(h, b";");
    let mut i = 0;
    while i < TerminationCause::ALL.len() {
        h = fnv1a(h, TerminationCause::ALL[i].name().as_bytes());
        h = fnv1a(h, b",");
        i += 1;
    }
    h
}

/// The reward terms and termination causes [`EPISODE_STATS_SCHEMA`] stands for, for messages.
pub fn episode_stats_schema_names() -> String {
    let terms: Vec<_> = RewardTerm::ALL.iter().map(|k| k.name()).collect();
    let causes: Vec<_> = TerminationCause::ALL.iter().map(|c| c.name()).collect();
    format!(
        "reward terms {}; termination causes {}",
        terms.join(", "),
        causes.join(", ")
    )
}
/// Largest message decoded by default, bytes: a few of the default recipe's chunks (64 envs ×
/// 64 steps of a 5-step-history observation are about 4 MB) or snapshots (about 1 MB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;
/// Largest run-info message decoded, bytes.
pub const MAX_RUN_INFO_BYTES: usize = 1 << 20;

/// `steps` consecutive policy steps of `num_envs` environments, collected by one actor with
/// one policy version. Arrays are time-major: entry `[t, e]` of a per-step array is at
/// `t * num_envs + e`; observations and actions carry a trailing feature axis.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TrajectoryChunk {
    /// Actor id.
    pub actor: u32,
    /// Actor incarnation (changes when an actor restarts).
    pub incarnation: u64,
    /// Policy version the actions were drawn from.
    pub policy_version: u64,
    /// Environments.
    pub num_envs: usize,
    /// Steps.
    pub steps: usize,
    /// Observation entries.
    pub obs_dim: usize,
    /// Action entries.
    pub action_dim: usize,
    /// Raw observations the actions were chosen on, `[steps, num_envs, obs_dim]`.
    pub obs: Vec<f32>,
    /// Actions as sampled (before the env's clip), `[steps, num_envs, action_dim]`.
    pub actions: Vec<f32>,
    /// Behaviour log-probabilities of those actions, `[steps, num_envs]`.
    pub log_probs: Vec<f32>,
    /// Behaviour value estimates, `[steps, num_envs]`.
    pub values: Vec<f32>,
    /// Rewards, `[steps, num_envs]`.
    pub rewards: Vec<f32>,
    /// The step ended the episode in failure (no bootstrap), `[steps, num_envs]`.
    pub terminated: Vec<bool>,
    /// The step hit the time limit, `[steps, num_envs]`.
    pub truncated: Vec<bool>,
    /// For truncated steps, the behaviour value of the final observation (else 0),
    /// `[steps, num_envs]`.
    pub truncation_values: Vec<f32>,
    /// The behaviour value of the observation after the last step, `[num_envs]`.
    pub last_values: Vec<f32>,
    /// Episodes that ended inside the chunk.
    pub episodes: Vec<EpisodeStats>,
}

impl TrajectoryChunk {
    /// Bytes a chunk holds per env step, about (observation, action, and six per-step
    /// scalars and flags, as f32).
    pub fn bytes_per_env_step(obs_dim: usize, action_dim: usize) -> u64 {
        (obs_dim as u64 + action_dim as u64 + 8) * 4
    }

    /// Env steps in the chunk.
    pub fn len(&self) -> usize {
        self.steps.saturating_mul(self.num_envs)
    }

    /// Whether the chunk holds no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks that every array has the length its sizes promise and every float is finite.
    pub fn validate(&self) -> Result<(), String> {
        let sizes = || {
            let n = self.steps.checked_mul(self.num_envs)?;
            Some((
                n,
                n.checked_mul(self.obs_dim)?,
                n.checked_mul(self.action_dim)?,
            ))
        };
        let (n, n_obs, n_act) = sizes().ok_or_else(|| {
            format!(
                "sizes overflow: {} steps × {} envs × ({} obs, {} action) entries",
                self.steps, self.num_envs, self.obs_dim, self.action_dim
            )
        })?;
        let checks = [
            ("obs", self.obs.len(), n_obs),
            ("actions", self.actions.len(), n_act),
            ("log_probs", self.log_probs.len(), n),
            ("values", self.values.len(), n),
            ("rewards", self.rewards.len(), n),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("truncation_values", self.truncation_values.len(), n),
            ("last_values", self.last_values.len(), self.num_envs),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(format!("`{name}` has {got} entries, expected {want}"));
            }
        }
        for (name, v) in [
            ("obs", &self.obs),
            ("actions", &self.actions),
            ("log_probs", &self.log_probs),
            ("values", &self.values),
            ("rewards", &self.rewards),
            ("truncation_values", &self.truncation_values),
            ("last_values", &self.last_values),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("`{name}` entry {i} is not finite"));
            }
        }
        Ok(())
    }
}

/// Why bytes from the wire were refused. [`WireError::reason`] is a short stable name, used
/// as the counter's name in the metrics.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Fewer bytes than a header.
    #[error("message of {0} bytes is shorter than its 6-byte header")]
    Truncated(usize),
    /// Not one of ours.
    #[error("bad magic {got:02x?}, expected {want:02x?}")]
    Magic {
        /// The first four bytes.
        got: [u8; 4],
        /// What was expected.
        want: [u8; 4],
    },
    /// Another format version.
    #[error("format version {got}, this build reads {want}")]
    Version {
        /// The message's version.
        got: u16,
        /// This build's.
        want: u16,
    },
    /// A chunk whose episode statistics have another schema: its sender was built with other
    /// reward terms or termination causes.
    #[error(
        "episode statistics schema {got:#010x}, this build's is {want:#010x} ({}): actor and \
         learner were built from different environments",
        episode_stats_schema_names()
    )]
    Schema {
        /// The message's schema.
        got: u32,
        /// This build's.
        want: u32,
    },
    /// Larger than the configured bound.
    #[error("message of {len} bytes exceeds the {max}-byte limit")]
    Oversized {
        /// Its size.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The body does not decode.
    #[error("undecodable body: {0}")]
    Body(String),
    /// Another run's message.
    #[error("message of run `{got}`, this is run `{want}`")]
    UnknownRun {
        /// The message's run.
        got: String,
        /// Ours.
        want: String,
    },
    /// Decodes, but its contents are inconsistent or not finite.
    #[error("invalid contents: {0}")]
    Invalid(String),
}

impl WireError {
    /// A short stable name for counting.
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::Truncated(_) => "truncated",
            WireError::Magic { .. } => "bad_magic",
            WireError::Version { .. } => "bad_version",
            WireError::Schema { .. } => "bad_schema",
            WireError::Oversized { .. } => "oversized",
            WireError::Body(_) => "undecodable",
            WireError::UnknownRun { .. } => "unknown_run",
            WireError::Invalid(_) => "invalid",
        }
    }
}

fn codec(limit: usize) -> impl bincode::Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
        .with_limit(limit as u64)
        .reject_trailing_bytes()
}

fn check_header(bytes: &[u8], magic: [u8; 4], max: usize) -> Result<&[u8], WireError> {
    if bytes.len() > max {
        return Err(WireError::Oversized {
            len: bytes.len(),
            max,
        });
    }
    if bytes.len() < 6 {
        return Err(WireError::Truncated(bytes.len()));
    }
    let got = [bytes[0], bytes[1], bytes[2], bytes[3]];
    if got != magic {
        return Err(WireError::Magic { got, want: magic });
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != WIRE_FORMAT_VERSION {
        return Err(WireError::Version {
            got: version,
            want: WIRE_FORMAT_VERSION,
        });
    }
    Ok(&bytes[6..])
}

fn header(magic: [u8; 4]) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&magic);
    out.extend_from_slice(&WIRE_FORMAT_VERSION.to_le_bytes());
    out
}

/// A trajectory chunk as sent: the run it belongs to and the actor's sequence number (one
/// counter per actor incarnation, from 0, so the learner can count what it never received).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkMessage {
    /// Run name.
    pub run: String,
    /// Sequence number within the actor incarnation.
    pub seq: u64,
    /// The chunk.
    pub chunk: TrajectoryChunk,
}

/// Encodes a chunk message.
pub fn encode_chunk(msg: &ChunkMessage) -> Result<Vec<u8>, WireError> {
    let mut out = header(CHUNK_MAGIC);
    out.extend_from_slice(&EPISODE_STATS_SCHEMA.to_le_bytes());
    codec(usize::MAX)
        .serialize_into(&mut out, msg)
        .map_err(|e| WireError::Body(e.to_string()))?;
    Ok(out)
}

/// Decodes and checks a chunk message of run `run`: header, size bound, episode statistics'
/// schema, body, run name, and [`TrajectoryChunk::validate`].
pub fn decode_chunk(bytes: &[u8], run: &str, max: usize) -> Result<ChunkMessage, WireError> {
    let rest = check_header(bytes, CHUNK_MAGIC, max)?;
    let (schema, body) = rest
        .split_first_chunk::<4>()
        .ok_or(WireError::Truncated(bytes.len()))?;
    let schema = u32::from_le_bytes(*schema);
    if schema != EPISODE_STATS_SCHEMA {
        return Err(WireError::Schema {
            got: schema,
            want: EPISODE_STATS_SCHEMA,
        });
    }
    let msg: ChunkMessage = codec(body.len())
        .deserialize(body)
        .map_err(|e| WireError::Body(e.to_string()))?;
    if msg.run != run {
        return Err(WireError::UnknownRun {
            got: msg.run,
            want: run.to_owned(),
        });
    }
    let c = &msg.chunk;
    if c.num_envs == 0 || c.steps == 0 || c.obs_dim == 0 || c.action_dim == 0 {
        return Err(WireError::Invalid(format!(
            "empty sizes: {} envs, {} steps, obs {}, action {}",
            c.num_envs, c.steps, c.obs_dim, c.action_dim
        )));
    }
    c.validate().map_err(WireError::Invalid)?;
    Ok(msg)
}

/// The attachment of a weights message: which run, which learner incarnation, which version,
/// the payload's hash and the learner's signature over all four
/// ([`crate::auth::weights_message`]). The payload is the snapshot's safetensors bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WeightsHeader {
    /// Run name.
    pub run: String,
    /// Learner incarnation: the learner's start time in Unix nanoseconds, so a restarted
    /// learner's is larger (it may publish a version lower than its predecessor's last).
    pub learner: u64,
    /// Policy version.
    pub version: u64,
    /// SHA-256 of the payload.
    pub payload_sha256: [u8; 32],
    /// Ed25519 signature of the learner's key (none when the learner has no key).
    pub signature: Option<Vec<u8>>,
}

/// Encodes a weights attachment.
pub fn encode_weights_header(h: &WeightsHeader) -> Result<Vec<u8>, WireError> {
    let mut out = header(WEIGHTS_MAGIC);
    codec(usize::MAX)
        .serialize_into(&mut out, h)
        .map_err(|e| WireError::Body(e.to_string()))?;
    Ok(out)
}

/// Decodes a weights attachment of run `run`.
pub fn decode_weights_header(bytes: &[u8], run: &str) -> Result<WeightsHeader, WireError> {
    let body = check_header(bytes, WEIGHTS_MAGIC, 4096)?;
    let h: WeightsHeader = codec(body.len())
        .deserialize(body)
        .map_err(|e| WireError::Body(e.to_string()))?;
    if h.run != run {
        return Err(WireError::UnknownRun {
            got: h.run,
            want: run.to_owned(),
        });
    }
    Ok(h)
}

/// The learner's progress after an update (JSON on the `stats/learner` key), for evaluators
/// and tests that follow a run.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LearnerProgress {
    /// The policy version after the update.
    pub version: u64,
    /// Env steps trained on in total.
    pub env_steps: u64,
    /// Env steps per second of this session.
    pub sps: f64,
    /// Episodes finished in total.
    pub episodes: u64,
    /// Chunks trained on this session, by actor id.
    pub chunks_by_actor: std::collections::BTreeMap<u32, u64>,
}

/// Largest progress message decoded, bytes (a record names at most a few thousand actors).
pub const MAX_PROGRESS_BYTES: usize = 256 << 10;

impl LearnerProgress {
    /// The JSON the learner publishes.
    pub fn to_json(&self) -> Vec<u8> {
        // A struct of numbers and a map with integer keys always serialises.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Decodes a progress message: size bound, then JSON.
    pub fn from_json(bytes: &[u8]) -> Result<Self, WireError> {
        if bytes.len() > MAX_PROGRESS_BYTES {
            return Err(WireError::Oversized {
                len: bytes.len(),
                max: MAX_PROGRESS_BYTES,
            });
        }
        serde_json::from_slice(bytes).map_err(|e| WireError::Body(e.to_string()))
    }
}

/// What an actor needs to join a run, served by the learner (JSON on the `info` key): the
/// environment, the rollout shape, and the configuration hash the snapshots carry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Run name.
    pub run: String,
    /// The `[env]` table as TOML.
    pub env_toml: String,
    /// Environments per actor (an actor may override).
    pub num_envs: usize,
    /// Steps per chunk.
    pub steps_per_env: usize,
    /// Wait for each new version before collecting the next chunk.
    pub synchronous: bool,
    /// The learner drops chunks more than this many versions old.
    pub max_policy_lag: u64,
    /// The run's seed.
    pub seed: u64,
    /// Hash of the training configuration.
    pub config_hash: String,
    /// The learner incarnation serving the run (as in [`WeightsHeader::learner`]).
    pub learner: u64,
    /// The network every snapshot of the run has.
    pub policy: PolicyConfig,
}

/// Largest `num_envs × steps_per_env` a run info may ask an actor for (what
/// `rollout.num_envs` and `rollout.steps_per_env` allow is checked against memory by the
/// learner; an actor never trusts more than this many env steps per chunk).
pub const MAX_CHUNK_ENV_STEPS: usize = 1 << 20;

/// Decodes and checks a run-info reply of run `run`: size bound, JSON, run name, and a chunk
/// shape an actor can allocate.
pub fn decode_run_info(bytes: &[u8], run: &str) -> Result<RunInfo, WireError> {
    if bytes.len() > MAX_RUN_INFO_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len(),
            max: MAX_RUN_INFO_BYTES,
        });
    }
    let info: RunInfo =
        serde_json::from_slice(bytes).map_err(|e| WireError::Body(e.to_string()))?;
    if info.run != run {
        return Err(WireError::UnknownRun {
            got: info.run,
            want: run.to_owned(),
        });
    }
    let steps = info.num_envs.checked_mul(info.steps_per_env);
    if info.num_envs == 0
        || info.steps_per_env == 0
        || steps.is_none_or(|s| s > MAX_CHUNK_ENV_STEPS)
    {
        return Err(WireError::Invalid(format!(
            "{} envs × {} steps per chunk (at most {MAX_CHUNK_ENV_STEPS} env steps)",
            info.num_envs, info.steps_per_env
        )));
    }
    info.policy
        .validate()
        .map_err(|e| WireError::Invalid(format!("network: {e}")))?;
    Ok(info)
}

/// Zenoh key expressions of one run, all under `<prefix>/<run>/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    base: String,
}

impl Keys {
    /// Keys of run `run` under `prefix`. Both must be non-empty chunks of letters, digits, `-`,
    /// `_` and `.` (`prefix` may contain `/` between such chunks), so no key-expression
    /// wildcard or reserved character can get in.
    pub fn new(prefix: &str, run: &str) -> Result<Self, String> {
        let chunk_ok = |c: &str| {
            !c.is_empty()
                && c.chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch))
        };
        if !prefix.split('/').all(chunk_ok) {
            return Err(format!(
                "key prefix `{prefix}`: use letters, digits, '-', '_', '.' and '/' between them"
            ));
        }
        if !chunk_ok(run) {
            return Err(format!(
                "run name `{run}`: use letters, digits, '-', '_' and '.'"
            ));
        }
        Ok(Self {
            base: format!("{prefix}/{run}"),
        })
    }

    /// `<prefix>/<run>`.
    pub fn base(&self) -> &str {
        &self.base
    }

    /// Weight snapshots (pub/sub).
    pub fn weights(&self) -> String {
        format!("{}/weights", self.base)
    }

    /// The latest weights (queryable).
    pub fn weights_latest(&self) -> String {
        format!("{}/weights/latest", self.base)
    }

    /// The run's [`RunInfo`] (queryable).
    pub fn info(&self) -> String {
        format!("{}/info", self.base)
    }

    /// Trajectory chunks of one actor.
    pub fn traj(&self, actor: u32) -> String {
        format!("{}/traj/{actor}", self.base)
    }

    /// Every actor's trajectory chunks.
    pub fn traj_all(&self) -> String {
        format!("{}/traj/*", self.base)
    }

    /// Liveliness token of an actor incarnation.
    pub fn alive_actor(&self, actor: u32, incarnation: u64) -> String {
        format!("{}/alive/actor/{actor}/{incarnation}", self.base)
    }

    /// Every actor's liveliness token.
    pub fn alive_actors(&self) -> String {
        format!("{}/alive/actor/**", self.base)
    }

    /// Liveliness token of the learner.
    pub fn alive_learner(&self) -> String {
        format!("{}/alive/learner", self.base)
    }

    /// Learner progress (JSON, one message per update).
    pub fn stats_learner(&self) -> String {
        format!("{}/stats/learner", self.base)
    }

    /// Parses `(actor, incarnation)` from an actor liveliness key.
    pub fn parse_alive_actor(&self, key: &str) -> Option<(u32, u64)> {
        let rest = key
            .strip_prefix(&self.base)?
            .strip_prefix("/alive/actor/")?;
        let (a, i) = rest.split_once('/')?;
        Some((a.parse().ok()?, i.parse().ok()?))
    }
}
