//! The RoVerFly learning problem on top of [`roverfly_sim`]: tasks and reference trajectories,
//! the observation, sensor noise, reward, termination and truncation, domain randomisation,
//! and a vectorised batch of environments.
//!
//! * `config.rs` ([`EnvConfig`]): every constant, the paper and reference presets, validation.
//! * `reference.rs` ([`Trajectory`]): the payload-centric reference family, exact derivatives.
//! * `observation.rs` ([`ObsLayout`]): the observation's named blocks and offsets.
//! * `action.rs`: clip, Butterworth filter, delay models, the reference tvec cascade.
//! * `randomization.rs` ([`Episode`]): per-reset draws.
//! * `reward.rs` ([`RewardTerm`], [`RewardConfig`]): the reward's terms, weights, grouping.
//! * `termination.rs` ([`TerminationCause`], [`check_termination`]): how episodes end.
//! * `disturbance.rs` ([`DisturbanceConfig`]): impulse disturbances.
//! * [`Env`] (this file): one environment; [`VecEnv`]: a batch with auto-reset.
//!
//! Timing. Observation `n` is taken after `n` policy steps, at t_n = n·Δt. The reference used
//! for its errors, for the reward of the step that led to it, and for termination is the point
//! at index `c = n − observation.reference_lag` (the reference profile lags by one step, like the
//! code its policy was trained in); the preview covers `c + 1 … c + F` (or `c … c + F − 1` with
//! `preview_from_current`). Reward and termination use the true state; the observation the
//! noisy one.

mod action;
mod backplay;
mod config;
mod disturbance;
pub mod error;
pub mod layered;
mod observation;
mod randomization;
mod reference;
mod reward;
mod termination;
mod vec_env;

use std::collections::VecDeque;
use std::sync::Arc;

use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

pub use action::{
    dual_tanh, euler_zyx, tvec_force, ActionVec, Butterworth, ReferenceQueue, TvecController,
    MAX_ACTION_DIM,
};
pub use backplay::{
    write_replacing, Backplay, BackplayError, BackplayFlight, BACKPLAY_FORMAT, MAX_BACKPLAY_BYTES,
    MAX_BACKPLAY_FLIGHTS, MAX_BACKPLAY_STEPS,
};
pub use config::{
    ActionConfig, ActionKind, ClippedGaussian, DelayModel, EnvConfig, InitialStateConfig,
    InnerLoopState, NoiseConfig, ObservationConfig, Profile, QuadPoint, RandomizationConfig, Range,
    StartRetry, TaskConfig, TaskKind, TrainingConfig, TvecConfig, MAX_BACKPLAY_AFTER_UPDATES,
    MAX_HISTORY, MAX_PREVIEW, REFERENCE_CABLE_NATURAL_FREQUENCY,
};
pub use disturbance::DisturbanceConfig;
pub use error::{ConfigError, EnvError, ParamsError, SimError};
pub use observation::{ObsBlock, ObsLayout, ERROR_DIM, REFERENCE_ROW_DIM, STATE_DIM};
pub use randomization::{sample_episode, Episode, EpisodeOverrides};
pub use reference::{cable_direction, held_out_set, PayloadReference, ReferencePoint, Trajectory};
pub use reward::{
    action_norm, action_rate_error, ActionRateWeighting, RewardConfig, RewardGrouping, RewardTerm,
    RewardTerms,
};
pub use termination::{check_termination, EpisodeEnd, TerminationCause, TerminationConfig};
pub use vec_env::{FinishedEpisode, VecEnv};

use action::ActionDelay;
use roverfly_sim::{ctbr_thrust_action, Command, Mixer, Simulator};

/// Summary of a finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Sum of rewards.
    pub episode_return: f64,
    /// Policy steps.
    pub length: u32,
    /// Payload RMSE sqrt(mean ‖x_P − x_P^d‖²) over the episode's steps, m.
    pub payload_rmse: f64,
    /// Per-axis payload RMSE, m.
    pub payload_rmse_axes: [f64; 3],
    /// How it ended.
    pub end: EpisodeEnd,
    /// Mean of each reward term over the episode.
    pub reward_terms: RewardTerms,
    /// Effective payload mass of the episode, kg.
    pub payload_mass: f64,
    /// Effective cable length of the episode, m.
    pub cable_length: f64,
    /// The simulator's message when the episode ended on a numerical fault.
    pub fault: Option<String>,
}

/// The result of one step of one environment.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// Reward of the step.
    pub reward: f64,
    /// Each weighted reward term of the step.
    pub terms: RewardTerms,
    /// Set when the episode failed.
    pub terminated: Option<TerminationCause>,
    /// The time limit was reached (never together with `terminated`).
    pub truncated: bool,
    /// The episode's summary, when it ended with this step.
    pub finished: Option<EpisodeStats>,
}

/// sin and cos of `x`; a Taylor polynomial (exact to double precision) for the small noise
/// angles, which saves the library calls.
#[inline]
fn small_sin_cos(x: f64) -> (f64, f64) {
    if x.abs() >= 0.1 {
        return x.sin_cos();
    }
    let x2 = x * x;
    let sin = x
        * (1.0
            - x2 / 6.0
                * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0 * (1.0 - x2 / 110.0)))));
    let cos = 1.0
        - x2 / 2.0
            * (1.0
                - x2 / 12.0
                    * (1.0
                        - x2 / 30.0 * (1.0 - x2 / 56.0 * (1.0 - x2 / 90.0 * (1.0 - x2 / 132.0)))));
    (sin, cos)
}

/// R(θ + η) for the ZYX Euler angles θ of `rot` and a perturbation η (roll, pitch, yaw): the
/// paper's attitude noise. The sines and cosines of θ are read off R (no inverse
/// trigonometry) except near gimbal lock.
#[inline]
fn perturb_euler(
    rot: &Rotation3<f64>,
    euler: Option<Vector3<f64>>,
    eta: &Vector3<f64>,
) -> Rotation3<f64> {
    let r = rot.matrix();
    let cth = r[(2, 1)].hypot(r[(2, 2)]);
    if cth < 1e-6 {
        let e = euler.unwrap_or_else(|| euler_zyx(r)) + eta;
        return Rotation3::from_euler_angles(e.x, e.y, e.z);
    }
    let (sr0, cr0) = (r[(2, 1)] / cth, r[(2, 2)] / cth);
    let (sp0, cp0) = (-r[(2, 0)], cth);
    let (sy0, cy0) = (r[(1, 0)] / cth, r[(0, 0)] / cth);
    let add = |s0: f64, c0: f64, d: f64| {
        let (sd, cd) = small_sin_cos(d);
        (s0 * cd + c0 * sd, c0 * cd - s0 * sd)
    };
    let (sr, cr) = add(sr0, cr0, eta.x);
    let (sp, cp) = add(sp0, cp0, eta.y);
    let (sy, cy) = add(sy0, cy0, eta.z);
    Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    ))
}

/// The state as the sensors report it (noise applied).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Measured {
    x_q: Vector3<f64>,
    rot: Rotation3<f64>,
    x_p: Vector3<f64>,
    v_q: Vector3<f64>,
    omega: Vector3<f64>,
    v_p: Vector3<f64>,
}

/// A window of reference points by step index, filled on demand.
#[derive(Debug, Clone, Default)]
struct ReferenceWindow {
    first: i64,
    points: VecDeque<ReferencePoint>,
}

#[derive(Debug, Clone, Default)]
struct Accumulator {
    ret: f64,
    sq: [f64; 3],
    terms: RewardTerms,
}

/// One environment: a randomised quadrotor–payload episode at a time, stepped by the policy.
///
/// ```
/// use std::sync::Arc;
/// use roverfly_env::{Env, EnvConfig};
///
/// let cfg = Arc::new(EnvConfig::paper());
/// let mut env = Env::new(cfg, 42, 0)?;
/// let mut obs = vec![0.0f32; env.obs_dim()];
/// env.reset(&mut obs)?;
/// let hover = env.hover_action();
/// let out = env.step(&hover, &mut obs)?;
/// assert!(out.reward > 0.0 && out.terminated.is_none());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Env {
    cfg: Arc<EnvConfig>,
    layout: ObsLayout,
    rng: ChaCha8Rng,
    nominal_mixer: Mixer,
    sim: Simulator,
    episode: Episode,
    tvec: TvecController,
    filter: Option<Butterworth>,
    /// The filter run on the observed actions ([`Env::step_observing`]): the same inputs as
    /// `filter` unless a step observes another action than it flies.
    seen_filter: Option<Butterworth>,
    delay: ActionDelay,
    refs: ReferenceWindow,
    step: u32,
    history: Vec<f32>,
    history_head: usize,
    raw_actions: VecDeque<ActionVec>,
    applied: ActionVec,
    /// The applied action as the observation reports it (`applied` unless a step observes
    /// another action than it flies).
    seen_applied: ActionVec,
    initial_action: ActionVec,
    measured: Measured,
    next_impulse_tick: u64,
    contact: bool,
    acc: Accumulator,
    weights: RewardTerms,
    action_rate_weights: Vec<f64>,
    row_dim: usize,
    /// [`TrainingConfig::failed_start_retries`], read before the table is applied.
    retry: Option<StartRetry>,
    /// The episode failed inside the retry window: the next [`Env::reset`] flies its start again.
    retry_pending: bool,
    /// How many times in a row the current start has been flown again.
    retried: u32,
    /// [`TrainingConfig::termination_penalty`] (0 when unset), read before the table is
    /// applied.
    termination_penalty: f64,
    /// [`TrainingConfig::backplay_file`] and its settings, read before the table is applied.
    backplay: Option<BackplayDraw>,
    /// Flying a recorded flight's actions ([`Env::reset`] under backplay): no impulse is drawn.
    replaying: bool,
    /// This episode started from a backplay flight: which flight, and the step it was handed
    /// over at.
    backplayed: Option<(usize, u32)>,
    /// The step this episode is truncated at: `episode_steps`, or earlier for a backplay
    /// episode ([`TrainingConfig::backplay_seconds`]).
    end_step: u32,
    /// The version of the policy flying ([`Env::set_policy_version`]), against
    /// [`TrainingConfig::backplay_after_updates`].
    policy_version: u64,
}

/// [`TrainingConfig::backplay_file`] as an environment draws from it.
#[derive(Debug, Clone)]
struct BackplayDraw {
    flights: Arc<Backplay>,
    /// [`TrainingConfig::backplay_fraction`].
    fraction: f64,
    /// [`TrainingConfig::backplay_until`] (1 when unset).
    until: f64,
    /// [`TrainingConfig::backplay_seconds`] in policy steps (`u32::MAX` when unset).
    steps_after: u32,
    /// [`TrainingConfig::backplay_after_updates`] (0 when unset).
    after_updates: u64,
}

impl Env {
    /// An environment for `cfg` whose generator is stream `stream` of `seed`: environment `i`
    /// of a batch uses stream `i`, so its episodes do not depend on the batch size or on how
    /// the batch is split over threads. Draws the first episode.
    ///
    /// The environment flies `cfg` as training does ([`EnvConfig::as_trained`]): an evaluation
    /// passes a configuration without its training settings.
    pub fn new(cfg: Arc<EnvConfig>, seed: u64, stream: u64) -> Result<Self, ConfigError> {
        Self::with_backplay(cfg, seed, stream, None)
    }

    /// [`Env::new`] with `training.backplay_file`'s flights already read (a batch reads the
    /// file once for all its environments, [`VecEnv`]); `None` reads it here if the
    /// configuration names one. Refused: flights given to a configuration without backplay.
    pub fn with_backplay(
        cfg: Arc<EnvConfig>,
        seed: u64,
        stream: u64,
        backplay: Option<Arc<Backplay>>,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let flights = match (cfg.training.backplay_fraction, backplay) {
            (Some(_), Some(b)) => Some(b),
            (Some(_), None) => Backplay::for_env(&cfg)?.map(Arc::new),
            (None, Some(_)) => {
                return Err(ConfigError::invalid(
                    "training.backplay_file",
                    "unset",
                    "set, when backplay flights are given",
                ))
            }
            (None, None) => None,
        };
        let tr = &cfg.training;
        let backplay = flights.map(|flights| BackplayDraw {
            flights,
            fraction: tr.backplay_fraction.unwrap_or(0.0),
            until: tr.backplay_until.unwrap_or(1.0),
            steps_after: tr.backplay_seconds.map_or(u32::MAX, |t| {
                (t / cfg.policy_dt())
                    .round()
                    .clamp(1.0, f64::from(u32::MAX)) as u32
            }),
            after_updates: tr.backplay_after_updates.unwrap_or(0),
        });
        let retry = cfg.start_retry();
        let termination_penalty = cfg.training.termination_penalty.unwrap_or(0.0);
        let cfg = if cfg.training.is_empty() {
            cfg
        } else {
            Arc::new(cfg.as_trained())
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        let layout = cfg.layout();
        let nominal_mixer = Mixer::from_params(&cfg.sim)?;
        let episode = sample_episode(&cfg, &EpisodeOverrides::default(), &mut rng);
        let sim = Simulator::with_mixer(episode.params.clone(), nominal_mixer.clone())
            .map_err(ConfigError::Sim)?;
        let tvec = TvecController::new(
            &cfg.action.tvec,
            cfg.sim.rotors.max_thrust,
            cfg.sim.integrator.dt,
        )?;
        let filter = cfg
            .action
            .filter_cutoff_hz
            .map(|fc| Butterworth::new(fc, 1.0 / cfg.policy_dt()));
        let delay = ActionDelay::new(
            cfg.action.delay,
            cfg.randomization.delay,
            cfg.sim.integrator.dt,
        );
        let weights = cfg.reward.effective_weights();
        let action_rate_weights = cfg.reward.action_rate_weights();
        let n = cfg.reward.action_rate_window;
        let row_dim = STATE_DIM + REFERENCE_ROW_DIM + layout.action_dim;
        let h = cfg.observation.history;
        let mut env = Self {
            layout,
            rng,
            nominal_mixer,
            sim,
            episode,
            tvec,
            seen_filter: filter.clone(),
            filter,
            delay,
            refs: ReferenceWindow::default(),
            step: 0,
            history: vec![0.0; h * row_dim],
            history_head: 0,
            raw_actions: VecDeque::with_capacity(n + 1),
            applied: [0.0; MAX_ACTION_DIM],
            seen_applied: [0.0; MAX_ACTION_DIM],
            initial_action: [0.0; MAX_ACTION_DIM],
            measured: Measured {
                x_q: Vector3::zeros(),
                rot: Rotation3::identity(),
                x_p: Vector3::zeros(),
                v_q: Vector3::zeros(),
                omega: Vector3::zeros(),
                v_p: Vector3::zeros(),
            },
            next_impulse_tick: 0,
            contact: false,
            acc: Accumulator::default(),
            weights,
            action_rate_weights,
            row_dim,
            cfg,
            retry,
            retry_pending: false,
            retried: 0,
            termination_penalty,
            backplay,
            replaying: false,
            backplayed: None,
            policy_version: 0,
            end_step: 0,
        };
        env.begin_episode_state();
        Ok(env)
    }

    /// The configuration as this environment flies it (with any `[env.training]` settings
    /// written in, [`EnvConfig::as_trained`]).
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The observation layout.
    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }

    /// Observation entries.
    pub fn obs_dim(&self) -> usize {
        self.layout.dim
    }

    /// Action entries.
    pub fn action_dim(&self) -> usize {
        self.layout.action_dim
    }

    /// The current episode's draws.
    pub fn episode(&self) -> &Episode {
        &self.episode
    }

    /// The simulator (read-only: the true state, rotor thrusts, cable).
    pub fn sim(&self) -> &Simulator {
        &self.sim
    }

    /// Policy steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// Reference point at step index `i` (clamped at 0) for this episode's cable.
    pub fn reference_point(&self, i: i64) -> ReferencePoint {
        self.point_at(i)
    }

    /// The reference point the reward, the termination checks and the payload RMSE of the
    /// current step use (the reference profile's one-step lag included).
    pub fn current_reference(&self) -> ReferencePoint {
        self.point_at(self.current_index())
    }

    /// The true payload position error x_P − x_P^d against [`Self::current_reference`], m.
    pub fn payload_error(&self) -> Vector3<f64> {
        self.sim.state().payload_pos_world - self.current_reference().x_p
    }

    /// An action that holds hover for this episode's total mass at zero rates (CTBR), or the
    /// thrust vector of that weight (tvec): a neutral action for tests and baselines.
    pub fn hover_action(&self) -> Vec<f32> {
        let a = self.hover_action_vec();
        a[..self.action_dim()].iter().map(|&x| x as f32).collect()
    }

    /// Starts a new randomised episode and writes its first observation into `obs`. Under
    /// [`TrainingConfig::failed_start_retries`] a start that just failed is flown again instead.
    ///
    /// Under [`TrainingConfig::backplay_file`], a fraction of the resets starts instead part of
    /// the way along a recorded flight: a flight and a step `k` uniform over `0..=steps` are
    /// drawn, its start is flown with the recorded actions up to `k` (without impulse
    /// disturbances; the observations carry their usual noise), and `obs` is the observation
    /// at step `k`. A replay that ends the episode (it cannot, for a flight that completed
    /// under the same physics) falls back to a fresh draw. Under
    /// [`TrainingConfig::backplay_after_updates`] no reset backplays (nor draws for it) until
    /// [`Env::set_policy_version`] has reached that update.
    pub fn reset(&mut self, obs: &mut [f32]) -> Result<(), EnvError> {
        if self.retry_pending {
            self.check_obs(obs)?;
            self.retry_pending = false;
            self.retried += 1;
            let episode = self.episode.clone();
            return self.start(episode, obs);
        }
        if let Some(draw) = self
            .backplay
            .clone()
            .filter(|d| self.policy_version >= d.after_updates)
        {
            if self.rng.random::<f64>() < draw.fraction {
                self.check_obs(obs)?;
                self.retried = 0;
                let b = &draw.flights;
                let i = self.rng.random_range(0..b.len());
                let steps = b.flight_steps(i);
                let last = ((steps as f64) * draw.until).round() as usize;
                let k = self.rng.random_range(0..=last.min(steps));
                if self.start_along(b, i, k, obs)? {
                    return Ok(());
                }
            }
        }
        self.reset_with(&EpisodeOverrides::default(), obs)
    }

    /// Starts flight `i` of `b` and flies its recorded actions up to step `k` (at most its
    /// recorded steps), as a backplay reset does ([`Env::reset`]); `obs` is the observation at
    /// the hand-over. `false` (and the episode is then over) if the replay ended it first.
    /// Refused: a flight recorded under another action space, or an index past the file.
    pub fn start_along(
        &mut self,
        b: &Backplay,
        i: usize,
        k: usize,
        obs: &mut [f32],
    ) -> Result<bool, EnvError> {
        let a = b.action_dim();
        if a != self.action_dim() {
            return Err(EnvError::ActionLength {
                expected: self.action_dim(),
                got: a,
            });
        }
        let Some((flight, episode)) = b.flight(i) else {
            return Err(EnvError::NoBackplayFlight {
                index: i,
                flights: b.len(),
            });
        };
        let k = k.min(b.flight_steps(i));
        self.start(episode.clone(), obs)?;
        self.replaying = true;
        let mut replay = Ok(true);
        for row in flight.actions.chunks_exact(a).take(k) {
            match self.step(row, obs) {
                Ok(o) if o.finished.is_none() => {}
                other => {
                    replay = other.map(|_| false);
                    break;
                }
            }
        }
        self.replaying = false;
        // Impulses resume at the hand-over as they start at an episode's first step.
        self.next_impulse_tick = self.sim.tick();
        self.retry_pending = false;
        if !replay? {
            return Ok(false);
        }
        let k = k as u32;
        self.backplayed = Some((i, k));
        let after = self.backplay.as_ref().map_or(u32::MAX, |d| d.steps_after);
        self.end_step = self.end_step.min(k.saturating_add(after));
        Ok(true)
    }

    /// The version of the policy that flies the next episodes (the learner update it came
    /// from): under [`TrainingConfig::backplay_after_updates`] backplay resets begin once it
    /// reaches that update. 0 until set.
    pub fn set_policy_version(&mut self, version: u64) {
        self.policy_version = version;
    }

    /// The version last given to [`Env::set_policy_version`] (0 until then).
    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    /// For an episode started from a backplay flight ([`TrainingConfig::backplay_file`]):
    /// the flight's index in the file and the step the policy took over at.
    pub fn backplayed(&self) -> Option<(usize, u32)> {
        self.backplayed
    }

    /// Starts a new episode with some draws pinned (evaluation grids, held-out trajectories).
    pub fn reset_with(
        &mut self,
        overrides: &EpisodeOverrides,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        self.check_obs(obs)?;
        self.retry_pending = false;
        self.retried = 0;
        let episode = sample_episode(&self.cfg, overrides, &mut self.rng);
        self.start(episode, obs)
    }

    /// How many times in a row the current start has been flown again (0 for a fresh draw).
    pub fn start_retries(&self) -> u32 {
        self.retried
    }

    fn start(&mut self, episode: Episode, obs: &mut [f32]) -> Result<(), EnvError> {
        self.backplayed = None;
        self.sim = Simulator::with_mixer(episode.params.clone(), self.nominal_mixer.clone())
            .map_err(|e| EnvError::Params(e.to_string()))?;
        self.episode = episode;
        self.begin_episode_state();
        self.first_observation(obs);
        Ok(())
    }

    fn check_obs(&self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() == self.obs_dim() {
            Ok(())
        } else {
            Err(EnvError::BufferLength {
                what: "observation buffer",
                expected: self.obs_dim(),
                got: obs.len(),
            })
        }
    }

    fn hover_action_vec(&self) -> ActionVec {
        let p = &self.episode.params;
        // Quadrotor and payload, free or carried rigidly at the hook.
        let weight = p.hover_weight();
        match self.cfg.action.kind {
            ActionKind::Ctbr => [
                ctbr_thrust_action(&self.cfg.sim, weight).clamp(-1.0, 1.0),
                0.0,
                0.0,
                0.0,
            ],
            ActionKind::Tvec => {
                let tv = &self.cfg.action.tvec;
                // Invert the monotone dual tanh by bisection on [−1, 1].
                let (mut lo, mut hi) = (-1.0f64, 1.0f64);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if dual_tanh(mid, tv.thrust_low, tv.thrust_high) < weight {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                [0.0, 0.0, 0.5 * (lo + hi), 0.0]
            }
        }
    }

    /// Resets everything but the simulator and the draws, from `self.episode`.
    fn begin_episode_state(&mut self) {
        let cfg = Arc::clone(&self.cfg);
        let initial = if cfg.action.initial_rotor_thrust.is_some() {
            [0.0; MAX_ACTION_DIM]
        } else {
            self.hover_action_vec()
        };
        let weight = self.episode.params.hover_weight();
        let start = match cfg.action.kind {
            ActionKind::Ctbr => Command::Ctbr(initial),
            ActionKind::Tvec => Command::RotorThrusts([weight / 4.0; 4]),
        };
        self.sim.reset(self.episode.initial, start);
        if let Some(f) = cfg.action.initial_rotor_thrust {
            self.sim.set_rotor_thrusts([f; 4]);
        }
        self.initial_action = initial;
        self.applied = initial;
        self.seen_applied = initial;
        for f in [&mut self.filter, &mut self.seen_filter]
            .into_iter()
            .flatten()
        {
            f.reset(&initial);
        }
        match &mut self.delay {
            ActionDelay::Clean(line) => {
                let h = cfg.sim.integrator.dt;
                let n = (self.episode.delay / h + 0.5 + 1e-9).floor().max(0.0) as usize;
                *line = roverfly_sim::DelayLine::new(n, initial);
            }
            ActionDelay::Queue(q) => q.reset(0, &initial, &mut self.rng),
        }
        self.tvec.reset();
        self.raw_actions.clear();
        for _ in 0..cfg.reward.action_rate_window {
            self.raw_actions.push_back(initial);
        }
        self.refs = ReferenceWindow::default();
        self.step = 0;
        self.end_step = cfg.episode_steps;
        self.history_head = 0;
        self.acc = Accumulator::default();
        self.next_impulse_tick = 0;
    }

    fn point_at(&self, i: i64) -> ReferencePoint {
        let t = i.max(0) as f64 * self.cfg.policy_dt();
        self.episode
            .trajectory
            .point(t, self.episode.params.gravity, self.episode.cable_length)
    }

    /// Makes the window hold indices `lo..=hi`.
    fn ensure_refs(&mut self, lo: i64, hi: i64) {
        let lo = lo.max(0);
        let hi = hi.max(lo);
        let w = &mut self.refs;
        let cached_end = w.first + w.points.len() as i64;
        if w.points.is_empty() || lo < w.first || lo > cached_end {
            w.points.clear();
            w.first = lo;
        }
        while self.refs.first < lo {
            self.refs.points.pop_front();
            self.refs.first += 1;
        }
        let mut next = self.refs.first + self.refs.points.len() as i64;
        while next <= hi {
            let p = self.point_at(next);
            self.refs.points.push_back(p);
            next += 1;
        }
    }

    #[inline]
    fn cached(&self, i: i64) -> &ReferencePoint {
        let k = (i.max(0) - self.refs.first) as usize;
        &self.refs.points[k]
    }

    fn current_index(&self) -> i64 {
        i64::from(self.step) - i64::from(self.cfg.observation.reference_lag)
    }

    fn preview_start(&self) -> i64 {
        self.current_index() + i64::from(!self.cfg.observation.preview_from_current)
    }

    fn refresh_refs(&mut self) {
        let c = self.current_index();
        let hi = self.preview_start() + self.cfg.observation.preview as i64 - 1;
        self.ensure_refs(c, hi);
    }

    #[inline]
    fn clipped_gauss(&mut self, g: ClippedGaussian) -> f64 {
        let n: f64 = self.rng.sample(StandardNormal);
        (g.sigma * n).clamp(-g.clip, g.clip)
    }

    fn noise3(&mut self, g: ClippedGaussian) -> Vector3<f64> {
        let x = self.clipped_gauss(g);
        let y = self.clipped_gauss(g);
        let z = self.clipped_gauss(g);
        Vector3::new(x, y, z)
    }

    /// Reads the sensors: the true state plus clipped Gaussian noise (positions, velocities,
    /// ZYX Euler angles before rebuilding R, body rates).
    fn measure(&mut self, euler: Option<Vector3<f64>>) -> Measured {
        let mut s = *self.sim.state();
        let rot = s.rotation();
        let com = Vector3::from(self.episode.params.quad.com_offset_body);
        if self.cfg.observation.quad_point == QuadPoint::BodyOrigin && com != Vector3::zeros() {
            // The body origin is −c from the centre of mass, in the body frame.
            s.pos_world -= rot * com;
            s.vel_world -= rot * s.omega_body.cross(&com);
        }
        let n = &self.cfg.noise;
        if !n.enabled {
            return Measured {
                x_q: s.pos_world,
                rot,
                x_p: s.payload_pos_world,
                v_q: s.vel_world,
                omega: s.omega_body,
                v_p: s.payload_vel_world,
            };
        }
        let (gp, gv, ga, gr) = (n.position, n.velocity, n.attitude, n.body_rate);
        let x_q = s.pos_world + self.noise3(gp);
        let x_p = s.payload_pos_world + self.noise3(gp);
        let v_q = s.vel_world + self.noise3(gv);
        let v_p = s.payload_vel_world + self.noise3(gv);
        let eta = self.noise3(ga);
        let omega = s.omega_body + self.noise3(gr);
        Measured {
            x_q,
            rot: perturb_euler(&rot, euler, &eta),
            x_p,
            v_q,
            omega,
            v_p,
        }
    }

    /// Writes the 26 state entries of `m`.
    fn write_state(&self, m: &Measured, out: &mut [f32]) {
        let o = &self.cfg.observation;
        let r = m.rot.matrix();
        let mut k = 0;
        let mut put = |v: f64| {
            out[k] = v as f32;
            k += 1;
        };
        for i in 0..3 {
            put(m.x_q[i] / o.quad_position_scale);
        }
        for i in 0..3 {
            for j in 0..3 {
                put(r[(i, j)]);
            }
        }
        for i in 0..3 {
            put(m.x_p[i] / o.payload_position_scale);
        }
        for i in 0..3 {
            put(m.v_q[i] / o.quad_velocity_scale);
        }
        for i in 0..3 {
            put(m.omega[i] / o.body_rate_scale);
        }
        for i in 0..3 {
            put(m.v_p[i] / o.payload_velocity_scale);
        }
        put(self.episode.payload_mass);
        put(self.episode.cable_length);
    }

    fn write_reference_row(&self, p: &ReferencePoint, out: &mut [f32]) {
        let o = &self.cfg.observation;
        for i in 0..3 {
            out[i] = (p.x_q[i] / o.quad_position_scale) as f32;
            out[3 + i] = (p.x_p[i] / o.payload_position_scale) as f32;
            out[6 + i] = (p.v_q[i] / o.quad_velocity_scale) as f32;
            out[9 + i] = (p.v_p[i] / o.payload_velocity_scale) as f32;
        }
    }

    /// Builds observation `self.step` from fresh measurements into `obs`, then records its
    /// history row (with `seen`, the raw action that led to it as the observation reports it:
    /// the flown one unless the step observed another, [`Env::step_observing`]; the applied
    /// block reports `seen_applied` likewise). The caller has refreshed the reference window
    /// for this step. `euler`: the true state's ZYX angles when the caller has them.
    fn observe(&mut self, seen: &ActionVec, euler: Option<Vector3<f64>>, obs: &mut [f32]) {
        let m = self.measure(euler);
        self.measured = m;
        let a = self.action_dim();
        let h = self.cfg.observation.history;
        let f = self.cfg.observation.preview;
        let rt = m.rot.transpose();
        let body = |v: Vector3<f64>, out: &mut [f32]| {
            let b = rt * v;
            out[0] = b.x as f32;
            out[1] = b.y as f32;
            out[2] = b.z as f32;
        };

        self.write_state(&m, &mut obs[..STATE_DIM]);
        let c = self.current_index();
        let cur = *self.cached(c);
        let e = &mut obs[STATE_DIM..STATE_DIM + ERROR_DIM];
        body(m.x_p - cur.x_p, &mut e[0..3]);
        body(m.v_p - cur.v_p, &mut e[3..6]);
        body(m.x_q - cur.x_q, &mut e[6..9]);
        body(m.v_q - cur.v_q, &mut e[9..12]);
        let mut k = STATE_DIM + ERROR_DIM;
        for i in 0..a {
            obs[k + i] = self.seen_applied[i] as f32;
        }
        k += a;

        // History: rows oldest first, split into the state, reference and action blocks.
        let rd = self.row_dim;
        for r in 0..h {
            let row = &self.history[((self.history_head + r) % h) * rd..][..rd];
            obs[k + r * STATE_DIM..k + (r + 1) * STATE_DIM].copy_from_slice(&row[..STATE_DIM]);
            let kr = k + h * STATE_DIM + r * REFERENCE_ROW_DIM;
            obs[kr..kr + REFERENCE_ROW_DIM]
                .copy_from_slice(&row[STATE_DIM..STATE_DIM + REFERENCE_ROW_DIM]);
            let ka = k + h * (STATE_DIM + REFERENCE_ROW_DIM) + r * a;
            obs[ka..ka + a].copy_from_slice(&row[STATE_DIM + REFERENCE_ROW_DIM..]);
        }
        k += h * rd;

        // Preview: four blocks of F × 3.
        let j0 = self.preview_start();
        let omit_l = self.cfg.observation.preview_quad_omits_length;
        for i in 0..f {
            let p = self.cached(j0 + i as i64);
            let (xq, vq) = if omit_l {
                (p.x_p - p.q, p.v_p - p.q_dot)
            } else {
                (p.x_q, p.v_q)
            };
            let (xp, vp) = (p.x_p, p.v_p);
            body(m.x_p - xp, &mut obs[k + 3 * i..]);
            body(m.v_p - vp, &mut obs[k + 3 * (f + i)..]);
            body(m.x_q - xq, &mut obs[k + 3 * (2 * f + i)..]);
            body(m.v_q - vq, &mut obs[k + 3 * (3 * f + i)..]);
        }
        debug_assert_eq!(k + 12 * f, self.obs_dim());

        // Record this observation's history row.
        if h > 0 {
            let head = self.history_head;
            let mut row_ref = [0.0f32; REFERENCE_ROW_DIM];
            self.write_reference_row(&cur, &mut row_ref);
            let (state, rest) = self.history[head * rd..(head + 1) * rd].split_at_mut(STATE_DIM);
            state.copy_from_slice(&obs[..STATE_DIM]);
            let (refs, acts) = rest.split_at_mut(REFERENCE_ROW_DIM);
            refs.copy_from_slice(&row_ref);
            for i in 0..a {
                acts[i] = seen[i] as f32;
            }
            self.history_head = (head + 1) % h;
        }
    }

    fn first_observation(&mut self, obs: &mut [f32]) {
        // The history starts as H copies of a first measurement with its own noise draw, the
        // reference start and the initial action.
        self.refresh_refs();
        let h = self.cfg.observation.history;
        if h > 0 {
            let m = self.measure(None);
            let mut row = vec![0.0f32; self.row_dim];
            self.write_state(&m, &mut row[..STATE_DIM]);
            let start = self.point_at(0);
            self.write_reference_row(&start, &mut row[STATE_DIM..STATE_DIM + REFERENCE_ROW_DIM]);
            for i in 0..self.action_dim() {
                row[STATE_DIM + REFERENCE_ROW_DIM + i] = self.initial_action[i] as f32;
            }
            for r in 0..h {
                self.history[r * self.row_dim..(r + 1) * self.row_dim].copy_from_slice(&row);
            }
        }
        let initial = self.initial_action;
        self.observe(&initial, None, obs);
    }

    /// Takes one policy step with `action` (clipped to [−1, 1]; NaN is refused) and writes the
    /// next observation into `obs`. After `terminated` or `truncated`, call [`Env::reset`].
    pub fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        self.step_indexed(0, action, None, obs)
    }

    /// Flies `action` as [`Env::step`] does, but the observation's action entries (the
    /// applied action and, from this step on, the history's action rows) record `observed`
    /// (clipped and filtered the same way) instead. A training rollout passes the policy's
    /// mean here so that the observation does not reveal the exploration noise
    /// (`policy.observe_mean_action`). The physics, reward and termination see only `action`;
    /// with `observed == action` this is `step` bit for bit.
    pub fn step_observing(
        &mut self,
        action: &[f32],
        observed: &[f32],
        obs: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        self.step_indexed(0, action, Some(observed), obs)
    }

    /// `action` clipped to [−1, 1], with a non-finite or missing entry refused.
    fn clipped(&self, env_index: usize, action: &[f32]) -> Result<ActionVec, EnvError> {
        let a = self.action_dim();
        if action.len() != a {
            return Err(EnvError::ActionLength {
                expected: a,
                got: action.len(),
            });
        }
        let mut raw = [0.0; MAX_ACTION_DIM];
        for (i, &x) in action.iter().enumerate() {
            if !x.is_finite() {
                return Err(EnvError::NonFiniteAction {
                    env: env_index,
                    index: i,
                    value: x,
                });
            }
            raw[i] = f64::from(x).clamp(-1.0, 1.0);
        }
        Ok(raw)
    }

    pub(crate) fn step_indexed(
        &mut self,
        env_index: usize,
        action: &[f32],
        observed: Option<&[f32]>,
        obs: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        let raw = self.clipped(env_index, action)?;
        let seen = match observed {
            Some(o) => self.clipped(env_index, o)?,
            None => raw,
        };
        self.check_obs(obs)?;
        self.applied = match &mut self.filter {
            Some(f) => f.apply(&raw),
            None => raw,
        };
        self.seen_applied = match &mut self.seen_filter {
            Some(f) => f.apply(&seen),
            None => seen,
        };
        let fault = self.advance_plant();
        self.step += 1;
        let time = f64::from(self.step) * self.cfg.policy_dt();

        // Reward and termination on the true state against reference point c.
        self.refresh_refs();
        let cur = *self.cached(self.current_index());
        let s = *self.sim.state();
        let err_p = s.payload_pos_world - cur.x_p;
        let euler = euler_zyx(s.rotation().matrix());
        let (reward, terms) = self.reward(&raw, &s, &err_p, &euler);

        let terminated = if fault.is_some() {
            Some(TerminationCause::NumericalFault)
        } else {
            check_termination(&self.cfg.termination, &s, &cur, &euler, self.contact, time)
        };
        let reward = match terminated {
            Some(_) => reward - self.termination_penalty,
            None => reward,
        };
        let truncated = terminated.is_none() && self.step >= self.end_step;
        if let (Some(r), Some(cause), None) = (self.retry, terminated, self.backplayed) {
            self.retry_pending = cause != TerminationCause::NumericalFault
                && self.step <= r.within_steps
                && self.retried < r.max;
        }

        self.acc.ret += reward;
        for i in 0..3 {
            self.acc.sq[i] += err_p[i] * err_p[i];
        }
        for k in RewardTerm::ALL {
            self.acc.terms[k] += terms[k];
        }

        self.raw_actions.pop_front();
        self.raw_actions.push_back(raw);
        self.observe(&seen, Some(euler), obs);

        let finished = (terminated.is_some() || truncated).then(|| {
            let n = f64::from(self.step);
            let axes = self.acc.sq.map(|x| (x / n).sqrt());
            let m = self.acc.terms.map(|x| x / n);
            EpisodeStats {
                episode_return: self.acc.ret,
                length: self.step,
                payload_rmse: (self.acc.sq.iter().sum::<f64>() / n).sqrt(),
                payload_rmse_axes: axes,
                end: match terminated {
                    Some(c) => EpisodeEnd::Terminated(c),
                    None => EpisodeEnd::Truncated,
                },
                reward_terms: m,
                payload_mass: self.episode.payload_mass,
                cable_length: self.episode.cable_length,
                fault: fault.clone(),
            }
        });
        Ok(StepOutcome {
            reward,
            terms,
            terminated,
            truncated,
            finished,
        })
    }
}

impl Env {
    /// Runs the substeps of one policy step under `self.applied`; returns the simulator's
    /// message if it failed (the state before the failing substep is kept).
    fn advance_plant(&mut self) -> Option<String> {
        let cfg = Arc::clone(&self.cfg);
        let dt = cfg.sim.integrator.dt;
        let tick0 = self.sim.tick();
        if let ActionDelay::Queue(q) = &mut self.delay {
            q.push(tick0, &self.applied);
        }
        let push_height = match cfg.sim.aero.ground_effect {
            roverfly_sim::GroundEffect::Push { height, .. } => height,
            _ => f64::NEG_INFINITY,
        };
        // The direction only matters below the push height; drawing it only there saves the
        // draws and trigonometry of every other step (still a pure function of the seed).
        if cfg.randomization.ground_push_direction && self.sim.state().pos_world.z < push_height {
            let theta = std::f64::consts::TAU * self.rng.random::<f64>();
            let phi = std::f64::consts::FRAC_PI_2 * self.rng.random::<f64>();
            self.sim.set_ground_push_direction(Vector3::new(
                phi.sin() * theta.cos(),
                phi.sin() * theta.sin(),
                phi.cos(),
            ));
        }
        let ds = &cfg.disturbances;
        if ds.enabled && !self.replaying && tick0 >= self.next_impulse_tick {
            let (impulse, ticks) = ds.draw(&mut self.rng, self.sim.time(), dt);
            self.sim.schedule_impulse(impulse);
            self.next_impulse_tick = tick0 + ticks;
        }
        self.contact = false;
        if cfg.action.kind == ActionKind::Ctbr && cfg.action.delay == DelayModel::Clean {
            // The simulator's own delay line and substep loop.
            return match self.sim.step(Command::Ctbr(self.applied)) {
                Ok(r) => {
                    self.contact = r.ground_contact;
                    None
                }
                Err(e) => Some(e.to_string()),
            };
        }
        for s in 0..u64::from(cfg.sim.integrator.substeps) {
            let due = match &mut self.delay {
                ActionDelay::Clean(line) => line.push(self.applied),
                ActionDelay::Queue(q) => q.due(tick0 + s, &mut self.rng).0,
            };
            let command = match cfg.action.kind {
                ActionKind::Ctbr => Command::Ctbr(due),
                ActionKind::Tvec => {
                    let (rot, omega, held) = match cfg.action.inner_loop_state {
                        InnerLoopState::True => {
                            let st = self.sim.state();
                            (st.rotation(), st.omega_body, None)
                        }
                        InnerLoopState::NoisyStale => (
                            self.measured.rot,
                            self.measured.omega,
                            Some(u64::from(self.step)),
                        ),
                    };
                    Command::RotorThrusts(self.tvec.rotor_commands(&due, &rot, &omega, held))
                }
            };
            match self.sim.substep_once(command) {
                Ok(r) => self.contact |= r.ground_contact,
                Err(e) => return Some(e.to_string()),
            }
        }
        None
    }

    /// The step's reward and weighted terms, from each term's error on the true state `s`.
    fn reward(
        &self,
        raw: &ActionVec,
        s: &roverfly_sim::State,
        err_p: &Vector3<f64>,
        euler: &Vector3<f64>,
    ) -> (f64, RewardTerms) {
        let a = self.action_dim();
        let l = self.episode.cable_length;
        let errors = RewardTerms::from_fn(|k| match k {
            RewardTerm::PayloadPosition => err_p.norm(),
            RewardTerm::Yaw => euler.z.abs(),
            RewardTerm::BodyRate => s.omega_body.norm(),
            RewardTerm::CableRate if l > 0.0 => (s.vel_world - s.payload_vel_world).norm() / l,
            RewardTerm::CableRate => 0.0,
            RewardTerm::Action => action_norm(raw, a),
            RewardTerm::ActionRate => action_rate_error(
                &self.raw_actions,
                &self.applied,
                &self.action_rate_weights,
                a,
            ),
        });
        self.cfg.reward.evaluate(&self.weights, &errors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_sin_cos_is_exact_to_round_off() {
        for i in -1000..=1000 {
            let x = f64::from(i) * 1e-4;
            let (s, c) = small_sin_cos(x);
            assert!(
                (s - x.sin()).abs() < 1e-16 && (c - x.cos()).abs() < 2e-16,
                "x = {x}"
            );
        }
    }

    #[test]
    fn perturbed_rotation_equals_rebuilt_euler_angles() {
        let eta = Vector3::new(0.02, -0.013, 0.026);
        for (r, p, y) in [
            (0.3, -0.2, 1.1),
            (-2.9, 1.2, -3.0),
            (0.0, 0.0, 0.0),
            (1.0, -1.5, 2.0),
        ] {
            let rot = Rotation3::from_euler_angles(r, p, y);
            let got = perturb_euler(&rot, None, &eta);
            let want = Rotation3::from_euler_angles(r + eta.x, p + eta.y, y + eta.z);
            assert!(
                (got.matrix() - want.matrix()).norm() < 1e-12,
                "({r}, {p}, {y})"
            );
        }
        // Gimbal lock takes the fallback.
        let rot = Rotation3::from_euler_angles(0.1, std::f64::consts::FRAC_PI_2, 0.2);
        let got = perturb_euler(&rot, None, &eta);
        assert!((got.matrix().determinant() - 1.0).abs() < 1e-12);
    }
}
