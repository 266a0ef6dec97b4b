//! PPO against hand computations, the network gradient against finite differences, and a tiny
//! task PPO must solve.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::ObsLayout;
use roverfly_common::policy::{ActingPolicy, ActorCritic, PolicyConfig};
use roverfly_common::wire::TrajectoryChunk;
use roverfly_learner::ppo::{losses, Ppo, PpoConfig, Schedule};

fn tiny_cfg() -> PolicyConfig {
    PolicyConfig {
        history_encoder: vec![4],
        preview_encoder: vec![3],
        actor_hidden: vec![5],
        critic_hidden: vec![6],
        log_std_init: -0.3,
        obs_clip: 10.0,
        exploration_correlation: 0.0,
        observe_mean_action: false,
    }
}

fn batch(layout: &ObsLayout, b: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = (0..b * layout.dim)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect();
    let a = (0..b * layout.action_dim)
        .map(|_| rng.random::<f32>() - 0.5)
        .collect();
    (x, a)
}

#[test]
fn losses_match_a_hand_computation() {
    let layout = ObsLayout::new(1, 1, 2);
    let cfg = tiny_cfg();
    let (net, _) = ActorCritic::init(&cfg, &layout, 4).expect("init");
    let b = 3;
    let (x, a) = batch(&layout, b, 1);
    let dev = Device::Cpu;
    let xt = Tensor::from_vec(x.clone(), (b, layout.dim), &dev).expect("x");
    let at = Tensor::from_vec(a.clone(), (b, 2), &dev).expect("a");
    let mean: Vec<f32> = net
        .actor_mean(&xt)
        .and_then(|m| m.flatten_all())
        .and_then(|m| m.to_vec1())
        .expect("mean");
    let value: Vec<f32> = net.value(&xt).and_then(|v| v.to_vec1()).expect("value");
    let log_std: Vec<f32> = net.log_std().to_vec1().expect("log_std");
    // Hand log-densities.
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    let logp: Vec<f64> = (0..b)
        .map(|i| {
            (0..2)
                .map(|j| {
                    let s = f64::from(log_std[j]);
                    let z = (f64::from(a[2 * i + j]) - f64::from(mean[2 * i + j])) / s.exp();
                    -0.5 * z * z - s - 0.5 * ln2pi
                })
                .sum()
        })
        .collect();
    // Behaviour log-probs chosen so the ratios are 1.3 (clipped), 0.9 and 1.05.
    let ratios = [1.3f64, 0.9, 1.05];
    let old: Vec<f32> = logp
        .iter()
        .zip(ratios)
        .map(|(l, r)| (l - r.ln()) as f32)
        .collect();
    let adv = [1.0f32, -2.0, 0.5];
    let ret = [0.3f32, -0.1, 0.7];
    let clip = 0.2;
    let cfgp = PpoConfig {
        vf_coef: 0.5,
        ent_coef: 0.01,
        ..PpoConfig::default()
    };
    let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev).expect("t");
    let l = losses(
        &net,
        &xt,
        &at,
        &t(&old),
        &t(&adv),
        &t(&ret),
        &t(&value),
        clip,
        &cfgp,
    )
    .expect("losses");
    let pg: f64 = (0..b)
        .map(|i| {
            let r = ratios[i];
            let a = f64::from(adv[i]);
            (-a * r).max(-a * r.clamp(1.0 - clip, 1.0 + clip))
        })
        .sum::<f64>()
        / b as f64;
    let v: f64 = (0..b)
        .map(|i| (f64::from(value[i]) - f64::from(ret[i])).powi(2))
        .sum::<f64>()
        / b as f64;
    let ent: f64 = log_std.iter().map(|&s| f64::from(s)).sum::<f64>() + (1.0 + ln2pi);
    assert!((l.policy - pg).abs() < 1e-5, "{} vs {pg}", l.policy);
    assert!((l.value - v).abs() < 1e-5, "{} vs {v}", l.value);
    assert!((l.entropy - ent).abs() < 1e-5, "{} vs {ent}", l.entropy);
    let total: f32 = l.total.to_scalar().expect("scalar");
    assert!((f64::from(total) - (pg + 0.5 * v - 0.01 * ent)).abs() < 1e-5);
    assert!((l.clipfrac - 1.0 / 3.0).abs() < 1e-9, "{}", l.clipfrac);
    let kl: f64 = ratios.iter().map(|r| r - 1.0 - r.ln()).sum::<f64>() / 3.0;
    assert!((l.approx_kl - kl).abs() < 1e-5);
}

#[test]
fn gradient_matches_finite_differences() {
    let layout = ObsLayout::new(1, 1, 2);
    let cfg = tiny_cfg();
    let (net, vars) = ActorCritic::init(&cfg, &layout, 9).expect("init");
    let b = 4;
    let (x, a) = batch(&layout, b, 2);
    let dev = Device::Cpu;
    let xt = Tensor::from_vec(x, (b, layout.dim), &dev).expect("x");
    let at = Tensor::from_vec(a, (b, 2), &dev).expect("a");
    let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev).expect("t");
    let old = t(&[-1.0, -1.5, -2.0, -1.2]);
    let adv = t(&[1.0, -0.5, 0.3, 2.0]);
    let ret = t(&[0.2, 0.1, -0.3, 0.5]);
    let oldv = t(&[0.0; 4]);
    let ppo = PpoConfig {
        ent_coef: 0.05,
        ..PpoConfig::default()
    };
    // A wide clip keeps the loss smooth around the current point.
    let loss = |n: &ActorCritic| -> f64 {
        let l = losses(n, &xt, &at, &old, &adv, &ret, &oldv, 10.0, &ppo).expect("loss");
        f64::from(l.total.to_scalar::<f32>().expect("scalar"))
    };
    let l = losses(&net, &xt, &at, &old, &adv, &ret, &oldv, 10.0, &ppo).expect("loss");
    let grads = l.total.backward().expect("backward");
    let mut checked = 0;
    for (name, var) in &vars {
        let g: Vec<f32> = grads
            .get(var.as_tensor())
            .expect("every parameter gets a gradient")
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("grad");
        let p0: Vec<f32> = var.flatten_all().and_then(|t| t.to_vec1()).expect("p");
        for k in [0, p0.len() / 2, p0.len() - 1] {
            let h = 1e-2f32;
            let mut p = p0.clone();
            p[k] += h;
            var.set(&Tensor::from_vec(p.clone(), var.dims(), &dev).expect("t"))
                .expect("set");
            let up = loss(&net);
            p[k] -= 2.0 * h;
            var.set(&Tensor::from_vec(p, var.dims(), &dev).expect("t"))
                .expect("set");
            let down = loss(&net);
            var.set(&Tensor::from_vec(p0.clone(), var.dims(), &dev).expect("t"))
                .expect("set");
            let fd = (up - down) / (2.0 * f64::from(h));
            let an = f64::from(g[k]);
            assert!(
                (fd - an).abs() <= 2e-3 + 2e-2 * an.abs(),
                "{name}[{k}]: analytic {an}, finite difference {fd}"
            );
            checked += 1;
        }
    }
    assert!(checked >= 3 * vars.len());
}

/// A 1-D point mass: x' = x + 0.1 v, v' = 0.9 v + 0.2 a, reward −|x|, 40 steps from
/// x ~ U(−1, 1). Features sit in the first two observation entries.
fn point_mass_rollout(
    policy: &mut ActingPolicy,
    layout: &ObsLayout,
    envs: usize,
    steps: usize,
    rng: &mut ChaCha8Rng,
    deterministic: bool,
) -> (TrajectoryChunk, f64) {
    let d = layout.dim;
    let mut x: Vec<f32> = (0..envs).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    let mut v = vec![0.0f32; envs];
    let mut c = TrajectoryChunk {
        num_envs: envs,
        steps,
        obs_dim: d,
        action_dim: 1,
        policy_version: policy.version(),
        ..TrajectoryChunk::default()
    };
    let mut total = 0.0;
    let obs_of = |x: &[f32], v: &[f32]| {
        let mut o = vec![0.0f32; envs * d];
        for e in 0..envs {
            o[e * d] = x[e];
            o[e * d + 1] = v[e];
        }
        o
    };
    for t in 0..steps {
        let o = obs_of(&x, &v);
        let out = policy.act(&o, envs, deterministic, rng).expect("act");
        c.obs.extend_from_slice(&o);
        c.actions.extend_from_slice(&out.actions);
        c.log_probs.extend_from_slice(&out.log_probs);
        c.values.extend_from_slice(&out.values);
        for e in 0..envs {
            let a = out.actions[e].clamp(-1.0, 1.0);
            x[e] += 0.1 * v[e];
            v[e] = 0.9 * v[e] + 0.2 * a;
            let r = -x[e].abs();
            total += f64::from(r);
            c.rewards.push(r);
            let end = t + 1 == steps;
            c.terminated.push(false);
            c.truncated.push(end);
            c.truncation_values.push(0.0);
        }
    }
    c.last_values = vec![0.0; envs];
    (c, total / envs as f64)
}

/// The point mass's network: a flat 2 × 32 MLP for each head.
fn point_mass_policy() -> PolicyConfig {
    PolicyConfig {
        history_encoder: vec![],
        preview_encoder: vec![],
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        log_std_init: -0.5,
        obs_clip: 10.0,
        exploration_correlation: 0.0,
        observe_mean_action: false,
    }
}

#[test]
fn ppo_solves_a_point_mass_in_seconds() {
    let layout = ObsLayout::new(0, 1, 1);
    let policy = point_mass_policy();
    let cfg = PpoConfig {
        lr: 3e-3,
        clip: 0.2,
        clip_schedule: Schedule::Constant,
        epochs: 4,
        minibatch_size: 256,
        gamma: 0.95,
        gae_lambda: 0.95,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(cfg, &policy, &layout, 7, "test").expect("ppo");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let eval = |ppo: &Ppo, rng: &mut ChaCha8Rng| {
        let mut p = ActingPolicy::from_snapshot(&ppo.snapshot().expect("snap")).expect("policy");
        point_mass_rollout(&mut p, &layout, 64, 40, rng, true).1
    };
    let before = eval(&ppo, &mut rng);
    for _ in 0..60 {
        let mut p = ActingPolicy::from_snapshot(&ppo.snapshot().expect("snap")).expect("policy");
        let (chunk, _) = point_mass_rollout(&mut p, &layout, 32, 40, &mut rng, false);
        chunk.validate().expect("valid chunk");
        ppo.update(&[chunk], 0.0).expect("update");
    }
    let after = eval(&ppo, &mut rng);
    eprintln!("point mass: return {before:.2} untrained, {after:.2} trained");
    // Doing nothing keeps |x| ≈ 0.5 for 40 steps (return ≈ −20); steering to 0 does far better.
    assert!(before < -12.0, "untrained return {before}");
    assert!(
        after > 0.35 * before,
        "trained return {after} vs untrained {before}"
    );
}

/// The fused forward/backward equals Candle's autograd, gradient for gradient.
#[test]
fn fused_gradients_equal_candle_autograd() {
    use roverfly_learner::fused::FusedNet;
    let cases = [
        (ObsLayout::new(1, 1, 2), tiny_cfg(), None),
        (ObsLayout::new(2, 3, 3), tiny_cfg(), Some(0.1)),
        (
            ObsLayout::new(2, 2, 4),
            PolicyConfig {
                history_encoder: vec![],
                preview_encoder: vec![],
                actor_hidden: vec![7, 5],
                critic_hidden: vec![6],
                log_std_init: 0.2,
                obs_clip: 10.0,
                exploration_correlation: 0.0,
                observe_mean_action: false,
            },
            None,
        ),
        (
            ObsLayout::new(0, 2, 4),
            PolicyConfig {
                history_encoder: vec![8, 4],
                ..tiny_cfg()
            },
            None,
        ),
    ];
    for (k, (layout, cfg, value_clip)) in cases.into_iter().enumerate() {
        let (net, vars) = ActorCritic::init(&cfg, &layout, 20 + k as u64).expect("init");
        let b = 6;
        let (x, a) = batch(&layout, b, 30 + k as u64);
        let dev = Device::Cpu;
        let old: Vec<f32> = (0..b).map(|i| -2.0 + 0.3 * i as f32).collect();
        let adv: Vec<f32> = (0..b).map(|i| (i as f32 * 1.7).sin()).collect();
        let ret: Vec<f32> = (0..b).map(|i| (i as f32 * 0.9).cos()).collect();
        let oldv: Vec<f32> = (0..b).map(|i| 0.2 * i as f32 - 0.5).collect();
        let ppo = PpoConfig {
            value_clip,
            ent_coef: 0.03,
            ..PpoConfig::default()
        };
        let clip = 0.2;
        let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev).expect("t");
        let l = losses(
            &net,
            &Tensor::from_slice(&x, (b, layout.dim), &dev).expect("x"),
            &Tensor::from_slice(&a, (b, layout.action_dim), &dev).expect("a"),
            &t(&old),
            &t(&adv),
            &t(&ret),
            &t(&oldv),
            clip,
            &ppo,
        )
        .expect("losses");
        let grads = l.total.backward().expect("backward");
        let params: Vec<Vec<f32>> = vars
            .iter()
            .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
            .collect();
        let fused = FusedNet::new(&cfg, &layout);
        let (fg, fs) = fused.loss_and_grads(&params, &x, &a, &old, &adv, &ret, &oldv, clip, &ppo);
        assert!(
            (fs.policy - l.policy).abs() < 1e-5,
            "case {k}: policy {} vs {}",
            fs.policy,
            l.policy
        );
        assert!((fs.value - l.value).abs() < 1e-5, "case {k}: value");
        assert!((fs.entropy - l.entropy).abs() < 1e-5, "case {k}: entropy");
        assert!(
            (fs.clipfrac - l.clipfrac).abs() < 1e-9,
            "case {k}: clipfrac"
        );
        for ((name, var), g) in vars.iter().zip(&fg) {
            let want: Vec<f32> = grads
                .get(var.as_tensor())
                .expect("grad")
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .expect("grad");
            assert_eq!(want.len(), g.len(), "{name}");
            for (i, (w, f)) in want.iter().zip(g).enumerate() {
                assert!(
                    (w - f).abs() <= 1e-5 + 1e-4 * w.abs(),
                    "case {k}: {name}[{i}]: candle {w}, fused {f}"
                );
            }
        }
    }
}

/// Splitting a minibatch over threads gives the single-thread gradients (up to float summation
/// order) and is itself reproducible.
#[test]
fn threaded_fused_gradients_equal_single_thread() {
    use roverfly_learner::fused::FusedNet;
    let layout = ObsLayout::new(2, 3, 4);
    let cfg = tiny_cfg();
    let (_, vars) = ActorCritic::init(&cfg, &layout, 7).expect("init");
    let params: Vec<Vec<f32>> = vars
        .iter()
        .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
        .collect();
    let b = 401; // three uneven blocks at 3 threads
    let (x, a) = batch(&layout, b, 77);
    let old: Vec<f32> = (0..b).map(|i| -3.0 + 0.01 * i as f32).collect();
    let adv: Vec<f32> = (0..b).map(|i| (i as f32 * 1.3).sin()).collect();
    let ret: Vec<f32> = (0..b).map(|i| (i as f32 * 0.7).cos()).collect();
    let oldv: Vec<f32> = (0..b).map(|i| (i as f32 * 0.3).sin()).collect();
    let fused = FusedNet::new(&cfg, &layout);
    let run = |threads: usize| {
        let ppo = PpoConfig {
            threads,
            ent_coef: 0.01,
            value_clip: Some(0.2),
            ..PpoConfig::default()
        };
        fused.loss_and_grads(&params, &x, &a, &old, &adv, &ret, &oldv, 0.2, &ppo)
    };
    let (g1, s1) = run(1);
    let (g3, s3) = run(3);
    assert_eq!(run(3).0, g3, "3 threads twice");
    assert!((s1.policy - s3.policy).abs() < 1e-9);
    assert!((s1.value - s3.value).abs() < 1e-9);
    assert!((s1.approx_kl - s3.approx_kl).abs() < 1e-9);
    assert!((s1.clipfrac - s3.clipfrac).abs() < 1e-9);
    assert_eq!(s1.entropy, s3.entropy);
    let mut differs = false;
    for (p1, p3) in g1.iter().zip(&g3) {
        for (u, v) in p1.iter().zip(p3) {
            assert!((u - v).abs() <= 1e-6 + 1e-5 * u.abs(), "{u} vs {v}");
            differs |= u != v;
        }
    }
    // The split really happened: summation order moved at least one float.
    assert!(
        differs,
        "3 threads gave bit-identical gradients: was the batch split at all?"
    );
}

/// The bf16 path against Candle's f32 autograd, on every kernel this CPU runs (the portable
/// one always). bf16 keeps 8 significant bits: each operand of a product is rounded by at
/// most 2⁻⁹ ≈ 0.2 % relative, and a gradient passes through up to four such roundings per
/// layer it crosses (weight, activation, and in backward the incoming gradient and the
/// activation again). Per tensor, the error norm must stay below 3 % of the gradient's norm
/// (≈ 15 units of 2⁻⁹, room for 4–5 layers of independent roundings adding in quadrature),
/// and the losses within 1 %.
#[test]
fn bf16_gradients_match_candle_autograd_within_bf16_rounding() {
    use roverfly_kernels::Kernel;
    use roverfly_learner::fused::{FusedNet, Rows};
    let cases = [
        (ObsLayout::new(2, 3, 3), tiny_cfg(), Some(0.1), 6usize),
        (
            ObsLayout::new(2, 2, 4),
            PolicyConfig {
                history_encoder: vec![],
                preview_encoder: vec![],
                actor_hidden: vec![40, 33],
                critic_hidden: vec![36],
                log_std_init: 0.2,
                obs_clip: 10.0,
                exploration_correlation: 0.0,
                observe_mean_action: false,
            },
            None,
            70,
        ),
        // The paper network on the paper layout (H 5, F 10), a 700-row minibatch: 350 rows
        // per thread, run as chunks of 256 and 94 rows.
        (ObsLayout::new(5, 10, 4), PolicyConfig::default(), None, 700),
    ];
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let mut worst = 0.0f64;
        for (k, (layout, cfg, value_clip, b)) in cases.iter().cloned().enumerate() {
            let (net, vars) = ActorCritic::init(&cfg, &layout, 20 + k as u64).expect("init");
            let (x, a) = batch(&layout, b, 30 + k as u64);
            let dev = Device::Cpu;
            // Behaviour log-probs near the current policy's, so the ratio is informative.
            let xt = Tensor::from_slice(&x, (b, layout.dim), &dev).expect("x");
            let at = Tensor::from_slice(&a, (b, layout.action_dim), &dev).expect("a");
            let mean = net.actor_mean(&xt).expect("mean");
            let lp: Vec<f32> = net
                .log_prob(&mean, &at)
                .and_then(|t| t.to_vec1())
                .expect("lp");
            let old: Vec<f32> = lp
                .iter()
                .enumerate()
                .map(|(i, l)| l + 0.05 * ((i as f32) * 0.7).sin())
                .collect();
            let adv: Vec<f32> = (0..b).map(|i| (i as f32 * 1.7).sin()).collect();
            let ret: Vec<f32> = (0..b).map(|i| (i as f32 * 0.9).cos()).collect();
            let oldv: Vec<f32> = (0..b).map(|i| 0.2 * (i % 7) as f32 - 0.5).collect();
            let ppo = PpoConfig {
                value_clip,
                ent_coef: 0.03,
                threads: 2,
                ..PpoConfig::default()
            };
            let clip = 0.2;
            let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev).expect("t");
            let l = losses(
                &net,
                &xt,
                &at,
                &t(&old),
                &t(&adv),
                &t(&ret),
                &t(&oldv),
                clip,
                &ppo,
            )
            .expect("losses");
            let grads = l.total.backward().expect("backward");
            let params: Vec<Vec<f32>> = vars
                .iter()
                .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
                .collect();
            let fused = FusedNet::bf16(&cfg, &layout, kernel);
            let (fg, fs) =
                fused.loss_and_grads(&params, &x, &a, &old, &adv, &ret, &oldv, clip, &ppo);
            let name = kernel.name();
            // Rows gathered from a larger batch are converted straight from it: the same
            // result, bit for bit.
            let mut big = vec![0.5f32; layout.dim];
            let mut index = Vec::with_capacity(b);
            for r in 0..b {
                index.push(big.len() / layout.dim);
                big.extend_from_slice(&x[r * layout.dim..(r + 1) * layout.dim]);
                big.extend(std::iter::repeat_n(-0.25f32, layout.dim));
            }
            let of_rows = |rows: Rows<'_>| {
                fused.loss_and_grads_of(&params, rows, &a, &old, &adv, &ret, &oldv, clip, &ppo)
            };
            let (gg, gs) = of_rows(Rows::Gather {
                batch: &big,
                index: &index,
            });
            assert_eq!(gg, fg, "{name} case {k}: gathered rows");
            assert_eq!(gs, fs, "{name} case {k}: gathered rows' statistics");
            // And from a batch rounded to bf16 beforehand (what the learner does once per
            // update): the same rounding, so the same bits.
            let big_b: Vec<u16> = big
                .iter()
                .map(|&v| roverfly_kernels::f32_to_bf16(v))
                .collect();
            let (gb, bs) = of_rows(Rows::GatherBf16 {
                batch: &big_b,
                index: &index,
            });
            assert_eq!(gb, fg, "{name} case {k}: rows gathered from bf16");
            assert_eq!(
                bs, fs,
                "{name} case {k}: rows gathered from bf16, statistics"
            );
            // Into buffers that hold another minibatch's gradients (the learner keeps them
            // between minibatches): nothing of the earlier one is left.
            let mut reused = Vec::new();
            let half = b / 2;
            fused.loss_and_grads_into(
                &mut reused,
                &params,
                Rows::Contiguous(&x[..half * layout.dim]),
                (
                    &a[..half * layout.action_dim],
                    &old[..half],
                    &adv[..half],
                    &ret[..half],
                    &oldv[..half],
                ),
                clip,
                &ppo,
            );
            let rs = fused.loss_and_grads_into(
                &mut reused,
                &params,
                Rows::Contiguous(&x),
                (&a, &old, &adv, &ret, &oldv),
                clip,
                &ppo,
            );
            assert_eq!(reused, fg, "{name} case {k}: reused gradient buffers");
            assert_eq!(rs, fs, "{name} case {k}: reused buffers' statistics");
            let close = |x: f64, y: f64| (x - y).abs() <= 0.01 * y.abs() + 1e-4;
            assert!(
                close(fs.policy, l.policy),
                "{name} case {k}: policy {} vs {}",
                fs.policy,
                l.policy
            );
            assert!(
                close(fs.value, l.value),
                "{name} case {k}: value {} vs {}",
                fs.value,
                l.value
            );
            assert!(
                (fs.entropy - l.entropy).abs() < 1e-5,
                "{name} case {k}: entropy"
            );
            for ((pname, var), g) in vars.iter().zip(&fg) {
                let want: Vec<f32> = grads
                    .get(var.as_tensor())
                    .expect("grad")
                    .flatten_all()
                    .and_then(|t| t.to_vec1())
                    .expect("grad");
                assert_eq!(want.len(), g.len(), "{pname}");
                let norm = want
                    .iter()
                    .map(|&w| f64::from(w).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let err = want
                    .iter()
                    .zip(g)
                    .map(|(&w, &f)| f64::from(w - f).powi(2))
                    .sum::<f64>()
                    .sqrt();
                worst = worst.max(err / norm.max(1e-30));
                assert!(
                    err <= 0.03 * norm + 1e-7,
                    "{name} case {k}: {pname}: |Δ| {err:.3e} vs |g| {norm:.3e} ({:.2} %)",
                    100.0 * err / norm.max(1e-30)
                );
            }
        }
        eprintln!(
            "{}: worst per-tensor relative gradient error {:.3} %",
            kernel.name(),
            100.0 * worst
        );
    }
}

/// The bf16 forward pass of a row does not depend on the rest of its batch: an actor acting
/// on a few environments and the learner on a large minibatch agree bitwise, so the PPO ratio
/// starts at exactly 1.
#[test]
fn bf16_forward_rows_are_independent_of_the_batch() {
    use roverfly_common::policy::bf16::{Bf16Net, Workspace};
    use roverfly_kernels::Kernel;
    let layout = ObsLayout::new(5, 10, 4);
    let cfg = PolicyConfig::default();
    let (_, vars) = ActorCritic::init(&cfg, &layout, 5).expect("init");
    let params: Vec<Vec<f32>> = vars
        .iter()
        .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
        .collect();
    let (x, _) = batch(&layout, 100, 9);
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let net = Bf16Net::new(&cfg, &layout, kernel);
        let pk = net.pack(&params, false);
        let mut ws = Workspace::default();
        let (m_all, v_all) = net.forward(&pk, &mut ws, &x);
        let d = layout.dim;
        for (lo, hi) in [(0, 1), (3, 35), (60, 100)] {
            let mut ws2 = Workspace::default();
            let (m, v) = net.forward(&pk, &mut ws2, &x[lo * d..hi * d]);
            assert_eq!(
                m,
                m_all[lo * 4..hi * 4],
                "{}: means of rows {lo}..{hi}",
                kernel.name()
            );
            assert_eq!(
                v,
                v_all[lo..hi],
                "{}: values of rows {lo}..{hi}",
                kernel.name()
            );
        }
    }
}

/// A minibatch whose gradient is not finite (here: returns that overflow f32) leaves the
/// weights and the optimiser untouched and is counted, in both precisions.
#[test]
fn a_non_finite_gradient_skips_the_step_and_is_counted() {
    use roverfly_learner::ppo::PrecisionSetting as Precision;
    let layout = ObsLayout::new(2, 3, 4);
    for precision in [Precision::F32, Precision::Bf16] {
        let cfg = PpoConfig {
            precision,
            epochs: 2,
            minibatch_size: 64,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(cfg, &tiny_cfg(), &layout, 3, "test").expect("ppo");
        let (envs, steps) = (8, 16);
        let n = envs * steps;
        let (obs, actions) = batch(&layout, n, 5);
        let chunk = TrajectoryChunk {
            num_envs: envs,
            steps,
            obs_dim: layout.dim,
            action_dim: layout.action_dim,
            obs,
            actions,
            log_probs: vec![-3.0; n],
            values: vec![0.0; n],
            rewards: vec![f32::MAX; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            truncation_values: vec![0.0; n],
            last_values: vec![0.0; envs],
            ..TrajectoryChunk::default()
        };
        let before = ppo.snapshot().expect("snapshot").params;
        let st = ppo
            .update(std::slice::from_ref(&chunk), 0.0)
            .expect("update");
        assert_eq!(
            st.skipped_steps, 4,
            "{precision:?}: 2 epochs × 2 minibatches skipped"
        );
        assert_eq!(ppo.opt.step, 0, "{precision:?}: Adam took no step");
        let after = ppo.snapshot().expect("snapshot").params;
        assert_eq!(before, after, "{precision:?}: weights untouched");
    }
}

/// The behaviour-cloning term's gradient equals Candle's autograd of
/// `coef · (1/b) Σ ‖μ − t‖²`, and a mean past the bound its target sits at adds nothing.
/// The fused imitation term's error and gradients `g` against candle's autograd of the same
/// loss (`grads`, `want_error`); the critic and the log-std are never reached.
fn assert_imitation_matches_autograd(
    vars: &[(String, candle_core::Var)],
    grads: &candle_core::backprop::GradStore,
    g: &[Vec<f32>],
    error: f64,
    want_error: f64,
) {
    assert!(
        (error - want_error).abs() < 1e-5 * (1.0 + want_error),
        "error {error} vs {want_error}"
    );
    for ((name, var), g) in vars.iter().zip(g) {
        let want: Vec<f32> = match grads.get(var.as_tensor()) {
            Some(t) => t.flatten_all().and_then(|t| t.to_vec1()).expect("grad"),
            None => vec![0.0; g.len()],
        };
        if name.starts_with("critic") || name == "actor.log_std" {
            assert!(g.iter().all(|&v| v == 0.0), "{name} is not reached");
        }
        for (i, (w, f)) in want.iter().zip(g).enumerate() {
            assert!(
                (w - f).abs() <= 1e-5 + 1e-4 * w.abs(),
                "{name}[{i}]: candle {w}, fused {f}"
            );
        }
    }
}

#[test]
fn imitation_gradients_equal_candle_autograd_and_a_mean_past_its_bound_target_is_no_error() {
    use roverfly_learner::fused::FusedNet;
    let layout = ObsLayout::new(2, 3, 4);
    let cfg = tiny_cfg();
    let (net, vars) = ActorCritic::init(&cfg, &layout, 41).expect("init");
    let b = 7;
    let (x, mut t) = batch(&layout, b, 42);
    let mut params: Vec<Vec<f32>> = vars
        .iter()
        .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
        .collect();
    // Push the first action's mean well past +1 (the actor's output bias) and ask for +1
    // there: those entries are flown as +1 already.
    let names: Vec<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
    let out_bias = names
        .iter()
        .position(|n| *n == "actor.out.0.bias")
        .expect("actor output bias");
    params[out_bias][0] = 4.0;
    vars[out_bias]
        .1
        .set(
            &Tensor::from_slice(&params[out_bias], params[out_bias].len(), &Device::Cpu)
                .expect("t"),
        )
        .expect("set");
    for r in 0..b {
        t[r * layout.action_dim] = 1.0;
    }
    let dev = Device::Cpu;
    let coef = 0.7;
    let xt = Tensor::from_slice(&x, (b, layout.dim), &dev).expect("x");
    let mean = net.actor_mean(&xt).expect("mean");
    let mean_host: Vec<f32> = mean.flatten_all().and_then(|m| m.to_vec1()).expect("m");
    assert!(
        (0..b).all(|r| mean_host[r * layout.action_dim] > 1.5),
        "the bias should push the first mean past 1: {mean_host:?}"
    );
    // The reference: the squared error with the first action's entries masked out.
    let mask: Vec<f32> = (0..b * layout.action_dim)
        .map(|k| if k % layout.action_dim == 0 { 0.0 } else { 1.0 })
        .collect();
    let tt = Tensor::from_slice(&t, (b, layout.action_dim), &dev).expect("t");
    let mt = Tensor::from_slice(&mask, (b, layout.action_dim), &dev).expect("mask");
    let sq = mean
        .sub(&tt)
        .and_then(|e| e.mul(&mt))
        .and_then(|e| e.sqr())
        .and_then(|e| e.sum_all())
        .expect("sq");
    let loss = (sq.clone() * (coef / b as f64)).expect("loss");
    let grads = loss.backward().expect("backward");
    let want_error = f64::from(sq.to_scalar::<f32>().expect("scalar")) / b as f64;
    let fused = FusedNet::new(&cfg, &layout);
    let mut g: Vec<Vec<f32>> = params.iter().map(|p| vec![0.0; p.len()]).collect();
    let error = fused
        .add_imitation_grads(&mut g, &params, &x, &t, &[], coef)
        .expect("whole rows");
    assert_imitation_matches_autograd(&vars, &grads, &g, error, want_error);
    // Adding is adding: a second call doubles the gradient.
    let once = g.clone();
    fused
        .add_imitation_grads(&mut g, &params, &x, &t, &[], coef)
        .expect("whole rows");
    // Rows that do not match are refused, not a panic.
    assert!(fused
        .add_imitation_grads(&mut g, &params, &x[1..], &t, &[], coef)
        .is_err());
    for (a, b) in g.iter().flatten().zip(once.iter().flatten()) {
        assert!((a - 2.0 * b).abs() <= 1e-6 + 1e-5 * b.abs());
    }
}

/// `ppo.demonstrations.action_weights` weighs each action entry's squared error: the fused
/// gradient equals candle's autograd of `coef/b · Σ w_k (μ_k − t_k)²`, an entry of weight 0
/// teaches nothing (its targets can be anything), and weights of 1 are the unweighted term.
#[test]
fn weighted_imitation_gradients_equal_candle_autograd() {
    use roverfly_learner::fused::FusedNet;
    let layout = ObsLayout::new(2, 3, 4);
    let cfg = tiny_cfg();
    let (net, vars) = ActorCritic::init(&cfg, &layout, 43).expect("init");
    let b = 9;
    let (x, t) = batch(&layout, b, 44);
    let params: Vec<Vec<f32>> = vars
        .iter()
        .map(|(_, v)| v.flatten_all().and_then(|t| t.to_vec1()).expect("p"))
        .collect();
    let w = [0.5f32, 0.0, 1.0, 2.0];
    let coef = 0.3;
    let dev = Device::Cpu;
    let xt = Tensor::from_slice(&x, (b, layout.dim), &dev).expect("x");
    let tt = Tensor::from_slice(&t, (b, layout.action_dim), &dev).expect("t");
    let wt = Tensor::from_slice(&w, (1, layout.action_dim), &dev).expect("w");
    let sq = net
        .actor_mean(&xt)
        .and_then(|m| m.sub(&tt))
        .and_then(|e| e.sqr())
        .and_then(|e| e.broadcast_mul(&wt))
        .and_then(|e| e.sum_all())
        .expect("sq");
    let grads = (sq.clone() * (coef / b as f64))
        .and_then(|l| l.backward())
        .expect("backward");
    let want_error = f64::from(sq.to_scalar::<f32>().expect("scalar")) / b as f64;
    let fused = FusedNet::new(&cfg, &layout);
    let zeros = || -> Vec<Vec<f32>> { params.iter().map(|p| vec![0.0; p.len()]).collect() };
    let mut g = zeros();
    let error = fused
        .add_imitation_grads(&mut g, &params, &x, &t, &w, coef)
        .expect("whole rows");
    assert_imitation_matches_autograd(&vars, &grads, &g, error, want_error);
    // The weight-0 entry's targets change nothing, to the bit.
    let mut t2 = t.clone();
    for r in 0..b {
        t2[r * layout.action_dim + 1] = 0.9 - t2[r * layout.action_dim + 1];
    }
    let mut g2 = zeros();
    let error2 = fused
        .add_imitation_grads(&mut g2, &params, &x, &t2, &w, coef)
        .expect("whole rows");
    assert_eq!(error.to_bits(), error2.to_bits());
    assert_eq!(g, g2);
    // Weights of 1 are the unweighted term, to the bit.
    let (mut g3, mut g4) = (zeros(), zeros());
    let e3 = fused
        .add_imitation_grads(&mut g3, &params, &x, &t, &[1.0; 4], coef)
        .expect("whole rows");
    let e4 = fused
        .add_imitation_grads(&mut g4, &params, &x, &t, &[], coef)
        .expect("whole rows");
    assert_eq!((e3.to_bits(), &g3), (e4.to_bits(), &g4));
    // A weight list that does not fit the action is refused, not a panic.
    let e = fused
        .add_imitation_grads(&mut g3, &params, &x, &t, &[1.0; 3], coef)
        .expect_err("three weights for four entries");
    assert!(e.contains("3 entries for an action of 4"), "{e}");
}

/// PPO with `[ppo.demonstrations]` moves the deterministic action towards the demonstrated
/// one where the demonstrations were recorded; without them it does not.
#[test]
fn the_imitation_term_teaches_the_demonstrated_action() {
    use roverfly_common::policy::Demonstrations;
    use roverfly_learner::ppo::DemoConfig;
    let layout = ObsLayout::new(0, 1, 1);
    let policy = point_mass_policy();
    // The demonstration: at x > 0.5 (whatever the speed), full thrust away from the origin,
    // against what the task's own reward teaches.
    let mut demos = Demonstrations::with_layout(layout.clone(), "test");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let d = layout.dim;
    for _ in 0..200 {
        let mut o = vec![0.0f32; d];
        o[0] = 0.5 + 0.5 * rng.random::<f32>();
        o[1] = rng.random::<f32>() * 0.4 - 0.2;
        demos.push(&o, &[1.0]).expect("row");
    }
    let probe: Vec<f32> = demos.observations()[..20 * d].to_vec();
    let run = |with: bool| -> (f64, Vec<f64>) {
        let cfg = PpoConfig {
            lr: 3e-3,
            minibatch_size: 256,
            epochs: 2,
            demonstrations: with.then(|| DemoConfig {
                file: "unused-by-this-test.safetensors".into(),
                more_files: Vec::new(),
                coef: 2.0,
                schedule: Schedule::Constant,
                minibatch_size: 64,
                action_weights: Vec::new(),
            }),
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(cfg, &policy, &layout, 5, "test").expect("ppo");
        if with {
            ppo.set_demonstrations(demos.clone())
                .expect("demonstrations");
        }
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut errors = Vec::new();
        for _ in 0..15 {
            let mut p =
                ActingPolicy::from_snapshot(&ppo.snapshot().expect("snap")).expect("policy");
            let (chunk, _) = point_mass_rollout(&mut p, &layout, 16, 40, &mut rng, false);
            let st = ppo.update(&[chunk], 0.0).expect("update");
            errors.push(st.imitation_error);
        }
        let mut p = ActingPolicy::from_snapshot(&ppo.snapshot().expect("snap")).expect("policy");
        let out = p.act(&probe, 20, true, &mut rng).expect("act");
        let mean = out
            .actions
            .iter()
            .map(|&a| f64::from(a.clamp(-1.0, 1.0)))
            .sum::<f64>()
            / 20.0;
        (mean, errors)
    };
    let (with, errors) = run(true);
    let (without, plain) = run(false);
    eprintln!("mean action at the demonstrations: {with:.3} with, {without:.3} without; errors {errors:?}");
    assert!(
        plain.iter().all(|&e| e == 0.0),
        "no term, no error: {plain:?}"
    );
    assert!(
        errors[0] > 0.1,
        "the untrained policy is far from +1: {errors:?}"
    );
    assert!(
        errors[errors.len() - 1] < 0.25 * errors[0],
        "the imitation error falls: {errors:?}"
    );
    assert!(with > 0.8, "the demonstrated action is learnt: {with}");
    assert!(
        without < 0.0,
        "the task alone pushes towards the origin: {without}"
    );
}

/// `action_weights` reach the update: weights that do not fit the action stop it with an
/// error naming them (`TrainConfig` refuses them before a run starts), and a weight of 1 on
/// the only entry trains exactly as no weights.
#[test]
fn the_update_uses_the_configured_action_weights() {
    use roverfly_common::policy::Demonstrations;
    use roverfly_learner::ppo::DemoConfig;
    let layout = ObsLayout::new(0, 1, 1);
    let policy = point_mass_policy();
    let mut demos = Demonstrations::with_layout(layout.clone(), "test");
    for i in 0..50 {
        let mut o = vec![0.0f32; layout.dim];
        o[0] = 0.5 + 0.01 * i as f32;
        demos.push(&o, &[1.0]).expect("row");
    }
    let update = |weights: Vec<f64>| {
        let cfg = PpoConfig {
            minibatch_size: 256,
            epochs: 1,
            demonstrations: Some(DemoConfig {
                file: "unused-by-this-test.safetensors".into(),
                more_files: Vec::new(),
                coef: 1.0,
                schedule: Schedule::Constant,
                minibatch_size: 16,
                action_weights: weights,
            }),
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(cfg, &policy, &layout, 5, "test").expect("ppo");
        ppo.set_demonstrations(demos.clone())
            .expect("demonstrations");
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut p = ActingPolicy::from_snapshot(&ppo.snapshot().expect("snap")).expect("policy");
        let (chunk, _) = point_mass_rollout(&mut p, &layout, 8, 40, &mut rng, false);
        ppo.update(&[chunk], 0.0)
            .map(|st| (st.imitation_error, ppo.params().to_vec()))
    };
    let e = update(vec![1.0, 1.0]).expect_err("two weights for one action entry");
    assert!(e.to_string().contains("imitation weights"), "{e}");
    let (e1, p1) = update(vec![1.0]).expect("weight 1");
    let (e0, p0) = update(Vec::new()).expect("no weights");
    assert!(e1 > 0.0);
    assert_eq!((e1.to_bits(), p1), (e0.to_bits(), p0));
}

/// The term is refused where it cannot run, and a configured term needs its rows.
#[test]
fn demonstrations_are_refused_where_they_cannot_apply() {
    use roverfly_common::policy::Demonstrations;
    use roverfly_learner::ppo::{Backend, DemoConfig};
    let demo = DemoConfig {
        file: "d.safetensors".into(),
        more_files: Vec::new(),
        coef: 1.0,
        schedule: Schedule::Linear,
        minibatch_size: 32,
        action_weights: Vec::new(),
    };
    let with = |f: &dyn Fn(&mut PpoConfig)| {
        let mut c = PpoConfig {
            demonstrations: Some(demo.clone()),
            ..PpoConfig::default()
        };
        f(&mut c);
        c.validate().map_err(|e| e.to_string())
    };
    assert!(with(&|_| {}).is_ok());
    for (f, name) in [
        (
            &(|c: &mut PpoConfig| c.backend = Backend::Candle) as &dyn Fn(&mut PpoConfig),
            "ppo.demonstrations",
        ),
        (
            &|c: &mut PpoConfig| {
                if let Some(d) = c.demonstrations.as_mut() {
                    d.coef = f64::NAN;
                }
            },
            "ppo.demonstrations.coef",
        ),
        (
            &|c: &mut PpoConfig| {
                if let Some(d) = c.demonstrations.as_mut() {
                    d.minibatch_size = 0;
                }
            },
            "ppo.demonstrations.minibatch_size",
        ),
    ] {
        let e = with(f).expect_err("refused");
        assert!(e.contains(name), "{e}");
    }
    let layout = ObsLayout::new(1, 1, 2);
    let cfg = PpoConfig {
        demonstrations: Some(demo),
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(cfg, &tiny_cfg(), &layout, 1, "test").expect("ppo");
    // Rows of another observation layout mean nothing to this policy.
    let other = ObsLayout::new(2, 1, 2);
    let mut d = Demonstrations::with_layout(other.clone(), "test");
    d.push(&vec![0.0; other.dim], &[0.0, 0.0]).expect("row");
    let e = ppo.set_demonstrations(d).expect_err("layout");
    assert!(e.contains("layout"), "{e}");
    let e = ppo
        .set_demonstrations(Demonstrations::with_layout(layout.clone(), "empty"))
        .expect_err("empty");
    assert!(e.contains("no rows"), "{e}");
    // Configured but never given: the update says so rather than training without it.
    let (x, a) = batch(&layout, 8, 1);
    let chunk = TrajectoryChunk {
        num_envs: 8,
        steps: 1,
        obs_dim: layout.dim,
        action_dim: 2,
        obs: x,
        actions: a,
        log_probs: vec![-1.0; 8],
        values: vec![0.0; 8],
        rewards: vec![0.0; 8],
        terminated: vec![false; 8],
        truncated: vec![true; 8],
        truncation_values: vec![0.0; 8],
        last_values: vec![0.0; 8],
        ..TrajectoryChunk::default()
    };
    let e = ppo.update(&[chunk], 0.0).expect_err("no rows set");
    assert!(format!("{e}").contains("ppo.demonstrations"), "{e}");
    // And a learner without the section refuses rows it would not use.
    let mut plain = Ppo::new(PpoConfig::default(), &tiny_cfg(), &layout, 1, "test").expect("ppo");
    let mut d = Demonstrations::with_layout(layout.clone(), "test");
    d.push(&vec![0.0; layout.dim], &[0.0, 0.0]).expect("row");
    assert!(plain.set_demonstrations(d).is_err());
}
