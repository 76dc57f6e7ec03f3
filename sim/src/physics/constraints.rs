//! Strain limiting after integration (`resolve_edge_constraints`): positions are
//! projected, velocities are not touched (the true velocity picks it up).

use super::forces::ForceScratch;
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
    d2: Vec<f64>,
    /// Squared lengths strictly between which a spring is certainly within
    /// ±25 %: (0.75·L0)²·(1 + 1e-9) and (1.25·L0)²·(1 − 1e-9). The margin
    /// dwarfs the few ulps of rounding in d², √ and d / L0, so a spring inside
    /// these bounds gets no correction in EvoGym's exact test either.
    safe_lo2: Vec<f64>,
    safe_hi2: Vec<f64>,
}

impl ConstraintScratch {
    pub fn new(n_edges: usize) -> ConstraintScratch {
        ConstraintScratch {
            cx: vec![0.0; n_edges],
            cy: vec![0.0; n_edges],
            stress: vec![0.0; n_edges],
            violating: Vec::new(),
            d2: vec![0.0; n_edges],
            safe_lo2: Vec::new(),
            safe_hi2: Vec::new(),
        }
    }

    fn prepare(&mut self, model: &Model) {
        let sq = |v: f64| v * v;
        self.safe_lo2 = model
            .rest_length
            .iter()
            .map(|&l| sq((1.0 - STRAIN_LIMIT) * l) * (1.0 + 1e-9))
            .collect();
        self.safe_hi2 = model
            .rest_length
            .iter()
            .map(|&l| sq((1.0 + STRAIN_LIMIT) * l) * (1.0 - 1e-9))
            .collect();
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
    if s.safe_lo2.len() != model.n_edges() {
        s.prepare(model);
    }
    s.violating.clear();
    for r in edge_ranges {
        let any_unsure = geometry_screen_kernel(
            &model.spring_a[r.clone()],
            &model.spring_b[r.clone()],
            &p.x,
            &p.y,
            [&mut g.wx[r.clone()], &mut g.wy[r.clone()]],
            [&mut s.d2[r.clone()], &mut g.dist[r.clone()]],
            &s.safe_lo2[r.clone()],
            &s.safe_hi2[r.clone()],
        );
        if any_unsure {
            for e in r.clone() {
                let d2 = s.d2[e];
                if d2 > s.safe_lo2[e] && d2 < s.safe_hi2[e] {
                    continue;
                }
                // Exactly EvoGym's test on the few springs near or past a limit.
                let d = d2.sqrt();
                g.dist[e] = d;
                let st = d / model.rest_length[e];
                s.stress[e] = st;
                if st > hi || st < lo {
                    s.violating.push(e);
                }
            }
        }
    }
    if s.violating.is_empty() {
        // Nothing moves: the geometry in `g` is complete and can be reused.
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
    /// The spring geometry at the incoming positions, `w = x_a − x_b`, `d² = |w|²`
    /// and `d = √d²` (the same expressions as everywhere else), in one loop so
    /// the gathers overlap the square roots; returns whether any spring falls
    /// outside its squared-length screen. Every index in `a` and `b` must be
    /// below `x.len()` and `y.len()` (`Simulator::from_model` checks it).
    fn geometry_screen_kernel(a: &[usize], b: &[usize], x: &[f64], y: &[f64], w: [&mut [f64]; 2],
        lengths: [&mut [f64]; 2], lo2: &[f64], hi2: &[f64]) -> bool {
        let n = a.len();
        let [wx, wy] = w;
        let [d2, dist] = lengths;
        let (b, wx, wy, d2, dist, lo2, hi2) =
            (&b[..n], &mut wx[..n], &mut wy[..n], &mut d2[..n], &mut dist[..n], &lo2[..n], &hi2[..n]);
        let mut out = false;
        for i in 0..n {
            let (ia, ib) = (a[i], b[i]);
            debug_assert!(ia < x.len() && ib < x.len() && x.len() == y.len());
            // SAFETY: spring endpoints are validated point indices (see above).
            let (vx, vy) = unsafe {
                (
                    x.get_unchecked(ia) - x.get_unchecked(ib),
                    y.get_unchecked(ia) - y.get_unchecked(ib),
                )
            };
            let v = vx * vx + vy * vy;
            wx[i] = vx;
            wy[i] = vy;
            d2[i] = v;
            dist[i] = v.sqrt();
            out |= !((v > lo2[i]) & (v < hi2[i]));
        }
        out
    }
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
        let d2 = wx * wx + wy * wy;
        let l0 = model.rest_length[e];
        // Certainly within ±3 % (same margin argument as `ConstraintScratch`'s
        // bounds): EvoGym's exact test would correct nothing.
        if d2 > (lo * l0) * (lo * l0) * (1.0 + 1e-9) && d2 < (hi * l0) * (hi * l0) * (1.0 - 1e-9) {
            continue;
        }
        let d = d2.sqrt();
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
