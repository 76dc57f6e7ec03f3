//! The substep pipeline, one stage per module, in EvoGym's order:
//!
//! 1. `contact`: bounding boxes, broad phase, point-in-voxel penalty forces
//!    (frozen for the substep) and the self-overlap count;
//! 2. `actuation`: rest lengths relax toward the actuation goals;
//! 3. `integrate`: classical RK4 over springs, drag, gravity, contact and the
//!    ground plane (`forces`);
//! 4. `constraints`: strain limiting;
//! 5. true velocity (finite difference of the substep).

pub(crate) mod actuation;
pub(crate) mod constraints;
pub(crate) mod contact;
pub(crate) mod forces;
pub(crate) mod integrate;
mod simd;

/// Physics substep length (s).
pub const DT: f64 = 1.0e-4;
/// Substeps per environment step.
pub const SUBSTEPS_PER_STEP: usize = 30;
