//! Actuation: goals from actions, and the per-substep rest-length relaxation.

use super::forces::ForceScratch;
use crate::model::Model;
use crate::state::SpringState;
use crate::voxel::{E_BOT, E_LEFT, E_RIGHT, E_TOP};
use crate::Material;
use std::ops::Range;

/// Fraction of the goal-minus-length gap the rest length closes each substep.
const CONVERGENCE: f64 = 0.006;

/// The two edges an actuator voxel drives: its top and bottom for a
/// horizontal actuator (they lengthen and shorten along x), its left and
/// right for a vertical one.
#[inline]
pub(crate) fn driven_edges(vox: &crate::voxel::Voxel) -> [usize; 2] {
    match vox.material {
        Material::HorizontalActuator => [vox.edges[E_TOP], vox.edges[E_BOT]],
        _ => [vox.edges[E_LEFT], vox.edges[E_RIGHT]],
    }
}

/// Sets the goals of the edges driven by `actuators` (voxel indices of one
/// object, in action order) from `actions` (`update_actuator_goals`):
/// `G = (Σ s_j) · (L0 / n)` over the actuators driving the edge.
pub(crate) fn set_goals(
    model: &Model,
    object: usize,
    actions: &[f64],
    springs: &mut SpringState,
    count: &mut Vec<u32>,
) {
    let obj = &model.objects[object];
    let driven = |v: usize| driven_edges(&obj.voxels[v]);
    count.clear();
    count.resize(model.n_edges(), 0);
    for &v in &obj.actuators {
        for e in driven(v) {
            springs.goal[e] = 0.0;
        }
    }
    for (&v, &s) in obj.actuators.iter().zip(actions) {
        for e in driven(v) {
            springs.goal[e] += s;
            count[e] += 1;
        }
    }
    for &v in &obj.actuators {
        for e in driven(v) {
            if count[e] > 0 {
                springs.goal[e] *= model.rest_length[e] / f64::from(count[e]);
                // Each edge is scaled once even if two actuators share it.
                count[e] = 0;
            }
        }
    }
}

/// `L ← d + 0.006 (G − d)` for every spring in `edges` (`update_actuators`).
/// The spring vectors at the current positions are in `g`; the lengths too
/// unless `fresh_lengths`, in which case they are computed and stored there
/// for the first RK4 stage.
#[inline(always)]
pub(crate) fn relax_rest_lengths(
    fresh_lengths: bool,
    g: &mut ForceScratch,
    s: &mut SpringState,
    edges: Range<usize>,
) {
    relax_kernel(
        fresh_lengths,
        &g.wx[edges.clone()],
        &g.wy[edges.clone()],
        &mut g.dist[edges.clone()],
        &s.goal[edges.clone()],
        &mut s.rest[edges],
    );
}

super::simd::kernel! {
    fn relax_kernel(fresh_lengths: bool, wx: &[f64], wy: &[f64], dist: &mut [f64], goal: &[f64], rest: &mut [f64]) {
        let n = dist.len();
        let (wx, wy, goal, rest) = (&wx[..n], &wy[..n], &goal[..n], &mut rest[..n]);
        for i in 0..n {
            // Spring length |w| (the same expression everywhere).
            let d = if fresh_lengths { (wx[i] * wx[i] + wy[i] * wy[i]).sqrt() } else { dist[i] };
            dist[i] = d;
            rest[i] = d + (goal[i] - d) * CONVERGENCE;
        }
    }
}
