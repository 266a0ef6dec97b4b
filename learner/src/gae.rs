//! Generalised advantage estimation over a time-major chunk.

/// Advantages and returns of one chunk (`[steps, num_envs]`, time-major). A terminated step
/// does not bootstrap; a truncated one bootstraps from the value of its final observation
/// (`truncation_values`); the chunk's end bootstraps from `last_values`.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    truncation_values: &[f32],
    last_values: &[f32],
    num_envs: usize,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let steps = n / num_envs.max(1);
    let mut adv = vec![0.0f32; n];
    let (g, l) = (gamma as f32, lambda as f32);
    for e in 0..num_envs {
        let mut next_adv = 0.0f32;
        for t in (0..steps).rev() {
            let i = t * num_envs + e;
            let (next_value, continues) = if terminated[i] {
                (0.0, 0.0)
            } else if truncated[i] {
                (truncation_values[i], 0.0)
            } else if t + 1 == steps {
                (last_values[e], 1.0)
            } else {
                (values[i + num_envs], 1.0)
            };
            let delta = rewards[i] + g * next_value - values[i];
            next_adv = delta + g * l * continues * next_adv;
            adv[i] = next_adv;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-computed: one env, three steps, γ = 0.9, λ = 0.8.
    #[test]
    fn matches_a_hand_computation() {
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 1.0, 1.5];
        let (g, l) = (0.9f32, 0.8f32);
        // No episode end; bootstrap 2.0 at the chunk end.
        let d2 = 3.0 + g * 2.0 - 1.5;
        let d1 = 2.0 + g * 1.5 - 1.0;
        let d0 = 1.0 + g * 1.0 - 0.5;
        let a2 = d2;
        let a1 = d1 + g * l * a2;
        let a0 = d0 + g * l * a1;
        let (adv, ret) = gae(
            &r,
            &v,
            &[false; 3],
            &[false; 3],
            &[0.0; 3],
            &[2.0],
            1,
            0.9,
            0.8,
        );
        for (x, y) in adv.iter().zip([a0, a1, a2]) {
            assert!((x - y).abs() < 1e-6, "{adv:?}");
        }
        assert!((ret[0] - (a0 + 0.5)).abs() < 1e-6);

        // Terminated at t = 1: no bootstrap there, and t = 0 does not see past it.
        let (adv, _) = gae(
            &r,
            &v,
            &[false, true, false],
            &[false; 3],
            &[0.0; 3],
            &[2.0],
            1,
            0.9,
            0.8,
        );
        let d1t = 2.0 - 1.0;
        assert!((adv[1] - d1t).abs() < 1e-6);
        assert!((adv[0] - (d0 + g * l * d1t)).abs() < 1e-6);

        // Truncated at t = 1 with final-observation value 4: bootstrap from it, cut the trace.
        let (adv, _) = gae(
            &r,
            &v,
            &[false; 3],
            &[false, true, false],
            &[0.0, 4.0, 0.0],
            &[2.0],
            1,
            0.9,
            0.8,
        );
        let d1c = 2.0 + g * 4.0 - 1.0;
        assert!((adv[1] - d1c).abs() < 1e-6);
        assert!((adv[0] - (d0 + g * l * d1c)).abs() < 1e-6);
    }

    #[test]
    fn environments_are_independent_in_a_time_major_chunk() {
        // Two envs interleaved; env 1 terminates at t = 0.
        let r = [1.0, 10.0, 1.0, 10.0];
        let v = [0.0; 4];
        let (adv, _) = gae(
            &r,
            &v,
            &[false, true, false, false],
            &[false; 4],
            &[0.0; 4],
            &[0.0, 0.0],
            2,
            1.0,
            1.0,
        );
        assert_eq!(adv, vec![2.0, 10.0, 1.0, 10.0]);
    }
}
