//! The GA's controller: ikostrikov's `MLPBase` actor and critic (two
//! separate 2×64 tanh towers) with a `DiagGaussian` head whose log-std is a
//! learned state-independent vector (D29).

use crate::GaError;
use candle_core::{DType, Device, Tensor, Var, D};
use rand::Rng;

/// ln √(2π).
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// A standard normal draw (Box–Muller on two uniforms; deterministic given
/// the generator).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    loop {
        let u1: f64 = rng.gen();
        if u1 > 0.0 {
            let u2: f64 = rng.gen();
            return (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        }
    }
}

/// PyTorch's `nn.init.orthogonal_` for a `rows × cols` weight (rows = output
/// features), row-major: a Gaussian matrix (transposed when it is wide), its
/// QR factor Q with the signs that make R's diagonal positive, times `gain`.
/// Gram–Schmidt yields exactly that sign convention.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut impl Rng) -> Vec<f64> {
    let (m, n) = if rows < cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    // a[i][j], m × n (m ≥ n), drawn row-major like torch's `normal_`.
    let mut a: Vec<f64> = (0..m * n).map(|_| standard_normal(rng)).collect();
    if rows < cols {
        // The draw fills the rows × cols tensor; transposing gives m × n.
        let drawn = a.clone();
        for i in 0..rows {
            for j in 0..cols {
                a[j * n + i] = drawn[i * cols + j];
            }
        }
    }
    // Modified Gram–Schmidt over the n columns.
    for j in 0..n {
        for k in 0..j {
            let dot: f64 = (0..m).map(|i| a[i * n + j] * a[i * n + k]).sum();
            for i in 0..m {
                a[i * n + j] -= dot * a[i * n + k];
            }
        }
        let norm = (0..m).map(|i| a[i * n + j].powi(2)).sum::<f64>().sqrt();
        for i in 0..m {
            a[i * n + j] /= norm;
        }
    }
    let mut out = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            out[i * cols + j] = gain
                * if rows < cols {
                    a[j * n + i]
                } else {
                    a[i * n + j]
                };
        }
    }
    out
}

/// Parameter names, in storage order.
pub const PARAM_NAMES: [&str; 13] = [
    "actor/0/weight",
    "actor/0/bias",
    "actor/1/weight",
    "actor/1/bias",
    "dist/mean/weight",
    "dist/mean/bias",
    "dist/logstd",
    "critic/0/weight",
    "critic/0/bias",
    "critic/1/weight",
    "critic/1/bias",
    "critic/out/weight",
    "critic/out/bias",
];

/// Actor-critic MLP. Weights are stored `[in, out]` (so a layer is
/// `x·W + b`); the values are PyTorch's `[out, in]` weights transposed.
#[derive(Debug)]
pub struct Mlp {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width (actuators).
    pub act_dim: usize,
    /// Hidden width.
    pub hidden: usize,
    vars: Vec<Var>,
}

/// Forward-pass outputs for a batch.
pub struct Outputs {
    /// Action means `[B, act]`.
    pub mean: Tensor,
    /// Values `[B]`.
    pub value: Tensor,
}

impl Mlp {
    /// ikostrikov's initialisation: orthogonal weights, zero biases; gain
    /// √2 for the hidden layers and the critic's output (`MLPBase` applies
    /// its `init_` to `critic_linear` too), gain 1 for the Gaussian mean
    /// (`DiagGaussian` uses `orthogonal_`'s default gain), log-std 0 (σ = 1).
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, rng: &mut impl Rng) -> Mlp {
        let s2 = std::f64::consts::SQRT_2;
        let layer = |rng: &mut _, inp: usize, out: usize, gain: f64| {
            let w = orthogonal(out, inp, gain, rng);
            let mut t = vec![0f32; inp * out];
            for o in 0..out {
                for i in 0..inp {
                    t[i * out + o] = w[o * inp + i] as f32;
                }
            }
            (t, vec![0f32; out])
        };
        // Construction order as in the reference: actor, critic, critic
        // head (all inside `MLPBase`), then the distribution's mean.
        let (a0w, a0b) = layer(&mut *rng, obs_dim, hidden, s2);
        let (a1w, a1b) = layer(&mut *rng, hidden, hidden, s2);
        let (c0w, c0b) = layer(&mut *rng, obs_dim, hidden, s2);
        let (c1w, c1b) = layer(&mut *rng, hidden, hidden, s2);
        let (vw, vb) = layer(&mut *rng, hidden, 1, s2);
        let (mw, mb) = layer(&mut *rng, hidden, act_dim, 1.0);
        let params = vec![
            a0w,
            a0b,
            a1w,
            a1b,
            mw,
            mb,
            vec![0f32; act_dim],
            c0w,
            c0b,
            c1w,
            c1b,
            vw,
            vb,
        ];
        let mut m = Mlp {
            obs_dim,
            act_dim,
            hidden,
            vars: Vec::new(),
        };
        m.vars = m
            .shapes()
            .iter()
            .zip(params)
            .map(|(s, p)| {
                Var::from_tensor(&Tensor::from_vec(p, s.as_slice(), &Device::Cpu).expect("shape"))
                    .expect("var")
            })
            .collect();
        m
    }

    /// Shapes of the parameters, in [`PARAM_NAMES`] order.
    pub fn shapes(&self) -> Vec<Vec<usize>> {
        let (o, a, h) = (self.obs_dim, self.act_dim, self.hidden);
        vec![
            vec![o, h],
            vec![h],
            vec![h, h],
            vec![h],
            vec![h, a],
            vec![a],
            vec![a],
            vec![o, h],
            vec![h],
            vec![h, h],
            vec![h],
            vec![h, 1],
            vec![1],
        ]
    }

    /// The parameter variables.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// Parameter values as plain vectors.
    pub fn params(&self) -> Result<Vec<Vec<f32>>, GaError> {
        self.vars
            .iter()
            .map(|v| Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?))
            .collect()
    }

    /// Replaces every parameter's values.
    pub fn set_params(&self, params: &[Vec<f32>]) -> Result<(), GaError> {
        for ((v, p), s) in self.vars.iter().zip(params).zip(self.shapes()) {
            v.set(&Tensor::from_vec(p.clone(), s.as_slice(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    fn linear(&self, x: &Tensor, w: usize) -> Result<Tensor, GaError> {
        Ok(x.matmul(self.vars[w].as_tensor())?
            .broadcast_add(self.vars[w + 1].as_tensor())?)
    }

    /// Means and values for observations `[B, obs]` (f32).
    pub fn forward(&self, obs: &Tensor) -> Result<Outputs, GaError> {
        let a = self.linear(obs, 0)?.tanh()?;
        let a = self.linear(&a, 2)?.tanh()?;
        let mean = self.linear(&a, 4)?;
        let c = self.linear(obs, 7)?.tanh()?;
        let c = self.linear(&c, 9)?.tanh()?;
        let value = self.linear(&c, 11)?.squeeze(1)?;
        Ok(Outputs { mean, value })
    }

    /// The log-std vector `[act]`.
    pub fn logstd(&self) -> &Tensor {
        self.vars[6].as_tensor()
    }

    /// Summed Gaussian log-density of `actions` `[B, act]` under `mean`
    /// and the log-std: `[B]`.
    pub fn log_prob(&self, actions: &Tensor, mean: &Tensor) -> Result<Tensor, GaError> {
        let logstd = self.logstd();
        let z = actions.sub(mean)?.broadcast_div(&logstd.exp()?)?;
        let per = (z.sqr()? * -0.5)?
            .broadcast_sub(logstd)?
            .affine(1.0, -LN_SQRT_2PI)?;
        Ok(per.sum(D::Minus1)?)
    }

    /// Entropy of the Gaussian (the same for every state): a scalar.
    pub fn entropy(&self) -> Result<Tensor, GaError> {
        Ok(self.logstd().affine(1.0, 0.5 + LN_SQRT_2PI)?.sum_all()?)
    }

    /// A `[rows, cols]` f32 tensor.
    pub fn tensor(data: Vec<f32>, rows: usize, cols: usize) -> Result<Tensor, GaError> {
        Ok(Tensor::from_vec(data, (rows, cols), &Device::Cpu)?.to_dtype(DType::F32)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    #[test]
    fn orthogonal_weights_have_orthonormal_rows_or_columns_times_the_gain() {
        let mut rng = StdRng::seed_from_u64(1);
        for (rows, cols) in [(64, 10), (10, 64), (64, 64), (1, 64)] {
            let w = orthogonal(rows, cols, 2.0, &mut rng);
            // The short side is orthonormal (·gain²).
            let (short, long) = (rows.min(cols), rows.max(cols));
            for a in 0..short {
                for b in 0..short {
                    let dot: f64 = (0..long)
                        .map(|k| {
                            let at = |s: usize| {
                                if rows <= cols {
                                    w[s * cols + k]
                                } else {
                                    w[k * cols + s]
                                }
                            };
                            at(a) * at(b)
                        })
                        .sum();
                    let want = if a == b { 4.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-9, "{rows}x{cols} {a},{b}: {dot}");
                }
            }
        }
    }

    #[test]
    fn the_gaussian_log_density_and_entropy_match_the_closed_form() {
        let mut rng = StdRng::seed_from_u64(2);
        let m = Mlp::new(3, 2, 8, &mut rng);
        let mean = Mlp::tensor(vec![0.0, 1.0], 1, 2).unwrap();
        let act = Mlp::tensor(vec![1.0, 1.0], 1, 2).unwrap();
        let lp = m.log_prob(&act, &mean).unwrap().to_vec1::<f32>().unwrap()[0] as f64;
        // σ = 1: −½·1 − 2·ln√(2π).
        assert!((lp - (-0.5 - 2.0 * LN_SQRT_2PI)).abs() < 1e-6, "{lp}");
        let h = m.entropy().unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((h - 2.0 * (0.5 + LN_SQRT_2PI)).abs() < 1e-6, "{h}");
        // Zero biases, mean head of gain 1, critic head of gain √2.
        let p = m.params().unwrap();
        assert!(p[1].iter().all(|&b| b == 0.0) && p[12] == vec![0.0]);
        let out_norm: f32 = p[11].iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!(
            (out_norm - std::f32::consts::SQRT_2).abs() < 1e-5,
            "{out_norm}"
        );
    }
}
