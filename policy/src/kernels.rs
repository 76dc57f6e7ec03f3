//! Fused CPU kernels outside the encoder layers and decoder heads (which are
//! fused whole, `encoder_layer.rs`, `decoder_head.rs`), as candle custom ops
//! with hand-written backward passes: the linear layer (product and bias in
//! one node), row-broadcast addition, and the token embedding with its
//! scale and position embedding in one node; plus the
//! composite LayerNorm and masked softmax that the encoder uses on other
//! devices. candle composes these from many small broadcast operations, each
//! allocating and walking strided indices. On other devices the composite
//! candle versions run instead (same maths).

use crate::matmul::{add_column_sums, add_rows, product, repeat_rows, Mat};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor, D};

pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{what}: only f32 is supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

pub(crate) fn vec_of(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Runs `f` on `t`'s values, borrowed from its CPU storage where `t` is
/// contiguous (a copy otherwise): a backward pass reads its inputs and the
/// incoming gradient without copying them.
pub(crate) fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(s), Some(_)) = (&*storage, layout.contiguous_offsets()) {
            return f(f32_slice(s, layout, "tensor")?);
        }
    }
    f(&vec_of(t)?)
}

/// `x + r` where `r` repeats along `x`'s flat storage (`x.len % r.len == 0`):
/// a bias over rows, or a position embedding over samples.
struct AddRepeated;

impl CustomOp2 for AddRepeated {
    fn name(&self) -> &'static str {
        "preco-add-repeated"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "add x")?;
        let r = f32_slice(s2, l2, "add repeated")?;
        if r.is_empty() || !x.len().is_multiple_of(r.len()) {
            candle_core::bail!("add repeated: {} values do not tile {}", r.len(), x.len());
        }
        let mut y = x.to_vec();
        add_rows(&mut y, r);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        r: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let go = vec_of(grad)?;
        let n = r.elem_count();
        let mut dr = vec![0.0f32; n];
        add_column_sums(&mut dr, &go);
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(dr, r.shape(), r.device())?),
        ))
    }
}

/// The token embedding `(x·Wᵀ + b)·scale + position` (position repeated
/// over samples) as one node: x `[M, F]` (input, no gradient), params W
/// `[d, F]`, b `[d]`, position `[N, d]` flattened and concatenated. The
/// same f32 operations in the same order as the linear layer, the scale and
/// the row-broadcast addition it replaces, without the input gradient they
/// computed and dropped.
struct Embed {
    d: usize,
    scale: f64,
}

impl Embed {
    /// (rows M, features F, position values) of the inputs, checked.
    fn check(&self, x: &Shape, params: usize) -> Result<(usize, usize, usize)> {
        let (m, f) = x.dims2()?;
        let pos = params.saturating_sub(self.d * f + self.d);
        if pos == 0 || !pos.is_multiple_of(self.d) || !(m * self.d).is_multiple_of(pos) {
            candle_core::bail!(
                "embedding: input {x:?} and {params} parameter values do not fit width {}",
                self.d
            );
        }
        Ok((m, f, pos))
    }
}

impl CustomOp2 for Embed {
    fn name(&self) -> &'static str {
        "preco-embed"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "embedding input")?;
        let p = f32_slice(s2, l2, "embedding parameters")?;
        let (m, f, _) = self.check(l1.shape(), p.len())?;
        let d = self.d;
        let (w, b, pos) = (&p[..d * f], &p[d * f..d * f + d], &p[d * f + d..]);
        let mut y = repeat_rows(b, m);
        product(
            m,
            d,
            f,
            &mut y,
            d,
            Mat::rows(x, f),
            Mat::transposed(w, f),
            true,
        );
        let scale = self.scale as f32;
        y.iter_mut().for_each(|v| *v = *v * scale + 0.0);
        add_rows(&mut y, pos);
        let n = pos.len() / d;
        Ok((CpuStorage::F32(y), Shape::from((m / n, n, d))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (m, f, pos) = self.check(x.shape(), params.elem_count())?;
        let d = self.d;
        let mut gp = vec![0.0f32; d * f + d + pos];
        let scale = self.scale as f32;
        let g: Vec<f32> = with_values(grad, |g| {
            add_column_sums(&mut gp[d * f + d..], g);
            Ok(g.iter().map(|v| v * scale + 0.0).collect())
        })?;
        with_values(x, |xv| {
            product(
                d,
                f,
                m,
                &mut gp[..d * f],
                f,
                Mat::transposed(&g, d),
                Mat::rows(xv, f),
                false,
            );
            Ok(())
        })?;
        add_column_sums(&mut gp[d * f..d * f + d], &g);
        Ok((
            None,
            Some(Tensor::from_vec(gp, params.shape(), params.device())?),
        ))
    }
}

/// `(x·wᵀ + b)·scale + position` on the CPU (one node; `params` = w `[d,
/// F]`, b `[d]`, position `[N, d]` flattened and concatenated): x `[M, F]`
/// with M a multiple of N; the result is `[M / N, N, d]`.
pub fn embed(x: &Tensor, params: &Tensor, d: usize, scale: f64) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&params.contiguous()?, Embed { d, scale })
}

/// LayerNorm over the last dimension with weight and bias (composite ops; on
/// the CPU the encoder layer is fused instead, `encoder_layer.rs`).
pub fn layer_norm(x: &Tensor, g: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let y = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    y.broadcast_mul(g)?.broadcast_add(b)
}

/// `y = x·wᵀ + b`: x `[M, K]`, w `[N, K]` (PyTorch's layout), b `[N]`.
///
/// One graph node instead of three (transpose, product, bias), so the
/// backward pass allocates, zero-fills and accumulates one gradient per
/// input instead of one per intermediate.
struct Linear;

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "preco-linear"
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
        let x = f32_slice(s1, l1, "linear input")?;
        let w = f32_slice(s2, l2, "linear weight")?;
        let b = f32_slice(s3, l3, "linear bias")?;
        let (m, k) = l1.shape().dims2()?;
        let (n, kw) = l2.shape().dims2()?;
        if kw != k || b.len() != n {
            candle_core::bail!(
                "linear: input {:?}, weight {:?}, bias {:?} do not fit",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let mut y = repeat_rows(b, m);
        // y += x · wᵀ, w read transposed in place.
        let xm = Mat::rows(x, k);
        let wt = Mat::transposed(w, k);
        product(m, n, k, &mut y, n, xm, wt, true);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (m, n) = grad.dims2()?;
        let k = x.dim(1)?;
        let grad = grad.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (g, xv, wv) = match (&*gs, &*xs, &*ws) {
            (Storage::Cpu(g), Storage::Cpu(xv), Storage::Cpu(wv)) => (
                f32_slice(g, gl, "linear gradient")?,
                f32_slice(xv, xl, "linear input")?,
                f32_slice(wv, wl, "linear weight")?,
            ),
            _ => candle_core::bail!("linear: CPU tensors expected"),
        };
        // dx = g · w, dw = gᵀ · x (g read transposed in place), db = Σ rows of g.
        let mut dx = vec![0.0f32; m * k];
        product(
            m,
            k,
            n,
            &mut dx,
            k,
            Mat::rows(g, n),
            Mat::rows(wv, k),
            false,
        );
        let mut dw = vec![0.0f32; n * k];
        let gt = Mat::transposed(g, n);
        product(n, k, m, &mut dw, k, gt, Mat::rows(xv, k), false);
        let mut db = vec![0.0f32; n];
        add_column_sums(&mut db, g);
        let dev = x.device();
        let dx = Tensor::from_vec(dx, (m, k), dev)?;
        let dw = Tensor::from_vec(dw, (n, k), dev)?;
        let db = Tensor::from_vec(db, n, dev)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `x·wᵀ + b` over the last dimension of `x` (`nn.Linear`): x `[..., K]`,
/// w `[N, K]`, b `[N]`; the result is `[..., N]`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dims = x.dims();
    let k = *dims.last().unwrap_or(&0);
    let m = x.elem_count() / k.max(1);
    let n = w.dim(0)?;
    let mut out_dims = dims.to_vec();
    if let Some(last) = out_dims.last_mut() {
        *last = n;
    }
    if x.device().is_cpu() {
        let x2 = x.contiguous()?.reshape((m, k))?;
        return x2
            .apply_op3(&w.contiguous()?, &b.contiguous()?, Linear)?
            .reshape(out_dims);
    }
    x.reshape((m, k))?
        .matmul(&w.t()?)?
        .broadcast_add(b)?
        .reshape(out_dims)
}

/// `x + r` with `r` broadcast over `x`'s leading dimensions (`r`'s shape
/// must equal `x`'s trailing dimensions).
pub fn add_repeated(x: &Tensor, r: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        return x.contiguous()?.apply_op2(&r.contiguous()?, AddRepeated);
    }
    x.broadcast_add(r)
}

/// `softmax(scale·scores + key_bias, last dim)` (composite ops; on the CPU
/// the encoder layer is fused instead).
pub fn masked_softmax(scores: &Tensor, key_bias: &Tensor, scale: f64) -> Result<Tensor> {
    candle_nn::ops::softmax(&(scores * scale)?.broadcast_add(key_bias)?, D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    /// The fused embedding gives the bits of the nodes it replaces (linear,
    /// scale, row-broadcast position) forward and backward, and no input
    /// gradient.
    #[test]
    fn fused_embedding_matches_the_linear_scale_and_position_nodes_bit_for_bit() -> Result<()> {
        let dev = Device::Cpu;
        let (samples, n, f, d) = (3, 4, 5, 6);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut rand_vec =
            |len: usize| -> Vec<f32> { (0..len).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
        let x = Var::from_vec(rand_vec(samples * n * f), (samples * n, f), &dev)?;
        let w = Var::from_vec(rand_vec(d * f), (d, f), &dev)?;
        let b = Var::from_vec(rand_vec(d), d, &dev)?;
        let pos = Var::from_vec(rand_vec(n * d), (n, d), &dev)?;
        let scale = (d as f64).sqrt();
        let params = Tensor::cat(
            &[
                w.as_tensor().flatten_all()?,
                b.as_tensor().clone(),
                pos.as_tensor().flatten_all()?,
            ],
            0,
        )?;
        let fused = embed(x.as_tensor(), &params, d, scale)?;
        assert_eq!(fused.dims(), [samples, n, d]);
        let reference = (linear(x.as_tensor(), w.as_tensor(), b.as_tensor())? * scale)?
            .reshape((samples, n, d))?;
        let reference = add_repeated(&reference, pos.as_tensor())?;
        assert_eq!(vec_of(&fused)?, vec_of(&reference)?);
        let weights = Tensor::from_vec(rand_vec(samples * n * d), (samples, n, d), &dev)?;
        let gf = (&fused * &weights)?.sum_all()?.backward()?;
        let gr = (&reference * &weights)?.sum_all()?.backward()?;
        for v in [w.as_tensor(), b.as_tensor(), pos.as_tensor()] {
            assert_eq!(vec_of(gf.get(v).unwrap())?, vec_of(gr.get(v).unwrap())?);
        }
        assert!(gf.get(x.as_tensor()).is_none(), "the input has no gradient");
        // Parameters that do not fit the width are an error, not a panic.
        assert!(embed(x.as_tensor(), &params.narrow(0, 0, d * f + d)?, d, scale).is_err());
        Ok(())
    }
}
