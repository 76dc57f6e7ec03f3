//! Construction: from a [`World`] to point masses, springs, voxels and trees,
//! with EvoGym's exact orders (`ObjectCreator.cpp`, `SimObject.cpp`).
//!
//! Everything here is static for the life of a simulator: the [`Model`] is
//! built once and shared by every substep; the moving state lives in
//! [`crate::state::PointState`] and [`crate::state::SpringState`].

use crate::bbtree::BoxTree;
use crate::material::{Material, RIGID_AXIS_K};
use crate::stdset::StdIntSet;
pub use crate::voxel::Voxel;
use crate::voxel::{
    BL, BOT, BOT_LEFT, BOT_RIGHT, BR, E_BOT, E_LEFT, E_RIGHT, E_TOP, LEFT, RIGHT, TL, TOP,
    TOP_LEFT, TOP_RIGHT, TR,
};
use crate::world::{World, WorldError};
use std::ops::Range;

/// Voxel edge length in simulator units (EvoGym `cell_size`).
pub const VOXEL_SIZE: f64 = 0.1;

/// One simulated object (robot, terrain, box), with its index ranges.
#[derive(Clone, Debug)]
pub struct ObjectModel {
    /// Object name.
    pub name: String,
    /// True if the object holds an actuator.
    pub is_robot: bool,
    /// Grid width (columns).
    pub grid_width: usize,
    /// Grid height (rows).
    pub grid_height: usize,
    /// Placement of the grid's bottom-left cell (world voxels).
    pub placement: (usize, usize),
    /// Its points, a contiguous range of the global point array.
    pub points: Range<usize>,
    /// Its springs, a contiguous range of the global spring array.
    pub edges: Range<usize>,
    /// Non-empty voxels in row-major order (top row first).
    pub voxels: Vec<Voxel>,
    /// Indices into `voxels` of the surface voxels, in EvoGym's (hash-set) order.
    pub surface: Vec<usize>,
    /// Bounding-box tree over the surface voxels.
    pub(crate) tree: BoxTree,
    /// Indices into `voxels` of the actuators, in action order (row-major).
    pub actuators: Vec<usize>,
    /// False when every point of the object is fixed: nothing it does can move anything.
    pub(crate) moves: bool,
}

impl ObjectModel {
    /// The bounding-box tree over the surface voxels: nodes in creation
    /// order (children before parents, root last), leaves naming indices
    /// into `voxels`.
    pub fn tree_nodes(&self) -> &[crate::TreeNode] {
        &self.tree.nodes
    }

    /// Index of the tree's root node.
    pub fn tree_root(&self) -> usize {
        self.tree.root()
    }

    /// Grid indices of the actuators, in action order.
    pub fn actuator_grid_indices(&self) -> Vec<usize> {
        self.actuators
            .iter()
            .map(|&v| self.voxels[v].grid_index)
            .collect()
    }
}

/// Static description of a whole simulation: points, springs and objects.
#[derive(Clone, Debug)]
pub struct Model {
    /// Objects in load order (robots first, then by name).
    pub objects: Vec<ObjectModel>,
    /// Initial point positions, x.
    pub initial_x: Vec<f64>,
    /// Initial point positions, y.
    pub initial_y: Vec<f64>,
    /// Point masses (all 1.0 in EvoGym).
    pub mass: Vec<f64>,
    /// Whether each point is fixed (a corner of a FIXED voxel).
    pub fixed: Vec<bool>,
    /// Spring endpoint a.
    pub spring_a: Vec<usize>,
    /// Spring endpoint b.
    pub spring_b: Vec<usize>,
    /// Material rest length of each spring.
    pub rest_length: Vec<f64>,
    /// Stiffness of each spring.
    pub stiffness: Vec<f64>,
    /// Whether each spring lies on an object's surface.
    pub on_surface: Vec<bool>,
}

impl Model {
    /// Builds the model of `world` (EvoGym's `EvoSim` constructor).
    pub fn build(world: &World) -> Result<Model, WorldError> {
        let mut order: Vec<usize> = (0..world.objects().len()).collect();
        // EvoGym sorts by (0 if robot else 1, name); Python compares str by code point,
        // as Rust's `str` ordering does.
        order.sort_by(|&a, &b| {
            let (oa, ob) = (&world.objects()[a], &world.objects()[b]);
            (!oa.is_robot(), oa.name.as_str()).cmp(&(!ob.is_robot(), ob.name.as_str()))
        });
        let mut m = Model {
            objects: Vec::new(),
            initial_x: Vec::new(),
            initial_y: Vec::new(),
            mass: Vec::new(),
            fixed: Vec::new(),
            spring_a: Vec::new(),
            spring_b: Vec::new(),
            rest_length: Vec::new(),
            stiffness: Vec::new(),
            on_surface: Vec::new(),
        };
        for i in order {
            let o = &world.objects()[i];
            m.add_object(&o.name, &o.body, &o.connections, o.x, o.y, o.is_robot());
        }
        Ok(m)
    }

    /// Number of points.
    pub fn n_points(&self) -> usize {
        self.initial_x.len()
    }

    /// Number of springs.
    pub fn n_edges(&self) -> usize {
        self.spring_a.len()
    }

    fn new_point(&mut self, x: f64, y: f64) -> usize {
        self.initial_x.push(x);
        self.initial_y.push(y);
        self.mass.push(1.0);
        self.fixed.push(false);
        self.initial_x.len() - 1
    }

    fn new_edge(&mut self, a: usize, b: usize, rest: f64, k: f64) -> usize {
        self.spring_a.push(a);
        self.spring_b.push(b);
        self.rest_length.push(rest);
        self.stiffness.push(k);
        self.on_surface.push(false);
        self.spring_a.len() - 1
    }

    /// `ObjectCreator::read_object_from_array` followed by surface and tree building.
    /// The world has already checked overlap and connectivity.
    fn add_object(
        &mut self,
        name: &str,
        body: &crate::Body,
        connections: &[(usize, usize)],
        px: usize,
        py: usize,
        is_robot: bool,
    ) {
        let w = body.width();
        let h = body.height();
        let n = w * h;
        let mut nb = vec![[false; 8]; n];
        for &(i, j) in connections {
            let (i, j) = if i > j { (j, i) } else { (i, j) };
            if j - i == 1 && w != 1 {
                nb[i][RIGHT] = true;
                nb[j][LEFT] = true;
            }
            if j - i == w {
                nb[i][BOT] = true;
                nb[j][TOP] = true;
            }
        }
        let start_x = px as f64 * VOXEL_SIZE;
        let start_y = py as f64 * VOXEL_SIZE;
        let max_y = start_y + h as f64 * VOXEL_SIZE;
        let point_start = self.n_points();
        let edge_start = self.n_edges();
        let mut pts: Vec<[Option<usize>; 4]> = vec![[None; 4]; n];
        let mut eds: Vec<[Option<usize>; 4]> = vec![[None; 4]; n];
        let cell = |x: usize, y: usize| y * w + x;
        for y in 0..h {
            for x in 0..w {
                let i = cell(x, y);
                if body.cells()[i] == Material::Empty {
                    continue;
                }
                let f = nb[i];
                let top = f[TOP].then(|| cell(x, y - 1));
                let bot = f[BOT].then(|| cell(x, y + 1));
                let left = f[LEFT].then(|| cell(x - 1, y));
                let right = f[RIGHT].then(|| cell(x + 1, y));
                let mut top_left = None;
                let mut top_right = None;
                let mut bot_left = None;
                let mut bot_right = None;
                if top.is_some_and(|t| nb[t][LEFT]) || left.is_some_and(|l| nb[l][TOP]) {
                    top_left = Some(cell(x - 1, y - 1));
                }
                if top.is_some_and(|t| nb[t][RIGHT]) || right.is_some_and(|r| nb[r][TOP]) {
                    top_right = Some(cell(x + 1, y - 1));
                }
                if bot.is_some_and(|b| nb[b][LEFT]) || left.is_some_and(|l| nb[l][BOT]) {
                    bot_left = Some(cell(x - 1, y + 1));
                }
                if bot.is_some_and(|b| nb[b][RIGHT]) || right.is_some_and(|r| nb[r][BOT]) {
                    bot_right = Some(cell(x + 1, y + 1));
                }
                nb[i][TOP_LEFT] = top_left.is_some();
                nb[i][TOP_RIGHT] = top_right.is_some();
                nb[i][BOT_LEFT] = bot_left.is_some();
                nb[i][BOT_RIGHT] = bot_right.is_some();
                // A corner comes from the last of (vertical, horizontal, diagonal)
                // neighbour that already has it, as in EvoGym.
                let tl = take_corner(&pts, [(top, BL), (left, TR), (top_left, BR)]);
                let tl = tl.unwrap_or_else(|| {
                    self.new_point(
                        start_x + x as f64 * VOXEL_SIZE,
                        max_y - y as f64 * VOXEL_SIZE,
                    )
                });
                pts[i][TL] = Some(tl);
                let tr = take_corner(&pts, [(top, BR), (right, TL), (top_right, BL)]);
                let tr = tr.unwrap_or_else(|| {
                    self.new_point(
                        start_x + (x + 1) as f64 * VOXEL_SIZE,
                        max_y - y as f64 * VOXEL_SIZE,
                    )
                });
                pts[i][TR] = Some(tr);
                let bl = take_corner(&pts, [(bot, TL), (left, BR), (bot_left, TR)]);
                let bl = bl.unwrap_or_else(|| {
                    self.new_point(
                        start_x + x as f64 * VOXEL_SIZE,
                        max_y - (y + 1) as f64 * VOXEL_SIZE,
                    )
                });
                pts[i][BL] = Some(bl);
                let br = take_corner(&pts, [(bot, TR), (right, BL), (bot_right, TL)]);
                let br = br.unwrap_or_else(|| {
                    self.new_point(
                        start_x + (x + 1) as f64 * VOXEL_SIZE,
                        max_y - (y + 1) as f64 * VOXEL_SIZE,
                    )
                });
                pts[i][BR] = Some(br);

                let et = top.and_then(|t| eds[t][E_BOT]);
                let et = et.unwrap_or_else(|| self.new_edge(tl, tr, VOXEL_SIZE, RIGID_AXIS_K));
                eds[i][E_TOP] = Some(et);
                // EvoGym's bottom-edge reuse test reads the (unvisited) lower voxel, so
                // the bottom edge is always new; the lower voxel reuses it as its top.
                let eb = self.new_edge(bl, br, VOXEL_SIZE, RIGID_AXIS_K);
                eds[i][E_BOT] = Some(eb);
                let el = left.and_then(|l| eds[l][E_RIGHT]);
                let el = el.unwrap_or_else(|| self.new_edge(tl, bl, VOXEL_SIZE, RIGID_AXIS_K));
                eds[i][E_LEFT] = Some(el);
                let er = right.and_then(|r| eds[r][E_LEFT]);
                let er = er.unwrap_or_else(|| self.new_edge(tr, br, VOXEL_SIZE, RIGID_AXIS_K));
                eds[i][E_RIGHT] = Some(er);
            }
        }
        let diagonal = (VOXEL_SIZE * VOXEL_SIZE + VOXEL_SIZE * VOXEL_SIZE).sqrt();
        let mut voxels = Vec::new();
        for (i, &mat) in body.cells().iter().enumerate() {
            if mat == Material::Empty {
                continue;
            }
            let p = pts[i].map(|p| p.expect("every corner of a voxel is assigned"));
            let e = eds[i].map(|e| e.expect("every side of a voxel is assigned"));
            if let Some(k) = mat.axis_stiffness_override() {
                for &edge in &e {
                    self.stiffness[edge] = k;
                }
            }
            let kd = mat.diagonal_stiffness();
            self.new_edge(p[TR], p[BL], diagonal, kd);
            self.new_edge(p[TL], p[BR], diagonal, kd);
            voxels.push(Voxel {
                grid_index: i,
                material: mat,
                points: p,
                edges: e,
                neighbors: nb[i],
            });
        }
        for v in &voxels {
            if v.material == Material::Fixed {
                for &p in &v.points {
                    self.fixed[p] = true;
                }
            }
        }
        let actuators = voxels
            .iter()
            .enumerate()
            .filter(|(_, v)| v.material.is_actuator())
            .map(|(i, _)| i)
            .collect();
        let points = point_start..self.n_points();
        let edges = edge_start..self.n_edges();
        let surface = self.mark_surface(&voxels);
        let tree = BoxTree::build(&voxels, &surface, w, &self.initial_x, &self.initial_y);
        let moves = points.clone().any(|p| !self.fixed[p]);
        self.objects.push(ObjectModel {
            name: name.to_string(),
            is_robot,
            grid_width: w,
            grid_height: h,
            placement: (px, py),
            points,
            edges,
            voxels,
            surface,
            tree,
            actuators,
            moves,
        });
    }

    /// `SimObject::compute_surface` and the outward orientation of surface edges.
    /// Returns the surface voxels in libstdc++ hash-set order.
    fn mark_surface(&mut self, voxels: &[Voxel]) -> Vec<usize> {
        let mut surface = StdIntSet::new();
        for (i, v) in voxels.iter().enumerate() {
            // (neighbour flag, side, outward reference direction)
            let sides = [
                (TOP, E_TOP, (0.0, 1.0)),
                (BOT, E_BOT, (0.0, -1.0)),
                (LEFT, E_LEFT, (-1.0, 0.0)),
                (RIGHT, E_RIGHT, (1.0, 0.0)),
            ];
            for (flag, side, (rx, ry)) in sides {
                if v.neighbors[flag] {
                    continue;
                }
                surface.insert(i);
                let e = v.edges[side];
                if self.on_surface[e] {
                    continue;
                }
                self.on_surface[e] = true;
                let (a, b) = (self.spring_a[e], self.spring_b[e]);
                let dx = self.initial_x[b] - self.initial_x[a];
                let dy = self.initial_y[b] - self.initial_y[a];
                // Normal R90(b - a) must point out of the object.
                let dot: f64 = rx * -dy + ry * dx;
                if dot < 0.0 {
                    self.spring_a[e] = b;
                    self.spring_b[e] = a;
                }
            }
        }
        surface.iter().collect()
    }
}

/// The corner a voxel takes over from already visited neighbours: the last of
/// the candidates (vertical, horizontal, diagonal) that has it, as in EvoGym.
fn take_corner(pts: &[[Option<usize>; 4]], cands: [(Option<usize>, usize); 3]) -> Option<usize> {
    let mut got = None;
    for (c, slot) in cands {
        if let Some(p) = c.and_then(|c| pts[c][slot]) {
            got = Some(p);
        }
    }
    got
}
