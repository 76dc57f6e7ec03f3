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
    pub contact_x: &'a [f64],
    pub contact_y: &'a [f64],
    /// Springs that can influence a moving point.
    pub edge_ranges: &'a [Range<usize>],
    /// Points that can move.
    pub point_ranges: &'a [Range<usize>],
    /// Springs incident to each point, in the order their forces are summed.
    pub incidence: &'a Incidence,
}

/// For every point, the springs it is the a-end of, then those it is the b-end
/// of, each in spring order: EvoGym subtracts all a-side spring forces in spring
/// order, then adds all b-side ones, so summing each point's list in this order
/// gives the same bits while keeping the running sum in a register.
#[derive(Clone, Debug, Default)]
pub(crate) struct Incidence {
    /// `a_edges[a_start[p]..a_start[p + 1]]`: springs whose a-end is p.
    a_start: Vec<usize>,
    a_edges: Vec<usize>,
    /// Likewise for b-ends.
    b_start: Vec<usize>,
    b_edges: Vec<usize>,
}

impl Incidence {
    /// Incidence of the springs in `edge_ranges` over `n_points` points.
    pub fn new(spring_a: &[usize], spring_b: &[usize], edge_ranges: &[Range<usize>], n_points: usize) -> Incidence {
        let build = |ends: &[usize]| {
            let mut lists = vec![Vec::new(); n_points];
            for r in edge_ranges {
                for e in r.clone() {
                    lists[ends[e]].push(e);
                }
            }
            let mut start = Vec::with_capacity(n_points + 1);
            let mut edges = Vec::new();
            start.push(0);
            for l in lists {
                edges.extend(l);
                start.push(edges.len());
            }
            (start, edges)
        };
        let (a_start, a_edges) = build(spring_a);
        let (b_start, b_edges) = build(spring_b);
        Incidence { a_start, a_edges, b_start, b_edges }
    }
}

/// Per-spring and per-point scratch for one evaluation.
#[derive(Clone, Debug, Default)]
pub(crate) struct ForceScratch {
    pub wx: Vec<f64>,
    pub wy: Vec<f64>,
    /// Spring lengths |w| of the current stage.
    pub dist: Vec<f64>,
    pub spring_fx: Vec<f64>,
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
            spring_fx: vec![0.0; n_edges],
            spring_fy: vec![0.0; n_edges],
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
pub(crate) fn spring_vectors(a: &[usize], b: &[usize], x: &[f64], y: &[f64], wx: &mut [f64], wy: &mut [f64]) {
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

super::simd::dispatch! {
    fn spring_length_kernel(wx: &[f64], wy: &[f64], dist: &mut [f64]) {
        let n = wx.len();
        let (wy, dist) = (&wy[..n], &mut dist[..n]);
        for i in 0..n {
            dist[i] = (wx[i] * wx[i] + wy[i] * wy[i]).sqrt();
        }
    }
}

/// Spring vectors and lengths of every spring in `ranges` at positions (x, y).
pub(crate) fn spring_geometry(spring_a: &[usize], spring_b: &[usize], ranges: &[Range<usize>], x: &[f64], y: &[f64], s: &mut ForceScratch) {
    for r in ranges {
        spring_vectors(&spring_a[r.clone()], &spring_b[r.clone()], x, y, &mut s.wx[r.clone()], &mut s.wy[r.clone()]);
        spring_length_kernel(&s.wx[r.clone()], &s.wy[r.clone()], &mut s.dist[r.clone()]);
    }
}

super::simd::dispatch! {
    fn spring_force_kernel(wx: &[f64], wy: &[f64], dist: &[f64], rest: &[f64], k: &[f64], fx: &mut [f64], fy: &mut [f64]) {
        let n = wx.len();
        let (wy, dist, rest, k, fx, fy) = (&wy[..n], &dist[..n], &rest[..n], &k[..n], &mut fx[..n], &mut fy[..n]);
        for i in 0..n {
            let d = dist[i];
            let f = (d - rest[i]) * k[i] / d;
            fx[i] = wx[i] * f;
            fy[i] = wy[i] * f;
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
    #[inline]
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
        if !geometry_ready {
            spring_geometry(self.spring_a, self.spring_b, self.edge_ranges, x, y, s);
        }
        for r in self.edge_ranges {
            spring_force_kernel(
                &s.wx[r.clone()],
                &s.wy[r.clone()],
                &s.dist[r.clone()],
                &self.rest[r.clone()],
                &self.stiffness[r.clone()],
                &mut s.spring_fx[r.clone()],
                &mut s.spring_fy[r.clone()],
            );
        }
        let inc = self.incidence;
        let (sfx, sfy) = (&s.spring_fx[..], &s.spring_fy[..]);
        for r in self.point_ranges {
            for p in r.clone() {
                let (mut gx, mut gy) = (0.0, 0.0);
                // SAFETY: `Incidence::new` stores only spring indices below the
                // spring count and one start offset per point plus one.
                unsafe {
                    let (a0, a1) = (*inc.a_start.get_unchecked(p), *inc.a_start.get_unchecked(p + 1));
                    for k in a0..a1 {
                        let e = *inc.a_edges.get_unchecked(k);
                        gx -= *sfx.get_unchecked(e);
                        gy -= *sfy.get_unchecked(e);
                    }
                    let (b0, b1) = (*inc.b_start.get_unchecked(p), *inc.b_start.get_unchecked(p + 1));
                    for k in b0..b1 {
                        let e = *inc.b_edges.get_unchecked(k);
                        gx += *sfx.get_unchecked(e);
                        gy += *sfy.get_unchecked(e);
                    }
                }
                s.fx[p] = gx;
                s.fy[p] = gy;
            }
        }
        for r in self.point_ranges {
            let r = r.clone();
            let below = point_force_kernel(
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

/// Drag, gravity and contact added to the spring forces (left in `fx`, `fy`
/// for the ground pass), and the accelerations of points above the ground.
/// For those EvoGym adds a ground force of -0.0 in y (an identity) and +0.0 in
/// x (which turns a -0.0 into +0.0). Returns whether any point is below y = 0.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn point_force_kernel(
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
    let mut below = false;
    point_force_kernel_impl(fx, fy, vx, vy, y, mass, cx, cy, ax, ay, &mut below);
    below
}

super::simd::dispatch! {
    fn point_force_kernel_impl(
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
        below: &mut bool,
    ) {
        let n = fx.len();
        let (fy, vx, vy, y, mass, cx, cy, ax, ay) =
            (&mut fy[..n], &vx[..n], &vy[..n], &y[..n], &mass[..n], &cx[..n], &cy[..n], &mut ax[..n], &mut ay[..n]);
        let mut any = false;
        for i in 0..n {
            let gx = fx[i] + vx[i] * -VISCOUS_DRAG + cx[i];
            let gy = fy[i] + vy[i] * -VISCOUS_DRAG + mass[i] * -GRAVITY + cy[i];
            fx[i] = gx;
            fy[i] = gy;
            ax[i] = (gx + 0.0) / mass[i];
            ay[i] = gy / mass[i];
            any |= y[i] < 0.0;
        }
        *below = any;
    }
}
