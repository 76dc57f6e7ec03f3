//! Worlds: named voxel objects placed on an integer grid (EvoGym's `EvoWorld`).
//!
//! A [`World`] is pure description; [`crate::Simulator::new`] turns it into point
//! masses and springs. Placement and overlap rules follow `evogym/world.py`.

use crate::body::{Body, BodyError};
use crate::material::Material;
use thiserror::Error;

/// Why a world or one of its objects was rejected.
#[derive(Debug, Error)]
pub enum WorldError {
    /// An object name used twice.
    #[error("{source_name}: duplicate object name {name:?}")]
    DuplicateName {
        /// File or world the object came from.
        source_name: String,
        /// The repeated name.
        name: String,
    },
    /// The object's bounding box covers a non-empty cell of an earlier object.
    #[error("{source_name}: object {name:?} at ({x}, {y}) overlaps object {other:?} at world cell ({cell_x}, {cell_y})")]
    Overlap {
        /// File or world the object came from.
        source_name: String,
        /// The new object.
        name: String,
        /// Its placement x (voxels).
        x: usize,
        /// Its placement y (voxels, from the bottom).
        y: usize,
        /// The object already there.
        other: String,
        /// First overlapping world cell x.
        cell_x: usize,
        /// First overlapping world cell y (from the bottom).
        cell_y: usize,
    },
    /// The object's body or connections are invalid.
    #[error("{source_name}: object {name:?}: {error}")]
    Body {
        /// File or world the object came from.
        source_name: String,
        /// The object.
        name: String,
        /// What is wrong.
        error: BodyError,
    },
    /// The object's voxels do not form one connected piece.
    #[error("{source_name}: object {name:?} is not one 4-connected piece through its connections")]
    NotConnected {
        /// File or world the object came from.
        source_name: String,
        /// The object.
        name: String,
    },
    /// The object has no voxels at all.
    #[error("{source_name}: object {name:?} has no voxels")]
    EmptyObject {
        /// File or world the object came from.
        source_name: String,
        /// The object.
        name: String,
    },
    /// A world file that is not valid JSON or misses/mistypes a field.
    #[error("{source_name}: {field}: {message}")]
    Format {
        /// The file.
        source_name: String,
        /// JSON path of the offending field, e.g. `objects.ground.indices[3]`.
        field: String,
        /// What is wrong, including the offending value.
        message: String,
    },
    /// A world file could not be read.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        error: std::io::Error,
    },
    /// No built-in terrain under that name.
    #[error("unknown environment {name:?}; built-in terrains: {valid}")]
    UnknownTerrain {
        /// The name asked for.
        name: String,
        /// Comma-separated list of valid names.
        valid: String,
    },
}

/// One object of a world: a body placed with the bottom-left cell of its whole grid
/// at world voxel `(x, y)` (y counted from the bottom).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorldObject {
    /// Unique name (`"robot"`, `"ground"`, `"package"`, ...).
    pub name: String,
    /// World voxel x of the grid's left column.
    pub x: usize,
    /// World voxel y of the grid's bottom row.
    pub y: usize,
    /// The voxel grid, top row first.
    pub body: Body,
    /// Connected cell pairs as flat top-row-first indices into `body`.
    pub connections: Vec<(usize, usize)>,
}

impl WorldObject {
    /// True if the object holds an actuator (EvoGym's definition of a robot).
    pub fn is_robot(&self) -> bool {
        self.body.is_robot()
    }
}

/// A set of named objects on a voxel grid that grows as objects are added
/// (EvoGym's `EvoWorld`).
///
/// ```
/// use preco_sim::{Body, World};
/// let mut world = World::builtin("Walker-v0").unwrap();
/// let robot = Body::from_codes(&[vec![3, 3, 3], vec![3, 3, 3], vec![3, 3, 3]]).unwrap();
/// world.add_object("robot", robot, None, 1, 1).unwrap();
/// assert_eq!(world.objects().len(), 2);
/// ```
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct World {
    width: usize,
    height: usize,
    /// Material per world cell, row 0 = bottom row.
    grid: Vec<Material>,
    /// Which object owns each world cell (index into `objects`), `usize::MAX` if none.
    owner: Vec<usize>,
    objects: Vec<WorldObject>,
    source_name: String,
}

impl Default for World {
    fn default() -> Self {
        World::new("world")
    }
}

impl World {
    /// An empty 1×1 world; `source_name` labels error messages (a file name, a task).
    pub fn new(source_name: &str) -> World {
        World {
            width: 1,
            height: 1,
            grid: vec![Material::Empty],
            owner: vec![usize::MAX],
            objects: Vec::new(),
            source_name: source_name.to_string(),
        }
    }

    /// World width in voxels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// World height in voxels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The label used in error messages.
    pub fn source_name(&self) -> &str {
        &self.source_name
    }

    /// The objects in insertion order.
    pub fn objects(&self) -> &[WorldObject] {
        &self.objects
    }

    /// Material of world cell `(x, y)` (y from the bottom); empty outside the grid.
    pub fn cell(&self, x: usize, y: usize) -> Material {
        if x < self.width && y < self.height {
            self.grid[y * self.width + x]
        } else {
            Material::Empty
        }
    }

    /// Adds `body` with its bottom-left cell at `(x, y)` (EvoGym's `add_from_array`).
    ///
    /// `connections` are flat top-row-first index pairs; `None` means full
    /// connectivity. The object's whole bounding box (empty border included) must
    /// cover only empty world cells, as in EvoGym; the object must be non-empty
    /// and one 4-connected piece.
    pub fn add_object(
        &mut self,
        name: &str,
        body: Body,
        connections: Option<Vec<(usize, usize)>>,
        x: usize,
        y: usize,
    ) -> Result<(), WorldError> {
        let err_body = |error| WorldError::Body {
            source_name: self.source_name.clone(),
            name: name.to_string(),
            error,
        };
        if self.objects.iter().any(|o| o.name == name) {
            return Err(WorldError::DuplicateName {
                source_name: self.source_name.clone(),
                name: name.to_string(),
            });
        }
        if body.voxel_count() == 0 {
            return Err(WorldError::EmptyObject {
                source_name: self.source_name.clone(),
                name: name.to_string(),
            });
        }
        let connections = match connections {
            None => body.full_connectivity(),
            Some(c) => {
                let signed: Vec<(i64, i64)> =
                    c.iter().map(|&(a, b)| (a as i64, b as i64)).collect();
                body.validate_connections(&signed).map_err(err_body)?
            }
        };
        if !body.is_connected_through(&connections) {
            return Err(WorldError::NotConnected {
                source_name: self.source_name.clone(),
                name: name.to_string(),
            });
        }
        self.grow_to(x + body.width(), y + body.height());
        for yy in y..y + body.height() {
            for xx in x..x + body.width() {
                let i = yy * self.width + xx;
                if self.grid[i] != Material::Empty {
                    return Err(WorldError::Overlap {
                        source_name: self.source_name.clone(),
                        name: name.to_string(),
                        x,
                        y,
                        other: self.objects[self.owner[i]].name.clone(),
                        cell_x: xx,
                        cell_y: yy,
                    });
                }
            }
        }
        let index = self.objects.len();
        for r in 0..body.height() {
            // Top row of the body is the highest world row.
            let yy = y + body.height() - 1 - r;
            for c in 0..body.width() {
                let m = body.get(r, c);
                let i = yy * self.width + x + c;
                // EvoGym writes the whole grid, empty cells included; an empty cell
                // written over an empty cell changes nothing, so only owners differ.
                self.grid[i] = m;
                if m != Material::Empty {
                    self.owner[i] = index;
                }
            }
        }
        self.objects.push(WorldObject {
            name: name.to_string(),
            x,
            y,
            body,
            connections,
        });
        Ok(())
    }

    fn grow_to(&mut self, w: usize, h: usize) {
        if w <= self.width && h <= self.height {
            return;
        }
        let nw = w.max(self.width);
        let nh = h.max(self.height);
        let mut grid = vec![Material::Empty; nw * nh];
        let mut owner = vec![usize::MAX; nw * nh];
        for yy in 0..self.height {
            for xx in 0..self.width {
                grid[yy * nw + xx] = self.grid[yy * self.width + xx];
                owner[yy * nw + xx] = self.owner[yy * self.width + xx];
            }
        }
        self.width = nw;
        self.height = nh;
        self.grid = grid;
        self.owner = owner;
    }
}
