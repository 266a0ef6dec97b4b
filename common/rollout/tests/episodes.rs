//! The episode runner: its episodes are the environment's own (the same streams stepped by a
//! `VecEnv` under the same deterministic policy finish with the same statistics, bit for bit),
//! whatever the threads and the batch size, and it stops when asked. The training rollout
//! records the mean action in its observations only when asked.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_env::{EnvConfig, EpisodeOverrides, EpisodeStats, TaskKind, VecEnv};
use roverfly_policy::{ActingPolicy, ActorCritic, Normalizer, PolicyConfig, PolicySnapshot};
use roverfly_rollout::{run_episodes, EpisodeSpec, RolloutWorker, Schedule, SnapshotPolicy};

fn env() -> Arc<EnvConfig> {
    let mut cfg = EnvConfig::paper();
    cfg.episode_steps = 120;
    cfg.task.kind = TaskKind::Hover;
    Arc::new(cfg)
}

/// An untrained policy of a small network: its episodes end at many different steps, some
/// early and some at the time limit.
fn snapshot(env: &Arc<EnvConfig>) -> PolicySnapshot {
    let e = roverfly_env::Env::new(Arc::clone(env), 1, 0).expect("env");
    let cfg = PolicyConfig {
        history_encoder: vec![16],
        preview_encoder: vec![8],
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32],
        ..PolicyConfig::default()
    };
    let (net, _) = ActorCritic::init(&cfg, e.layout(), 11).expect("init");
    let mut norm = Normalizer::new(e.obs_dim(), 10.0);
    norm.update(&vec![0.1f32; 4 * e.obs_dim()]);
    PolicySnapshot::capture(&net, e.layout(), &norm, 3, "test").expect("capture")
}

fn specs(env: &Arc<EnvConfig>, seed: u64, n: usize) -> Vec<EpisodeSpec> {
    (0..n as u64)
        .map(|stream| EpisodeSpec {
            env: Arc::clone(env),
            seed,
            stream,
            overrides: EpisodeOverrides::default(),
            trace: stream % 2 == 0,
            group: 0,
        })
        .collect()
}

/// Each environment's first episode, stepped as one `VecEnv` with every row forwarded every
/// step (how the learner evaluated before it used the runner).
fn first_episodes(
    snap: &PolicySnapshot,
    env: &Arc<EnvConfig>,
    seed: u64,
    n: usize,
) -> Vec<EpisodeStats> {
    let mut policy = ActingPolicy::from_snapshot(snap).expect("policy");
    let mut envs = VecEnv::new(Arc::clone(env), n, seed, 1).expect("envs");
    let mut first: Vec<Option<EpisodeStats>> = vec![None; n];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    while first.iter().any(Option::is_none) {
        let out = policy
            .act(envs.observations(), n, true, &mut rng)
            .expect("act");
        envs.step(&out.actions).expect("step");
        for f in envs.finished() {
            first[f.env].get_or_insert_with(|| f.stats.clone());
        }
    }
    first.into_iter().flatten().collect()
}

#[test]
fn episodes_are_the_environments_own_for_any_threads_and_batch() {
    let env = env();
    let snap = snapshot(&env);
    let factory = SnapshotPolicy::factory(snap.clone()).expect("factory");
    let specs = specs(&env, 77, 20);
    let stop = AtomicBool::new(false);
    let expected = first_episodes(&snap, &env, 77, 20);
    let lengths: std::collections::BTreeSet<u32> = expected.iter().map(|s| s.length).collect();
    assert!(
        lengths.len() > 3,
        "episodes end at different steps: {lengths:?}"
    );
    let fixed = |threads, batch| Schedule {
        threads,
        batch,
        fixed_shape: true,
    };
    // The whole batch in every forward pass, as the `VecEnv` stepped it: bit for bit.
    for schedule in [fixed(1, 20), fixed(3, 20)] {
        let rs = run_episodes(&factory, &specs, schedule, &|_| {}, &stop).expect("runs");
        let stats: Vec<EpisodeStats> = rs.iter().map(|r| r.stats.clone()).collect();
        assert_eq!(stats, expected, "{schedule:?}");
    }
    // Other batchings: the same episodes to rounding (the f32 product's rounding follows its
    // row count), bitwise the same for any thread count.
    let close = |a: &EpisodeStats, b: &EpisodeStats| {
        a.length == b.length && a.end == b.end && (a.payload_rmse - b.payload_rmse).abs() < 1e-6
    };
    let mut by_batching = Vec::new();
    let one = Schedule {
        batch: 1,
        ..Schedule::threads(2)
    };
    for schedule in [
        fixed(1, 7),
        fixed(2, 7),
        Schedule::threads(1),
        Schedule::threads(3),
        one,
        Schedule {
            fixed_shape: true,
            ..one
        },
    ] {
        let rs = run_episodes(&factory, &specs, schedule, &|_| {}, &stop).expect("runs");
        let stats: Vec<EpisodeStats> = rs.iter().map(|r| r.stats.clone()).collect();
        assert!(
            stats.iter().zip(&expected).all(|(a, b)| close(a, b)),
            "{schedule:?}"
        );
        for (k, r) in rs.iter().enumerate() {
            assert_eq!((r.seed, r.stream), (77, k as u64));
            assert_eq!(r.error.len(), r.stats.length as usize + 1);
            assert_eq!(r.trace.is_some(), k % 2 == 0);
        }
        by_batching.push(stats);
    }
    assert_eq!(by_batching[0], by_batching[1], "threads change nothing");
    assert_eq!(by_batching[2], by_batching[3], "threads change nothing");
    assert_eq!(
        by_batching[4], by_batching[5],
        "a batch of one has one shape"
    );
}

#[test]
fn progress_counts_every_episode_and_a_stop_ends_the_run_with_an_error() {
    let env = env();
    let factory = SnapshotPolicy::factory(snapshot(&env)).expect("factory");
    let specs = specs(&env, 5, 9);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let count = |k: usize| {
        done.fetch_add(k, std::sync::atomic::Ordering::Relaxed);
    };
    let go = AtomicBool::new(false);
    run_episodes(
        &factory,
        &specs,
        Schedule {
            batch: 4,
            ..Schedule::threads(2)
        },
        &count,
        &go,
    )
    .expect("runs");
    assert_eq!(done.into_inner(), 9);
    let stop = AtomicBool::new(true);
    let e =
        run_episodes(&factory, &specs, Schedule::threads(1), &|_| {}, &stop).expect_err("stopped");
    assert!(e.to_string().contains("interrupted"), "{e}");
    let e = run_episodes(
        &factory,
        &specs,
        Schedule {
            batch: 0,
            ..Schedule::threads(1)
        },
        &|_| {},
        &go,
    )
    .expect_err("empty batch");
    assert!(e.to_string().contains("at least one episode"), "{e}");
}

/// `policy.observe_mean_action`: a training rollout flies the sampled actions and, with the
/// option on, writes the policy's means into the observations' action entries instead.
#[test]
fn the_observed_action_is_the_mean_only_when_asked() {
    let cfg = env();
    let (n, steps) = (4, 12);
    for on in [false, true] {
        let mut snap = snapshot(&cfg);
        snap.policy.observe_mean_action = on;
        let envs = VecEnv::new(Arc::clone(&cfg), n, 5, 1).expect("envs");
        let layout = envs.envs()[0].layout().clone();
        let prev = layout.block("previous_action").expect("block").clone();
        let (d, a) = (envs.obs_dim(), envs.action_dim());
        let mut worker = RolloutWorker::new(0, 0, envs, 9);
        worker.set_policy(&snap).expect("policy");
        let c = worker.collect(steps).expect("collect");
        let mut p = ActingPolicy::from_snapshot(&snap).expect("policy");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut checked = 0;
        for t in 1..steps {
            let rows = &c.obs[(t - 1) * n * d..t * n * d];
            let means = p.act(rows, n, true, &mut rng).expect("act").actions;
            for i in 0..n {
                if c.terminated[(t - 1) * n + i] || c.truncated[(t - 1) * n + i] {
                    continue;
                }
                let seen = &c.obs[(t * n + i) * d + prev.offset..][..a];
                let taken = &c.actions[((t - 1) * n + i) * a..][..a];
                let want: Vec<f32> = if on {
                    &means[i * a..(i + 1) * a]
                } else {
                    taken
                }
                .iter()
                .map(|x| x.clamp(-1.0, 1.0))
                .collect();
                assert_eq!(seen, &want[..], "on {on}, step {t}, env {i}");
                let mean = &means[i * a..(i + 1) * a];
                assert_ne!(mean, taken, "the rollout flies the sample, not the mean");
                checked += 1;
            }
        }
        assert!(checked > n * (steps - 1) / 2, "checked {checked}");
    }
}

/// `env.training.backplay_after_updates` reads the version of the policy a worker flies: the
/// worker hands each new policy's version to its environments.
#[test]
fn a_worker_tells_its_environments_the_version_it_flies() {
    let cfg = env();
    let envs = VecEnv::new(Arc::clone(&cfg), 3, 5, 1).expect("envs");
    let mut worker = RolloutWorker::new(0, 0, envs, 9);
    assert!(worker.envs().envs().iter().all(|e| e.policy_version() == 0));
    for version in [4, 1_000, 2] {
        let mut snap = snapshot(&cfg);
        snap.version = version;
        worker.set_policy(&snap).expect("policy");
        assert!(
            worker
                .envs()
                .envs()
                .iter()
                .all(|e| e.policy_version() == version),
            "version {version}"
        );
    }
}
