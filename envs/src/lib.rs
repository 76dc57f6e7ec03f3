//! # preco-envs
//!
//! EvoGym's benchmark tasks on top of [`preco_sim`]: observation, reward,
//! termination and truncation exactly as EvoGym computes them (checked against
//! EvoGym's recorded episodes). The co-design MDP (design step, per-voxel
//! observations, masks) builds on these tasks.
//!
//! ```
//! use preco_envs::{TaskEnv, TaskId};
//! use preco_sim::Body;
//! let body = Body::from_codes(&[vec![3, 3, 3], vec![3, 3, 3], vec![3, 3, 3]]).unwrap();
//! let mut env = TaskEnv::new(TaskId::from_name("Walker-v0").unwrap(), body, None).unwrap();
//! let obs = env.reset();
//! assert_eq!(obs.len(), env.observation_len());
//! let step = env.step(&vec![1.2; env.n_actuators()]).unwrap();
//! assert!(!step.terminated && !step.truncated);
//! ```

#![warn(missing_docs)]

pub mod batch;
pub mod codesign;
pub mod robot;
pub mod task;

pub use batch::BatchEnv;
pub use codesign::{
    curriculum_canvas, seed_canvas, CodesignConfig, CodesignEnv, CodesignObs, CodesignStep,
    DesignEncoding, InvalidDesign, Stage, TokenOrder, CONTROL_TOKEN_DIM,
};
pub use robot::{is_valid_design, largest_actuated_part, sample_robot};
pub use task::{EnvError, StepResult, TaskEnv, TaskId, TaskRules};
