//! The Zenoh transport: the same [`ChunkSink`] / [`ChunkSource`] / [`WeightSource`] /
//! [`WeightSink`] traits as the in-process one, over a Zenoh session (peer mode on one host,
//! client mode through a `zenohd` router across hosts).
//!
//! Delivery (candle-zenoh-notes.md §0.7, §2):
//! - Weights and trajectories are put reliable with [`CongestionControl::Block`]; `Drop` loses
//!   large fragmented messages under load.
//! - Actors receive weights into a [`RingChannel`] of one: a slow actor never stalls the
//!   learner's receive path and always holds the newest snapshot it saw. Because a stalled link
//!   can still be closed by Zenoh (after `wait_before_close`), an actor also asks the learner's
//!   queryable for the latest weights every `weights_poll_ms`, so it always ends up with the
//!   newest weights even when a put was lost.
//! - Flow control is by policy version: an actor sends at most `max_policy_lag + 1` chunks
//!   (one, when synchronous) acted with one version, then waits for the next (see
//!   `RolloutWorker::run`), so the actors can never flood a learner that falls behind.
//! - The learner drains trajectory messages into its own bounded inbox. When the inbox is full
//!   the receive path blocks for at most `inbox_block_ms` (it is Zenoh's receive thread, which
//!   also carries queries and liveliness, so this stays short); then the oldest message is
//!   dropped and counted. Each actor incarnation numbers its chunks, so the learner counts what
//!   never arrived (`wire/missing_chunks`) as well as what it refused and why.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::Queryable;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

use crate::error::ConfigError;
use crate::policy::PolicySnapshot;
use crate::transport::{ChunkSink, ChunkSource, TransportClosed, WeightSink, WeightSource};
use crate::wire::{
    self, ChunkMessage, Keys, RunInfo, TrajectoryChunk, WeightsHeader, WireError,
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
    /// Link lease, ms: how soon a hung process is declared gone (candle-zenoh-notes.md §0.9).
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
            weights_poll_ms: 1000,
            query_timeout_ms: 2000,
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
}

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
        if self.max_message_bytes < 1024 {
            return Err(ConfigError::invalid(
                "net.max_message_bytes",
                self.max_message_bytes,
                ">= 1024",
            ));
        }
        Ok(())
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
            // A peer-mode open may otherwise wait the whole 500 ms scouting delay (§0.8).
            ("scouting/delay", "50".to_owned()),
        ];
        for (key, value) in entries {
            c.insert_json5(key, &value).map_err(|e| NetError::Config {
                key: key.to_owned(),
                message: e.to_string(),
            })?;
        }
        Ok(c)
    }

    /// Opens a session for `role`.
    pub fn open(&self, role: Role) -> Result<Session, NetError> {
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

/// An actor's (or evaluator's) view of the learner's weights: a ring-of-one subscription
/// plus a periodic query of the latest snapshot.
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
    /// Refused weight messages.
    pub counters: WireCounters,
}

impl ZenohWeights {
    /// Subscribes to run `run`'s weights.
    pub fn new(
        session: &Session,
        cfg: &NetConfig,
        keys: &Keys,
        run: &str,
    ) -> Result<Self, NetError> {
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
            counters: WireCounters::default(),
        })
    }

    /// Takes a weights message if it is newer than what is held (or from another learner
    /// incarnation). Returns whether it was taken.
    fn accept(&mut self, payload: &[u8], attachment: Option<Vec<u8>>) -> bool {
        self.counters.received += 1;
        self.counters.bytes += payload.len() as u64;
        let Some(att) = attachment else {
            self.counters.reject("no_header");
            return false;
        };
        let h = match wire::decode_weights_header(&att, &self.run) {
            Ok(h) => h,
            Err(e) => {
                self.counters.reject(e.reason());
                return false;
            }
        };
        if let Some((learner, snap)) = &self.held {
            if *learner == h.learner && h.version <= snap.version {
                return false;
            }
        }
        match PolicySnapshot::from_bytes(payload) {
            Ok(s) if s.version == h.version => {
                self.held = Some((h.learner, Arc::new(s)));
                true
            }
            Ok(_) => {
                self.counters.reject("version_mismatch");
                false
            }
            Err(_) => {
                self.counters.reject("bad_snapshot");
                false
            }
        }
    }

    fn take_sample(&mut self, s: &Sample) -> bool {
        let payload = s.payload().to_bytes();
        let att = s.attachment().map(|a| a.to_bytes().into_owned());
        self.accept(&payload, att)
    }

    /// Asks the learner for its latest weights now (blocks up to the query timeout).
    pub fn poll(&mut self) -> bool {
        self.last_poll = Some(Instant::now());
        let Ok(replies) = self
            .session
            .get(self.keys.weights_latest())
            .timeout(self.query_timeout)
            .wait()
        else {
            return false;
        };
        let mut took = false;
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                took |= self.take_sample(s);
            }
        }
        took
    }

    fn drain(&mut self) {
        while let Ok(Some(s)) = self.sub.try_recv() {
            self.take_sample(&s);
        }
        if self
            .last_poll
            .is_none_or(|t| t.elapsed() >= self.poll_every)
        {
            self.poll();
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
        self.drain();
        loop {
            if let Some(s) = other(&self.held) {
                return Some(s);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            let next_poll = self.last_poll.map_or(now, |t| t + self.poll_every).max(now);
            let wait = deadline.min(next_poll).saturating_duration_since(now);
            match self.sub.recv_timeout(wait.max(Duration::from_millis(1))) {
                Ok(Some(s)) => {
                    self.take_sample(&s);
                }
                Ok(None) => {
                    if Instant::now() >= next_poll {
                        self.poll();
                    }
                }
                Err(_) => return None,
            }
        }
    }
}

/// Fetches the run's [`RunInfo`] from the learner, waiting up to `wait` for one to answer.
pub fn fetch_run_info(
    session: &Session,
    cfg: &NetConfig,
    keys: &Keys,
    wait: Duration,
) -> Result<RunInfo, NetError> {
    let deadline = Instant::now() + wait;
    loop {
        let replies = session
            .get(keys.info())
            .timeout(Duration::from_millis(cfg.query_timeout_ms))
            .wait()
            .map_err(zerr("query the run info"))?;
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                let bytes = s.payload().to_bytes();
                return serde_json::from_slice(&bytes).map_err(|e| NetError::Zenoh {
                    what: "read the run info".to_owned(),
                    message: e.to_string(),
                });
            }
        }
        if Instant::now() >= deadline {
            return Err(NetError::Zenoh {
                what: format!("find a learner for `{}`", keys.base()),
                message: format!("no answer on `{}` within {wait:?}", keys.info()),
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
#[derive(Debug)]
struct Incoming {
    bytes: Vec<u8>,
    len: usize,
}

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

/// An actor joining or leaving (liveliness).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorEvent {
    /// A token appeared.
    Joined {
        /// Actor id.
        actor: u32,
        /// Incarnation.
        incarnation: u64,
    },
    /// A token vanished (the process exited, was killed, or hung past its lease).
    Lost {
        /// Actor id.
        actor: u32,
        /// Incarnation.
        incarnation: u64,
    },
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

impl ZenohChunkSource {
    /// Liveliness events since the last call.
    pub fn take_events(&mut self) -> Vec<ActorEvent> {
        self.events
            .lock()
            .map(|mut g| std::mem::take(&mut *g))
            .unwrap_or_default()
    }
}

impl ChunkSource for ZenohChunkSource {
    fn recv(&mut self, timeout: Duration) -> Result<Option<TrajectoryChunk>, TransportClosed> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(Incoming { bytes, len }) = self.inbox.pop(left) else {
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
                wire::decode_chunk(&bytes, &self.run, self.max_bytes)
            };
            match decoded {
                Ok(msg) => {
                    let key = (msg.chunk.actor, msg.chunk.incarnation);
                    let expect = self.next_seq.get(&key).copied().unwrap_or(0);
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
                        eprintln!(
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
}

impl Drop for ZenohChunkSource {
    fn drop(&mut self) {
        self.inbox.close();
    }
}

/// The latest weights message (payload, attachment), shared with the queryable.
type LatestWeights = Arc<Mutex<Option<(Vec<u8>, Vec<u8>)>>>;

/// The learner's end of the weights: a blocking publisher and the latest-weights queryable.
#[derive(Debug)]
pub struct ZenohWeightSink {
    publisher: Publisher<'static>,
    stats: Publisher<'static>,
    latest: LatestWeights,
    run: String,
    learner: u64,
    _queryable: Queryable<()>,
    _info: Queryable<()>,
    _token: LivelinessToken,
}

impl ZenohWeightSink {
    /// Publishes a progress record on the stats key (best effort: a lost record is replaced
    /// by the next).
    pub fn publish_stats(&self, json: &str) {
        let _ = self.stats.put(json.as_bytes().to_vec()).wait();
    }

    /// This learner's incarnation.
    pub fn incarnation(&self) -> u64 {
        self.learner
    }
}

impl WeightSink for ZenohWeightSink {
    fn publish(&mut self, snapshot: Arc<PolicySnapshot>) -> Result<(), TransportClosed> {
        let payload = snapshot
            .to_bytes()
            .map_err(|e| TransportClosed(format!("cannot encode weights: {e}")))?;
        let att = wire::encode_weights_header(&WeightsHeader {
            run: self.run.clone(),
            learner: self.learner,
            version: snapshot.version,
        })
        .map_err(|e| TransportClosed(e.to_string()))?;
        if let Ok(mut g) = self.latest.lock() {
            *g = Some((payload.clone(), att.clone()));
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
                inbox.push(Incoming { bytes, len }, cap, block);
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
    let publisher = session
        .declare_publisher(keys.weights())
        .congestion_control(CongestionControl::Block)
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
                if let Some((payload, att)) = held {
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
    let info_q = {
        let key = keys.info();
        session
            .declare_queryable(keys.info())
            .callback(move |q| {
                let _ = q.reply(key.clone(), info_json.clone()).wait();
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
        _queryable: queryable,
        _info: info_q,
        _token: token,
    })
}
