//! The episode runner against the environment's own bookkeeping, with the published
//! reference policy flying in the reference profile.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use roverfly_common::env::EpisodeOverrides;
use roverfly_common::rollout::{run_episodes, EpisodeSpec, Schedule};
use roverfly_eval::metrics;
use roverfly_eval::policy;

fn reference_policy() -> policy::LoadedPolicy {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/payload_tvec_filter_11.onnx");
    policy::from_path(&p, false).expect("the reference policy")
}

fn specs(p: &policy::LoadedPolicy, n: usize, seconds: f64) -> Vec<EpisodeSpec> {
    let mut env = p.env.clone();
    env.episode_steps = (seconds / env.policy_dt()).round() as u32;
    let env = Arc::new(env);
    (0..n)
        .map(|k| EpisodeSpec {
            env: Arc::clone(&env),
            seed: 4242,
            stream: k as u64,
            overrides: EpisodeOverrides {
                payload_mass: Some(0.1 * (k % 3) as f64),
                cable_length: Some(0.5 * (k % 3) as f64),
                trajectory: None,
            },
            trace: true,
            group: k / 7,
        })
        .collect()
}

#[test]
fn error_series_reproduce_the_environments_rmse_and_traces() {
    let p = reference_policy();
    let specs = specs(&p, 5, 3.0);
    let stop = AtomicBool::new(false);
    let rs = run_episodes(&p.factory, &specs, Schedule::threads(2), &|_| {}, &stop).expect("runs");
    assert_eq!(rs.len(), 5);
    for (k, r) in rs.iter().enumerate() {
        assert_eq!(r.stream, k as u64);
        assert!((r.stats.payload_mass - 0.1 * (k % 3) as f64).abs() < 1e-12);
        let n = r.stats.length as usize;
        // Sample 0 is the initial state; then one sample per step.
        assert_eq!(r.error.len(), n + 1);
        assert_eq!(r.error_axes.len(), n + 1);
        let (axes, total) = metrics::rmse(&r.error_axes[1..]).expect("samples");
        for i in 0..3 {
            assert!(
                (axes[i] - r.stats.payload_rmse_axes[i]).abs() < 1e-9,
                "{axes:?} vs {:?}",
                r.stats.payload_rmse_axes
            );
        }
        assert!((total - r.stats.payload_rmse).abs() < 1e-9);
        let t = r.trace.as_ref().expect("trace");
        assert_eq!(t.payload.len(), n + 1);
        for j in 0..=n {
            let e: f64 = (0..3)
                .map(|i| (t.payload[j][i] - t.reference[j][i] - r.error_axes[j][i]).abs())
                .sum();
            assert!(e < 1e-12, "trace and error disagree at {j}");
            let norm = r.error_axes[j].iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!((norm - r.error[j]).abs() < 1e-12);
        }
    }
}

#[test]
fn episodes_are_bitwise_the_same_for_any_thread_count_and_stop_interrupts() {
    let p = reference_policy();
    let specs = specs(&p, 20, 1.0);
    let stop = AtomicBool::new(false);
    let one =
        run_episodes(&p.factory, &specs, Schedule::threads(1), &|_| {}, &stop).expect("1 thread");
    let three =
        run_episodes(&p.factory, &specs, Schedule::threads(3), &|_| {}, &stop).expect("3 threads");
    for (a, b) in one.iter().zip(&three) {
        assert_eq!(a.stats, b.stats);
        assert_eq!(a.error, b.error);
    }
    let stop = AtomicBool::new(true);
    let e = run_episodes(&p.factory, &specs, Schedule::threads(2), &|_| {}, &stop)
        .expect_err("stopped");
    assert!(e.to_string().contains("interrupted"), "{e}");
}

/// Alternates one action entry between −d and +d from step to step around the hover action
/// (the others fixed): every action change is exactly 2d.
struct Alternating {
    d: f32,
    sign: f32,
}

impl roverfly_common::rollout::EvalPolicy for Alternating {
    fn act(&mut self, _obs: &[f32], n: usize, out: &mut Vec<f32>) -> anyhow::Result<()> {
        out.clear();
        for _ in 0..n {
            out.extend_from_slice(&[0.0, self.sign * self.d, 0.0, 0.0]);
        }
        self.sign = -self.sign;
        Ok(())
    }
}

#[test]
fn smoothness_series_measure_the_commands_and_the_body_rates() {
    let env = Arc::new(roverfly_common::env::EnvConfig {
        episode_steps: 40,
        ..Default::default()
    });
    let spec = |d: f32| {
        let factory: roverfly_common::rollout::PolicyFactory = Arc::new(move || {
            Ok(Box::new(Alternating { d, sign: 1.0 })
                as Box<dyn roverfly_common::rollout::EvalPolicy>)
        });
        let s = EpisodeSpec {
            env: Arc::clone(&env),
            seed: 7,
            stream: 3,
            overrides: EpisodeOverrides::default(),
            trace: false,
            group: 0,
        };
        let stop = AtomicBool::new(false);
        run_episodes(&factory, &[s], Schedule::threads(1), &|_| {}, &stop)
            .expect("runs")
            .remove(0)
    };
    let steady = spec(0.0);
    let shaken = spec(0.25);
    for r in [&steady, &shaken] {
        let n = r.stats.length as usize;
        assert!(n > 2, "the episode flew {n} steps");
        assert_eq!(
            r.body_rate.len(),
            n + 1,
            "one sample per state, as the error"
        );
        assert_eq!(r.action_change.len(), n - 1, "one change per pair of steps");
        assert!(r.body_rate.iter().all(|w| w.is_finite() && *w >= 0.0));
    }
    assert!(steady.action_change.iter().all(|&c| c == 0.0));
    for &c in &shaken.action_change {
        assert!((c - 0.5).abs() < 1e-6, "a change of {c}, not 2d = 0.5");
    }
    // Sample 0 is the start's body rate: the environment's own, on the same seed and stream.
    let mut e = roverfly_common::env::Env::new(Arc::clone(&env), 7, 3).expect("env");
    let mut obs = vec![0.0f32; e.obs_dim()];
    e.reset_with(&EpisodeOverrides::default(), &mut obs)
        .expect("reset");
    let w0 = e.sim().state().omega_body.norm();
    assert!(w0 > 0.0, "the start perturbs the body rates");
    assert_eq!(steady.body_rate[0], w0);
    assert_eq!(shaken.body_rate[0], w0);
    // After the first step the commands differ, and so do the body rates.
    assert_ne!(steady.body_rate[2], shaken.body_rate[2]);
}
