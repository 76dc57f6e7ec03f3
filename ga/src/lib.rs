//! # preco-ga
//!
//! Evolution Gym's genetic-algorithm baseline (`examples/ga/run.py`) as the
//! PreCo paper uses it (Appendix C.2): a population of bodies, each trained
//! from scratch with its own MLP PPO controller; the best survive, the rest
//! are replaced by mutated copies of survivors, until a fixed number of
//! unique robots has been trained (`modular-codesign.md` §5.1, decisions
//! D29).
//!
//! ```no_run
//! use preco_ga::{GaConfig, GaRun};
//! let mut config = GaConfig::new("Walker-v0");
//! config.max_evaluations = 24;
//! config.inner.iterations = 100;
//! let mut run = GaRun::create(config, "runs/ga".into()).unwrap();
//! run.run_to_end(|r| println!("robot {} fitness {:.3}", r.robot, r.fitness)).unwrap();
//! ```

#![warn(missing_docs)]

pub mod controller;
pub mod evolve;
pub mod mlp;
pub mod ppo;
pub mod run;

pub use controller::{GaController, GaEpisode, RenderedGaEpisode, POLICY_FILE};
pub use ppo::{InnerConfig, PpoConfig, RobotTraining, RunningMeanStd};
pub use run::{GaConfig, GaRun, GaState, Member, Progress, RobotReport, CHECKPOINT_FILE};

use std::path::PathBuf;
use thiserror::Error;

/// Errors of a GA run.
#[derive(Debug, Error)]
pub enum GaError {
    /// A setting out of range.
    #[error("GA setting {field} = {value}: {why}")]
    Config {
        /// The setting (as in the checkpoint's config).
        field: &'static str,
        /// Its value.
        value: String,
        /// What is wrong.
        why: &'static str,
    },
    /// A task or environment error.
    #[error(transparent)]
    Env(#[from] preco_envs::EnvError),
    /// A network error.
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    /// Writing an output.
    #[error(transparent)]
    Write(#[from] preco_fsio::WriteError),
    /// Weights file.
    #[error(transparent)]
    Policy(#[from] preco_policy::PolicyError),
    /// Metrics.
    #[error(transparent)]
    Telemetry(#[from] preco_telemetry::TelemetryError),
    /// The design picture.
    #[error(transparent)]
    Render(#[from] preco_render::RenderError),
    /// Reading the checkpoint.
    #[error("{path}: {why}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// Mutation keeps giving bodies already seen.
    #[error(
        "generation {generation}: {tries} mutations in a row gave no new valid body; the design space is exhausted"
    )]
    NoNewChild {
        /// The generation being bred.
        generation: usize,
        /// Attempts made.
        tries: usize,
    },
}
