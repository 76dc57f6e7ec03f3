//! Voxel bodies: a rectangular grid of materials plus the connections between voxels.

use crate::material::Material;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a body or its connection list was rejected.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum BodyError {
    /// The grid has no rows or no columns.
    #[error("body has no cells (rows = {rows}, columns = {cols})")]
    EmptyGrid {
        /// Number of rows given.
        rows: usize,
        /// Number of columns in the first row.
        cols: usize,
    },
    /// Rows of different lengths.
    #[error("body is not rectangular: row {row} has {len} cells, row 0 has {expected}")]
    NotRectangular {
        /// The offending row (0 = top).
        row: usize,
        /// Its length.
        len: usize,
        /// Length of row 0.
        expected: usize,
    },
    /// A cell value that is no EvoGym material code.
    #[error("unknown material code {code} at row {row}, column {col} (valid codes: 0..=5)")]
    UnknownMaterial {
        /// Row of the cell (0 = top).
        row: usize,
        /// Column of the cell.
        col: usize,
        /// The value found.
        code: i64,
    },
    /// A connection naming a cell outside the grid.
    #[error("connection {index} = ({a}, {b}) names a cell outside the {width}x{height} grid")]
    ConnectionOutOfRange {
        /// Position in the connection list.
        index: usize,
        /// First cell index.
        a: i64,
        /// Second cell index.
        b: i64,
        /// Grid width.
        width: usize,
        /// Grid height.
        height: usize,
    },
    /// A connection between cells that are not orthogonal neighbours.
    #[error("connection {index} = ({a}, {b}) joins cells that are not 4-adjacent")]
    ConnectionNotAdjacent {
        /// Position in the connection list.
        index: usize,
        /// First cell index.
        a: usize,
        /// Second cell index.
        b: usize,
    },
    /// A connection touching an empty cell.
    #[error("connection {index} = ({a}, {b}) touches an empty cell")]
    ConnectionToEmpty {
        /// Position in the connection list.
        index: usize,
        /// First cell index.
        a: usize,
        /// Second cell index.
        b: usize,
    },
}

/// A rectangular voxel grid, stored **top row first** (row 0 is the top row, as a
/// person draws a robot and as EvoGym's `body` arrays are written).
///
/// ```
/// use preco_sim::{Body, Material};
/// let body = Body::from_codes(&[vec![3, 3], vec![1, 1]]).unwrap();
/// assert_eq!(body.width(), 2);
/// assert_eq!(body.get(0, 1), Material::HorizontalActuator);
/// assert!(body.is_robot());
/// ```
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Body {
    width: usize,
    height: usize,
    cells: Vec<Material>,
}

impl Body {
    /// Builds a body from rows of materials (top row first).
    pub fn new(rows: &[Vec<Material>]) -> Result<Body, BodyError> {
        let height = rows.len();
        let width = rows.first().map_or(0, Vec::len);
        if height == 0 || width == 0 {
            return Err(BodyError::EmptyGrid {
                rows: height,
                cols: width,
            });
        }
        let mut cells = Vec::with_capacity(width * height);
        for (row, r) in rows.iter().enumerate() {
            if r.len() != width {
                return Err(BodyError::NotRectangular {
                    row,
                    len: r.len(),
                    expected: width,
                });
            }
            cells.extend_from_slice(r);
        }
        Ok(Body {
            width,
            height,
            cells,
        })
    }

    /// Builds a body from rows of EvoGym material codes (top row first).
    pub fn from_codes(rows: &[Vec<i64>]) -> Result<Body, BodyError> {
        let mut out = Vec::with_capacity(rows.len());
        for (row, r) in rows.iter().enumerate() {
            let mut mats = Vec::with_capacity(r.len());
            for (col, &code) in r.iter().enumerate() {
                mats.push(Material::from_code(code).ok_or(BodyError::UnknownMaterial {
                    row,
                    col,
                    code,
                })?);
            }
            out.push(mats);
        }
        Body::new(&out)
    }

    /// An all-empty body of the given size.
    pub fn empty(width: usize, height: usize) -> Body {
        Body {
            width,
            height,
            cells: vec![Material::Empty; width * height],
        }
    }

    /// Number of columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Material at (row from the top, column).
    pub fn get(&self, row: usize, col: usize) -> Material {
        self.cells[row * self.width + col]
    }

    /// Sets the material at (row from the top, column).
    pub fn set(&mut self, row: usize, col: usize, m: Material) {
        self.cells[row * self.width + col] = m;
    }

    /// All cells, row-major, top row first (index = `row * width + col`).
    pub fn cells(&self) -> &[Material] {
        &self.cells
    }

    /// Rows of material codes, top row first.
    pub fn to_codes(&self) -> Vec<Vec<i64>> {
        self.cells
            .chunks(self.width)
            .map(|r| r.iter().map(|m| i64::from(m.code())).collect())
            .collect()
    }

    /// True if the body holds at least one actuator (EvoGym's definition of a robot).
    pub fn is_robot(&self) -> bool {
        self.cells.iter().any(|m| m.is_actuator())
    }

    /// Number of non-empty voxels.
    pub fn voxel_count(&self) -> usize {
        self.cells.iter().filter(|m| **m != Material::Empty).count()
    }

    /// EvoGym's `get_full_connectivity`: for each non-empty cell in row-major order,
    /// the pair with its right neighbour, then with the cell below, when non-empty.
    pub fn full_connectivity(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for r in 0..self.height {
            for c in 0..self.width {
                let i = r * self.width + c;
                if self.cells[i] == Material::Empty {
                    continue;
                }
                if c + 1 < self.width && self.cells[i + 1] != Material::Empty {
                    out.push((i, i + 1));
                }
                if r + 1 < self.height && self.cells[i + self.width] != Material::Empty {
                    out.push((i, i + self.width));
                }
            }
        }
        out
    }

    /// Checks a connection list (flat top-row-first indices) against this grid:
    /// every pair must name two non-empty, 4-adjacent cells.
    pub fn validate_connections(
        &self,
        pairs: &[(i64, i64)],
    ) -> Result<Vec<(usize, usize)>, BodyError> {
        let n = (self.width * self.height) as i64;
        let mut out = Vec::with_capacity(pairs.len());
        for (index, &(a, b)) in pairs.iter().enumerate() {
            if a < 0 || b < 0 || a >= n || b >= n {
                return Err(BodyError::ConnectionOutOfRange {
                    index,
                    a,
                    b,
                    width: self.width,
                    height: self.height,
                });
            }
            let (a, b) = (a as usize, b as usize);
            let (ra, ca) = (a / self.width, a % self.width);
            let (rb, cb) = (b / self.width, b % self.width);
            let adjacent = (ra == rb && ca.abs_diff(cb) == 1) || (ca == cb && ra.abs_diff(rb) == 1);
            if !adjacent {
                return Err(BodyError::ConnectionNotAdjacent { index, a, b });
            }
            if self.cells[a] == Material::Empty || self.cells[b] == Material::Empty {
                return Err(BodyError::ConnectionToEmpty { index, a, b });
            }
            out.push((a, b));
        }
        Ok(out)
    }

    /// True if the non-empty cells form one 4-connected component through `pairs`.
    pub fn is_connected_through(&self, pairs: &[(usize, usize)]) -> bool {
        let n = self.cells.len();
        let mut adj = vec![Vec::new(); n];
        for &(a, b) in pairs {
            adj[a].push(b);
            adj[b].push(a);
        }
        let Some(start) = self.cells.iter().position(|m| *m != Material::Empty) else {
            return false;
        };
        let mut seen = vec![false; n];
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(i) = stack.pop() {
            for &j in &adj[i] {
                if !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        self.cells
            .iter()
            .enumerate()
            .all(|(i, m)| *m == Material::Empty || seen[i])
    }
}
