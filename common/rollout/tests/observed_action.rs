//! `policy.observe_mean_action`: a training rollout flies the sampled actions and, with the
//! option on, writes the policy's means into the observations' action entries instead.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_env::{EnvConfig, TaskKind, VecEnv};
use roverfly_policy::{ActingPolicy, ActorCritic, Normalizer, PolicyConfig, PolicySnapshot};
use roverfly_rollout::RolloutWorker;

fn snapshot(env: &Arc<EnvConfig>, observe_mean_action: bool) -> PolicySnapshot {
    let e = roverfly_env::Env::new(Arc::clone(env), 1, 0).expect("env");
    let cfg = PolicyConfig {
        history_encoder: vec![16],
        preview_encoder: vec![8],
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32],
        observe_mean_action,
        ..PolicyConfig::default()
    };
    let (net, _) = ActorCritic::init(&cfg, e.layout(), 11).expect("init");
    let mut norm = Normalizer::new(e.obs_dim(), 10.0);
    norm.update(&vec![0.1f32; 4 * e.obs_dim()]);
    PolicySnapshot::capture(&net, e.layout(), &norm, 3, "test").expect("capture")
}

#[test]
fn the_observed_action_is_the_mean_only_when_asked() {
    let mut cfg = EnvConfig::paper();
    cfg.task.kind = TaskKind::Hover;
    let cfg = Arc::new(cfg);
    let (n, steps) = (4, 12);
    for on in [false, true] {
        let snap = snapshot(&cfg, on);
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
