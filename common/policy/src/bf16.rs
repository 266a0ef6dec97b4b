//! The actor–critic on bf16 matrix products with f32 accumulation ([`roverfly_kernels`]): the
//! mixed-precision fast path for acting and learning.
//!
//! Parameters stay f32 (the master copy, in [`ActorCritic::parameter_shapes`] order); each
//! version is packed once into bf16 operands ([`PackedNet`]), which the learner's threads and
//! an actor's forward pass share. Activations are bf16 where they feed a product and f32
//! elsewhere (pre-activations, σ, the loss and every gradient sum). The forward pass of a row
//! does not depend on the other rows of its batch, so an actor acting on 32 environments and
//! the learner on a 1024-row minibatch compute bitwise the same outputs for the same row.
//!
//! Every dimension is padded to a multiple of 32 with zeros; padded columns carry exact zeros
//! through forward and backward, padded rows carry zero gradient.

use roverfly_kernels::bf16::{convert_slice, interleave_rows};
use roverfly_kernels::vmath::{bias_row, dz_stripe, silu_forward_stripe, STRIPE};
use roverfly_kernels::{gemm_bf16, padded, AlignedVec, Bf16, Kernel};

use super::{ActorCritic, PolicyConfig};
use roverfly_env::ObsLayout;

/// The observation rows a forward pass reads: `[b, d]` in order, or rows `index` of a larger
/// batch (the learner's shuffled minibatches, converted to bf16 straight from the batch).
#[derive(Debug, Clone, Copy)]
pub enum InputRows<'a> {
    /// `[b, d]`, in order.
    Contiguous(&'a [f32]),
    /// Rows `index` of `batch` (`[n, d]`).
    Gather {
        /// The whole batch.
        batch: &'a [f32],
        /// The rows to read, in order.
        index: &'a [usize],
    },
    /// Rows `index` of a batch already rounded to bf16 (`[n, d]`; the learner converts its
    /// batch once per update instead of once per epoch: the same values).
    GatherBf16 {
        /// The whole batch, as bf16.
        batch: &'a [Bf16],
        /// The rows to read, in order.
        index: &'a [usize],
    },
}

/// One row of [`InputRows`].
enum Row<'a> {
    F32(&'a [f32]),
    Bf16(&'a [Bf16]),
}

impl<'a> InputRows<'a> {
    /// Rows `r` of these rows.
    pub fn sub(self, r: std::ops::Range<usize>, d: usize) -> InputRows<'a> {
        match self {
            InputRows::Contiguous(x) => InputRows::Contiguous(&x[r.start * d..r.end * d]),
            InputRows::Gather { batch, index } => InputRows::Gather {
                batch,
                index: &index[r],
            },
            InputRows::GatherBf16 { batch, index } => InputRows::GatherBf16 {
                batch,
                index: &index[r],
            },
        }
    }

    /// The number of rows.
    fn len(&self, d: usize) -> usize {
        match self {
            InputRows::Contiguous(x) => x.len() / d.max(1),
            InputRows::Gather { index, .. } | InputRows::GatherBf16 { index, .. } => index.len(),
        }
    }

    /// Row `r` as f32 (bf16 rows widened exactly), appended to `out`.
    pub fn extend_row(&self, r: usize, d: usize, out: &mut Vec<f32>) {
        match self.row(r, d) {
            Row::F32(x) => out.extend_from_slice(x),
            Row::Bf16(x) => out.extend(x.iter().map(|&v| roverfly_kernels::bf16_to_f32(v))),
        }
    }

    /// Row `r`, `d` wide.
    fn row(&self, r: usize, d: usize) -> Row<'a> {
        match *self {
            InputRows::Contiguous(x) => Row::F32(&x[r * d..(r + 1) * d]),
            InputRows::Gather { batch, index } => {
                Row::F32(&batch[index[r] * d..(index[r] + 1) * d])
            }
            InputRows::GatherBf16 { batch, index } => {
                Row::Bf16(&batch[index[r] * d..(index[r] + 1) * d])
            }
        }
    }
}

/// One linear layer: parameter indices, real and padded sizes.
#[derive(Debug, Clone, Copy)]
struct Layer {
    w: usize,
    b: usize,
    inp: usize,
    out: usize,
    inp_p: usize,
    out_p: usize,
    act: bool,
}

/// Where a block of the observation goes in a head.
#[derive(Debug, Clone)]
enum Block {
    /// Absent from the layout.
    None,
    /// Straight into the trunk input at this column (no encoder).
    Raw { at: usize },
    /// Through the encoder layers `layers` (indices into [`Bf16Net::layers`]), whose output
    /// lands in the trunk input at `at`.
    Encoded { layers: Vec<usize>, at: usize },
}

#[derive(Debug, Clone)]
struct Head {
    /// History and preview blocks.
    blocks: [Block; 2],
    /// Trunk layers then the output layer.
    trunk: Vec<usize>,
}

/// The network's layer plan (no parameters).
#[derive(Debug, Clone)]
pub struct Bf16Net {
    kernel: Kernel,
    d: usize,
    a: usize,
    present: usize,
    /// (offset, length) of the history and preview blocks in the observation.
    block_src: [(usize, usize); 2],
    layers: Vec<Layer>,
    actor: Head,
    critic: Head,
    log_std: usize,
}

/// One parameter version packed for the kernels.
#[derive(Debug, Clone, Default)]
pub struct PackedNet {
    /// Per layer, `Wᵀ` as the B operand of the forward product `[in_p/2][out_p][2]`.
    fwd: Vec<AlignedVec<Bf16>>,
    /// Per layer, `W` as the B operand of the input-gradient product `[out_p/2][in_p][2]`
    /// (empty when packed for acting only).
    bwd: Vec<AlignedVec<Bf16>>,
    /// Per layer, the bias padded to `out_p`.
    bias: Vec<Vec<f32>>,
    /// Per action dimension.
    log_std: Vec<f32>,
}

impl PackedNet {
    /// The log standard deviation of each action dimension (f32, unpacked).
    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }
}

/// The leading dimension of the transposed dz for `rows` rows: padded past a multiple of
/// 4 KiB so that the 16 rows one transposed store writes do not alias in the cache.
fn dzt_ld(rows: usize) -> usize {
    rows + 32
}

/// One layer to pack: the layer and its forward, backward and bias buffers.
type PackJob<'a> = (
    Layer,
    &'a mut AlignedVec<Bf16>,
    Option<&'a mut AlignedVec<Bf16>>,
    &'a mut Vec<f32>,
);

/// One layer's activations for `rows` rows.
#[derive(Debug, Default)]
struct Acts {
    /// The bf16 input `[rows, in_p]` (for encoders and the trunk's first layer the packed
    /// observation blocks; otherwise the previous layer's output).
    x: AlignedVec<Bf16>,
    /// SiLU's derivative at the pre-activation `[rows, out_p]` (activated layers), or the
    /// output incl. bias (the last layer).
    d: AlignedVec<f32>,
}

/// Per-thread buffers, reused across calls of at most the row count they were sized for.
#[derive(Debug, Default)]
pub struct Workspace {
    rows: usize,
    /// The rows the buffers were sized for (`rows` may be fewer).
    cap: usize,
    acts: Vec<Acts>,
    /// One stripe of a product's output.
    stripe: AlignedVec<f32>,
    /// The gradient at a chain's top output `[rows, out_p]`.
    g: AlignedVec<f32>,
    /// The gradient at a chain's input `[rows, in_p]`.
    gx: AlignedVec<f32>,
    /// dz as bf16 rows and columns, double-buffered (this layer's, the next one down's).
    dz: [AlignedVec<Bf16>; 2],
    dzt: [AlignedVec<Bf16>; 2],
    /// Input rows interleaved in pairs (the B operand of dW).
    xv: AlignedVec<Bf16>,
    bias_grad: Vec<f32>,
    /// Per layer, the padded weight gradient `[out_p, in_p]` summed over the chunks of rows
    /// since the last [`Bf16Net::take_grads`]: the dW product accumulates into it.
    dw: Vec<AlignedVec<f32>>,
    /// Per layer, the bias gradient `[out]` summed likewise.
    db: Vec<Vec<f32>>,
    /// Chunks back-propagated since the last [`Bf16Net::take_grads`] (0: the next one writes
    /// the sums instead of adding to them, so nothing needs zeroing).
    chunks: usize,
}

impl Workspace {
    /// Drops whatever [`Bf16Net::backward`] summed since the last [`Bf16Net::take_grads`]
    /// (after an interrupted pass): the next `backward` starts new sums.
    pub fn discard_grads(&mut self) {
        self.chunks = 0;
    }
}

impl Bf16Net {
    /// The layer plan of `cfg` on `layout`, run by `kernel`.
    pub fn new(cfg: &PolicyConfig, layout: &ObsLayout, kernel: Kernel) -> Self {
        let shapes = ActorCritic::parameter_shapes(cfg, layout);
        let idx = |name: &str| shapes.iter().position(|(n, _)| n == name);
        let present = layout.present_len();
        let block_src = [
            (present, layout.history_len()),
            (present + layout.history_len(), layout.preview_len()),
        ];
        let mut layers = Vec::new();
        let chain = |h: &str, part: &str, act: bool, layers: &mut Vec<Layer>| {
            let mut out = Vec::new();
            let mut k = 0;
            while let Some(w) = idx(&format!("{h}.{part}.{k}.weight")) {
                let b = idx(&format!("{h}.{part}.{k}.bias")).unwrap_or(w + 1);
                let (o, i) = (shapes[w].1[0], shapes[w].1[1]);
                layers.push(Layer {
                    w,
                    b,
                    inp: i,
                    out: o,
                    inp_p: padded(i),
                    out_p: padded(o),
                    act,
                });
                out.push(layers.len() - 1);
                k += 1;
            }
            out
        };
        let head = |h: &str, layers: &mut Vec<Layer>| {
            let hist = chain(h, "history_encoder", true, layers);
            let prev = chain(h, "preview_encoder", true, layers);
            let mut trunk = chain(h, "trunk", true, layers);
            trunk.extend(chain(h, "out", false, layers));
            let mut at = present;
            let mut blocks = [Block::None, Block::None];
            for (slot, ((_, len), enc)) in blocks.iter_mut().zip(block_src.iter().zip([hist, prev]))
            {
                if *len == 0 {
                    continue;
                }
                if enc.is_empty() {
                    *slot = Block::Raw { at };
                    at += len;
                } else {
                    let w = enc.last().map_or(0, |&l| layers[l].out);
                    *slot = Block::Encoded { layers: enc, at };
                    at += w;
                }
            }
            Head { blocks, trunk }
        };
        let actor = head("actor", &mut layers);
        let critic = head("critic", &mut layers);
        Self {
            kernel,
            d: layout.dim,
            a: layout.action_dim,
            present,
            block_src,
            layers,
            actor,
            critic,
            log_std: shapes.len() - 1,
        }
    }

    /// The kernel that runs the products.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Packs the f32 parameters `p` (in parameter order); `backward` also packs what the
    /// gradient needs.
    pub fn pack(&self, p: &[Vec<f32>], backward: bool) -> PackedNet {
        let mut out = PackedNet::default();
        self.pack_into(p, backward, &mut out);
        out
    }

    /// [`Self::pack`] into the buffers of an earlier packing (after the first, only a 16-row
    /// staging block per layer is allocated).
    pub fn pack_into(&self, p: &[Vec<f32>], backward: bool, out: &mut PackedNet) {
        self.pack_into_threads(p, backward, out, 1);
    }

    /// [`Self::pack_into`] with the layers split over `threads` threads (the same result).
    pub fn pack_into_threads(
        &self,
        p: &[Vec<f32>],
        backward: bool,
        out: &mut PackedNet,
        threads: usize,
    ) {
        let n = self.layers.len();
        out.fwd.resize_with(n, AlignedVec::new);
        out.bias.resize_with(n, Vec::new);
        out.bwd
            .resize_with(if backward { n } else { 0 }, AlignedVec::new);
        out.log_std.clear();
        out.log_std.extend_from_slice(&p[self.log_std]);
        let mut bwd_iter = out.bwd.iter_mut();
        let mut work: Vec<PackJob<'_>> = self
            .layers
            .iter()
            .zip(out.fwd.iter_mut().zip(out.bias.iter_mut()))
            .map(|(l, (f, b))| (*l, f, if backward { bwd_iter.next() } else { None }, b))
            .collect();
        let pack_one = |(l, fwd, bwd, bias): (
            Layer,
            &mut AlignedVec<Bf16>,
            Option<&mut AlignedVec<Bf16>>,
            &mut Vec<f32>,
        )| {
            let w = &p[l.w];
            fwd.resize(l.inp_p * l.out_p, 0);
            roverfly_kernels::bf16::pack_pairs_transposed_into(
                w,
                l.inp,
                (l.out, l.inp),
                (l.inp_p, l.out_p),
                fwd,
            );
            if let Some(b) = bwd {
                b.clear();
                b.resize(l.out_p * l.inp_p, 0);
                roverfly_kernels::bf16::pack_pairs_into(w, l.inp, (l.out, l.inp), l.inp_p, b);
            }
            bias.clear();
            bias.resize(l.out_p, 0.0);
            bias[..l.out].copy_from_slice(&p[l.b]);
        };
        let total: usize = work.iter().map(|w| w.0.inp * w.0.out).sum();
        let threads = threads.clamp(1, (total / 50_000).max(1));
        if threads == 1 {
            work.into_iter().for_each(pack_one);
            return;
        }
        let mut groups: Vec<Vec<_>> = (0..threads).map(|_| Vec::new()).collect();
        let mut acc = 0usize;
        for w in work.drain(..) {
            let gi = (acc * threads / total.max(1)).min(threads - 1);
            acc += w.0.inp * w.0.out;
            groups[gi].push(w);
        }
        let pack_one = &pack_one;
        std::thread::scope(|s| {
            let mut it = groups.into_iter();
            let first = it.next();
            for g in it {
                s.spawn(move || g.into_iter().for_each(pack_one));
            }
            if let Some(g) = first {
                g.into_iter().for_each(pack_one);
            }
        });
    }

    fn prepare(&self, ws: &mut Workspace, rows: usize) {
        if rows <= ws.cap && ws.acts.len() == self.layers.len() {
            // Fewer rows in the same buffers: every pass addresses only its `rows` rows.
            ws.rows = rows;
            return;
        }
        ws.rows = rows;
        ws.cap = rows;
        ws.acts = self
            .layers
            .iter()
            .map(|l| Acts {
                x: AlignedVec::from_elem(0, rows * l.inp_p),
                d: AlignedVec::from_elem(0.0, rows * l.out_p),
            })
            .collect();
        let (max_out, max_in) = self
            .layers
            .iter()
            .fold((0, 0), |(o, i), l| (o.max(l.out_p), i.max(l.inp_p)));
        let wide = max_out.max(max_in);
        ws.stripe = AlignedVec::from_elem(0.0, STRIPE * wide);
        ws.g = AlignedVec::from_elem(0.0, rows * max_out);
        ws.gx = AlignedVec::from_elem(0.0, rows * max_in);
        ws.dz = [
            AlignedVec::from_elem(0, rows * max_out),
            AlignedVec::from_elem(0, rows * max_out),
        ];
        ws.dzt = [
            AlignedVec::from_elem(0, max_out * dzt_ld(rows)),
            AlignedVec::from_elem(0, max_out * dzt_ld(rows)),
        ];
        ws.xv = AlignedVec::from_elem(0, rows * max_in);
        ws.bias_grad = vec![0.0; max_out];
        if ws.dw.len() != self.layers.len() {
            // Sized by the layers, not the rows: the sums survive a re-sizing between chunks.
            ws.dw = self
                .layers
                .iter()
                .map(|l| AlignedVec::from_elem(0.0, l.out_p * l.inp_p))
                .collect();
            ws.db = self.layers.iter().map(|l| vec![0.0; l.out]).collect();
            ws.chunks = 0;
        }
    }

    /// Writes the normalised observations `x` (`b` rows) into the first layers' inputs of
    /// `head` (rows `b..rows` zeroed).
    fn load_inputs(&self, h: &Head, ws: &mut Workspace, x: InputRows<'_>, b: usize) {
        let rows = ws.rows;
        let t0 = h.trunk[0];
        let d = self.d;
        // (layer whose input is written, column there, block offset, length) per source.
        let mut targets = vec![(t0, 0, 0, self.present)];
        for (block, &(off, len)) in h.blocks.iter().zip(&self.block_src) {
            match block {
                Block::None => {}
                Block::Raw { at } => targets.push((t0, *at, off, len)),
                Block::Encoded { layers, .. } => targets.push((layers[0], 0, off, len)),
            }
        }
        for r in 0..b {
            let src = x.row(r, d);
            for &(li, col, off, len) in &targets {
                let ld = self.layers[li].inp_p;
                let dst = &mut ws.acts[li].x[r * ld + col..r * ld + col + len];
                match src {
                    Row::F32(s) => convert_slice(&s[off..off + len], dst),
                    Row::Bf16(s) => dst.copy_from_slice(&s[off..off + len]),
                }
            }
        }
        for &(li, col, _, _) in &targets {
            if col == 0 {
                let ld = self.layers[li].inp_p;
                ws.acts[li].x[b * ld..rows * ld].fill(0);
            }
        }
    }

    /// Runs layer `li`, writing its activated output into `dst` = (layer, column) or keeping
    /// it in `d` (the last layer).
    fn layer_forward(
        &self,
        pk: &PackedNet,
        ws: &mut Workspace,
        li: usize,
        dst: Option<(usize, usize)>,
    ) {
        let l = self.layers[li];
        let kernel = self.kernel;
        let bias = &pk.bias[li];
        // Split the layer's own buffers from the destination layer's input (dst > li).
        let (lo, hi) = ws.acts.split_at_mut(li + 1);
        let me = &mut lo[li];
        let cs = &mut ws.stripe[..STRIPE * l.out_p];
        for r0 in (0..ws.rows).step_by(STRIPE) {
            let x = &me.x[r0 * l.inp_p..];
            gemm_bf16(
                kernel,
                (STRIPE, l.out_p, l.inp_p),
                x,
                l.inp_p,
                &pk.fwd[li],
                cs,
                l.out_p,
                false,
                &mut |_, _| {},
            );
            let d = &mut me.d[r0 * l.out_p..(r0 + STRIPE) * l.out_p];
            match dst {
                Some((dl, col)) => {
                    let dld = self.layers[dl].inp_p;
                    let dx = &mut hi[dl - li - 1].x[r0 * dld..(r0 + STRIPE) * dld];
                    silu_forward_stripe(
                        kernel,
                        cs,
                        l.out_p,
                        &bias[..l.out],
                        d,
                        l.out_p,
                        dx,
                        dld,
                        col,
                    );
                }
                None => {
                    d.copy_from_slice(cs);
                    for row in d.chunks_exact_mut(l.out_p) {
                        bias_row(&mut row[..l.out], &bias[..l.out]);
                    }
                }
            }
        }
    }

    /// The first layers' inputs of `head`: converted from `x`, or copied from `from`'s (the
    /// actor's, already converted: both heads read the same blocks in the same layout).
    fn head_inputs(
        &self,
        h: &Head,
        from: Option<&Head>,
        ws: &mut Workspace,
        x: InputRows<'_>,
        b: usize,
    ) {
        let Some(f) = from else {
            return self.load_inputs(h, ws, x, b);
        };
        let mut pairs = vec![(f.trunk[0], h.trunk[0])];
        for (fb, hb) in f.blocks.iter().zip(&h.blocks) {
            if let (Block::Encoded { layers: fl, .. }, Block::Encoded { layers: hl, .. }) = (fb, hb)
            {
                pairs.push((fl[0], hl[0]));
            }
        }
        for (src, dst) in pairs {
            if src < dst && self.layers[src].inp_p == self.layers[dst].inp_p {
                let (lo, hi) = ws.acts.split_at_mut(dst);
                hi[0].x.copy_from_slice(&lo[src].x);
            } else {
                return self.load_inputs(h, ws, x, b);
            }
        }
    }

    fn head_forward(
        &self,
        pk: &PackedNet,
        h: &Head,
        from: Option<&Head>,
        ws: &mut Workspace,
        x: InputRows<'_>,
        b: usize,
    ) {
        self.head_inputs(h, from, ws, x, b);
        let t0 = h.trunk[0];
        for block in &h.blocks {
            if let Block::Encoded { layers, at } = block {
                for (i, &li) in layers.iter().enumerate() {
                    let dst = layers.get(i + 1).map_or((t0, *at), |&n| (n, 0));
                    self.layer_forward(pk, ws, li, Some(dst));
                }
            }
        }
        for (i, &li) in h.trunk.iter().enumerate() {
            self.layer_forward(pk, ws, li, h.trunk.get(i + 1).map(|&n| (n, 0)));
        }
    }

    /// Forward pass of `b` normalised observation rows `x` `[b, d]` (for acting): returns the
    /// action means `[b, a]` and values `[b]`.
    pub fn forward(&self, pk: &PackedNet, ws: &mut Workspace, x: &[f32]) -> (Vec<f32>, Vec<f32>) {
        self.forward_train(pk, ws, x)
    }

    /// The outputs of the last [`Self::forward`]: means `[b, a]`, values `[b]`.
    fn outputs(&self, ws: &Workspace, b: usize) -> (Vec<f32>, Vec<f32>) {
        let ao = *self.actor.trunk.last().unwrap_or(&0);
        let co = *self.critic.trunk.last().unwrap_or(&0);
        let (ap, cp) = (self.layers[ao].out_p, self.layers[co].out_p);
        let mut mean = Vec::with_capacity(b * self.a);
        let mut value = Vec::with_capacity(b);
        for r in 0..b {
            mean.extend_from_slice(&ws.acts[ao].d[r * ap..r * ap + self.a]);
            value.push(ws.acts[co].d[r * cp]);
        }
        (mean, value)
    }

    /// Forward pass for training: leaves the activations in `ws` for [`Self::backward`] and
    /// returns (means `[b, a]`, values `[b]`).
    pub fn forward_train(
        &self,
        pk: &PackedNet,
        ws: &mut Workspace,
        x: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        self.forward_rows(pk, ws, InputRows::Contiguous(x))
    }

    /// [`Self::forward_train`] on rows given as [`InputRows`].
    pub fn forward_rows(
        &self,
        pk: &PackedNet,
        ws: &mut Workspace,
        x: InputRows<'_>,
    ) -> (Vec<f32>, Vec<f32>) {
        let b = x.len(self.d);
        self.prepare(ws, padded(b).max(32));
        self.head_forward(pk, &self.actor, None, ws, x, b);
        self.head_forward(pk, &self.critic, Some(&self.actor), ws, x, b);
        self.outputs(ws, b)
    }

    /// Adds the padded bias gradient in `ws.bias_grad` into layer `li`'s sum and clears it.
    fn flush_bias_grad(ws: &mut Workspace, li: usize, l: Layer) {
        let first = ws.chunks == 0;
        let (db, bias_grad) = (&mut ws.db[li], &mut ws.bias_grad);
        if first {
            db.copy_from_slice(&bias_grad[..l.out]);
        } else {
            for (g, b) in db.iter_mut().zip(&bias_grad[..l.out]) {
                *g += b;
            }
        }
        bias_grad[..l.out_p].fill(0.0);
    }

    /// Back-propagates the gradient at the output of `layers.last()` (in `ws.g`,
    /// `[rows, out_p]`, padding zero) through `layers`, accumulating weight and bias gradients
    /// into the workspace's sums; with `need_input` leaves the gradient of the first layer's
    /// input in `ws.gx` (`[rows, in_p]`).
    fn chain_backward(
        &self,
        pk: &PackedNet,
        ws: &mut Workspace,
        layers: &[usize],
        need_input: bool,
    ) {
        let rows = ws.rows;
        let kernel = self.kernel;
        let Some(&top) = layers.last() else { return };
        let t = self.layers[top];
        let mut cur = 0usize;
        ws.bias_grad[..t.out_p].fill(0.0);
        for r0 in (0..rows).step_by(STRIPE) {
            let span = r0 * t.out_p..(r0 + STRIPE) * t.out_p;
            let dsilu = t.act.then(|| &ws.acts[top].d[span.clone()]);
            dz_stripe(
                kernel,
                &ws.g[span.clone()],
                dsilu,
                t.out_p,
                t.out_p,
                &mut ws.bias_grad,
                &mut ws.dz[cur][span],
                &mut ws.dzt[cur],
                (r0, dzt_ld(rows)),
            );
        }
        Self::flush_bias_grad(ws, top, t);
        for pos in (0..layers.len()).rev() {
            let li = layers[pos];
            let l = self.layers[li];
            // dW = dzᵀ · x, written by the first chunk and added to by later ones.
            interleave_rows(&ws.acts[li].x, l.inp_p, 0, (rows, l.inp_p), &mut ws.xv);
            gemm_bf16(
                kernel,
                (l.out_p, l.inp_p, rows),
                &ws.dzt[cur],
                dzt_ld(rows),
                &ws.xv,
                &mut ws.dw[li],
                l.inp_p,
                ws.chunks > 0,
                &mut |_, _| {},
            );
            if pos > 0 {
                // dx = dz · W, stripe by stripe, straight into the layer below's dz.
                let pi = layers[pos - 1];
                let p = self.layers[pi];
                let nxt = 1 - cur;
                let (dz_cur, dz_nxt) = {
                    let (a, b) = ws.dz.split_at_mut(1);
                    if cur == 0 {
                        (&a[0], &mut b[0])
                    } else {
                        (&b[0], &mut a[0])
                    }
                };
                let cs = &mut ws.stripe[..STRIPE * p.out_p];
                for r0 in (0..rows).step_by(STRIPE) {
                    gemm_bf16(
                        kernel,
                        (STRIPE, l.inp_p, l.out_p),
                        &dz_cur[r0 * l.out_p..],
                        l.out_p,
                        &pk.bwd[li],
                        cs,
                        l.inp_p,
                        false,
                        &mut |_, _| {},
                    );
                    let span = r0 * p.out_p..(r0 + STRIPE) * p.out_p;
                    dz_stripe(
                        kernel,
                        cs,
                        Some(&ws.acts[pi].d[span.clone()]),
                        p.out_p,
                        p.out_p,
                        &mut ws.bias_grad,
                        &mut dz_nxt[span],
                        &mut ws.dzt[nxt],
                        (r0, dzt_ld(rows)),
                    );
                }
                Self::flush_bias_grad(ws, pi, p);
                cur = nxt;
            } else if need_input {
                gemm_bf16(
                    kernel,
                    (rows, l.inp_p, l.out_p),
                    &ws.dz[cur],
                    l.out_p,
                    &pk.bwd[li],
                    &mut ws.gx,
                    l.inp_p,
                    false,
                    &mut |_, _| {},
                );
            }
        }
    }

    fn head_backward(&self, pk: &PackedNet, h: &Head, ws: &mut Workspace) {
        let need = h.blocks.iter().any(|b| matches!(b, Block::Encoded { .. }));
        self.chain_backward(pk, ws, &h.trunk, need);
        if !need {
            return;
        }
        let rows = ws.rows;
        let zin_p = self.layers[h.trunk[0]].inp_p;
        // The trunk-input gradient is in gx; each encoder's output gradient is a column range.
        let gx = std::mem::take(&mut ws.gx);
        for block in &h.blocks {
            if let Block::Encoded { layers, at } = block {
                let last = self.layers[*layers.last().unwrap_or(&0)];
                for r in 0..rows {
                    let src = &gx[r * zin_p + at..r * zin_p + at + last.out];
                    let dst = &mut ws.g[r * last.out_p..(r + 1) * last.out_p];
                    dst[..last.out].copy_from_slice(src);
                    dst[last.out..].fill(0.0);
                }
                self.chain_backward(pk, ws, layers, false);
            }
        }
        ws.gx = gx;
    }

    /// Gradients of a loss whose derivatives at the outputs of the last
    /// [`Self::forward_train`] are `dmean` `[b, a]` and `dvalue` `[b]`, added to the sums in
    /// `ws` (the first call after [`Self::take_grads`] starts them). Call once per chunk of
    /// rows, then [`Self::take_grads`].
    pub fn backward(&self, pk: &PackedNet, ws: &mut Workspace, dmean: &[f32], dvalue: &[f32]) {
        let b = dvalue.len();
        let rows = ws.rows;
        for (h, d, width) in [(&self.actor, dmean, self.a), (&self.critic, dvalue, 1)] {
            let out = self.layers[*h.trunk.last().unwrap_or(&0)];
            ws.g[..rows * out.out_p].fill(0.0);
            for r in 0..b {
                ws.g[r * out.out_p..r * out.out_p + width]
                    .copy_from_slice(&d[r * width..(r + 1) * width]);
            }
            self.head_backward(pk, h, ws);
        }
        ws.chunks += 1;
    }

    /// Writes the weight and bias gradients summed by [`Self::backward`] since the last call
    /// into `grads` (parameter order; each buffer resized to its parameter; `actor.log_std`
    /// and any parameter no layer owns untouched) and starts new sums. Without a `backward`
    /// since, they are zero.
    pub fn take_grads(&self, ws: &mut Workspace, grads: &mut [Vec<f32>]) {
        let none = ws.chunks == 0 || ws.dw.len() != self.layers.len();
        for (li, l) in self.layers.iter().enumerate() {
            let gw = &mut grads[l.w];
            gw.clear();
            if none {
                gw.resize(l.out * l.inp, 0.0);
            } else {
                let dw = &ws.dw[li];
                for o in 0..l.out {
                    gw.extend_from_slice(&dw[o * l.inp_p..o * l.inp_p + l.inp]);
                }
            }
            let gb = &mut grads[l.b];
            gb.clear();
            if none {
                gb.resize(l.out, 0.0);
            } else {
                gb.extend_from_slice(&ws.db[li]);
            }
        }
        ws.chunks = 0;
    }
}
