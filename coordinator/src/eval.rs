//! Evaluating a trained policy on any task, seen in training or not.

use crate::train::{TrainConfig, TrainError};
use candle_core::Device;
use preco_actor::{evaluate_watched, read_stats, EpisodeFrame, EvalResult};
use preco_envs::{TaskId, CONTROL_TOKEN_DIM};
use preco_policy::store::TensorFile;
use preco_policy::{Policy, RunningMeanStd};
use preco_render::caption::{design_caption, episode_caption};
use preco_render::EpisodeGif;
use std::path::Path;

/// A policy loaded from a checkpoint, with each training task's observation
/// statistics.
#[derive(Debug)]
pub struct TrainedPolicy {
    /// The policy.
    pub policy: Policy,
    /// The run's configuration.
    pub config: TrainConfig,
    /// Observation statistics of each training task.
    pub stats: Vec<(TaskId, RunningMeanStd)>,
    /// Iterations the checkpoint had completed.
    pub iteration: usize,
}

/// Where an evaluation's observation statistics came from.
#[derive(Clone, Debug, PartialEq)]
pub enum StatsSource {
    /// The task was trained on: its own statistics.
    Own,
    /// Zero-shot: pooled from these training tasks (decisions D17).
    Pooled(Vec<&'static str>),
}

/// An evaluation episode and its animated GIF ([`TrainedPolicy::render_episode`]).
pub struct RenderedEpisode {
    /// The episode's score, as [`TrainedPolicy::evaluate`] gives it.
    pub result: EvalResult,
    /// Where its observation statistics came from.
    pub source: StatsSource,
    /// The GIF's bytes.
    pub gif: Vec<u8>,
    /// Its frame count.
    pub frames: usize,
}

impl TrainedPolicy {
    /// Loads a checkpoint written by [`crate::Trainer`].
    pub fn load(path: &Path) -> Result<TrainedPolicy, TrainError> {
        let f = TensorFile::load(path)?;
        let (config, iteration) = crate::train::read_run(&f, path)?;
        let pc = preco_policy::weights::config_from_file(&f, path)?;
        let policy = Policy::new(pc, 0, &Device::Cpu)?;
        policy.load_tensor_file(&f, path)?;
        // The stored run config is the file's: its errors name the file.
        let workers = config.worker_configs().map_err(|e| {
            TrainError::Policy(preco_policy::PolicyError::File {
                path: path.to_path_buf(),
                message: format!("metadata `train/config`: {e}"),
            })
        })?;
        let mut stats = Vec::new();
        for shards in workers {
            // Shard 0 holds a split task's merged statistics.
            if let Some(w) = shards.first() {
                stats.push((w.task, read_stats(w, &f, path)?.obs));
            }
        }
        Ok(TrainedPolicy {
            policy,
            config,
            stats,
            iteration,
        })
    }

    /// Observation statistics for `task`: its own if it was trained on;
    /// otherwise the control-token statistics pooled over all training tasks
    /// and each task-vector element pooled over the training tasks of the
    /// same observation family (terrain/locomotion or package) that have that
    /// element, falling back to mean 0, variance 1.
    pub fn stats_for(&self, task: TaskId) -> (RunningMeanStd, StatsSource) {
        if let Some((_, s)) = self.stats.iter().find(|(t, _)| *t == task) {
            return (s.clone(), StatsSource::Own);
        }
        let n = self.policy.config().n_cells * CONTROL_TOKEN_DIM;
        let k = task.task_observation_len();
        let mut out = RunningMeanStd::new(n + k);
        let mut used = Vec::new();
        // Pool by Chan's rule: accumulate count-weighted moments per element.
        let mut acc = vec![(0.0f64, 0.0f64, 0.0f64); n + k];
        for (t, s) in &self.stats {
            let same_family = t.has_package() == task.has_package();
            let kt = t.task_observation_len();
            for (i, a) in acc.iter_mut().enumerate() {
                if i < n || (same_family && i - n < kt) {
                    let (c, m, v) = (s.count, s.mean[i], s.var[i]);
                    a.0 += c;
                    a.1 += c * m;
                    a.2 += c * (v + m * m);
                }
            }
            if same_family && !used.contains(&t.name()) {
                used.push(t.name());
            }
        }
        let mut total = 0.0f64;
        for (i, (c, sm, sq)) in acc.into_iter().enumerate() {
            if c > 0.0 {
                let mean = sm / c;
                out.mean[i] = mean;
                out.var[i] = (sq / c - mean * mean).max(0.0);
                total = total.max(c);
            }
        }
        out.count = total.max(out.count);
        (out, StatsSource::Pooled(used))
    }

    /// One deterministic episode on `task` (argmax design, mean actions).
    pub fn evaluate(&self, task: TaskId) -> Result<(EvalResult, StatsSource), TrainError> {
        self.evaluate_watched(task, |_| {})
    }

    /// The episode [`TrainedPolicy::evaluate`] scores, drawn into `gif`
    /// (decisions D53): the canvases of a design of several steps, then the
    /// body's first state, every Nth and the last. An invalid body never
    /// moves, so it is an error naming the body.
    pub fn render_episode(
        &self,
        task: TaskId,
        mut gif: EpisodeGif,
    ) -> Result<RenderedEpisode, TrainError> {
        let (result, source) = self.evaluate_watched(task, |frame| match frame {
            EpisodeFrame::Design {
                canvas,
                step,
                steps,
            } => gif.watch_design(canvas, &design_caption(task.name(), step, steps)),
            EpisodeFrame::Control { env, progress: at } => {
                let caption = episode_caption(task.name(), at.control_steps, at.total_return);
                gif.watch(env.sim(), env.robot(), &caption);
            }
        })?;
        if !result.design_success {
            return Err(preco_render::RenderError::InvalidBody {
                task: result.task.to_string(),
                body: format!("{:?}", result.design.to_codes()),
            }
            .into());
        }
        let (gif, frames) = gif.finish()?;
        Ok(RenderedEpisode {
            result,
            source,
            gif,
            frames,
        })
    }

    /// [`TrainedPolicy::evaluate`], showing `watch` the task environment
    /// once the body is built and after every control step
    /// ([`preco_actor::evaluate_watched`]): the same episode, to render it.
    pub fn evaluate_watched(
        &self,
        task: TaskId,
        watch: impl FnMut(EpisodeFrame<'_>),
    ) -> Result<(EvalResult, StatsSource), TrainError> {
        let pc = self.policy.config();
        let k = task.task_observation_len();
        if k > pc.other_dim {
            return Err(TrainError::Config(format!(
                "task {} has a {k}-wide task vector; this policy takes at most {} (train with a task of that width among the tasks)",
                task.name(),
                pc.other_dim
            )));
        }
        // The run's own worker settings (a control-only run's fixed body
        // included), one environment.
        let mut w = self.config.worker_config(task);
        w.n_envs = 1;
        let (stats, source) = self.stats_for(task);
        Ok((evaluate_watched(&self.policy, &w, &stats, watch)?, source))
    }
}
