//! The layout of a voxel: its corner points, side springs and neighbour
//! flags, in EvoGym's slot orders. Shared by construction (`model`) and the
//! bounding-box trees (`bbtree`), which both build on it; it depends on
//! neither.

use crate::material::Material;

/// Neighbour flag slots, in EvoGym's order.
pub(crate) const TOP: usize = 0;
pub(crate) const BOT: usize = 1;
pub(crate) const LEFT: usize = 2;
pub(crate) const RIGHT: usize = 3;
pub(crate) const TOP_LEFT: usize = 4;
pub(crate) const TOP_RIGHT: usize = 5;
pub(crate) const BOT_LEFT: usize = 6;
pub(crate) const BOT_RIGHT: usize = 7;

/// Corner slots of [`Voxel::points`].
pub(crate) const TL: usize = 0;
pub(crate) const TR: usize = 1;
pub(crate) const BR: usize = 2;
pub(crate) const BL: usize = 3;

/// Side slots of [`Voxel::edges`].
pub(crate) const E_TOP: usize = 0;
pub(crate) const E_RIGHT: usize = 1;
pub(crate) const E_BOT: usize = 2;
pub(crate) const E_LEFT: usize = 3;

/// One non-empty voxel of an object.
#[derive(Clone, Debug, PartialEq)]
pub struct Voxel {
    /// Flat index `row * width + col` in the object's top-row-first grid.
    pub grid_index: usize,
    /// Material.
    pub material: Material,
    /// Global point indices of the corners: top-left, top-right, bottom-right, bottom-left.
    pub points: [usize; 4],
    /// Global spring indices of the sides: top, right, bottom, left.
    pub edges: [usize; 4],
    /// Connection flags: top, bottom, left, right, top-left, top-right, bottom-left, bottom-right.
    pub neighbors: [bool; 8],
}
