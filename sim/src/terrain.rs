//! Built-in task terrains: the worlds of EvoGym's 13 benchmark environments.
//!
//! Each terrain is written here in a compact form of its own — per object, a short
//! list of filled rectangles — following the layouts of the physics specification
//! (section 6.3). The integration tests check every one, voxel for voxel, against
//! the world file EvoGym ships for that environment: same objects in the same
//! order, same names, positions, grids, connections and world size.

use crate::body::Body;
use crate::material::Material;
use crate::world::{World, WorldError};

/// A filled rectangle of one material: columns `x0..=x1`, rows `y0..=y1` (world
/// voxel cells, rows counted from the bottom). Later fills of an object overwrite
/// earlier ones where they overlap.
#[derive(Clone, Copy)]
struct Fill {
    x0: u16,
    x1: u16,
    y0: u16,
    y1: u16,
    material: Material,
}

/// Fixed (immovable terrain) voxels in columns `x0..=x1`, rows `y0..=y1`.
const fn fixed(x0: u16, x1: u16, y0: u16, y1: u16) -> Fill {
    Fill {
        x0,
        x1,
        y0,
        y1,
        material: Material::Fixed,
    }
}

/// Soft voxels in columns `x0..=x1`, rows `y0..=y1`.
const fn soft(x0: u16, x1: u16, y0: u16, y1: u16) -> Fill {
    Fill {
        x0,
        x1,
        y0,
        y1,
        material: Material::Soft,
    }
}

/// Fixed columns `x0..=x1`, solid from row 0 up to row `top`.
const fn col(x0: u16, x1: u16, top: u16) -> Fill {
    fixed(x0, x1, 0, top)
}

/// One task: its id, the robot's bottom-left placement and its objects in the
/// order of the EvoGym world file.
struct Terrain {
    id: &'static str,
    robot: (usize, usize),
    objects: &'static [(&'static str, &'static [Fill])],
}

const TERRAINS: &[Terrain] = &[
    Terrain {
        id: "Walker-v0",
        robot: (1, 1),
        objects: &[("ground", &[fixed(0, 99, 0, 0)])],
    },
    Terrain {
        id: "BridgeWalker-v0",
        robot: (2, 5),
        // Fixed floor, a two-voxel-thick soft deck in rows 3-4, fixed posts through it.
        objects: &[(
            "new_object_2",
            &[
                fixed(0, 59, 0, 0),
                soft(0, 59, 3, 4),
                col(0, 0, 4),
                col(5, 5, 4),
                col(10, 10, 4),
                col(18, 18, 4),
                col(29, 29, 4),
                col(46, 46, 4),
                col(58, 59, 4),
            ],
        )],
    },
    Terrain {
        id: "UpStepper-v0",
        robot: (1, 1),
        objects: &[(
            "ground",
            &[
                fixed(0, 19, 0, 0),
                fixed(20, 20, 0, 1),
                fixed(21, 28, 1, 1),
                fixed(29, 29, 1, 2),
                fixed(30, 35, 2, 2),
                fixed(36, 36, 2, 3),
                fixed(37, 41, 3, 3),
                fixed(42, 42, 3, 4),
                fixed(43, 46, 4, 4),
                fixed(47, 47, 4, 5),
                fixed(48, 50, 5, 5),
                fixed(51, 51, 5, 6),
                fixed(52, 54, 6, 6),
                fixed(55, 55, 6, 7),
                fixed(56, 60, 7, 7),
                fixed(61, 61, 7, 8),
                fixed(62, 69, 8, 8),
            ],
        )],
    },
    Terrain {
        id: "DownStepper-v0",
        robot: (1, 11),
        objects: &[(
            "ground",
            &[
                fixed(0, 19, 9, 9),
                fixed(20, 20, 8, 9),
                fixed(21, 27, 8, 8),
                fixed(28, 28, 7, 8),
                fixed(29, 34, 7, 7),
                fixed(35, 35, 6, 7),
                fixed(36, 40, 6, 6),
                fixed(41, 41, 5, 6),
                fixed(42, 46, 5, 5),
                fixed(47, 47, 4, 5),
                fixed(48, 51, 4, 4),
                fixed(52, 52, 3, 4),
                fixed(53, 56, 3, 3),
                fixed(57, 57, 2, 3),
                fixed(58, 60, 2, 2),
                fixed(61, 61, 1, 2),
                fixed(62, 64, 1, 1),
                fixed(65, 65, 0, 1),
                fixed(66, 74, 0, 0),
            ],
        )],
    },
    Terrain {
        id: "ObstacleTraverser-v0",
        robot: (2, 1),
        objects: &[(
            "ground",
            &[
                col(0, 79, 0),
                col(22, 22, 1),
                col(28, 28, 1),
                col(33, 34, 1),
                col(39, 39, 1),
                col(42, 43, 1),
                col(45, 45, 1),
                col(47, 47, 1),
                col(50, 51, 1),
                col(54, 54, 1),
                col(56, 57, 1),
                col(59, 59, 1),
                col(62, 63, 1),
                col(65, 65, 1),
                col(67, 68, 1),
                col(72, 72, 1),
                col(55, 55, 2),
                col(60, 60, 2),
                col(64, 64, 2),
            ],
        )],
    },
    Terrain {
        id: "ObstacleTraverser-v1",
        robot: (2, 4),
        // Every column is solid from row 0 up to the given row.
        objects: &[(
            "ground",
            &[
                col(0, 1, 2),
                col(2, 2, 3),
                col(3, 3, 2),
                col(4, 4, 3),
                col(5, 7, 2),
                col(8, 8, 1),
                col(9, 9, 2),
                col(10, 11, 1),
                col(12, 13, 2),
                col(14, 15, 1),
                col(16, 16, 0),
                col(17, 17, 2),
                col(18, 18, 3),
                col(19, 19, 2),
                col(20, 20, 1),
                col(21, 22, 2),
                col(23, 23, 3),
                col(24, 24, 2),
                col(25, 25, 1),
                col(26, 26, 2),
                col(27, 27, 1),
                col(28, 29, 2),
                col(30, 30, 1),
                col(31, 31, 2),
                col(32, 33, 3),
                col(34, 34, 1),
                col(35, 35, 2),
                col(36, 36, 3),
                col(37, 37, 2),
                col(38, 40, 3),
                col(41, 41, 1),
                col(42, 42, 2),
                col(43, 43, 3),
                col(44, 44, 4),
                col(45, 45, 3),
                col(46, 46, 2),
                col(47, 47, 3),
                col(48, 48, 2),
                col(49, 49, 3),
                col(50, 50, 2),
                col(51, 52, 1),
                col(53, 53, 2),
                col(54, 54, 3),
                col(55, 55, 2),
                col(56, 56, 1),
                col(57, 57, 2),
                col(58, 59, 9),
            ],
        )],
    },
    Terrain {
        id: "Hurdler-v0",
        robot: (2, 4),
        objects: &[(
            "ground",
            &[
                col(0, 69, 0),
                col(12, 12, 1),
                col(28, 28, 1),
                col(45, 45, 1),
                col(20, 20, 2),
                col(36, 37, 2),
                col(52, 52, 2),
                col(58, 58, 2),
                col(69, 69, 5),
            ],
        )],
    },
    Terrain {
        id: "GapJumper-v0",
        robot: (1, 6),
        objects: &[
            ("platform_1", &[fixed(0, 19, 5, 5)]),
            ("platform_2", &[fixed(25, 34, 5, 5)]),
            ("platform_3", &[fixed(40, 49, 5, 5)]),
            ("platform_4", &[fixed(55, 64, 5, 5)]),
            ("platform_5", &[fixed(70, 79, 5, 5)]),
        ],
    },
    Terrain {
        id: "PlatformJumper-v0",
        robot: (1, 6),
        // File order, not name order.
        objects: &[
            ("platform_3", &[fixed(33, 42, 8, 8)]),
            ("platform_2", &[fixed(21, 30, 7, 7)]),
            ("platform_4", &[fixed(46, 55, 6, 6)]),
            ("platform_6", &[fixed(70, 79, 6, 6)]),
            ("platform_1", &[fixed(0, 19, 5, 5)]),
            ("platform_5", &[fixed(57, 66, 5, 5)]),
            ("platform_7", &[fixed(81, 90, 3, 3)]),
        ],
    },
    Terrain {
        id: "Climber-v0",
        robot: (1, 1),
        objects: &[(
            "pipe",
            &[
                fixed(0, 0, 0, 89),
                fixed(6, 6, 0, 89),
                fixed(0, 6, 0, 0),
                fixed(0, 6, 89, 89),
            ],
        )],
    },
    Terrain {
        id: "Pusher-v0",
        robot: (1, 1),
        objects: &[
            ("package", &[soft(8, 10, 1, 2)]),
            ("ground", &[fixed(0, 99, 0, 0)]),
        ],
    },
    Terrain {
        id: "Carrier-v0",
        robot: (1, 1),
        objects: &[
            ("package", &[soft(3, 5, 6, 7)]),
            ("ground", &[fixed(0, 99, 0, 0)]),
        ],
    },
    Terrain {
        id: "Thrower-v0",
        robot: (1, 1),
        objects: &[
            (
                "ground",
                &[
                    col(0, 69, 0),
                    col(10, 10, 2),
                    col(14, 14, 3),
                    col(18, 18, 4),
                    col(23, 23, 6),
                    col(28, 28, 7),
                    col(39, 39, 9),
                    col(69, 69, 9),
                ],
            ),
            ("package", &[soft(3, 5, 7, 8)]),
        ],
    },
];

/// The ids of the built-in terrains, in the order of [`TERRAINS`].
const NAMES: [&str; 13] = [
    "Walker-v0",
    "BridgeWalker-v0",
    "UpStepper-v0",
    "DownStepper-v0",
    "ObstacleTraverser-v0",
    "ObstacleTraverser-v1",
    "Hurdler-v0",
    "GapJumper-v0",
    "PlatformJumper-v0",
    "Climber-v0",
    "Pusher-v0",
    "Carrier-v0",
    "Thrower-v0",
];

fn find(env_id: &str) -> Option<&'static Terrain> {
    TERRAINS.iter().find(|t| t.id == env_id)
}

/// The robot's bottom-left placement `(x, y)` in world voxels (y from the bottom)
/// used by EvoGym's environment `env_id`, or `None` for an unknown id.
///
/// ```
/// assert_eq!(preco_sim::World::builtin_robot_placement("DownStepper-v0"), Some((1, 11)));
/// ```
pub fn builtin_robot_placement(env_id: &str) -> Option<(usize, usize)> {
    find(env_id).map(|t| t.robot)
}

/// Builds the body of one object from its fills: the grid is the bounding box of
/// the fills, placed at its minimum corner. Returns `(body, x, y)`.
fn build_object(fills: &[Fill]) -> (Body, usize, usize) {
    let x0 = fills.iter().map(|f| f.x0).min().unwrap_or(0) as usize;
    let x1 = fills.iter().map(|f| f.x1).max().unwrap_or(0) as usize;
    let y0 = fills.iter().map(|f| f.y0).min().unwrap_or(0) as usize;
    let y1 = fills.iter().map(|f| f.y1).max().unwrap_or(0) as usize;
    let mut body = Body::empty(x1 - x0 + 1, y1 - y0 + 1);
    for f in fills {
        for y in f.y0 as usize..=f.y1 as usize {
            for x in f.x0 as usize..=f.x1 as usize {
                // Row 0 of the body is the highest world row.
                body.set(y1 - y, x - x0, f.material);
            }
        }
    }
    (body, x0, y0)
}

impl World {
    /// The world of EvoGym environment `env_id` (one of [`World::builtin_names`]),
    /// identical to what EvoGym's `EvoWorld.from_json` builds from that
    /// environment's world file: the same objects in the same order, with full
    /// connectivity, and a world grid grown only as far as the objects reach. The
    /// robot is not included; add it at [`World::builtin_robot_placement`].
    ///
    /// ```
    /// use preco_sim::World;
    /// let world = World::builtin("Pusher-v0").unwrap();
    /// assert_eq!((world.width(), world.height()), (100, 3));
    /// let names: Vec<_> = world.objects().iter().map(|o| o.name.as_str()).collect();
    /// assert_eq!(names, ["package", "ground"]);
    /// assert!(World::builtin("Swimmer-v0").is_err());
    /// ```
    pub fn builtin(env_id: &str) -> Result<World, WorldError> {
        let terrain = find(env_id).ok_or_else(|| WorldError::UnknownTerrain {
            name: env_id.to_string(),
            valid: NAMES.join(", "),
        })?;
        let mut world = World::new(env_id);
        for (name, fills) in terrain.objects {
            let (body, x, y) = build_object(fills);
            world.add_object(name, body, None, x, y)?;
        }
        Ok(world)
    }

    /// The ids accepted by [`World::builtin`]: EvoGym's 13 benchmark tasks.
    pub fn builtin_names() -> &'static [&'static str] {
        &NAMES
    }

    /// The robot's bottom-left placement `(x, y)` (world voxels, y from the bottom)
    /// in EvoGym environment `env_id`, or `None` for an unknown id; the same as the
    /// free function `builtin_robot_placement`.
    pub fn builtin_robot_placement(env_id: &str) -> Option<(usize, usize)> {
        builtin_robot_placement(env_id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_match_table() {
        let ids: Vec<_> = TERRAINS.iter().map(|t| t.id).collect();
        assert_eq!(ids, NAMES);
    }
}
