//! The secured deployment with real processes: certificates from `deploy/make-certs.sh`, a
//! real `zenohd` configured by `deploy/router-config.py` (mutual TLS only, access control by
//! certificate common name, default deny), a learner and an actor with their certificates and
//! the learner's signing key. Then, from this test process, a host without a certificate, a
//! host with a certificate of another authority, a host with another actor's certificate and
//! an evaluator's certificate try what they may not; each refusal is asserted from the
//! learner's counters and the actor's log, with a permitted message of the same kind as the
//! control that shows the refusal is the router's.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use roverfly_common::net::{Mode, NetConfig, TlsConfig};
use roverfly_tests::{
    bin, free_port, last_metric, root, scratch, unique_prefix, write_tiny_config, Observer, Proc,
};
use zenoh::Wait as _;

const T: Duration = Duration::from_secs(60);

fn sh(cmd: &mut Command) {
    let out = cmd.output().expect("run a deploy script");
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn tls(pki: &Path, name: &str) -> TlsConfig {
    TlsConfig {
        ca: pki.join("ca.pem"),
        certificate: pki.join(format!("{name}.pem")),
        private_key: pki.join(format!("{name}.key")),
    }
}

fn tls_sets(pki: &Path, name: &str) -> Vec<String> {
    let t = tls(pki, name);
    [
        ("ca", t.ca),
        ("certificate", t.certificate),
        ("private_key", t.private_key),
    ]
    .into_iter()
    .flat_map(|(k, p)| {
        [
            "--set".to_owned(),
            format!("net.tls.{k}=\"{}\"", p.display()),
        ]
    })
    .collect()
}

fn client(ep: &str, prefix: &str, tls: Option<TlsConfig>) -> NetConfig {
    NetConfig {
        mode: Mode::Client,
        connect: vec![ep.to_owned()],
        prefix: prefix.to_owned(),
        tls,
        ..NetConfig::default()
    }
}

fn config(dir: &Path, run: &str) -> PathBuf {
    let head = r#"seed = 17

[rollout]
num_envs = 8
actors = 1
steps_per_env = 16
max_policy_lag = 1
synchronous = true

[ppo]
epochs = 1
minibatch_size = 128
threads = 1
"#;
    write_tiny_config(dir, run, head, "[32, 32]")
}

/// The learner's `wire/rejected_bad_magic` (what the garbage below is refused as: nothing
/// else in this run makes it) and `wire/received_messages` so far.
fn learner_counts(run_dir: &Path) -> (f64, f64) {
    (
        last_metric(run_dir, "wire/rejected_bad_magic").unwrap_or(0.0),
        last_metric(run_dir, "wire/received_messages").unwrap_or(0.0),
    )
}

/// Waits until `cond` holds on the learner's metrics.
fn wait_metrics(run_dir: &Path, what: &str, mut cond: impl FnMut(f64, f64) -> bool) {
    let deadline = Instant::now() + T;
    loop {
        let (r, n) = learner_counts(run_dir);
        if cond(r, n) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: rejected {r}, received {n}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn put(session: &zenoh::Session, key: String, payload: Vec<u8>) {
    // A put the router refuses is not an error on the sending side: it just goes nowhere.
    let _ = session
        .put(key, payload)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait();
}

/// Replies that carry data (a query that times out ends with an error reply).
fn ok_replies(replies: &zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>) -> usize {
    let mut n = 0;
    while let Ok(r) = replies.recv() {
        n += usize::from(r.result().is_ok());
    }
    n
}

/// Whether a session opened with `net` gets an answer to the run-info query within a few
/// seconds (a session that cannot even finish opening does not).
fn reaches_run_info(net: NetConfig, run: &str) -> bool {
    let (tx, rx) = std::sync::mpsc::channel();
    let run = run.to_owned();
    std::thread::spawn(move || {
        let answered = net.open(roverfly_common::net::Role::Actor).is_ok_and(|s| {
            std::thread::sleep(Duration::from_secs(2));
            s.get(net.keys(&run).expect("keys").info())
                .timeout(Duration::from_secs(2))
                .wait()
                .is_ok_and(|r| ok_replies(&r) > 0)
        });
        let _ = tx.send(answered);
    });
    rx.recv_timeout(Duration::from_secs(10)).unwrap_or(false)
}

#[test]
fn mutual_tls_and_access_control_let_each_role_do_only_its_part() {
    let dir = scratch("secure");
    let pki = dir.join("pki");
    let deploy = root().join("deploy");
    sh(Command::new("bash")
        .arg(deploy.join("make-certs.sh"))
        .arg(&pki)
        .arg("127.0.0.1")
        .args(["learner", "actor-0", "actor-1", "eval-lab"]));
    // Another authority's "learner" and "actor-0": well-formed, and worth nothing here.
    let rogue = dir.join("rogue");
    sh(Command::new("bash")
        .arg(deploy.join("make-certs.sh"))
        .arg(&rogue)
        .arg("127.0.0.1")
        .args(["learner"]));
    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let prefix = unique_prefix("secure");
    let run = "sec";
    let cluster = dir.join("cluster.toml");
    std::fs::write(
        &cluster,
        format!(
            "prefix = \"{prefix}\"\nrun = \"{run}\"\nlisten = \"{ep}\"\nca = \"{}\"\n\
             certificate = \"{}\"\nprivate_key = \"{}\"\nactors = [0, 1]\nevaluators = [\"lab\"]\n\
             lease_ms = 3000\n",
            pki.join("ca.pem").display(),
            pki.join("router.pem").display(),
            pki.join("router.key").display()
        ),
    )
    .expect("cluster.toml");
    let out = Command::new("python3")
        .arg(deploy.join("router-config.py"))
        .arg(&cluster)
        .output()
        .expect("router-config.py");
    assert!(out.status.success(), "{out:?}");
    let router_cfg = dir.join("zenohd.json5");
    std::fs::write(&router_cfg, &out.stdout).expect("router config");
    let _router = Proc::start(
        "zenohd",
        &dir,
        &roverfly_tests::zenohd(),
        &["-c".to_owned(), router_cfg.display().to_string()],
    );
    let keys_dir = dir.join("keys");
    let kg = Command::new(bin("roverfly-learner"))
        .arg("--keygen")
        .arg(&keys_dir)
        .output()
        .expect("keygen");
    assert!(kg.status.success(), "{kg:?}");
    let public = std::fs::read_to_string(keys_dir.join("learner.pub")).expect("pub");
    let public = public.trim();

    let runs = dir.join("runs");
    let mut largs = vec![
        "--config".to_owned(),
        config(&dir, run).display().to_string(),
        "--runs-dir".to_owned(),
        runs.display().to_string(),
        "--quiet".to_owned(),
        "--mode".to_owned(),
        "client".to_owned(),
        "--connect".to_owned(),
        ep.clone(),
        "--set".to_owned(),
        format!("net.prefix=\"{prefix}\""),
        // A 3 s lease: the whole suite loads the 2 cores, and a link that flaps under load is
        // not what this test is about.
        "--set".to_owned(),
        "net.lease_ms=3000".to_owned(),
        "--set".to_owned(),
        format!(
            "net.signing_key=\"{}\"",
            keys_dir.join("learner.key").display()
        ),
    ];
    largs.extend(tls_sets(&pki, "learner"));
    let mut learner = Proc::start("learner", &dir, &bin("roverfly-learner"), &largs);
    let mut aargs = vec![
        "run".to_owned(),
        "--run".to_owned(),
        run.to_owned(),
        "--id".to_owned(),
        "0".to_owned(),
        "--report-every".to_owned(),
        "0.3".to_owned(),
        "--wait".to_owned(),
        "60".to_owned(),
        "--mode".to_owned(),
        "client".to_owned(),
        "--connect".to_owned(),
        ep.clone(),
        "--set".to_owned(),
        format!("net.prefix=\"{prefix}\""),
        "--set".to_owned(),
        "net.lease_ms=3000".to_owned(),
        "--set".to_owned(),
        format!("net.learner_key=\"{public}\""),
    ];
    aargs.extend(tls_sets(&pki, "actor-0"));
    let actor = Proc::start("actor0", &dir, &bin("roverfly-actor"), &aargs);

    // The evaluator's certificate follows the run: its progress records arrive.
    let mut eval = Observer::with_net(&client(&ep, &prefix, Some(tls(&pki, "eval-lab"))), run);
    let (v0, _) = eval.wait_until("the secured cluster trains", T, |v, _| v >= 5);
    eprintln!("secured cluster at v{v0}");
    assert!(
        !learner.output().contains("plain TCP"),
        "{}",
        learner.output()
    );
    let run_dir = runs.join(run);
    wait_metrics(&run_dir, "the learner's counters", |_, n| n > 0.0);

    // No certificate, and a certificate of another authority: no connection at all, so no
    // run info either.
    for (name, net) in [
        (
            "no certificate",
            NetConfig {
                tls: None,
                connect: vec![format!("tcp/127.0.0.1:{port}")],
                ..client(&ep, &prefix, None)
            },
        ),
        (
            "another authority",
            client(&ep, &prefix, Some(tls(&rogue, "learner"))),
        ),
    ] {
        assert!(
            !reaches_run_info(net, run),
            "a host with {name} reached the learner's run info"
        );
    }

    // Actor 1's certificate: its own trajectory key reaches the learner (the control), actor
    // 0's key and the weights do not.
    let intruder = client(&ep, &prefix, Some(tls(&pki, "actor-1")));
    let s1 = intruder
        .open(roverfly_common::net::Role::Actor)
        .expect("open");
    let k = intruder.keys(run).expect("keys");
    std::thread::sleep(Duration::from_secs(1));
    // The control: garbage on its own key reaches the learner (and is refused by it). Put
    // again until it counts: a new client sends nothing until the router has told it of the
    // learner's `traj/*` subscriber, which also covers `traj/0` below.
    let (r0, _) = learner_counts(&run_dir);
    let deadline = Instant::now() + T;
    while learner_counts(&run_dir).0 < r0 + 1.0 {
        assert!(
            Instant::now() < deadline,
            "actor 1's own key is not open to it: {:?}",
            learner_counts(&run_dir)
        );
        put(&s1, k.traj(1), b"garbage on its own key".to_vec());
        std::thread::sleep(Duration::from_millis(500));
    }
    let (r1, _) = learner_counts(&run_dir);
    for _ in 0..5 {
        put(&s1, k.traj(0), b"garbage on actor 0's key".to_vec());
        put(&s1, k.weights(), b"forged weights".to_vec());
        put(&s1, k.stats_learner(), b"{\"version\": 999999}".to_vec());
    }
    // The evaluator may not publish at all.
    for _ in 0..5 {
        put(
            &eval.session,
            k.traj(0),
            b"garbage from the evaluator".to_vec(),
        );
        put(&eval.session, k.weights(), b"forged weights".to_vec());
    }
    // Actor 1's certificate may not answer for the learner (run info, latest weights) nor
    // claim the learner's or another actor's liveliness.
    // Declared anyway: the router decides what reaches them.
    let fake_responders: Vec<_> = [k.info(), k.weights_latest()]
        .into_iter()
        .map(|key| {
            s1.declare_queryable(key)
                .callback(|q| {
                    let _ = q.reply(q.key_expr().clone(), b"forged".to_vec()).wait();
                })
                .wait()
                .expect("declare a queryable")
        })
        .collect();
    let fake_learner = s1
        .liveliness()
        .declare_token(k.alive_learner())
        .wait()
        .expect("declare");
    let fake_actor0 = s1
        .liveliness()
        .declare_token(k.alive_actor(0, 1))
        .wait()
        .expect("declare");
    std::thread::sleep(Duration::from_secs(2));
    for key in [k.info(), k.weights_latest()] {
        let replies = eval
            .session
            .get(key.clone())
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(2))
            .wait()
            .expect("get");
        let mut from_learner = 0;
        while let Ok(r) = replies.recv() {
            if let Ok(sample) = r.result() {
                let body = sample.payload().to_bytes();
                assert!(
                    !body.starts_with(b"forged"),
                    "actor 1 answered `{key}` for the learner"
                );
                from_learner += 1;
            }
        }
        assert_eq!(from_learner, 1, "`{key}`: only the learner answers");
    }
    // The learner counts the actor tokens it sees: still actor 0's alone (a forged token of
    // actor 0 would make two). The forged learner token is refused by the same rules, but no
    // role here may observe learner tokens, so nothing checks it.
    let (v_tokens, _) = eval.wait_until("updates after the forged tokens", T, |v, _| v >= v0 + 10);
    let tokens = last_metric(&run_dir, "charts/actor_tokens");
    assert_eq!(
        tokens,
        Some(1.0),
        "actor 1's forged liveliness reached the learner (v{v_tokens})"
    );
    drop((fake_responders, fake_learner, fake_actor0));

    let (v1, _) = eval.wait_until("training goes on", T, |v, _| v >= v0 + 20);
    let (r2, _) = learner_counts(&run_dir);
    assert_eq!(
        r2, r1,
        "messages on actor 0's key from actor 1 or the evaluator reached the learner"
    );
    assert!(
        !actor.output().contains("refused a weights message"),
        "forged weights reached the actor (the router should have refused them):\n{}",
        actor.output()
    );
    assert!(
        eval.last.as_deref().is_some_and(|l| !l.contains("999999")),
        "a forged progress record reached the evaluator"
    );
    // The admin space is closed to clients.
    // The admin space of other processes is closed to clients (a session's own admin space
    // answers it locally, which is not asked here).
    let admin = eval
        .session
        .get("@/**")
        .allowed_destination(zenoh::sample::Locality::Remote)
        .timeout(Duration::from_secs(2))
        .wait()
        .expect("admin get");
    let mut answered = Vec::new();
    while let Ok(r) = admin.recv() {
        if let Ok(s) = r.result() {
            answered.push(s.key_expr().to_string());
        }
    }
    assert!(
        answered.is_empty(),
        "the admin space answered a client: {answered:?}"
    );
    eprintln!("secured cluster at v{v1} after the attempts");
    learner.signal("INT");
    assert!(learner.wait_exit(T), "{}", learner.output());
}
