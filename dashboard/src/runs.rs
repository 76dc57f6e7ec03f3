//! The runs under a directory: which folders are runs, what their metrics
//! say, and which paths a request may name.

use crate::DashboardError;
use preco_ga::GaController;
use preco_telemetry::{read_csv, CsvTable, CSV_FILE_NAME};
use std::path::{Component, Path, PathBuf};
use std::time::SystemTime;

/// How deep below the root runs are looked for (an experiment's
/// `seedN/method/task` is 3).
pub const MAX_DEPTH: usize = 6;
/// At most this many runs are listed.
pub const MAX_RUNS: usize = 2000;

/// The checkpoint of a PreCo run (every algorithm but the GA), whose
/// evaluation episodes the dashboard draws.
pub const CHECKPOINT: &str = "checkpoint.safetensors";
/// The best evaluation's body, as a picture.
pub const DESIGN_PNG: &str = "best_design.png";

/// Every folder below `root` (itself included) that holds a `metrics.csv`,
/// as paths relative to `root`, sorted; hidden folders and symbolic links
/// are not entered.
pub fn discover(root: &Path) -> Result<Vec<PathBuf>, DashboardError> {
    let mut found = Vec::new();
    let mut stack = vec![(PathBuf::new(), 0usize)];
    while let Some((rel, depth)) = stack.pop() {
        let dir = root.join(&rel);
        if dir.join(CSV_FILE_NAME).is_file() {
            found.push(rel.clone());
            if found.len() >= MAX_RUNS {
                break;
            }
        }
        if depth == MAX_DEPTH {
            continue;
        }
        let entries = match std::fs::read_dir(&dir) {
            Ok(e) => e,
            Err(source) if rel.as_os_str().is_empty() => {
                return Err(DashboardError::Io {
                    action: "list",
                    path: dir,
                    source,
                })
            }
            Err(_) => continue, // a folder that went away or is unreadable
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
            if is_dir && !name.to_string_lossy().starts_with('.') {
                stack.push((rel.join(name), depth + 1));
            }
        }
    }
    found.sort();
    Ok(found)
}

/// The folder `rel` names below `root` (a canonical path), refused when it
/// is absolute, climbs out (`..`), or leads outside `root` through a link.
pub fn resolve(root: &Path, rel: &str) -> Result<PathBuf, DashboardError> {
    let outside = || DashboardError::OutsideRoot(rel.to_string());
    let relative = Path::new(rel);
    if !relative
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(outside());
    }
    let path = root.join(relative);
    let canonical = path
        .canonicalize()
        .map_err(|_| DashboardError::NoSuchRun(rel.to_string()))?;
    if !canonical.starts_with(root) {
        return Err(outside());
    }
    if !canonical.join(CSV_FILE_NAME).is_file() {
        return Err(DashboardError::NoSuchRun(rel.to_string()));
    }
    Ok(canonical)
}

/// What a run's `metrics.csv` says.
#[derive(Clone, Debug)]
pub struct RunSummary {
    /// The run's folder, relative to the root.
    pub rel: PathBuf,
    /// Rows logged (iterations, or generations for the GA).
    pub rows: usize,
    /// The last row's `timesteps`, if the file has the column.
    pub timesteps: Option<f64>,
    /// The last evaluation.
    pub last_eval: Option<f64>,
    /// The best evaluation.
    pub best_eval: Option<f64>,
    /// Seconds since `metrics.csv` last changed.
    pub idle_seconds: Option<u64>,
    /// The run has a picture of its best body.
    pub has_design: bool,
    /// The tasks with evaluation columns (`eval/<task>`).
    pub eval_tasks: Vec<String>,
}

/// The column of a run's deterministic evaluations (every algorithm's).
pub const EVAL: &str = "eval_score";
/// The column of its training return.
pub const TRAIN: &str = "train_score";

/// The finite values of `column` against the x column (`timesteps`, or
/// the row number where the file has none).
pub fn series(table: &CsvTable, column: &str) -> Vec<(f64, f64)> {
    let ys = match table.column(column) {
        Some(ys) => ys,
        None => return Vec::new(),
    };
    let xs = table
        .column("timesteps")
        .unwrap_or_else(|| (0..ys.len()).map(|i| i as f64).collect());
    xs.into_iter()
        .zip(ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect()
}

/// The tasks with evaluation columns (`eval/<task>`) in a metrics table.
pub fn eval_tasks(table: &CsvTable) -> Vec<String> {
    table
        .columns
        .iter()
        .filter_map(|c| c.strip_prefix("eval/"))
        .map(str::to_string)
        .collect()
}

/// Reads the summary of the run in `dir` (`rel` below the root).
pub fn summarise(dir: &Path, rel: &Path) -> Result<(RunSummary, CsvTable), DashboardError> {
    let csv = dir.join(CSV_FILE_NAME);
    let table = read_csv(&csv)?;
    let evals = series(&table, EVAL);
    let idle_seconds = std::fs::metadata(&csv)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| SystemTime::now().duration_since(t).ok())
        .map(|d| d.as_secs());
    let summary = RunSummary {
        rel: rel.to_path_buf(),
        rows: table.rows.len(),
        timesteps: table.column("timesteps").and_then(|v| v.last().copied()),
        last_eval: evals.last().map(|p| p.1),
        best_eval: evals.iter().map(|p| p.1).reduce(f64::max),
        idle_seconds,
        has_design: dir.join(DESIGN_PNG).is_file(),
        eval_tasks: eval_tasks(&table),
    };
    Ok((summary, table))
}

/// What a run's episodes are drawn from.
#[derive(Clone, Debug, PartialEq)]
pub enum EpisodeSource {
    /// The PreCo checkpoint: its evaluation on any task of `eval/<task>`.
    Checkpoint,
    /// A GA run's best robot and its controller, on the task it was
    /// evolved on.
    GaBest {
        /// That task.
        task: String,
    },
}

impl EpisodeSource {
    /// The source in `dir`: a checkpoint first, then a GA run's readable
    /// best controller.
    pub fn of(dir: &Path) -> Option<EpisodeSource> {
        Some(match EpisodeMaker::open(dir).ok()?? {
            EpisodeMaker::Checkpoint => EpisodeSource::Checkpoint,
            EpisodeMaker::GaBest(best) => EpisodeSource::GaBest {
                task: best.task().name().to_string(),
            },
        })
    }

    /// The tasks whose episodes can be drawn, given a run's evaluation
    /// columns.
    pub fn tasks(&self, eval_tasks: &[String]) -> Vec<String> {
        match self {
            EpisodeSource::Checkpoint => eval_tasks.to_vec(),
            EpisodeSource::GaBest { task } => vec![task.clone()],
        }
    }
}

/// What one episode request draws with, read once: a GA run's controller
/// is loaded here (a few kB), a checkpoint only when the episode's turn
/// comes, since its policy is the larger read.
#[derive(Debug)]
pub enum EpisodeMaker {
    /// The run's PreCo checkpoint, not yet loaded.
    Checkpoint,
    /// A GA run's best robot and its controller.
    GaBest(Box<GaController>),
}

impl EpisodeMaker {
    /// The maker in `dir`: a checkpoint first, then a GA run's best
    /// controller; `None` when the run has neither, an error when the GA
    /// run's controller cannot be read.
    pub fn open(dir: &Path) -> Result<Option<EpisodeMaker>, DashboardError> {
        if dir.join(CHECKPOINT).is_file() {
            return Ok(Some(EpisodeMaker::Checkpoint));
        }
        if !dir.join(preco_ga::CHECKPOINT_FILE).is_file() {
            return Ok(None);
        }
        let best = GaController::load(&dir.join(preco_ga::POLICY_FILE))?;
        Ok(Some(EpisodeMaker::GaBest(Box::new(best))))
    }
}
