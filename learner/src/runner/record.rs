//! What an update leaves behind: its metrics rows, the progress record followers receive, and
//! the progress a person sees (a bar on a terminal, a line every few seconds without one).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use roverfly_common::env::{EpisodeEnd, EpisodeStats, RewardTerm, TerminationCause};
use tracing::info;

use crate::metrics::Metrics;
use crate::ppo::UpdateStats;

/// How often a learner without a terminal logs its progress.
const PROGRESS_LINE_EVERY: Duration = Duration::from_secs(10);

/// Mean return, length and payload RMSE of the finished episodes.
pub(crate) fn episode_means(eps: &[EpisodeStats]) -> Option<(f64, f64, f64)> {
    if eps.is_empty() {
        return None;
    }
    let n = eps.len() as f64;
    Some((
        eps.iter().map(|e| e.episode_return).sum::<f64>() / n,
        eps.iter().map(|e| f64::from(e.length)).sum::<f64>() / n,
        eps.iter().map(|e| e.payload_rmse).sum::<f64>() / n,
    ))
}

/// One update's facts for its metrics rows.
pub(crate) struct UpdateRecord<'a> {
    pub env_steps: u64,
    pub stats: &'a UpdateStats,
    pub episodes: &'a [EpisodeStats],
    pub sps: f64,
    pub lags: &'a [u64],
    pub dropped: u64,
    /// Where the update's wall time went: waiting for the batch, the PPO update, publishing.
    pub wait_seconds: f64,
    pub update_seconds: f64,
    pub publish_seconds: f64,
    /// The transport's cumulative counters.
    pub counters: BTreeMap<String, f64>,
    /// Live actors that delivered, and live actor tokens (where the transport knows them).
    pub actors: Option<usize>,
    pub actor_tokens: Option<usize>,
    /// The run has `[ppo.demonstrations]`: the behaviour-cloning term's rows are written.
    pub imitating: bool,
}

impl UpdateRecord<'_> {
    /// Writes the update's rows, in a fixed order.
    pub(crate) fn write(&self, m: &mut Metrics) -> std::io::Result<()> {
        let step = self.env_steps;
        let st = self.stats;
        m.scalar("charts/SPS", self.sps, step)?;
        m.scalar("charts/learning_rate", st.lr, step)?;
        m.scalar("charts/clip_range", st.clip, step)?;
        m.scalar("charts/action_std", st.std, step)?;
        m.scalar("losses/policy_loss", st.policy_loss, step)?;
        m.scalar("losses/value_loss", st.value_loss, step)?;
        m.scalar("losses/entropy", st.entropy, step)?;
        m.scalar("losses/approx_kl", st.approx_kl, step)?;
        m.scalar("losses/clipfrac", st.clipfrac, step)?;
        m.scalar("losses/explained_variance", st.explained_variance, step)?;
        m.scalar("losses/grad_norm", st.grad_norm, step)?;
        m.scalar("losses/epochs", st.epochs as f64, step)?;
        m.scalar("losses/first_ratio_dev_mean", st.first_ratio_dev.0, step)?;
        m.scalar("losses/first_ratio_dev_max", st.first_ratio_dev.1, step)?;
        m.scalar("losses/skipped_steps", st.skipped_steps as f64, step)?;
        if self.imitating {
            m.scalar("losses/imitation_error", st.imitation_error, step)?;
            m.scalar("losses/imitation_coef", st.imitation_coef, step)?;
        }
        let eps = self.episodes;
        if let Some((ret, len, rmse)) = episode_means(eps) {
            m.scalar("charts/episodic_return", ret, step)?;
            m.scalar("charts/episodic_length", len, step)?;
            m.scalar("charts/payload_rmse", rmse, step)?;
            let n = eps.len() as f64;
            for k in RewardTerm::ALL {
                let mean_term = eps.iter().map(|e| e.reward_terms[k]).sum::<f64>() / n;
                m.scalar(&format!("reward/{}", k.name()), mean_term, step)?;
            }
            let truncated = eps
                .iter()
                .filter(|e| e.end == EpisodeEnd::Truncated)
                .count();
            m.scalar("charts/truncated_fraction", truncated as f64 / n, step)?;
            for cause in TerminationCause::ALL {
                let k = eps
                    .iter()
                    .filter(|e| e.end == EpisodeEnd::Terminated(cause))
                    .count();
                m.scalar(
                    &format!("terminations/{}", cause.name()),
                    k as f64 / n,
                    step,
                )?;
            }
        }
        let lags = self.lags;
        if !lags.is_empty() {
            let mean = lags.iter().sum::<u64>() as f64 / lags.len() as f64;
            m.scalar("charts/policy_lag_mean", mean, step)?;
            let max = lags.iter().copied().max().unwrap_or(0);
            m.scalar("charts/policy_lag_max", max as f64, step)?;
            let min = lags.iter().copied().min().unwrap_or(0);
            m.scalar("charts/policy_lag_min", min as f64, step)?;
        }
        m.scalar("charts/dropped_chunks", self.dropped as f64, step)?;
        m.flush()?;
        for (tag, v) in [
            ("time/wait_seconds", self.wait_seconds),
            ("time/update_seconds", self.update_seconds),
            ("time/publish_seconds", self.publish_seconds),
        ] {
            m.scalar(tag, v, step)?;
        }
        for (tag, v) in &self.counters {
            m.scalar(tag, *v, step)?;
        }
        for (tag, n) in [
            ("charts/actors", self.actors),
            ("charts/actor_tokens", self.actor_tokens),
        ] {
            if let Some(n) = n {
                m.scalar(tag, n as f64, step)?;
            }
        }
        Ok(())
    }
}

/// The progress a person sees: a bar with the time left on a terminal; without one (systemd,
/// nohup, a log file), a line every [`PROGRESS_LINE_EVERY`].
pub(crate) struct ProgressView {
    bar: Option<indicatif::ProgressBar>,
    lines: bool,
    last_line: Instant,
    total_env_steps: u64,
    start_steps: u64,
    start: Instant,
}

impl ProgressView {
    /// `show` false (`--quiet`, `log.progress_bar = false`) shows nothing.
    pub(crate) fn new(show: bool, total_env_steps: u64, env_steps: u64) -> Self {
        let bar = show.then(|| {
            let b = indicatif::ProgressBar::new(total_env_steps);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps, {eta} left  {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_position(env_steps);
            b
        });
        // indicatif draws nothing where stderr is not a terminal.
        let lines = bar.as_ref().is_some_and(indicatif::ProgressBar::is_hidden);
        Self {
            bar,
            lines,
            last_line: Instant::now(),
            total_env_steps,
            start_steps: env_steps,
            start: Instant::now(),
        }
    }

    /// Shows the state after an update.
    pub(crate) fn update(&mut self, env_steps: u64, version: u64, sps: f64, ret: f64, rmse: f64) {
        let msg =
            format!("{sps:.0} steps/s  return {ret:.1}  payload RMSE {rmse:.3} m  v{version}");
        if let Some(b) = &self.bar {
            b.set_position(env_steps.min(self.total_env_steps));
            b.set_message(msg.clone());
        }
        if self.lines && self.last_line.elapsed() >= PROGRESS_LINE_EVERY {
            self.last_line = Instant::now();
            let done = env_steps.saturating_sub(self.start_steps) as f64;
            let left = self.total_env_steps.saturating_sub(env_steps) as f64;
            let eta = if done > 0.0 {
                format_duration(self.start.elapsed().as_secs_f64() * left / done)
            } else {
                "unknown".to_owned()
            };
            info!(
                "{env_steps}/{} env steps ({:.1} %), {eta} left: {msg}",
                self.total_env_steps,
                100.0 * env_steps as f64 / self.total_env_steps.max(1) as f64
            );
        }
    }

    pub(crate) fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// `1 h 02 min`, `3 min 05 s`, `42 s`.
fn format_duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, (s % 3600) / 60, s % 60) {
        (0, 0, s) => format!("{s} s"),
        (0, m, s) => format!("{m} min {s:02} s"),
        (h, m, _) => format!("{h} h {m:02} min"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_naturally() {
        assert_eq!(format_duration(42.2), "42 s");
        assert_eq!(format_duration(185.0), "3 min 05 s");
        assert_eq!(format_duration(3720.0), "1 h 02 min");
        assert_eq!(format_duration(-1.0), "0 s");
    }
}
