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

/// One RK4 step of length `dt` over the points in `fm.point_ranges`.
pub(crate) fn rk4_step(fm: &ForceModel<'_>, fixed: &[bool], p: &mut PointState, dt: f64, s: &mut Rk4Scratch) {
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
    // k1 from the current state.
    fm.accelerations(&p.x, &p.y, &p.vx, &p.vy, ax, ay, forces);
    for r in fm.point_ranges {
        for i in r.clone() {
            let (k1x, k1y, k1vx, k1vy) = (p.vx[i] * dt, p.vy[i] * dt, ax[i] * dt, ay[i] * dt);
            kx[i] = k1x;
            ky[i] = k1y;
            kvx[i] = k1vx;
            kvy[i] = k1vy;
            sx[i] = p.x[i] + k1x * 0.5;
            sy[i] = p.y[i] + k1y * 0.5;
            svx[i] = p.vx[i] + k1vx * 0.5;
            svy[i] = p.vy[i] + k1vy * 0.5;
        }
    }
    // k2, k3, k4; the k's accumulate as ((k1 + 2 k2) + 2 k3) + k4, EvoGym's order.
    for stage in 2..=4 {
        fm.accelerations(sx, sy, svx, svy, ax, ay, forces);
        // Stage 2 and 3 feed a half step into the next stage, stage 3 a full one.
        let h = if stage == 3 { 1.0 } else { 0.5 };
        let w = if stage == 4 { 1.0 } else { 2.0 };
        for r in fm.point_ranges {
            for i in r.clone() {
                let (kix, kiy, kivx, kivy) = (svx[i] * dt, svy[i] * dt, ax[i] * dt, ay[i] * dt);
                if stage == 4 {
                    kx[i] += kix;
                    ky[i] += kiy;
                    kvx[i] += kivx;
                    kvy[i] += kivy;
                    continue;
                }
                kx[i] += w * kix;
                ky[i] += w * kiy;
                kvx[i] += w * kivx;
                kvy[i] += w * kivy;
                if h == 1.0 {
                    sx[i] = p.x[i] + kix;
                    sy[i] = p.y[i] + kiy;
                    svx[i] = p.vx[i] + kivx;
                    svy[i] = p.vy[i] + kivy;
                } else {
                    sx[i] = p.x[i] + kix * 0.5;
                    sy[i] = p.y[i] + kiy * 0.5;
                    svx[i] = p.vx[i] + kivx * 0.5;
                    svy[i] = p.vy[i] + kivy * 0.5;
                }
            }
        }
    }
    // Δ = sum / 6, discarded for fixed points.
    for r in fm.point_ranges {
        for i in r.clone() {
            if fixed[i] {
                continue;
            }
            p.x[i] += kx[i] / 6.0;
            p.y[i] += ky[i] / 6.0;
            p.vx[i] += kvx[i] / 6.0;
            p.vy[i] += kvy[i] / 6.0;
        }
    }
}
