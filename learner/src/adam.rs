//! Adam (PyTorch's formulation) with its moments in plain vectors, so they
//! can be checkpointed and restored exactly (candle's optimiser keeps them
//! private).

use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::PolicyError;
use std::path::Path;

/// Adam state for one list of parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε (added to √v̂; the reference uses 1e-5).
    pub eps: f64,
    /// Steps taken.
    pub step: u64,
    /// First moments, one vector per parameter.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
}

impl Adam {
    /// Zero moments for parameters of these sizes.
    pub fn new(sizes: &[usize], eps: f64) -> Adam {
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One update of `params` (in place) with `grads` at learning rate `lr`:
    /// `p −= lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)`.
    pub fn update(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        self.update_scaled(params, grads, lr, &[]);
    }

    /// [`Adam::update`] with parameter `k`'s learning rate `lr · lr_scales[k]`
    /// (PyTorch's parameter groups; a parameter past the end of `lr_scales`
    /// has scale 1, so `&[]` is [`Adam::update`] bit for bit).
    pub fn update_scaled(
        &mut self,
        params: &mut [Vec<f32>],
        grads: &[Vec<f32>],
        lr: f64,
        lr_scales: &[f64],
    ) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let (bc2_sqrt, eps) = (bc2_sqrt as f32, self.eps as f32);
        for (k, (p, g)) in params.iter_mut().zip(grads).enumerate() {
            let scale = lr_scales.get(k).copied().unwrap_or(1.0);
            let step_size = (lr * scale / bc1) as f32;
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let denom = v[i].sqrt() / bc2_sqrt + eps;
                p[i] -= step_size * m[i] / denom;
            }
        }
    }

    /// Stores the moments as `adam/m/<name>`, `adam/v/<name>` and the step.
    pub fn write(&self, names: &[String], shapes: &[Vec<usize>], f: &mut TensorFile) {
        for (k, name) in names.iter().enumerate() {
            f.insert(
                format!("adam/m/{name}"),
                shapes[k].clone(),
                ArrayData::F32(self.m[k].clone()),
            );
            f.insert(
                format!("adam/v/{name}"),
                shapes[k].clone(),
                ArrayData::F32(self.v[k].clone()),
            );
        }
        f.insert("adam/step", vec![1], ArrayData::I64(vec![self.step as i64]));
    }

    /// Restores state written by [`Adam::write`], checking names and shapes.
    pub fn read(
        &mut self,
        names: &[String],
        shapes: &[Vec<usize>],
        f: &TensorFile,
        path: &Path,
    ) -> Result<(), PolicyError> {
        for (k, name) in names.iter().enumerate() {
            self.m[k] = f.f32(&format!("adam/m/{name}"), &shapes[k], path)?.to_vec();
            self.v[k] = f.f32(&format!("adam/v/{name}"), &shapes[k], path)?.to_vec();
        }
        self.step = f.i64("adam/step", &[1], path)?[0].max(0) as u64;
        Ok(())
    }
}

/// Scales `grads` so their global L2 norm is at most `max_norm` (PyTorch's
/// `clip_grad_norm_`: factor `max_norm/(norm + 1e-6)` when below 1). Returns
/// the norm before clipping.
pub fn clip_grad_norm(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let norm = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        let c = coef as f32;
        for g in grads.iter_mut() {
            for x in g.iter_mut() {
                *x *= c;
            }
        }
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_lr_and_minimises_a_quadratic() {
        // Adam's first step is lr·sign(g) (up to ε).
        let mut adam = Adam::new(&[2], 1e-8);
        let mut p = vec![vec![1.0f32, -2.0]];
        adam.update(&mut p, &[vec![0.5, -3.0]], 0.1);
        assert!(
            (p[0][0] - 0.9).abs() < 1e-6 && (p[0][1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        // It finds the minimum of (x − 3)².
        let mut adam = Adam::new(&[1], 1e-8);
        let mut x = vec![vec![0.0f32]];
        for _ in 0..2000 {
            let g = vec![vec![2.0 * (x[0][0] - 3.0)]];
            adam.update(&mut x, &g, 0.05);
        }
        assert!((x[0][0] - 3.0).abs() < 1e-2, "{x:?}");
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let mut g = vec![vec![3.0f32], vec![4.0]];
        let n = clip_grad_norm(&mut g, 0.5);
        assert!((n - 5.0).abs() < 1e-12);
        let after = (g[0][0].powi(2) + g[1][0].powi(2)).sqrt();
        assert!((after - 0.5).abs() < 1e-5);
        let mut small = vec![vec![0.1f32]];
        clip_grad_norm(&mut small, 0.5);
        assert_eq!(small[0][0], 0.1);
    }

    #[test]
    fn a_learning_rate_scale_moves_only_its_parameter_and_by_that_factor() {
        let grads = [vec![0.5f32, -3.0], vec![2.0]];
        let run = |scales: &[f64]| {
            let mut adam = Adam::new(&[2, 1], 1e-8);
            let mut p = vec![vec![1.0f32, -2.0], vec![4.0]];
            for _ in 0..3 {
                adam.update_scaled(&mut p, &grads, 0.1, scales);
            }
            (p, adam)
        };
        let (plain, plain_adam) = run(&[]);
        let mut adam = Adam::new(&[2, 1], 1e-8);
        let mut p = vec![vec![1.0f32, -2.0], vec![4.0]];
        for _ in 0..3 {
            adam.update(&mut p, &grads, 0.1);
        }
        assert_eq!((&p, &adam), (&plain, &plain_adam), "no scales is update()");
        assert_eq!(run(&[1.0, 1.0]).0, plain, "scale 1 is bit-exact");
        let (scaled, scaled_adam) = run(&[1.0, 0.25]);
        assert_eq!(scaled[0], plain[0], "unscaled parameter unchanged");
        // Constant gradients: every step moves by lr·sign(g) (up to ε), so a
        // scale of ¼ moves a quarter as far.
        let (moved, moved_plain) = (4.0 - scaled[1][0], 4.0 - plain[1][0]);
        assert!((moved_plain - 0.3).abs() < 1e-5, "{moved_plain}");
        assert!((moved - 0.075).abs() < 1e-5, "{moved}");
        // The moments are the gradients', whatever the scale.
        assert_eq!((scaled_adam.m, scaled_adam.v), (plain_adam.m, plain_adam.v));
    }
}
