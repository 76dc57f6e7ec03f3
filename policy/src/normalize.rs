//! Running mean/variance statistics (`RunningMeanStd`, Chan's parallel
//! update), used for observation and return normalisation.

use crate::store::{ArrayData, TensorFile};
use crate::PolicyError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Per-element running mean and variance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// Means.
    pub mean: Vec<f64>,
    /// Variances (population).
    pub var: Vec<f64>,
    /// Effective sample count (starts at 1e-4, as in the reference).
    pub count: f64,
}

impl RunningMeanStd {
    /// Statistics of `len` elements: mean 0, variance 1, count 1e-4.
    pub fn new(len: usize) -> RunningMeanStd {
        RunningMeanStd {
            mean: vec![0.0; len],
            var: vec![1.0; len],
            count: 1e-4,
        }
    }

    /// Empty statistics of `len` elements (count 0): what one shard adds
    /// during an iteration, before [`RunningMeanStd::merge`].
    pub fn zero(len: usize) -> RunningMeanStd {
        RunningMeanStd {
            mean: vec![0.0; len],
            var: vec![0.0; len],
            count: 0.0,
        }
    }

    /// Adds the samples summarised by `other` (Chan's parallel rule, the
    /// same arithmetic as [`RunningMeanStd::update`]); a no-op for count 0.
    pub fn merge(&mut self, other: &RunningMeanStd) {
        if other.count <= 0.0 {
            return;
        }
        let n = other.count;
        for k in 0..self.len() {
            let delta = other.mean[k] - self.mean[k];
            let tot = self.count + n;
            let new_mean = self.mean[k] + delta * n / tot;
            let m2 =
                self.var[k] * self.count + other.var[k] * n + delta * delta * self.count * n / tot;
            self.mean[k] = new_mean;
            self.var[k] = m2 / tot;
        }
        self.count += n;
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.mean.len()
    }

    /// True for zero elements.
    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }

    /// Merges a batch of rows (each `len` long) into the statistics.
    pub fn update(&mut self, rows: &[&[f64]]) {
        if rows.is_empty() {
            return;
        }
        let n = rows.len() as f64;
        for k in 0..self.len() {
            let mean = rows.iter().map(|r| r[k]).sum::<f64>() / n;
            let var = rows.iter().map(|r| (r[k] - mean).powi(2)).sum::<f64>() / n;
            let delta = mean - self.mean[k];
            let tot = self.count + n;
            let new_mean = self.mean[k] + delta * n / tot;
            let m2 = self.var[k] * self.count + var * n + delta * delta * self.count * n / tot;
            self.mean[k] = new_mean;
            self.var[k] = m2 / tot;
        }
        self.count += n;
    }

    /// Stores the statistics as `<prefix>/mean`, `<prefix>/var`, `<prefix>/count`.
    pub fn write(&self, f: &mut TensorFile, prefix: &str) {
        let len = self.len();
        f.insert(
            format!("{prefix}/mean"),
            vec![len],
            ArrayData::F64(self.mean.clone()),
        );
        f.insert(
            format!("{prefix}/var"),
            vec![len],
            ArrayData::F64(self.var.clone()),
        );
        f.insert(
            format!("{prefix}/count"),
            vec![1],
            ArrayData::F64(vec![self.count]),
        );
    }

    /// Reads statistics of `len` elements written by [`RunningMeanStd::write`].
    pub fn read(
        f: &TensorFile,
        prefix: &str,
        len: usize,
        path: &Path,
    ) -> Result<RunningMeanStd, PolicyError> {
        Ok(RunningMeanStd {
            mean: f.f64(&format!("{prefix}/mean"), &[len], path)?.to_vec(),
            var: f.f64(&format!("{prefix}/var"), &[len], path)?.to_vec(),
            count: f.f64(&format!("{prefix}/count"), &[1], path)?[0],
        })
    }

    /// `clip((x − mean)/√(var + 1e−8), −clip, clip)` per element.
    pub fn normalize(&self, x: &[f64], clip: f64, out: &mut Vec<f32>) {
        out.extend(x.iter().enumerate().map(|(k, &v)| {
            ((v - self.mean[k]) / (self.var[k] + 1e-8).sqrt()).clamp(-clip, clip) as f32
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merges_batches_like_one_batch() {
        let data: Vec<Vec<f64>> = (0..50)
            .map(|i| vec![i as f64, (i * i) as f64 * 0.1])
            .collect();
        let rows: Vec<&[f64]> = data.iter().map(|r| r.as_slice()).collect();
        let mut one = RunningMeanStd::new(2);
        one.update(&rows);
        let mut two = RunningMeanStd::new(2);
        two.update(&rows[..17]);
        two.update(&rows[17..]);
        for k in 0..2 {
            assert!((one.mean[k] - two.mean[k]).abs() < 1e-9);
            assert!((one.var[k] - two.var[k]).abs() < 1e-6 * one.var[k]);
        }
        // The prior (mean 0, var 1, count 1e-4) barely matters.
        assert!((one.mean[0] - 24.5).abs() < 1e-3);
        let mut out = Vec::new();
        one.normalize(&[1e9, -1e9], 10.0, &mut out);
        assert_eq!(out, vec![10.0, -10.0]);
    }
}
