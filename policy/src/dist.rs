//! Action distributions: sampling, log-probabilities and entropies.
//!
//! Design actions are one categorical per cell over the 5 materials (log-prob
//! and entropy summed over all N cells); control actions are one Gaussian per
//! cell with a constant standard deviation (summed over actuator cells only).
//! The closed forms here (f64) are what rollouts store and what the tensor
//! versions used in the PPO loss are tested against.

use crate::config::ConfigError;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// ln(2π)/2.
pub(crate) const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// A standard normal draw (Box–Muller on two uniform draws).
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    // 1 − u lies in (0, 1], so the logarithm is finite.
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Log-softmax of one cell's logits.
pub fn log_softmax(logits: &[f32]) -> Vec<f64> {
    let max = logits
        .iter()
        .fold(f64::NEG_INFINITY, |m, &x| m.max(f64::from(x)));
    let lse = max
        + logits
            .iter()
            .map(|&x| (f64::from(x) - max).exp())
            .sum::<f64>()
            .ln();
    logits.iter().map(|&x| f64::from(x) - lse).collect()
}

/// Samples one category from logits (inverse CDF on one uniform draw).
pub fn sample_categorical<R: Rng + ?Sized>(logits: &[f32], rng: &mut R) -> usize {
    sample_log_probs(&log_softmax(logits), rng)
}

/// The material code of an empty cell.
pub const EMPTY_MATERIAL: usize = 0;

/// One cell's material log-probabilities under a floor on the empty
/// material (decisions D60): `p' = (1 − floor)·softmax(logits) + floor` at
/// the empty material, `(1 − floor)·softmax(logits)` elsewhere. A floor of 0
/// is [`log_softmax`].
pub fn floored_log_probs(logits: &[f32], floor: f64) -> Vec<f64> {
    let lp = log_softmax(logits);
    if floor == 0.0 {
        return lp;
    }
    let keep = (1.0 - floor).ln();
    lp.iter()
        .enumerate()
        .map(|(m, &l)| {
            if m == EMPTY_MATERIAL {
                ((1.0 - floor) * l.exp() + floor).ln()
            } else {
                keep + l
            }
        })
        .collect()
}

/// Samples one category from log-probabilities (inverse CDF on one uniform
/// draw).
pub fn sample_log_probs<R: Rng + ?Sized>(lp: &[f64], rng: &mut R) -> usize {
    let u: f64 = rng.gen();
    let mut acc = 0.0;
    for (i, l) in lp.iter().enumerate() {
        acc += l.exp();
        if u < acc {
            return i;
        }
    }
    lp.len() - 1
}

/// The most likely category of logits or log-probabilities (first on ties,
/// like `argmax`).
pub fn argmax<T: PartialOrd>(logits: &[T]) -> usize {
    let mut best = 0;
    for (i, x) in logits.iter().enumerate() {
        if *x > logits[best] {
            best = i;
        }
    }
    best
}

/// Entropy of one categorical given by logits.
pub fn categorical_entropy(logits: &[f32]) -> f64 {
    log_softmax(logits).iter().map(|l| -l.exp() * l).sum()
}

/// A floor on each cell's probability of the empty material during the
/// first `iterations` of a run, falling linearly from `probability` at
/// iteration 0 to 0 at `iterations` (decisions D60): sampled bodies keep
/// empty cells, and so legs, while the design distribution would otherwise
/// narrow onto full bodies. Part of the policy's distribution at an
/// iteration: rollouts sample from it and the PPO update's ratios and
/// entropy read it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmptyFloor {
    /// The floor at iteration 0, in (0, 1).
    pub probability: f64,
    /// The iteration from which there is no floor (at least 1).
    pub iterations: usize,
}

impl EmptyFloor {
    /// The floor at `iteration`.
    pub fn at(&self, iteration: usize) -> f64 {
        if iteration >= self.iterations {
            0.0
        } else {
            self.probability * (1.0 - iteration as f64 / self.iterations as f64)
        }
    }

    /// The floor of an optional schedule at `iteration` (none: 0).
    pub fn of(floor: Option<&EmptyFloor>, iteration: usize) -> f64 {
        floor.map_or(0.0, |f| f.at(iteration))
    }

    /// Checks the probability lies in (0, 1) and the iterations are at
    /// least 1; the error names the field and the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.probability > 0.0 && self.probability < 1.0) {
            return Err(ConfigError {
                field: "empty_floor.probability",
                value: self.probability.to_string(),
                requirement: "must lie strictly between 0 and 1".into(),
            });
        }
        if self.iterations == 0 {
            return Err(ConfigError {
                field: "empty_floor.iterations",
                value: "0".into(),
                requirement: "must be ≥ 1".into(),
            });
        }
        Ok(())
    }
}

/// Log-density of `x` under N(mean, std²).
pub fn gaussian_log_prob(x: f64, mean: f64, std: f64) -> f64 {
    let z = (x - mean) / std;
    -0.5 * z * z - std.ln() - HALF_LN_2PI
}

/// Entropy of N(·, std²).
pub fn gaussian_entropy(std: f64) -> f64 {
    0.5 + HALF_LN_2PI + std.ln()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    #[test]
    fn closed_forms() {
        // Uniform over 5: entropy ln 5, every log-prob −ln 5.
        let l = [0.3f32; 5];
        assert!((categorical_entropy(&l) - 5f64.ln()).abs() < 1e-12);
        assert!(log_softmax(&l)
            .iter()
            .all(|x| (x + 5f64.ln()).abs() < 1e-12));
        // N(0, 1) at 0: −ln √(2π); entropy ½ ln(2πe).
        assert!(
            (gaussian_log_prob(0.0, 0.0, 1.0) + 0.5 * (std::f64::consts::TAU).ln()).abs() < 1e-15
        );
        let e = 0.5 * (std::f64::consts::TAU * std::f64::consts::E).ln();
        assert!((gaussian_entropy(1.0) - e).abs() < 1e-15);
        assert_eq!(argmax(&[0.0, 2.0, 2.0, -1.0, 0.0]), 1);
    }

    #[test]
    fn a_floor_on_the_empty_material_lifts_it_and_keeps_the_others_in_proportion() {
        let logits = [-3.0f32, 1.0, 0.0, 2.0, -1.0];
        let p: Vec<f64> = log_softmax(&logits).iter().map(|l| l.exp()).collect();
        assert_eq!(floored_log_probs(&logits, 0.0), log_softmax(&logits));
        let q: Vec<f64> = floored_log_probs(&logits, 0.3)
            .iter()
            .map(|l| l.exp())
            .collect();
        assert!((q.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((q[0] - (0.7 * p[0] + 0.3)).abs() < 1e-12);
        for m in 1..5 {
            assert!((q[m] - 0.7 * p[m]).abs() < 1e-12);
        }
        let f = EmptyFloor {
            probability: 0.2,
            iterations: 100,
        };
        assert_eq!(f.at(0), 0.2);
        assert!((f.at(50) - 0.1).abs() < 1e-15);
        assert_eq!(f.at(100), 0.0);
        assert_eq!(EmptyFloor::of(None, 0), 0.0);
        assert!(f.validate().is_ok());
        let bad = EmptyFloor {
            probability: 1.0,
            ..f
        };
        assert!(bad
            .validate()
            .is_err_and(|e| e.field == "empty_floor.probability"));
    }

    #[test]
    fn samplers_match_their_distributions() {
        let mut rng = StdRng::seed_from_u64(7);
        let logits = [0.0f32, 1.0, -1.0, 2.0, 0.5];
        let p: Vec<f64> = log_softmax(&logits).iter().map(|l| l.exp()).collect();
        let mut counts = [0usize; 5];
        let n = 200_000;
        for _ in 0..n {
            counts[sample_categorical(&logits, &mut rng)] += 1;
        }
        for i in 0..5 {
            let f = counts[i] as f64 / n as f64;
            // 5 standard errors of a binomial proportion.
            let se = (p[i] * (1.0 - p[i]) / n as f64).sqrt();
            assert!((f - p[i]).abs() < 5.0 * se, "category {i}: {f} vs {}", p[i]);
        }
        let xs: Vec<f64> = (0..n).map(|_| standard_normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 5.0 / (n as f64).sqrt(), "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
    }
}
