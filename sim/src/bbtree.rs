//! Bounding-box trees over an object's surface voxels (`SimObject::compute_bb_tree`).
//!
//! The set of voxel pairs the broad phase reaches does not depend on the tree's
//! shape, but the order in which contact forces are summed does; the tree is
//! therefore built exactly as EvoGym builds it, hash-set orders included.

use crate::stdset::StdIntSet;
use crate::voxel::{
    Voxel, BL, BOT, BOT_LEFT, BOT_RIGHT, BR, LEFT, RIGHT, TL, TOP, TOP_LEFT, TOP_RIGHT, TR,
};

/// Axis-aligned box (closed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Aabb {
    pub min_x: f64,
    pub min_y: f64,
    pub max_x: f64,
    pub max_y: f64,
}

impl Aabb {
    /// Box of a voxel's four corners.
    #[inline]
    pub fn of_voxel(v: &Voxel, x: &[f64], y: &[f64]) -> Aabb {
        let p = v.points;
        // Eigen's rowwise min/max over the corners in order TL, TR, BR, BL.
        let (x0, x1, x2, x3) = (x[p[TL]], x[p[TR]], x[p[BR]], x[p[BL]]);
        let (y0, y1, y2, y3) = (y[p[TL]], y[p[TR]], y[p[BR]], y[p[BL]]);
        Aabb {
            min_x: x0.min(x1).min(x2).min(x3),
            min_y: y0.min(y1).min(y2).min(y3),
            max_x: x0.max(x1).max(x2).max(x3),
            max_y: y0.max(y1).max(y2).max(y3),
        }
    }

    /// Smallest box holding both.
    #[inline]
    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb {
            min_x: self.min_x.min(o.min_x),
            min_y: self.min_y.min(o.min_y),
            max_x: self.max_x.max(o.max_x),
            max_y: self.max_y.max(o.max_y),
        }
    }

    /// Closed overlap test (touching boxes overlap).
    #[inline]
    pub fn overlaps(&self, o: &Aabb) -> bool {
        !(self.min_x > o.max_x
            || self.max_x < o.min_x
            || self.min_y > o.max_y
            || self.max_y < o.min_y)
    }

    #[inline]
    pub fn area(&self) -> f64 {
        (self.max_x - self.min_x) * (self.max_y - self.min_y)
    }
}

/// A node of an object's bounding-box tree ([`crate::ObjectModel::tree_nodes`]):
/// a leaf holds a voxel, an inner node two children.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Node {
    /// Leaf over the voxel with this index in the object's voxel list.
    Leaf(usize),
    /// Inner node over two earlier nodes.
    Inner(usize, usize),
}

/// The tree: nodes in creation order (children before parents), root last.
#[derive(Clone, Debug, Default)]
pub(crate) struct BoxTree {
    pub nodes: Vec<Node>,
}

impl BoxTree {
    /// Index of the root node.
    pub fn root(&self) -> usize {
        self.nodes.len() - 1
    }

    /// Builds the tree from the surface voxels (indices into `voxels`, in
    /// EvoGym's order) and the initial positions.
    pub fn build(
        voxels: &[Voxel],
        surface: &[usize],
        grid_width: usize,
        x: &[f64],
        y: &[f64],
    ) -> BoxTree {
        let w = grid_width as i64;
        let mut nodes: Vec<Node> = Vec::new();
        let mut boxes: Vec<Aabb> = Vec::new();
        let mut finished: Vec<bool> = Vec::new();
        let mut neighbors: Vec<StdIntSet> = Vec::new();
        let leaf_of_grid: std::collections::HashMap<i64, usize> = surface
            .iter()
            .enumerate()
            .map(|(leaf, &v)| (voxels[v].grid_index as i64, leaf))
            .collect();
        for &v in surface {
            nodes.push(Node::Leaf(v));
            boxes.push(Aabb::of_voxel(&voxels[v], x, y));
            finished.push(false);
            neighbors.push(StdIntSet::new());
        }
        for (leaf, &v) in surface.iter().enumerate() {
            let g = voxels[v].grid_index as i64;
            let f = voxels[v].neighbors;
            let mut link = |flag: usize, other: i64| {
                if f[flag] {
                    if let Some(&o) = leaf_of_grid.get(&other) {
                        neighbors[leaf].insert(o);
                    }
                }
            };
            link(TOP, g - w);
            link(BOT, g + w);
            link(LEFT, g - 1);
            link(RIGHT, g + 1);
            if !neighbors[leaf].is_empty() {
                continue;
            }
            let mut link = |flag: usize, other: i64| {
                if f[flag] {
                    if let Some(&o) = leaf_of_grid.get(&other) {
                        neighbors[leaf].insert(o);
                    }
                }
            };
            link(TOP_LEFT, g - w - 1);
            link(TOP_RIGHT, g - w + 1);
            link(BOT_LEFT, g + w - 1);
            link(BOT_RIGHT, g + w + 1);
        }
        loop {
            let mut best: Option<(usize, usize)> = None;
            let mut min_area = f64::MAX;
            for i in 0..nodes.len() {
                if finished[i] {
                    continue;
                }
                for nbr in neighbors[i].iter() {
                    if finished[nbr] {
                        continue;
                    }
                    let area = boxes[i].union(&boxes[nbr]).area();
                    if area < min_area {
                        min_area = area;
                        best = Some((i, nbr));
                    }
                }
            }
            if best.is_none() {
                for i in 0..nodes.len() {
                    if finished[i] {
                        continue;
                    }
                    for j in 0..nodes.len() {
                        if finished[j] || i == j {
                            continue;
                        }
                        let area = boxes[i].union(&boxes[j]).area();
                        if area < min_area {
                            min_area = area;
                            best = Some((i, j));
                        }
                    }
                }
            }
            let Some((a, b)) = best else { break };
            let new = nodes.len();
            nodes.push(Node::Inner(a, b));
            boxes.push(boxes[a].union(&boxes[b]));
            finished.push(false);
            let mut set = StdIntSet::new();
            for k in neighbors[a].iter() {
                set.insert(k);
            }
            for k in neighbors[b].iter() {
                set.insert(k);
            }
            finished[a] = true;
            finished[b] = true;
            set.remove(a);
            set.remove(b);
            for k in set.iter() {
                neighbors[k].remove(a);
                neighbors[k].remove(b);
                neighbors[k].insert(new);
            }
            neighbors.push(set);
        }
        BoxTree { nodes }
    }
}
