//! Strain limiting after integration (`resolve_edge_constraints`): positions are
//! projected, velocities are not touched (the true velocity picks it up).

use super::forces::{spring_vectors, ForceScratch};
use crate::model::Model;
use crate::state::PointState;
use std::ops::Range;

/// All springs: length kept within ±25 % of the material rest length.
const STRAIN_LIMIT: f64 = 0.25;
/// Rigid voxels' axis springs: ±3 %.
const RIGID_STRAIN_LIMIT: f64 = 0.03;

/// Scratch for the simultaneous (Jacobi) pass.
#[derive(Clone, Debug, Default)]
pub(crate) struct ConstraintScratch {
    cx: Vec<f64>,
    cy: Vec<f64>,
    stress: Vec<f64>,
    violating: Vec<usize>,
}

impl ConstraintScratch {
    pub fn new(n_edges: usize) -> ConstraintScratch {
        ConstraintScratch {
            cx: vec![0.0; n_edges],
            cy: vec![0.0; n_edges],
            stress: vec![0.0; n_edges],
            violating: Vec::new(),
        }
    }
}

/// Pass (a): every spring in `edge_ranges`, corrections computed from the same
/// positions, then applied to a-points in spring order, then to b-points;
/// fixed points are not moved. Springs within the limits (nearly all) add an
/// exact zero, so only the others are visited. Leaves the spring geometry at the
/// incoming positions in `g`; returns whether any point moved.
#[inline(always)]
pub(crate) fn limit_all_springs(
    model: &Model,
    p: &mut PointState,
    edge_ranges: &[Range<usize>],
    s: &mut ConstraintScratch,
    g: &mut ForceScratch,
) -> bool {
    let hi = 1.0 + STRAIN_LIMIT;
    let lo = 1.0 - STRAIN_LIMIT;
    s.violating.clear();
    for r in edge_ranges {
        spring_vectors(
            &model.spring_a[r.clone()],
            &model.spring_b[r.clone()],
            &p.x,
            &p.y,
            &mut g.wx[r.clone()],
            &mut g.wy[r.clone()],
        );
        let before = s.violating.len();
        let any = stress_kernel(
            &g.wx[r.clone()],
            &g.wy[r.clone()],
            &mut g.dist[r.clone()],
            &model.rest_length[r.clone()],
            &mut s.stress[r.clone()],
            hi,
            lo,
        );
        if any {
            for e in r.clone() {
                let st = s.stress[e];
                if st > hi || st < lo {
                    s.violating.push(e);
                }
            }
        }
        debug_assert!(s.violating.len() >= before);
    }
    if s.violating.is_empty() {
        return false;
    }
    for &e in &s.violating {
        let (wx, wy, d, l0, stress) = (
            g.wx[e],
            g.wy[e],
            g.dist[e],
            model.rest_length[e],
            s.stress[e],
        );
        let over = (d - l0 * hi) / (d * 2.0);
        let under = (d - l0 * lo) / (d * 2.0);
        let (ox, oy) = if stress > hi {
            (wx * over, wy * over)
        } else {
            (0.0, 0.0)
        };
        let (ux, uy) = if stress < lo {
            (wx * under, wy * under)
        } else {
            (0.0, 0.0)
        };
        s.cx[e] = (ox + ux) * 0.8;
        s.cy[e] = (oy + uy) * 0.8;
    }
    for &e in &s.violating {
        let a = model.spring_a[e];
        if !model.fixed[a] {
            p.x[a] -= s.cx[e];
            p.y[a] -= s.cy[e];
        }
    }
    for &e in &s.violating {
        let b = model.spring_b[e];
        if !model.fixed[b] {
            p.x[b] += s.cx[e];
            p.y[b] += s.cy[e];
        }
    }
    true
}

super::simd::kernel! {
    fn stress_kernel_impl(wx: &[f64], wy: &[f64], dist: &mut [f64], rest: &[f64], stress: &mut [f64], hi: f64, lo: f64, any: &mut bool) {
        let n = wx.len();
        let (wy, dist, rest, stress) = (&wy[..n], &mut dist[..n], &rest[..n], &mut stress[..n]);
        let mut out = false;
        for i in 0..n {
            // Spring length |w| (the same expression everywhere), kept for reuse.
            let d = (wx[i] * wx[i] + wy[i] * wy[i]).sqrt();
            dist[i] = d;
            let st = d / rest[i];
            stress[i] = st;
            out |= (st > hi) | (st < lo);
        }
        *any = out;
    }
}

/// Spring lengths `d = |w|` and `stress = d / L0`; true if any stress is
/// outside [lo, hi].
#[inline(always)]
fn stress_kernel(
    wx: &[f64],
    wy: &[f64],
    dist: &mut [f64],
    rest: &[f64],
    stress: &mut [f64],
    hi: f64,
    lo: f64,
) -> bool {
    let mut any = false;
    stress_kernel_impl(wx, wy, dist, rest, stress, hi, lo, &mut any);
    any
}

/// Pass (b): the four axis springs (top, right, bottom, left) of every RIGID
/// voxel, sequentially with the already corrected positions; EvoGym does not
/// check for fixed points here. `rigid_sides` lists the springs in that order.
///
/// `current` holds the spring lengths at the incoming positions when pass (a)
/// moved nothing: the leading springs within limits are then skipped (they
/// would compute the same lengths and correct nothing). Returns whether any
/// point moved.
#[inline(always)]
pub(crate) fn limit_rigid_voxels(
    model: &Model,
    p: &mut PointState,
    rigid_sides: &[usize],
    current: Option<&[f64]>,
) -> bool {
    let hi = 1.0 + RIGID_STRAIN_LIMIT;
    let lo = 1.0 - RIGID_STRAIN_LIMIT;
    let first = match current {
        Some(dist) => {
            let within = |&e: &usize| {
                let stress = dist[e] / model.rest_length[e];
                stress < hi && stress > lo
            };
            match rigid_sides.iter().position(|e| !within(e)) {
                Some(k) => k,
                None => return false,
            }
        }
        None => 0,
    };
    let mut moved = false;
    for &e in &rigid_sides[first..] {
        let (a, b) = (model.spring_a[e], model.spring_b[e]);
        let wx = p.x[a] - p.x[b];
        let wy = p.y[a] - p.y[b];
        let d = (wx * wx + wy * wy).sqrt();
        let l0 = model.rest_length[e];
        let stress = d / l0;
        let m = if stress >= hi {
            (d - l0 * hi) / (d * 2.0)
        } else if stress <= lo {
            (d - l0 * lo) / (d * 2.0)
        } else {
            continue;
        };
        let (cx, cy) = (wx * m, wy * m);
        // (over + under) · 0.5 with the inactive one zero.
        let (cx, cy) = ((cx + 0.0) * 0.5, (cy + 0.0) * 0.5);
        moved = true;
        p.x[a] -= cx;
        p.y[a] -= cy;
        p.x[b] += cx;
        p.y[b] += cy;
    }
    moved
}
