//! Adam(W) over host-side f32 buffers, with its whole state (moments, step) exposed so a
//! checkpoint can carry it (candle-nn's AdamW keeps its state private).

use serde::{Deserialize, Serialize};

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε (the reference code: 1e-5).
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            weight_decay: 0.0,
        }
    }
}

/// Moments of every parameter, and the step count.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// Hyper-parameters.
    pub config: AdamConfig,
    /// Steps taken.
    pub step: u64,
    /// First moments, one buffer per parameter.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
}

impl Adam {
    /// Zero moments for parameters of the given sizes.
    pub fn new(config: AdamConfig, sizes: &[usize]) -> Self {
        Self {
            config,
            step: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One step: `params[i] -= lr · m̂ / (√v̂ + ε)` (+ decoupled decay) for gradients `grads`.
    pub fn update(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        self.update_threads(params, grads, lr, 1);
    }

    /// [`Self::update`] with the parameter tensors split over `threads` threads (the update
    /// is elementwise, so the result is the same at any thread count).
    pub fn update_threads(
        &mut self,
        params: &mut [Vec<f32>],
        grads: &[Vec<f32>],
        lr: f64,
        threads: usize,
    ) {
        self.update_scaled(params, grads, 1.0, lr, threads);
    }

    /// [`Self::update_threads`] for the gradients `scale · grads` (each product rounded to f32
    /// as a separate scaling pass would round it): gradient clipping without that pass.
    pub fn update_scaled(
        &mut self,
        params: &mut [Vec<f32>],
        grads: &[Vec<f32>],
        scale: f32,
        lr: f64,
        threads: usize,
    ) {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        let k = StepConsts {
            b1: c.beta1 as f32,
            b2: c.beta2 as f32,
            step: (lr / bc1) as f32,
            sq: bc2.sqrt() as f32,
            eps: c.eps as f32,
            decay: (lr * c.weight_decay) as f32,
            scale,
        };
        let mut work: Vec<_> = params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
            .map(|((p, g), (m, v))| (p, g, m, v))
            .collect();
        let total: usize = work.iter().map(|w| w.0.len()).sum();
        // Below ~100 k parameters a thread costs more than it saves.
        let threads = threads.clamp(1, (total / 100_000).max(1));
        if threads == 1 {
            work.into_iter()
                .for_each(|(p, g, m, v)| k.apply(p, g, m, v));
            return;
        }
        // Tensors into `threads` groups of about equal size, in order.
        let mut groups: Vec<Vec<_>> = (0..threads).map(|_| Vec::new()).collect();
        let mut acc = 0usize;
        for w in work.drain(..) {
            let gi = (acc * threads / total.max(1)).min(threads - 1);
            acc += w.0.len();
            groups[gi].push(w);
        }
        std::thread::scope(|s| {
            let mut it = groups.into_iter();
            let first = it.next();
            for g in it {
                s.spawn(move || g.into_iter().for_each(|(p, gr, m, v)| k.apply(p, gr, m, v)));
            }
            if let Some(g) = first {
                g.into_iter().for_each(|(p, gr, m, v)| k.apply(p, gr, m, v));
            }
        });
    }
}

/// The per-step constants of Adam.
#[derive(Debug, Clone, Copy)]
struct StepConsts {
    b1: f32,
    b2: f32,
    step: f32,
    sq: f32,
    eps: f32,
    decay: f32,
    /// The gradients' factor (the clipping scale; 1 leaves them as they are).
    scale: f32,
}

impl StepConsts {
    fn apply(self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let Self {
            b1,
            b2,
            step,
            sq,
            eps,
            decay,
            scale,
        } = self;
        // Zipped iterators (no bounds checks) let the compiler vectorise this; the arithmetic
        // and its order are the same for every element.
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = g * scale;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / (v.sqrt() / sq + eps) + decay * *p;
        }
    }
}

/// Scales `grads` so their global L2 norm is at most `max_norm`; returns the norm before.
pub fn clip_grad_norm(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let norm = grad_norm(grads);
    let k = clip_scale(norm, max_norm);
    if k != 1.0 {
        grads
            .iter_mut()
            .flat_map(|g| g.iter_mut())
            .for_each(|x| *x *= k);
    }
    norm
}

/// The global L2 norm of `grads`, in f64.
pub fn grad_norm(grads: &[Vec<f32>]) -> f64 {
    // Eight running sums (element i of each tensor into sum i mod 8), added in a fixed order
    // at the end: the same result every time, and a loop the compiler vectorises (one f64 sum
    // cannot be reordered).
    let mut acc = [0.0f64; 8];
    for g in grads {
        let mut it = g.chunks_exact(8);
        for c in &mut it {
            for (a, &x) in acc.iter_mut().zip(c) {
                *a += f64::from(x) * f64::from(x);
            }
        }
        for (a, &x) in acc.iter_mut().zip(it.remainder()) {
            *a += f64::from(x) * f64::from(x);
        }
    }
    acc.iter().sum::<f64>().sqrt()
}

/// The factor that brings gradients of global norm `norm` to at most `max_norm` (1 when they
/// are within it or `max_norm` is not positive).
pub fn clip_scale(norm: f64, max_norm: f64) -> f32 {
    if max_norm > 0.0 && norm > max_norm {
        (max_norm / (norm + 1e-6)) as f32
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_adam_step_is_lr_times_sign() {
        let mut opt = Adam::new(
            AdamConfig {
                eps: 1e-12,
                ..AdamConfig::default()
            },
            &[3],
        );
        let mut p = vec![vec![1.0f32, 2.0, 3.0]];
        opt.update(&mut p, &[vec![0.5, -2.0, 0.0]], 0.1);
        // After one step m̂ = g and v̂ = g², so each entry moves by lr·sign(g).
        assert!((p[0][0] - 0.9).abs() < 1e-6 && (p[0][1] - 2.1).abs() < 1e-6);
        assert_eq!(p[0][2], 3.0);
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let mut opt = Adam::new(AdamConfig::default(), &[2]);
        let mut p = vec![vec![3.0f32, -2.0]];
        for _ in 0..2000 {
            let g = vec![p[0].iter().map(|x| 2.0 * x).collect::<Vec<f32>>()];
            opt.update(&mut p, &g, 0.01);
        }
        assert!(p[0].iter().all(|x| x.abs() < 1e-2), "{:?}", p[0]);
    }

    #[test]
    fn a_scaled_update_equals_clipping_then_updating_bit_for_bit() {
        let sizes = [37usize, 1000];
        let grads: Vec<Vec<f32>> = sizes
            .iter()
            .map(|&n| {
                (0..n)
                    .map(|i| ((i * 7919) % 613) as f32 / 97.0 - 3.0)
                    .collect()
            })
            .collect();
        let params: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.25; n]).collect();
        let norm = grad_norm(&grads);
        let k = clip_scale(norm, 0.5);
        assert!(k < 1.0, "the test's gradients must be clipped ({norm})");
        let (mut a, mut b) = (
            Adam::new(AdamConfig::default(), &sizes),
            Adam::new(AdamConfig::default(), &sizes),
        );
        let (mut pa, mut pb) = (params.clone(), params);
        for _ in 0..3 {
            let mut g = grads.clone();
            assert_eq!(clip_grad_norm(&mut g, 0.5), norm);
            a.update(&mut pa, &g, 1e-3);
            b.update_scaled(&mut pb, &grads, k, 1e-3, 2);
        }
        assert_eq!(pa, pb);
        assert_eq!((a.m, a.v), (b.m, b.v));
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let mut g = vec![vec![3.0f32], vec![4.0]];
        let n = clip_grad_norm(&mut g, 0.5);
        assert!((n - 5.0).abs() < 1e-9);
        let after = (g[0][0].powi(2) + g[1][0].powi(2)).sqrt();
        assert!((after - 0.5).abs() < 1e-5, "{after}");
    }
}
