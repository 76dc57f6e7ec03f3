//! # preco-experiment
//!
//! `preco experiment`: the PreCo paper's tables as one resumable plan of
//! `preco` runs (decisions D32).
//!
//! - [`plan`]: the steps of a table at a budget and seeds, each one `preco`
//!   invocation (pre-training, fine-tuning, from scratch, zero-shot
//!   evaluation) or the in-process random baseline, each in its own
//!   directory `OUT/seedS/<method>/<task-or-pretrain>/`;
//! - [`budget`]: the `tiny`, `reduced` and `paper` budgets;
//! - [`exec`]: runs a plan, skipping done steps (`done.json`) and continuing
//!   interrupted ones with `--resume`;
//! - [`random`]: the random-design, random-action baseline;
//! - [`results`]: reads what the steps left on disk and writes `results.csv`
//!   and `results.md` (the only writer of those two files) with the paper's
//!   numbers beside ours;
//! - [`plots`]: learning curves, zero-shot bars and design pictures.

#![warn(missing_docs)]

pub mod budget;
pub mod exec;
pub mod paper;
pub mod plan;
pub mod plots;
pub mod random;
pub mod results;

pub use budget::{Budget, BudgetSpec};
pub use exec::{run_plan, StepOutcome, DONE_FILE, SETTINGS_FILE, STEP_LOG};
pub use plan::{Method, Plan, PlanOptions, Step, StepKind, Table};
pub use results::{write_results, ResultsSummary};

use std::path::PathBuf;

/// What can go wrong in an experiment.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// A file could not be read, written or listed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A file's content is not what it should be.
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field or line.
        message: String,
    },
    /// A bad option value (named).
    #[error("{option} {value:?}: {message}")]
    Option {
        /// The option, e.g. `--seeds`.
        option: &'static str,
        /// The value given.
        value: String,
        /// Why it is refused.
        message: String,
    },
    /// A step's child process failed; rerunning the experiment continues it.
    #[error("step {step} failed ({status}); its log is {}; rerun the same command to continue", log.display())]
    StepFailed {
        /// The step's id, e.g. `seed1/preco/pretrain`.
        step: String,
        /// Exit status.
        status: String,
        /// The step's `step.log`.
        log: PathBuf,
    },
    /// A step directory was done by another command line (another budget or
    /// plan in the same output directory).
    #[error("step {step} in {} was done as `{found}`, the plan now says `{planned}`; use another --out for another budget", dir.display())]
    PlanMismatch {
        /// The step's id.
        step: String,
        /// Its directory.
        dir: PathBuf,
        /// The command line in its `done.json`.
        found: String,
        /// The planned command line.
        planned: String,
    },
    /// A step was started or finished by a build that resolves its command
    /// line to other settings (changed defaults): its results would not be
    /// this build's.
    #[error("step {step} in {} was run with other settings than this build gives its command line ({changes}); remove that directory to rerun the step with this build, or use another --out", dir.display())]
    SettingsChanged {
        /// The step's id.
        step: String,
        /// Its directory.
        dir: PathBuf,
        /// The settings that differ: `path: recorded → now`.
        changes: String,
    },
    /// A step's thread panicked (a bug); rerunning continues it.
    #[error("step {step} panicked; rerun the same command to continue")]
    StepPanicked {
        /// The step's id.
        step: String,
    },
    /// The random baseline's simulation failed.
    #[error("random baseline on {task}: {message}")]
    Env {
        /// The task.
        task: String,
        /// The error.
        message: String,
    },
    /// A plot or a picture could not be drawn.
    #[error("plot {}: {message}", path.display())]
    Plot {
        /// The file being drawn.
        path: PathBuf,
        /// The error.
        message: String,
    },
}

/// Result of this crate.
pub type Result<T, E = ExperimentError> = std::result::Result<T, E>;

/// An I/O error constructor for `map_err`.
pub(crate) fn io<'a>(
    action: &'static str,
    path: &'a std::path::Path,
) -> impl FnOnce(std::io::Error) -> ExperimentError + 'a {
    move |source| ExperimentError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `path` atomically, creating its directory.
pub(crate) fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    preco_fsio::write_atomic_creating_dirs(path, bytes).map_err(|e| ExperimentError::Io {
        action: e.action,
        path: e.path,
        source: e.source,
    })
}
