//! PPO: clipped surrogate with the behaviour log-probs recorded at acting time, value loss,
//! entropy bonus, per-minibatch advantage normalisation, global gradient-norm clipping, Adam
//! with checkpointable state, learning-rate and clip schedules, optional target-KL stop.

use candle_core::{Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::ObsLayout;
use roverfly_common::policy::{ActorCritic, Normalizer, PolicyConfig, PolicySnapshot};
use roverfly_common::wire::TrajectoryChunk;
use serde::{Deserialize, Serialize};

use crate::fused::FusedNet;
use crate::gae::gae;
use crate::optim::{clip_grad_norm, clip_scale, grad_norm, Adam, AdamConfig};

/// How a coefficient changes over training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// Constant.
    Constant,
    /// Linear from the initial value to 0 at the end of training (SB3's `progress_remaining`).
    Linear,
}

impl Schedule {
    /// The value at `progress` ∈ [0, 1] of training.
    pub fn at(self, initial: f64, progress: f64) -> f64 {
        match self {
            Self::Constant => initial,
            Self::Linear => initial * (1.0 - progress.clamp(0.0, 1.0)),
        }
    }
}

/// How gradients are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// The hand-written forward/backward of [`crate::fused`] (the fast path; tested against
    /// Candle's autograd).
    Fused,
    /// Candle's autograd over the network (the reference path).
    Candle,
}

/// The arithmetic of the fused backend's matrix products (the Candle backend is always f32):
/// `f32`, or `bf16` operands with f32 accumulation, f32 master weights and Adam state (AMX
/// tiles where the CPU has them, else AVX-512-BF16, else a portable emulation with the same
/// rounding; `ROVERFLY_BF16_KERNEL` forces one: `amx`, `avx512bf16`, `portable`). Snapshots
/// carry it, and actors act in it.
pub use roverfly_common::policy::Precision;

/// The `ppo.precision` setting: a [`Precision`], or `auto`, which is bf16 where the CPU has a
/// bf16 kernel (AMX or AVX-512-BF16) and the backend is fused, f32 otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrecisionSetting {
    /// bf16 where the CPU has AMX or AVX-512-BF16, else f32.
    Auto,
    /// f32 throughout.
    F32,
    /// bf16 products on the best kernel this CPU runs (the portable one at worst).
    Bf16,
}

impl PrecisionSetting {
    /// The precision this setting gives on this CPU under `backend`.
    pub fn resolve(self, backend: Backend) -> Precision {
        match (self, backend) {
            (_, Backend::Candle) | (Self::F32, _) => Precision::F32,
            (Self::Bf16, Backend::Fused) => Precision::Bf16,
            (Self::Auto, Backend::Fused) => {
                if roverfly_kernels::Kernel::best() == roverfly_kernels::Kernel::Portable {
                    Precision::F32
                } else {
                    Precision::Bf16
                }
            }
        }
    }
}

/// PPO hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Learning rate.
    pub lr: f64,
    /// Learning-rate schedule.
    pub lr_schedule: Schedule,
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Surrogate clip ε.
    pub clip: f64,
    /// Clip schedule.
    pub clip_schedule: Schedule,
    /// Passes over each batch.
    pub epochs: usize,
    /// Minibatch size (samples).
    pub minibatch_size: usize,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value-loss coefficient.
    pub vf_coef: f64,
    /// Global gradient-norm bound.
    pub max_grad_norm: f64,
    /// Stop the epochs of an update once the approximate KL passes 1.5 × this.
    pub target_kl: Option<f64>,
    /// Normalise advantages per minibatch.
    pub normalize_advantages: bool,
    /// Clip the value prediction to ±this around the behaviour value (none: unclipped).
    pub value_clip: Option<f64>,
    /// Adam settings.
    pub adam: AdamConfig,
    /// Gradient computation.
    pub backend: Backend,
    /// Arithmetic of the fused backend's products (the Candle backend is always f32).
    pub precision: PrecisionSetting,
    /// Threads the fused backend splits each minibatch over. Two fill a 2-core machine while
    /// synchronous actors wait for the update; with asynchronous actors or actor processes
    /// on the same cores, 1 may be faster (BENCHMARKS.md).
    pub threads: usize,
    /// A behaviour-cloning term toward recorded demonstrations (`[ppo.demonstrations]`; none:
    /// plain PPO, and then left out of the written configuration).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demonstrations: Option<DemoConfig>,
}

/// `[ppo.demonstrations]`: every minibatch step adds
/// `coef · mean over a demonstration minibatch of Σ_k w_k (μ_k(o) − a_k)²` to the PPO loss
/// (`w` = `action_weights`, 1 each by default), where
/// `(o, a)` are rows of `file` (written by `roverfly-eval recover --demonstrations`), `o`
/// normalised with the learner's running normaliser (and not folded into it), and μ the
/// actor's mean; an entry whose demonstrated action sits at a bound (±1) counts as no error
/// where μ is past that bound, since it is flown as the bound. The critic and the log-std are
/// untouched, so PPO alone decides how far to explore around the imitated mean. The file must
/// be recorded under the configuration's observation layout, `[env.action]` and
/// `[env.observation]`; a resumed run checks that it still holds the rows the run started
/// with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoConfig {
    /// The demonstration file (relative to the working directory; `.gz`: gzip-compressed),
    /// recorded under the configuration's observation layout, `[env.action]` and
    /// `[env.observation]`.
    pub file: std::path::PathBuf,
    /// Further files, joined after `file` in this order (a file may repeat, which gives its
    /// rows more weight), each recorded under the same layout and contract: a DAgger round
    /// adds its file here instead of rewriting the rows before it into a new one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub more_files: Vec<std::path::PathBuf>,
    /// The term's weight.
    #[serde(default = "DemoConfig::default_coef")]
    pub coef: f64,
    /// How the weight changes over training (`linear`: to 0 at the end).
    #[serde(default = "DemoConfig::default_schedule")]
    pub schedule: Schedule,
    /// Demonstration rows per minibatch step, drawn with replacement.
    #[serde(default = "DemoConfig::default_minibatch_size")]
    pub minibatch_size: usize,
    /// A weight per action entry on the squared error (empty: 1 each), e.g. `[1, 0, 0, 0]`
    /// imitates only the collective thrust of a CTBR action. One entry per action entry of
    /// the environment, each finite and >= 0, at least one above 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_weights: Vec<f64>,
}

impl DemoConfig {
    /// The most `more_files`.
    pub const MAX_MORE_FILES: usize = 64;

    /// `file`, then `more_files`: every file the rows come from, in order.
    pub fn files(&self) -> Vec<std::path::PathBuf> {
        std::iter::once(&self.file)
            .chain(&self.more_files)
            .cloned()
            .collect()
    }

    fn default_coef() -> f64 {
        1.0
    }
    fn default_schedule() -> Schedule {
        Schedule::Constant
    }
    fn default_minibatch_size() -> usize {
        256
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        // The study's recipe (configs/ppo.toml; configs/default.toml adds its demonstrations,
        // docs/results/study/STUDY.md); the reference code's own settings (lr 1e-4, clip 0.05
        // decaying, 10 epochs, no target KL) are in docs/reference-profile.md.
        Self {
            lr: 3e-4,
            lr_schedule: Schedule::Linear,
            gamma: 0.99,
            gae_lambda: 0.98,
            clip: 0.1,
            clip_schedule: Schedule::Constant,
            epochs: 5,
            minibatch_size: 1024,
            ent_coef: 0.001,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: Some(0.03),
            normalize_advantages: true,
            value_clip: None,
            adam: AdamConfig::default(),
            backend: Backend::Fused,
            // bf16 where the CPU has a bf16 kernel: it learns as f32 does (BENCHMARKS.md,
            // learning parity) at 3–4× the update speed.
            precision: PrecisionSetting::Auto,
            threads: 2,
            demonstrations: None,
        }
    }
}

impl PpoConfig {
    /// Refuses nonsense with the field named.
    pub fn validate(&self) -> Result<(), roverfly_common::ConfigError> {
        use roverfly_common::ConfigError as E;
        let pos = |f: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(E::invalid(f, v, "a finite value > 0"))
            }
        };
        let unit = |f: &str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(E::invalid(f, v, "0..=1"))
            }
        };
        pos("ppo.lr", self.lr)?;
        if self.precision == PrecisionSetting::Bf16 && self.backend != Backend::Fused {
            return Err(E::invalid(
                "ppo.precision",
                "bf16",
                "f32 with ppo.backend = \"candle\" (bf16 runs on the fused backend)",
            ));
        }
        unit("ppo.gamma", self.gamma)?;
        unit("ppo.gae_lambda", self.gae_lambda)?;
        pos("ppo.clip", self.clip)?;
        if !(1..=1000).contains(&self.epochs) {
            return Err(E::invalid("ppo.epochs", self.epochs, "1..=1000"));
        }
        if !(1..=64).contains(&self.threads) {
            return Err(E::invalid("ppo.threads", self.threads, "1..=64"));
        }
        if self.minibatch_size == 0 {
            return Err(E::invalid("ppo.minibatch_size", 0, ">= 1"));
        }
        for (f, v) in [
            ("ppo.ent_coef", self.ent_coef),
            ("ppo.vf_coef", self.vf_coef),
            ("ppo.max_grad_norm", self.max_grad_norm),
            ("ppo.adam.weight_decay", self.adam.weight_decay),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(E::invalid(f, v, "a finite value >= 0"));
            }
        }
        if let Some(k) = self.target_kl {
            pos("ppo.target_kl", k)?;
        }
        if let Some(c) = self.value_clip {
            pos("ppo.value_clip", c)?;
        }
        if let Some(dc) = &self.demonstrations {
            if !(dc.coef.is_finite() && dc.coef >= 0.0) {
                return Err(E::invalid(
                    "ppo.demonstrations.coef",
                    dc.coef,
                    "a finite value >= 0",
                ));
            }
            if !(1..=65_536).contains(&dc.minibatch_size) {
                return Err(E::invalid(
                    "ppo.demonstrations.minibatch_size",
                    dc.minibatch_size,
                    "1..=65536",
                ));
            }
            if dc.file.as_os_str().is_empty() {
                return Err(E::invalid("ppo.demonstrations.file", "\"\"", "a file"));
            }
            if dc.more_files.len() > DemoConfig::MAX_MORE_FILES {
                return Err(E::invalid(
                    "ppo.demonstrations.more_files",
                    format!("{} files", dc.more_files.len()),
                    format!("at most {} files", DemoConfig::MAX_MORE_FILES),
                ));
            }
            if dc.more_files.iter().any(|f| f.as_os_str().is_empty()) {
                return Err(E::invalid(
                    "ppo.demonstrations.more_files",
                    "an entry \"\"",
                    "files",
                ));
            }
            let w = &dc.action_weights;
            let negative_or_not_finite = w.iter().any(|w| !(w.is_finite() && *w >= 0.0));
            if negative_or_not_finite || (!w.is_empty() && w.iter().all(|w| *w == 0.0)) {
                return Err(E::invalid(
                    "ppo.demonstrations.action_weights",
                    format!("{:?}", dc.action_weights),
                    "finite weights >= 0, at least one above 0",
                ));
            }
            if self.backend != Backend::Fused {
                return Err(E::invalid(
                    "ppo.demonstrations",
                    "with ppo.backend = \"candle\"",
                    "the fused backend (the behaviour-cloning term is part of its gradient)",
                ));
            }
        }
        unit("ppo.adam.beta1", self.adam.beta1)?;
        unit("ppo.adam.beta2", self.adam.beta2)?;
        pos("ppo.adam.eps", self.adam.eps)?;
        Ok(())
    }
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Mean clipped-surrogate loss.
    pub policy_loss: f64,
    /// Mean value loss.
    pub value_loss: f64,
    /// Entropy of the Gaussian.
    pub entropy: f64,
    /// Mean approximate KL (the (r − 1) − log r estimator) of the last epoch.
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clipfrac: f64,
    /// 1 − Var(R − V)/Var(R) of the behaviour values.
    pub explained_variance: f64,
    /// Mean global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Clip used.
    pub clip: f64,
    /// Epochs completed (fewer than configured after a target-KL stop).
    pub epochs: usize,
    /// Samples in the batch.
    pub samples: usize,
    /// Mean behaviour-policy standard deviation.
    pub std: f64,
    /// Mean and largest |ratio − 1| of the first minibatch of the first epoch, where the
    /// policy still equals the behaviour policy: rounding only, if actors and learner compute
    /// the same forward pass (fused backend).
    pub first_ratio_dev: (f64, f64),
    /// Minibatches whose gradient was not finite: their optimiser step was skipped.
    pub skipped_steps: usize,
    /// Mean squared error of the behaviour-cloning term over the minibatch steps, before its
    /// coefficient (measured at coef 0 too; 0 without `ppo.demonstrations`).
    #[serde(default)]
    pub imitation_error: f64,
    /// The behaviour-cloning coefficient used (after its schedule).
    #[serde(default)]
    pub imitation_coef: f64,
}

/// One minibatch's losses, as tensors (for backward) and numbers.
#[derive(Debug)]
pub struct Losses {
    /// pg + vf·v − ent·H.
    pub total: Tensor,
    /// Clipped surrogate.
    pub policy: f64,
    /// Value loss.
    pub value: f64,
    /// Entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Clipped fraction.
    pub clipfrac: f64,
}

/// The PPO losses of a minibatch of normalised observations `x` `[B, D]`.
#[allow(clippy::too_many_arguments)]
pub fn losses(
    net: &ActorCritic,
    x: &Tensor,
    actions: &Tensor,
    old_log_probs: &Tensor,
    advantages: &Tensor,
    returns: &Tensor,
    old_values: &Tensor,
    clip: f64,
    cfg: &PpoConfig,
) -> candle_core::Result<Losses> {
    let mean = net.actor_mean(x)?;
    let logp = net.log_prob(&mean, actions)?;
    let log_ratio = logp.sub(old_log_probs)?;
    let ratio = log_ratio.exp()?;
    let pg1 = advantages.mul(&ratio)?.neg()?;
    let pg2 = advantages
        .mul(&ratio.clamp(1.0 - clip, 1.0 + clip)?)?
        .neg()?;
    let pg = pg1.maximum(&pg2)?.mean_all()?;
    let v = net.value(x)?;
    let vloss = match cfg.value_clip {
        None => v.sub(returns)?.sqr()?.mean_all()?,
        Some(c) => {
            let vc = old_values.add(&v.sub(old_values)?.clamp(-c, c)?)?;
            let a = v.sub(returns)?.sqr()?;
            let b = vc.sub(returns)?.sqr()?;
            a.maximum(&b)?.mean_all()?
        }
    };
    let ent = net.entropy()?;
    let total = pg
        .add(&vloss.affine(cfg.vf_coef, 0.0)?)?
        .sub(&ent.affine(cfg.ent_coef, 0.0)?)?;
    let r = ratio.detach().to_vec1::<f32>()?;
    let lr = log_ratio.detach().to_vec1::<f32>()?;
    let n = r.len().max(1) as f64;
    let approx_kl = r
        .iter()
        .zip(&lr)
        .map(|(&r, &l)| f64::from(r - 1.0 - l))
        .sum::<f64>()
        / n;
    let clipfrac = r
        .iter()
        .filter(|&&r| (f64::from(r) - 1.0).abs() > clip)
        .count() as f64
        / n;
    Ok(Losses {
        policy: f64::from(pg.to_scalar::<f32>()?),
        value: f64::from(vloss.to_scalar::<f32>()?),
        entropy: f64::from(ent.to_scalar::<f32>()?),
        approx_kl,
        clipfrac,
        total,
    })
}

/// The learner's trainable state: network, optimiser, normaliser, version.
#[derive(Debug)]
pub struct Ppo {
    /// Hyper-parameters.
    pub cfg: PpoConfig,
    layout: ObsLayout,
    /// The Candle network and its variables: the Candle backend's autograd runs on them, and
    /// they mirror `params` only under that backend.
    net: ActorCritic,
    vars: Vec<(String, Var)>,
    /// The parameters' one home (the optimiser's buffers, named as in the snapshot by
    /// [`ActorCritic::parameter_shapes`]), in parameter order.
    params: Vec<Vec<f32>>,
    fused: FusedNet,
    /// Optimiser state.
    pub opt: Adam,
    /// Observation normaliser.
    pub normalizer: Normalizer,
    /// Updates done (the policy version).
    pub version: u64,
    rng: ChaCha8Rng,
    config_hash: String,
    /// The last update's batch buffers (raw, normalised, and for the bf16 path normalised and
    /// rounded to bf16 observations), kept so that an update does not fault in megabytes of
    /// fresh pages.
    scratch: (Vec<f32>, Vec<f32>, Vec<roverfly_kernels::Bf16>),
    /// The fused backend's gradient buffers, one per parameter, reused by every minibatch.
    grads: Vec<Vec<f32>>,
    /// The demonstrations of `cfg.demonstrations`, once set.
    demos: Option<roverfly_common::policy::Demonstrations>,
}

fn host(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl Ppo {
    /// A fresh learner.
    pub fn new(
        cfg: PpoConfig,
        policy: &PolicyConfig,
        layout: &ObsLayout,
        seed: u64,
        config_hash: &str,
    ) -> candle_core::Result<Self> {
        let (net, vars) = ActorCritic::init(policy, layout, seed)?;
        let sizes: Vec<usize> = vars.iter().map(|(_, v)| v.elem_count()).collect();
        let opt = Adam::new(cfg.adam, &sizes);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1 << 32);
        let params = vars
            .iter()
            .map(|(_, v)| host(v.as_tensor()))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let fused = match cfg.precision.resolve(cfg.backend) {
            Precision::F32 => FusedNet::new(policy, layout),
            Precision::Bf16 => {
                let kernel = roverfly_kernels::Kernel::detect().map_err(candle_core::Error::Msg)?;
                FusedNet::bf16(policy, layout, kernel)
            }
        };
        Ok(Self {
            params,
            fused,
            opt,
            normalizer: Normalizer::new(layout.dim, policy.obs_clip),
            cfg,
            layout: layout.clone(),
            net,
            vars,
            version: 0,
            rng,
            config_hash: config_hash.to_owned(),
            scratch: Default::default(),
            grads: Vec::new(),
            demos: None,
        })
    }

    /// Sets the demonstrations the behaviour-cloning term imitates (`ppo.demonstrations`):
    /// refused unless they were recorded under this learner's observation layout and hold at
    /// least one row, or when the configuration has no `[ppo.demonstrations]`.
    pub fn set_demonstrations(
        &mut self,
        d: roverfly_common::policy::Demonstrations,
    ) -> Result<(), String> {
        if self.cfg.demonstrations.is_none() {
            return Err("the configuration has no [ppo.demonstrations]".to_owned());
        }
        d.check_layout(&self.layout).map_err(|e| e.to_string())?;
        if d.rows() == 0 {
            return Err("demonstrations: the file holds no rows".to_owned());
        }
        self.demos = Some(d);
        Ok(())
    }

    /// The precision the update runs in (the setting resolved on this CPU).
    pub fn precision(&self) -> Precision {
        if self.fused.kernel().is_some() && self.cfg.backend == Backend::Fused {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }

    /// The bf16 kernel the update runs on (`None` for f32).
    pub fn kernel(&self) -> Option<roverfly_kernels::Kernel> {
        self.fused.kernel()
    }

    /// The minibatch-shuffling generator (part of a checkpoint).
    pub fn rng(&self) -> &ChaCha8Rng {
        &self.rng
    }

    /// Replaces the shuffling generator (resume).
    pub fn set_rng(&mut self, rng: ChaCha8Rng) {
        self.rng = rng;
    }

    /// The host parameters, in parameter order.
    pub fn params(&self) -> &[Vec<f32>] {
        &self.params
    }

    fn sync_vars(&self) -> candle_core::Result<()> {
        for ((_, v), data) in self.vars.iter().zip(&self.params) {
            v.set(&Tensor::from_slice(data, v.dims(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// The current weights and normaliser as a snapshot, straight from the host parameters
    /// (the optimiser's buffers, which the Candle variables only mirror for the Candle
    /// backend).
    pub fn snapshot(&self) -> candle_core::Result<PolicySnapshot> {
        let shapes = ActorCritic::parameter_shapes(self.net.config(), &self.layout);
        let params = shapes
            .into_iter()
            .zip(&self.params)
            .map(|((name, shape), data)| (name, shape, data.clone()))
            .collect();
        Ok(PolicySnapshot {
            version: self.version,
            policy: self.net.config().clone(),
            layout: self.layout.clone(),
            config_hash: self.config_hash.clone(),
            params,
            normalizer: self.normalizer.clone(),
            precision: self.precision(),
        })
    }

    /// Loads weights, normaliser and version from a snapshot (resume).
    pub fn load_snapshot(&mut self, s: &PolicySnapshot) -> candle_core::Result<()> {
        for ((name, var), (sname, shape, data)) in self.vars.iter().zip(&s.params) {
            if name != sname || var.dims() != shape.as_slice() {
                return Err(candle_core::Error::Msg(format!(
                    "snapshot parameter `{sname}` {shape:?} does not match `{name}` {:?}",
                    var.dims()
                )));
            }
            var.set(&Tensor::from_slice(data, shape.as_slice(), &Device::Cpu)?)?;
        }
        self.params = s.params.iter().map(|(_, _, d)| d.clone()).collect();
        self.normalizer = s.normalizer.clone();
        self.version = s.version;
        Ok(())
    }

    /// One PPO update on `chunks` at training progress `progress` ∈ [0, 1]; then folds the
    /// batch's observations into the normaliser and advances the version.
    pub fn update(
        &mut self,
        chunks: &[TrajectoryChunk],
        progress: f64,
    ) -> candle_core::Result<UpdateStats> {
        if self.cfg.demonstrations.is_some() && self.demos.is_none() {
            return Err(candle_core::Error::Msg(
                "ppo.demonstrations is configured but no demonstrations were set".to_owned(),
            ));
        }
        let d = self.layout.dim;
        let a = self.layout.action_dim;
        let cfg = self.cfg.clone();
        let (mut obs, mut obs_n, mut obs_b) = std::mem::take(&mut self.scratch);
        let mut g = std::mem::take(&mut self.grads);
        obs.clear();
        let mut acts = Vec::new();
        let mut logp = Vec::new();
        let mut vals = Vec::new();
        let mut adv = Vec::new();
        let mut rets = Vec::new();
        for c in chunks {
            let (ad, re) = gae(
                &c.rewards,
                &c.values,
                &c.terminated,
                &c.truncated,
                &c.truncation_values,
                &c.last_values,
                c.num_envs,
                cfg.gamma,
                cfg.gae_lambda,
            );
            obs.extend_from_slice(&c.obs);
            acts.extend_from_slice(&c.actions);
            logp.extend_from_slice(&c.log_probs);
            vals.extend_from_slice(&c.values);
            adv.extend(ad);
            rets.extend(re);
        }
        let n = logp.len();
        obs_n.resize(obs.len(), 0.0);
        self.normalizer.normalize_into(&obs, &mut obs_n);
        // The bf16 path rounds the observations to bf16 once per update, not once per epoch.
        let bf16 = cfg.backend == Backend::Fused && self.fused.kernel().is_some();
        obs_b.resize(if bf16 { obs_n.len() } else { 0 }, 0);
        roverfly_kernels::bf16::convert_slice(&obs_n[..obs_b.len()], &mut obs_b);
        let imitation = cfg.demonstrations.as_ref().map(|dc| {
            let weights: Vec<f32> = dc.action_weights.iter().map(|&w| w as f32).collect();
            (
                dc.schedule.at(dc.coef, progress),
                dc.minibatch_size,
                weights,
            )
        });
        let mut demo_x = Vec::new();
        let mut demo_n = Vec::new();
        let mut demo_t = Vec::new();
        let lr = cfg.lr_schedule.at(cfg.lr, progress);
        let clip = cfg.clip_schedule.at(cfg.clip, progress).max(1e-8);
        let mb = cfg.minibatch_size.min(n).max(1);
        let mut idx: Vec<usize> = (0..n).collect();
        let mut st = UpdateStats {
            lr,
            clip,
            samples: n,
            imitation_coef: imitation.as_ref().map_or(0.0, |(c, _, _)| *c),
            ..UpdateStats::default()
        };
        let mut steps = 0usize;
        let dev = Device::Cpu;
        'epochs: for epoch in 0..cfg.epochs {
            idx.shuffle(&mut self.rng);
            let mut kl_sum = 0.0;
            let mut kl_n = 0usize;
            for batch in idx.chunks(mb) {
                let b = batch.len();
                let mut x = Vec::with_capacity(if cfg.backend == Backend::Candle {
                    b * d
                } else {
                    0
                });
                let mut ac = Vec::with_capacity(b * a);
                let mut lp = Vec::with_capacity(b);
                let mut ad = Vec::with_capacity(b);
                let mut re = Vec::with_capacity(b);
                let mut ov = Vec::with_capacity(b);
                for &i in batch {
                    if cfg.backend == Backend::Candle {
                        x.extend_from_slice(&obs_n[i * d..(i + 1) * d]);
                    }
                    ac.extend_from_slice(&acts[i * a..(i + 1) * a]);
                    lp.push(logp[i]);
                    ad.push(adv[i]);
                    re.push(rets[i]);
                    ov.push(vals[i]);
                }
                if cfg.normalize_advantages && b > 1 {
                    let m = ad.iter().map(|&v| f64::from(v)).sum::<f64>() / b as f64;
                    let var = ad.iter().map(|&v| (f64::from(v) - m).powi(2)).sum::<f64>()
                        / (b - 1) as f64;
                    let s = var.sqrt() + 1e-8;
                    ad.iter_mut()
                        .for_each(|v| *v = ((f64::from(*v) - m) / s) as f32);
                }
                let (policy_loss, value_loss, entropy, approx_kl, clipfrac) = match cfg.backend {
                    Backend::Fused => {
                        let fs = self.fused.loss_and_grads_into(
                            &mut g,
                            &self.params,
                            if bf16 {
                                crate::fused::Rows::GatherBf16 {
                                    batch: &obs_b,
                                    index: batch,
                                }
                            } else {
                                crate::fused::Rows::Gather {
                                    batch: &obs_n,
                                    index: batch,
                                }
                            },
                            (&ac, &lp, &ad, &re, &ov),
                            clip,
                            &cfg,
                        );
                        if steps == 0 {
                            st.first_ratio_dev = (fs.ratio_dev_mean, fs.ratio_dev_max);
                        }
                        if let (Some((coef, rows, weights)), Some(demos)) =
                            (&imitation, &self.demos)
                        {
                            // At coef 0 (a linear schedule's end) the error is still measured;
                            // its gradient adds nothing.
                            use rand::Rng;
                            demo_x.clear();
                            demo_t.clear();
                            for _ in 0..*rows {
                                let i = self.rng.random_range(0..demos.rows());
                                let (o, t) = demos.row(i).ok_or_else(|| {
                                    candle_core::Error::Msg(format!("demonstration row {i}"))
                                })?;
                                demo_x.extend_from_slice(o);
                                demo_t.extend_from_slice(t);
                            }
                            demo_n.resize(demo_x.len(), 0.0);
                            self.normalizer.normalize_into(&demo_x, &mut demo_n);
                            st.imitation_error += self
                                .fused
                                .add_imitation_grads(
                                    &mut g,
                                    &self.params,
                                    &demo_n,
                                    &demo_t,
                                    weights,
                                    *coef,
                                )
                                .map_err(candle_core::Error::Msg)?;
                        }
                        // Clipping is a factor on the gradients inside the Adam step.
                        let norm = grad_norm(&g);
                        if norm.is_finite() {
                            st.grad_norm += norm;
                            self.opt.update_scaled(
                                &mut self.params,
                                &g,
                                clip_scale(norm, cfg.max_grad_norm),
                                lr,
                                cfg.threads,
                            );
                        } else {
                            // A non-finite gradient (overflow, or a non-finite input) would
                            // poison every weight through Adam's moments: skip the step.
                            st.skipped_steps += 1;
                        }
                        (fs.policy, fs.value, fs.entropy, fs.approx_kl, fs.clipfrac)
                    }
                    Backend::Candle => {
                        let l = losses(
                            &self.net,
                            &Tensor::from_vec(x, (b, d), &dev)?,
                            &Tensor::from_vec(ac, (b, a), &dev)?,
                            &Tensor::from_vec(lp, b, &dev)?,
                            &Tensor::from_vec(ad, b, &dev)?,
                            &Tensor::from_vec(re, b, &dev)?,
                            &Tensor::from_vec(ov, b, &dev)?,
                            clip,
                            &cfg,
                        )?;
                        let grads = l.total.backward()?;
                        let mut g = Vec::with_capacity(self.vars.len());
                        for (_, v) in &self.vars {
                            g.push(match grads.get(v.as_tensor()) {
                                Some(t) => host(t)?,
                                None => vec![0.0; v.elem_count()],
                            });
                        }
                        let norm = clip_grad_norm(&mut g, cfg.max_grad_norm);
                        if norm.is_finite() {
                            st.grad_norm += norm;
                            self.opt.update(&mut self.params, &g, lr);
                            self.sync_vars()?;
                        } else {
                            st.skipped_steps += 1;
                        }
                        (l.policy, l.value, l.entropy, l.approx_kl, l.clipfrac)
                    }
                };
                st.policy_loss += policy_loss;
                st.value_loss += value_loss;
                st.entropy = entropy;
                st.clipfrac += clipfrac;
                kl_sum += approx_kl;
                kl_n += 1;
                steps += 1;
            }
            st.approx_kl = kl_sum / kl_n.max(1) as f64;
            st.epochs = epoch + 1;
            if cfg.target_kl.is_some_and(|k| st.approx_kl > 1.5 * k) {
                break 'epochs;
            }
        }
        let k = steps.max(1) as f64;
        st.policy_loss /= k;
        st.value_loss /= k;
        st.clipfrac /= k;
        st.grad_norm /= k;
        st.imitation_error /= k;
        let mean_r = rets.iter().map(|&r| f64::from(r)).sum::<f64>() / n.max(1) as f64;
        let var_r = rets
            .iter()
            .map(|&r| (f64::from(r) - mean_r).powi(2))
            .sum::<f64>();
        let mean_e = rets
            .iter()
            .zip(&vals)
            .map(|(r, v)| f64::from(r - v))
            .sum::<f64>()
            / n.max(1) as f64;
        let var_e = rets
            .iter()
            .zip(&vals)
            .map(|(r, v)| (f64::from(r - v) - mean_e).powi(2))
            .sum::<f64>();
        st.explained_variance = if var_r > 0.0 {
            1.0 - var_e / var_r
        } else {
            f64::NAN
        };
        let ls = self.params.last().map_or(&[][..], Vec::as_slice);
        st.std = ls.iter().map(|&x| f64::from(x).exp()).sum::<f64>() / ls.len().max(1) as f64;
        self.normalizer.update(&obs);
        self.scratch = (obs, obs_n, obs_b);
        self.grads = g;
        self.version += 1;
        Ok(st)
    }
}
