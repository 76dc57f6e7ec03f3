//! The per-token decoder `Linear → tanh/ReLU → Linear` as one fused CPU op
//! (one autograd node instead of five; see `encoder_layer.rs` for why), with
//! a vectorisable tanh.

use crate::kernels::{f32_slice, vec_of};
use crate::matmul::{add_column_sums, product, repeat_rows, Mat};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

/// The hidden activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum HeadActivation {
    Tanh,
    Relu,
}

/// tanh in f32 as a rational function of x (odd degree-13 numerator, even
/// degree-6 denominator), clamped where tanh rounds to ±1; within 5e-7
/// of the exact value (tested) and free of library calls, so loops vectorise.
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_7e-3;
    const B4: f32 = 1.185_347e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = ((((((A13 * x2 + A11) * x2 + A9) * x2 + A7) * x2 + A5) * x2 + A3) * x2 + A1) * x;
    let q = ((B6 * x2 + B4) * x2 + B2) * x2 + B0;
    p / q
}

struct DecoderHeadOp {
    act: HeadActivation,
    hidden: usize,
    out: usize,
    /// Hidden activations `[M, hidden]`, from the forward to the backward pass.
    cache: Mutex<Option<Vec<f32>>>,
}

impl DecoderHeadOp {
    /// Parameter layout: W1 `[hidden, k]`, b1, W2 `[out, hidden]`, b2.
    fn total(&self, k: usize) -> usize {
        self.hidden * k + self.hidden + self.out * self.hidden + self.out
    }

    fn hidden_layer(&self, z: &[f32], p: &[f32], m: usize, k: usize) -> Vec<f32> {
        let h = self.hidden;
        let (w1, b1) = (&p[..h * k], &p[h * k..h * k + h]);
        let mut a = repeat_rows(b1, m);
        product(
            m,
            h,
            k,
            &mut a,
            h,
            Mat::rows(z, k),
            Mat::transposed(w1, k),
            true,
        );
        match self.act {
            HeadActivation::Tanh => a.iter_mut().for_each(|v| *v = tanh_f32(*v)),
            HeadActivation::Relu => a.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
        a
    }

    fn check(&self, z: &Shape, p: usize) -> Result<(usize, usize)> {
        let (m, k) = z.dims2()?;
        if p != self.total(k) {
            candle_core::bail!(
                "decoder head: {p} parameter values, expected {}",
                self.total(k)
            );
        }
        Ok((m, k))
    }
}

impl CustomOp2 for DecoderHeadOp {
    fn name(&self) -> &'static str {
        "preco-decoder-head"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let z = f32_slice(s1, l1, "decoder input")?;
        let p = f32_slice(s2, l2, "decoder parameters")?;
        let (m, k) = self.check(l1.shape(), p.len())?;
        let (h, o) = (self.hidden, self.out);
        let hdn = self.hidden_layer(z, p, m, k);
        let w2 = &p[h * k + h..h * k + h + o * h];
        let b2 = &p[h * k + h + o * h..];
        let mut y = repeat_rows(b2, m);
        product(
            m,
            o,
            h,
            &mut y,
            o,
            Mat::rows(&hdn, h),
            Mat::transposed(w2, h),
            true,
        );
        if let Ok(mut slot) = self.cache.lock() {
            *slot = Some(hdn);
        }
        Ok((CpuStorage::F32(y), Shape::from((m, o))))
    }

    fn bwd(
        &self,
        z: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (zv, pv, gy) = (vec_of(z)?, vec_of(params)?, vec_of(grad)?);
        let (m, k) = self.check(z.shape(), pv.len())?;
        let (h, o) = (self.hidden, self.out);
        let cached = self.cache.lock().ok().and_then(|mut slot| slot.take());
        let hdn = match cached {
            Some(v) => v,
            None => self.hidden_layer(&zv, &pv, m, k),
        };
        let (o_w1, o_b1, o_w2, o_b2) = (0, h * k, h * k + h, h * k + h + o * h);
        let mut gp = vec![0.0f32; pv.len()];
        product(
            o,
            h,
            m,
            &mut gp[o_w2..o_b2],
            h,
            Mat::transposed(&gy, o),
            Mat::rows(&hdn, h),
            false,
        );
        add_column_sums(&mut gp[o_b2..], &gy);
        let mut ga = vec![0.0f32; m * h];
        product(
            m,
            h,
            o,
            &mut ga,
            h,
            Mat::rows(&gy, o),
            Mat::rows(&pv[o_w2..o_b2], h),
            false,
        );
        match self.act {
            HeadActivation::Tanh => {
                for (g, &y) in ga.iter_mut().zip(&hdn) {
                    *g *= 1.0 - y * y;
                }
            }
            HeadActivation::Relu => {
                for (g, &y) in ga.iter_mut().zip(&hdn) {
                    if y <= 0.0 {
                        *g = 0.0;
                    }
                }
            }
        }
        product(
            h,
            k,
            m,
            &mut gp[o_w1..o_b1],
            k,
            Mat::transposed(&ga, h),
            Mat::rows(&zv, k),
            false,
        );
        add_column_sums(&mut gp[o_b1..o_w2], &ga);
        let mut gz = vec![0.0f32; m * k];
        product(
            m,
            k,
            h,
            &mut gz,
            k,
            Mat::rows(&ga, h),
            Mat::rows(&pv[o_w1..o_b1], k),
            false,
        );
        let dev = z.device();
        Ok((
            Some(Tensor::from_vec(gz, z.shape(), dev)?),
            Some(Tensor::from_vec(gp, params.shape(), dev)?),
        ))
    }
}

/// `act(z·W1ᵀ + b1)·W2ᵀ + b2` on the CPU: z `[M, K]`, `params` W1 `[hidden, K]`,
/// b1, W2 `[out, hidden]`, b2 flattened and concatenated; the result is `[M, out]`.
pub(crate) fn decoder_head(
    z: &Tensor,
    params: &Tensor,
    hidden: usize,
    out: usize,
    act: HeadActivation,
) -> Result<Tensor> {
    let op = DecoderHeadOp {
        act,
        hidden,
        out,
        cache: Mutex::new(None),
    };
    z.contiguous()?.apply_op2(&params.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    /// The approximation against f64 tanh over the whole useful range:
    /// within 5e-7 absolute (under 8 f32 ulp near ±1; measured 4e-7) and odd.
    #[test]
    fn tanh_approximation_is_accurate() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let err = (f64::from(tanh_f32(x)) - f64::from(x).tanh()).abs();
            worst = worst.max(err);
            assert_eq!(tanh_f32(-x), -tanh_f32(x));
        }
        assert!(worst < 5e-7, "max error {worst}");
        assert_eq!(tanh_f32(50.0), tanh_f32(7.905_311));
        assert!((tanh_f32(50.0) - 1.0).abs() < 1e-6);
    }

    /// Values and gradients match candle's autograd on the composite head.
    #[test]
    fn fused_head_matches_composite_ops() -> Result<()> {
        let dev = Device::Cpu;
        let (m, k, h, o) = (7, 6, 5, 3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut rand_vec =
            |len: usize| -> Vec<f32> { (0..len).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
        let weights = Tensor::from_vec(rand_vec(m * o), (m, o), &dev)?;
        for act in [HeadActivation::Tanh, HeadActivation::Relu] {
            let z = Var::from_vec(rand_vec(m * k), (m, k), &dev)?;
            let total = h * k + h + o * h + o;
            let p = Var::from_vec(rand_vec(total), total, &dev)?;
            let fused = decoder_head(z.as_tensor(), p.as_tensor(), h, o, act)?;
            let pt = p.as_tensor();
            let w1 = pt.narrow(0, 0, h * k)?.reshape((h, k))?;
            let b1 = pt.narrow(0, h * k, h)?;
            let w2 = pt.narrow(0, h * k + h, o * h)?.reshape((o, h))?;
            let b2 = pt.narrow(0, h * k + h + o * h, o)?;
            let a = z.as_tensor().matmul(&w1.t()?)?.broadcast_add(&b1)?;
            let a = match act {
                HeadActivation::Tanh => a.tanh()?,
                HeadActivation::Relu => a.relu()?,
            };
            let reference = a.matmul(&w2.t()?)?.broadcast_add(&b2)?;
            let diff = |x: &Tensor, y: &Tensor| -> Result<f32> {
                (x - y)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
            };
            assert!(diff(&fused, &reference)? < 1e-5, "{act:?} forward");
            let gf = (&fused * &weights)?.sum_all()?.backward()?;
            let gr = (&reference * &weights)?.sum_all()?.backward()?;
            for v in [z.as_tensor(), p.as_tensor()] {
                let d = diff(gf.get(v).unwrap(), gr.get(v).unwrap())?;
                assert!(d < 1e-5, "{act:?} gradient differs by {d}");
            }
        }
        Ok(())
    }
}
