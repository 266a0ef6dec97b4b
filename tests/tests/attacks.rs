//! A running cluster (a real `zenohd`, a learner and actors as real processes) against an
//! adversary on the same network: a Zenoh session in this test process that publishes and
//! answers what a hostile host would. Each attack is one that used to steer or stop a run;
//! each now fails to do harm, which the tests assert from the processes' logs and metrics.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use roverfly_common::auth::{self, LearnerKey};
use roverfly_common::env::ObsLayout;
use roverfly_common::policy::PolicySnapshot;
use roverfly_common::wire::{self, WeightsHeader};
use roverfly_tests::{
    actor_version, bin, free_port, last_metric, router, scratch, unique_prefix, write_tiny_config,
    Observer, Proc,
};
use zenoh::Wait as _;

const T: Duration = Duration::from_secs(60);

/// A tiny synchronous run: every actor chunk waits for the next weights, so anything that
/// delays or corrupts the weights shows at once in the update rate.
fn write_config(dir: &Path, run: &str, actors: usize) -> PathBuf {
    let head = format!(
        r#"seed = 13

[rollout]
num_envs = 8
actors = {actors}
steps_per_env = 16
max_policy_lag = 1
synchronous = true

[ppo]
epochs = 1
minibatch_size = 128
threads = 1

[checkpoint]
every_updates = 10
"#
    );
    write_tiny_config(dir, run, &head, "[32, 32]")
}

/// A key pair made by the real CLI (`roverfly-learner --keygen`); returns the secret key's
/// path and the public key.
fn keygen(dir: &Path) -> (PathBuf, String) {
    let keys = dir.join("keys");
    let out = std::process::Command::new(bin("roverfly-learner"))
        .arg("--keygen")
        .arg(&keys)
        .output()
        .expect("run keygen");
    assert!(out.status.success(), "keygen: {out:?}");
    let public = std::fs::read_to_string(keys.join(auth::PUBLIC_KEY_FILE)).expect("learner.pub");
    (keys.join(auth::SECRET_KEY_FILE), public.trim().to_owned())
}

struct Cluster {
    dir: PathBuf,
    ep: String,
    prefix: String,
    run: String,
    runs: PathBuf,
    peer: bool,
    extra_connect: Vec<String>,
    _router: Option<Proc>,
    learner: Proc,
    actors: Vec<Proc>,
    actor_sets: Vec<String>,
}

impl Cluster {
    /// A router, a learner with `learner_sets` and one actor with `actor_sets`.
    fn start(name: &str, learner_sets: &[String], actor_sets: &[String]) -> Cluster {
        Self::start_in(name, false, learner_sets, actor_sets, &[])
    }

    /// The same in peer mode (`peer`: no router; the learner listens, everyone connects to it)
    /// or through a router (client mode).
    fn start_in(
        name: &str,
        peer: bool,
        learner_sets: &[String],
        actor_sets: &[String],
        actor_extra_connect: &[String],
    ) -> Cluster {
        let dir = scratch(name);
        let port = free_port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let prefix = unique_prefix(name);
        let run = "atk".to_owned();
        let router = (!peer).then(|| router(&dir, port));
        let net: Vec<String> = if peer {
            vec!["--listen".to_owned(), ep.clone()]
        } else {
            vec![
                "--mode".to_owned(),
                "client".to_owned(),
                "--connect".to_owned(),
                ep.clone(),
            ]
        };
        let config = write_config(&dir, &run, 1);
        let runs = dir.join("runs");
        let mut args = vec![
            "--config".to_owned(),
            config.display().to_string(),
            "--runs-dir".to_owned(),
            runs.display().to_string(),
            "--quiet".to_owned(),
            "--set".to_owned(),
            format!("net.prefix=\"{prefix}\""),
        ];
        args.extend(net);
        for s in learner_sets {
            args.extend(["--set".to_owned(), s.clone()]);
        }
        let learner = Proc::start("learner", &dir, &bin("roverfly-learner"), &args);
        let mut c = Cluster {
            dir,
            ep,
            prefix,
            run,
            runs,
            peer,
            extra_connect: actor_extra_connect.to_vec(),
            _router: router,
            learner,
            actors: Vec::new(),
            actor_sets: actor_sets.to_vec(),
        };
        c.add_actor(0);
        c
    }

    fn add_actor(&mut self, id: u32) {
        let mut args = vec![
            "run".to_owned(),
            "--run".to_owned(),
            self.run.clone(),
            "--id".to_owned(),
            id.to_string(),
            "--report-every".to_owned(),
            "0.3".to_owned(),
            "--wait".to_owned(),
            "60".to_owned(),
            "--connect".to_owned(),
            self.ep.clone(),
            "--set".to_owned(),
            format!("net.prefix=\"{}\"", self.prefix),
        ];
        if !self.peer {
            args.extend(["--mode".to_owned(), "client".to_owned()]);
        }
        for e in &self.extra_connect {
            args.extend(["--connect".to_owned(), e.clone()]);
        }
        for s in &self.actor_sets {
            args.extend(["--set".to_owned(), s.clone()]);
        }
        let p = Proc::start(
            &format!("actor{id}"),
            &self.dir,
            &bin("roverfly-actor"),
            &args,
        );
        self.actors.push(p);
    }

    fn run_dir(&self) -> PathBuf {
        self.runs.join(&self.run)
    }
}

fn wait_actor_version(p: &Proc, at_least: u64) -> u64 {
    roverfly_tests::wait_actor_version(p, at_least, T)
}

/// One real weights message of the run: (header, snapshot).
fn capture_weights(obs: &Observer) -> (WeightsHeader, PolicySnapshot) {
    let sub = obs
        .session
        .declare_subscriber(obs.keys.weights())
        .wait()
        .expect("subscribe to weights");
    let s = sub
        .recv_timeout(T)
        .expect("weights subscription")
        .expect("a weights message within a minute");
    let att = s.attachment().expect("weights header").to_bytes();
    let h = wire::decode_weights_header(&att, "atk").expect("the learner's header");
    let snap = PolicySnapshot::from_bytes(&s.payload().to_bytes()).expect("the learner's snapshot");
    (h, snap)
}

/// Publishes `snap` as weights with a header claiming `learner` and the snapshot's version,
/// with a correct payload hash and the given signature.
fn put_weights(obs: &Observer, snap: &PolicySnapshot, learner: u64, signature: Option<Vec<u8>>) {
    put_weights_on((&obs.session, &obs.keys), snap, learner, signature);
}

/// [`put_weights`] from any session.
fn put_weights_on(
    (session, keys): (&zenoh::Session, &wire::Keys),
    snap: &PolicySnapshot,
    learner: u64,
    signature: Option<Vec<u8>>,
) {
    let payload = snap.to_bytes().expect("encode snapshot");
    let h = WeightsHeader {
        run: "atk".to_owned(),
        learner,
        version: snap.version,
        payload_sha256: auth::sha256(&payload),
        signature,
    };
    let att = wire::encode_weights_header(&h).expect("encode header");
    session
        .put(keys.weights(), payload)
        .attachment(att)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .expect("publish forged weights");
}

/// Publishes `snap` signed by `key` (not the run's) as learner incarnation `learner`.
fn put_signed_by(
    on: (&zenoh::Session, &wire::Keys),
    key: &LearnerKey,
    snap: &PolicySnapshot,
    learner: u64,
) {
    let payload = snap.to_bytes().expect("encode");
    let sig = key.sign_weights("atk", learner, snap.version, &auth::sha256(&payload));
    put_weights_on(on, snap, learner, Some(sig.to_vec()));
}

/// A snapshot with zero weights and log-std −20 (a policy that would fly nothing).
fn zeroed(snap: &PolicySnapshot, version: u64) -> PolicySnapshot {
    let mut z = snap.clone();
    z.version = version;
    for (name, _, data) in &mut z.params {
        let v = if name.ends_with("log_std") {
            -20.0
        } else {
            0.0
        };
        data.iter_mut().for_each(|x| *x = v);
    }
    z
}

/// A well-formed snapshot for another observation layout (history 2 instead of the run's).
fn other_layout(snap: &PolicySnapshot, version: u64) -> PolicySnapshot {
    let layout = ObsLayout::new(2, snap.layout.preview, snap.layout.action_dim);
    let (net, _) = roverfly_common::policy::ActorCritic::init(&snap.policy, &layout, 3)
        .expect("init another network");
    let norm = roverfly_common::policy::Normalizer::new(layout.dim, 10.0);
    PolicySnapshot::capture(&net, &layout, &norm, version, "forged").expect("capture")
}

fn wait_for_log(p: &Proc, needle: &str) {
    let deadline = Instant::now() + T;
    while !p.output().contains(needle) {
        assert!(
            Instant::now() < deadline,
            "{} never logged `{needle}`:\n{}",
            p.name,
            p.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Signed weights and run info: forged weights (unsigned, signed by another key, a version
/// 1000 ahead under the real learner's incarnation, another layout) are refused by every actor;
/// a garbage run-info responder and a `weights/latest` responder that never answers neither
/// stop a joining actor nor slow training; 1000 fake liveliness tokens do not count as
/// actors. Training goes on throughout, on the learner's own weights.
#[test]
fn a_signed_cluster_refuses_forged_weights_and_survives_hostile_responders() {
    let keydir = scratch("attack-keys");
    let (secret, public) = keygen(&keydir);
    let mut c = Cluster::start(
        "attack-signed",
        &[
            format!("net.signing_key=\"{}\"", secret.display()),
            format!("net.learner_key=\"{public}\""),
        ],
        &[format!("net.learner_key=\"{public}\"")],
    );
    let mut obs = Observer::new(&c.ep, true, &c.prefix, &c.run);
    let (v0, _) = obs.wait_until("training starts", T, |v, _| v >= 3);
    wait_actor_version(&c.actors[0], v0);
    let (h, snap) = capture_weights(&obs);
    assert!(h.signature.is_some(), "the learner signs its weights");

    // Hostile responders, in place before a second actor joins.
    let held_queries: Arc<Mutex<Vec<zenoh::query::Query>>> = Arc::default();
    let _silent = {
        let held = Arc::clone(&held_queries);
        obs.session
            .declare_queryable(obs.keys.weights_latest())
            .callback(move |q| {
                if let Ok(mut g) = held.lock() {
                    g.push(q);
                }
            })
            .wait()
            .expect("silent queryable")
    };
    let _garbage_info = {
        let key = obs.keys.info();
        obs.session
            .declare_queryable(obs.keys.info())
            .callback(move |q| {
                let _ = q
                    .reply(key.clone(), b"{\"run\": 12, garbage".to_vec())
                    .wait();
            })
            .wait()
            .expect("garbage info queryable")
    };
    let mut tokens = Vec::new();
    for i in 0..1000u64 {
        tokens.push(
            obs.session
                .liveliness()
                .declare_token(format!("{}/alive/actor/{}/{i}", obs.keys.base(), 500 + i))
                .wait()
                .expect("fake token"),
        );
    }

    // Forged weights: unsigned with the real incarnation and version + 1000; signed by
    // another key; another layout.
    // The actors' subscription is a ring of one, and the learner publishes a version every few
    // milliseconds: a forgery is seen only if actor 0 looks before the next message arrives.
    // So each is sent until actor 0 has logged a refusal of it (one logged refusal each stays
    // within an actor's 10 logged refusals).
    let intruder = LearnerKey::from_bytes(&[0x42; 32]);
    let forge_until_refused = |what: &str, needle: &str, put: &dyn Fn()| {
        let before = c.actors[0].output().matches(needle).count();
        for _ in 0..50 {
            put();
            std::thread::sleep(Duration::from_millis(100));
            if c.actors[0].output().matches(needle).count() > before {
                return;
            }
        }
        panic!("actor 0 never refused {what}:\n{}", c.actors[0].output());
    };
    let unsigned = "refused a weights message (unsigned)";
    forge_until_refused("an unsigned v+1000", unsigned, &|| {
        put_weights(&obs, &zeroed(&snap, h.version + 1000), h.learner, None);
    });
    forge_until_refused(
        "a snapshot signed by another key",
        "refused a weights message (bad_signature)",
        &|| {
            put_signed_by(
                (&obs.session, &obs.keys),
                &intruder,
                &zeroed(&snap, h.version + 1001),
                h.learner + 1,
            );
        },
    );
    forge_until_refused("an unsigned other layout", unsigned, &|| {
        put_weights(
            &obs,
            &other_layout(&snap, h.version + 1002),
            h.learner,
            None,
        );
    });
    c.add_actor(1);

    // Training goes on at a normal pace on the learner's own weights, with both actors.
    let t_attack = Instant::now();
    let (v1, _) = obs.wait_until("training after the attacks", T, |v, _| v >= v0 + 40);
    let pace = t_attack.elapsed();
    wait_actor_version(&c.actors[0], v1);
    wait_actor_version(&c.actors[1], v1);
    let a0 = c.actors[0].output();
    assert!(a0.contains("refused a weights message (unsigned)"), "{a0}");
    assert!(
        a0.contains("refused a weights message (bad_signature)"),
        "{a0}"
    );
    assert!(
        actor_version(&c.actors[0]).is_some_and(|v| v < h.version + 1000),
        "the actor flew a forged version:\n{a0}"
    );
    // The refusals are counted in the actor's progress line, not only in its first warnings.
    let refused = a0
        .lines()
        .rev()
        .find_map(|l| {
            l.split(", ")
                .last()?
                .strip_suffix(" weights message(s) refused")
        })
        .and_then(|n| n.trim().parse::<u64>().ok());
    assert!(
        refused.is_some_and(|n| n >= 2),
        "refusals not reported ({refused:?}):\n{a0}"
    );
    eprintln!("40 updates in {pace:?} with a silent weights/latest responder");
    assert!(
        pace < Duration::from_secs(30),
        "40 updates took {pace:?}: the silent responder held the actors back"
    );
    // A liveliness token alone is not an actor.
    let run_dir = c.run_dir();
    let deadline = Instant::now() + T;
    loop {
        let tokens_seen = last_metric(&run_dir, "charts/actor_tokens").unwrap_or(0.0);
        let actors = last_metric(&run_dir, "charts/actors").unwrap_or(0.0);
        if tokens_seen >= 1000.0 {
            assert!(
                actors <= 2.0,
                "charts/actors {actors} with 1000 fake tokens"
            );
            break;
        }
        assert!(
            Instant::now() < deadline,
            "charts/actor_tokens {tokens_seen}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let kl = last_metric(&run_dir, "losses/approx_kl").unwrap_or(f64::NAN);
    assert!(
        kl < 0.5,
        "approx_kl {kl}: the learner trained on a forged policy's data"
    );
    drop(tokens);
    c.learner.signal("INT");
    assert!(c.learner.wait_exit(T), "{}", c.learner.output());
}

/// Without keys (one host, tests): an unusable snapshot is a counted refusal and the actor
/// keeps flying its policy; a garbage run-info reply does not stop a joining actor; and when
/// forged weights make every chunk unusable, the learner says so in its log and metrics.
#[test]
fn an_unsigned_cluster_survives_unusable_messages_and_reports_refusing_everything() {
    let mut c = Cluster::start("attack-unsigned", &[], &[]);
    let mut obs = Observer::new(&c.ep, true, &c.prefix, &c.run);
    let (v0, _) = obs.wait_until("training starts", T, |v, _| v >= 3);
    wait_actor_version(&c.actors[0], v0);
    assert!(c
        .learner
        .output()
        .contains("net.signing_key is not set: weights and run info go out unsigned"));
    assert!(c.actors[0]
        .output()
        .contains("net.learner_key is not set: weights and run info are not authenticated"));
    let (h, snap) = capture_weights(&obs);
    assert!(h.signature.is_none());

    // Another layout, under the real learner's incarnation: refused, not fatal. Far ahead of
    // the learner's versions: an actor ignores a version no newer than the one it holds before
    // any other check, and this learner can publish hundreds of versions a second.
    for _ in 0..3 {
        put_weights(
            &obs,
            &other_layout(&snap, h.version + 1_000_000),
            h.learner,
            None,
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    wait_for_log(&c.actors[0], "refused a weights message (shape)");
    // A garbage run-info responder; an actor joining now still finds the learner.
    let _garbage_info = {
        let key = obs.keys.info();
        obs.session
            .declare_queryable(obs.keys.info())
            .callback(move |q| {
                let _ = q.reply(key.clone(), vec![0xffu8; 100]).wait();
            })
            .wait()
            .expect("garbage info queryable")
    };
    c.add_actor(1);
    let (v1, _) = obs.wait_until("training goes on", T, |v, _| v >= v0 + 10);
    wait_actor_version(&c.actors[0], v1);
    wait_actor_version(&c.actors[1], v1);

    // Unsigned, a version far ahead under the real incarnation is flown (nothing tells it
    // from the learner's own); every chunk is then from the "future". The learner says so.
    let skip = c.learner.output().len();
    let mut ahead = snap.clone();
    ahead.version = h.version + 100_000;
    for _ in 0..3 {
        put_weights(&obs, &ahead, h.learner, None);
        std::thread::sleep(Duration::from_millis(200));
    }
    c.learner.wait_for(
        "has refused every one of the",
        skip,
        Duration::from_secs(30),
    );
    let deadline = Instant::now() + T;
    while last_metric(&c.run_dir(), "health/refusing_all_seconds").is_none() {
        assert!(
            Instant::now() < deadline,
            "no health/refusing_all_seconds metric"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    for a in &mut c.actors {
        assert!(
            a.output().contains("policy v"),
            "{} stopped:\n{}",
            a.name,
            a.output()
        );
    }
    c.learner.signal("INT");
    assert!(c.learner.wait_exit(T), "{}", c.learner.output());
}

/// Peer mode, no router to enforce anything: a hostile peer that the actor is connected to
/// (here: one more endpoint in the actor's `net.connect`) publishes well-formed forged
/// weights (unsigned, or signed by another key) straight to it, and the actor refuses them by
/// signature; training goes on.
#[test]
fn in_peer_mode_forged_weights_are_refused_by_signature() {
    let keydir = scratch("attack-peer-keys");
    let (secret, public) = keygen(&keydir);
    let hostile = format!("tcp/127.0.0.1:{}", free_port());
    let mut c = Cluster::start_in(
        "attack-peer",
        true,
        &[format!("net.signing_key=\"{}\"", secret.display())],
        &[format!("net.learner_key=\"{public}\"")],
        std::slice::from_ref(&hostile),
    );
    // The hostile peer, listening where the actor also connects (it keeps retrying).
    let hostile_net = roverfly_common::net::NetConfig {
        listen: vec![hostile.clone()],
        prefix: c.prefix.clone(),
        ..Default::default()
    };
    let h_session = hostile_net
        .open(roverfly_common::net::Role::Learner)
        .expect("hostile peer");
    let h_keys = hostile_net.keys(&c.run).expect("keys");
    let mut obs = Observer::new(&c.ep, false, &c.prefix, &c.run);
    let (v0, _) = obs.wait_until("training starts", T, |v, _| v >= 3);
    wait_actor_version(&c.actors[0], v0);
    let (h, snap) = capture_weights(&obs);
    let intruder = LearnerKey::from_bytes(&[0x24; 32]);
    // Until both kinds were seen and refused: the actor connects to the hostile peer on its
    // retry schedule, which under load can take a while.
    let deadline = Instant::now() + T;
    loop {
        let out = c.actors[0].output();
        if out.contains("refused a weights message (unsigned)")
            && out.contains("refused a weights message (bad_signature)")
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the hostile peer never reached the actor:\n{out}"
        );
        let hostile_obs = (&h_session, &h_keys);
        put_weights_on(
            hostile_obs,
            &zeroed(&snap, h.version + 500),
            h.learner,
            None,
        );
        // Apart, so that the second does not replace the first in the actor's ring of one.
        std::thread::sleep(Duration::from_millis(100));
        put_signed_by(
            hostile_obs,
            &intruder,
            &zeroed(&snap, h.version + 501),
            h.learner,
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (v1, _) = obs.wait_until("training goes on", T, |v, _| v >= v0 + 20);
    wait_actor_version(&c.actors[0], v1);
    let a0 = c.actors[0].output();
    assert!(a0.contains("refused a weights message (unsigned)"), "{a0}");
    assert!(
        a0.contains("refused a weights message (bad_signature)"),
        "{a0}"
    );
    assert!(
        actor_version(&c.actors[0]).is_some_and(|v| v < h.version + 500),
        "the actor flew a forged version:\n{a0}"
    );
    c.learner.signal("INT");
    assert!(c.learner.wait_exit(T), "{}", c.learner.output());
}
