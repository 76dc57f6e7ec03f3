//! Classical RK4 (`step_rk4`): fixed points move freely inside the stages and
//! only their final increment is discarded.

use super::forces::{ForceModel, ForceScratch};
use crate::state::PointState;

/// Stage buffers, kept between substeps to avoid allocation.
#[derive(Clone, Debug, Default)]
pub(crate) struct Rk4Scratch {
    sx: Vec<f64>,
    sy: Vec<f64>,
    svx: Vec<f64>,
    svy: Vec<f64>,
    ax: Vec<f64>,
    ay: Vec<f64>,
    // Running sums of the k's: position (x, y) and velocity (vx, vy) parts.
    kx: Vec<f64>,
    ky: Vec<f64>,
    kvx: Vec<f64>,
    kvy: Vec<f64>,
    pub forces: ForceScratch,
}

impl Rk4Scratch {
    pub fn new(n_points: usize, n_edges: usize) -> Rk4Scratch {
        let z = vec![0.0; n_points];
        Rk4Scratch {
            sx: z.clone(),
            sy: z.clone(),
            svx: z.clone(),
            svy: z.clone(),
            ax: z.clone(),
            ay: z.clone(),
            kx: z.clone(),
            ky: z.clone(),
            kvx: z.clone(),
            kvy: z,
            forces: ForceScratch::new(n_points, n_edges),
        }
    }
}

/// How a stage's k enters the running sum and the next stage.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// k1: sum = k; next stage at y + k/2.
    First,
    /// k2: sum += 2k; next stage at y + k/2.
    Half,
    /// k3: sum += 2k; next stage at y + k.
    Full,
    /// k4: sum += k.
    Last,
}

/// One stage update over one contiguous point range: `k = dt · (v, a)` with the
/// stage velocities (the base velocities for the first stage, else those in
/// `stage`), folded into the sums; then `stage` is overwritten with the next
/// stage state built from the base state (x, y, vx, vy).
#[inline(always)]
fn stage_update(
    kind: Stage,
    dt: f64,
    base: [&[f64]; 4],
    acc: [&[f64]; 2],
    sums: [&mut [f64]; 4],
    stage: [&mut [f64]; 4],
) {
    let [x, y, vx, vy] = base;
    let [ax, ay] = acc;
    let [kx, ky, kvx, kvy] = sums;
    let [nx, ny, nvx, nvy] = stage;
    match kind {
        Stage::First => first_stage(dt, x, y, vx, vy, ax, ay, kx, ky, kvx, kvy, nx, ny, nvx, nvy),
        Stage::Half => middle_stage(
            dt, 0.5, x, y, vx, vy, ax, ay, kx, ky, kvx, kvy, nx, ny, nvx, nvy,
        ),
        Stage::Full => middle_stage(
            dt, 1.0, x, y, vx, vy, ax, ay, kx, ky, kvx, kvy, nx, ny, nvx, nvy,
        ),
        Stage::Last => last_stage(dt, ax, ay, kx, ky, kvx, kvy, nvx, nvy),
    }
}

super::simd::kernel! {
    fn first_stage(dt: f64, x: &[f64], y: &[f64], vx: &[f64], vy: &[f64], ax: &[f64], ay: &[f64],
        kx: &mut [f64], ky: &mut [f64], kvx: &mut [f64], kvy: &mut [f64],
        nx: &mut [f64], ny: &mut [f64], nvx: &mut [f64], nvy: &mut [f64]) {
        let n = x.len();
        let (y, vx, vy, ax, ay) = (&y[..n], &vx[..n], &vy[..n], &ax[..n], &ay[..n]);
        let (kx, ky, kvx, kvy) = (&mut kx[..n], &mut ky[..n], &mut kvx[..n], &mut kvy[..n]);
        let (nx, ny, nvx, nvy) = (&mut nx[..n], &mut ny[..n], &mut nvx[..n], &mut nvy[..n]);
        for i in 0..n {
            let k = [vx[i] * dt, vy[i] * dt, ax[i] * dt, ay[i] * dt];
            kx[i] = k[0];
            ky[i] = k[1];
            kvx[i] = k[2];
            kvy[i] = k[3];
            nx[i] = x[i] + k[0] * 0.5;
            ny[i] = y[i] + k[1] * 0.5;
            nvx[i] = vx[i] + k[2] * 0.5;
            nvy[i] = vy[i] + k[3] * 0.5;
        }
    }
}

super::simd::kernel! {
    fn middle_stage(dt: f64, h: f64, x: &[f64], y: &[f64], vx: &[f64], vy: &[f64], ax: &[f64], ay: &[f64],
        kx: &mut [f64], ky: &mut [f64], kvx: &mut [f64], kvy: &mut [f64],
        nx: &mut [f64], ny: &mut [f64], nvx: &mut [f64], nvy: &mut [f64]) {
        let n = x.len();
        let (y, vx, vy, ax, ay) = (&y[..n], &vx[..n], &vy[..n], &ax[..n], &ay[..n]);
        let (kx, ky, kvx, kvy) = (&mut kx[..n], &mut ky[..n], &mut kvx[..n], &mut kvy[..n]);
        let (nx, ny, nvx, nvy) = (&mut nx[..n], &mut ny[..n], &mut nvx[..n], &mut nvy[..n]);
        for i in 0..n {
            let k = [nvx[i] * dt, nvy[i] * dt, ax[i] * dt, ay[i] * dt];
            kx[i] += 2.0 * k[0];
            ky[i] += 2.0 * k[1];
            kvx[i] += 2.0 * k[2];
            kvy[i] += 2.0 * k[3];
            // h = 1 gives x + k exactly (k · 1.0 is k), h = 0.5 the half step.
            nx[i] = x[i] + k[0] * h;
            ny[i] = y[i] + k[1] * h;
            nvx[i] = vx[i] + k[2] * h;
            nvy[i] = vy[i] + k[3] * h;
        }
    }
}

super::simd::kernel! {
    fn last_stage(dt: f64, ax: &[f64], ay: &[f64], kx: &mut [f64], ky: &mut [f64], kvx: &mut [f64], kvy: &mut [f64],
        nvx: &[f64], nvy: &[f64]) {
        let n = ax.len();
        let (ay, nvx, nvy) = (&ay[..n], &nvx[..n], &nvy[..n]);
        let (kx, ky, kvx, kvy) = (&mut kx[..n], &mut ky[..n], &mut kvx[..n], &mut kvy[..n]);
        for i in 0..n {
            kx[i] += nvx[i] * dt;
            ky[i] += nvy[i] * dt;
            kvx[i] += ax[i] * dt;
            kvy[i] += ay[i] * dt;
        }
    }
}

/// One RK4 step of length `dt` over the points in `fm.point_ranges`. With
/// `geometry_ready`, `s.forces` already holds the spring geometry at `p`.
#[inline(always)]
pub(crate) fn rk4_step(
    fm: &ForceModel<'_>,
    fixed: &[bool],
    p: &mut PointState,
    dt: f64,
    s: &mut Rk4Scratch,
    geometry_ready: bool,
) {
    let Rk4Scratch {
        sx,
        sy,
        svx,
        svy,
        ax,
        ay,
        kx,
        ky,
        kvx,
        kvy,
        forces,
    } = s;
    // k1 from the current state; then k2, k3, k4 from the stage buffers. The
    // sums accumulate as ((k1 + 2 k2) + 2 k3) + k4, EvoGym's order.
    for kind in [Stage::First, Stage::Half, Stage::Full, Stage::Last] {
        if kind == Stage::First {
            fm.accelerations(&p.x, &p.y, &p.vx, &p.vy, ax, ay, forces, geometry_ready);
        } else {
            fm.accelerations(sx, sy, svx, svy, ax, ay, forces, false);
        }
        for r in fm.point_ranges {
            let r = r.clone();
            stage_update(
                kind,
                dt,
                [
                    &p.x[r.clone()],
                    &p.y[r.clone()],
                    &p.vx[r.clone()],
                    &p.vy[r.clone()],
                ],
                [&ax[r.clone()], &ay[r.clone()]],
                [
                    &mut kx[r.clone()],
                    &mut ky[r.clone()],
                    &mut kvx[r.clone()],
                    &mut kvy[r.clone()],
                ],
                [
                    &mut sx[r.clone()],
                    &mut sy[r.clone()],
                    &mut svx[r.clone()],
                    &mut svy[r.clone()],
                ],
            );
        }
    }
    // Δ = sum / 6, replaced by 0.0 for fixed points (EvoGym adds that zero).
    for r in fm.point_ranges {
        let r = r.clone();
        apply_increment(&fixed[r.clone()], &mut p.x[r.clone()], &kx[r.clone()]);
        apply_increment(&fixed[r.clone()], &mut p.y[r.clone()], &ky[r.clone()]);
        apply_increment(&fixed[r.clone()], &mut p.vx[r.clone()], &kvx[r.clone()]);
        apply_increment(&fixed[r.clone()], &mut p.vy[r.clone()], &kvy[r]);
    }
}

super::simd::kernel! {
    fn apply_increment(fixed: &[bool], v: &mut [f64], sum: &[f64]) {
        let n = v.len();
        let (fixed, sum) = (&fixed[..n], &sum[..n]);
        for i in 0..n {
            let d = sum[i] / 6.0;
            v[i] += if fixed[i] { 0.0 } else { d };
        }
    }
}

super::simd::kernel! {
    fn true_velocity(dt: f64, x: &[f64], last: &mut [f64], u: &mut [f64]) {
        let n = x.len();
        let (last, u) = (&mut last[..n], &mut u[..n]);
        for i in 0..n {
            u[i] = (x[i] - last[i]) / dt;
            last[i] = x[i];
        }
    }
}

/// `u = (x − x̄) / dt`, then `x̄ = x` (`update_true_vel`), over `ranges`.
#[inline(always)]
pub(crate) fn update_true_velocity(p: &mut PointState, ranges: &[std::ops::Range<usize>], dt: f64) {
    for r in ranges {
        true_velocity(
            dt,
            &p.x[r.clone()],
            &mut p.x_last[r.clone()],
            &mut p.ux[r.clone()],
        );
        true_velocity(
            dt,
            &p.y[r.clone()],
            &mut p.y_last[r.clone()],
            &mut p.uy[r.clone()],
        );
    }
}
