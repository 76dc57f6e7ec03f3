//! Action distributions: sampling, log-probabilities and entropies.
//!
//! Design actions are one categorical per cell over the 5 materials (log-prob
//! and entropy summed over all N cells); control actions are one Gaussian per
//! cell with a constant standard deviation (summed over actuator cells only).
//! The closed forms here (f64) are what rollouts store and what the tensor
//! versions used in the PPO loss are tested against.

use rand::Rng;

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
    let lp = log_softmax(logits);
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

/// The most likely category (first on ties, like `argmax`).
pub fn argmax(logits: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in logits.iter().enumerate() {
        if x > logits[best] {
            best = i;
        }
    }
    best
}

/// Entropy of one categorical given by logits.
pub fn categorical_entropy(logits: &[f32]) -> f64 {
    log_softmax(logits).iter().map(|l| -l.exp() * l).sum()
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
