//! Voxel materials (EvoGym's cell types) and their spring constants.

use serde::{Deserialize, Serialize};

/// The material of one voxel, with EvoGym's numeric codes (`utils.py` `VOXEL_TYPES`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Material {
    /// No voxel (code 0).
    Empty = 0,
    /// Stiff passive voxel, additionally strain-limited to ±3 % (code 1).
    Rigid = 1,
    /// Soft passive voxel (code 2).
    Soft = 2,
    /// Horizontal actuator: drives its top and bottom springs (code 3).
    HorizontalActuator = 3,
    /// Vertical actuator: drives its left and right springs (code 4).
    VerticalActuator = 4,
    /// Terrain voxel whose four corners never move (code 5).
    Fixed = 5,
}

/// Axis spring constant every axis edge is created with (EvoGym: `3e8 / 3.5`).
pub(crate) const RIGID_AXIS_K: f64 = 300000000.0 / 3.5;
const RIGID_DIAGONAL_K: f64 = RIGID_AXIS_K / 2.0;
const ACTUATOR_AXIS_K: f64 = 300000000.0 / 5.0;
const ACTUATOR_DIAGONAL_K: f64 = ACTUATOR_AXIS_K / 2.0;
const SOFT_AXIS_K: f64 = 300000000.0 / 6.0;
const SOFT_DIAGONAL_K: f64 = SOFT_AXIS_K / 4.0;

impl Material {
    /// All materials in code order.
    pub const ALL: [Material; 6] = [
        Material::Empty,
        Material::Rigid,
        Material::Soft,
        Material::HorizontalActuator,
        Material::VerticalActuator,
        Material::Fixed,
    ];

    /// Decodes EvoGym's numeric code; `None` for an unknown code.
    pub fn from_code(code: i64) -> Option<Material> {
        usize::try_from(code)
            .ok()
            .and_then(|c| Material::ALL.get(c).copied())
    }

    /// EvoGym's numeric code.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// True for the two actuator materials.
    pub fn is_actuator(self) -> bool {
        matches!(
            self,
            Material::HorizontalActuator | Material::VerticalActuator
        )
    }

    /// The constant this material writes onto its four axis edges, if it overwrites them.
    /// Rigid and fixed voxels write nothing (their edges keep the creation constant).
    pub(crate) fn axis_stiffness_override(self) -> Option<f64> {
        match self {
            Material::Soft => Some(SOFT_AXIS_K),
            Material::HorizontalActuator | Material::VerticalActuator => Some(ACTUATOR_AXIS_K),
            _ => None,
        }
    }

    /// Spring constant of this material's two diagonal edges.
    pub(crate) fn diagonal_stiffness(self) -> f64 {
        match self {
            Material::Soft => SOFT_DIAGONAL_K,
            Material::HorizontalActuator | Material::VerticalActuator => ACTUATOR_DIAGONAL_K,
            _ => RIGID_DIAGONAL_K,
        }
    }
}
