//! What `preco eval` and `preco render` run: a training run's checkpoint
//! (`TrainedPolicy`) or a GA run's best robot (`GaController`), told apart
//! by the GA crate, which owns the GA's file.

use anyhow::{bail, Result};
use preco_actor::EvalResult;
use preco_coordinator::{RenderedEpisode, StatsSource, TrainedPolicy};
use preco_envs::TaskId;
use preco_ga::GaController;
use preco_render::EpisodeGif;
use std::path::{Path, PathBuf};

/// A policy read from `--checkpoint`.
pub enum EvaluatedPolicy {
    /// A PreCo (or baseline) training run's checkpoint (boxed: it is
    /// several times the GA robot's size).
    Trained(Box<TrainedPolicy>),
    /// A GA run's best robot, which runs only on its own task.
    Ga(GaController, PathBuf),
}

impl EvaluatedPolicy {
    /// Reads `path`, a checkpoint or a GA run's `policy.safetensors`.
    pub fn load(path: &Path) -> Result<EvaluatedPolicy> {
        Ok(if GaController::is_ga_policy(path)? {
            EvaluatedPolicy::Ga(GaController::load(path)?, path.to_path_buf())
        } else {
            EvaluatedPolicy::Trained(Box::new(TrainedPolicy::load(path)?))
        })
    }

    /// The checkpoint's iteration (none for a GA robot).
    pub fn iteration(&self) -> Option<usize> {
        match self {
            EvaluatedPolicy::Trained(t) => Some(t.iteration),
            EvaluatedPolicy::Ga(..) => None,
        }
    }

    /// The GA robot, refusing a task other than the one it was evolved on.
    fn ga_on<'a>(robot: &'a GaController, path: &Path, task: TaskId) -> Result<&'a GaController> {
        if robot.task() != task {
            bail!(
                "{}: a GA robot evolved on {}; it has no episode on {}",
                path.display(),
                robot.task().name(),
                task.name()
            );
        }
        Ok(robot)
    }

    fn ga_result(robot: &GaController, total_return: f64, steps: usize) -> EvalResult {
        EvalResult {
            task: robot.task().name(),
            total_return,
            steps,
            design: robot.body().clone(),
            design_success: true,
        }
    }

    /// The deterministic episode on `task` and where its observation
    /// statistics came from (a GA robot's are its own).
    pub fn evaluate(&self, task: TaskId) -> Result<(EvalResult, StatsSource)> {
        match self {
            EvaluatedPolicy::Trained(t) => Ok(t.evaluate(task)?),
            EvaluatedPolicy::Ga(robot, path) => {
                let robot = Self::ga_on(robot, path, task)?;
                let e = robot.evaluate_watched(|_, _, _| {})?;
                Ok((
                    Self::ga_result(robot, e.total_return, e.steps),
                    StatsSource::Own,
                ))
            }
        }
    }

    /// That episode drawn into `gif` (decisions D53).
    pub fn render_episode(&self, task: TaskId, gif: EpisodeGif) -> Result<RenderedEpisode> {
        match self {
            EvaluatedPolicy::Trained(t) => Ok(t.render_episode(task, gif)?),
            EvaluatedPolicy::Ga(robot, path) => {
                let robot = Self::ga_on(robot, path, task)?;
                let e = robot.render_episode(gif)?;
                Ok(RenderedEpisode {
                    result: Self::ga_result(robot, e.episode.total_return, e.episode.steps),
                    source: StatsSource::Own,
                    gif: e.gif,
                    frames: e.frames,
                })
            }
        }
    }
}
