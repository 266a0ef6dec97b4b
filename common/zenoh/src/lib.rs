//! The Zenoh transport: the same [`ChunkSink`] / [`ChunkSource`] / [`WeightSource`] /
//! [`WeightSink`] traits as the in-process one, over a Zenoh session (peer mode on one host,
//! client mode through a `zenohd` router across hosts).
//!
//! Delivery:
//! - Trajectories are put reliable with [`CongestionControl::Block`]: an actor waits for its
//!   own link, which is the backpressure.
//! - Weights are put with [`CongestionControl::Drop`], and the queries for the latest weights
//!   ask for dropped replies: a host that stops reading (frozen, or cut off) must never hold
//!   up the learner's publisher or the router's other links until Zenoh's `wait_before_close`
//!   (measured on a 10 s partition of one actor in `deploy/netns-test.sh`: a 5.1 s stall and
//!   the healthy actor declared lost with `Block`, at most 0.03 s between updates with
//!   `Drop`). Whatever a host misses it gets from its next poll of the learner's
//!   latest-weights queryable, every `weights_poll_ms`; a poll names the snapshot held, which
//!   the learner does not send again, so polls are cheap, and they never block the rollout.
//! - Actors receive weights into a [`RingChannel`] of one and always hold the newest snapshot
//!   they accepted. What they accept is checked first ([`ZenohWeights`]): the learner's
//!   signature when `net.learner_key` is pinned ([`roverfly_wire::auth`]), the payload's hash, the
//!   learner incarnation, and that the snapshot fits the run.
//! - Flow control is by policy version: an actor sends at most `max_policy_lag + 1` chunks
//!   (one, when synchronous) acted with one version, then waits for the next (see
//!   `RolloutWorker::run`), so the actors can never flood a learner that falls behind.
//! - The learner drains trajectory messages into its own bounded inbox. When the inbox is full
//!   the receive path blocks for at most `inbox_block_ms` (it is Zenoh's receive thread, which
//!   also carries queries and liveliness, so this stays short); then the oldest message is
//!   dropped and counted. Each actor incarnation numbers its chunks, so the learner counts what
//!   never arrived (`wire/missing_chunks`) as well as what it refused and why.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::handlers::{FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, QueryTarget, Queryable, Reply};
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

use roverfly_env::error::ConfigError;
use roverfly_env::ObsLayout;
use roverfly_policy::{PolicyConfig, PolicySnapshot};
use roverfly_wire as wire;
use roverfly_wire::auth::{self, AuthError, LearnerKey, PublicKey};
use roverfly_wire::transport::{
    ActorEvent, ChunkSink, ChunkSource, TransportClosed, WeightSink, WeightSource,
};
use roverfly_wire::{
    ChunkMessage, Keys, LearnerProgress, RunInfo, TrajectoryChunk, WeightsHeader, WireError,
    DEFAULT_MAX_MESSAGE_BYTES,
};

/// The endpoint a peer-mode learner listens on, and peer-mode actors connect to, when the
/// configuration names none.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Peer-to-peer (one host, or hosts that reach each other directly).
    Peer,
    /// Through a `zenohd` router (`connect` names it).
    Client,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            other => Err(format!("mode `{other}`: expected `peer` or `client`")),
        }
    }
}

/// Which process a session belongs to (decides the default endpoints).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The learner: listens by default.
    Learner,
    /// An actor or evaluator: connects by default.
    Actor,
}

/// The `[net]` configuration section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// Session mode.
    pub mode: Mode,
    /// Endpoints to connect to (a router in client mode; the learner's listener in peer mode).
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// UDP multicast scouting (off: only the named endpoints are used).
    pub multicast_scouting: bool,
    /// Key-expression prefix; every key is `<prefix>/<run>/...`.
    pub prefix: String,
    /// Link lease, ms: how soon a hung process is declared gone.
    pub lease_ms: u64,
    /// Largest message accepted, bytes.
    pub max_message_bytes: usize,
    /// Learner inbox, messages.
    pub inbox_messages: usize,
    /// How long a full inbox blocks the receive path before dropping its oldest message, ms.
    pub inbox_block_ms: u64,
    /// How often an actor asks for the latest weights besides the subscription, ms.
    pub weights_poll_ms: u64,
    /// Timeout of every query, ms.
    pub query_timeout_ms: u64,
    /// The learner's secret signing key (a file only its owner may read, made by
    /// `roverfly-learner --keygen`): the learner signs its weights and run info with it. Unset:
    /// unsigned, and the learner says so at start.
    pub signing_key: Option<PathBuf>,
    /// The run's public key (64 hex digits, `learner.pub`): actors and evaluators refuse
    /// weights and run info it did not sign. Unset: anything well-formed is accepted, and the
    /// actor says so at start.
    pub learner_key: Option<String>,
    /// Mutual TLS (`[net.tls]`): every endpoint is `tls/…` and this process presents its
    /// certificate, whose common name is its role (deploy/make-certs.sh). Unset: plain TCP,
    /// neither authenticated nor encrypted (one host, tests), and the process says so.
    pub tls: Option<TlsConfig>,
}

/// `[net.tls]`: this process's identity on a mutual-TLS network.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// The cluster's certificate authority (`ca.pem`), which every peer's certificate must
    /// be signed by.
    pub ca: PathBuf,
    /// This process's certificate (`learner.pem`, `actor-<id>.pem`, `eval-<name>.pem`).
    pub certificate: PathBuf,
    /// Its private key: a file only its owner may read.
    pub private_key: PathBuf,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            prefix: "roverfly".to_owned(),
            lease_ms: 1000,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            inbox_messages: 32,
            inbox_block_ms: 100,
            weights_poll_ms: 200,
            query_timeout_ms: 2000,
            signing_key: None,
            learner_key: None,
            tls: None,
        }
    }
}

/// A Zenoh-side failure, with what was being done.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// The configuration does not make a Zenoh configuration.
    #[error("zenoh configuration `{key}`: {message}")]
    Config {
        /// The Zenoh key.
        key: String,
        /// Zenoh's message.
        message: String,
    },
    /// A Zenoh call failed.
    #[error("zenoh: cannot {what}: {message}")]
    Zenoh {
        /// What was attempted.
        what: String,
        /// Zenoh's message.
        message: String,
    },
    /// Bad key prefix or run name.
    #[error("{0}")]
    Keys(String),
    /// Encoding failed.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// A key that cannot be used.
    #[error(transparent)]
    Auth(AuthError),
}

/// Largest `net.max_message_bytes` allowed.
pub const MAX_MESSAGE_BYTES_LIMIT: usize = 1 << 30;
/// Largest learner inbox (`net.inbox_messages × net.max_message_bytes`), bytes.
pub const MAX_INBOX_BYTES: usize = 2 << 30;

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let what = what.into();
    move |e| NetError::Zenoh {
        what,
        message: e.to_string(),
    }
}

impl NetConfig {
    /// Refuses nonsense with the field named.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ep_ok = |e: &String| {
            e.split_once('/')
                .is_some_and(|(proto, addr)| !proto.is_empty() && !addr.is_empty())
        };
        for (field, list) in [("net.connect", &self.connect), ("net.listen", &self.listen)] {
            if let Some(e) = list.iter().find(|e| !ep_ok(e)) {
                return Err(ConfigError::invalid(
                    field,
                    e,
                    "endpoints like \"tcp/10.0.0.1:7447\"",
                ));
            }
        }
        if self.mode == Mode::Client && self.connect.is_empty() {
            return Err(ConfigError::invalid(
                "net.connect",
                "[]",
                "a router endpoint in client mode",
            ));
        }
        Keys::new(&self.prefix, "x").map_err(|_| {
            ConfigError::invalid(
                "net.prefix",
                &self.prefix,
                "letters, digits, '-', '_', '.', '/' between them",
            )
        })?;
        for (field, v, lo, hi) in [
            ("net.lease_ms", self.lease_ms, 100, 600_000),
            ("net.inbox_block_ms", self.inbox_block_ms, 0, 4_000),
            ("net.weights_poll_ms", self.weights_poll_ms, 10, 600_000),
            ("net.query_timeout_ms", self.query_timeout_ms, 10, 600_000),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(ConfigError::invalid(field, v, format!("{lo}..={hi}")));
            }
        }
        if !(1..=4096).contains(&self.inbox_messages) {
            return Err(ConfigError::invalid(
                "net.inbox_messages",
                self.inbox_messages,
                "1..=4096",
            ));
        }
        if !(1024..=MAX_MESSAGE_BYTES_LIMIT).contains(&self.max_message_bytes) {
            return Err(ConfigError::invalid(
                "net.max_message_bytes",
                self.max_message_bytes,
                format!("1024..={MAX_MESSAGE_BYTES_LIMIT}"),
            ));
        }
        let inbox = self.inbox_messages.saturating_mul(self.max_message_bytes);
        if inbox > MAX_INBOX_BYTES {
            return Err(ConfigError::invalid(
                "net.inbox_messages × net.max_message_bytes",
                format!("{} × {} bytes", self.inbox_messages, self.max_message_bytes),
                format!(
                    "at most {} MiB in the learner's inbox; a run configured before this bound \
                     resumes with a lower one, e.g. --set net.max_message_bytes={}",
                    MAX_INBOX_BYTES >> 20,
                    DEFAULT_MAX_MESSAGE_BYTES
                ),
            ));
        }
        let tls_endpoint = |e: &String| e.starts_with("tls/");
        let all = self.connect.iter().chain(&self.listen);
        match &self.tls {
            Some(_) => {
                if let Some(e) = all.clone().find(|e| !tls_endpoint(e)) {
                    return Err(ConfigError::invalid(
                        "net.connect / net.listen",
                        e,
                        "tls/<host>:<port> endpoints with [net.tls]",
                    ));
                }
                if self.connect.is_empty() && self.listen.is_empty() {
                    return Err(ConfigError::invalid(
                        "net.connect / net.listen",
                        "[]",
                        "explicit tls/<host>:<port> endpoints with [net.tls]",
                    ));
                }
            }
            None => {
                if let Some(e) = all.clone().find(|e| tls_endpoint(e)) {
                    return Err(ConfigError::invalid(
                        "net.tls",
                        "unset",
                        format!("ca, certificate and private_key for the endpoint {e}"),
                    ));
                }
            }
        }
        if let Some(k) = &self.learner_key {
            PublicKey::from_hex(k).map_err(|e| {
                ConfigError::invalid("net.learner_key", k, format!("a learner.pub key ({e})"))
            })?;
        }
        Ok(())
    }

    /// The pinned public key, if any (`net.learner_key`).
    pub fn pinned_key(&self) -> Result<Option<PublicKey>, NetError> {
        self.learner_key
            .as_deref()
            .map(PublicKey::from_hex)
            .transpose()
            .map_err(NetError::Auth)
    }

    /// The learner's signing key, if configured (`net.signing_key`), checked against the
    /// pinned public key when both are set.
    pub fn signing_key(&self) -> Result<Option<LearnerKey>, NetError> {
        let Some(path) = &self.signing_key else {
            return Ok(None);
        };
        let key = LearnerKey::load(path).map_err(NetError::Auth)?;
        if let Some(pinned) = self.pinned_key()? {
            if pinned != key.public() {
                return Err(NetError::Auth(AuthError::Mismatch {
                    pinned: pinned.to_hex(),
                    path: path.clone(),
                    actual: key.public().to_hex(),
                }));
            }
        }
        Ok(Some(key))
    }

    /// The run's keys.
    pub fn keys(&self, run: &str) -> Result<Keys, NetError> {
        Keys::new(&self.prefix, run).map_err(NetError::Keys)
    }

    /// The endpoints actually used by `role`: in peer mode with none named, the learner listens
    /// on [`DEFAULT_ENDPOINT`] and everyone else connects to it.
    pub fn endpoints(&self, role: Role) -> (Vec<String>, Vec<String>) {
        if self.mode == Mode::Peer && self.connect.is_empty() && self.listen.is_empty() {
            let d = vec![DEFAULT_ENDPOINT.to_owned()];
            return match role {
                Role::Learner => (Vec::new(), d),
                Role::Actor => (d, Vec::new()),
            };
        }
        (self.connect.clone(), self.listen.clone())
    }

    /// The Zenoh configuration for `role`.
    pub fn zenoh_config(&self, role: Role) -> Result<zenoh::Config, NetError> {
        let (connect, listen) = self.endpoints(role);
        let mode = match self.mode {
            Mode::Peer => "peer",
            Mode::Client => "client",
        };
        let json = |v: &Vec<String>| serde_json::to_string(v).unwrap_or_else(|_| "[]".to_owned());
        let mut c = zenoh::Config::default();
        let entries: Vec<(&str, String)> = vec![
            ("mode", format!("\"{mode}\"")),
            ("connect/endpoints", json(&connect)),
            ("listen/endpoints", json(&listen)),
            (
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            ),
            // Start in any order: keep retrying the named endpoints, never give up.
            ("connect/timeout_ms", "-1".to_owned()),
            ("connect/exit_on_failure", "false".to_owned()),
            (
                "connect/retry",
                "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2}".to_owned(),
            ),
            ("listen/exit_on_failure", "true".to_owned()),
            ("transport/link/tx/lease", self.lease_ms.to_string()),
            // Zenoh's own bound on a reassembled message (default 1 GiB): ours, plus headers.
            (
                "transport/link/rx/max_message_size",
                (self.max_message_bytes + 64 * 1024).to_string(),
            ),
            // A peer-mode open may otherwise wait the whole 500 ms scouting delay (§0.8).
            ("scouting/delay", "50".to_owned()),
        ];
        let mut entries = entries;
        if let Some(t) = &self.tls {
            let path =
                |p: &PathBuf| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
            entries.extend([
                ("transport/link/tls/root_ca_certificate", path(&t.ca)),
                ("transport/link/tls/enable_mtls", "true".to_owned()),
                (
                    "transport/link/tls/connect_certificate",
                    path(&t.certificate),
                ),
                (
                    "transport/link/tls/connect_private_key",
                    path(&t.private_key),
                ),
                (
                    "transport/link/tls/listen_certificate",
                    path(&t.certificate),
                ),
                (
                    "transport/link/tls/listen_private_key",
                    path(&t.private_key),
                ),
            ]);
        }
        for (key, value) in entries {
            c.insert_json5(key, &value).map_err(|e| NetError::Config {
                key: key.to_owned(),
                message: e.to_string(),
            })?;
        }
        Ok(c)
    }

    /// Opens a session for `role`, after checking that a TLS private key is private.
    pub fn open(&self, role: Role) -> Result<Session, NetError> {
        match &self.tls {
            Some(t) => {
                auth::check_private_file(&t.private_key).map_err(NetError::Auth)?;
                for p in [&t.ca, &t.certificate] {
                    std::fs::metadata(p).map_err(|e| {
                        NetError::Auth(AuthError::Io {
                            path: p.clone(),
                            message: e.to_string(),
                        })
                    })?;
                }
            }
            None => tracing::warn!(
                "net: plain TCP ({:?} mode): connections are neither authenticated nor \
                 encrypted; across hosts use [net.tls] (deploy/README.md)",
                self.mode
            ),
        }
        let c = self.zenoh_config(role)?;
        zenoh::open(c).wait().map_err(zerr("open a session"))
    }
}

/// Counts of refused or missing messages by reason (for metrics and logs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WireCounters {
    /// Messages received.
    pub received: u64,
    /// Bytes received.
    pub bytes: u64,
    /// Refused, by [`WireError::reason`] (and `stale`, `future`, `shape`, `lost_actor`,
    /// `inbox_overflow` from the learner).
    pub rejected: BTreeMap<String, u64>,
    /// Chunks an actor sent that never arrived (gaps in its sequence numbers).
    pub missing: u64,
}

impl WireCounters {
    /// Counts one refusal.
    pub fn reject(&mut self, reason: &str) {
        *self.rejected.entry(reason.to_owned()).or_default() += 1;
    }

    /// Refusals in total.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Actor side

/// Publishes an actor's chunks (reliable, blocking congestion control), numbered from 0.
#[derive(Debug)]
pub struct ZenohChunkSink {
    publisher: Publisher<'static>,
    run: String,
    seq: u64,
    /// Bytes sent so far.
    pub bytes_sent: u64,
}

impl ZenohChunkSink {
    /// A publisher on actor `actor`'s trajectory key.
    pub fn new(session: &Session, keys: &Keys, run: &str, actor: u32) -> Result<Self, NetError> {
        let publisher = session
            .declare_publisher(keys.traj(actor))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr("declare the trajectory publisher"))?;
        Ok(Self {
            publisher,
            run: run.to_owned(),
            seq: 0,
            bytes_sent: 0,
        })
    }
}

impl ChunkSink for ZenohChunkSink {
    fn send(&mut self, chunk: TrajectoryChunk) -> Result<(), TransportClosed> {
        let msg = ChunkMessage {
            run: self.run.clone(),
            seq: self.seq,
            chunk,
        };
        let bytes = wire::encode_chunk(&msg).map_err(|e| TransportClosed(e.to_string()))?;
        self.bytes_sent += bytes.len() as u64;
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| TransportClosed(format!("cannot publish a chunk: {e}")))?;
        self.seq += 1;
        Ok(())
    }
}

/// What a snapshot must be for an actor to fly it: the run's network on this environment's
/// observations.
#[derive(Debug, Clone, PartialEq)]
pub struct SnapshotFit {
    /// The observation layout of the actor's environment.
    pub layout: ObsLayout,
    /// The run's network ([`RunInfo::policy`]).
    pub policy: PolicyConfig,
}

impl SnapshotFit {
    /// Why `s` does not fit, if it does not.
    pub fn misfit(&self, s: &PolicySnapshot) -> Option<String> {
        if s.layout != self.layout {
            return Some(format!(
                "observation layout {} vs this environment's {}",
                s.layout, self.layout
            ));
        }
        (s.policy != self.policy).then(|| "another network than the run's [policy]".to_owned())
    }
}

/// Most weights queries in flight at once (a responder that never answers keeps its query
/// open until the timeout; polls go on past it).
const MAX_PENDING_POLLS: usize = 8;

/// A weights query in flight: its replies are taken as they come, between rollout steps.
#[derive(Debug)]
struct PendingPoll {
    started: Instant,
    replies: FifoChannelHandler<Reply>,
}

/// An actor's (or evaluator's) view of the learner's weights: a ring-of-one subscription
/// plus a periodic query of the latest snapshot, neither of which ever blocks the caller
/// longer than it asked to wait.
///
/// A message is flown only when it passes every check, in this order (each refusal counted
/// by reason in [`ZenohWeights::counters`]): a header of this run (`no_header`, the wire
/// reasons); the pinned key's signature when one is configured (`unsigned`,
/// `bad_signature`); a learner incarnation no older than the one joined or held
/// (`old_learner`); the payload's SHA-256 (`hash_mismatch`); a snapshot that decodes
/// (`bad_snapshot`), of the header's version (`version_mismatch`) and of the run's network
/// on this environment (`shape`). Whatever is refused, the held policy stays.
#[derive(Debug)]
pub struct ZenohWeights {
    session: Session,
    keys: Keys,
    run: String,
    sub: Subscriber<RingChannelHandler<Sample>>,
    held: Option<(u64, Arc<PolicySnapshot>)>,
    poll_every: Duration,
    query_timeout: Duration,
    last_poll: Option<Instant>,
    pending: VecDeque<PendingPoll>,
    pinned: Option<PublicKey>,
    fit: Option<SnapshotFit>,
    learner_floor: Option<u64>,
    log_budget: u32,
    /// Received and refused weight messages.
    pub counters: WireCounters,
    refused: Arc<AtomicU64>,
}

impl ZenohWeights {
    /// Subscribes to run `run`'s weights (pinning `cfg.learner_key` if set).
    pub fn new(
        session: &Session,
        cfg: &NetConfig,
        keys: &Keys,
        run: &str,
    ) -> Result<Self, NetError> {
        let pinned = cfg.pinned_key()?;
        let sub = session
            .declare_subscriber(keys.weights())
            .with(RingChannel::new(1))
            .wait()
            .map_err(zerr("subscribe to the weights"))?;
        Ok(Self {
            session: session.clone(),
            keys: keys.clone(),
            run: run.to_owned(),
            sub,
            held: None,
            poll_every: Duration::from_millis(cfg.weights_poll_ms),
            query_timeout: Duration::from_millis(cfg.query_timeout_ms),
            last_poll: None,
            pending: VecDeque::new(),
            pinned,
            fit: None,
            learner_floor: None,
            log_budget: 10,
            counters: WireCounters::default(),
            refused: Arc::default(),
        })
    }

    /// The number of weights messages refused so far, readable while the source is lent out
    /// (the actor reports it beside its progress, after the first refusals' log lines).
    pub fn refusals(&self) -> Arc<AtomicU64> {
        Arc::clone(&self.refused)
    }

    /// From now on accepts only snapshots that `fit`, from learner incarnation `learner` (the
    /// one whose run info was joined) or a later one.
    pub fn expect(&mut self, fit: SnapshotFit, learner: u64) {
        self.fit = Some(fit);
        self.learner_floor = Some(learner);
    }

    fn refuse(&mut self, reason: &str, detail: &dyn std::fmt::Display) -> bool {
        self.counters.reject(reason);
        self.refused.fetch_add(1, Ordering::Relaxed);
        if self.log_budget > 0 {
            self.log_budget -= 1;
            tracing::warn!(
                "refused a weights message ({reason}): {detail}; the held policy stays{}",
                if self.log_budget == 0 {
                    " (further refusals are only counted)"
                } else {
                    ""
                }
            );
        }
        false
    }

    /// Takes a weights message if it passes every check and is newer than what is held (or
    /// from a later learner incarnation). Returns whether it was taken.
    fn accept(&mut self, payload: &[u8], attachment: Option<Vec<u8>>) -> bool {
        self.counters.received += 1;
        self.counters.bytes += payload.len() as u64;
        let Some(att) = attachment else {
            return self.refuse("no_header", &"no attachment");
        };
        let h = match wire::decode_weights_header(&att, &self.run) {
            Ok(h) => h,
            Err(e) => return self.refuse(e.reason(), &e),
        };
        if let Some(key) = &self.pinned {
            if let Err(e) = key.verify_weights(
                &h.run,
                h.learner,
                h.version,
                &h.payload_sha256,
                h.signature.as_deref(),
            ) {
                let what = format!("v{} of learner {}: {e}", h.version, h.learner);
                return self.refuse(e.reason(), &what);
            }
        }
        let floor = self.held.as_ref().map(|h| h.0).or(self.learner_floor);
        if let Some((learner, snap)) = &self.held {
            if *learner == h.learner && h.version <= snap.version {
                return false;
            }
        }
        if floor.is_some_and(|f| h.learner < f) {
            let what = format!("learner {} is older than learner {floor:?}", h.learner);
            return self.refuse("old_learner", &what);
        }
        if auth::sha256(payload) != h.payload_sha256 {
            return self.refuse(
                "hash_mismatch",
                &"the payload is not the one the header names",
            );
        }
        let s = match PolicySnapshot::from_bytes(payload) {
            Ok(s) => s,
            Err(e) => return self.refuse("bad_snapshot", &e),
        };
        if s.version != h.version {
            let what = format!("snapshot v{} under header v{}", s.version, h.version);
            return self.refuse("version_mismatch", &what);
        }
        if let Some(why) = self.fit.as_ref().and_then(|f| f.misfit(&s)) {
            return self.refuse("shape", &why);
        }
        self.held = Some((h.learner, Arc::new(s)));
        true
    }

    fn take_sample(&mut self, s: &Sample) -> bool {
        let payload = s.payload().to_bytes();
        let att = s.attachment().map(|a| a.to_bytes().into_owned());
        self.accept(&payload, att)
    }

    /// Sends a query for the latest weights; its replies are taken by later calls. The query
    /// names the snapshot held (`?have=<learner>_<version>`), which the learner does not send
    /// again, so frequent polls cost a round trip, not a snapshot.
    fn start_poll(&mut self) {
        let now = Instant::now();
        self.last_poll = Some(now);
        if self.pending.len() >= MAX_PENDING_POLLS {
            self.pending.pop_front();
        }
        let selector = match &self.held {
            Some((learner, s)) => format!(
                "{}?have={learner}_{}",
                self.keys.weights_latest(),
                s.version
            ),
            None => self.keys.weights_latest(),
        };
        // Every responder's reply as it arrives (no consolidation): a responder that never
        // answers cannot hold back the learner's reply. Dropped rather than blocked on a
        // congested link (the reply takes the query's congestion control), so a router never
        // holds up other hosts for this one; the next poll asks again.
        if let Ok(replies) = self
            .session
            .get(selector)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .congestion_control(CongestionControl::Drop)
            .timeout(self.query_timeout)
            .wait()
        {
            self.pending.push_back(PendingPoll {
                started: now,
                replies,
            });
        }
    }

    /// Takes the replies of the queries in flight that have arrived; returns whether one was
    /// taken.
    fn take_replies(&mut self) -> bool {
        let mut took = false;
        for _ in 0..self.pending.len() {
            let Some(p) = self.pending.pop_front() else {
                break;
            };
            let finished = loop {
                match p.replies.try_recv() {
                    Ok(Some(r)) => {
                        if let Ok(s) = r.result() {
                            took |= self.take_sample(s);
                        }
                    }
                    Ok(None) => break false,
                    Err(_) => break true,
                }
            };
            // A query is over when Zenoh closes it, or a little after its timeout in any case.
            if !finished && p.started.elapsed() < self.query_timeout + Duration::from_millis(500) {
                self.pending.push_back(p);
            }
        }
        took
    }

    fn drain(&mut self) {
        while let Ok(Some(s)) = self.sub.try_recv() {
            self.take_sample(&s);
        }
        self.take_replies();
        if self
            .last_poll
            .is_none_or(|t| t.elapsed() >= self.poll_every)
        {
            self.start_poll();
        }
    }

    /// The learner incarnation of the held snapshot.
    pub fn learner(&self) -> Option<u64> {
        self.held.as_ref().map(|h| h.0)
    }
}

impl WeightSource for ZenohWeights {
    fn latest(&mut self) -> Option<Arc<PolicySnapshot>> {
        self.drain();
        self.held.as_ref().map(|h| Arc::clone(&h.1))
    }

    fn wait_newer(
        &mut self,
        version: Option<u64>,
        timeout: Duration,
    ) -> Option<Arc<PolicySnapshot>> {
        let deadline = Instant::now() + timeout;
        let other = |held: &Option<(u64, Arc<PolicySnapshot>)>| {
            held.as_ref()
                .filter(|h| Some(h.1.version) != version)
                .map(|h| Arc::clone(&h.1))
        };
        loop {
            self.drain();
            if let Some(s) = other(&self.held) {
                return Some(s);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            // Wake for the next poll, or often while a query's replies may come in.
            let slice = if !self.pending.is_empty() {
                Duration::from_millis(10)
            } else {
                self.last_poll.map_or(Duration::ZERO, |t| {
                    (t + self.poll_every).saturating_duration_since(now)
                })
            };
            let wait = deadline.saturating_duration_since(now).min(slice);
            match self.sub.recv_timeout(wait.max(Duration::from_millis(1))) {
                Ok(Some(s)) => {
                    self.take_sample(&s);
                }
                Ok(None) => {}
                Err(_) => return None,
            }
        }
    }
}

/// Checks one run-info reply: bounds, JSON, run, and the pinned key's signature.
fn check_run_info(
    bytes: &[u8],
    signature: Option<&[u8]>,
    run: &str,
    pinned: Option<&PublicKey>,
) -> Result<RunInfo, (&'static str, String)> {
    if let Some(key) = pinned {
        key.verify_info(bytes, signature)
            .map_err(|e| (e.reason(), e.to_string()))?;
    }
    wire::decode_run_info(bytes, run).map_err(|e| (e.reason(), e.to_string()))
}

/// Fetches run `run`'s [`RunInfo`] from its learner, waiting up to `wait` for one to answer
/// with a usable (and, with `net.learner_key`, signed) reply. Unusable replies are counted
/// and logged, never fatal: the wait goes on. `None` when `stop` is set first (a SIGTERM
/// while no learner answers ends the wait within one query).
pub fn fetch_run_info(
    session: &Session,
    cfg: &NetConfig,
    keys: &Keys,
    run: &str,
    wait: Duration,
    stop: &AtomicBool,
) -> Result<Option<RunInfo>, NetError> {
    let pinned = cfg.pinned_key()?;
    let deadline = Instant::now() + wait;
    let mut refused = WireCounters::default();
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        let replies = session
            .get(keys.info())
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_millis(cfg.query_timeout_ms))
            .wait()
            .map_err(zerr("query the run info"))?;
        while let Ok(r) = replies.recv() {
            let Ok(s) = r.result() else {
                continue;
            };
            let bytes = s.payload().to_bytes();
            let sig = s.attachment().map(|a| a.to_bytes().into_owned());
            match check_run_info(&bytes, sig.as_deref(), run, pinned.as_ref()) {
                Ok(info) => return Ok(Some(info)),
                Err((reason, message)) => {
                    refused.reject(reason);
                    if refused.rejected_total() <= 5 {
                        tracing::warn!(
                            "refused a {}-byte run-info reply ({reason}): {message}",
                            bytes.len()
                        );
                    }
                }
            }
        }
        if Instant::now() >= deadline {
            return Err(NetError::Zenoh {
                what: format!("find a learner for `{}`", keys.base()),
                message: format!(
                    "no usable answer on `{}` within {wait:?} ({} refused: {:?})",
                    keys.info(),
                    refused.rejected_total(),
                    refused.rejected
                ),
            });
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Declares an actor incarnation's liveliness token.
pub fn actor_token(
    session: &Session,
    keys: &Keys,
    actor: u32,
    incarnation: u64,
) -> Result<LivelinessToken, NetError> {
    session
        .liveliness()
        .declare_token(keys.alive_actor(actor, incarnation))
        .wait()
        .map_err(zerr("declare the actor's liveliness token"))
}

// ---------------------------------------------------------------------------------------------
// Learner side

/// The learner's bounded inbox of raw trajectory messages.
#[derive(Debug, Default)]
struct Inbox {
    queue: Mutex<InboxState>,
    changed: Condvar,
}

/// A received message; an oversized one is not copied (`bytes` empty, `len` its size).
/// `actor` is the actor id its key names (`traj/<actor>`), if it names one.
#[derive(Debug)]
struct Incoming {
    bytes: Vec<u8>,
    len: usize,
    actor: Option<u32>,
}

/// Most actor incarnations whose sequence numbers are tracked; beyond it the table restarts
/// (gaps are then counted from the next chunk each sends), so forged incarnations cannot grow
/// the learner's memory.
const MAX_TRACKED_INCARNATIONS: usize = 4096;

#[derive(Debug, Default)]
struct InboxState {
    messages: VecDeque<Incoming>,
    overflow: u64,
    closed: bool,
}

impl Inbox {
    /// Pushes, waiting up to `block` for room, then dropping the oldest message.
    fn push(&self, msg: Incoming, capacity: usize, block: Duration) {
        let Ok(guard) = self.queue.lock() else {
            return;
        };
        let Ok((mut g, _)) = self
            .changed
            .wait_timeout_while(guard, block, |s| s.messages.len() >= capacity && !s.closed)
        else {
            return;
        };
        while g.messages.len() >= capacity {
            g.messages.pop_front();
            g.overflow += 1;
        }
        g.messages.push_back(msg);
        self.changed.notify_all();
    }

    fn pop(&self, timeout: Duration) -> Option<Incoming> {
        let guard = self.queue.lock().ok()?;
        let (mut g, _) = self
            .changed
            .wait_timeout_while(guard, timeout, |s| s.messages.is_empty())
            .ok()?;
        let m = g.messages.pop_front();
        if m.is_some() {
            self.changed.notify_all();
        }
        m
    }

    fn take_overflow(&self) -> u64 {
        self.queue
            .lock()
            .map(|mut g| std::mem::take(&mut g.overflow))
            .unwrap_or(0)
    }

    fn close(&self) {
        if let Ok(mut g) = self.queue.lock() {
            g.closed = true;
        }
        self.changed.notify_all();
    }
}

/// The learner's end of the trajectory stream.
#[derive(Debug)]
pub struct ZenohChunkSource {
    inbox: Arc<Inbox>,
    events: Arc<Mutex<Vec<ActorEvent>>>,
    run: String,
    max_bytes: usize,
    /// (actor, incarnation) → next expected sequence number.
    next_seq: HashMap<(u32, u64), u64>,
    /// What was refused or missed.
    pub counters: WireCounters,
    log_budget: u32,
    _sub: Subscriber<()>,
    _alive: Subscriber<()>,
}

impl ChunkSource for ZenohChunkSource {
    fn tracks_membership(&self) -> bool {
        true
    }

    fn take_events(&mut self) -> Vec<ActorEvent> {
        self.events
            .lock()
            .map(|mut g| std::mem::take(&mut *g))
            .unwrap_or_default()
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<TrajectoryChunk>, TransportClosed> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(Incoming { bytes, len, actor }) = self.inbox.pop(left) else {
                let o = self.inbox.take_overflow();
                if o > 0 {
                    *self
                        .counters
                        .rejected
                        .entry("inbox_overflow".to_owned())
                        .or_default() += o;
                }
                return Ok(None);
            };
            self.counters.received += 1;
            self.counters.bytes += len as u64;
            let decoded = if len > self.max_bytes {
                Err(WireError::Oversized {
                    len,
                    max: self.max_bytes,
                })
            } else {
                wire::decode_chunk(&bytes, &self.run, self.max_bytes).and_then(|m| {
                    // The router's access control lets actor k put only on traj/k; the body
                    // must name the same actor.
                    if actor == Some(m.chunk.actor) {
                        Ok(m)
                    } else {
                        Err(WireError::Invalid(format!(
                            "a chunk of actor {} on the key of actor {actor:?}",
                            m.chunk.actor
                        )))
                    }
                })
            };
            match decoded {
                Ok(msg) => {
                    // Gaps are counted from the first sequence number this learner sees of
                    // each actor incarnation: a restarted learner joins running actors.
                    let key = (msg.chunk.actor, msg.chunk.incarnation);
                    if self.next_seq.len() >= MAX_TRACKED_INCARNATIONS
                        && !self.next_seq.contains_key(&key)
                    {
                        self.next_seq.clear();
                    }
                    let expect = self.next_seq.get(&key).copied().unwrap_or(msg.seq);
                    if msg.seq > expect {
                        self.counters.missing += msg.seq - expect;
                    }
                    self.next_seq.insert(key, msg.seq.max(expect) + 1);
                    return Ok(Some(msg.chunk));
                }
                Err(e) => {
                    self.counters.reject(e.reason());
                    if self.log_budget > 0 {
                        self.log_budget -= 1;
                        tracing::warn!(
                            "refused a {len}-byte trajectory message: {e}{}",
                            if self.log_budget == 0 {
                                " (further refusals are only counted)"
                            } else {
                                ""
                            }
                        );
                    }
                }
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    fn counters(&self) -> Vec<(String, f64)> {
        let c = &self.counters;
        let mut out = vec![
            ("wire/received_messages".to_owned(), c.received as f64),
            ("wire/received_mb".to_owned(), c.bytes as f64 / 1e6),
            ("wire/missing_chunks".to_owned(), c.missing as f64),
            ("wire/rejected".to_owned(), c.rejected_total() as f64),
        ];
        out.extend(
            c.rejected
                .iter()
                .map(|(k, v)| (format!("wire/rejected_{k}"), *v as f64)),
        );
        out
    }

    fn reject(&mut self, reason: &str) {
        self.counters.reject(reason);
    }

    fn rejected_total(&self) -> u64 {
        self.counters.rejected_total()
    }
}

impl Drop for ZenohChunkSource {
    fn drop(&mut self) {
        self.inbox.close();
    }
}

/// The latest weights message (payload, attachment, `<learner>_<version>`), shared with the
/// queryable.
type LatestWeights = Arc<Mutex<Option<(Vec<u8>, Vec<u8>, String)>>>;

/// The learner's end of the weights: a blocking publisher and the latest-weights queryable.
#[derive(Debug)]
pub struct ZenohWeightSink {
    publisher: Publisher<'static>,
    stats: Publisher<'static>,
    latest: LatestWeights,
    run: String,
    learner: u64,
    key: Option<Arc<LearnerKey>>,
    _queryable: Queryable<()>,
    _info: Queryable<()>,
    _token: LivelinessToken,
}

impl ZenohWeightSink {
    /// This learner's incarnation.
    pub fn incarnation(&self) -> u64 {
        self.learner
    }

    /// Whether weights and run info are signed (`net.signing_key`).
    pub fn signed(&self) -> bool {
        self.key.is_some()
    }
}

impl WeightSink for ZenohWeightSink {
    fn publish_progress(&mut self, progress: &LearnerProgress) {
        // Best effort on the stats key: a lost record is replaced by the next.
        let _ = self.stats.put(progress.to_json()).wait();
    }

    fn publish(&mut self, snapshot: Arc<PolicySnapshot>) -> Result<(), TransportClosed> {
        let payload = snapshot
            .to_bytes()
            .map_err(|e| TransportClosed(format!("cannot encode weights: {e}")))?;
        let payload_sha256 = auth::sha256(&payload);
        let signature = self.key.as_ref().map(|k| {
            k.sign_weights(&self.run, self.learner, snapshot.version, &payload_sha256)
                .to_vec()
        });
        let att = wire::encode_weights_header(&WeightsHeader {
            run: self.run.clone(),
            learner: self.learner,
            version: snapshot.version,
            payload_sha256,
            signature,
        })
        .map_err(|e| TransportClosed(e.to_string()))?;
        if let Ok(mut g) = self.latest.lock() {
            let tag = format!("{}_{}", self.learner, snapshot.version);
            *g = Some((payload.clone(), att.clone(), tag));
        }
        self.publisher
            .put(payload)
            .attachment(att)
            .wait()
            .map_err(|e| TransportClosed(format!("cannot publish weights: {e}")))
    }
}

/// Opens the learner's side of run `info.run`: the trajectory inbox, actor liveliness, the
/// weights publisher, the latest-weights and run-info queryables, and the learner's token.
pub fn learner_link(
    session: &Session,
    cfg: &NetConfig,
    info: &RunInfo,
    incarnation: u64,
) -> Result<(ZenohChunkSource, ZenohWeightSink), NetError> {
    let keys = cfg.keys(&info.run)?;
    let inbox = Arc::new(Inbox::default());
    let sub = {
        let inbox = Arc::clone(&inbox);
        let (cap, block, max) = (
            cfg.inbox_messages,
            Duration::from_millis(cfg.inbox_block_ms),
            cfg.max_message_bytes,
        );
        session
            .declare_subscriber(keys.traj_all())
            .callback(move |s: Sample| {
                // Oversized messages are refused by the decoder; do not even copy them.
                let p = s.payload();
                let len = p.len();
                let bytes = if len > max {
                    Vec::new()
                } else {
                    p.to_bytes().into_owned()
                };
                let actor = s
                    .key_expr()
                    .as_str()
                    .rsplit('/')
                    .next()
                    .and_then(|k| k.parse().ok());
                inbox.push(Incoming { bytes, len, actor }, cap, block);
            })
            .wait()
            .map_err(zerr("subscribe to the trajectories"))?
    };
    let events: Arc<Mutex<Vec<ActorEvent>>> = Arc::default();
    let alive = {
        let events = Arc::clone(&events);
        let keys = keys.clone();
        session
            .liveliness()
            .declare_subscriber(keys.alive_actors())
            .history(true)
            .callback(move |s: Sample| {
                if let Some((actor, incarnation)) = keys.parse_alive_actor(s.key_expr().as_str()) {
                    let e = match s.kind() {
                        SampleKind::Put => ActorEvent::Joined { actor, incarnation },
                        SampleKind::Delete => ActorEvent::Lost { actor, incarnation },
                    };
                    if let Ok(mut g) = events.lock() {
                        g.push(e);
                    }
                }
            })
            .wait()
            .map_err(zerr("subscribe to actor liveliness"))?
    };
    let board = weight_board(session, cfg, info, incarnation)?;
    Ok((
        ZenohChunkSource {
            inbox,
            events,
            run: info.run.clone(),
            max_bytes: cfg.max_message_bytes,
            next_seq: HashMap::new(),
            counters: WireCounters::default(),
            log_budget: 20,
            _sub: sub,
            _alive: alive,
        },
        board,
    ))
}

/// The learner's publishing side of run `info.run` alone: the weights publisher, the
/// latest-weights and run-info queryables, the stats publisher and the learner's token. A
/// `--local --publish` learner uses it so evaluators can follow a one-process run.
pub fn weight_board(
    session: &Session,
    cfg: &NetConfig,
    info: &RunInfo,
    incarnation: u64,
) -> Result<ZenohWeightSink, NetError> {
    let keys = cfg.keys(&info.run)?;
    let key = cfg.signing_key()?.map(Arc::new);
    // Dropped, not blocked, on a congested link: a host that stops reading must not hold up
    // the learner (peer mode) or the router's other links (client mode) until Zenoh's
    // `wait_before_close`. A host that missed a put gets the snapshot by its next poll of
    // the latest-weights queryable.
    let publisher = session
        .declare_publisher(keys.weights())
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(zerr("declare the weights publisher"))?;
    let stats = session
        .declare_publisher(keys.stats_learner())
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(zerr("declare the stats publisher"))?;
    let latest: LatestWeights = Arc::default();
    let queryable = {
        let latest = Arc::clone(&latest);
        let key = keys.weights_latest();
        session
            .declare_queryable(keys.weights_latest())
            .callback(move |q| {
                let held = latest.lock().ok().and_then(|g| g.clone());
                if let Some((payload, att, tag)) = held {
                    // The asker has these weights already: no reply, the query just ends.
                    if q.parameters().get("have") == Some(tag.as_str()) {
                        return;
                    }
                    // A failed reply is the asker's timeout; it asks again.
                    let _ = q.reply(key.clone(), payload).attachment(att).wait();
                }
            })
            .wait()
            .map_err(zerr("declare the latest-weights queryable"))?
    };
    let info_json = serde_json::to_vec(info).map_err(|e| NetError::Zenoh {
        what: "encode the run info".to_owned(),
        message: e.to_string(),
    })?;
    let info_sig = key.as_ref().map(|k| k.sign_info(&info_json).to_vec());
    let info_q = {
        let key = keys.info();
        session
            .declare_queryable(keys.info())
            .callback(move |q| {
                let reply = q.reply(key.clone(), info_json.clone());
                let _ = match &info_sig {
                    Some(sig) => reply.attachment(sig.clone()).wait(),
                    None => reply.wait(),
                };
            })
            .wait()
            .map_err(zerr("declare the run-info queryable"))?
    };
    let token = session
        .liveliness()
        .declare_token(keys.alive_learner())
        .wait()
        .map_err(zerr("declare the learner's liveliness token"))?;
    Ok(ZenohWeightSink {
        publisher,
        stats,
        latest,
        run: info.run.clone(),
        learner: incarnation,
        key,
        _queryable: queryable,
        _info: info_q,
        _token: token,
    })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use roverfly_env::{Env, EnvConfig};
    use roverfly_policy::{ActorCritic, Normalizer, PolicyConfig};
    use roverfly_wire::auth::LearnerKey;

    use super::*;

    const RUN: &str = "r";

    fn snapshot(version: u64) -> Vec<u8> {
        let env = Env::new(Arc::new(EnvConfig::paper()), 1, 0).expect("env");
        let cfg = PolicyConfig {
            history_encoder: vec![8],
            preview_encoder: vec![4],
            actor_hidden: vec![8],
            critic_hidden: vec![8],
            ..PolicyConfig::default()
        };
        let (net, _) = ActorCritic::init(&cfg, env.layout(), 1).expect("init");
        let norm = Normalizer::new(env.obs_dim(), 10.0);
        PolicySnapshot::capture(&net, env.layout(), &norm, version, "hash")
            .expect("capture")
            .to_bytes()
            .expect("snapshot bytes")
    }

    /// A weights header for `payload`, claiming `version` of `learner` (and `sha`, if given,
    /// instead of the payload's own hash), signed by `key`.
    fn header(
        key: Option<&LearnerKey>,
        learner: u64,
        version: u64,
        payload: &[u8],
        sha: Option<[u8; 32]>,
    ) -> Vec<u8> {
        let payload_sha256 = sha.unwrap_or_else(|| auth::sha256(payload));
        let signature = key.map(|k| {
            k.sign_weights(RUN, learner, version, &payload_sha256)
                .to_vec()
        });
        wire::encode_weights_header(&WeightsHeader {
            run: RUN.to_owned(),
            learner,
            version,
            payload_sha256,
            signature,
        })
        .expect("header")
    }

    /// An actor's weight source pinned to `key`'s public half, joined to learner 100, on a
    /// real session with no peers.
    fn source(key: &LearnerKey) -> ZenohWeights {
        let cfg = NetConfig {
            listen: vec!["tcp/127.0.0.1:0".to_owned()],
            learner_key: Some(key.public().to_hex()),
            ..NetConfig::default()
        };
        let session = cfg.open(Role::Actor).expect("session");
        let keys = cfg.keys(RUN).expect("keys");
        let mut w = ZenohWeights::new(&session, &cfg, &keys, RUN).expect("weights source");
        w.learner_floor = Some(100);
        w
    }

    #[test]
    fn weights_are_flown_only_when_every_check_passes_and_each_refusal_is_counted() {
        let key = LearnerKey::generate().expect("key");
        let other = LearnerKey::generate().expect("key");
        let mut w = source(&key);
        let refusals = w.refusals();
        let v5 = snapshot(5);
        refused(&mut w, &v5, header(None, 100, 5, &v5, None), "unsigned");
        refused(
            &mut w,
            &v5,
            header(Some(&other), 100, 5, &v5, None),
            "bad_signature",
        );
        refused(
            &mut w,
            &v5,
            header(Some(&key), 99, 5, &v5, None),
            "old_learner",
        );
        let elsewhere = auth::sha256(b"another payload");
        refused(
            &mut w,
            &v5,
            header(Some(&key), 100, 5, &v5, Some(elsewhere)),
            "hash_mismatch",
        );
        let garbage = b"not a snapshot".to_vec();
        refused(
            &mut w,
            &garbage,
            header(Some(&key), 100, 5, &garbage, None),
            "bad_snapshot",
        );
        refused(
            &mut w,
            &v5,
            header(Some(&key), 100, 6, &v5, None),
            "version_mismatch",
        );
        assert!(!w.accept(&v5, None));
        assert_eq!(w.counters.rejected.get("no_header"), Some(&1));
        assert_eq!(refusals.load(Ordering::Relaxed), 7);
        assert_eq!(w.counters.received, 7);

        // The real thing is flown.
        assert!(w.accept(&v5, Some(header(Some(&key), 100, 5, &v5, None))));
        assert_eq!(
            w.held.as_ref().map(|(l, s)| (*l, s.version)),
            Some((100, 5))
        );
        // The same or an older version again: not newer, not a refusal.
        assert!(!w.accept(&v5, Some(header(Some(&key), 100, 5, &v5, None))));
        assert_eq!(refusals.load(Ordering::Relaxed), 7);
        // A restarted learner (a later incarnation) is followed from its own first version...
        let v2 = snapshot(2);
        assert!(w.accept(&v2, Some(header(Some(&key), 101, 2, &v2, None))));
        assert_eq!(
            w.held.as_ref().map(|(l, s)| (*l, s.version)),
            Some((101, 2))
        );
        // ...and the one before it is now refused, however new its version.
        let v9 = snapshot(9);
        refused(
            &mut w,
            &v9,
            header(Some(&key), 100, 9, &v9, None),
            "old_learner",
        );
        assert_eq!(w.held.as_ref().map(|(l, _)| *l), Some(101));
        assert_eq!(refusals.load(Ordering::Relaxed), 8);
    }

    /// `accept` refuses the message for `reason`, counts it once, and keeps what is held.
    fn refused(w: &mut ZenohWeights, payload: &[u8], att: Vec<u8>, reason: &str) {
        let held = w.held.as_ref().map(|(l, s)| (*l, s.version));
        let before = w.counters.rejected.get(reason).copied().unwrap_or(0);
        assert!(!w.accept(payload, Some(att)), "{reason}: taken");
        assert_eq!(
            w.counters.rejected.get(reason).copied(),
            Some(before + 1),
            "{reason}"
        );
        assert_eq!(
            w.held.as_ref().map(|(l, s)| (*l, s.version)),
            held,
            "{reason}"
        );
    }
}
