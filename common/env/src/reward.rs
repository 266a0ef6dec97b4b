//! The reward (paper, "Reward structure"): its terms w_k exp(−α_k e_k), their weights and
//! scales, and how they combine.
//!
//! A new term is one line in the `reward_terms!` list below (its variant and the snake_case
//! name configuration files, metrics and the wire use), its error e_k in
//! [`crate::Env`]'s reward step, and its place in [`RewardGrouping::combine`]. Adding one
//! changes the episode statistics' wire schema (`roverfly_wire::EPISODE_STATS_SCHEMA`) by
//! itself, so processes built with different term lists refuse each other's chunks by name.

use std::collections::VecDeque;
use std::f64::consts::PI;
use std::ops::{Index, IndexMut};

use serde::{Deserialize, Serialize};

use super::action::{ActionVec, MAX_ACTION_DIM};
use super::config::{non_negative, MAX_HISTORY};
use crate::error::ConfigError;

macro_rules! reward_terms {
    ($($(#[doc = $doc:literal])* $variant:ident => $field:ident,)+) => {
        /// One term of the reward.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum RewardTerm {
            $($(#[doc = $doc])* $variant,)+
        }

        impl RewardTerm {
            /// Number of terms.
            pub const COUNT: usize = [$(stringify!($field)),+].len();

            /// Every term, in a fixed order (the order of [`RewardTerms`]' entries).
            pub const ALL: [Self; Self::COUNT] = [$(Self::$variant),+];

            /// A stable snake_case name: configuration keys, metric tags, the wire.
            pub const fn name(self) -> &'static str {
                match self {
                    $(Self::$variant => stringify!($field),)+
                }
            }
        }

        /// The terms by name, as configuration files spell them (and as the bincode wire
        /// lays them out: one f64 per term, in order).
        #[derive(Serialize, Deserialize)]
        #[serde(deny_unknown_fields)]
        struct NamedTerms {
            $($field: f64,)+
        }

        impl From<NamedTerms> for RewardTerms {
            fn from(n: NamedTerms) -> Self {
                Self([$(n.$field),+])
            }
        }

        impl From<RewardTerms> for NamedTerms {
            fn from(t: RewardTerms) -> Self {
                let [$($field),+] = t.0;
                Self { $($field),+ }
            }
        }
    };
}

reward_terms! {
    /// Payload position error ‖x_P − x_P^d‖, m.
    PayloadPosition => payload_position,
    /// Yaw |ψ|, rad.
    Yaw => yaw,
    /// Body rate ‖Ω‖, rad/s.
    BodyRate => body_rate,
    /// Cable rate ‖v_Q − v_P‖ / l, rad/s (0 without a cable).
    CableRate => cable_rate,
    /// Action magnitude ‖a‖.
    Action => action,
    /// Action change: the weighted mean ‖Δa‖ over the window.
    ActionRate => action_rate,
}

/// One value per reward term, indexed by [`RewardTerm`]: weights, scales, errors, the weighted
/// terms of a step, or their means over an episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "NamedTerms", into = "NamedTerms")]
pub struct RewardTerms([f64; RewardTerm::COUNT]);

impl RewardTerms {
    /// Every term 0.
    pub const ZERO: Self = Self([0.0; RewardTerm::COUNT]);

    /// The values `f(k)` for every term `k`.
    pub fn from_fn(mut f: impl FnMut(RewardTerm) -> f64) -> Self {
        Self(RewardTerm::ALL.map(&mut f))
    }

    /// `(term, value)` in [`RewardTerm::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (RewardTerm, f64)> + '_ {
        RewardTerm::ALL.into_iter().zip(self.0)
    }

    /// `f` applied to every value.
    pub fn map(self, f: impl FnMut(f64) -> f64) -> Self {
        Self(self.0.map(f))
    }

    /// The sum of the values, in term order.
    pub fn sum(&self) -> f64 {
        self.0.iter().sum()
    }
}

impl Default for RewardTerms {
    fn default() -> Self {
        Self::ZERO
    }
}

impl Index<RewardTerm> for RewardTerms {
    type Output = f64;
    fn index(&self, k: RewardTerm) -> &f64 {
        &self.0[k as usize]
    }
}

impl IndexMut<RewardTerm> for RewardTerms {
    fn index_mut(&mut self, k: RewardTerm) -> &mut f64 {
        &mut self.0[k as usize]
    }
}

/// How the reward terms combine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardGrouping {
    /// r_xP (1 + r_ψ + r_Ω + r_q̇) + r_a + r_Δa.
    Paper,
    /// (r_xP + r_ψ)(1 + r_Ω + r_q̇) + r_a + r_Δa (the reference code).
    Reference,
}

impl RewardGrouping {
    /// The step's reward from its weighted terms.
    pub fn combine(self, t: &RewardTerms) -> f64 {
        use RewardTerm::*;
        match self {
            Self::Paper => {
                t[PayloadPosition] * (1.0 + t[Yaw] + t[BodyRate] + t[CableRate])
                    + t[Action]
                    + t[ActionRate]
            }
            Self::Reference => {
                (t[PayloadPosition] + t[Yaw]) * (1.0 + t[BodyRate] + t[CableRate])
                    + t[Action]
                    + t[ActionRate]
            }
        }
    }
}

/// Which end of the action-change window weighs most in the Δa term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionRateWeighting {
    /// The newest change weighs most (weights exp(−linspace(0, 1, n)) from newest to oldest).
    NewestFirst,
    /// The oldest change weighs most (the reference code).
    OldestFirst,
}

/// Reward weights and scales (paper, "Reward structure"; defaults from the reference code).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// How the terms combine.
    pub grouping: RewardGrouping,
    /// Weights w_k.
    pub weights: RewardTerms,
    /// Divide the weights by their sum (the reference: 2.1).
    pub normalise_weights: bool,
    /// Scales α_k in w_k exp(−α_k e_k).
    pub scales: RewardTerms,
    /// Weighting of the action-change window.
    pub action_rate_weighting: ActionRateWeighting,
    /// Number of action changes in the Δa term.
    pub action_rate_window: usize,
}

impl Default for RewardConfig {
    fn default() -> Self {
        use RewardTerm::*;
        Self {
            grouping: RewardGrouping::Paper,
            weights: RewardTerms::from_fn(|k| match k {
                PayloadPosition => 1.0,
                Yaw | BodyRate | Action | ActionRate => 0.25,
                CableRate => 0.1,
            }),
            normalise_weights: true,
            scales: RewardTerms::from_fn(|k| match k {
                PayloadPosition => 10.0,
                Yaw => 4.0 / PI,
                BodyRate => 4.0,
                CableRate => 2.5,
                Action => 2.0,
                ActionRate => 10.0,
            }),
            action_rate_weighting: ActionRateWeighting::NewestFirst,
            action_rate_window: 5,
        }
    }
}

impl RewardConfig {
    /// Refuses negative or non-finite weights and scales, all-zero weights that are to be
    /// normalised, and a window outside 1..=[`MAX_HISTORY`].
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (k, w) in self.weights.iter() {
            non_negative(&format!("reward.weights.{}", k.name()), w)?;
            non_negative(&format!("reward.scales.{}", k.name()), self.scales[k])?;
        }
        if self.normalise_weights && self.weights.sum() <= 0.0 {
            return Err(ConfigError::invalid(
                "reward.weights",
                "all zero",
                "at least one positive weight when normalise_weights is on",
            ));
        }
        if !(1..=MAX_HISTORY).contains(&self.action_rate_window) {
            return Err(ConfigError::invalid(
                "reward.action_rate_window",
                self.action_rate_window,
                format!("1..={MAX_HISTORY}"),
            ));
        }
        Ok(())
    }

    /// The weights a step applies: divided by their sum under `normalise_weights`.
    pub fn effective_weights(&self) -> RewardTerms {
        let norm = if self.normalise_weights {
            self.weights.sum()
        } else {
            1.0
        };
        self.weights.map(|w| w / norm)
    }

    /// The weights of the action-change window, oldest change first: exp(−linspace(0, 1, n)),
    /// reversed when the newest change weighs most.
    pub fn action_rate_weights(&self) -> Vec<f64> {
        let n = self.action_rate_window;
        let mut weights: Vec<f64> = (0..n)
            .map(|i| {
                let x = if n > 1 {
                    i as f64 / (n - 1) as f64
                } else {
                    0.0
                };
                (-x).exp()
            })
            .collect();
        if self.action_rate_weighting == ActionRateWeighting::NewestFirst {
            weights.reverse();
        }
        weights
    }

    /// The weighted terms w_k exp(−α_k e_k) of a step whose errors are `errors`, under the
    /// effective `weights`, and the step's reward.
    pub fn evaluate(&self, weights: &RewardTerms, errors: &RewardTerms) -> (f64, RewardTerms) {
        let terms = RewardTerms::from_fn(|k| weights[k] * (-self.scales[k] * errors[k]).exp());
        (self.grouping.combine(&terms), terms)
    }
}

/// The Δa error: the `weights`-weighted mean of ‖a_{j+1} − a_j‖ over consecutive raw actions
/// of `window` (oldest first), the newest change being `applied` minus the newest raw action.
/// Only the first `dim` entries of each action count. 0 for an empty window.
pub fn action_rate_error(
    window: &VecDeque<ActionVec>,
    applied: &ActionVec,
    weights: &[f64],
    dim: usize,
) -> f64 {
    let n = window.len();
    let mut num = 0.0;
    let mut den = 0.0;
    for (j, wj) in weights.iter().enumerate() {
        let prev = &window[j];
        let next = if j + 1 < n { &window[j + 1] } else { applied };
        let mut d = [0.0; MAX_ACTION_DIM];
        for i in 0..dim {
            d[i] = next[i] - prev[i];
        }
        num += wj * action_norm(&d, dim);
        den += wj;
    }
    if den > 0.0 {
        num / den
    } else {
        0.0
    }
}

/// ‖a‖ over the first `dim` entries.
pub fn action_norm(a: &ActionVec, dim: usize) -> f64 {
    a[..dim].iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_the_configuration_keys_in_order() {
        let names: Vec<_> = RewardTerm::ALL.iter().map(|k| k.name()).collect();
        assert_eq!(
            names,
            [
                "payload_position",
                "yaw",
                "body_rate",
                "cable_rate",
                "action",
                "action_rate"
            ]
        );
        for (i, k) in RewardTerm::ALL.iter().enumerate() {
            assert_eq!(*k as usize, i);
        }
    }

    #[test]
    fn terms_read_and_write_as_named_tables() {
        let t = RewardTerms::from_fn(|k| k as usize as f64 + 0.5);
        let text = toml::to_string(&t).expect("serialise");
        assert!(text.contains("cable_rate = 3.5"), "{text}");
        let back: RewardTerms = toml::from_str(&text).expect("parse");
        assert_eq!(back, t);
        let unknown = format!("{text}\nthrust = 1.0\n");
        let err = toml::from_str::<RewardTerms>(&unknown).expect_err("unknown key refused");
        assert!(err.to_string().contains("thrust"), "{err}");
        let missing = text.replace("yaw = 1.5\n", "");
        let err = toml::from_str::<RewardTerms>(&missing).expect_err("missing key refused");
        assert!(err.to_string().contains("yaw"), "{err}");
    }

    #[test]
    fn groupings_combine_as_their_formulas() {
        use RewardTerm::*;
        let t = RewardTerms::from_fn(|k| match k {
            PayloadPosition => 0.5,
            Yaw => 0.1,
            BodyRate => 0.2,
            CableRate => 0.3,
            Action => 0.05,
            ActionRate => 0.07,
        });
        let paper = 0.5 * (1.0 + 0.1 + 0.2 + 0.3) + 0.05 + 0.07;
        let reference = (0.5 + 0.1) * (1.0 + 0.2 + 0.3) + 0.05 + 0.07;
        assert!((RewardGrouping::Paper.combine(&t) - paper).abs() < 1e-15);
        assert!((RewardGrouping::Reference.combine(&t) - reference).abs() < 1e-15);
    }

    #[test]
    fn a_term_is_its_weight_at_zero_error_and_decays_by_e_at_one_over_its_scale() {
        let cfg = RewardConfig::default();
        let w = cfg.effective_weights();
        assert!((w.sum() - 1.0).abs() < 1e-15, "normalised weights sum to 1");
        let (_, at_zero) = cfg.evaluate(&w, &RewardTerms::ZERO);
        assert_eq!(at_zero, w);
        let errors = cfg.scales.map(|s| 1.0 / s);
        let (_, at_scale) = cfg.evaluate(&w, &errors);
        for (k, v) in at_scale.iter() {
            assert!(
                (v - w[k] / std::f64::consts::E).abs() < 1e-15,
                "{}",
                k.name()
            );
        }
    }

    #[test]
    fn action_rate_error_weighs_the_window() {
        // Changes of 1, 2 and 3 (oldest to newest) along the first axis.
        let a = |x: f64| {
            let mut v = [0.0; MAX_ACTION_DIM];
            v[0] = x;
            v
        };
        let window: VecDeque<ActionVec> = [a(0.0), a(1.0), a(3.0)].into_iter().collect();
        let applied = a(6.0);
        let w = [1.0, 2.0, 3.0];
        let want = (1.0 * 1.0 + 2.0 * 2.0 + 3.0 * 3.0) / 6.0;
        assert!((action_rate_error(&window, &applied, &w, 4) - want).abs() < 1e-15);
        assert_eq!(action_rate_error(&window, &applied, &[], 4), 0.0);
        let cfg = RewardConfig {
            action_rate_window: 3,
            ..RewardConfig::default()
        };
        let newest_first = cfg.action_rate_weights();
        assert!((newest_first[2] - 1.0).abs() < 1e-15 && newest_first[0] < newest_first[1]);
        let oldest_first = RewardConfig {
            action_rate_weighting: ActionRateWeighting::OldestFirst,
            ..cfg
        }
        .action_rate_weights();
        assert!((oldest_first[0] - 1.0).abs() < 1e-15);
        assert!((oldest_first[2] - (-1.0f64).exp()).abs() < 1e-15);
    }
}
