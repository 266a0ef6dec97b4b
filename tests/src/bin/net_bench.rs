//! Zenoh transport figures for BENCHMARKS.md, over real sessions on TCP loopback (peer mode, one
//! listening, one connecting, as learner and actor do), through the project's own transport
//! types: weight broadcast latency (publish, including the safetensors encode, to the decoded
//! snapshot in the subscriber's hands) for the default network and a ~4 MiB one, and
//! trajectory throughput (encode, put, receive, decode and validate) for default-size chunks.
//!
//! `cargo run --release -p roverfly-tests --bin net-bench`

use std::sync::Arc;
use std::time::{Duration, Instant};

use roverfly_common::env::ObsLayout;
use roverfly_common::net::{self, Mode, NetConfig, Role, ZenohChunkSink, ZenohWeights};
use roverfly_common::policy::{ActorCritic, Normalizer, PolicyConfig, PolicySnapshot};
use roverfly_common::transport::{ChunkSink, ChunkSource, WeightSink, WeightSource};
use roverfly_common::wire::{RunInfo, TrajectoryChunk};

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let base = NetConfig {
        prefix: format!("rvbench/{}", std::process::id()),
        ..NetConfig::default()
    };
    let learner_cfg = NetConfig {
        listen: vec![ep.clone()],
        ..base.clone()
    };
    let actor_cfg = NetConfig {
        mode: Mode::Peer,
        connect: vec![ep],
        ..base
    };
    let layout = ObsLayout::new(5, 10, 4);
    let info = RunInfo {
        run: "bench".to_owned(),
        env_toml: String::new(),
        num_envs: 32,
        steps_per_env: 64,
        synchronous: true,
        max_policy_lag: 1,
        seed: 1,
        config_hash: "bench".to_owned(),
        learner: 1,
        policy: PolicyConfig::default(),
    };
    let ls = learner_cfg.open(Role::Learner)?;
    let (mut source, mut board) = net::learner_link(&ls, &learner_cfg, &info, 1)?;
    let as_ = actor_cfg.open(Role::Actor)?;
    let keys = actor_cfg.keys("bench")?;
    let mut weights = ZenohWeights::new(&as_, &actor_cfg, &keys, "bench")?;
    let mut sink = ZenohChunkSink::new(&as_, &keys, "bench", 0)?;
    std::thread::sleep(Duration::from_millis(500));

    // What authenticating a snapshot costs: SHA-256 of the payload and the Ed25519 signature
    // (learner), the same hash and the verification (actor).
    {
        let key = roverfly_common::auth::LearnerKey::from_bytes(&[5; 32]);
        let public = key.public();
        let (net, _) = ActorCritic::init(&PolicyConfig::default(), &layout, 1)?;
        let snap =
            PolicySnapshot::capture(&net, &layout, &Normalizer::new(layout.dim, 10.0), 1, "b")?;
        let bytes = snap.to_bytes()?;
        let n = 50;
        let t = Instant::now();
        let mut sig = [0u8; 64];
        for v in 0..n {
            let h = roverfly_common::auth::sha256(&bytes);
            sig = key.sign_weights("bench", 1, v, &h);
        }
        let sign_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let t = Instant::now();
        for _ in 0..n {
            let h = roverfly_common::auth::sha256(&bytes);
            let _ = public.verify_weights("bench", 1, n - 1, &h, Some(&sig));
        }
        let verify_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        println!(
            "authentication of a {:.2} MB snapshot: hash + sign {sign_ms:.2} ms, hash + verify {verify_ms:.2} ms",
            bytes.len() as f64 / 1e6
        );
    }
    println!("weight broadcast, publish → decoded snapshot in the subscriber (100 versions, 30 ms apart)");
    let big = PolicyConfig {
        actor_hidden: vec![640, 640],
        critic_hidden: vec![640, 640],
        ..PolicyConfig::default()
    };
    let mut version = 0u64;
    for (name, cfg) in [
        ("default network", PolicyConfig::default()),
        ("large network", big),
    ] {
        let (net, _) = ActorCritic::init(&cfg, &layout, 3)?;
        let norm = Normalizer::new(layout.dim, 10.0);
        let mut snap = PolicySnapshot::capture(&net, &layout, &norm, 0, "bench")?;
        let bytes = snap.to_bytes()?.len();
        let mut lat = Vec::new();
        for _ in 0..100 {
            version += 1;
            snap.version = version;
            let s = Arc::new(snap.clone());
            let t0 = Instant::now();
            board.publish(s)?;
            let got = weights
                .wait_newer(Some(version - 1), Duration::from_secs(5))
                .ok_or("no weights within 5 s")?;
            assert_eq!(got.version, version);
            lat.push(t0.elapsed().as_secs_f64() * 1e3);
            std::thread::sleep(Duration::from_millis(30));
        }
        println!(
            "  {name}: {:.2} MB safetensors: p50 {:.2} ms, p99 {:.2} ms",
            bytes as f64 / 1e6,
            pct(&mut lat, 0.5),
            pct(&mut lat, 0.99)
        );
    }

    let (n, steps, d, a) = (32usize, 64usize, layout.dim, layout.action_dim);
    let k = n * steps;
    let chunk = TrajectoryChunk {
        actor: 0,
        incarnation: 1,
        policy_version: 0,
        num_envs: n,
        steps,
        obs_dim: d,
        action_dim: a,
        obs: (0..k * d).map(|i| (i % 97) as f32 * 0.01).collect(),
        actions: vec![0.1; k * a],
        log_probs: vec![-1.0; k],
        values: vec![0.5; k],
        rewards: vec![0.2; k],
        terminated: vec![false; k],
        truncated: vec![false; k],
        truncation_values: vec![0.0; k],
        last_values: vec![0.0; n],
        episodes: Vec::new(),
    };
    let total = 200;
    let t0 = Instant::now();
    let recv = std::thread::scope(|s| -> Result<usize, String> {
        let h = s.spawn(move || -> Result<usize, String> {
            let mut got = 0;
            while got < total {
                match source.recv(Duration::from_secs(10)) {
                    Ok(Some(_)) => got += 1,
                    Ok(None) => return Err(format!("only {got} of {total} chunks arrived")),
                    Err(e) => return Err(e.to_string()),
                }
            }
            Ok(got)
        });
        for _ in 0..total {
            sink.send(chunk.clone()).map_err(|e| e.to_string())?;
        }
        h.join().map_err(|_| "receiver panicked".to_owned())?
    })?;
    let secs = t0.elapsed().as_secs_f64();
    let mb = sink.bytes_sent as f64 / 1e6;
    println!(
        "trajectory chunks of {n} envs × {steps} steps × {d} obs ({:.2} MB each): {recv} in {secs:.2} s, \
         {:.0} MB/s, {:.0} chunks/s, {:.0} env steps/s",
        mb / total as f64,
        mb / secs,
        total as f64 / secs,
        (total * k) as f64 / secs
    );
    Ok(())
}
