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
fn stage_update(kind: Stage, dt: f64, base: [&[f64]; 4], acc: [&[f64]; 2], sums: [&mut [f64]; 4], stage: [&mut [f64]; 4]) {
    let n = base[0].len();
    let [x, y, vx, vy] = base.map(|s| &s[..n]);
    let [ax, ay] = acc.map(|s| &s[..n]);
    let [kx, ky, kvx, kvy] = sums.map(|s| &mut s[..n]);
    let [nx, ny, nvx, nvy] = stage.map(|s| &mut s[..n]);
    for i in 0..n {
        let (vxi, vyi) = if kind == Stage::First { (vx[i], vy[i]) } else { (nvx[i], nvy[i]) };
        let k = [vxi * dt, vyi * dt, ax[i] * dt, ay[i] * dt];
        match kind {
            Stage::First => {
                kx[i] = k[0];
                ky[i] = k[1];
                kvx[i] = k[2];
                kvy[i] = k[3];
            }
            Stage::Half | Stage::Full => {
                kx[i] += 2.0 * k[0];
                ky[i] += 2.0 * k[1];
                kvx[i] += 2.0 * k[2];
                kvy[i] += 2.0 * k[3];
            }
            Stage::Last => {
                kx[i] += k[0];
                ky[i] += k[1];
                kvx[i] += k[2];
                kvy[i] += k[3];
                continue;
            }
        }
        if kind == Stage::Full {
            nx[i] = x[i] + k[0];
            ny[i] = y[i] + k[1];
            nvx[i] = vx[i] + k[2];
            nvy[i] = vy[i] + k[3];
        } else {
            nx[i] = x[i] + k[0] * 0.5;
            ny[i] = y[i] + k[1] * 0.5;
            nvx[i] = vx[i] + k[2] * 0.5;
            nvy[i] = vy[i] + k[3] * 0.5;
        }
    }
}

/// One RK4 step of length `dt` over the points in `fm.point_ranges`. With
/// `geometry_ready`, `s.forces` already holds the spring geometry at `p`.
pub(crate) fn rk4_step(fm: &ForceModel<'_>, fixed: &[bool], p: &mut PointState, dt: f64, s: &mut Rk4Scratch, geometry_ready: bool) {
    let Rk4Scratch { sx, sy, svx, svy, ax, ay, kx, ky, kvx, kvy, forces } = s;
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
                [&p.x[r.clone()], &p.y[r.clone()], &p.vx[r.clone()], &p.vy[r.clone()]],
                [&ax[r.clone()], &ay[r.clone()]],
                [&mut kx[r.clone()], &mut ky[r.clone()], &mut kvx[r.clone()], &mut kvy[r.clone()]],
                [&mut sx[r.clone()], &mut sy[r.clone()], &mut svx[r.clone()], &mut svy[r.clone()]],
            );
        }
    }
    // Δ = sum / 6, replaced by 0.0 for fixed points (EvoGym adds that zero).
    for r in fm.point_ranges {
        let r = r.clone();
        let n = r.len();
        let f = &fixed[r.clone()];
        let (x, y, vx, vy) = (&mut p.x[r.clone()], &mut p.y[r.clone()], &mut p.vx[r.clone()], &mut p.vy[r.clone()]);
        let (kx, ky, kvx, kvy) = (&kx[r.clone()], &ky[r.clone()], &kvx[r.clone()], &kvy[r]);
        for i in 0..n {
            let keep = !f[i];
            x[i] += if keep { kx[i] / 6.0 } else { 0.0 };
            y[i] += if keep { ky[i] / 6.0 } else { 0.0 };
            vx[i] += if keep { kvx[i] / 6.0 } else { 0.0 };
            vy[i] += if keep { kvy[i] / 6.0 } else { 0.0 };
        }
    }
}
