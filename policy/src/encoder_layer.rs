//! One pre-LN transformer encoder layer as a single fused CPU op.
//!
//! candle's autograd gives every intermediate tensor its own gradient,
//! allocated, zero-filled and accumulated one node at a time; for an encoder
//! layer (about thirty nodes) that bookkeeping cost as much as the products
//! themselves. Here the whole layer is one node: the forward pass keeps its
//! intermediates in the op, and the backward pass is written out by hand
//! (checked against finite differences by the learner's gradient test).
//!
//! The layer, with `M = B·N` token rows:
//! ```text
//! h1 = LN1(x);  [q k v] = h1·W_inᵀ + b_in
//! per sample and head: P = softmax(scale·q·kᵀ + key_bias);  o = P·v
//! x1 = x + o·W_oᵀ + b_o
//! h2 = LN2(x1); r = relu(h2·W_1ᵀ + b_1)
//! y  = x1 + r·W_2ᵀ + b_2
//! ```
//! Parameters arrive as one flat tensor in the model's order (see
//! [`LayerShape::offsets`]), so the op has three inputs: x, parameters, bias.

use crate::kernels::{f32_slice, vec_of, with_values};
use crate::matmul::{add_column_sums, add_rows, product, repeat_rows, Mat};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

/// Sizes of one encoder layer.
#[derive(Clone, Copy, Debug)]
struct LayerShape {
    d: usize,
    heads: usize,
    ff: usize,
}

/// Start of each parameter in the flat vector (the model's parameter order).
struct Offsets {
    g1: usize,
    b1: usize,
    w_in: usize,
    b_in: usize,
    w_o: usize,
    b_o: usize,
    g2: usize,
    b2: usize,
    w_1: usize,
    b_1: usize,
    w_2: usize,
    b_2: usize,
    total: usize,
}

impl LayerShape {
    fn offsets(&self) -> Offsets {
        let (d, f) = (self.d, self.ff);
        let g1 = 0;
        let b1 = g1 + d;
        let w_in = b1 + d;
        let b_in = w_in + 3 * d * d;
        let w_o = b_in + 3 * d;
        let b_o = w_o + d * d;
        let g2 = b_o + d;
        let b2 = g2 + d;
        let w_1 = b2 + d;
        let b_1 = w_1 + f * d;
        let w_2 = b_1 + f;
        let b_2 = w_2 + d * f;
        Offsets {
            g1,
            b1,
            w_in,
            b_in,
            w_o,
            b_o,
            g2,
            b2,
            w_1,
            b_1,
            w_2,
            b_2,
            total: b_2 + d,
        }
    }
}

/// Everything the backward pass needs from the forward pass.
struct Cache {
    /// LN1 output `[M, d]` and its per-row mean and 1/σ.
    h1: Vec<f32>,
    stats1: Vec<(f32, f32)>,
    /// `[M, 3d]`: q, k, v side by side.
    qkv: Vec<f32>,
    /// Attention weights `[B, H, N, N]`.
    attn: Vec<f32>,
    /// Attention output before the output projection `[M, d]`.
    o: Vec<f32>,
    /// Residual stream after attention `[M, d]`.
    x1: Vec<f32>,
    /// LN2 output and statistics.
    h2: Vec<f32>,
    stats2: Vec<(f32, f32)>,
    /// Feed-forward pre-activation `[M, ff]` and its ReLU.
    f1: Vec<f32>,
    r: Vec<f32>,
}

struct EncoderLayerOp {
    shape: LayerShape,
    eps: f32,
    /// Filled by the forward pass, taken by the backward pass.
    cache: Mutex<Option<Cache>>,
}

/// Σ a·b in 8 interleaved partial sums (then summed pairwise), so that the
/// loop vectorises; a fixed order, so results do not depend on the machine.
#[inline(always)]
fn dot8(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    for (l, (x, y)) in ar.iter().zip(br).enumerate() {
        acc[l] += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// Σ a, as [`dot8`].
#[inline(always)]
fn sum8(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = a.chunks_exact(8);
    for (l, x) in chunks.remainder().iter().enumerate() {
        acc[l] += x;
    }
    for x in chunks {
        for l in 0..8 {
            acc[l] += x[l];
        }
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// LayerNorm over rows of width `g.len()`: the output and each row's
/// (mean, 1/std). Row sums run in 8 lanes ([`sum8`]), so the loops vectorise.
fn layer_norm(x: &[f32], g: &[f32], b: &[f32], eps: f32) -> (Vec<f32>, Vec<(f32, f32)>) {
    let d = g.len();
    let mut y = vec![0.0f32; x.len()];
    let mut stats = Vec::with_capacity(x.len() / d);
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mean = sum8(xr) / d as f32;
        for (c, &v) in yr.iter_mut().zip(xr) {
            *c = v - mean;
        }
        let var = dot8(yr, yr) / d as f32;
        let rstd = 1.0 / (var + eps).sqrt();
        for ((c, &gi), &bi) in yr.iter_mut().zip(g).zip(b) {
            *c = *c * rstd * gi + bi;
        }
        stats.push((mean, rstd));
    }
    (y, stats)
}

/// LayerNorm backward: adds dL/dx to `dx`, and dL/dγ, dL/dβ to `dg`, `db`.
fn layer_norm_backward(
    x: &[f32],
    stats: &[(f32, f32)],
    g: &[f32],
    gy: &[f32],
    dx: &mut [f32],
    dg: &mut [f32],
    db: &mut [f32],
) {
    let d = g.len();
    let (mut xhat, mut t) = (vec![0.0f32; d], vec![0.0f32; d]);
    for (((xr, gr), dxr), &(mean, rstd)) in x
        .chunks_exact(d)
        .zip(gy.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
        .zip(stats)
    {
        for i in 0..d {
            xhat[i] = (xr[i] - mean) * rstd;
            t[i] = gr[i] * g[i];
        }
        let (m1, m2) = (sum8(&t) / d as f32, dot8(&t, &xhat) / d as f32);
        for i in 0..d {
            dg[i] += gr[i] * xhat[i];
            db[i] += gr[i];
            dxr[i] += rstd * (t[i] - m1 - xhat[i] * m2);
        }
    }
}

impl EncoderLayerOp {
    fn forward(&self, x: &[f32], p: &[f32], key_bias: &[f32], b: usize, n: usize) -> Cache {
        let LayerShape { d, heads, ff } = self.shape;
        let o = self.shape.offsets();
        let m = b * n;
        let dh = d / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let (h1, stats1) = layer_norm(x, &p[o.g1..o.b1], &p[o.b1..o.w_in], self.eps);
        // [q k v] = h1·W_inᵀ + b_in.
        let mut qkv = repeat_rows(&p[o.b_in..o.w_o], m);
        let w_in = Mat::transposed(&p[o.w_in..o.b_in], d);
        product(m, 3 * d, d, &mut qkv, 3 * d, Mat::rows(&h1, d), w_in, true);
        // Attention, one sample and head at a time.
        let mut attn = vec![0.0f32; b * heads * n * n];
        let mut out = vec![0.0f32; m * d];
        for s in 0..b {
            let rows = &qkv[s * n * 3 * d..(s + 1) * n * 3 * d];
            let kb = &key_bias[s * n..(s + 1) * n];
            for h in 0..heads {
                let a = &mut attn[(s * heads + h) * n * n..(s * heads + h + 1) * n * n];
                let q = Mat {
                    data: &rows[h * dh..],
                    col_stride: 1,
                    row_stride: 3 * d,
                };
                let kt = Mat {
                    data: &rows[d + h * dh..],
                    col_stride: 3 * d,
                    row_stride: 1,
                };
                product(n, n, dh, a, n, q, kt, false);
                for row in a.chunks_exact_mut(n) {
                    let mut max = f32::NEG_INFINITY;
                    for (v, &bias) in row.iter_mut().zip(kb) {
                        *v = *v * scale + bias;
                        max = max.max(*v);
                    }
                    for v in row.iter_mut() {
                        *v = (*v - max).exp();
                    }
                    let inv = 1.0 / sum8(row);
                    for v in row.iter_mut() {
                        *v *= inv;
                    }
                }
                let v = Mat {
                    data: &rows[2 * d + h * dh..],
                    col_stride: 1,
                    row_stride: 3 * d,
                };
                let dst = &mut out[s * n * d + h * dh..];
                product(n, dh, n, dst, d, Mat::rows(a, n), v, false);
            }
        }
        // x1 = x + b_o + o·W_oᵀ.
        let mut x1 = x.to_vec();
        add_rows(&mut x1, &p[o.b_o..o.g2]);
        let w_o = Mat::transposed(&p[o.w_o..o.b_o], d);
        product(m, d, d, &mut x1, d, Mat::rows(&out, d), w_o, true);
        let (h2, stats2) = layer_norm(&x1, &p[o.g2..o.b2], &p[o.b2..o.w_1], self.eps);
        let mut f1 = repeat_rows(&p[o.b_1..o.w_2], m);
        let w_1 = Mat::transposed(&p[o.w_1..o.b_1], d);
        product(m, ff, d, &mut f1, ff, Mat::rows(&h2, d), w_1, true);
        let r: Vec<f32> = f1.iter().map(|&v| v.max(0.0)).collect();
        Cache {
            h1,
            stats1,
            qkv,
            attn,
            o: out,
            x1,
            h2,
            stats2,
            f1,
            r,
        }
    }

    /// y = x1 + b_2 + r·W_2ᵀ.
    fn output(&self, c: &Cache, p: &[f32], m: usize) -> Vec<f32> {
        let LayerShape { d, ff, .. } = self.shape;
        let o = self.shape.offsets();
        let mut y = c.x1.clone();
        add_rows(&mut y, &p[o.b_2..o.total]);
        let w_2 = Mat::transposed(&p[o.w_2..o.b_2], ff);
        product(m, d, ff, &mut y, d, Mat::rows(&c.r, ff), w_2, true);
        y
    }

    /// Gradients with respect to x and the flat parameters.
    fn backward(
        &self,
        c: &Cache,
        x: &[f32],
        p: &[f32],
        gy: &[f32],
        b: usize,
        n: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let LayerShape { d, heads, ff } = self.shape;
        let o = self.shape.offsets();
        let m = b * n;
        let dh = d / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut gp = vec![0.0f32; o.total];

        // Feed-forward block: y = x1 + r·W_2ᵀ + b_2.
        product(
            d,
            ff,
            m,
            &mut gp[o.w_2..o.b_2],
            ff,
            Mat::transposed(gy, d),
            Mat::rows(&c.r, ff),
            false,
        );
        add_column_sums(&mut gp[o.b_2..o.total], gy);
        let mut gf1 = vec![0.0f32; m * ff];
        product(
            m,
            ff,
            d,
            &mut gf1,
            ff,
            Mat::rows(gy, d),
            Mat::rows(&p[o.w_2..o.b_2], ff),
            false,
        );
        for (g, &f) in gf1.iter_mut().zip(&c.f1) {
            if f <= 0.0 {
                *g = 0.0;
            }
        }
        product(
            ff,
            d,
            m,
            &mut gp[o.w_1..o.b_1],
            d,
            Mat::transposed(&gf1, ff),
            Mat::rows(&c.h2, d),
            false,
        );
        add_column_sums(&mut gp[o.b_1..o.w_2], &gf1);
        let mut gh2 = vec![0.0f32; m * d];
        product(
            m,
            d,
            ff,
            &mut gh2,
            d,
            Mat::rows(&gf1, ff),
            Mat::rows(&p[o.w_1..o.b_1], d),
            false,
        );
        let mut gx1 = gy.to_vec();
        {
            let (head, tail) = gp.split_at_mut(o.b2);
            layer_norm_backward(
                &c.x1,
                &c.stats2,
                &p[o.g2..o.b2],
                &gh2,
                &mut gx1,
                &mut head[o.g2..o.b2],
                &mut tail[..d],
            );
        }

        // Attention block: x1 = x + o·W_oᵀ + b_o.
        product(
            d,
            d,
            m,
            &mut gp[o.w_o..o.b_o],
            d,
            Mat::transposed(&gx1, d),
            Mat::rows(&c.o, d),
            false,
        );
        add_column_sums(&mut gp[o.b_o..o.g2], &gx1);
        let mut go = vec![0.0f32; m * d];
        product(
            m,
            d,
            d,
            &mut go,
            d,
            Mat::rows(&gx1, d),
            Mat::rows(&p[o.w_o..o.b_o], d),
            false,
        );
        let mut gqkv = vec![0.0f32; m * 3 * d];
        let mut ga = vec![0.0f32; n * n];
        for s in 0..b {
            let rows = &c.qkv[s * n * 3 * d..(s + 1) * n * 3 * d];
            let grows = &mut gqkv[s * n * 3 * d..(s + 1) * n * 3 * d];
            for h in 0..heads {
                let a = &c.attn[(s * heads + h) * n * n..(s * heads + h + 1) * n * n];
                let go_h = Mat {
                    data: &go[s * n * d + h * dh..],
                    col_stride: 1,
                    row_stride: d,
                };
                // dP = dO·vᵀ, dv = Pᵀ·dO.
                let vt = Mat {
                    data: &rows[2 * d + h * dh..],
                    col_stride: 3 * d,
                    row_stride: 1,
                };
                product(n, n, dh, &mut ga, n, go_h, vt, false);
                product(
                    n,
                    dh,
                    n,
                    &mut grows[2 * d + h * dh..],
                    3 * d,
                    Mat::transposed(a, n),
                    go_h,
                    false,
                );
                // Softmax backward, with the score scale folded in.
                for (gr, ar) in ga.chunks_exact_mut(n).zip(a.chunks_exact(n)) {
                    let dot = dot8(gr, ar);
                    for (g, &pv) in gr.iter_mut().zip(ar) {
                        *g = scale * pv * (*g - dot);
                    }
                }
                // dq = dS·k, dk = dSᵀ·q.
                let k = Mat {
                    data: &rows[d + h * dh..],
                    col_stride: 1,
                    row_stride: 3 * d,
                };
                let q = Mat {
                    data: &rows[h * dh..],
                    col_stride: 1,
                    row_stride: 3 * d,
                };
                product(
                    n,
                    dh,
                    n,
                    &mut grows[h * dh..],
                    3 * d,
                    Mat::rows(&ga, n),
                    k,
                    false,
                );
                product(
                    n,
                    dh,
                    n,
                    &mut grows[d + h * dh..],
                    3 * d,
                    Mat::transposed(&ga, n),
                    q,
                    false,
                );
            }
        }
        product(
            3 * d,
            d,
            m,
            &mut gp[o.w_in..o.b_in],
            d,
            Mat::transposed(&gqkv, 3 * d),
            Mat::rows(&c.h1, d),
            false,
        );
        add_column_sums(&mut gp[o.b_in..o.w_o], &gqkv);
        let mut gh1 = vec![0.0f32; m * d];
        product(
            m,
            d,
            3 * d,
            &mut gh1,
            d,
            Mat::rows(&gqkv, 3 * d),
            Mat::rows(&p[o.w_in..o.b_in], d),
            false,
        );
        let mut gx = gx1;
        {
            let (head, tail) = gp.split_at_mut(o.b1);
            layer_norm_backward(
                x,
                &c.stats1,
                &p[o.g1..o.b1],
                &gh1,
                &mut gx,
                &mut head[o.g1..o.b1],
                &mut tail[..d],
            );
        }
        (gx, gp)
    }

    fn check(&self, x: &Shape, p: usize, bias: usize) -> Result<(usize, usize)> {
        let (b, n, d) = x.dims3()?;
        let s = self.shape;
        if d != s.d || s.heads == 0 || d % s.heads != 0 {
            candle_core::bail!(
                "encoder layer: width {d} for d_model {} with {} heads",
                s.d,
                s.heads
            );
        }
        if p != s.offsets().total {
            candle_core::bail!(
                "encoder layer: {p} parameter values, expected {}",
                s.offsets().total
            );
        }
        if bias != b * n {
            candle_core::bail!("encoder layer: key bias has {bias} values for {b}×{n}");
        }
        Ok((b, n))
    }
}

impl CustomOp3 for EncoderLayerOp {
    fn name(&self) -> &'static str {
        "preco-encoder-layer"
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
        let x = f32_slice(s1, l1, "encoder layer input")?;
        let p = f32_slice(s2, l2, "encoder layer parameters")?;
        let bias = f32_slice(s3, l3, "encoder layer key bias")?;
        let (b, n) = self.check(l1.shape(), p.len(), bias.len())?;
        let cache = self.forward(x, p, bias, b, n);
        let y = self.output(&cache, p, b * n);
        if let Ok(mut slot) = self.cache.lock() {
            *slot = Some(cache);
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        key_bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gp) = with_values(x, |xv| {
            with_values(params, |pv| {
                with_values(grad, |gy| {
                    let (b, n) = self.check(x.shape(), pv.len(), key_bias.elem_count())?;
                    let cached = self.cache.lock().ok().and_then(|mut slot| slot.take());
                    let cache = match cached {
                        Some(c) => c,
                        // Only if backward runs twice on one graph: recompute.
                        None => self.forward(xv, pv, &vec_of(key_bias)?, b, n),
                    };
                    Ok(self.backward(&cache, xv, pv, gy, b, n))
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, x.shape(), dev)?),
            Some(Tensor::from_vec(gp, params.shape(), dev)?),
            None,
        ))
    }
}

/// One fused pre-LN encoder layer on the CPU: x `[B, N, d]`, `params` the
/// layer's parameters flattened and concatenated in the model's order (LN1
/// γ, β; packed q/k/v weight `[3d, d]` and bias; output projection weight
/// and bias; LN2 γ, β; feed-forward weights and biases), `key_bias` `B·N`
/// additive key biases.
pub(crate) fn encoder_layer(
    x: &Tensor,
    params: &Tensor,
    key_bias: &Tensor,
    heads: usize,
    ff: usize,
    eps: f64,
) -> Result<Tensor> {
    let d = x.dim(2)?;
    let op = EncoderLayerOp {
        shape: LayerShape { d, heads, ff },
        eps: eps as f32,
        cache: Mutex::new(None),
    };
    x.contiguous()?
        .apply_op3(&params.contiguous()?, &key_bias.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};
    use rand::{Rng, SeedableRng};

    /// The same layer from candle's own primitive ops (autograd gradients).
    fn composite(x: &Tensor, p: &Tensor, bias: &Tensor, s: LayerShape) -> Result<Tensor> {
        let o = s.offsets();
        let (b, n, d) = x.dims3()?;
        let (h, dh) = (s.heads, s.d / s.heads);
        let part = |a: usize, z: usize| p.narrow(0, a, z - a);
        let mat = |a: usize, z: usize, rows: usize| part(a, z)?.reshape((rows, (z - a) / rows));
        let ln = |x: &Tensor, g: &Tensor, bb: &Tensor| -> Result<Tensor> {
            let mean = x.mean_keepdim(D::Minus1)?;
            let xc = x.broadcast_sub(&mean)?;
            let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
            xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?
                .broadcast_mul(g)?
                .broadcast_add(bb)
        };
        let lin =
            |x: &Tensor, w: Tensor, bb: Tensor| x.broadcast_matmul(&w.t()?)?.broadcast_add(&bb);
        let h1 = ln(x, &part(o.g1, o.b1)?, &part(o.b1, o.w_in)?)?;
        let qkv = lin(&h1, mat(o.w_in, o.b_in, 3 * d)?, part(o.b_in, o.w_o)?)?;
        let heads = |i: usize| -> Result<Tensor> {
            qkv.narrow(2, i * d, d)?
                .reshape((b, n, h, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (heads(0)?, heads(1)?, heads(2)?);
        let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?
            .broadcast_add(&bias.reshape((b, 1, 1, n))?)?;
        let a = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let att = a.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))?;
        let x1 = (x + lin(&att, mat(o.w_o, o.b_o, d)?, part(o.b_o, o.g2)?)?)?;
        let h2 = ln(&x1, &part(o.g2, o.b2)?, &part(o.b2, o.w_1)?)?;
        let r = lin(&h2, mat(o.w_1, o.b_1, s.ff)?, part(o.b_1, o.w_2)?)?.relu()?;
        x1 + lin(&r, mat(o.w_2, o.b_2, d)?, part(o.b_2, o.total)?)?
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b) = (vec_of(a).unwrap(), vec_of(b).unwrap());
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// Forward values and gradients (x and every parameter) of the fused op
    /// agree with candle's autograd on the composite layer, with two heads
    /// and a padded key. Tolerance: f32 sums in a different order, ~1e-5.
    #[test]
    fn fused_layer_matches_composite_ops() -> Result<()> {
        let dev = Device::Cpu;
        let s = LayerShape {
            d: 8,
            heads: 2,
            ff: 12,
        };
        let (b, n) = (3, 5);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut rand_vec = |len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| rng.gen_range(-1.0f32..1.0) * scale)
                .collect()
        };
        let x = Var::from_vec(rand_vec(b * n * s.d, 1.0), (b, n, s.d), &dev)?;
        let mut pv = rand_vec(s.offsets().total, 0.5);
        for i in 0..s.d {
            pv[s.offsets().g1 + i] += 1.0;
            pv[s.offsets().g2 + i] += 1.0;
        }
        let p = Var::from_vec(pv, s.offsets().total, &dev)?;
        let mut bias = vec![0.0f32; b * n];
        bias[n + 2] = -1.0e9;
        bias[2 * n + 4] = -1.0e9;
        let bias = Tensor::from_vec(bias, (b, n), &dev)?;
        let weights = Tensor::from_vec(rand_vec(b * n * s.d, 1.0), (b, n, s.d), &dev)?;

        let fused = encoder_layer(x.as_tensor(), p.as_tensor(), &bias, s.heads, s.ff, 1e-5)?;
        let reference = composite(x.as_tensor(), p.as_tensor(), &bias, s)?;
        assert!(max_diff(&fused, &reference) < 1e-5, "forward differs");

        let gf = (&fused * &weights)?.sum_all()?.backward()?;
        let gr = (&reference * &weights)?.sum_all()?.backward()?;
        for (name, v) in [("x", x.as_tensor()), ("params", p.as_tensor())] {
            let (a, c) = (gf.get(v).unwrap(), gr.get(v).unwrap());
            let diff = max_diff(a, c);
            assert!(diff < 2e-5, "gradient of {name} differs by {diff}");
        }
        Ok(())
    }
}
