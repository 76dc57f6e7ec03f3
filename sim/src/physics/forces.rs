//! The force model (`get_pos_vel_slope`): springs, drag, gravity, frozen
//! contact forces and the y = 0 ground plane, evaluated at one RK4 stage.

use std::ops::Range;

/// Viscous drag coefficient (force per unit velocity).
pub(crate) const VISCOUS_DRAG: f64 = 0.1;
/// Gravitational acceleration (−y).
pub(crate) const GRAVITY: f64 = 110.0;
/// Ground-plane penalty stiffness (EvoGym `2e6 * 7`).
pub(crate) const GROUND_PENALTY: f64 = 2000000.0 * 7.0;
/// Dynamic friction coefficient.
pub(crate) const DYNAMIC_FRICTION: f64 = 0.2;

/// Static inputs of the force model.
pub(crate) struct ForceModel<'a> {
    pub spring_a: &'a [usize],
    pub spring_b: &'a [usize],
    pub stiffness: &'a [f64],
    pub rest: &'a [f64],
    pub mass: &'a [f64],
    /// True when every mass is 1.0 (always, in EvoGym): F / 1.0 is F exactly,
    /// so the division is skipped.
    pub unit_mass: bool,
    pub contact_x: &'a [f64],
    pub contact_y: &'a [f64],
    /// Springs that can influence a moving point.
    pub edge_ranges: &'a [Range<usize>],
    /// Points that can move.
    pub point_ranges: &'a [Range<usize>],
    /// Springs incident to each point, in the order their forces are summed.
    pub incidence: &'a Incidence,
}

/// For every point, its spring forces in EvoGym's summation order: starting
/// from +0.0, the forces of the springs it is the a-end of are subtracted (in
/// spring order), then those of the springs it is the b-end of are added (in
/// spring order). Each point gets the same number of a-terms and of b-terms,
/// padded with an index to a constant +0.0: a running sum started at +0.0 is
/// never −0.0, and subtracting or adding +0.0 to anything else is an identity,
/// so the padding changes no bit.
#[derive(Clone, Debug, Default)]
pub(crate) struct Incidence {
    /// a-terms per point.
    a_degree: usize,
    /// b-terms per point.
    b_degree: usize,
    /// `a_terms[p * a_degree..(p + 1) * a_degree]`: springs whose a-end is p.
    a_terms: Vec<u32>,
    /// Likewise for b-ends.
    b_terms: Vec<u32>,
}

impl Incidence {
    /// Incidence of the springs in `edge_ranges` over `n_points` points.
    pub fn new(
        spring_a: &[usize],
        spring_b: &[usize],
        edge_ranges: &[Range<usize>],
        n_points: usize,
    ) -> Incidence {
        let n_edges = spring_a.len();
        let index = |k: usize| u32::try_from(k).expect("fewer than 2^31 springs");
        let build = |ends: &[usize]| {
            let mut lists = vec![Vec::new(); n_points];
            for r in edge_ranges {
                for e in r.clone() {
                    lists[ends[e]].push(index(e));
                }
            }
            let degree = lists.iter().map(Vec::len).max().unwrap_or(0);
            let mut terms = Vec::with_capacity(n_points * degree);
            for l in lists {
                let pad = degree - l.len();
                terms.extend_from_slice(&l);
                // Index E holds the constant +0.0.
                terms.extend(std::iter::repeat_n(index(n_edges), pad));
            }
            (degree, terms)
        };
        let (a_degree, a_terms) = build(spring_a);
        let (b_degree, b_terms) = build(spring_b);
        Incidence {
            a_degree,
            b_degree,
            a_terms,
            b_terms,
        }
    }
}

/// Sums each point's spring forces (see [`Incidence`]) for the points in `r`.
#[inline(always)]
fn sum_terms<const A: usize, const B: usize>(
    inc: &Incidence,
    sx: &[f64],
    sy: &[f64],
    fx: &mut [f64],
    fy: &mut [f64],
    r: Range<usize>,
) {
    let (a_rows, _) = inc.a_terms[r.start * A..r.end * A].as_chunks::<A>();
    let (b_rows, _) = inc.b_terms[r.start * B..r.end * B].as_chunks::<B>();
    let (fx, fy) = (&mut fx[r.clone()], &mut fy[r]);
    for (((ta, tb), gx_out), gy_out) in a_rows
        .iter()
        .zip(b_rows)
        .zip(fx.iter_mut())
        .zip(fy.iter_mut())
    {
        let (gx, gy) = sum_point(ta, tb, sx, sy);
        *gx_out = gx;
        *gy_out = gy;
    }
}

/// One point's sum: from +0.0, subtract its a-end forces, then add its b-end forces.
#[inline(always)]
fn sum_point(a_terms: &[u32], b_terms: &[u32], sx: &[f64], sy: &[f64]) -> (f64, f64) {
    debug_assert!(a_terms
        .iter()
        .chain(b_terms)
        .all(|&k| (k as usize) < sx.len().min(sy.len())));
    let (mut gx, mut gy) = (0.0, 0.0);
    // SAFETY: `Incidence::new` only stores indices up to E, and the force
    // arrays have E + 1 entries.
    unsafe {
        for &k in a_terms {
            gx -= *sx.get_unchecked(k as usize);
            gy -= *sy.get_unchecked(k as usize);
        }
        for &k in b_terms {
            gx += *sx.get_unchecked(k as usize);
            gy += *sy.get_unchecked(k as usize);
        }
    }
    (gx, gy)
}

/// [`sum_terms`] for any numbers of terms.
fn sum_terms_any(
    inc: &Incidence,
    sx: &[f64],
    sy: &[f64],
    fx: &mut [f64],
    fy: &mut [f64],
    r: Range<usize>,
) {
    let (da, db) = (inc.a_degree, inc.b_degree);
    for p in r {
        let ta = &inc.a_terms[p * da..(p + 1) * da];
        let tb = &inc.b_terms[p * db..(p + 1) * db];
        (fx[p], fy[p]) = sum_point(ta, tb, sx, sy);
    }
}

/// Per-spring and per-point scratch for one evaluation.
#[derive(Clone, Debug, Default)]
pub(crate) struct ForceScratch {
    pub wx: Vec<f64>,
    pub wy: Vec<f64>,
    /// Spring lengths |w| of the current stage.
    pub dist: Vec<f64>,
    /// Spring forces f (as added to the b-ends), then one constant +0.0 (see
    /// [`Incidence`]).
    pub spring_fx: Vec<f64>,
    /// Likewise for y.
    pub spring_fy: Vec<f64>,
    pub fx: Vec<f64>,
    pub fy: Vec<f64>,
}

impl ForceScratch {
    pub fn new(n_points: usize, n_edges: usize) -> ForceScratch {
        ForceScratch {
            wx: vec![0.0; n_edges],
            wy: vec![0.0; n_edges],
            dist: vec![0.0; n_edges],
            spring_fx: vec![0.0; n_edges + 1],
            spring_fy: vec![0.0; n_edges + 1],
            fx: vec![0.0; n_points],
            fy: vec![0.0; n_points],
        }
    }
}

/// `w = x_a − x_b` for every spring of a range (a gather; stays scalar).
///
/// Every index in `a` and `b` must be below `x.len()` and `y.len()`;
/// [`crate::Simulator::from_model`] checks this once for every spring.
#[inline(always)]
pub(crate) fn spring_vectors(
    a: &[usize],
    b: &[usize],
    x: &[f64],
    y: &[f64],
    wx: &mut [f64],
    wy: &mut [f64],
) {
    let n = a.len();
    let (b, wx, wy) = (&b[..n], &mut wx[..n], &mut wy[..n]);
    for i in 0..n {
        let (ia, ib) = (a[i], b[i]);
        debug_assert!(ia < x.len() && ib < x.len() && x.len() == y.len());
        // SAFETY: spring endpoints are validated point indices (see above).
        unsafe {
            wx[i] = x.get_unchecked(ia) - x.get_unchecked(ib);
            wy[i] = y.get_unchecked(ia) - y.get_unchecked(ib);
        }
    }
}

super::simd::kernel! {
    /// Spring forces from known geometry: `f = (d − L) · k / d`, times `w`.
    fn spring_force_kernel(wx: &[f64], wy: &[f64], dist: &[f64], rest: &[f64], k: &[f64],
        out_x: &mut [f64], out_y: &mut [f64]) {
        let n = wx.len();
        let (wy, dist, rest, k) = (&wy[..n], &dist[..n], &rest[..n], &k[..n]);
        let (out_x, out_y) = (&mut out_x[..n], &mut out_y[..n]);
        for i in 0..n {
            let d = dist[i];
            let f = (d - rest[i]) * k[i] / d;
            out_x[i] = wx[i] * f;
            out_y[i] = wy[i] * f;
        }
    }
}

super::simd::kernel! {
    /// [`spring_vectors`] and the spring forces in one loop (same expressions,
    /// same bits). Every index in `a` and `b` must be below `x.len()` and `y.len()`.
    fn gathered_spring_force_kernel(a: &[usize], b: &[usize], x: &[f64], y: &[f64], rest: &[f64], k: &[f64],
        out_x: &mut [f64], out_y: &mut [f64]) {
        let n = a.len();
        let (b, rest, k) = (&b[..n], &rest[..n], &k[..n]);
        let (out_x, out_y) = (&mut out_x[..n], &mut out_y[..n]);
        for i in 0..n {
            let (ia, ib) = (a[i], b[i]);
            debug_assert!(ia < x.len() && ib < x.len() && x.len() == y.len());
            // SAFETY: spring endpoints are validated point indices
            // (`Simulator::from_model`).
            let (wx, wy) = unsafe {
                (
                    x.get_unchecked(ia) - x.get_unchecked(ib),
                    y.get_unchecked(ia) - y.get_unchecked(ib),
                )
            };
            let d = (wx * wx + wy * wy).sqrt();
            let f = (d - rest[i]) * k[i] / d;
            out_x[i] = wx * f;
            out_y[i] = wy * f;
        }
    }
}

impl ForceModel<'_> {
    /// Accelerations at stage state (x, y, vx, vy), written to (ax, ay).
    ///
    /// The order of every floating-point operation follows EvoGym's Eigen code:
    /// all spring forces are computed, then subtracted from their a-points in
    /// spring order, then added to their b-points in spring order.
    ///
    /// With `geometry_ready`, `s.wx`, `s.wy` and `s.dist` already hold the spring
    /// geometry at (x, y) (the rest-length update computed it at the same positions).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub fn accelerations(
        &self,
        x: &[f64],
        y: &[f64],
        vx: &[f64],
        vy: &[f64],
        ax: &mut [f64],
        ay: &mut [f64],
        s: &mut ForceScratch,
        geometry_ready: bool,
    ) {
        for r in self.edge_ranges {
            if geometry_ready {
                spring_force_kernel(
                    &s.wx[r.clone()],
                    &s.wy[r.clone()],
                    &s.dist[r.clone()],
                    &self.rest[r.clone()],
                    &self.stiffness[r.clone()],
                    &mut s.spring_fx[r.clone()],
                    &mut s.spring_fy[r.clone()],
                );
            } else {
                // Gathering the spring vectors inside the force loop lets the
                // loads overlap the square roots and divisions; the vectors
                // themselves are not needed after this stage.
                gathered_spring_force_kernel(
                    &self.spring_a[r.clone()],
                    &self.spring_b[r.clone()],
                    x,
                    y,
                    &self.rest[r.clone()],
                    &self.stiffness[r.clone()],
                    &mut s.spring_fx[r.clone()],
                    &mut s.spring_fy[r.clone()],
                );
            }
        }
        let inc = self.incidence;
        for r in self.point_ranges {
            let (sx, sy, fx, fy) = (
                &s.spring_fx[..],
                &s.spring_fy[..],
                &mut s.fx[..],
                &mut s.fy[..],
            );
            match (inc.a_degree, inc.b_degree) {
                (4, 4) => sum_terms::<4, 4>(inc, sx, sy, fx, fy, r.clone()),
                (4, 5) => sum_terms::<4, 5>(inc, sx, sy, fx, fy, r.clone()),
                (5, 4) => sum_terms::<5, 4>(inc, sx, sy, fx, fy, r.clone()),
                (5, 5) => sum_terms::<5, 5>(inc, sx, sy, fx, fy, r.clone()),
                _ => sum_terms_any(inc, sx, sy, fx, fy, r.clone()),
            }
        }
        for r in self.point_ranges {
            let r = r.clone();
            let below = point_force_kernel(
                self.unit_mass,
                &mut s.fx[r.clone()],
                &mut s.fy[r.clone()],
                &vx[r.clone()],
                &vy[r.clone()],
                &y[r.clone()],
                &self.mass[r.clone()],
                &self.contact_x[r.clone()],
                &self.contact_y[r.clone()],
                &mut ax[r.clone()],
                &mut ay[r.clone()],
            );
            if below {
                for i in r {
                    if y[i] < 0.0 {
                        // Ground plane y = 0: penalty and tanh friction, added last.
                        let n = y[i] * -GROUND_PENALTY;
                        let fy = s.fy[i] + n;
                        let t = (vx[i] * n * DYNAMIC_FRICTION).tanh();
                        let fx = s.fx[i] + (-10.0 * DYNAMIC_FRICTION) * (n * t);
                        ax[i] = fx / self.mass[i];
                        ay[i] = fy / self.mass[i];
                    }
                }
            }
        }
    }
}

super::simd::kernel! {
    /// Drag, gravity and contact added to the spring forces (left in `fx`, `fy`
    /// for the ground pass), and the accelerations of points above the ground.
    /// For those EvoGym adds a ground force of -0.0 in y (an identity) and +0.0 in
    /// x (which turns a -0.0 into +0.0). Returns whether any point is below y = 0.
    fn point_force_kernel(
        unit_mass: bool,
        fx: &mut [f64],
        fy: &mut [f64],
        vx: &[f64],
        vy: &[f64],
        y: &[f64],
        mass: &[f64],
        cx: &[f64],
        cy: &[f64],
        ax: &mut [f64],
        ay: &mut [f64],
    ) -> bool {
        let n = fx.len();
        let (fy, vx, vy, y, mass, cx, cy, ax, ay) =
            (&mut fy[..n], &vx[..n], &vy[..n], &y[..n], &mass[..n], &cx[..n], &cy[..n], &mut ax[..n], &mut ay[..n]);
        let mut any = false;
        for i in 0..n {
            let gx = fx[i] + vx[i] * -VISCOUS_DRAG + cx[i];
            let gy = fy[i] + vy[i] * -VISCOUS_DRAG + mass[i] * -GRAVITY + cy[i];
            fx[i] = gx;
            fy[i] = gy;
            if unit_mass {
                ax[i] = gx + 0.0;
                ay[i] = gy;
            } else {
                ax[i] = (gx + 0.0) / mass[i];
                ay[i] = gy / mass[i];
            }
            any |= y[i] < 0.0;
        }
        any
    }
}
