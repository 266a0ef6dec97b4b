//! Environment configuration: the task, the action and observation contracts, noise, reward,
//! termination, randomisation ranges and the simulator parameters, as one TOML document.
//!
//! Two presets exist. [`EnvConfig::paper`] (the default) is the paper's problem with the
//! project's decisions (`docs/reference-profile.md`): 4-D CTBR, clean 10–30 ms delay, the
//! paper's reward grouping, physically effective randomisation, correct hover references.
//! [`EnvConfig::reference`] reproduces what the published `payload_tvec_filter_11.onnx` policy
//! was trained on: 3-D tvec action, 5 Hz Butterworth filter, the reference delay queue, the
//! 306-entry observation with its one-step reference lag and preview quirks.
//!
//! A TOML file names its preset with `profile = "paper" | "reference"` and overrides fields
//! over it; unknown keys are refused, and [`EnvConfig::validate`] refuses values outside
//! physical sense with the field's dotted name and the allowed range.

use std::f64::consts::PI;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{
    ActionRateWeighting, DisturbanceConfig, ObsLayout, RewardConfig, RewardGrouping,
    TerminationConfig,
};
use crate::error::ConfigError;
use crate::layered as config;
use roverfly_sim::{LagDiscretisation, Params};

/// A closed interval `[lo, hi]` to draw uniformly from; written `[lo, hi]` in TOML. A
/// degenerate range `[x, x]` fixes the value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct Range {
    /// Lower bound.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

impl Range {
    /// `[lo, hi]`.
    pub const fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }

    /// `[x, x]`.
    pub const fn fixed(x: f64) -> Self {
        Self { lo: x, hi: x }
    }

    /// `[−h, h]`.
    pub const fn symmetric(h: f64) -> Self {
        Self { lo: -h, hi: h }
    }

    /// The point `lo + u (hi − lo)` for `u` in [0, 1).
    #[inline]
    pub fn at(&self, u: f64) -> f64 {
        self.lo + u * (self.hi - self.lo)
    }

    /// Whether `x` lies in the range.
    pub fn contains(&self, x: f64) -> bool {
        self.lo <= x && x <= self.hi
    }

    pub(super) fn check(&self, field: &str, min: f64, max: f64) -> Result<(), ConfigError> {
        let shown = format!("[{}, {}]", self.lo, self.hi);
        if !(self.lo.is_finite() && self.hi.is_finite()) {
            return Err(ConfigError::invalid(field, shown, "finite bounds"));
        }
        if self.lo > self.hi {
            return Err(ConfigError::invalid(
                field,
                shown,
                "a non-empty range [lo, hi] with lo <= hi",
            ));
        }
        if self.lo < min || self.hi > max {
            return Err(ConfigError::invalid(
                field,
                shown,
                format!("a range inside [{min}, {max}]"),
            ));
        }
        Ok(())
    }
}

impl From<[f64; 2]> for Range {
    fn from([lo, hi]: [f64; 2]) -> Self {
        Self { lo, hi }
    }
}

impl From<Range> for [f64; 2] {
    fn from(r: Range) -> Self {
        [r.lo, r.hi]
    }
}

/// Which preset a configuration starts from, and which contract it promises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// The paper's problem with the project's decisions.
    Paper,
    /// The contract of the published reference policy (306 observations, tvec action).
    Reference,
}

/// The whole environment configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// The preset this configuration starts from.
    pub profile: Profile,
    /// Policy steps per episode before truncation (3000 = 30 s at 100 Hz).
    pub episode_steps: u32,
    /// Task and reference-trajectory family.
    pub task: TaskConfig,
    /// Action space and the chain from action to rotor command.
    pub action: ActionConfig,
    /// Observation layout and normalisation.
    pub observation: ObservationConfig,
    /// Sensor noise on the observed state.
    pub noise: NoiseConfig,
    /// Reward terms.
    pub reward: RewardConfig,
    /// Early termination.
    pub termination: TerminationConfig,
    /// Domain randomisation, drawn at every reset.
    pub randomization: RandomizationConfig,
    /// Initial-state perturbation, drawn at every reset.
    pub initial: InitialStateConfig,
    /// Impulse disturbances during the episode.
    pub disturbances: DisturbanceConfig,
    /// Nominal simulator parameters that randomisation perturbs.
    pub sim: Params,
    /// Training-only settings, which every evaluation flies without. Left out of the written
    /// configuration when empty, so a run written before the table reads and hashes as before.
    #[serde(default, skip_serializing_if = "TrainingConfig::is_empty")]
    pub training: TrainingConfig,
}

/// Training-only settings. Training flies with each one that is set in place of the field it
/// names; every evaluation (the learner's own, `roverfly-eval run`, `follow`, `recover`) flies
/// without them ([`EnvConfig::without_training_emphasis`]), so a policy trained with looser
/// bounds or other starts is still judged by the protocol's. An unset field changes nothing:
/// a configuration without the table trains as before.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// In place of `episode_steps`.
    pub episode_steps: Option<u32>,
    /// In place of `termination.max_payload_position_error`, m.
    pub max_payload_position_error: Option<f64>,
    /// In place of `termination.max_payload_velocity_error`, m/s.
    pub max_payload_velocity_error: Option<f64>,
    /// In place of `initial.cable_tilt`, rad.
    pub cable_tilt: Option<f64>,
    /// In place of `initial.cable_tilt_min`, rad: training starts drawn with at least this
    /// cable tilt (the hard end of the start distribution, where the policies fail).
    pub cable_tilt_min: Option<f64>,
    /// Hard starts flown again: a training episode that fails (any termination but a
    /// numerical fault) within `retry_failures_within` seconds is flown again from the same
    /// start (the same plant, reference and initial state; fresh sensor noise and, under the
    /// reference queue, delays), up to this many times in a row, before a new start is drawn.
    /// The start distribution is the configured one; only the starts the policy fails on come
    /// back. Unlike the fields above it names no field: it only acts in training.
    pub failed_start_retries: Option<u32>,
    /// The window for `failed_start_retries`, s from the episode's start (unset: the whole
    /// episode).
    pub retry_failures_within: Option<f64>,
    /// Subtracted from the reward of the step that ends an episode by termination (any bound,
    /// a ground contact or a numerical fault; never a truncation at the time limit), on top
    /// of the return the ended episode no longer earns. Like `failed_start_retries` it names
    /// no field and only acts in training.
    pub termination_penalty: Option<f64>,
    /// Backplay (a reverse curriculum): a file of recorded flights (`roverfly-eval recover
    /// --backplay`, the search's saving flights from hard starts) from which
    /// `backplay_fraction` of the training episodes start part of the way along: a flight
    /// and a step `k` uniform over its recorded steps are drawn, the recorded actions are
    /// flown up to `k`, and the policy takes over there ([`crate::Backplay`]). Relative paths
    /// are taken from the working directory of every process that runs environments. Like
    /// `failed_start_retries` it names no field and only acts in training.
    pub backplay_file: Option<String>,
    /// The fraction of training episodes that start from `backplay_file`, in (0, 1].
    pub backplay_fraction: Option<f64>,
    /// A backplay episode ends (truncated, so its value is bootstrapped) this long after the
    /// hand-over, s: the rescue is what it trains, and short backplay episodes let many more
    /// hand-overs into a batch. Unset: it runs to the episode's end as any other.
    pub backplay_seconds: Option<f64>,
    /// The hand-over step is drawn uniform over the first this fraction of a flight's
    /// recorded steps, in (0, 1] (unset: 1, the whole flight): where the rescue is decided.
    pub backplay_until: Option<f64>,
    /// Backplay begins only once the policy flying is from this learner update on (its
    /// version; unset or 0: from the first): until then every training episode starts as
    /// configured, so the policy first meets the whole task (with backplay from the first
    /// update a 10-step history learned to track late, after 16–24 M env steps, or not at
    /// all). One update trains
    /// on one batch, `rollout.num_envs × steps_per_env × actors` env steps (4 096 at the
    /// default: 1 000 updates are 4.1 M env steps). The rollout worker tells its environments
    /// the version of the policy it flies ([`crate::VecEnv::set_policy_version`]).
    pub backplay_after_updates: Option<u64>,
    /// The SHA-256 (hex) of the backplay file's uncompressed document, as `recover`,
    /// `merge-backplay` and the learner's log print it (not `sha256sum` of the `.gz`, whose
    /// bytes depend on the compressor), checked wherever it is read (every actor host);
    /// unset: any file that fits the environment.
    pub backplay_sha256: Option<String>,
}

/// [`TrainingConfig::backplay_after_updates`] is at most this (a run of a billion updates is
/// four trillion env steps at the default batch).
pub const MAX_BACKPLAY_AFTER_UPDATES: u64 = 1_000_000_000;

/// [`TrainingConfig::failed_start_retries`] as an environment flies it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartRetry {
    /// Retries in a row of one start.
    pub max: u32,
    /// A failure after this step is not retried.
    pub within_steps: u32,
}

impl TrainingConfig {
    /// Whether no field is set (training flies the configuration as written).
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

/// Tracking a random reference, or holding a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// The paper's payload-centric sum-of-cosines family with hover windows.
    Tracking,
    /// Hold the (random) start point after the initial perturbation: the settling-time task.
    Hover,
}

/// The task and its reference family (paper, "Reference Trajectory Generation").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Tracking or hover.
    pub kind: TaskKind,
    /// Per-axis amplitude A_i ranges, m.
    pub amplitude: [Range; 3],
    /// Per-axis frequency f_i ranges, Hz (ω_i = 2π f_i).
    pub frequency_hz: [Range; 3],
    /// The phases φ_i are drawn independently from this list, rad.
    pub phases: Vec<f64>,
    /// Hover time before the motion starts, t_s, s.
    pub hover_start: f64,
    /// Hover time after the motion ends, t_f − t_e, s.
    pub hover_end: f64,
    /// Smoothstep ramp duration Δ, s.
    pub ramp: f64,
    /// Cap on the nominal peak speed max_i |A_i ω_i|, m/s: larger draws are scaled down to it.
    pub max_speed: f64,
    /// Random offset of the whole reference (x, y, z ranges), m.
    pub offset: [Range; 3],
    /// Reference quirk: in the hover segments, v, a and the cable direction are reported as
    /// zero, so the quadrotor reference equals the payload reference there. Only the
    /// reference profile sets this (its policy saw it in training).
    pub hover_zero_derivatives: bool,
    /// Reference quirk: the reference's acceleration, jerk and snap omit every term with the
    /// window's second or third derivative (ẅ, w⃛), as the reference code computes them
    /// (`a = w P̈ + 2 ẇ Ṗ`, `j = w P⃛ + 3 ẇ P̈`, `s = w P⁗ + 4 ẇ P⃛`). Position and velocity stay
    /// exact. It acts only in the ramps, through the cable direction and the quadrotor
    /// reference built from them. Off everywhere unless set.
    pub omit_window_curvature: bool,
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            kind: TaskKind::Tracking,
            amplitude: [
                Range::symmetric(2.0),
                Range::symmetric(2.0),
                Range::symmetric(1.0),
            ],
            frequency_hz: [
                Range::symmetric(0.2),
                Range::symmetric(0.2),
                Range::symmetric(0.1),
            ],
            phases: vec![PI / 2.0, 3.0 * PI / 2.0],
            hover_start: 5.0,
            hover_end: 5.0,
            ramp: 3.0,
            max_speed: 4.0,
            offset: [
                Range::symmetric(3.0),
                Range::symmetric(3.0),
                Range::new(3.0, 6.0),
            ],
            hover_zero_derivatives: false,
            omit_window_curvature: false,
        }
    }
}

/// The action space.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    /// The paper's 4-D CTBR: collective thrust and body rates through the simulator's rate PID.
    Ctbr,
    /// The reference code's 3-D world-frame thrust vector through an attitude-P / rate-PD
    /// cascade (yaw set-point 0) and a square mixer.
    Tvec,
}

/// How an action reaches the plant late.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DelayModel {
    /// A pure delay drawn once per episode from `randomization.delay`, in whole substeps.
    Clean,
    /// The reference code's four-entry queue: a new delay from `randomization.delay` after each
    /// pop, the head used unpopped until it is old enough (applied latency 4–30 ms).
    ReferenceQueue,
}

/// Which state the tvec cascade's inner loops feed back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InnerLoopState {
    /// The true state at every substep (500 Hz).
    True,
    /// The noisy state of the last observation, held for the whole policy step (the reference).
    NoisyStale,
}

/// The reference code's tvec mapping and cascade (`docs/reference-profile.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TvecConfig {
    /// Lateral force F_x,y = lateral_max · tanh(a), N.
    pub lateral_max: f64,
    /// The dual-tanh thrust map's first level (the reference's m g), N.
    pub thrust_low: f64,
    /// The dual-tanh thrust map's upper level, N.
    pub thrust_high: f64,
    /// Attitude P gains: rate command per rad of ZYX Euler error, 1/s.
    pub attitude_gain: [f64; 3],
    /// Rate P gains, N·m per rad/s.
    pub rate_kp: [f64; 3],
    /// Rate D gains, N·m per rad/s².
    pub rate_kd: [f64; 3],
    /// Moment clip, N·m.
    pub moment_limit: [f64; 3],
    /// The mixer's square half-diagonal projection d, m (reference: 0.1524/√2).
    pub mixer_arm: f64,
    /// The mixer's yaw coefficient κ, m.
    pub mixer_yaw: f64,
}

impl Default for TvecConfig {
    fn default() -> Self {
        Self {
            lateral_max: 5.0,
            thrust_low: 8.19135,
            thrust_high: 15.0,
            attitude_gain: [8.0, 8.0, 3.0],
            rate_kp: [0.15, 0.15, 0.05],
            rate_kd: [1e-4, 1e-4, 0.0],
            moment_limit: [2.0, 2.0, 1.0],
            mixer_arm: 0.1524 / std::f64::consts::SQRT_2,
            mixer_yaw: 0.025,
        }
    }
}

/// Action space and actuation contract.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionConfig {
    /// CTBR (4-D) or tvec (3-D).
    pub kind: ActionKind,
    /// Cut-off of a 2nd-order Butterworth low-pass on the action at the policy rate, Hz; none
    /// when absent. The filtered action drives the plant and is the observed previous action.
    pub filter_cutoff_hz: Option<f64>,
    /// Delay model.
    pub delay: DelayModel,
    /// State fed back by the tvec cascade (ignored for CTBR, whose rate PID runs on the true
    /// state at 500 Hz).
    pub inner_loop_state: InnerLoopState,
    /// Per-rotor thrust at reset, N; absent: the hover thrust of the episode's total mass.
    pub initial_rotor_thrust: Option<f64>,
    /// The tvec mapping and cascade.
    pub tvec: TvecConfig,
}

impl Default for ActionConfig {
    fn default() -> Self {
        Self {
            kind: ActionKind::Ctbr,
            filter_cutoff_hz: None,
            delay: DelayModel::Clean,
            inner_loop_state: InnerLoopState::True,
            initial_rotor_thrust: None,
            tvec: TvecConfig::default(),
        }
    }
}

impl ActionConfig {
    /// Entries in the action vector.
    pub fn dim(&self) -> usize {
        match self.kind {
            ActionKind::Ctbr => 4,
            ActionKind::Tvec => 3,
        }
    }
}

/// Observation layout options and normalisation constants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// History length H: past states, references and actions.
    pub history: usize,
    /// Preview length F: future reference points.
    pub preview: usize,
    /// x_Q is divided by this, m.
    pub quad_position_scale: f64,
    /// x_P is divided by this, m.
    pub payload_position_scale: f64,
    /// v_Q is divided by this, m/s.
    pub quad_velocity_scale: f64,
    /// v_P is divided by this, m/s.
    pub payload_velocity_scale: f64,
    /// Ω is divided by this, rad/s.
    pub body_rate_scale: f64,
    /// Steps by which the reference used for errors, reward and termination lags the
    /// observation time (reference profile: 1).
    pub reference_lag: u32,
    /// The preview starts at the current reference point (reference) instead of the next one.
    pub preview_from_current: bool,
    /// Reference quirk: the quadrotor preview uses x_P^d − q^d (no cable length).
    pub preview_quad_omits_length: bool,
    /// Which point of the quadrotor its observed position and velocity (x_Q, v_Q and their
    /// errors) belong to.
    pub quad_point: QuadPoint,
}

/// The point of the quadrotor that its observed position and velocity belong to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuadPoint {
    /// The true centre of mass, randomised offset included (what runs written before this
    /// option observed; their `config.toml` files name it). No sensor sees it: with a randomised
    /// CoM offset c, a policy that holds the observed point on its reference leaves the body
    /// origin, where the rotors and the hook are fixed, and so the payload, c away.
    CentreOfMass,
    /// The body-frame origin (the presets' choice): the point a motion-capture marker or the
    /// flight controller's estimate tracks, and the one the rotor hubs and the cable hook are
    /// fixed to: x_Q − R c and v_Q − R (Ω × c). The same as [`QuadPoint::CentreOfMass`],
    /// bitwise, without a CoM offset (the reference profile).
    BodyOrigin,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            history: 5,
            preview: 10,
            quad_position_scale: 3.0,
            payload_position_scale: 3.0,
            quad_velocity_scale: 5.0,
            payload_velocity_scale: 5.0,
            body_rate_scale: 1.0,
            reference_lag: 0,
            preview_from_current: false,
            preview_quad_omits_length: false,
            quad_point: QuadPoint::BodyOrigin,
        }
    }
}

/// The fields of an `[observation]` table written in full before `quad_point` existed.
const OBSERVATION_FIELDS_BEFORE_QUAD_POINT: [&str; 10] = [
    "history",
    "preview",
    "quad_position_scale",
    "payload_position_scale",
    "quad_velocity_scale",
    "payload_velocity_scale",
    "body_rate_scale",
    "reference_lag",
    "preview_from_current",
    "preview_quad_omits_length",
];

/// A complete `[observation]` table without `quad_point` is a run's `config.toml` written
/// before the option existed, when the centre of mass was observed: it keeps observing it
/// (a hand-written, partial table takes the preset's body origin).
fn mark_legacy_quad_point(table: &mut toml::Table) {
    if let Some(toml::Value::Table(o)) = table.get_mut("observation") {
        let complete = OBSERVATION_FIELDS_BEFORE_QUAD_POINT
            .iter()
            .all(|k| o.contains_key(*k));
        if complete && !o.contains_key("quad_point") {
            o.insert(
                "quad_point".to_owned(),
                toml::Value::String("centre_of_mass".to_owned()),
            );
        }
    }
}

/// The reference profile's cable natural frequency, rad/s: 0.61 mm of static stretch under the
/// 0.2 kg payload with the parity randomisation's inertial masses, as in the original.
pub const REFERENCE_CABLE_NATURAL_FREQUENCY: f64 = 190.0;

/// Largest history length accepted.
pub const MAX_HISTORY: usize = 64;
/// Largest preview length accepted.
pub const MAX_PREVIEW: usize = 100;

/// Zero-mean Gaussian noise with standard deviation `sigma`, clipped to ±`clip`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClippedGaussian {
    /// Standard deviation.
    pub sigma: f64,
    /// Clip bound (absolute).
    pub clip: f64,
}

/// Sensor noise (paper, "Observation"): per component, drawn at every observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseConfig {
    /// Noise on or off.
    pub enabled: bool,
    /// Positions x_Q, x_P, m.
    pub position: ClippedGaussian,
    /// Velocities v_Q, v_P, m/s.
    pub velocity: ClippedGaussian,
    /// ZYX Euler angles, before the rotation is rebuilt, rad.
    pub attitude: ClippedGaussian,
    /// Body rates, rad/s.
    pub body_rate: ClippedGaussian,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            position: ClippedGaussian {
                sigma: 0.01,
                clip: 0.0025,
            },
            velocity: ClippedGaussian {
                sigma: 0.02,
                clip: 0.005,
            },
            attitude: ClippedGaussian {
                sigma: PI / 60.0,
                clip: PI / 120.0,
            },
            body_rate: ClippedGaussian {
                sigma: PI / 30.0,
                clip: PI / 60.0,
            },
        }
    }
}

/// Domain-randomisation ranges (paper, "Domain Randomization"); every draw comes from the
/// environment's own seeded generator. All of them act on the physics, unless
/// `mujoco_parity` is on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizationConfig {
    /// Reproduce what the original MuJoCo environment's randomiser effectively did (the
    /// reference profile): its mass edits changed weights only, because MuJoCo's mass matrix
    /// and constraint scaling were compiled once and never recomputed, and its centre-of-mass
    /// and inertia-frame edits never acted, because both bodies were compiled as "same frame".
    /// On: the drawn quadrotor and payload masses set the weights, while the inertial masses stay
    /// at the nominal `sim.quad.mass` and `sim.payload.mass` (0.835 kg and 0.1 kg; their sum when
    /// the payload rides rigidly at the hook), so a free payload falls at `g · m_P / 0.1`; the
    /// cable's stiffness follows the inertial reduced mass; inertia scaling, inertia tilt and
    /// centre-of-mass offset are drawn (so every later draw stays where it is) but not applied.
    /// Off (the paper profile): one mass serves weight and inertia, and every draw acts.
    pub mujoco_parity: bool,
    /// Quadrotor mass multiplier.
    pub quad_mass_scale: Range,
    /// Per-axis principal-inertia multiplier.
    pub inertia_scale: Range,
    /// Centre-of-mass offset per body axis, m.
    pub com_offset: Range,
    /// Tilt of the principal inertia frame about a random axis, degrees.
    pub inertia_tilt_deg: Range,
    /// Per-rotor thrust-gain multiplier.
    pub thrust_gain_scale: Range,
    /// Per-rotor yaw-coefficient multiplier.
    pub yaw_coeff_scale: Range,
    /// Rotor rise time constant, s.
    pub tau_up: Range,
    /// Rotor fall time constant, s.
    pub tau_down: Range,
    /// Input delay, s.
    pub delay: Range,
    /// Payload mass, kg (0: no payload).
    pub payload_mass: Range,
    /// Cable length, m (0: no payload).
    pub cable_length: Range,
    /// Fraction of episodes whose payload mass and cable length are both drawn from the upper
    /// quarter of their ranges instead (the heavy, long-cable corner, where the initial swing is
    /// hardest to catch): a training emphasis, set to 0 by every evaluation
    /// ([`EnvConfig::without_training_emphasis`]). At 0 (the default)
    /// no extra number is drawn, so every episode is the same as without the option.
    pub payload_corner_fraction: f64,
    /// Fraction of episodes flown without a payload (m_P = 0, l = 0: the evaluation's
    /// no-payload condition, which the uniform (m_P, l) draw reaches with probability zero):
    /// a training emphasis, set to 0 by every evaluation
    /// ([`EnvConfig::without_training_emphasis`]). It acts after the corner emphasis, on every
    /// episode alike. At 0 (the default) no extra number is drawn and the field is not written,
    /// so every episode, and every earlier run's configuration, is the same as without it.
    #[serde(skip_serializing_if = "is_zero")]
    pub no_payload_fraction: f64,
    /// Re-draw the near-ground push direction from the upper hemisphere every policy step
    /// (the push itself is `sim.aero.ground_effect`).
    pub ground_push_direction: bool,
}

impl Default for RandomizationConfig {
    fn default() -> Self {
        Self {
            mujoco_parity: false,
            quad_mass_scale: Range::new(0.9, 1.1),
            inertia_scale: Range::new(0.9, 1.1),
            com_offset: Range::symmetric(0.025),
            inertia_tilt_deg: Range::new(0.0, 5.0),
            thrust_gain_scale: Range::new(0.9, 1.1),
            yaw_coeff_scale: Range::new(0.9, 1.1),
            tau_up: Range::new(0.2164 * 0.05, 0.2164 * 0.2),
            tau_down: Range::new(0.1644 * 0.05, 0.1644 * 0.2),
            delay: Range::new(0.010, 0.030),
            payload_mass: Range::new(0.0, 0.2),
            cable_length: Range::new(0.0, 1.0),
            payload_corner_fraction: 0.0,
            no_payload_fraction: 0.0,
            ground_push_direction: true,
        }
    }
}

impl RandomizationConfig {
    /// No randomisation: every range fixed at the nominal value of `sim` (delay and payload
    /// from `sim` too).
    pub fn nominal(sim: &Params) -> Self {
        Self {
            mujoco_parity: false,
            quad_mass_scale: Range::fixed(1.0),
            inertia_scale: Range::fixed(1.0),
            com_offset: Range::fixed(0.0),
            inertia_tilt_deg: Range::fixed(0.0),
            thrust_gain_scale: Range::fixed(1.0),
            yaw_coeff_scale: Range::fixed(1.0),
            tau_up: Range::fixed(sim.rotors.tau_up),
            tau_down: Range::fixed(sim.rotors.tau_down),
            delay: Range::fixed(sim.actuation.delay),
            payload_mass: Range::fixed(sim.payload.mass),
            cable_length: Range::fixed(sim.payload.cable_length),
            payload_corner_fraction: 0.0,
            no_payload_fraction: 0.0,
            ground_push_direction: false,
        }
    }
}

/// The initial-state perturbation (paper, "Hover Stabilization"; reference §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitialStateConfig {
    /// Payload position offset from the reference start, per axis U(±h), m.
    pub position: f64,
    /// Common velocity of quadrotor and payload, per axis U(±h), m/s.
    pub velocity: f64,
    /// Quadrotor ZYX Euler angles, each U(±h), rad.
    pub attitude: f64,
    /// Body rates, each U(±h), rad/s.
    pub body_rate: f64,
    /// Largest tilt of the cable from vertical, rad (the reference: π/6; the paper's hover
    /// protocol: 0).
    pub cable_tilt: f64,
    /// Smallest tilt, rad: the tilt is U(cable_tilt_min, cable_tilt) (0, the paper's and the
    /// reference's U(0, cable_tilt), is left out of written configurations).
    #[serde(skip_serializing_if = "is_zero")]
    pub cable_tilt_min: f64,
    /// Largest slack: the quadrotor starts l − U(0, h) from the payload, m.
    pub cable_slack: f64,
}

impl Default for InitialStateConfig {
    fn default() -> Self {
        Self {
            position: 0.1,
            velocity: 0.1,
            attitude: PI / 12.0,
            body_rate: PI / 12.0,
            cable_tilt: PI / 6.0,
            cable_tilt_min: 0.0,
            cable_slack: 0.01,
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl EnvConfig {
    /// The observation layout of this environment (history, preview and action size).
    pub fn layout(&self) -> ObsLayout {
        ObsLayout::new(
            self.observation.history,
            self.observation.preview,
            self.action.dim(),
        )
    }

    /// The paper's problem (the default).
    pub fn paper() -> Self {
        Self {
            profile: Profile::Paper,
            episode_steps: 3000,
            task: TaskConfig::default(),
            action: ActionConfig::default(),
            observation: ObservationConfig::default(),
            noise: NoiseConfig::default(),
            reward: RewardConfig::default(),
            termination: TerminationConfig::default(),
            randomization: RandomizationConfig::default(),
            initial: InitialStateConfig::default(),
            disturbances: DisturbanceConfig::default(),
            sim: Params::default(),
            training: TrainingConfig::default(),
        }
    }

    /// What the published reference policy was trained on (`docs/reference-profile.md`).
    pub fn reference() -> Self {
        let mut sim = Params::default();
        sim.rotors.lag_discretisation = LagDiscretisation::BackwardEuler;
        // MuJoCo's rope limit holds the 0.2 kg payload with 0.6 mm of static stretch (its
        // constraint scaling is compiled for 0.835 / 0.1 kg and never recomputed). With the
        // parity randomisation's fixed inertial reduced mass μ = 0.0893 kg, the stretch is
        // m_P g / (μ ω_c²): 0.61 mm at 190 rad/s (50 rad/s, MuJoCo's impact time constant,
        // would stretch 8.8 mm and leave the payload 7 mm low in hover).
        sim.cable.natural_frequency = REFERENCE_CABLE_NATURAL_FREQUENCY;
        let termination = TerminationConfig {
            ground_contact_window: Some(Range::new(5.0, 35.0)),
            ..TerminationConfig::default()
        };
        Self {
            profile: Profile::Reference,
            episode_steps: 3000,
            task: TaskConfig {
                hover_zero_derivatives: true,
                ..TaskConfig::default()
            },
            action: ActionConfig {
                kind: ActionKind::Tvec,
                filter_cutoff_hz: Some(5.0),
                delay: DelayModel::ReferenceQueue,
                inner_loop_state: InnerLoopState::NoisyStale,
                initial_rotor_thrust: Some(2.3),
                tvec: TvecConfig::default(),
            },
            observation: ObservationConfig {
                history: 5,
                preview: 5,
                reference_lag: 1,
                preview_from_current: true,
                preview_quad_omits_length: true,
                ..ObservationConfig::default()
            },
            noise: NoiseConfig::default(),
            reward: RewardConfig {
                grouping: RewardGrouping::Reference,
                action_rate_weighting: ActionRateWeighting::OldestFirst,
                ..RewardConfig::default()
            },
            termination,
            randomization: RandomizationConfig {
                mujoco_parity: true,
                ground_push_direction: false,
                ..RandomizationConfig::default()
            },
            initial: InitialStateConfig::default(),
            disturbances: DisturbanceConfig::default(),
            sim: Params {
                aero: roverfly_sim::AeroParams {
                    ground_effect: roverfly_sim::GroundEffect::Off,
                    ..roverfly_sim::AeroParams::default()
                },
                ..sim
            },
            training: TrainingConfig::default(),
        }
    }

    /// The preset named by `profile`.
    pub fn preset(profile: Profile) -> Self {
        match profile {
            Profile::Paper => Self::paper(),
            Profile::Reference => Self::reference(),
        }
    }

    /// Loads a TOML document over the preset it names (paper when it names none), applies the
    /// `key=value` overrides, and validates the result.
    pub fn from_table_with_overrides(
        mut table: toml::Table,
        overrides: &[String],
    ) -> Result<Self, ConfigError> {
        for spec in overrides {
            config::apply_override(&mut table, spec)?;
        }
        let profile = match table.get("profile") {
            None => Profile::Paper,
            Some(v) => match v.as_str() {
                Some("paper") => Profile::Paper,
                Some("reference") => Profile::Reference,
                _ => {
                    return Err(ConfigError::invalid(
                        "profile",
                        v,
                        "\"paper\" or \"reference\"",
                    ))
                }
            },
        };
        mark_legacy_quad_point(&mut table);
        let mut base = config::to_table(&Self::preset(profile))?;
        config::merge(&mut base, table);
        let cfg: Self = config::from_table(base)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses and validates a TOML document (see [`EnvConfig::from_table_with_overrides`]).
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        Self::from_table_with_overrides(config::parse_table(text)?, &[])
    }

    /// Reads, parses and validates a TOML file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        Self::from_table_with_overrides(config::read_table(path.as_ref())?, &[])
    }

    /// This environment as evaluations fly it: the paper's distribution, without the
    /// training emphasis (`randomization.payload_corner_fraction`, `randomization.no_payload_fraction`
    /// and the `training` table).
    pub fn without_training_emphasis(&self) -> Self {
        let mut env = self.clone();
        env.randomization.payload_corner_fraction = 0.0;
        env.randomization.no_payload_fraction = 0.0;
        env.training = TrainingConfig::default();
        env
    }

    /// This environment as training flies it: each field the `training` table sets written
    /// in place of the one it names, and the table emptied. [`crate::Env::new`] applies it,
    /// so every trainer (local, remote actors) gets the same episodes.
    pub fn as_trained(&self) -> Self {
        let mut env = self.clone();
        let t = std::mem::take(&mut env.training);
        if let Some(v) = t.episode_steps {
            env.episode_steps = v;
        }
        if let Some(v) = t.max_payload_position_error {
            env.termination.max_payload_position_error = v;
        }
        if let Some(v) = t.max_payload_velocity_error {
            env.termination.max_payload_velocity_error = v;
        }
        if let Some(v) = t.cable_tilt {
            env.initial.cable_tilt = v;
        }
        if let Some(v) = t.cable_tilt_min {
            env.initial.cable_tilt_min = v;
        }
        env
    }

    /// Whether and how training flies failed starts again
    /// ([`TrainingConfig::failed_start_retries`]); `None` when unset or 0.
    pub fn start_retry(&self) -> Option<StartRetry> {
        let max = self.training.failed_start_retries.filter(|&m| m > 0)?;
        let within_steps = match self.training.retry_failures_within {
            Some(t) => (t / self.policy_dt()).floor().min(f64::from(u32::MAX)) as u32,
            None => u32::MAX,
        };
        Some(StartRetry { max, within_steps })
    }

    /// The policy step, s.
    pub fn policy_dt(&self) -> f64 {
        self.sim.integrator.dt * f64::from(self.sim.integrator.substeps)
    }

    /// The episode horizon t_f, s.
    pub fn horizon(&self) -> f64 {
        f64::from(self.episode_steps) * self.policy_dt()
    }

    /// Refuses values outside physical sense, naming the field and the allowed range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.sim.validate()?;
        if !(1..=1_000_000).contains(&self.episode_steps) {
            return Err(ConfigError::invalid(
                "episode_steps",
                self.episode_steps,
                "1..=1000000",
            ));
        }

        let t = &self.task;
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            t.amplitude[i].check(&format!("task.amplitude.{axis}"), -100.0, 100.0)?;
            t.frequency_hz[i].check(&format!("task.frequency_hz.{axis}"), -10.0, 10.0)?;
            t.offset[i].check(&format!("task.offset.{axis}"), -1e4, 1e4)?;
        }
        if t.phases.is_empty() || t.phases.iter().any(|p| !p.is_finite()) {
            return Err(ConfigError::invalid(
                "task.phases",
                format!("{:?}", t.phases),
                "a non-empty list of finite angles",
            ));
        }
        non_negative("task.hover_start", t.hover_start)?;
        non_negative("task.hover_end", t.hover_end)?;
        positive("task.ramp", t.ramp)?;
        positive("task.max_speed", t.max_speed)?;

        let a = &self.action;
        if let Some(fc) = a.filter_cutoff_hz {
            let nyquist = 0.5 / self.policy_dt();
            if !(fc.is_finite() && fc > 0.0 && fc < nyquist) {
                return Err(ConfigError::invalid(
                    "action.filter_cutoff_hz",
                    fc,
                    format!("0 < f < {nyquist} Hz (the policy rate's Nyquist frequency)"),
                ));
            }
        }
        if let Some(f) = a.initial_rotor_thrust {
            if !(f.is_finite() && (0.0..=self.sim.rotors.max_thrust).contains(&f)) {
                return Err(ConfigError::invalid(
                    "action.initial_rotor_thrust",
                    f,
                    format!("0..={} N (rotors.max_thrust)", self.sim.rotors.max_thrust),
                ));
            }
        }
        let tv = &a.tvec;
        positive("action.tvec.lateral_max", tv.lateral_max)?;
        positive("action.tvec.thrust_low", tv.thrust_low)?;
        positive("action.tvec.thrust_high", tv.thrust_high)?;
        positive("action.tvec.mixer_arm", tv.mixer_arm)?;
        positive("action.tvec.mixer_yaw", tv.mixer_yaw)?;
        for (name, v) in [
            ("attitude_gain", tv.attitude_gain),
            ("rate_kp", tv.rate_kp),
            ("rate_kd", tv.rate_kd),
            ("moment_limit", tv.moment_limit),
        ] {
            for x in v {
                non_negative(&format!("action.tvec.{name}"), x)?;
            }
        }

        let o = &self.observation;
        if o.history > MAX_HISTORY {
            return Err(ConfigError::invalid(
                "observation.history",
                o.history,
                format!("0..={MAX_HISTORY}"),
            ));
        }
        if !(1..=MAX_PREVIEW).contains(&o.preview) {
            return Err(ConfigError::invalid(
                "observation.preview",
                o.preview,
                format!("1..={MAX_PREVIEW}"),
            ));
        }
        positive("observation.quad_position_scale", o.quad_position_scale)?;
        positive(
            "observation.payload_position_scale",
            o.payload_position_scale,
        )?;
        positive("observation.quad_velocity_scale", o.quad_velocity_scale)?;
        positive(
            "observation.payload_velocity_scale",
            o.payload_velocity_scale,
        )?;
        positive("observation.body_rate_scale", o.body_rate_scale)?;
        if o.reference_lag > 10 {
            return Err(ConfigError::invalid(
                "observation.reference_lag",
                o.reference_lag,
                "0..=10",
            ));
        }

        let n = &self.noise;
        for (name, g) in [
            ("position", n.position),
            ("velocity", n.velocity),
            ("attitude", n.attitude),
            ("body_rate", n.body_rate),
        ] {
            non_negative(&format!("noise.{name}.sigma"), g.sigma)?;
            non_negative(&format!("noise.{name}.clip"), g.clip)?;
        }

        self.reward.validate()?;
        self.termination.validate()?;

        let d = &self.randomization;
        d.quad_mass_scale
            .check("randomization.quad_mass_scale", 0.1, 10.0)?;
        d.inertia_scale
            .check("randomization.inertia_scale", 0.1, 10.0)?;
        d.com_offset.check("randomization.com_offset", -0.2, 0.2)?;
        d.inertia_tilt_deg
            .check("randomization.inertia_tilt_deg", 0.0, 180.0)?;
        d.thrust_gain_scale
            .check("randomization.thrust_gain_scale", 0.1, 10.0)?;
        d.yaw_coeff_scale
            .check("randomization.yaw_coeff_scale", 0.0, 10.0)?;
        d.tau_up.check("randomization.tau_up", 0.0, 1.0)?;
        d.tau_down.check("randomization.tau_down", 0.0, 1.0)?;
        d.delay.check("randomization.delay", 0.0, 1.0)?;
        d.payload_mass
            .check("randomization.payload_mass", 0.0, 10.0)?;
        d.cable_length
            .check("randomization.cable_length", 0.0, 10.0)?;
        fraction(
            "randomization.payload_corner_fraction",
            d.payload_corner_fraction,
        )?;
        fraction("randomization.no_payload_fraction", d.no_payload_fraction)?;
        if d.mujoco_parity {
            // The nominal masses are the compiled, fixed inertial masses under parity.
            if self.sim.payload.mass.is_nan() || self.sim.payload.mass <= 0.0 {
                return Err(ConfigError::invalid(
                    "sim.payload.mass",
                    self.sim.payload.mass,
                    "> 0 kg under randomization.mujoco_parity (the nominal payload mass is the \
                     payload's fixed inertial mass)",
                ));
            }
            if self.sim.quad.inertial_mass.is_some() || self.sim.payload.inertial_mass.is_some() {
                return Err(ConfigError::invalid(
                    "sim.quad.inertial_mass / sim.payload.inertial_mass",
                    "set",
                    "absent under randomization.mujoco_parity (the parity randomisation sets \
                     them from the nominal masses)",
                ));
            }
        }

        let i = &self.initial;
        non_negative("initial.position", i.position)?;
        non_negative("initial.velocity", i.velocity)?;
        non_negative("initial.attitude", i.attitude)?;
        non_negative("initial.body_rate", i.body_rate)?;
        if !(i.cable_tilt.is_finite() && (0.0..=PI).contains(&i.cable_tilt)) {
            return Err(ConfigError::invalid(
                "initial.cable_tilt",
                i.cable_tilt,
                "0..=π rad",
            ));
        }
        if !(i.cable_tilt_min.is_finite() && (0.0..=i.cable_tilt).contains(&i.cable_tilt_min)) {
            return Err(ConfigError::invalid(
                "initial.cable_tilt_min",
                i.cable_tilt_min,
                "0..=initial.cable_tilt rad",
            ));
        }
        non_negative("initial.cable_slack", i.cable_slack)?;

        self.disturbances.validate()?;

        let tr = &self.training;
        if let Some(v) = tr.episode_steps {
            if !(1..=1_000_000).contains(&v) {
                return Err(ConfigError::invalid(
                    "training.episode_steps",
                    v,
                    "1..=1000000",
                ));
            }
        }
        if let Some(v) = tr.max_payload_position_error {
            positive("training.max_payload_position_error", v)?;
        }
        if let Some(v) = tr.max_payload_velocity_error {
            positive("training.max_payload_velocity_error", v)?;
        }
        if let Some(v) = tr.cable_tilt {
            if !(v.is_finite() && (0.0..=PI).contains(&v)) {
                return Err(ConfigError::invalid("training.cable_tilt", v, "0..=π rad"));
            }
        }
        let trained_tilt = tr.cable_tilt.unwrap_or(i.cable_tilt);
        if tr.cable_tilt_min.is_some() || tr.cable_tilt.is_some() {
            let v = tr.cable_tilt_min.unwrap_or(i.cable_tilt_min);
            if !(v.is_finite() && (0.0..=trained_tilt).contains(&v)) {
                return Err(ConfigError::invalid(
                    "training.cable_tilt_min (else initial.cable_tilt_min)",
                    v,
                    "0..= the trained cable tilt (training.cable_tilt, else initial.cable_tilt) rad",
                ));
            }
        }
        if let Some(v) = tr.failed_start_retries {
            if v > 1000 {
                return Err(ConfigError::invalid(
                    "training.failed_start_retries",
                    v,
                    "0..=1000",
                ));
            }
        }
        if let Some(v) = tr.termination_penalty {
            if !(v.is_finite() && (0.0..=1.0e6).contains(&v)) {
                return Err(ConfigError::invalid(
                    "training.termination_penalty",
                    v,
                    "0..=1e6 (a finite reward)",
                ));
            }
        }
        match (&tr.backplay_file, tr.backplay_fraction) {
            (None, None) => {}
            (Some(_), Some(v)) if v.is_finite() && v > 0.0 && v <= 1.0 => {}
            (Some(_), Some(v)) => {
                return Err(ConfigError::invalid(
                    "training.backplay_fraction",
                    v,
                    "a fraction in (0, 1]",
                ))
            }
            (Some(f), None) => {
                return Err(ConfigError::invalid(
                    "training.backplay_file",
                    f,
                    "only with training.backplay_fraction",
                ))
            }
            (None, Some(v)) => {
                return Err(ConfigError::invalid(
                    "training.backplay_fraction",
                    v,
                    "only with training.backplay_file",
                ))
            }
        }
        if let Some(f) = &tr.backplay_file {
            if f.is_empty() || f.len() > 4096 {
                return Err(ConfigError::invalid(
                    "training.backplay_file",
                    f,
                    "a path of 1..=4096 bytes",
                ));
            }
            if self.action.delay == DelayModel::ReferenceQueue {
                return Err(ConfigError::invalid(
                    "training.backplay_file",
                    f,
                    "only under action.delay = \"clean\" (the reference queue redraws its \
                     delays at every step, so a recorded flight would not fly again as recorded)",
                ));
            }
        }
        if let Some(v) = tr.backplay_seconds {
            positive("training.backplay_seconds", v)?;
            if tr.backplay_file.is_none() {
                return Err(ConfigError::invalid(
                    "training.backplay_seconds",
                    v,
                    "only with training.backplay_file",
                ));
            }
        }
        if let Some(v) = tr.backplay_until {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) || tr.backplay_file.is_none() {
                return Err(ConfigError::invalid(
                    "training.backplay_until",
                    v,
                    "a fraction in (0, 1], with training.backplay_file",
                ));
            }
        }
        if let Some(v) = tr.backplay_after_updates {
            if v > MAX_BACKPLAY_AFTER_UPDATES || tr.backplay_file.is_none() {
                return Err(ConfigError::invalid(
                    "training.backplay_after_updates",
                    v,
                    "0..=1e9 learner updates, with training.backplay_file",
                ));
            }
        }
        if let Some(d) = &tr.backplay_sha256 {
            if tr.backplay_file.is_none()
                || d.len() != 64
                || !d.bytes().all(|b| b.is_ascii_hexdigit())
            {
                return Err(ConfigError::invalid(
                    "training.backplay_sha256",
                    d,
                    "64 hexadecimal digits, with training.backplay_file",
                ));
            }
        }
        if let Some(v) = tr.retry_failures_within {
            positive("training.retry_failures_within", v)?;
            if tr.failed_start_retries.is_none() {
                return Err(ConfigError::invalid(
                    "training.retry_failures_within",
                    v,
                    "only with training.failed_start_retries",
                ));
            }
        }

        if self.profile == Profile::Reference {
            self.check_reference_contract()?;
        }
        Ok(())
    }

    /// The reference profile promises the published policy's contract; a configuration that
    /// names it must keep the fields that contract fixes.
    fn check_reference_contract(&self) -> Result<(), ConfigError> {
        let want = Self::reference();
        let mismatch = |field: &str, got: String, expected: String| {
            Err(ConfigError::invalid(
                field,
                got,
                format!(
                    "{expected} under profile = \"reference\" (the published policy's 306-entry \
                     contract); use profile = \"paper\" to change it"
                ),
            ))
        };
        let o = &self.observation;
        let w = &want.observation;
        if o.history != w.history {
            return mismatch("observation.history", o.history.to_string(), "5".into());
        }
        if o.preview != w.preview {
            return mismatch("observation.preview", o.preview.to_string(), "5".into());
        }
        if self.action.kind != ActionKind::Tvec {
            return mismatch(
                "action.kind",
                format!("{:?}", self.action.kind),
                "tvec".into(),
            );
        }
        for (field, got, exp) in [
            (
                "observation.quad_position_scale",
                o.quad_position_scale,
                w.quad_position_scale,
            ),
            (
                "observation.payload_position_scale",
                o.payload_position_scale,
                w.payload_position_scale,
            ),
            (
                "observation.quad_velocity_scale",
                o.quad_velocity_scale,
                w.quad_velocity_scale,
            ),
            (
                "observation.payload_velocity_scale",
                o.payload_velocity_scale,
                w.payload_velocity_scale,
            ),
            (
                "observation.body_rate_scale",
                o.body_rate_scale,
                w.body_rate_scale,
            ),
        ] {
            if got != exp {
                return mismatch(field, got.to_string(), exp.to_string());
            }
        }
        if o.reference_lag != w.reference_lag {
            return mismatch(
                "observation.reference_lag",
                o.reference_lag.to_string(),
                "1".into(),
            );
        }
        if o.preview_from_current != w.preview_from_current
            || o.preview_quad_omits_length != w.preview_quad_omits_length
        {
            return mismatch(
                "observation.preview_from_current / preview_quad_omits_length",
                format!(
                    "{} / {}",
                    o.preview_from_current, o.preview_quad_omits_length
                ),
                "true / true".into(),
            );
        }
        Ok(())
    }
}

/// `v` is finite and > 0, or the error names `field`.
pub(super) fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, v, "a finite value > 0"))
    }
}

/// `v` is finite and >= 0, or the error names `field`.
pub(super) fn non_negative(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, v, "a finite value >= 0"))
    }
}

/// A fraction in [0, 1] (NaN is refused).
fn fraction(field: &str, v: f64) -> Result<(), ConfigError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, v, "a fraction in [0, 1]"))
    }
}

/// Whether a fraction is exactly 0 (serde's `skip_serializing_if` for fields that a later
/// version added at 0).
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}
