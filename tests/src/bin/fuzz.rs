//! `roverfly-fuzz`: throws mutated bytes at every decoder that reads the network or the disk,
//! and fails on a panic or on an allocation larger than the bound.
//!
//! Targets: `chunk` (trajectory messages), `weights-header` (weights attachments), `snapshot`
//! (safetensors snapshots, on the wire and on disk), `run-info` (the run-info reply),
//! `progress` (the learner's progress record, which evaluators follow), `checkpoint` (a
//! checkpoint folder's four files), `onnx` (an exported policy) and `demonstrations` (a
//! behaviour-cloning file, `ppo.demonstrations`). Each
//! starts from valid encodings made here, then applies seeded mutations: bit flips, byte
//! writes, insertions, deletions, truncations, integers overwritten with boundary values
//! (lengths, counts, shapes), splices of two seeds, and random bytes. It is a mutation fuzzer
//! without coverage feedback (stable Rust has no libFuzzer instrumentation), deterministic:
//! `--seed` and `--inputs` reproduce a run exactly.
//!
//!   roverfly-fuzz [--target NAME|all] [--inputs N] [--seed S]
//!
//! Any single allocation over 512 MiB while decoding aborts the run, naming the target and
//! the input number: a decoder must bound a length by the input before allocating it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{EnvConfig, ObsLayout};
use roverfly_common::policy::{ActorCritic, Normalizer, PolicyConfig, PolicySnapshot};
use roverfly_common::wire::{self, ChunkMessage, RunInfo, TrajectoryChunk, WeightsHeader};

/// Largest single allocation a decoder may make on fuzzed input.
const MAX_ALLOCATION: usize = 512 << 20;

static GUARD: AtomicBool = AtomicBool::new(false);
static CURRENT_TARGET: AtomicUsize = AtomicUsize::new(0);
static CURRENT_INPUT: AtomicU64 = AtomicU64::new(0);

struct Bounded;

// SAFETY: every call goes to the system allocator with the same layout; the check only reads
// atomics and writes to stderr without allocating.
unsafe impl GlobalAlloc for Bounded {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION && GUARD.load(Ordering::Relaxed) {
            oversized(layout.size());
        }
        // SAFETY: forwarded unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOCATION && GUARD.load(Ordering::Relaxed) {
            oversized(new_size);
        }
        // SAFETY: forwarded unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Bounded = Bounded;

fn oversized(size: usize) -> ! {
    use std::io::Write as _;
    let t = TARGETS
        .get(CURRENT_TARGET.load(Ordering::Relaxed))
        .copied()
        .unwrap_or("?");
    let mut buf = [0u8; 160];
    let mut cur = std::io::Cursor::new(&mut buf[..]);
    let _ = writeln!(
        cur,
        "FAIL: target {t}, input {}: an allocation of {size} bytes",
        CURRENT_INPUT.load(Ordering::Relaxed)
    );
    let n = cur.position() as usize;
    let _ = std::io::stderr().write_all(&buf[..n]);
    std::process::abort()
}

const TARGETS: [&str; 9] = [
    "chunk",
    "weights-header",
    "snapshot",
    "run-info",
    "progress",
    "checkpoint",
    "onnx",
    "demonstrations",
    "backplay",
];

/// A small network (the decoders' work does not depend on its size).
fn tiny_policy(hidden: usize) -> PolicyConfig {
    PolicyConfig {
        history_encoder: vec![8],
        preview_encoder: vec![4],
        actor_hidden: vec![hidden],
        critic_hidden: vec![hidden],
        ..PolicyConfig::default()
    }
}

fn snapshot(hidden: usize, version: u64) -> PolicySnapshot {
    let policy = tiny_policy(hidden);
    let layout = ObsLayout::new(2, 3, 4);
    let (net, _) = ActorCritic::init(&policy, &layout, 7).expect("network");
    let norm = Normalizer::new(layout.dim, 10.0);
    PolicySnapshot::capture(&net, &layout, &norm, version, "fuzz").expect("snapshot")
}

fn demonstration_seeds() -> Vec<Vec<u8>> {
    let env = EnvConfig::paper();
    let mut d = roverfly_common::policy::Demonstrations::new(&env, "fuzz");
    let dim = env.layout().dim;
    let mut out = vec![d.to_bytes().expect("empty")];
    for k in 0..3 {
        let obs: Vec<f32> = (0..dim).map(|i| (i + k) as f32 * 0.01).collect();
        d.push(&obs, &[-1.0, 0.5, 0.0, 1.0]).expect("row");
        out.push(d.to_bytes().expect("bytes"));
    }
    out
}

fn backplay_seeds() -> Vec<Vec<u8>> {
    use roverfly_common::env::{Backplay, BackplayFlight, Env, EpisodeOverrides};
    let env = EnvConfig::paper();
    let mut e = Env::new(std::sync::Arc::new(env.clone()), 3, 1).expect("env");
    let mut obs = vec![0.0; e.obs_dim()];
    let mut out = Vec::new();
    for (k, steps) in [(1usize, 1usize), (2, 5)] {
        let mut flights = Vec::new();
        for i in 0..k {
            let m = EpisodeOverrides {
                payload_mass: Some(0.05 * i as f64),
                ..EpisodeOverrides::default()
            };
            e.reset_with(&m, &mut obs).expect("reset");
            let actions: Vec<f32> = (0..steps * 4).map(|j| (j as f32 * 0.1).sin()).collect();
            flights.push(BackplayFlight::new("fuzz", e.episode(), actions));
        }
        let b = Backplay::new(&env, flights).expect("flights");
        out.push(b.to_bytes().expect("bytes"));
    }
    out
}

fn chunk_seeds() -> Vec<Vec<u8>> {
    [(1, 1, 3, 2), (2, 3, 5, 4), (4, 8, 17, 4)]
        .into_iter()
        .map(|(n, t, d, a)| {
            let m = n * t;
            let c = TrajectoryChunk {
                actor: 1,
                incarnation: 2,
                policy_version: 3,
                num_envs: n,
                steps: t,
                obs_dim: d,
                action_dim: a,
                obs: (0..m * d).map(|i| i as f32 * 0.1).collect(),
                actions: vec![0.5; m * a],
                log_probs: vec![-1.0; m],
                values: vec![2.0; m],
                rewards: vec![0.25; m],
                terminated: (0..m).map(|i| i % 5 == 4).collect(),
                truncated: vec![false; m],
                truncation_values: vec![0.0; m],
                last_values: vec![1.0; n],
                episodes: Vec::new(),
            };
            wire::encode_chunk(&ChunkMessage {
                run: "fuzz".to_owned(),
                seq: 9,
                chunk: c,
            })
            .expect("encode")
        })
        .collect()
}

fn header_seeds() -> Vec<Vec<u8>> {
    [None, Some(vec![7u8; 64])]
        .into_iter()
        .map(|signature| {
            wire::encode_weights_header(&WeightsHeader {
                run: "fuzz".to_owned(),
                learner: 1 << 60,
                version: 42,
                payload_sha256: [3; 32],
                signature,
            })
            .expect("encode")
        })
        .collect()
}

fn snapshot_seeds() -> Vec<Vec<u8>> {
    vec![
        snapshot(4, 1).to_bytes().expect("bytes"),
        snapshot(16, 2).to_bytes().expect("bytes"),
    ]
}

fn run_info_seeds() -> Vec<Vec<u8>> {
    let info = RunInfo {
        run: "fuzz".to_owned(),
        env_toml: "profile = \"paper\"\n".to_owned(),
        num_envs: 64,
        steps_per_env: 64,
        synchronous: true,
        max_policy_lag: 1,
        seed: 1,
        config_hash: "abc".to_owned(),
        learner: 5,
        policy: PolicyConfig::default(),
    };
    vec![serde_json::to_vec(&info).expect("json")]
}

fn progress_seeds() -> Vec<Vec<u8>> {
    let p = wire::LearnerProgress {
        version: 17,
        env_steps: 40_960,
        sps: 12_345.5,
        episodes: 96,
        chunks_by_actor: [(0, 20), (1, 19), (7, 1)].into_iter().collect(),
    };
    vec![p.to_json()]
}

/// A checkpoint's four files, concatenated with 4-byte length prefixes (the fuzzer mutates the
/// whole, so a mutation can also move bytes between files).
fn checkpoint_seeds() -> Vec<Vec<u8>> {
    use roverfly_learner::checkpoint::{self, Checkpoint, RngState, TrainState};
    let layout = ObsLayout::new(2, 3, 4);
    let policy = tiny_policy(8);
    let ppo = roverfly_learner::ppo::Ppo::new(
        roverfly_learner::ppo::PpoConfig::default(),
        &policy,
        &layout,
        3,
        "fuzz",
    )
    .expect("ppo");
    let ck = Checkpoint {
        snapshot: ppo.snapshot().expect("snapshot"),
        adam: ppo.opt.clone(),
        state: TrainState::fresh(RngState::of(ppo.rng()), "fuzz"),
        config_toml: "run_name = \"fuzz\"\n".to_owned(),
    };
    let dir = std::env::temp_dir().join(format!("roverfly-fuzz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = checkpoint::write(&dir, &ck, 1).expect("write a checkpoint");
    let mut out = Vec::new();
    for name in [
        "policy.safetensors",
        "optimizer.safetensors",
        "state.json",
        "config.toml",
    ] {
        let b = std::fs::read(path.join(name)).expect("read back");
        out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        out.extend_from_slice(&b);
    }
    let _ = std::fs::remove_dir_all(&dir);
    vec![out]
}

fn onnx_seeds() -> Vec<Vec<u8>> {
    use prost::Message as _;
    let env = EnvConfig::default();
    let layout = env.layout();
    let policy = tiny_policy(8);
    let (net, _) = ActorCritic::init(&policy, &layout, 7).expect("network");
    let snap =
        PolicySnapshot::capture(&net, &layout, &Normalizer::new(layout.dim, 10.0), 1, "fuzz")
            .expect("snapshot");
    let model = roverfly_eval::export::export_model(&snap, &env, &[1]).expect("export");
    vec![model.encode_to_vec()]
}

/// Splits a checkpoint input back into its files (missing parts are empty).
fn split_files(b: &[u8]) -> [Vec<u8>; 4] {
    let mut out: [Vec<u8>; 4] = Default::default();
    let mut at = 0usize;
    for o in &mut out {
        let Some(len) = b.get(at..at + 4) else { break };
        let len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
        at += 4;
        let end = at.saturating_add(len).min(b.len());
        *o = b[at..end].to_vec();
        at = end;
    }
    out
}

fn decode(target: usize, b: &[u8]) {
    match TARGETS[target] {
        "chunk" => {
            let _ = wire::decode_chunk(b, "fuzz", wire::DEFAULT_MAX_MESSAGE_BYTES);
        }
        "weights-header" => {
            let _ = wire::decode_weights_header(b, "fuzz");
        }
        "snapshot" => {
            if let Ok(s) = PolicySnapshot::from_bytes(b) {
                // What an actor does next with an accepted snapshot.
                let _ = roverfly_common::policy::ActingPolicy::from_snapshot(&s);
            }
        }
        "run-info" => {
            let _ = wire::decode_run_info(b, "fuzz");
        }
        "progress" => {
            let _ = wire::LearnerProgress::from_json(b);
        }
        "checkpoint" => {
            let [p, o, s, c] = split_files(b);
            let _ = roverfly_learner::checkpoint::decode(
                &p,
                &o,
                &s,
                String::from_utf8_lossy(&c).into_owned(),
            );
        }
        "onnx" => {
            if let Ok(m) = roverfly_eval::onnx::OnnxModel::from_bytes(b, "fuzz.onnx") {
                let _ = m.metadata_value("obs_layout");
            }
        }
        "backplay" => {
            if let Ok(bp) = roverfly_common::env::Backplay::from_bytes("fuzz", b) {
                // What an environment does next with accepted flights.
                let _ = bp.check_env(&EnvConfig::paper(), "fuzz");
                let _ = bp.flight(bp.len().saturating_sub(1));
            }
        }
        "demonstrations" => {
            if let Ok(d) = roverfly_common::policy::Demonstrations::from_bytes(b) {
                // What the learner does next with accepted rows.
                let _ = d.check_env(&EnvConfig::paper());
                let _ = d.row(d.rows().saturating_sub(1));
                let _ = d.digest();
            }
        }
        _ => {}
    }
}

const INTERESTING: [u64; 12] = [
    0,
    1,
    2,
    0x7f,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    0x7fff_ffff_ffff_ffff,
    u64::MAX,
    1 << 40,
];

fn mutate(rng: &mut ChaCha8Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut b = seeds[rng.random_range(0..seeds.len())].clone();
    let rounds = 1 + rng.random_range(0..4);
    for _ in 0..rounds {
        let len = b.len();
        match rng.random_range(0..9) {
            0 if len > 0 => {
                for _ in 0..rng.random_range(1..9) {
                    let i = rng.random_range(0..len);
                    b[i] ^= 1 << rng.random_range(0..8);
                }
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                b[i] = rng.random();
            }
            2 => {
                let i = rng.random_range(0..=len);
                let n = rng.random_range(1..64);
                let ins: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                b.splice(i..i, ins);
            }
            3 if len > 0 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..=(len - i).min(256));
                b.drain(i..i + n);
            }
            4 => b.truncate(rng.random_range(0..=len)),
            5 | 6 if len >= 8 => {
                let width = [1usize, 2, 4, 8][rng.random_range(0..4)];
                let i = rng.random_range(0..=len - width);
                let mut v = INTERESTING[rng.random_range(0..INTERESTING.len())];
                if rng.random_bool(0.3) {
                    v = v
                        .wrapping_add(len as u64)
                        .wrapping_sub(rng.random_range(0..16));
                }
                b[i..i + width].copy_from_slice(&v.to_le_bytes()[..width]);
            }
            7 => {
                let other = &seeds[rng.random_range(0..seeds.len())];
                let cut = rng.random_range(0..=b.len());
                let from = rng.random_range(0..=other.len());
                b.truncate(cut);
                b.extend_from_slice(&other[from..]);
            }
            _ => {
                let n = rng.random_range(0..512);
                b = vec![0u8; n];
                rng.fill_bytes(&mut b);
            }
        }
    }
    b
}

fn main() -> std::process::ExitCode {
    let mut target = "all".to_owned();
    let mut inputs: u64 = 100_000;
    let mut seed: u64 = 1;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().unwrap_or_default();
        match a.as_str() {
            "--target" => target = value(),
            "--inputs" => inputs = value().parse().unwrap_or(inputs),
            "--seed" => seed = value().parse().unwrap_or(seed),
            // Proves the allocation bound fires: allocates over it under the guard.
            "--self-test-allocation" => {
                GUARD.store(true, Ordering::Relaxed);
                let v: Vec<u8> = Vec::with_capacity(MAX_ALLOCATION + 1);
                GUARD.store(false, Ordering::Relaxed);
                println!("allocated {} bytes unguarded", v.capacity());
                return std::process::ExitCode::SUCCESS;
            }
            _ => {
                eprintln!("usage: roverfly-fuzz [--target NAME|all] [--inputs N] [--seed S]");
                eprintln!("targets: {}", TARGETS.join(", "));
                return std::process::ExitCode::from(2);
            }
        }
    }
    let chosen: Vec<usize> = if target == "all" {
        (0..TARGETS.len()).collect()
    } else {
        match TARGETS.iter().position(|t| *t == target) {
            Some(i) => vec![i],
            None => {
                eprintln!("unknown target `{target}`: {}", TARGETS.join(", "));
                return std::process::ExitCode::from(2);
            }
        }
    };
    // Panics are findings: report them, not their default message per input.
    std::panic::set_hook(Box::new(|_| {}));
    let mut failed = false;
    let mut total = 0u64;
    let t_all = Instant::now();
    for t in chosen {
        let seeds = match TARGETS[t] {
            "chunk" => chunk_seeds(),
            "weights-header" => header_seeds(),
            "snapshot" => snapshot_seeds(),
            "run-info" => run_info_seeds(),
            "progress" => progress_seeds(),
            "checkpoint" => checkpoint_seeds(),
            "demonstrations" => demonstration_seeds(),
            "backplay" => backplay_seeds(),
            _ => onnx_seeds(),
        };
        // The seeds themselves decode (else the target tests nothing).
        for s in &seeds {
            decode(t, s);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(t as u64);
        CURRENT_TARGET.store(t, Ordering::Relaxed);
        let start = Instant::now();
        let mut panics = 0u64;
        for i in 0..inputs {
            let input = mutate(&mut rng, &seeds);
            CURRENT_INPUT.store(i, Ordering::Relaxed);
            GUARD.store(true, Ordering::Relaxed);
            let r = std::panic::catch_unwind(|| decode(t, &input));
            GUARD.store(false, Ordering::Relaxed);
            if r.is_err() {
                panics += 1;
                if panics <= 3 {
                    let path = format!("fuzz-panic-{}-{i}.bin", TARGETS[t]);
                    let _ = std::fs::write(&path, &input);
                    eprintln!(
                        "FAIL: target {}, input {i}: a panic ({} bytes, saved to {path})",
                        TARGETS[t],
                        input.len()
                    );
                }
            }
        }
        let secs = start.elapsed().as_secs_f64();
        total += inputs;
        println!(
            "{:<15} {inputs:>10} inputs in {secs:>7.1} s ({:>8.0} inputs/s), {panics} panics",
            TARGETS[t],
            inputs as f64 / secs.max(1e-9)
        );
        failed |= panics > 0;
    }
    println!(
        "all: {total} inputs in {:.1} s (seed {seed}); {}",
        t_all.elapsed().as_secs_f64(),
        if failed {
            "FAILED"
        } else {
            "no panics, no oversized allocation"
        }
    );
    if failed {
        std::process::ExitCode::FAILURE
    } else {
        std::process::ExitCode::SUCCESS
    }
}
