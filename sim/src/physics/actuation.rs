//! Actuation: goals from actions, and the per-substep rest-length relaxation.

use crate::model::{Model, E_BOT, E_LEFT, E_RIGHT, E_TOP};
use crate::state::SpringState;
use crate::Material;
use std::ops::Range;

/// Fraction of the goal-minus-length gap the rest length closes each substep.
const CONVERGENCE: f64 = 0.006;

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
    let driven = |v: usize| {
        let vox = &obj.voxels[v];
        match vox.material {
            Material::HorizontalActuator => [vox.edges[E_TOP], vox.edges[E_BOT]],
            _ => [vox.edges[E_LEFT], vox.edges[E_RIGHT]],
        }
    };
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

/// `L ← d + 0.006 (G − d)` for every spring in `edges` (`update_actuators`),
/// with the lengths `d` at the current positions already in `dist`.
#[inline(always)]
pub(crate) fn relax_rest_lengths(dist: &[f64], s: &mut SpringState, edges: Range<usize>) {
    relax_kernel(
        &dist[edges.clone()],
        &s.goal[edges.clone()],
        &mut s.rest[edges],
    );
}

super::simd::kernel! {
    fn relax_kernel(dist: &[f64], goal: &[f64], rest: &mut [f64]) {
        let n = dist.len();
        let (goal, rest) = (&goal[..n], &mut rest[..n]);
        for i in 0..n {
            let d = dist[i];
            rest[i] = d + (goal[i] - d) * CONVERGENCE;
        }
    }
}
