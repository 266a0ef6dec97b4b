//! The wire codec: round trips, and refusal (never a panic, never an unbounded allocation) of
//! garbage, truncated, oversized, mis-versioned, foreign-run and non-finite messages.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{EpisodeEnd, EpisodeStats, RewardTerm, RewardTerms};
use roverfly_common::wire::{
    decode_chunk, decode_weights_header, encode_chunk, encode_weights_header, ChunkMessage, Keys,
    TrajectoryChunk, WeightsHeader, WireError, EPISODE_STATS_LAYOUT, EPISODE_STATS_SCHEMA,
    WIRE_FORMAT_VERSION,
};

const MAX: usize = 64 << 20;

fn chunk(num_envs: usize, steps: usize, seed: u64) -> TrajectoryChunk {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (d, a) = (7, 3);
    let n = num_envs * steps;
    let mut f = |k: usize| {
        (0..k)
            .map(|_| rng.random::<f32>() - 0.5)
            .collect::<Vec<_>>()
    };
    TrajectoryChunk {
        actor: 3,
        incarnation: 99,
        policy_version: 12,
        num_envs,
        steps,
        obs_dim: d,
        action_dim: a,
        obs: f(n * d),
        actions: f(n * a),
        log_probs: f(n),
        values: f(n),
        rewards: f(n),
        terminated: (0..n).map(|i| i % 5 == 0).collect(),
        truncated: (0..n).map(|i| i % 7 == 0).collect(),
        truncation_values: f(n),
        last_values: f(num_envs),
        episodes: Vec::new(),
    }
}

fn message(c: TrajectoryChunk) -> ChunkMessage {
    ChunkMessage {
        run: "wire-test".to_owned(),
        seq: 5,
        chunk: c,
    }
}

#[test]
fn chunks_round_trip_bit_for_bit() {
    let m = message(chunk(4, 6, 1));
    let bytes = encode_chunk(&m).expect("encode");
    assert_eq!(&bytes[..4], b"RVFT");
    assert_eq!(
        u16::from_le_bytes([bytes[4], bytes[5]]),
        WIRE_FORMAT_VERSION
    );
    let back = decode_chunk(&bytes, "wire-test", MAX).expect("decode");
    assert_eq!(back, m);
}

#[test]
fn every_truncation_is_refused_without_panic() {
    let bytes = encode_chunk(&message(chunk(2, 3, 2))).expect("encode");
    for len in 0..bytes.len() {
        let e = decode_chunk(&bytes[..len], "wire-test", MAX).expect_err("truncated decodes");
        // Magic, version and the episode statistics' schema are 10 bytes.
        let want = if len < 10 { "truncated" } else { "undecodable" };
        assert_eq!(e.reason(), want, "length {len}: {e}");
    }
    // Trailing bytes are refused too.
    let mut long = bytes.clone();
    long.push(0);
    assert_eq!(
        decode_chunk(&long, "wire-test", MAX)
            .expect_err("trailing")
            .reason(),
        "undecodable"
    );
}

#[test]
fn random_garbage_and_bit_flips_never_panic() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..2000 {
        let n = rng.random_range(0..400);
        let g: Vec<u8> = (0..n).map(|_| rng.random()).collect();
        assert!(decode_chunk(&g, "wire-test", MAX).is_err());
        // Behind a valid header too.
        let mut h = b"RVFT".to_vec();
        h.extend_from_slice(&WIRE_FORMAT_VERSION.to_le_bytes());
        h.extend_from_slice(&EPISODE_STATS_SCHEMA.to_le_bytes());
        h.extend_from_slice(&g);
        assert!(decode_chunk(&h, "wire-test", MAX).is_err());
    }
    let good = encode_chunk(&message(chunk(2, 2, 4))).expect("encode");
    let mut decoded_ok = 0;
    for _ in 0..3000 {
        let mut b = good.clone();
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..b.len());
            b[i] ^= 1 << rng.random_range(0..8);
        }
        // A flip inside a float may still decode to a valid chunk; anything else is an error.
        if let Ok(m) = decode_chunk(&b, "wire-test", MAX) {
            m.chunk.validate().expect("decoded chunks are valid");
            decoded_ok += 1;
        }
    }
    assert!(decoded_ok < 3000);
}

#[test]
fn huge_length_prefixes_are_refused_without_allocating() {
    // A header, a run name, a seq, then sizes, then a vector claiming 2^60 floats.
    let m = message(chunk(3, 1, 5));
    let bytes = encode_chunk(&m).expect("encode");
    // The obs vector's u64 length prefix follows the fixed fields; find it by its value.
    let n_obs = (m.chunk.obs.len() as u64).to_le_bytes();
    let pos = bytes
        .windows(8)
        .position(|w| w == n_obs)
        .expect("obs length prefix");
    let mut evil = bytes.clone();
    evil[pos..pos + 8].copy_from_slice(&(1u64 << 60).to_le_bytes());
    let e = decode_chunk(&evil, "wire-test", MAX).expect_err("huge length");
    assert_eq!(e.reason(), "undecodable", "{e}");
    // Sizes whose products overflow are refused, not wrapped.
    let mut c = chunk(1, 1, 6);
    c.num_envs = 1 << 40;
    c.steps = 1 << 40;
    let e = decode_chunk(
        &encode_chunk(&message(c)).expect("encode"),
        "wire-test",
        MAX,
    )
    .expect_err("overflow");
    assert_eq!(e.reason(), "invalid", "{e}");
}

#[test]
fn oversized_version_run_and_nonfinite_are_named() {
    let m = message(chunk(8, 8, 6));
    let bytes = encode_chunk(&m).expect("encode");
    match decode_chunk(&bytes, "wire-test", 100) {
        Err(WireError::Oversized { len, max }) => {
            assert_eq!((len, max), (bytes.len(), 100));
        }
        other => panic!("expected oversized, got {other:?}"),
    }
    let mut v2 = bytes.clone();
    v2[4] = 1;
    assert!(matches!(
        decode_chunk(&v2, "wire-test", MAX),
        Err(WireError::Version { got: 1, .. })
    ));
    let mut magic = bytes.clone();
    magic[0] = b'X';
    assert_eq!(
        decode_chunk(&magic, "wire-test", MAX)
            .expect_err("magic")
            .reason(),
        "bad_magic"
    );
    match decode_chunk(&bytes, "other-run", MAX) {
        Err(WireError::UnknownRun { got, want }) => {
            assert_eq!((got.as_str(), want.as_str()), ("wire-test", "other-run"));
        }
        other => panic!("expected unknown run, got {other:?}"),
    }
    let mut c = chunk(2, 2, 7);
    c.rewards[3] = f32::NAN;
    let e = decode_chunk(
        &encode_chunk(&message(c)).expect("encode"),
        "wire-test",
        MAX,
    )
    .expect_err("NaN");
    assert_eq!(e.reason(), "invalid");
    assert!(e.to_string().contains("rewards"), "{e}");
    let mut c = chunk(2, 2, 8);
    c.values.pop();
    let e = decode_chunk(
        &encode_chunk(&message(c)).expect("encode"),
        "wire-test",
        MAX,
    )
    .expect_err("shape");
    assert!(e.to_string().contains("values"), "{e}");
}

#[test]
fn weights_headers_round_trip_and_refuse_other_runs() {
    let h = WeightsHeader {
        run: "r1".to_owned(),
        learner: 77,
        version: 1234,
        payload_sha256: [3; 32],
        signature: Some(vec![9; 64]),
    };
    let b = encode_weights_header(&h).expect("encode");
    assert_eq!(decode_weights_header(&b, "r1").expect("decode"), h);
    assert_eq!(
        decode_weights_header(&b, "r2").expect_err("run").reason(),
        "unknown_run"
    );
    for len in 0..b.len() {
        assert!(decode_weights_header(&b[..len], "r1").is_err());
    }
}

#[test]
fn keys_are_namespaced_and_refuse_wildcards() {
    let k = Keys::new("roverfly/lab", "run-1").expect("keys");
    assert_eq!(k.weights(), "roverfly/lab/run-1/weights");
    assert_eq!(k.weights_latest(), "roverfly/lab/run-1/weights/latest");
    assert_eq!(k.traj(4), "roverfly/lab/run-1/traj/4");
    assert_eq!(k.traj_all(), "roverfly/lab/run-1/traj/*");
    assert_eq!(k.alive_actor(4, 9), "roverfly/lab/run-1/alive/actor/4/9");
    assert_eq!(
        k.parse_alive_actor("roverfly/lab/run-1/alive/actor/4/9"),
        Some((4, 9))
    );
    assert_eq!(
        k.parse_alive_actor("roverfly/lab/run-2/alive/actor/4/9"),
        None
    );
    for bad in ["a*", "a/**", "", "a//b", "a$b", "a?b", "a#b", "a b"] {
        assert!(Keys::new(bad, "r").is_err(), "prefix {bad:?}");
        assert!(Keys::new("p", bad).is_err(), "run {bad:?}");
    }
}

#[test]
fn run_info_is_bounded_checked_and_names_its_run() {
    use roverfly_common::policy::PolicyConfig;
    use roverfly_common::wire::{
        decode_run_info, RunInfo, MAX_CHUNK_ENV_STEPS, MAX_RUN_INFO_BYTES,
    };
    let info = RunInfo {
        run: "r1".to_owned(),
        env_toml: String::new(),
        num_envs: 64,
        steps_per_env: 64,
        synchronous: true,
        max_policy_lag: 1,
        seed: 3,
        config_hash: "h".to_owned(),
        learner: 42,
        policy: PolicyConfig::default(),
    };
    let json = serde_json::to_vec(&info).expect("json");
    assert_eq!(decode_run_info(&json, "r1").expect("decode"), info);
    assert_eq!(
        decode_run_info(&json, "r2").expect_err("run").reason(),
        "unknown_run"
    );
    assert_eq!(
        decode_run_info(b"\x00garbage", "r1")
            .expect_err("garbage")
            .reason(),
        "undecodable"
    );
    let huge = vec![b' '; MAX_RUN_INFO_BYTES + 1];
    assert_eq!(
        decode_run_info(&huge, "r1").expect_err("size").reason(),
        "oversized"
    );
    // A chunk shape no actor should allocate, and a network the learner would refuse.
    for bad in [
        RunInfo {
            num_envs: MAX_CHUNK_ENV_STEPS,
            steps_per_env: 2,
            ..info.clone()
        },
        RunInfo {
            num_envs: 0,
            ..info.clone()
        },
        RunInfo {
            policy: PolicyConfig {
                actor_hidden: vec![],
                ..PolicyConfig::default()
            },
            ..info.clone()
        },
    ] {
        let json = serde_json::to_vec(&bad).expect("json");
        assert_eq!(
            decode_run_info(&json, "r1").expect_err("invalid").reason(),
            "invalid"
        );
    }
}

fn episode() -> EpisodeStats {
    EpisodeStats {
        episode_return: 12.5,
        length: 300,
        payload_rmse: 0.04,
        payload_rmse_axes: [0.01, 0.02, 0.03],
        end: EpisodeEnd::Truncated,
        reward_terms: RewardTerms::from_fn(|k| k as usize as f64 * 0.1),
        payload_mass: 0.1,
        cable_length: 0.5,
        fault: None,
    }
}

#[test]
fn episode_statistics_travel_with_their_schema() {
    let mut c = chunk(2, 2, 7);
    c.episodes = vec![episode()];
    let m = message(c);
    let bytes = encode_chunk(&m).expect("encode");
    assert_eq!(
        u32::from_le_bytes([bytes[6], bytes[7], bytes[8], bytes[9]]),
        EPISODE_STATS_SCHEMA
    );
    assert_eq!(decode_chunk(&bytes, "wire-test", MAX).expect("decode"), m);

    // A sender built with other reward terms or termination causes is refused by name.
    let mut other = bytes.clone();
    other[6] ^= 0x5a;
    let e = decode_chunk(&other, "wire-test", MAX).expect_err("foreign schema");
    assert_eq!(e.reason(), "bad_schema");
    let text = e.to_string();
    assert!(
        text.contains("payload_position") && text.contains("numerical_fault"),
        "{text}"
    );

    // The layout EPISODE_STATS_LAYOUT stands for: if this fails, EpisodeStats' fields changed;
    // bump EPISODE_STATS_LAYOUT and this size together.
    let mut empty = m.chunk.clone();
    empty.episodes.clear();
    let without = encode_chunk(&message(empty)).expect("encode").len();
    let per_term = 8 * RewardTerm::COUNT;
    // return, length, rmse, 3 axes, end (truncated), terms, mass, length, no fault.
    let want = 8 + 4 + 8 + 24 + 4 + per_term + 8 + 8 + 1;
    assert_eq!(bytes.len() - without, want, "one episode's bytes");
    assert_eq!(EPISODE_STATS_LAYOUT, 1);
}
