//! Running observation statistics (mean and variance per entry), owned by the learner and
//! applied frozen by actors and evaluators.

use serde::{Deserialize, Serialize};

/// Per-entry running mean and variance, combined batch by batch (Chan et al.), in f64.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Running mean.
    pub mean: Vec<f64>,
    /// Running (population) variance.
    pub var: Vec<f64>,
    /// Samples seen (a float, as in the usual formulation; starts at a tiny ε so the first batch
    /// dominates).
    pub count: f64,
    /// Normalised values are clipped to ±clip.
    pub clip: f64,
}

/// Added to the variance before the square root.
pub const NORMALIZER_EPS: f64 = 1e-8;

impl Normalizer {
    /// Identity statistics for `dim` entries.
    pub fn new(dim: usize, clip: f64) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
            clip,
        }
    }

    /// Entries.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Folds in a row-major batch of observations (`batch.len()` a multiple of `dim`).
    pub fn update(&mut self, batch: &[f32]) {
        let d = self.dim();
        if d == 0 || batch.is_empty() {
            return;
        }
        let n = (batch.len() / d) as f64;
        let mut bmean = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            for (m, &x) in bmean.iter_mut().zip(row) {
                *m += f64::from(x);
            }
        }
        bmean.iter_mut().for_each(|m| *m /= n);
        let mut bvar = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            for ((v, &x), m) in bvar.iter_mut().zip(row).zip(&bmean) {
                let e = f64::from(x) - m;
                *v += e * e;
            }
        }
        bvar.iter_mut().for_each(|v| *v /= n);
        let total = self.count + n;
        for i in 0..d {
            let delta = bmean[i] - self.mean[i];
            let m2 =
                self.var[i] * self.count + bvar[i] * n + delta * delta * self.count * n / total;
            self.mean[i] += delta * n / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// Writes the normalised, clipped `obs` into `out` (both row-major, same length).
    pub fn normalize_into(&self, obs: &[f32], out: &mut [f32]) {
        let d = self.dim();
        let scale: Vec<f64> = self
            .var
            .iter()
            .map(|v| 1.0 / (v + NORMALIZER_EPS).sqrt())
            .collect();
        for (row, o) in obs.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            for i in 0..d {
                let z = (f64::from(row[i]) - self.mean[i]) * scale[i];
                o[i] = z.clamp(-self.clip, self.clip) as f32;
            }
        }
    }

    /// Whether every statistic is finite and the variances non-negative.
    pub fn is_valid(&self) -> bool {
        self.mean.len() == self.var.len()
            && self.count.is_finite()
            && self.count > 0.0
            && self.clip > 0.0
            && self.mean.iter().all(|m| m.is_finite())
            && self.var.iter().all(|v| v.is_finite() && *v >= 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_statistics_equal_the_direct_ones() {
        let d = 3;
        let data: Vec<f32> = (0..300)
            .map(|i| ((i * 37 % 101) as f32) * 0.1 - 2.0)
            .collect();
        let mut n = Normalizer::new(d, 10.0);
        n.count = 0.0 + f64::MIN_POSITIVE;
        for chunk in data.chunks(30) {
            n.update(chunk);
        }
        for j in 0..d {
            let col: Vec<f64> = data
                .iter()
                .skip(j)
                .step_by(d)
                .map(|&x| f64::from(x))
                .collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let v = col.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / col.len() as f64;
            assert!((n.mean[j] - m).abs() < 1e-9, "mean {j}");
            assert!((n.var[j] - v).abs() < 1e-9, "var {j}");
        }
        let mut out = vec![0.0f32; 3];
        n.normalize_into(&data[..3], &mut out);
        let want = (f64::from(data[0]) - n.mean[0]) / (n.var[0] + NORMALIZER_EPS).sqrt();
        assert!((f64::from(out[0]) - want).abs() < 1e-6);
    }
}
