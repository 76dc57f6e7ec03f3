//! The per-token decoders `Linear → tanh/ReLU → Linear` as one fused CPU op
//! (see `encoder_layer.rs` for why): every head of a forward pass that reads
//! one encoder output (the design and control heads on their rows, or the
//! value head) in one autograd node, with the decoder input `[encoder out,
//! task vector, raw token]` assembled inside instead of by a row split and a
//! concatenation in the graph, whose backward passes allocate, zero and add
//! full-size gradients. Also a vectorisable tanh.

use crate::kernels::{f32_slice, vec_of};
use crate::matmul::{add_column_sums, product, repeat_rows, Mat};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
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

/// One decoder head on a block of consecutive rows of the encoder output.
#[derive(Clone, Copy, Debug)]
pub(crate) struct HeadRows {
    /// First (sample · cell) row of the block.
    pub start: usize,
    /// Rows in the block.
    pub rows: usize,
    pub hidden: usize,
    pub out: usize,
    pub act: HeadActivation,
}

impl HeadRows {
    /// Parameter count of the head: W1 `[hidden, k]`, b1, W2 `[out, hidden]`, b2.
    fn params(&self, k: usize) -> usize {
        self.hidden * k + self.hidden + self.out * self.hidden + self.out
    }
}

/// What the forward pass keeps for the backward one, per block: the decoder
/// input `z` and the hidden activations.
type Saved = Vec<(Vec<f32>, Vec<f32>)>;

struct DecoderHeadsOp {
    blocks: Vec<HeadRows>,
    cache: Mutex<Option<Saved>>,
}

impl DecoderHeadsOp {
    /// Checks the shapes; returns (encoder width d, context width c).
    fn check(&self, enc: &Shape, params: usize, ctx: &Shape) -> Result<(usize, usize)> {
        // The encoder output may keep its [samples, cells, d] shape.
        let d = enc.dims().last().copied().unwrap_or(0);
        let m = enc.elem_count() / d.max(1);
        let (mc, c) = ctx.dims2()?;
        let k = d + c;
        let total: usize = self.blocks.iter().map(|b| b.params(k)).sum();
        let fits = self.blocks.iter().all(|b| b.start + b.rows <= m);
        if mc != m || params != total || !fits {
            candle_core::bail!(
                "decoder heads: encoder {enc:?}, context {ctx:?}, {params} parameter values \
                 (expected {total}) do not fit the row blocks"
            );
        }
        Ok((d, c))
    }

    /// The block's decoder input `[encoder out | context]`, its rows, and
    /// the hidden activations.
    fn hidden_layer(
        b: &HeadRows,
        enc: &[f32],
        ctx: &[f32],
        p: &[f32],
        d: usize,
        c: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let (k, h, m) = (d + c, b.hidden, b.rows);
        let mut z = Vec::with_capacity(m * k);
        for r in b.start..b.start + m {
            z.extend_from_slice(&enc[r * d..(r + 1) * d]);
            z.extend_from_slice(&ctx[r * c..(r + 1) * c]);
        }
        let (w1, b1) = (&p[..h * k], &p[h * k..h * k + h]);
        let mut a = repeat_rows(b1, m);
        product(
            m,
            h,
            k,
            &mut a,
            h,
            Mat::rows(&z, k),
            Mat::transposed(w1, k),
            true,
        );
        match b.act {
            HeadActivation::Tanh => a.iter_mut().for_each(|v| *v = tanh_f32(*v)),
            HeadActivation::Relu => a.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
        (z, a)
    }
}

impl CustomOp3 for DecoderHeadsOp {
    fn name(&self) -> &'static str {
        "preco-decoder-heads"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let enc = f32_slice(s1, l1, "decoder encoder output")?;
        let p = f32_slice(s2, l2, "decoder parameters")?;
        let ctx = f32_slice(s3, l3, "decoder context")?;
        let (d, c) = self.check(l1.shape(), p.len(), l3.shape())?;
        let k = d + c;
        let mut y = Vec::with_capacity(self.blocks.iter().map(|b| b.rows * b.out).sum());
        let mut saved = Vec::with_capacity(self.blocks.len());
        let mut offset = 0;
        for b in &self.blocks {
            let pb = &p[offset..offset + b.params(k)];
            offset += b.params(k);
            let (h, o) = (b.hidden, b.out);
            let (z, hdn) = Self::hidden_layer(b, enc, ctx, pb, d, c);
            let (w2, b2) = (&pb[h * k + h..h * k + h + o * h], &pb[h * k + h + o * h..]);
            let mut yb = repeat_rows(b2, b.rows);
            product(
                b.rows,
                o,
                h,
                &mut yb,
                o,
                Mat::rows(&hdn, h),
                Mat::transposed(w2, h),
                true,
            );
            y.extend_from_slice(&yb);
            saved.push((z, hdn));
        }
        if let Ok(mut slot) = self.cache.lock() {
            *slot = Some(saved);
        }
        let len = y.len();
        Ok((CpuStorage::F32(y), Shape::from(len)))
    }

    fn bwd(
        &self,
        enc: &Tensor,
        params: &Tensor,
        ctx: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (pv, gy) = (vec_of(params)?, vec_of(grad)?);
        let (d, c) = self.check(enc.shape(), pv.len(), ctx.shape())?;
        let k = d + c;
        let saved = match self.cache.lock().ok().and_then(|mut slot| slot.take()) {
            Some(s) => s,
            None => {
                let (ev, cv) = (vec_of(enc)?, vec_of(ctx)?);
                let mut offset = 0;
                self.blocks
                    .iter()
                    .map(|b| {
                        let pb = &pv[offset..offset + b.params(k)];
                        offset += b.params(k);
                        Self::hidden_layer(b, &ev, &cv, pb, d, c)
                    })
                    .collect()
            }
        };
        let mut g_enc = vec![0.0f32; enc.elem_count()];
        let mut gp = vec![0.0f32; pv.len()];
        // The context is an input (task vector, raw tokens) unless a task
        // encoder made it (decisions D49): only then its gradient is formed.
        let mut g_ctx = ctx.track_op().then(|| vec![0.0f32; ctx.elem_count()]);
        let (mut p_off, mut y_off) = (0, 0);
        for (b, (z, hdn)) in self.blocks.iter().zip(&saved) {
            let (m, h, o) = (b.rows, b.hidden, b.out);
            let pb = &pv[p_off..p_off + b.params(k)];
            let gpb = &mut gp[p_off..p_off + b.params(k)];
            p_off += b.params(k);
            let gyb = &gy[y_off..y_off + m * o];
            y_off += m * o;
            let (o_w1, o_b1, o_w2, o_b2) = (0, h * k, h * k + h, h * k + h + o * h);
            product(
                o,
                h,
                m,
                &mut gpb[o_w2..o_b2],
                h,
                Mat::transposed(gyb, o),
                Mat::rows(hdn, h),
                false,
            );
            add_column_sums(&mut gpb[o_b2..], gyb);
            let mut ga = vec![0.0f32; m * h];
            product(
                m,
                h,
                o,
                &mut ga,
                h,
                Mat::rows(gyb, o),
                Mat::rows(&pb[o_w2..o_b2], h),
                false,
            );
            match b.act {
                HeadActivation::Tanh => {
                    for (g, &y) in ga.iter_mut().zip(hdn) {
                        *g *= 1.0 - y * y;
                    }
                }
                HeadActivation::Relu => {
                    for (g, &y) in ga.iter_mut().zip(hdn) {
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
                &mut gpb[o_w1..o_b1],
                k,
                Mat::transposed(&ga, h),
                Mat::rows(z, k),
                false,
            );
            add_column_sums(&mut gpb[o_b1..o_w2], &ga);
            if let Some(g_ctx) = g_ctx.as_mut() {
                product(
                    m,
                    c,
                    h,
                    &mut g_ctx[b.start * c..(b.start + m) * c],
                    c,
                    Mat::rows(&ga, h),
                    Mat {
                        data: &pb[o_w1 + d..o_b1],
                        col_stride: 1,
                        row_stride: k,
                    },
                    true,
                );
            }
            product(
                m,
                d,
                h,
                &mut g_enc[b.start * d..(b.start + m) * d],
                d,
                Mat::rows(&ga, h),
                Mat {
                    data: &pb[o_w1..o_b1],
                    col_stride: 1,
                    row_stride: k,
                },
                true,
            );
        }
        let dev = enc.device();
        Ok((
            Some(Tensor::from_vec(g_enc, enc.shape(), dev)?),
            Some(Tensor::from_vec(gp, params.shape(), dev)?),
            g_ctx
                .map(|g| Tensor::from_vec(g, ctx.shape(), dev))
                .transpose()?,
        ))
    }
}

/// Decoder heads `act(z·W1ᵀ + b1)·W2ᵀ + b2` on the CPU, each on its block of
/// rows, with `z = [enc | ctx]` built inside (one autograd node for all of
/// them; no concatenation or row split in the graph): `enc` `[M, d]` (the
/// encoder output), `ctx` `[M, c]` (with a gradient only where it tracks
/// one: a task vector through a task encoder),
/// `params` each block's W1 `[hidden, d + c]`, b1, W2 `[out, hidden]`, b2
/// flattened and concatenated in block order. The result is flat: each
/// block's `[rows, out]` in block order.
pub(crate) fn decoder_heads(
    enc: &Tensor,
    params: &Tensor,
    ctx: &Tensor,
    blocks: Vec<HeadRows>,
) -> Result<Tensor> {
    let op = DecoderHeadsOp {
        blocks,
        cache: Mutex::new(None),
    };
    enc.contiguous()?
        .apply_op3(&params.contiguous()?, &ctx.contiguous()?, op)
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

    /// Values and gradients match candle's autograd on the composite heads
    /// (row split, concatenation with the context, two linear layers), for
    /// two blocks with different heads, activations and widths, and rows
    /// that no head reads (their gradient is 0); the context's gradient too
    /// when it tracks one.
    #[test]
    fn fused_heads_match_composite_ops() -> Result<()> {
        let dev = Device::Cpu;
        let (m, d, c) = (11, 6, 4);
        let k = d + c;
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut rand_vec =
            |len: usize| -> Vec<f32> { (0..len).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
        let blocks = vec![
            HeadRows {
                start: 0,
                rows: 4,
                hidden: 5,
                out: 3,
                act: HeadActivation::Tanh,
            },
            HeadRows {
                start: 5,
                rows: 6,
                hidden: 7,
                out: 1,
                act: HeadActivation::Relu,
            },
        ];
        let enc = Var::from_vec(rand_vec(m * d), (m, d), &dev)?;
        let ctx = Var::from_vec(rand_vec(m * c), (m, c), &dev)?;
        let ctx = ctx.as_tensor();
        let total: usize = blocks.iter().map(|b| b.params(k)).sum();
        let p = Var::from_vec(rand_vec(total), total, &dev)?;
        let fused = decoder_heads(enc.as_tensor(), p.as_tensor(), ctx, blocks.clone())?;
        let pt = p.as_tensor();
        let mut outs = Vec::new();
        let mut off = 0;
        for b in &blocks {
            let (h, o) = (b.hidden, b.out);
            let piece = |at: usize, len: usize| pt.narrow(0, off + at, len);
            let w1 = piece(0, h * k)?.reshape((h, k))?;
            let b1 = piece(h * k, h)?;
            let w2 = piece(h * k + h, o * h)?.reshape((o, h))?;
            let b2 = piece(h * k + h + o * h, o)?;
            off += b.params(k);
            let z = Tensor::cat(
                &[
                    enc.as_tensor().narrow(0, b.start, b.rows)?,
                    ctx.narrow(0, b.start, b.rows)?,
                ],
                1,
            )?;
            let a = z.matmul(&w1.t()?)?.broadcast_add(&b1)?;
            let a = match b.act {
                HeadActivation::Tanh => a.tanh()?,
                HeadActivation::Relu => a.relu()?,
            };
            outs.push(a.matmul(&w2.t()?)?.broadcast_add(&b2)?.flatten_all()?);
        }
        let reference = Tensor::cat(&outs, 0)?;
        let diff = |x: &Tensor, y: &Tensor| -> Result<f32> {
            (x - y)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
        };
        assert_eq!(fused.dims(), reference.dims());
        assert!(diff(&fused, &reference)? < 1e-5, "forward");
        let weights = Tensor::from_vec(rand_vec(fused.elem_count()), fused.dims(), &dev)?;
        let gf = (&fused * &weights)?.sum_all()?.backward()?;
        let gr = (&reference * &weights)?.sum_all()?.backward()?;
        for v in [enc.as_tensor(), p.as_tensor(), ctx] {
            let d = diff(gf.get(v).unwrap(), gr.get(v).unwrap())?;
            assert!(d < 1e-5, "gradient differs by {d}");
        }
        // A context that tracks no gradient gets none formed.
        let plain = ctx.detach();
        let fused = decoder_heads(enc.as_tensor(), p.as_tensor(), &plain, blocks.clone())?;
        let g = (&fused * &weights)?.sum_all()?.backward()?;
        assert!(g.get(&plain).is_none());
        // Row 4 is in no block.
        let g_enc = gf.get(enc.as_tensor()).unwrap().to_vec2::<f32>()?;
        assert!(g_enc[4].iter().all(|&g| g == 0.0));
        assert!(g_enc[3].iter().any(|&g| g != 0.0));
        Ok(())
    }
}
