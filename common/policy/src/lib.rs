//! The actor–critic network (Candle, CPU, f32), its observation normaliser and its weight
//! snapshots.
//!
//! The paper's network: an MLP encoder for the history block and one for the preview block;
//! their embeddings are concatenated with the present block; separate actor and critic MLPs
//! (default 2 × 256, SiLU) follow; the actor's Gaussian has a state-independent log-std. Every
//! size is configuration: with both encoders empty and hidden sizes `[256, 128, 64]` it is the
//! reference code's flat MLP. Each head has its own encoders.
//!
//! A [`PolicySnapshot`] is the unit that travels: weights, normaliser, version, observation
//! layout and configuration, as safetensors bytes with documented names (see
//! [`snapshot`](self::PolicySnapshot)). Actors and evaluators build an [`ActingPolicy`] from
//! one: plain tensors, no autograd graph.

mod demonstrations;
mod normalizer;
mod snapshot;

use candle_core::{DType, Device, Tensor, Var, D};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

pub mod bf16;
pub use demonstrations::{
    DemonstrationError, Demonstrations, DEMONSTRATIONS_FORMAT, DEMONSTRATIONS_FORMAT_VERSION,
    MAX_DEMONSTRATION_BYTES,
};
pub use normalizer::{Normalizer, NORMALIZER_EPS};

/// The arithmetic of the network's matrix products.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// f32 throughout.
    #[default]
    F32,
    /// bf16 operands, f32 accumulation ([`bf16`]): AMX tiles where the CPU has them, else
    /// AVX-512-BF16, else a portable emulation with the same rounding.
    Bf16,
}

impl Precision {
    /// `f32` or `bf16`.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }
}
pub use snapshot::{
    canonical_safetensors, PolicySnapshot, SnapshotError, SNAPSHOT_FORMAT, SNAPSHOT_FORMAT_VERSION,
};

use roverfly_env::error::ConfigError;
use roverfly_env::ObsLayout;

/// Network sizes and initialisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Hidden sizes of the history encoder; the last is the embedding size. Empty: the
    /// history block goes in raw.
    pub history_encoder: Vec<usize>,
    /// Hidden sizes of the preview encoder (empty: raw).
    pub preview_encoder: Vec<usize>,
    /// Hidden sizes of the actor MLP.
    pub actor_hidden: Vec<usize>,
    /// Hidden sizes of the critic MLP.
    pub critic_hidden: Vec<usize>,
    /// Initial log standard deviation of the Gaussian.
    pub log_std_init: f64,
    /// Clip of the normalised observation.
    pub obs_clip: f64,
    /// Step-to-step correlation ρ of the exploration noise, in [0, 0.999]: each environment's
    /// standard-normal draw is ε_t = ρ ε_{t−1} + √(1 − ρ²) ξ_t, a fresh ε at each episode's
    /// start, so a perturbation holds for about 1/(1 − ρ) steps while each step's action is
    /// still N(μ, σ²) on its own. PPO's log-probability is that marginal density; given the
    /// last draw the action is N(μ + σρε_{t−1}, σ²(1 − ρ²)), so for ρ > 0 the ratio is an
    /// approximation, as for other correlated-exploration schemes. 0 (the default) is white
    /// noise, the same draws as before the option. Left out of the written configuration at 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub exploration_correlation: f64,
    /// Training rollouts record the policy's mean action, not the sampled one, in the
    /// observation's action entries (the applied action and the history's action rows); the
    /// quadrotor still flies the sample. The observation then carries no trace of the
    /// exploration noise: with a sampled history a policy can read its last draw and, under
    /// correlated noise, learn to cancel the draw it predicts, a feedback that misfires when
    /// it flies without noise. A deterministic flight (evaluation, deployment) is unchanged:
    /// its mean is its action. Off by default, and then left out of the written configuration.
    #[serde(skip_serializing_if = "is_false")]
    pub observe_mean_action: bool,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn is_false(v: &bool) -> bool {
    !*v
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            history_encoder: vec![128, 64],
            preview_encoder: vec![64, 32],
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            log_std_init: 0.0,
            obs_clip: 10.0,
            exploration_correlation: 0.0,
            observe_mean_action: false,
        }
    }
}

impl PolicyConfig {
    /// The reference code's flat `[256, 128, 64]` SiLU MLP for both heads.
    pub fn reference() -> Self {
        Self {
            history_encoder: Vec::new(),
            preview_encoder: Vec::new(),
            actor_hidden: vec![256, 128, 64],
            critic_hidden: vec![256, 128, 64],
            log_std_init: 0.0,
            obs_clip: 10.0,
            exploration_correlation: 0.0,
            observe_mean_action: false,
        }
    }

    /// Refuses empty heads and zero or absurd layer sizes.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, sizes) in [
            ("policy.history_encoder", &self.history_encoder),
            ("policy.preview_encoder", &self.preview_encoder),
            ("policy.actor_hidden", &self.actor_hidden),
            ("policy.critic_hidden", &self.critic_hidden),
        ] {
            if sizes.iter().any(|&s| s == 0 || s > 8192) || sizes.len() > 8 {
                return Err(ConfigError::invalid(
                    name,
                    format!("{sizes:?}"),
                    "at most 8 layers of 1..=8192 units",
                ));
            }
        }
        if self.actor_hidden.is_empty() || self.critic_hidden.is_empty() {
            return Err(ConfigError::invalid(
                "policy.actor_hidden / critic_hidden",
                "[]",
                "at least one hidden layer",
            ));
        }
        if !(self.log_std_init.is_finite() && self.log_std_init.abs() <= 5.0) {
            return Err(ConfigError::invalid(
                "policy.log_std_init",
                self.log_std_init,
                "a finite value in [-5, 5]",
            ));
        }
        if !(self.obs_clip.is_finite() && self.obs_clip > 0.0) {
            return Err(ConfigError::invalid(
                "policy.obs_clip",
                self.obs_clip,
                "a finite value > 0",
            ));
        }
        if !(0.0..=0.999).contains(&self.exploration_correlation) {
            return Err(ConfigError::invalid(
                "policy.exploration_correlation",
                self.exploration_correlation,
                "a value in [0, 0.999]",
            ));
        }
        Ok(())
    }
}

/// A network error (Candle's), with the operation that failed.
pub type PolicyResult<T> = Result<T, candle_core::Error>;

/// One affine layer `y = x Wᵀ + b`.
#[derive(Debug, Clone)]
struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn forward(&self, x: &Tensor) -> PolicyResult<Tensor> {
        x.matmul(&self.w.t()?)?.broadcast_add(&self.b)
    }
}

fn mlp(layers: &[Linear], x: &Tensor) -> PolicyResult<Tensor> {
    let mut h = x.clone();
    for l in layers {
        h = l.forward(&h)?.silu()?;
    }
    Ok(h)
}

/// Encoders, trunk and output layer of one head.
#[derive(Debug, Clone)]
struct Head {
    history: Vec<Linear>,
    preview: Vec<Linear>,
    trunk: Vec<Linear>,
    out: Linear,
}

/// Where the three observation blocks start and how long they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Split {
    present: usize,
    history: usize,
    preview: usize,
}

impl Head {
    fn forward(&self, x: &Tensor, s: Split) -> PolicyResult<Tensor> {
        let mut parts = vec![x.narrow(1, 0, s.present)?];
        for (start, len, enc) in [
            (s.present, s.history, &self.history),
            (s.present + s.history, s.preview, &self.preview),
        ] {
            if len > 0 {
                parts.push(mlp(enc, &x.narrow(1, start, len)?)?);
            }
        }
        let z = if parts.len() == 1 {
            parts.remove(0)
        } else {
            Tensor::cat(&parts, 1)?
        };
        self.out.forward(&mlp(&self.trunk, &z)?)
    }

    fn layers(&self) -> impl Iterator<Item = (&'static str, usize, &Linear)> {
        let mut v: Vec<(&'static str, usize, &Linear)> = Vec::new();
        v.extend(
            self.history
                .iter()
                .enumerate()
                .map(|(i, l)| ("history_encoder", i, l)),
        );
        v.extend(
            self.preview
                .iter()
                .enumerate()
                .map(|(i, l)| ("preview_encoder", i, l)),
        );
        v.extend(self.trunk.iter().enumerate().map(|(i, l)| ("trunk", i, l)));
        v.push(("out", 0, &self.out));
        v.into_iter()
    }
}

/// The actor–critic network. Parameters are plain tensors (acting) or the tensors of
/// [`Var`]s (training: [`ActorCritic::init`]).
#[derive(Debug, Clone)]
pub struct ActorCritic {
    config: PolicyConfig,
    split: Split,
    obs_dim: usize,
    action_dim: usize,
    actor: Head,
    critic: Head,
    log_std: Tensor,
}

/// Layer shapes `(name, out, in)` of a head, in parameter order.
fn head_shapes(
    cfg: &PolicyConfig,
    s: Split,
    hidden: &[usize],
    out: usize,
) -> Vec<(String, usize, usize)> {
    let mut v = Vec::new();
    let mut trunk_in = s.present;
    for (name, len, sizes) in [
        ("history_encoder", s.history, &cfg.history_encoder),
        ("preview_encoder", s.preview, &cfg.preview_encoder),
    ] {
        if len == 0 {
            continue;
        }
        let mut i = len;
        for (k, &o) in sizes.iter().enumerate() {
            v.push((format!("{name}.{k}"), o, i));
            i = o;
        }
        trunk_in += i;
    }
    let mut i = trunk_in;
    for (k, &o) in hidden.iter().enumerate() {
        v.push((format!("trunk.{k}"), o, i));
        i = o;
    }
    v.push(("out.0".to_owned(), out, i));
    v
}

/// A `rows × cols` matrix with orthonormal rows or columns, times `gain` (as
/// `torch.nn.init.orthogonal_`).
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (r, c) = if rows < cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let a = DMatrix::from_fn(r, c, |_, _| rng.sample::<f64, _>(StandardNormal));
    let qr = a.qr();
    let mut q = qr.q();
    let rdiag = qr.r().diagonal();
    for j in 0..c {
        if rdiag[j] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    let q = if rows < cols { q.transpose() } else { q };
    let mut out = Vec::with_capacity(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            out.push((gain * q[(i, j)]) as f32);
        }
    }
    out
}

impl ActorCritic {
    fn split_of(layout: &ObsLayout) -> Split {
        Split {
            present: layout.present_len(),
            history: layout.history_len(),
            preview: layout.preview_len(),
        }
    }

    /// Parameter names and shapes, in a fixed order: `actor.<part>.<k>.weight` `[out, in]`,
    /// `actor.<part>.<k>.bias` `[out]` for part ∈ {history_encoder, preview_encoder, trunk,
    /// out}, the same under `critic.`, then `actor.log_std` `[A]`.
    pub fn parameter_shapes(cfg: &PolicyConfig, layout: &ObsLayout) -> Vec<(String, Vec<usize>)> {
        let s = Self::split_of(layout);
        let mut v = Vec::new();
        for (head, hidden, out) in [
            ("actor", &cfg.actor_hidden, layout.action_dim),
            ("critic", &cfg.critic_hidden, 1),
        ] {
            for (name, o, i) in head_shapes(cfg, s, hidden, out) {
                v.push((format!("{head}.{name}.weight"), vec![o, i]));
                v.push((format!("{head}.{name}.bias"), vec![o]));
            }
        }
        v.push(("actor.log_std".to_owned(), vec![layout.action_dim]));
        v
    }

    /// A freshly initialised trainable network: orthogonal weights (gain √2 for hidden
    /// layers, 0.01 for the action head, 1 for the value head), zero biases, log-std at
    /// `log_std_init`. Returns the network and its variables in [`Self::parameter_shapes`]
    /// order.
    pub fn init(
        cfg: &PolicyConfig,
        layout: &ObsLayout,
        seed: u64,
    ) -> PolicyResult<(Self, Vec<(String, Var)>)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        let mut vars = Vec::new();
        for (name, shape) in Self::parameter_shapes(cfg, layout) {
            let data: Vec<f32> = if name.ends_with("log_std") {
                vec![cfg.log_std_init as f32; shape[0]]
            } else if name.ends_with("bias") {
                vec![0.0; shape[0]]
            } else {
                let gain = if name.starts_with("actor.out") {
                    0.01
                } else if name.starts_with("critic.out") {
                    1.0
                } else {
                    std::f64::consts::SQRT_2
                };
                orthogonal(shape[0], shape[1], gain, &mut rng)
            };
            let var = Var::from_tensor(&Tensor::from_vec(data, shape, &dev)?)?;
            vars.push((name, var));
        }
        let tensors: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        let net = Self::from_tensors(cfg, layout, tensors)?;
        Ok((net, vars))
    }

    /// A network over the given named parameters (which must match
    /// [`Self::parameter_shapes`]).
    pub fn from_tensors(
        cfg: &PolicyConfig,
        layout: &ObsLayout,
        tensors: Vec<(String, Tensor)>,
    ) -> PolicyResult<Self> {
        let mut map: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
        let mut take = |name: &str, shape: &[usize]| -> PolicyResult<Tensor> {
            let t = map
                .remove(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing parameter `{name}`")))?;
            if t.dims() != shape {
                return Err(candle_core::Error::Msg(format!(
                    "parameter `{name}` has shape {:?}, expected {shape:?}",
                    t.dims()
                )));
            }
            Ok(t)
        };
        let s = Self::split_of(layout);
        let mut heads = Vec::new();
        for (head, hidden, out) in [
            ("actor", &cfg.actor_hidden, layout.action_dim),
            ("critic", &cfg.critic_hidden, 1),
        ] {
            let mut h = Head {
                history: Vec::new(),
                preview: Vec::new(),
                trunk: Vec::new(),
                out: Linear {
                    w: Tensor::zeros((1, 1), DType::F32, &Device::Cpu)?,
                    b: Tensor::zeros(1, DType::F32, &Device::Cpu)?,
                },
            };
            for (name, o, i) in head_shapes(cfg, s, hidden, out) {
                let l = Linear {
                    w: take(&format!("{head}.{name}.weight"), &[o, i])?,
                    b: take(&format!("{head}.{name}.bias"), &[o])?,
                };
                match name.split('.').next() {
                    Some("history_encoder") => h.history.push(l),
                    Some("preview_encoder") => h.preview.push(l),
                    Some("trunk") => h.trunk.push(l),
                    _ => h.out = l,
                }
            }
            heads.push(h);
        }
        let log_std = take("actor.log_std", &[layout.action_dim])?;
        if let Some(extra) = map.keys().next() {
            return Err(candle_core::Error::Msg(format!(
                "unexpected parameter `{extra}`"
            )));
        }
        let critic = heads
            .pop()
            .ok_or_else(|| candle_core::Error::Msg("no critic".into()))?;
        let actor = heads
            .pop()
            .ok_or_else(|| candle_core::Error::Msg("no actor".into()))?;
        Ok(Self {
            config: cfg.clone(),
            split: s,
            obs_dim: layout.dim,
            action_dim: layout.action_dim,
            actor,
            critic,
            log_std,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// Observation entries.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action entries.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Action means `[B, A]` for normalised observations `[B, obs_dim]`.
    pub fn actor_mean(&self, x: &Tensor) -> PolicyResult<Tensor> {
        self.actor.forward(x, self.split)
    }

    /// Values `[B]` for normalised observations.
    pub fn value(&self, x: &Tensor) -> PolicyResult<Tensor> {
        self.critic.forward(x, self.split)?.squeeze(1)
    }

    /// The log-std tensor `[A]`.
    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }

    /// Log-density `[B]` of `actions` `[B, A]` under N(mean, exp(log_std)²).
    pub fn log_prob(&self, mean: &Tensor, actions: &Tensor) -> PolicyResult<Tensor> {
        let a = self.action_dim as f64;
        let inv_std = self.log_std.neg()?.exp()?;
        let z = actions.sub(mean)?.broadcast_mul(&inv_std)?;
        let quad = z.sqr()?.sum(D::Minus1)?;
        let norm = self.log_std.sum_all()?;
        quad.affine(-0.5, -0.5 * a * (2.0 * std::f64::consts::PI).ln())?
            .broadcast_sub(&norm)
    }

    /// Entropy of the diagonal Gaussian (a scalar: it does not depend on the state).
    pub fn entropy(&self) -> PolicyResult<Tensor> {
        let a = self.action_dim as f64;
        self.log_std
            .sum_all()?
            .affine(1.0, 0.5 * a * (1.0 + (2.0 * std::f64::consts::PI).ln()))
    }

    /// Named parameters in [`Self::parameter_shapes`] order.
    pub fn named_parameters(&self) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        for (head, h) in [("actor", &self.actor), ("critic", &self.critic)] {
            for (part, k, l) in h.layers() {
                v.push((format!("{head}.{part}.{k}.weight"), l.w.clone()));
                v.push((format!("{head}.{part}.{k}.bias"), l.b.clone()));
            }
        }
        v.push(("actor.log_std".to_owned(), self.log_std.clone()));
        v
    }
}

/// Output of one batched forward pass for acting.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActOutput {
    /// Actions as sampled (before the env's clip), `[B, A]` row-major.
    pub actions: Vec<f32>,
    /// Log-density of each action under the acting policy, `[B]`.
    pub log_probs: Vec<f32>,
    /// Value estimates, `[B]`.
    pub values: Vec<f32>,
    /// The Gaussian's means, `[B, A]` (the actions when deterministic).
    pub means: Vec<f32>,
}

/// A frozen policy for actors and evaluators: a snapshot's weights and normaliser, no
/// autograd graph.
#[derive(Debug, Clone)]
pub struct ActingPolicy {
    net: ActorCritic,
    normalizer: Normalizer,
    version: u64,
    std: Vec<f32>,
    scratch: Vec<f32>,
    /// The bf16 forward pass, for a snapshot trained in bf16: the learner computes the
    /// behaviour log-probabilities' means on the same kernels, so the PPO ratio starts at 1.
    fast: Option<Bf16Acting>,
    /// [`PolicyConfig::exploration_correlation`].
    correlation: f32,
    /// [`PolicyConfig::observe_mean_action`].
    observe_mean: bool,
}

/// Each environment's last exploration draw, kept between steps for correlated exploration
/// ([`PolicyConfig::exploration_correlation`], [`ActingPolicy::act_exploring`]).
#[derive(Debug, Clone, Default)]
pub struct ExplorationNoise {
    eps: Vec<f32>,
    fresh: Vec<bool>,
}

impl ExplorationNoise {
    /// Environment `env`'s episode is new: its next draw does not continue the last one.
    pub fn restart(&mut self, env: usize) {
        if let Some(f) = self.fresh.get_mut(env) {
            *f = true;
        }
    }

    /// The last standard-normal draws, `[n, A]` (empty before the first step).
    pub fn draws(&self) -> &[f32] {
        &self.eps
    }
}

#[derive(Debug)]
struct Bf16Acting {
    net: bf16::Bf16Net,
    packed: bf16::PackedNet,
    ws: bf16::Workspace,
}

impl Clone for Bf16Acting {
    fn clone(&self) -> Self {
        Self {
            net: self.net.clone(),
            packed: self.packed.clone(),
            ws: bf16::Workspace::default(),
        }
    }
}

impl ActingPolicy {
    /// The policy of a snapshot.
    pub fn from_snapshot(s: &PolicySnapshot) -> Result<Self, SnapshotError> {
        let net = s.network()?;
        let std = net
            .log_std()
            .exp()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| SnapshotError::Invalid(e.to_string()))?;
        let fast = match s.precision {
            Precision::F32 => None,
            Precision::Bf16 => {
                let kernel = roverfly_kernels::Kernel::detect().map_err(SnapshotError::Invalid)?;
                let fnet = bf16::Bf16Net::new(&s.policy, &s.layout, kernel);
                let params: Vec<Vec<f32>> = s.params.iter().map(|(_, _, d)| d.clone()).collect();
                Some(Bf16Acting {
                    packed: fnet.pack(&params, false),
                    net: fnet,
                    ws: bf16::Workspace::default(),
                })
            }
        };
        Ok(Self {
            net,
            normalizer: s.normalizer.clone(),
            version: s.version,
            std,
            scratch: Vec::new(),
            fast,
            correlation: s.policy.exploration_correlation as f32,
            observe_mean: s.policy.observe_mean_action,
        })
    }

    /// The arithmetic of the forward pass.
    pub fn precision(&self) -> Precision {
        if self.fast.is_some() {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }

    /// Means `[n, A]` and values `[n]` of `n` raw observations.
    fn forward(&mut self, obs: &[f32], n: usize) -> PolicyResult<(Vec<f32>, Vec<f32>)> {
        if let Some(f) = &mut self.fast {
            self.scratch.resize(obs.len(), 0.0);
            self.normalizer.normalize_into(obs, &mut self.scratch);
            return Ok(f.net.forward(&f.packed, &mut f.ws, &self.scratch));
        }
        let x = self.normalised(obs, n)?;
        let mean = self.net.actor_mean(&x)?.flatten_all()?.to_vec1::<f32>()?;
        let values = self.net.value(&x)?.to_vec1::<f32>()?;
        Ok((mean, values))
    }

    /// Whether a training rollout records the mean action in the observations
    /// ([`PolicyConfig::observe_mean_action`]).
    pub fn observes_mean_action(&self) -> bool {
        self.observe_mean
    }

    /// Policy version of the snapshot.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The network.
    pub fn network(&self) -> &ActorCritic {
        &self.net
    }

    fn normalised(&mut self, obs: &[f32], n: usize) -> PolicyResult<Tensor> {
        self.scratch.resize(obs.len(), 0.0);
        self.normalizer.normalize_into(obs, &mut self.scratch);
        Tensor::from_slice(&self.scratch, (n, self.net.obs_dim), &Device::Cpu)
    }

    /// Acts on `n` raw observations: samples (or, `deterministic`, takes the mean), with the
    /// log-probabilities and values PPO needs.
    /// Each step's noise is independent of the last (white), whatever the policy's
    /// `exploration_correlation`: [`Self::act_exploring`] is the training rollout's call.
    pub fn act<R: Rng + ?Sized>(
        &mut self,
        obs: &[f32],
        n: usize,
        deterministic: bool,
        rng: &mut R,
    ) -> PolicyResult<ActOutput> {
        self.act_with(obs, n, deterministic, None, rng)
    }

    /// Samples as [`Self::act`] does, with each environment's draw continuing its last one in
    /// `noise` by the policy's `exploration_correlation` ρ: ε_t = ρ ε_{t−1} + √(1 − ρ²) ξ_t,
    /// or a fresh ξ for an environment new to `noise` or [`ExplorationNoise::restart`]ed. Every
    /// ε is standard normal on its own, and the log-probability is that Gaussian's, as before
    /// (see [`PolicyConfig::exploration_correlation`]). At ρ = 0 the actions and
    /// log-probabilities are bit for bit [`Self::act`]'s.
    pub fn act_exploring<R: Rng + ?Sized>(
        &mut self,
        obs: &[f32],
        n: usize,
        noise: &mut ExplorationNoise,
        rng: &mut R,
    ) -> PolicyResult<ActOutput> {
        self.act_with(obs, n, false, Some(noise), rng)
    }

    fn act_with<R: Rng + ?Sized>(
        &mut self,
        obs: &[f32],
        n: usize,
        deterministic: bool,
        mut noise: Option<&mut ExplorationNoise>,
        rng: &mut R,
    ) -> PolicyResult<ActOutput> {
        let (means, values) = self.forward(obs, n)?;
        let mut actions = means.clone();
        let a = self.net.action_dim;
        let mut log_probs = vec![0.0f32; n];
        let log_norm: f32 = self.std.iter().map(|s| s.ln()).sum::<f32>()
            + 0.5 * a as f32 * (2.0 * std::f32::consts::PI).ln();
        if let Some(nz) = noise.as_deref_mut() {
            if nz.eps.len() != n * a || nz.fresh.len() != n {
                nz.eps = vec![0.0; n * a];
                nz.fresh = vec![true; n];
            }
        }
        let rho = self.correlation;
        let innovation = (1.0 - f64::from(rho).powi(2)).sqrt() as f32;
        for (i, lp) in log_probs.iter_mut().enumerate() {
            let mut q = 0.0f32;
            if !deterministic {
                for j in 0..a {
                    let xi: f32 = rng.sample(StandardNormal);
                    let eps = match noise.as_deref_mut() {
                        Some(nz) => {
                            let k = i * a + j;
                            if !nz.fresh[i] {
                                nz.eps[k] = rho * nz.eps[k] + innovation * xi;
                            } else {
                                nz.eps[k] = xi;
                            }
                            nz.eps[k]
                        }
                        None => xi,
                    };
                    actions[i * a + j] += self.std[j] * eps;
                    q += eps * eps;
                }
                if let Some(nz) = noise.as_deref_mut() {
                    nz.fresh[i] = false;
                }
            }
            *lp = -0.5 * q - log_norm;
        }
        Ok(ActOutput {
            actions,
            log_probs,
            values,
            means,
        })
    }

    /// Values of `n` raw observations (for bootstrapping truncated episodes).
    pub fn values(&mut self, obs: &[f32], n: usize) -> PolicyResult<Vec<f32>> {
        if self.fast.is_some() {
            return Ok(self.forward(obs, n)?.1);
        }
        let x = self.normalised(obs, n)?;
        self.net.value(&x)?.to_vec1::<f32>()
    }
}
