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
}

/// Per-spring and per-point scratch for one evaluation.
#[derive(Clone, Debug, Default)]
pub(crate) struct ForceScratch {
    pub spring_fx: Vec<f64>,
    pub spring_fy: Vec<f64>,
    pub fx: Vec<f64>,
    pub fy: Vec<f64>,
}

impl ForceScratch {
    pub fn new(n_points: usize, n_edges: usize) -> ForceScratch {
        ForceScratch {
            spring_fx: vec![0.0; n_edges],
            spring_fy: vec![0.0; n_edges],
            fx: vec![0.0; n_points],
            fy: vec![0.0; n_points],
        }
    }
}

impl ForceModel<'_> {
    /// Accelerations at stage state (x, y, vx, vy), written to (ax, ay).
    ///
    /// The order of every floating-point operation follows EvoGym's Eigen code:
    /// all spring forces are computed, then subtracted from their a-points in
    /// spring order, then added to their b-points in spring order.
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
    ) {
        for r in self.point_ranges {
            s.fx[r.clone()].fill(0.0);
            s.fy[r.clone()].fill(0.0);
        }
        for r in self.edge_ranges {
            let a = &self.spring_a[r.clone()];
            let b = &self.spring_b[r.clone()];
            let k = &self.stiffness[r.clone()];
            let rest = &self.rest[r.clone()];
            let sfx = &mut s.spring_fx[r.clone()];
            let sfy = &mut s.spring_fy[r.clone()];
            for i in 0..a.len() {
                let wx = x[a[i]] - x[b[i]];
                let wy = y[a[i]] - y[b[i]];
                let d = (wx * wx + wy * wy).sqrt();
                let f = (d - rest[i]) * k[i] / d;
                sfx[i] = wx * f;
                sfy[i] = wy * f;
            }
        }
        for r in self.edge_ranges {
            for e in r.clone() {
                let a = self.spring_a[e];
                s.fx[a] -= s.spring_fx[e];
                s.fy[a] -= s.spring_fy[e];
            }
        }
        for r in self.edge_ranges {
            for e in r.clone() {
                let b = self.spring_b[e];
                s.fx[b] += s.spring_fx[e];
                s.fy[b] += s.spring_fy[e];
            }
        }
        for r in self.point_ranges {
            for i in r.clone() {
                let mut fx = s.fx[i] + vx[i] * -VISCOUS_DRAG;
                let mut fy = s.fy[i] + vy[i] * -VISCOUS_DRAG;
                fy += self.mass[i] * -GRAVITY;
                fx += self.contact_x[i];
                fy += self.contact_y[i];
                // Ground plane y = 0; for points above it EvoGym adds -0.0 to y and
                // +0.0 to x, which only matters for the sign of a zero force.
                if y[i] < 0.0 {
                    let n = y[i] * -GROUND_PENALTY;
                    fy += n;
                    let t = (vx[i] * n * DYNAMIC_FRICTION).tanh();
                    fx += (-10.0 * DYNAMIC_FRICTION) * (n * t);
                } else {
                    fy += -0.0;
                    fx += 0.0;
                }
                ax[i] = fx / self.mass[i];
                ay[i] = fy / self.mass[i];
            }
        }
    }
}
