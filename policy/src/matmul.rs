//! Single-threaded strided matrix products on f32 slices (the `gemm` crate
//! candle itself uses), for the fused CPU kernels.

/// A read-only matrix view: element (i, j) at `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub col_stride: usize,
    pub row_stride: usize,
}

impl<'a> Mat<'a> {
    /// Row-major with `cols` columns.
    pub fn rows(data: &'a [f32], cols: usize) -> Mat<'a> {
        Mat {
            data,
            col_stride: 1,
            row_stride: cols,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns, read in place.
    pub fn transposed(data: &'a [f32], cols: usize) -> Mat<'a> {
        Mat {
            data,
            col_stride: cols,
            row_stride: 1,
        }
    }

    /// Largest offset touched by an `r × c` view, plus one.
    fn extent(&self, r: usize, c: usize) -> usize {
        if r == 0 || c == 0 {
            0
        } else {
            (r - 1) * self.row_stride + (c - 1) * self.col_stride + 1
        }
    }
}

/// `dst [M, N] = (accumulate ? dst : 0) + lhs [M, K] · rhs [K, N]`, where row
/// i of dst starts at `dst[i·dst_row_stride]`. Single-threaded: the callers
/// already run in parallel (decisions D18).
///
/// # Panics
/// If an operand is too short for its view.
#[allow(clippy::too_many_arguments)]
pub(crate) fn product(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_row_stride: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst.len() >= (m - 1) * dst_row_stride + n
            && dst_row_stride >= n
            && lhs.data.len() >= lhs.extent(m, k)
            && rhs.data.len() >= rhs.extent(k, n),
        "matrix product: operands too short"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_row_stride..i * dst_row_stride + n].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: the assertion above keeps every element the strides reach
    // inside its slice; dst does not alias the operands (it is &mut).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_row_stride as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `m` copies of `row`, back to back: the bias rows a product accumulates onto.
pub(crate) fn repeat_rows(row: &[f32], m: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(m * row.len());
    for _ in 0..m {
        v.extend_from_slice(row);
    }
    v
}

/// Adds `row` to every `row.len()`-wide row of `dst`: a bias added after the
/// product.
pub(crate) fn add_rows(dst: &mut [f32], row: &[f32]) {
    for r in dst.chunks_exact_mut(row.len()) {
        for (a, b) in r.iter_mut().zip(row) {
            *a += b;
        }
    }
}

/// Adds the column sums of the row-major matrix `m` (rows as wide as `acc`)
/// to `acc`: a bias gradient.
pub(crate) fn add_column_sums(acc: &mut [f32], m: &[f32]) {
    if acc.is_empty() {
        return;
    }
    for r in m.chunks_exact(acc.len()) {
        for (a, b) in acc.iter_mut().zip(r) {
            *a += b;
        }
    }
}
