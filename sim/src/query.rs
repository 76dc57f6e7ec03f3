//! Observation-style queries computed exactly as EvoGym computes them.

use crate::model::VOXEL_SIZE;

/// Eigen's full sum of a contiguous, aligned `double` array with SSE2 packets of
/// two: two packet accumulators over blocks of four, then the leftover packet,
/// then the two lanes, then the scalar tail.
pub(crate) fn eigen_sum(v: &[f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    let aligned = n / 2 * 2;
    if aligned == 0 {
        return v[0];
    }
    let aligned2 = n / 4 * 4;
    let mut p0 = [v[0], v[1]];
    if aligned > 2 {
        let mut p1 = [v[2], v[3]];
        let mut i = 4;
        while i < aligned2 {
            p0 = [p0[0] + v[i], p0[1] + v[i + 1]];
            p1 = [p1[0] + v[i + 2], p1[1] + v[i + 3]];
            i += 4;
        }
        p0 = [p0[0] + p1[0], p0[1] + p1[1]];
        if aligned > aligned2 {
            p0 = [p0[0] + v[aligned2], p0[1] + v[aligned2 + 1]];
        }
    }
    let mut res = p0[0] + p0[1];
    for &x in &v[aligned..] {
        res += x;
    }
    res
}

/// Eigen's `rowwise().sum()` of a 2×N column-major matrix, vectorised across the
/// two rows (`packetwise_redux_impl`): `c0 + ((c1 + c2) + (c3 + c4)) + …` over
/// blocks of four, then the tail one by one. Checked against the full-precision
/// initial orientations of the reference data, which depend on these bits.
pub(crate) fn eigen_rowwise_sum(v: &[f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    let size4 = (n - 1) & !3;
    let mut p = v[0];
    let mut i = 1;
    while i < size4 {
        p += (v[i] + v[i + 1]) + (v[i + 2] + v[i + 3]);
        i += 4;
    }
    for &x in &v[i..] {
        p += x;
    }
    p
}

/// The value of π EvoGym's orientation uses (`Environment.cpp`), not `f64::consts::PI`.
#[allow(clippy::approx_constant)]
pub const EVOGYM_PI: f64 = 3.1415926;

/// EvoGym's `object_orientation_at_time` on point sets `new` and `old` (step 0).
pub(crate) fn orientation(nx: &[f64], ny: &[f64], ox: &[f64], oy: &[f64]) -> f64 {
    let n = nx.len();
    let cols = n as f64;
    let (ncx, ncy) = (eigen_rowwise_sum(nx) / cols, eigen_rowwise_sum(ny) / cols);
    let (ocx, ocy) = (eigen_rowwise_sum(ox) / cols, eigen_rowwise_sum(oy) / cols);
    let mut weighted = Vec::with_capacity(n);
    let mut mags_old = Vec::with_capacity(n);
    let mut crosses = Vec::with_capacity(n);
    for i in 0..n {
        let (ax, ay) = (nx[i] - ncx, ny[i] - ncy);
        let (bx, by) = (ox[i] - ocx, oy[i] - ocy);
        let ma = (ax * ax + ay * ay).sqrt();
        let mb = (bx * bx + by * by).sqrt();
        let (ax, ay) = (ax / ma, ay / ma);
        let (bx, by) = (bx / mb, by / mb);
        let mut c = ax * bx + ay * by;
        if ma * mb < 0.0000001 {
            c = 0.99999;
        }
        if c > 1.0 {
            c = 0.99999;
        }
        if c < -1.0 {
            c = -0.99999;
        }
        weighted.push(c.acos() * mb);
        mags_old.push(mb);
        crosses.push(ax * by - ay * bx);
    }
    let pi = EVOGYM_PI;
    let mut angle = eigen_sum(&weighted) / eigen_sum(&mags_old);
    if eigen_sum(&crosses) > 0.0 {
        angle = 2.0 * pi - angle;
    }
    angle
}

/// numpy's `mean(axis=1)` over an object's (2, n) array as EvoGym hands it over
/// (column-major from Eigen, so numpy adds the columns one after another), of
/// the values divided by 0.1 (EvoGym's voxel units).
pub(crate) fn voxel_mean(v: &[f64]) -> f64 {
    let mut s = 0.0;
    for &x in v {
        s += x / VOXEL_SIZE;
    }
    s / v.len() as f64
}

/// numpy's `mean(axis=1)` of one row of an object's (2, n) array as EvoGym
/// hands it over: column-major from Eigen, so numpy adds the columns one after
/// another, then divides by n.
pub fn numpy_row_mean(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |s, x| s + x) / v.len() as f64
}

/// EvoGym's `BenchmarkBase.object_pos_at_time` / `object_vel_at_time`: each
/// value through voxel units and back, `(v / 0.1) · 0.1` (not always `v`).
pub fn voxel_round_trip(v: &[f64]) -> Vec<f64> {
    v.iter().map(|x| (x / VOXEL_SIZE) * VOXEL_SIZE).collect()
}

/// EvoGym's `get_vel_com_obs` / `get_pos_com_obs` as the tasks compute them:
/// the voxel-unit mean times 0.1.
pub(crate) fn com_observation(x: &[f64], y: &[f64]) -> [f64; 2] {
    [voxel_mean(x) * VOXEL_SIZE, voxel_mean(y) * VOXEL_SIZE]
}

/// EvoGym's `get_relative_pos_obs` as the tasks compute it: in voxel units,
/// each point minus the mean, times 0.1; all xs, then all ys.
pub(crate) fn relative_observation(x: &[f64], y: &[f64]) -> Vec<f64> {
    let (cx, cy) = (voxel_mean(x), voxel_mean(y));
    x.iter()
        .map(|v| (v / VOXEL_SIZE - cx) * VOXEL_SIZE)
        .chain(y.iter().map(|v| (v / VOXEL_SIZE - cy) * VOXEL_SIZE))
        .collect()
}

/// EvoGym's `get_floor_obs` (in voxel units) times 0.1; inputs in simulator units.
pub(crate) fn floor_observation(
    x: &[f64],
    y: &[f64],
    tx: &[f64],
    ty: &[f64],
    sight_dist: usize,
    sight_range: f64,
) -> Vec<f64> {
    let (cx, cy) = (voxel_mean(x), voxel_mean(y));
    let d = sight_dist as f64;
    let kept: Vec<(f64, f64)> = tx
        .iter()
        .zip(ty)
        .map(|(a, b)| (a / VOXEL_SIZE, b / VOXEL_SIZE))
        .filter(|&(a, _)| a > cx - (d + 0.5))
        .filter(|&(a, _)| a < cx + (d + 0.5))
        .filter(|&(_, b)| b < cy)
        .collect();
    let sd = sight_dist as i64;
    (-sd..=sd)
        .map(|i| {
            let i = i as f64;
            let mut e = 0.0 - sight_range + cy;
            let mut found = false;
            for &(a, b) in &kept {
                if a > cx + (i - 0.5) && a < cx + (i + 0.5) && (!found || b > e) {
                    e = b;
                    found = true;
                }
            }
            (cy - e).clamp(0.0, sight_range) * VOXEL_SIZE
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_sum_small_and_large() {
        assert_eq!(eigen_sum(&[1.0]), 1.0);
        assert_eq!(eigen_sum(&[1.0, 2.0, 3.0]), 6.0);
        let v: Vec<f64> = (0..37).map(f64::from).collect();
        assert_eq!(eigen_sum(&v), 666.0);
        assert_eq!(eigen_rowwise_sum(&v), 666.0);
    }
}
