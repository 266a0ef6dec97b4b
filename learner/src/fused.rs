//! A hand-written forward and backward pass of the actor–critic and the PPO loss, on `gemm`
//! directly: the training fast path. It computes exactly what the Candle network and
//! [`crate::ppo::losses`] compute (tested against Candle's autograd), without an autograd
//! graph: one buffer per activation, SiLU's derivative in one pass, no gradient for the
//! observation.
//!
//! Parameters are host `f32` buffers in [`ActorCritic::parameter_shapes`] order; layer `W` is
//! `[out, in]` row-major and a layer computes `y = x Wᵀ + b`.

use std::sync::Mutex;

use roverfly_common::env::ObsLayout;
/// The observation rows of a minibatch: `[b, d]` in order, or rows of a larger batch.
pub use roverfly_common::policy::bf16::InputRows as Rows;
use roverfly_common::policy::bf16::{Bf16Net, PackedNet, Workspace};
use roverfly_common::policy::{ActorCritic, PolicyConfig};
use roverfly_kernels::Kernel;

use crate::ppo::PpoConfig;

/// `C[m×n] = A[m×k] · B[k×n]` (or `+=` with `accumulate`); each operand as (slice, row
/// stride, column stride). Panics on an out-of-bounds view, which would be a bug here.
#[allow(clippy::too_many_arguments)]
fn matmul(
    c: &mut [f32],
    (c_rs, c_cs): (usize, usize),
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        last(m, n, c_rs, c_cs) < c.len(),
        "matmul: C view out of bounds"
    );
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    assert!(
        last(m, k, a_rs, a_cs) < a.len(),
        "matmul: A view out of bounds"
    );
    assert!(
        last(k, n, b_rs, b_cs) < b.len(),
        "matmul: B view out of bounds"
    );
    // SAFETY: every element the views address lies inside its slice (checked above); `c` does
    // not alias `a` or `b` (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            c_cs as isize,
            c_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[derive(Debug, Clone, Copy)]
struct Layer {
    out: usize,
    inp: usize,
    w: usize,
    b: usize,
    act: bool,
}

#[derive(Debug, Clone)]
struct Head {
    hist: Vec<Layer>,
    prev: Vec<Layer>,
    trunk: Vec<Layer>,
    out: Layer,
}

/// Activations of one layer chain: the input view and each layer's pre-activation and output.
#[derive(Debug, Default)]
struct ChainCache {
    pre: Vec<Vec<f32>>,
    /// σ(pre) of activated layers (empty for the output layer), kept for the backward pass.
    sig: Vec<Vec<f32>>,
    post: Vec<Vec<f32>>,
}

/// The fused network: layer indices into the parameter list.
#[derive(Debug, Clone)]
pub struct FusedNet {
    d: usize,
    a: usize,
    present: usize,
    hist: usize,
    prev: usize,
    actor: Head,
    critic: Head,
    log_std: usize,
    sizes: Vec<usize>,
    /// The mixed-precision path, when chosen: the layer plan and one workspace per thread.
    bf16: Option<Bf16Path>,
}

#[derive(Debug)]
struct Bf16Path {
    net: Bf16Net,
    /// The packed weights (rewritten every minibatch) and, per thread, a workspace and (for
    /// threads after the first) the buffers its gradients are summed in.
    workspaces: Mutex<(PackedNet, Vec<ThreadBuffers>)>,
}

/// One thread's workspace and the buffers its share of the gradients is summed in.
type ThreadBuffers = (Workspace, Vec<Vec<f32>>);

impl Clone for Bf16Path {
    fn clone(&self) -> Self {
        Self {
            net: self.net.clone(),
            workspaces: Mutex::new((PackedNet::default(), Vec::new())),
        }
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl FusedNet {
    /// The layer structure of `cfg` on `layout` (the same as [`ActorCritic`]'s).
    pub fn new(cfg: &PolicyConfig, layout: &ObsLayout) -> Self {
        let shapes = ActorCritic::parameter_shapes(cfg, layout);
        let idx = |name: &str| shapes.iter().position(|(n, _)| n == name);
        let head = |h: &str| {
            let mut out = Head {
                hist: Vec::new(),
                prev: Vec::new(),
                trunk: Vec::new(),
                out: Layer {
                    out: 0,
                    inp: 0,
                    w: 0,
                    b: 0,
                    act: false,
                },
            };
            for (part, act) in [
                ("history_encoder", true),
                ("preview_encoder", true),
                ("trunk", true),
                ("out", false),
            ] {
                let mut k = 0;
                while let Some(w) = idx(&format!("{h}.{part}.{k}.weight")) {
                    let b = idx(&format!("{h}.{part}.{k}.bias")).unwrap_or(w + 1);
                    let l = Layer {
                        out: shapes[w].1[0],
                        inp: shapes[w].1[1],
                        w,
                        b,
                        act,
                    };
                    match part {
                        "history_encoder" => out.hist.push(l),
                        "preview_encoder" => out.prev.push(l),
                        "trunk" => out.trunk.push(l),
                        _ => out.out = l,
                    }
                    k += 1;
                }
            }
            out
        };
        Self {
            d: layout.dim,
            a: layout.action_dim,
            present: layout.present_len(),
            hist: layout.history_len(),
            prev: layout.preview_len(),
            actor: head("actor"),
            critic: head("critic"),
            log_std: shapes.len() - 1,
            sizes: shapes.iter().map(|(_, s)| s.iter().product()).collect(),
            bf16: None,
        }
    }

    /// The same network on bf16 products with f32 accumulation, run by `kernel`
    /// ([`roverfly_common::policy::bf16`]).
    pub fn bf16(cfg: &PolicyConfig, layout: &ObsLayout, kernel: Kernel) -> Self {
        Self {
            bf16: Some(Bf16Path {
                net: Bf16Net::new(cfg, layout, kernel),
                workspaces: Mutex::new((PackedNet::default(), Vec::new())),
            }),
            ..Self::new(cfg, layout)
        }
    }

    /// The bf16 kernel, if this is the mixed-precision path.
    pub fn kernel(&self) -> Option<Kernel> {
        self.bf16.as_ref().map(|b| b.net.kernel())
    }

    /// Runs `layers` on the `b × layers[0].inp` input view `x` (row stride `ld`, starting at
    /// `off`).
    fn chain_forward(
        &self,
        p: &[Vec<f32>],
        layers: &[Layer],
        x: &[f32],
        ld: usize,
        off: usize,
        b: usize,
    ) -> ChainCache {
        let mut c = ChainCache::default();
        for (i, l) in layers.iter().enumerate() {
            let mut y = vec![0.0f32; b * l.out];
            {
                let (inp, ild, ioff): (&[f32], usize, usize) = if i == 0 {
                    (x, ld, off)
                } else {
                    (&c.post[i - 1], layers[i - 1].out, 0)
                };
                matmul(
                    &mut y,
                    (l.out, 1),
                    &inp[ioff..],
                    (ild, 1),
                    &p[l.w],
                    (1, l.inp),
                    (b, l.out, l.inp),
                    false,
                );
            }
            let bias = &p[l.b];
            for row in y.chunks_exact_mut(l.out) {
                for (v, bb) in row.iter_mut().zip(bias) {
                    *v += bb;
                }
            }
            let (sig, post) = if l.act {
                let sig: Vec<f32> = y.iter().map(|&v| sigmoid(v)).collect();
                let post = y.iter().zip(&sig).map(|(v, s)| v * s).collect();
                (sig, post)
            } else {
                (Vec::new(), y.clone())
            };
            c.pre.push(y);
            c.sig.push(sig);
            c.post.push(post);
        }
        c
    }

    /// Back-propagates `dy` (the gradient of the chain's last output) into `grads`; returns
    /// the gradient of the chain's input when `need_input`.
    #[allow(clippy::too_many_arguments)]
    fn chain_backward(
        &self,
        p: &[Vec<f32>],
        grads: &mut [Vec<f32>],
        layers: &[Layer],
        cache: &ChainCache,
        x: &[f32],
        ld: usize,
        off: usize,
        b: usize,
        mut dy: Vec<f32>,
        need_input: bool,
    ) -> Option<Vec<f32>> {
        for i in (0..layers.len()).rev() {
            let l = layers[i];
            if l.act {
                for ((g, &z), &s) in dy.iter_mut().zip(&cache.pre[i]).zip(&cache.sig[i]) {
                    *g *= s * (1.0 + z * (1.0 - s));
                }
            }
            let (inp, ild, ioff): (&[f32], usize, usize) = if i == 0 {
                (x, ld, off)
            } else {
                (&cache.post[i - 1], layers[i - 1].out, 0)
            };
            // dW[out×in] += dyᵀ · input.
            matmul(
                &mut grads[l.w],
                (l.inp, 1),
                &dy,
                (1, l.out),
                &inp[ioff..],
                (ild, 1),
                (l.out, l.inp, b),
                true,
            );
            let gb = &mut grads[l.b];
            for row in dy.chunks_exact(l.out) {
                for (g, v) in gb.iter_mut().zip(row) {
                    *g += v;
                }
            }
            if i > 0 || need_input {
                let mut dx = vec![0.0f32; b * l.inp];
                matmul(
                    &mut dx,
                    (l.inp, 1),
                    &dy,
                    (l.out, 1),
                    &p[l.w],
                    (l.inp, 1),
                    (b, l.inp, l.out),
                    false,
                );
                dy = dx;
            } else {
                return None;
            }
        }
        Some(dy)
    }

    /// The (offset, length, layers) of the history and preview blocks a head reads.
    fn blocks<'h>(&self, h: &'h Head) -> [(usize, usize, &'h [Layer]); 2] {
        [
            (self.present, self.hist, &h.hist),
            (self.present + self.hist, self.prev, &h.prev),
        ]
    }

    /// A head's forward pass; returns its output `[b, out]` and what backward needs. A block
    /// with no encoder goes into the trunk raw (the reference code's flat MLP).
    fn head_forward(&self, p: &[Vec<f32>], h: &Head, x: &[f32], b: usize) -> (Vec<f32>, HeadCache) {
        let mut encoders = Vec::new();
        let mut zin = self.present;
        for (off, len, layers) in self.blocks(h) {
            if len == 0 {
                encoders.push(None);
            } else if layers.is_empty() {
                zin += len;
                encoders.push(None);
            } else {
                zin += layers[layers.len() - 1].out;
                encoders.push(Some(self.chain_forward(p, layers, x, self.d, off, b)));
            }
        }
        let mut z = vec![0.0f32; b * zin];
        for r in 0..b {
            let row = &mut z[r * zin..(r + 1) * zin];
            let xr = &x[r * self.d..(r + 1) * self.d];
            row[..self.present].copy_from_slice(&xr[..self.present]);
            let mut k = self.present;
            for ((off, len, _), enc) in self.blocks(h).into_iter().zip(&encoders) {
                if len == 0 {
                    continue;
                }
                match enc {
                    Some(c) => {
                        let e = c.post.last().map_or(&[][..], |v| v.as_slice());
                        let w = e.len() / b;
                        row[k..k + w].copy_from_slice(&e[r * w..(r + 1) * w]);
                        k += w;
                    }
                    None => {
                        row[k..k + len].copy_from_slice(&xr[off..off + len]);
                        k += len;
                    }
                }
            }
        }
        let mut layers = h.trunk.clone();
        layers.push(h.out);
        let ct = self.chain_forward(p, &layers, &z, zin, 0, b);
        let out = ct.post.last().cloned().unwrap_or_default();
        (
            out,
            HeadCache {
                encoders,
                z,
                zin,
                trunk: ct,
            },
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn head_backward(
        &self,
        p: &[Vec<f32>],
        grads: &mut [Vec<f32>],
        h: &Head,
        c: &HeadCache,
        x: &[f32],
        b: usize,
        dout: Vec<f32>,
    ) {
        let mut layers = h.trunk.clone();
        layers.push(h.out);
        let need = c.encoders.iter().any(Option::is_some);
        let dz = self.chain_backward(p, grads, &layers, &c.trunk, &c.z, c.zin, 0, b, dout, need);
        let Some(dz) = dz else { return };
        let mut k = self.present;
        for ((off, len, enc_layers), enc) in self.blocks(h).into_iter().zip(&c.encoders) {
            if len == 0 {
                continue;
            }
            match enc {
                Some(cache) => {
                    let w = enc_layers[enc_layers.len() - 1].out;
                    let mut de = vec![0.0f32; b * w];
                    for r in 0..b {
                        de[r * w..(r + 1) * w]
                            .copy_from_slice(&dz[r * c.zin + k..r * c.zin + k + w]);
                    }
                    self.chain_backward(p, grads, enc_layers, cache, x, self.d, off, b, de, false);
                    k += w;
                }
                None => k += len,
            }
        }
    }

    /// Gradients (in parameter order) of the PPO loss of one minibatch of normalised
    /// observations `x` `[b, d]`, and the loss statistics: the same quantities as
    /// [`crate::ppo::losses`].
    ///
    /// `cfg.threads` splits the minibatch into that many row blocks, each run on its own
    /// thread; their gradients are summed in block order, so a given thread count always
    /// gives the same result (and any count the same up to float summation order).
    #[allow(clippy::too_many_arguments)]
    pub fn loss_and_grads(
        &self,
        p: &[Vec<f32>],
        x: &[f32],
        actions: &[f32],
        old_log_probs: &[f32],
        advantages: &[f32],
        returns: &[f32],
        old_values: &[f32],
        clip: f64,
        cfg: &PpoConfig,
    ) -> (Vec<Vec<f32>>, FusedStats) {
        self.loss_and_grads_of(
            p,
            Rows::Contiguous(x),
            actions,
            old_log_probs,
            advantages,
            returns,
            old_values,
            clip,
            cfg,
        )
    }

    /// [`Self::loss_and_grads`] with the minibatch's observations given as rows of a larger
    /// batch: each thread gathers its own rows.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_and_grads_of(
        &self,
        p: &[Vec<f32>],
        x: Rows<'_>,
        actions: &[f32],
        old_log_probs: &[f32],
        advantages: &[f32],
        returns: &[f32],
        old_values: &[f32],
        clip: f64,
        cfg: &PpoConfig,
    ) -> (Vec<Vec<f32>>, FusedStats) {
        let mut grads = Vec::new();
        let st = self.loss_and_grads_into(
            &mut grads,
            p,
            x,
            (actions, old_log_probs, advantages, returns, old_values),
            clip,
            cfg,
        );
        (grads, st)
    }

    /// [`Self::loss_and_grads_of`] into `grads` (one buffer per parameter, resized as needed):
    /// on the bf16 path a caller that keeps `grads` between minibatches allocates no gradient
    /// buffers (only a few small per-chunk vectors).
    /// `samples` are the actions, behaviour log-probs, advantages, returns and behaviour
    /// values.
    pub fn loss_and_grads_into(
        &self,
        grads: &mut Vec<Vec<f32>>,
        p: &[Vec<f32>],
        x: Rows<'_>,
        samples: SampleRows<'_>,
        clip: f64,
        cfg: &PpoConfig,
    ) -> FusedStats {
        let b = samples.1.len();
        // Below a few hundred rows a thread costs more than it saves.
        let parts = cfg.threads.clamp(1, (b / 128).max(1));
        let rows = b.div_ceil(parts);
        let (d, a) = (self.d, self.a);
        let block = |k: usize| k * rows..((k + 1) * rows).min(b);
        let rows_of = |r: std::ops::Range<usize>| -> std::borrow::Cow<'_, [f32]> {
            match x {
                Rows::Contiguous(x) => std::borrow::Cow::Borrowed(&x[r.start * d..r.end * d]),
                _ => {
                    let mut out = Vec::with_capacity(r.len() * d);
                    for i in r {
                        x.extend_row(i, d, &mut out);
                    }
                    std::borrow::Cow::Owned(out)
                }
            }
        };
        let mut st = match &self.bf16 {
            None => {
                let mut states = vec![((), Vec::new()); parts];
                split_rows(grads, &mut states, |k, _, g| {
                    let r = block(k);
                    let (gk, st) = self.partial(
                        p,
                        &rows_of(r.clone()),
                        sample_rows(samples, r, a),
                        clip,
                        cfg,
                        b,
                    );
                    *g = gk;
                    st
                })
            }
            Some(path) => {
                // A poisoned lock only means an earlier update panicked; the buffers are
                // rewritten before use (and each pass starts new gradient sums).
                let mut guard = path.workspaces.lock().unwrap_or_else(|e| e.into_inner());
                let (packed, ws) = &mut *guard;
                path.net.pack_into_threads(p, true, packed, parts);
                let packed = &*packed;
                ws.resize_with(parts, Default::default);
                split_rows(grads, ws, |k, w, g| {
                    let r = block(k);
                    self.partial_bf16(
                        &path.net,
                        packed,
                        w,
                        g,
                        p,
                        x.sub(r.clone(), d),
                        sample_rows(samples, r, a),
                        clip,
                        cfg,
                        b,
                    )
                })
            }
        };
        let log_std = &p[self.log_std];
        let ln2pi = (2.0 * std::f64::consts::PI).ln();
        let sum_log_std: f64 = log_std.iter().map(|&s| f64::from(s)).sum();
        st.entropy = sum_log_std + 0.5 * self.a as f64 * (1.0 + ln2pi);
        for g in grads[self.log_std].iter_mut() {
            *g -= cfg.ent_coef as f32;
        }
        st
    }

    /// Adds to `grads` the gradient of the behaviour-cloning term
    /// `coef · (1/b) Σ_i Σ_k w_k (μ_k(x_i) − t_ik)²` over `b` rows of normalised observations `x`
    /// and target actions `targets` `[b, a]`, with `weights` `w` one per action entry (empty:
    /// 1 each), and returns the term's weighted mean squared error (before `coef`; refused
    /// unless `x` and `targets` hold the same number of whole rows and `weights` is empty or
    /// one per action entry). A mean
    /// beyond the action bound that its target sits at is flown as that bound,
    /// so it counts as no error there. Only the actor's mean is reached (f32 arithmetic on
    /// either path: the rows are few next to a PPO minibatch).
    pub fn add_imitation_grads(
        &self,
        grads: &mut [Vec<f32>],
        p: &[Vec<f32>],
        x: &[f32],
        targets: &[f32],
        weights: &[f32],
        coef: f64,
    ) -> Result<f64, String> {
        let a = self.a;
        if !weights.is_empty() && weights.len() != a {
            return Err(format!(
                "imitation weights: {} entries for an action of {a}",
                weights.len()
            ));
        }
        let b = targets.len() / a.max(1);
        if targets.len() != b * a || x.len() != b * self.d {
            return Err(format!(
                "imitation rows: {} observation and {} target entries, not whole rows of {} and {}",
                x.len(),
                targets.len(),
                self.d,
                a
            ));
        }
        if b == 0 {
            return Ok(0.0);
        }
        let (mean, cache) = self.head_forward(p, &self.actor, x, b);
        let scale = 2.0 * coef / b as f64;
        let mut sq = 0.0f64;
        let dmean: Vec<f32> = mean
            .iter()
            .zip(targets)
            .enumerate()
            .map(|(k, (&m, &t))| {
                let (m, t) = (f64::from(m), f64::from(t));
                let w = weights.get(k % a).map_or(1.0, |&w| f64::from(w));
                let e = if (t >= 1.0 && m > t) || (t <= -1.0 && m < t) {
                    0.0
                } else {
                    m - t
                };
                sq += w * e * e;
                (scale * w * e) as f32
            })
            .collect();
        self.head_backward(p, grads, &self.actor, &cache, x, b, dmean);
        Ok(sq / b as f64)
    }

    /// The loss terms and gradients of rows `x` of a minibatch of `norm` rows, without the
    /// entropy bonus (which does not depend on the rows).
    #[allow(clippy::too_many_arguments)]
    fn partial(
        &self,
        p: &[Vec<f32>],
        x: &[f32],
        samples: SampleRows<'_>,
        clip: f64,
        cfg: &PpoConfig,
        norm: usize,
    ) -> (Vec<Vec<f32>>, FusedStats) {
        let b = samples.1.len();
        let mut grads: Vec<Vec<f32>> = self.sizes.iter().map(|&n| vec![0.0; n]).collect();
        let (mean, ca) = self.head_forward(p, &self.actor, x, b);
        let (value, cc) = self.head_forward(p, &self.critic, x, b);
        let (dmean, dvalue, st) = output_grads(
            &mean,
            &value,
            &p[self.log_std],
            &mut grads[self.log_std],
            samples,
            clip,
            cfg,
            norm,
        );
        self.head_backward(p, &mut grads, &self.actor, &ca, x, b, dmean);
        self.head_backward(p, &mut grads, &self.critic, &cc, x, b, dvalue);
        (grads, st)
    }

    /// [`Self::partial`] on the bf16 path, into `grads` (its buffers reused).
    #[allow(clippy::too_many_arguments)]
    fn partial_bf16(
        &self,
        net: &Bf16Net,
        packed: &PackedNet,
        ws: &mut Workspace,
        grads: &mut Vec<Vec<f32>>,
        p: &[Vec<f32>],
        x: Rows<'_>,
        samples: SampleRows<'_>,
        clip: f64,
        cfg: &PpoConfig,
        norm: usize,
    ) -> FusedStats {
        // Sums an interrupted earlier pass may have left in the workspace are not ours.
        ws.discard_grads();
        grads.resize_with(self.sizes.len(), Vec::new);
        grads.iter_mut().for_each(Vec::clear);
        grads[self.log_std].resize(self.sizes[self.log_std], 0.0);
        let b = samples.1.len();
        let (d, a) = (self.d, self.a);
        let chunk = bf16_chunk_rows();
        let mut st = FusedStats::default();
        let mut dls = vec![0.0f32; a];
        for r0 in (0..b).step_by(chunk) {
            let r = r0..(r0 + chunk).min(b);
            let (mean, value) = net.forward_rows(packed, ws, x.sub(r.clone(), d));
            let (dmean, dvalue, sc) = output_grads(
                &mean,
                &value,
                &p[self.log_std],
                &mut dls,
                sample_rows(samples, r, a),
                clip,
                cfg,
                norm,
            );
            for (g, v) in grads[self.log_std].iter_mut().zip(&dls) {
                *g += v;
            }
            st.add(&sc);
            net.backward(packed, ws, &dmean, &dvalue);
        }
        net.take_grads(ws, grads);
        for (g, &n) in grads.iter_mut().zip(&self.sizes) {
            // A parameter the loss does not reach (none in this network) has zero gradient.
            if g.is_empty() {
                g.resize(n, 0.0);
            }
        }
        st
    }
}

/// Runs `work(k, state_k, grads_k)` for the row blocks `k = 0..states.len()`: block 0 on this
/// thread into `grads`, the others on scoped threads into their own buffers (the second part of
/// their state, kept by the caller between calls). Their gradients and statistics are then
/// added to block 0's in block order, so a given thread count always gives the same result.
fn split_rows<S: Send>(
    grads: &mut Vec<Vec<f32>>,
    states: &mut [(S, Vec<Vec<f32>>)],
    work: impl Fn(usize, &mut S, &mut Vec<Vec<f32>>) -> FusedStats + Sync,
) -> FusedStats {
    let Some(((s0, _), rest)) = states.split_first_mut() else {
        return FusedStats::default();
    };
    if rest.is_empty() {
        return work(0, s0, grads);
    }
    let (mut st, rest_st) = std::thread::scope(|scope| {
        let work = &work;
        let handles: Vec<_> = rest
            .iter_mut()
            .enumerate()
            .map(|(i, (s, g))| scope.spawn(move || work(i + 1, s, g)))
            .collect();
        let st = work(0, s0, grads);
        // A worker cannot panic short of a bug in the arithmetic; re-raise it here.
        let rest_st: Vec<FusedStats> = handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect();
        (st, rest_st)
    });
    for ((_, gk), sk) in rest.iter().zip(&rest_st) {
        for (acc, part) in grads.iter_mut().zip(gk) {
            acc.iter_mut().zip(part).for_each(|(a, b)| *a += b);
        }
        st.add(sk);
    }
    st
}

/// A minibatch's per-sample inputs: actions, behaviour log-probs, advantages, returns and
/// behaviour values.
pub type SampleRows<'a> = (&'a [f32], &'a [f32], &'a [f32], &'a [f32], &'a [f32]);

/// Rows `r` of a minibatch's per-sample inputs (`a` actions per sample).
fn sample_rows(s: SampleRows<'_>, r: std::ops::Range<usize>, a: usize) -> SampleRows<'_> {
    (
        &s.0[r.start * a..r.end * a],
        &s.1[r.clone()],
        &s.2[r.clone()],
        &s.3[r.clone()],
        &s.4[r],
    )
}

/// The PPO loss of rows of a minibatch of `norm` rows from the network's outputs `mean`
/// `[b, a]` and `value` `[b]`: its derivatives at the outputs (dmean, dvalue), the
/// log-std gradient (written into `dlog_std_out`) and the loss statistics, without the
/// entropy bonus (which does not depend on the rows). Computed in f64.
#[allow(clippy::too_many_arguments)]
fn output_grads(
    mean: &[f32],
    value: &[f32],
    log_std: &[f32],
    dlog_std_out: &mut [f32],
    (actions, old_log_probs, advantages, returns, old_values): SampleRows<'_>,
    clip: f64,
    cfg: &PpoConfig,
    norm: usize,
) -> (Vec<f32>, Vec<f32>, FusedStats) {
    let b = old_log_probs.len();
    let a = log_std.len();
    let inv_var: Vec<f64> = log_std
        .iter()
        .map(|&s| (-2.0 * f64::from(s)).exp())
        .collect();
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    let sum_log_std: f64 = log_std.iter().map(|&s| f64::from(s)).sum();
    let bf = norm as f64;
    let (lo, hi) = (1.0 - clip, 1.0 + clip);
    let mut dmean = vec![0.0f32; b * a];
    let mut dlog_std = vec![0.0f64; a];
    let mut st = FusedStats::default();
    for i in 0..b {
        let mut q = 0.0f64;
        for j in 0..a {
            let d = f64::from(actions[i * a + j]) - f64::from(mean[i * a + j]);
            q += d * d * inv_var[j];
        }
        let logp = -0.5 * q - sum_log_std - 0.5 * a as f64 * ln2pi;
        let log_ratio = logp - f64::from(old_log_probs[i]);
        let r = log_ratio.exp();
        let adv = f64::from(advantages[i]);
        let unclipped = -adv * r;
        let clipped = -adv * r.clamp(lo, hi);
        st.policy += unclipped.max(clipped) / bf;
        st.approx_kl += (r - 1.0 - log_ratio) / bf;
        if (r - 1.0).abs() > clip {
            st.clipfrac += 1.0 / bf;
        }
        st.ratio_dev_mean += (r - 1.0).abs() / bf;
        st.ratio_dev_max = st.ratio_dev_max.max((r - 1.0).abs());
        // d max(u, c)/d logp: the unclipped branch carries the gradient when it is the
        // larger (or they are equal, inside the clip range); the clipped one is constant.
        let g = if unclipped >= clipped {
            -adv * r / bf
        } else {
            0.0
        };
        for j in 0..a {
            let d = f64::from(actions[i * a + j]) - f64::from(mean[i * a + j]);
            dmean[i * a + j] = (g * d * inv_var[j]) as f32;
            dlog_std[j] += g * (d * d * inv_var[j] - 1.0);
        }
    }
    let mut dvalue = vec![0.0f32; b];
    for i in 0..b {
        let v = f64::from(value[i]);
        let ret = f64::from(returns[i]);
        let (loss, grad) = match cfg.value_clip {
            None => ((v - ret).powi(2), 2.0 * (v - ret)),
            Some(c) => {
                let ov = f64::from(old_values[i]);
                let vc = ov + (v - ov).clamp(-c, c);
                let (la, lb) = ((v - ret).powi(2), (vc - ret).powi(2));
                if la >= lb {
                    (la, 2.0 * (v - ret))
                } else if (v - ov).abs() < c {
                    (lb, 2.0 * (vc - ret))
                } else {
                    (lb, 0.0)
                }
            }
        };
        st.value += loss / bf;
        dvalue[i] = (cfg.vf_coef * grad / bf) as f32;
    }
    for (g, d) in dlog_std_out.iter_mut().zip(&dlog_std) {
        *g = *d as f32;
    }
    (dmean, dvalue, st)
}

/// A head's activations.
#[derive(Debug)]
struct HeadCache {
    encoders: Vec<Option<ChainCache>>,
    z: Vec<f32>,
    zin: usize,
    trunk: ChainCache,
}

/// Rows of a thread's share of a minibatch that the bf16 path runs forward and backward at
/// a time: small enough that a chunk's activations stay in the core's cache between the
/// forward and the backward pass (`ROVERFLY_BF16_CHUNK` overrides, for measurement).
fn bf16_chunk_rows() -> usize {
    static ROWS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *ROWS.get_or_init(|| {
        std::env::var("ROVERFLY_BF16_CHUNK")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&n| n >= 32)
            .unwrap_or(256)
    })
}

impl FusedStats {
    /// Adds the statistics of other rows of the same minibatch (sums; the largest ratio
    /// deviation).
    fn add(&mut self, o: &FusedStats) {
        self.policy += o.policy;
        self.value += o.value;
        self.approx_kl += o.approx_kl;
        self.clipfrac += o.clipfrac;
        self.ratio_dev_mean += o.ratio_dev_mean;
        self.ratio_dev_max = self.ratio_dev_max.max(o.ratio_dev_max);
    }
}

/// Loss statistics of one minibatch.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FusedStats {
    /// Clipped surrogate.
    pub policy: f64,
    /// Value loss (before vf_coef).
    pub value: f64,
    /// Entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Clipped fraction.
    pub clipfrac: f64,
    /// Mean |ratio − 1| over the minibatch.
    pub ratio_dev_mean: f64,
    /// Largest |ratio − 1| in the minibatch.
    pub ratio_dev_max: f64,
}
