//! The coordinator schedules a training run over K tasks: one rollout worker
//! (environment group) per task, equally weighted, one PPO learner, periodic
//! deterministic evaluation, metrics, best-design pictures and atomic
//! checkpoints that resume bit for bit. Today everything runs embedded in one
//! process; the actor/learner split over gRPC reuses the same pieces.
//!
//! ```no_run
//! use preco_coordinator::{TrainConfig, Trainer};
//! let config = TrainConfig::small(vec!["Walker-v0".into()]);
//! let mut trainer = Trainer::new(config, "runs/demo".into()).unwrap();
//! trainer.run(|report| println!("{}: {:?}", report.iteration, report.eval_score)).unwrap();
//! ```

#![warn(missing_docs)]

pub mod core;
pub mod cuco;
mod eval;
pub mod learner_node;
pub mod meco;
pub mod remote;
pub mod service;
pub mod sides;
mod spec;
pub mod store;
mod train;
pub mod wire;

pub use eval::{RenderedEpisode, StatsSource, TrainedPolicy};
pub use sides::{EmbeddedRollouts, RolloutSide, UpdateSide};
pub use spec::{Preset, RunSpec, SMALL_LR_HORIZON};
pub use train::{
    finetune_config, finetune_stats, fmt_lr, read_run, resume_config, small_design_weight,
    timing_path, IterationReport, NcaDesign, RunProgress, TrainConfig, TrainError, Trainer,
    CHECKPOINT_FILE, SMALL_DESIGN_WEIGHT,
};
