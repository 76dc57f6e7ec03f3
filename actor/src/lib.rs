//! Rollout collection: one [`TaskWorker`] per task owns that task's
//! co-design environments, its observation statistics and its reward
//! normaliser, runs the policy on them and hands fixed-horizon
//! [`TrajectoryBatch`]es to the learner. [`evaluate`] runs one deterministic
//! episode (argmax design, mean actions) with frozen statistics.
//!
//! ```
//! use candle_core::Device;
//! use preco_actor::{TaskWorker, WorkerConfig};
//! use preco_envs::TaskId;
//! use preco_policy::{Policy, PolicyConfig};
//! use rand::SeedableRng;
//!
//! let policy_cfg = PolicyConfig { layers: 1, d_model: 16, d_ff: 32, ..PolicyConfig::paper(25, 2) };
//! let policy = Policy::new(policy_cfg, 0, &Device::Cpu).unwrap();
//! let mut worker = TaskWorker::new(WorkerConfig::new(TaskId::Walker, 2, 2)).unwrap();
//! let mut rng = rand::rngs::StdRng::seed_from_u64(0);
//! let batch = worker.collect(&policy, 0, 0, 8, &mut rng).unwrap();
//! assert_eq!(batch.len(), 16);
//! assert!(batch.obs.design[0]); // every episode starts with its design step
//! ```
//!
//! [`TrajectoryBatch`]: preco_policy::trajectory::TrajectoryBatch

#![warn(missing_docs)]

pub mod service;
mod worker;

pub use worker::{
    evaluate, evaluate_watched, extract_state, merge_shards, read_stats, write_stats, EpisodeFrame,
    EpisodeProgress, EvalResult, ShardStats, TaskWorker, WorkerConfig, WorkerError,
};
