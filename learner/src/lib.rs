//! The learner: PPO for the universal co-design policy, usable without any
//! network service. It consumes [`TrajectoryBatch`]es (from any number of
//! tasks, tagged with the policy version that produced them) and produces new
//! weights; rollout collection lives in `preco-actor`.
//!
//! ```
//! use preco_learner::{compute_returns, linear_lr};
//! use preco_policy::{trajectory::TrajectoryBatch, ObsBatch};
//!
//! // One environment, two steps, the episode ends on the second.
//! let t = TrajectoryBatch {
//!     task: "demo".into(), policy_version: 0, n_envs: 1, horizon: 2,
//!     obs: ObsBatch::default(), actions: vec![], log_probs: vec![0.0; 2],
//!     values: vec![0.5, 0.5], rewards: vec![1.0, 1.0], masks: vec![1.0, 0.0],
//!     timeouts: vec![1.0, 1.0], last_values: vec![9.0], episodes: vec![],
//!     shard: 0, report: Default::default(),
//! };
//! let r = compute_returns(&t, 0.99, 0.95);
//! assert!((r[1] - 1.0).abs() < 1e-6); // terminal: R = r
//! assert!((linear_lr(1.0, 5, 10) - 0.5).abs() < 1e-12);
//! ```
//!
//! [`TrajectoryBatch`]: preco_policy::trajectory::TrajectoryBatch

pub mod adam;
pub mod episodes;
pub mod held;
pub mod inbox;
pub mod ppo;
pub mod service;

pub use adam::Adam;
pub use inbox::{Accepted, Inbox, InboxError, SlotPlan, Work};
pub use ppo::{
    compute_returns, design_lr_scales, linear_lr, population_design_advantages, ActionRatio,
    DesignBaseline, Learner, LossStats, PpoConfig, UpdateStats, ValueClip,
};
pub use service::LearnerService;

/// Errors of the learner.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The policy failed (shapes, files).
    #[error(transparent)]
    Policy(#[from] preco_policy::PolicyError),
    /// A tensor operation failed.
    #[error("tensor operation: {0}")]
    Tensor(#[from] candle_core::Error),
    /// A trajectory batch that does not fit.
    #[error("trajectory: {0}")]
    Trajectory(String),
    /// A PPO setting out of range.
    #[error("{0}")]
    Config(String),
}
