//! The paper's evaluation metrics ("Tasks and Evaluation Protocol"), on sampled series.
//!
//! A series is sampled every `dt` seconds, sample `k` at time `k · dt` (sample 0 is the
//! initial state, before the first action).

/// Per-axis and total root-mean-square of 3-D errors: `(sqrt(mean e_x²), sqrt(mean e_y²),
/// sqrt(mean e_z²))` and `sqrt(mean ‖e‖²)`, the paper's "time-averaged RMSE norm" (so
/// total² = x² + y² + z²). `None` for an empty series.
pub fn rmse(errors: &[[f64; 3]]) -> Option<([f64; 3], f64)> {
    if errors.is_empty() {
        return None;
    }
    let n = errors.len() as f64;
    let mut sq = [0.0f64; 3];
    for e in errors {
        for i in 0..3 {
            sq[i] += e[i] * e[i];
        }
    }
    let axes = sq.map(|s| (s / n).sqrt());
    Some((axes, (sq.iter().sum::<f64>() / n).sqrt()))
}

/// Settling time T_s = min { t : |e(ξ)| ≤ ε for all ξ ∈ [t, t + τ] } (the paper's definition,
/// literally: the first window of length τ within ε), with the window wholly inside the
/// series; `None` when the error never stays within ε for τ (or the series is shorter than
/// τ).
pub fn settling_time(error: &[f64], dt: f64, eps: f64, tau: f64) -> Option<f64> {
    // Samples in a window of length τ starting at sample k: k ..= k + w.
    let w = (tau / dt + 1e-9).floor().max(0.0) as usize;
    if error.len() <= w {
        return None;
    }
    // Scan backwards: `run` is how many consecutive samples from k on are within ε.
    let mut run = 0usize;
    let mut best = None;
    for k in (0..error.len()).rev() {
        run = if error[k].abs() <= eps { run + 1 } else { 0 };
        if run > w {
            best = Some(k);
        }
    }
    best.map(|k| k as f64 * dt)
}

/// The RMS of a series, sqrt(mean x²); `None` for an empty series.
pub fn rms(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| (xs.iter().map(|x| x * x).sum::<f64>() / xs.len() as f64).sqrt())
}

/// The steady-state error e_ss: the mean |e| over the last `window` seconds of the series
/// (at least one sample). `None` for an empty series.
pub fn steady_state_error(error: &[f64], dt: f64, window: f64) -> Option<f64> {
    let tail = steady_tail(error, dt, window)?;
    Some(tail.iter().map(|e| e.abs()).sum::<f64>() / tail.len() as f64)
}

/// The last `window` seconds of a series sampled every `dt` (at least one sample); `None` for
/// an empty series.
fn steady_tail<T>(series: &[T], dt: f64, window: f64) -> Option<&[T]> {
    if series.is_empty() {
        return None;
    }
    let k = ((window / dt).round() as usize).clamp(1, series.len());
    Some(&series[series.len() - k..])
}

/// The steady-state offset: the mean signed per-axis error over the same tail as
/// [`steady_state_error`]. Its norm equals e_ss for a constant bias and falls toward 0 for a
/// residual oscillation about the target, so the two tell a bias from a swing. `None` for an
/// empty series.
pub fn steady_state_offset(error_axes: &[[f64; 3]], dt: f64, window: f64) -> Option<[f64; 3]> {
    let tail = steady_tail(error_axes, dt, window)?;
    let n = tail.len() as f64;
    let mut mean = [0.0; 3];
    for e in tail {
        for (m, x) in mean.iter_mut().zip(e) {
            *m += x / n;
        }
    }
    Some(mean)
}

/// The cable pendulum's natural period T_n = 2π sqrt(l / g), s.
pub fn natural_period(cable_length: f64, gravity: f64) -> f64 {
    2.0 * std::f64::consts::PI * (cable_length / gravity).sqrt()
}

/// T_s / T_n, undefined (`None`) without a cable (T_n = 0) or without settling.
pub fn normalized_settling(settling: Option<f64>, cable_length: f64, gravity: f64) -> Option<f64> {
    let tn = natural_period(cable_length, gravity);
    settling.filter(|_| tn > 1e-9).map(|ts| ts / tn)
}

/// Mean and sample standard deviation; `None` for no values.
pub fn mean_std(xs: &[f64]) -> Option<(f64, f64)> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    Some((m, var.sqrt()))
}

/// The median; `None` for no values.
pub fn median(xs: &[f64]) -> Option<f64> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn rmse_of_a_hand_computed_series() {
        // x: 3, 4 -> sqrt(12.5); y: 0, 0; z: 1, -1 -> 1. Total: sqrt((9+1+16+1)/2) = sqrt(13.5).
        let e = [[3.0, 0.0, 1.0], [4.0, 0.0, -1.0]];
        let (axes, total) = rmse(&e).expect("non-empty");
        assert_relative_eq!(axes[0], 12.5f64.sqrt());
        assert_relative_eq!(axes[1], 0.0);
        assert_relative_eq!(axes[2], 1.0);
        assert_relative_eq!(total, 13.5f64.sqrt());
        assert_relative_eq!(total * total, axes.iter().map(|a| a * a).sum::<f64>());
        assert!(rmse(&[]).is_none());
        // The scalar RMS agrees with the per-axis one.
        assert_relative_eq!(rms(&[3.0, 4.0]).expect("non-empty"), 12.5f64.sqrt());
        assert!(rms(&[]).is_none());
    }

    #[test]
    fn rmse_of_a_sine_is_amplitude_over_root_two() {
        // e_x = A sin(2π t / T) over whole periods: RMSE = A / √2.
        let a = 0.03;
        let e: Vec<[f64; 3]> = (0..1000)
            .map(|k| {
                [
                    a * (2.0 * std::f64::consts::PI * k as f64 / 100.0).sin(),
                    0.0,
                    0.0,
                ]
            })
            .collect();
        let (axes, total) = rmse(&e).expect("non-empty");
        assert_relative_eq!(axes[0], a / 2f64.sqrt(), max_relative = 1e-12);
        assert_relative_eq!(total, axes[0]);
    }

    #[test]
    fn settling_time_of_a_first_order_step_response() {
        // e(t) = e0 exp(-t / T): |e| ≤ ε from t* = T ln(e0 / ε) on, for ever.
        let (e0, tc, dt, eps) = (0.5, 0.4, 0.01, 0.01);
        let e: Vec<f64> = (0..1000)
            .map(|k| e0 * (-(k as f64) * dt / tc).exp())
            .collect();
        let exact = tc * (e0 / eps).ln(); // 1.5648 s
        let ts = settling_time(&e, dt, eps, 0.5).expect("settles");
        // The first sample at or after t*.
        assert_relative_eq!(ts, (exact / dt).ceil() * dt, epsilon = 1e-12);
        assert!(ts >= exact && ts - exact < dt);
    }

    #[test]
    fn settling_time_of_a_damped_oscillation_waits_for_the_last_excursion() {
        // e(t) = e0 exp(-ζ ω t) cos(ω_d t): the envelope crosses ε at T ln(e0/ε), but |e|
        // may dip below ε earlier at zero crossings: those do not count, since the window
        // τ = 0.5 s must stay within ε.
        let (e0, zeta, wn, dt, eps) = (0.3, 0.2, 2.0 * std::f64::consts::PI, 0.01, 0.01);
        let wd = wn * (1.0f64 - zeta * zeta).sqrt();
        let e: Vec<f64> = (0..3000)
            .map(|k| {
                let t = k as f64 * dt;
                e0 * (-zeta * wn * t).exp() * (wd * t).cos()
            })
            .collect();
        let ts = settling_time(&e, dt, eps, 0.5).expect("settles");
        let envelope = (e0 / eps).ln() / (zeta * wn); // 2.707 s
        assert!(ts <= envelope + dt, "{ts} vs envelope {envelope}");
        // Brute force the definition.
        let w = 50;
        let brute = (0..e.len() - w)
            .find(|&k| e[k..=k + w].iter().all(|x| x.abs() <= eps))
            .map(|k| k as f64 * dt);
        assert_eq!(Some(ts), brute);
        // Zero crossings at 1 s are within ε but not settled.
        assert!(ts > 1.5);
    }

    #[test]
    fn settling_time_needs_the_whole_window() {
        let dt = 0.1;
        // Within ε only for the last 0.3 s: never settled for τ = 0.5 s.
        let mut e = vec![1.0; 20];
        e.extend([0.0; 3]);
        assert_eq!(settling_time(&e, dt, 0.01, 0.5), None);
        // Settled from the start.
        assert_eq!(settling_time(&[0.0; 10], dt, 0.01, 0.5), Some(0.0));
        // The first window that holds: a spike at 0.8 s pushes it to 0.9 s.
        let mut e = vec![1.0; 5];
        e.extend([0.0; 25]);
        e[8] = 0.5;
        assert_eq!(settling_time(&e, dt, 0.01, 0.5), Some(0.9));
        assert_eq!(settling_time(&[], dt, 0.01, 0.5), None);
    }

    #[test]
    fn steady_state_error_is_the_mean_of_the_tail() {
        let e: Vec<f64> = (0..100).map(|k| k as f64).collect();
        // Last 0.5 s at dt 0.1: samples 95..=99, mean 97.
        assert_relative_eq!(steady_state_error(&e, 0.1, 0.5).expect("some"), 97.0);
        assert_relative_eq!(steady_state_error(&[-2.0], 0.1, 0.5).expect("some"), 2.0);
        assert!(steady_state_error(&[], 0.1, 0.5).is_none());
    }

    #[test]
    fn steady_state_offset_tells_a_bias_from_an_oscillation() {
        let dt = 0.01;
        // A 1.5 cm bias along x with a 1 cm, 0.5 s oscillation along y over the last 0.5 s.
        let e: Vec<[f64; 3]> = (0..300)
            .map(|k| {
                let t = k as f64 * dt;
                [
                    0.015,
                    0.01 * (2.0 * std::f64::consts::PI * t / 0.5).sin(),
                    -0.002,
                ]
            })
            .collect();
        let o = steady_state_offset(&e, dt, 0.5).expect("some");
        assert_relative_eq!(o[0], 0.015, epsilon = 1e-12);
        // Whole periods of the sine average out.
        assert!(o[1].abs() < 1e-12, "{o:?}");
        assert_relative_eq!(o[2], -0.002, epsilon = 1e-12);
        // The norm series' e_ss counts the swing, the offset does not.
        let norms: Vec<f64> = e
            .iter()
            .map(|v| v.iter().map(|x| x * x).sum::<f64>().sqrt())
            .collect();
        let ess = steady_state_error(&norms, dt, 0.5).expect("some");
        assert!(ess > 0.0155, "{ess}");
        assert!(steady_state_offset(&[], dt, 0.5).is_none());
        assert_eq!(
            steady_state_offset(&[[1.0, -2.0, 3.0]], dt, 0.5),
            Some([1.0, -2.0, 3.0])
        );
    }

    #[test]
    fn natural_period_of_a_one_metre_pendulum() {
        // 2π sqrt(1 / 9.81) = 2.00607 s (the paper: "T_n ≈ 2.0 s").
        assert_relative_eq!(natural_period(1.0, 9.81), 2.006_067, epsilon = 1e-6);
        assert_eq!(normalized_settling(Some(2.0), 0.0, 9.81), None);
        assert_eq!(normalized_settling(None, 1.0, 9.81), None);
        assert_relative_eq!(
            normalized_settling(Some(2.006_067_0), 1.0, 9.81).expect("defined"),
            1.0,
            epsilon = 1e-6
        );
    }

    #[test]
    fn summary_statistics() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0, 4.0]).expect("some");
        assert_relative_eq!(m, 2.5);
        assert_relative_eq!(s, (5.0f64 / 3.0).sqrt());
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert!(mean_std(&[]).is_none() && median(&[]).is_none());
    }
}
