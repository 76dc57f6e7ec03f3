//! # preco-sim
//!
//! A 2D soft-body voxel simulator that reproduces Evolution Gym (EvoGym): point
//! masses joined by springs, actuated voxels, RK4 integration with EvoGym's
//! rest-length relaxation, strain limiting, ground and point-in-voxel penalty
//! contact, and EvoGym's world-file format and task terrains.
//!
//! The faithful mode (the default) follows EvoGym's order of floating-point
//! operations so that trajectories match EvoGym bit for bit.
//!
//! The modules are layered, each using only those before it: `material`,
//! `body`, `world` (with world files and terrains) → `voxel` (a voxel's
//! corner, side and neighbour slots) → `bbtree` (contact trees over voxels)
//! → `model` (construction) → `state` and `physics` (the substep pipeline,
//! one file per stage, in the order [`physics`] lists) → `query` →
//! `simulator`.
//!
//! ```
//! use preco_sim::{Body, Simulator, World};
//! let mut world = World::builtin("Walker-v0").unwrap();
//! let body = Body::from_codes(&[vec![3, 3, 3], vec![3, 3, 3], vec![3, 3, 3]]).unwrap();
//! world.add_object("robot", body, None, 1, 1).unwrap();
//! let mut sim = Simulator::new(&world).unwrap();
//! let robot = sim.object_index("robot").unwrap();
//! sim.set_action(robot, &vec![1.2; 9]).unwrap();
//! assert!(sim.step().is_stable());
//! let com = sim.object_com(robot, sim.time()).unwrap();
//! assert!(com.y > 0.1);
//! ```

#![warn(missing_docs)]

mod bbtree;
pub mod bench;
pub mod body;
pub mod material;
pub mod model;
pub mod physics;
pub mod query;
mod robot_file;
pub mod simulator;
pub mod state;
mod stdset;
mod terrain;
mod voxel;
pub mod world;
mod world_file;

pub use bbtree::Node as TreeNode;
pub use body::{Body, BodyError};
pub use material::Material;
pub use model::{Model, ObjectModel, VOXEL_SIZE};
pub use robot_file::{Robot, RobotFileError};
pub use simulator::{SimError, Simulator, SnapshotView, StepOutcome};
pub use terrain::builtin_robot_placement;
pub use voxel::Voxel;
pub use world::{World, WorldError, WorldObject};
pub use world_file::MAX_FILE_CELLS;
