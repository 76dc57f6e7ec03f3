//! The embedded training loop (PreCo's multi-task PPO, or co-design from
//! scratch on one task when K = 1).

use crate::sides::{EmbeddedRollouts, RolloutSide, UpdateSide};
use candle_core::Device;
use preco_actor::{EvalResult, WorkerConfig, WorkerError};
use preco_envs::{CodesignConfig, EnvError, InvalidDesign, TaskId};
use preco_learner::{
    linear_lr, ActionRatio, DesignBaseline, Learner, LearnerError, PpoConfig, UpdateStats,
    ValueClip,
};
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::{EmptyFloor, Policy, PolicyConfig, PolicyError};
use preco_streams::{stream, UPDATE_STREAM};
use preco_telemetry::MetricsSink;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// File name of the latest checkpoint in a run directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// Format tag of checkpoints.
pub(crate) const CHECKPOINT_FORMAT: &str = "preco-checkpoint-v1";

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A bad configuration value.
    #[error("train config: {0}")]
    Config(String),
    /// An unknown task name.
    #[error(transparent)]
    Task(#[from] EnvError),
    /// Rollouts failed.
    #[error(transparent)]
    Worker(#[from] WorkerError),
    /// The update failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// Files (checkpoints, weights).
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// Metrics files.
    #[error(transparent)]
    Telemetry(#[from] preco_telemetry::TelemetryError),
    /// Design pictures.
    #[error(transparent)]
    Render(#[from] preco_render::RenderError),
    /// Writing a file (configs, results, designs).
    #[error(transparent)]
    Write(#[from] preco_fsio::WriteError),
    /// The rollout side failed outside a worker (a lost connection, a bad
    /// message, a cancelled job).
    #[error("rollouts: {0}")]
    Rollouts(String),
    /// Other file output.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// Everything that defines a run. Saved in every checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Task names, one environment group each, equally weighted.
    pub tasks: Vec<String>,
    /// PPO iterations.
    pub iterations: usize,
    /// Transitions per task per iteration (PreCo Table 2: 5120; decisions D14).
    pub steps_per_task: usize,
    /// Parallel environments per task (`steps_per_task` must divide evenly).
    pub envs_per_task: usize,
    /// Shards each task's environments are split into, each with its own
    /// random stream (`envs_per_task` must divide evenly); statistics are
    /// merged in shard order after every collection.
    #[serde(default = "one")]
    pub shards_per_task: usize,
    /// Master seed: weights, sampling, minibatches.
    pub seed: u64,
    /// Design-space width.
    pub width: usize,
    /// Design-space height.
    pub height: usize,
    /// Network.
    pub policy: PolicyConfig,
    /// PPO.
    pub ppo: PpoConfig,
    /// Iterations between deterministic evaluations (and at iteration 0).
    pub eval_interval: usize,
    /// Iterations between checkpoints (one is always written at the end).
    pub checkpoint_interval: usize,
    /// Learning-rate decay horizon in iterations; `None`: `iterations`,
    /// which a resumed run extends (decisions D15, D27).
    pub lr_horizon: Option<usize>,
    /// Policy lag: 0 (the default) is synchronous, every iteration collected
    /// with the newest weights; 1 collects iteration j with the weights of
    /// iteration j − 1, so actors collect while the learner updates
    /// (decisions D25). Larger values pipeline no deeper than 1.
    #[serde(default)]
    pub max_policy_lag: usize,
    /// Control only: this fixed body (rows of material codes, top first)
    /// instead of designing one (ModularEvoGym's fixed-robot mode).
    #[serde(default)]
    pub fixed_robot: Option<Vec<Vec<i64>>>,
    /// The fixed body's connections (flat top-row-first index pairs);
    /// `None`, the default, for full connectivity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixed_connections: Option<Vec<(usize, usize)>>,
    /// CuCo's design MDP (several NCA design steps from the rigid centre
    /// seed through the growth gate, raw design windows; decisions D30);
    /// `None`, the default: PreCo's single design step (D10).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nca_design: Option<NcaDesign>,
    /// What a sampled design that breaks EvoGym's validity rule becomes:
    /// the reference ends its episode (the default, left out of configs),
    /// `keep-largest-part` keeps its largest actuated part (decisions D44).
    #[serde(default, skip_serializing_if = "InvalidDesign::is_end")]
    pub invalid_design: InvalidDesign,
}

/// CuCo's design MDP in a run (`modular-codesign.md` §1.3, §5.2).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NcaDesign {
    /// Design steps per episode (CuCo: 10).
    pub design_steps: usize,
    /// Per task name, the canvas (rows of material codes, top first, the
    /// design space's size) its episodes start from; a task not listed
    /// starts from the rigid centre seed. CuCo's later curriculum stages
    /// start from the previous stage's final evaluated body, pasted into the
    /// seed canvas's centre.
    #[serde(default)]
    pub initial_designs: std::collections::BTreeMap<String, Vec<Vec<i64>>>,
}

/// The small preset's weight of design rows in the PPO loss on several tasks
/// (decisions D33).
pub const SMALL_DESIGN_WEIGHT: f64 = 32.0;

/// The small preset's design-row weight for a run on `tasks` tasks: 32 when
/// several tasks share the one design distribution, the reference's plain
/// mean (1) on one task. Why (D37): the 4-task main job moved on every seed
/// at 32 and on one of three at 1, while Walker-v0 from scratch learned
/// faster at 1.
pub fn small_design_weight(tasks: usize) -> f64 {
    if tasks > 1 {
        SMALL_DESIGN_WEIGHT
    } else {
        1.0
    }
}

impl TrainConfig {
    /// The paper's configuration on these tasks: 5×5, 3-layer d = 128
    /// network, 5120 steps per task per iteration, 2000 iterations.
    pub fn paper(tasks: Vec<String>) -> TrainConfig {
        TrainConfig {
            tasks,
            iterations: 2000,
            steps_per_task: 5120,
            envs_per_task: 8,
            shards_per_task: 1,
            seed: 0,
            width: 5,
            height: 5,
            policy: PolicyConfig::paper(25, 0),
            ppo: PpoConfig::default(),
            eval_interval: 10,
            checkpoint_interval: 10,
            lr_horizon: None,
            max_policy_lag: 0,
            fixed_robot: None,
            fixed_connections: None,
            nca_design: None,
            invalid_design: InvalidDesign::End,
        }
    }

    /// A small budget, the main job (half an hour on 2 cores): 1-layer d = 64
    /// network, 2048 steps per task per iteration, 60 iterations (a preset
    /// run without `--iterations` decays its learning rate over 150, see
    /// [`crate::Preset::lr_horizon`]; decisions D34), per-cell
    /// PPO ratios for both kinds of step, and design rows weighted by
    /// [`small_design_weight`]: 32× throughout on several tasks, 1 on one
    /// (preco's default learner; the `paper` preset keeps the reference's
    /// joint ratios and plain means; decisions D28, D33, D37; D36 is the
    /// option to hold the weight for fewer iterations).
    pub fn small(tasks: Vec<String>) -> TrainConfig {
        let design_weight = small_design_weight(tasks.len());
        TrainConfig {
            iterations: 60,
            steps_per_task: 2048,
            envs_per_task: 8,
            policy: PolicyConfig::reference_small(25, 0),
            ppo: PpoConfig {
                design_ratio: ActionRatio::PerCell,
                control_ratio: ActionRatio::PerCell,
                design_weight,
                ..PpoConfig::default()
            },
            eval_interval: 5,
            checkpoint_interval: 5,
            ..TrainConfig::paper(tasks)
        }
    }

    /// The tasks, checked.
    pub fn task_ids(&self) -> Result<Vec<TaskId>, TrainError> {
        if self.tasks.is_empty() {
            return Err(TrainError::Config("no tasks given".into()));
        }
        let ids = self
            .tasks
            .iter()
            .map(|t| TaskId::from_name(t))
            .collect::<Result<Vec<_>, _>>()?;
        for (i, t) in ids.iter().enumerate() {
            if ids[..i].contains(t) {
                return Err(TrainError::Config(format!("task {} given twice", t.name())));
            }
        }
        Ok(ids)
    }

    /// Fills derived sizes (cells, task-vector padding) and checks the rest.
    fn resolve(mut self) -> Result<(TrainConfig, Vec<TaskId>), TrainError> {
        let ids = self.task_ids()?;
        let bad = |m: String| Err(TrainError::Config(m));
        let n_cells = self.width.checked_mul(self.height).unwrap_or(0);
        if n_cells == 0 {
            return bad(format!("design space {}×{}", self.width, self.height));
        }
        if self.envs_per_task == 0 || !self.steps_per_task.is_multiple_of(self.envs_per_task) {
            return bad(format!(
                "steps_per_task {} is not a multiple of envs_per_task {}",
                self.steps_per_task, self.envs_per_task
            ));
        }
        if self.steps_per_task == 0 {
            return bad("steps_per_task is 0".into());
        }
        if self.shards_per_task == 0 || !self.envs_per_task.is_multiple_of(self.shards_per_task) {
            return bad(format!(
                "envs_per_task {} is not a multiple of shards_per_task {}",
                self.envs_per_task, self.shards_per_task
            ));
        }
        let transitions = self.steps_per_task.saturating_mul(ids.len());
        if transitions < self.ppo.minibatches {
            return bad(format!(
                "{transitions} transitions per iteration cannot fill {} minibatches",
                self.ppo.minibatches
            ));
        }
        self.policy.n_cells = n_cells;
        // Zero-pad every task vector to the largest (decisions D16), or to
        // the network's width when it starts from wider trained weights.
        self.policy.other_dim = ids
            .iter()
            .map(|t| t.task_observation_len())
            .max()
            .unwrap_or(0)
            .max(self.policy.other_dim);
        self.policy.validate().map_err(PolicyError::from)?;
        self.ppo.validate()?;
        if let Some(rows) = &self.fixed_robot {
            let body = preco_sim::Body::from_codes(rows)
                .map_err(|e| TrainError::Config(format!("fixed_robot: {e}")))?;
            if (body.width(), body.height()) != (self.width, self.height) {
                return bad(format!(
                    "fixed_robot is {}×{}, the design space {}×{}",
                    body.width(),
                    body.height(),
                    self.width,
                    self.height
                ));
            }
            if !preco_envs::is_valid_design(&body) {
                return bad(
                    "fixed_robot is not a valid design (one connected piece with an actuator)"
                        .into(),
                );
            }
            if let Some(pairs) = &self.fixed_connections {
                let signed: Vec<(i64, i64)> =
                    pairs.iter().map(|&(a, b)| (a as i64, b as i64)).collect();
                body.validate_connections(&signed)
                    .map_err(|e| TrainError::Config(format!("fixed_connections: {e}")))?;
                if !body.is_connected_through(pairs) {
                    return bad("fixed_connections do not hold fixed_robot together".into());
                }
            }
        } else if self.fixed_connections.is_some() {
            return bad("fixed_connections without a fixed_robot".into());
        }
        // D44 and D60 act on PreCo's one-step design: a fixed robot designs
        // nothing and CuCo's NCA grows from a seed under its own gate (D30).
        let not_preco_design = |fixed: &'static str, cuco: &'static str| {
            if self.fixed_robot.is_some() {
                Some(fixed)
            } else if self.nca_design.is_some() {
                Some(cuco)
            } else {
                None
            }
        };
        if !self.invalid_design.is_end() {
            if let Some(why) = not_preco_design(
                "a fixed_robot has no design to repair",
                "CuCo's NCA designer keeps the reference's rule (decisions D30)",
            ) {
                return bad(format!(
                    "invalid_design = {}: {why}",
                    self.invalid_design.name()
                ));
            }
        }
        if self.ppo.empty_floor.is_some() {
            if let Some(why) = not_preco_design(
                "a fixed_robot has no design to sample",
                "CuCo's NCA designer keeps the reference's distribution (decisions D30)",
            ) {
                return bad(format!("ppo.empty_floor: {why}"));
            }
        }
        if let Some(n) = self.ppo.body_episodes.filter(|&n| n > 1) {
            if self.fixed_robot.is_some() {
                return bad(format!(
                    "ppo.body_episodes = {n}: a fixed_robot has no design to hold"
                ));
            }
        }
        let cuco = self.policy.variant == preco_policy::Variant::Cuco;
        match &self.nca_design {
            None if cuco => {
                return bad("the cuco network needs nca_design (its design MDP)".into());
            }
            None => {}
            Some(_) if !cuco => {
                return bad(format!(
                    "nca_design needs the cuco network, not policy.variant {:?}",
                    self.policy.variant
                ));
            }
            Some(_) if self.fixed_robot.is_some() => {
                return bad("nca_design with a fixed_robot (nothing to design)".into());
            }
            Some(nca) => {
                if nca.design_steps == 0 {
                    return bad("nca_design.design_steps is 0".into());
                }
                for (task, rows) in &nca.initial_designs {
                    let id = TaskId::from_name(task).map_err(|e| {
                        TrainError::Config(format!("nca_design.initial_designs: {e}"))
                    })?;
                    if !ids.contains(&id) {
                        return bad(format!(
                            "nca_design.initial_designs names {task}, which is not a task of the run"
                        ));
                    }
                    let body = preco_sim::Body::from_codes(rows).map_err(|e| {
                        TrainError::Config(format!("nca_design.initial_designs[{task}]: {e}"))
                    })?;
                    if (body.width(), body.height()) != (self.width, self.height) {
                        return bad(format!(
                            "nca_design.initial_designs[{task}] is {}×{}, the design space {}×{}",
                            body.width(),
                            body.height(),
                            self.width,
                            self.height
                        ));
                    }
                }
            }
        }
        Ok((self, ids))
    }

    /// The resolved config (derived sizes filled in), checked.
    pub fn resolved(self) -> Result<TrainConfig, TrainError> {
        Ok(self.resolve()?.0)
    }

    /// This config on the network and design space of a trained run's
    /// `source` (what a fine-tune run keeps of it).
    pub fn on_network_of(mut self, source: &TrainConfig) -> TrainConfig {
        self.policy = source.policy.clone();
        self.width = source.width;
        self.height = source.height;
        self.fixed_robot = source.fixed_robot.clone();
        self.fixed_connections = source.fixed_connections.clone();
        // A CuCo network keeps designing in its own MDP (decisions D30): a
        // task it trained on starts from its own canvas, any other from the
        // first training task's.
        self.nca_design = source.nca_design.clone().map(|mut n| {
            let fallback = source
                .tasks
                .iter()
                .find_map(|t| n.initial_designs.get(t).cloned());
            n.initial_designs = self
                .tasks
                .iter()
                .filter_map(|t| {
                    let canvas = n.initial_designs.get(t).cloned().or(fallback.clone())?;
                    Some((t.clone(), canvas))
                })
                .collect();
            n
        });
        self
    }

    /// The learning-rate decay horizon in iterations: `lr_horizon` if it
    /// was set, otherwise the run's `iterations` (which `--resume
    /// --iterations N` extends; decisions D15, D27).
    pub fn lr_decay_horizon(&self) -> usize {
        self.lr_horizon.unwrap_or(self.iterations)
    }

    /// The learning rate of iteration `j`: `lr0·max(0, 1 − j/H)`.
    pub fn lr_at(&self, j: usize) -> f64 {
        linear_lr(self.ppo.lr, j, self.lr_decay_horizon())
    }

    /// Steps each environment takes per iteration.
    pub fn horizon(&self) -> usize {
        self.steps_per_task / self.envs_per_task.max(1)
    }

    /// The workers of every task, each task's shards in shard order.
    pub fn worker_configs(&self) -> Result<Vec<Vec<WorkerConfig>>, TrainError> {
        let shards = self.shards_per_task.max(1);
        Ok(self
            .task_ids()?
            .into_iter()
            .map(|t| {
                (0..shards)
                    .map(|s| WorkerConfig {
                        n_envs: self.envs_per_task / shards,
                        shard: s,
                        shards,
                        ..self.worker_config(t)
                    })
                    .collect()
            })
            .collect())
    }

    /// The worker configuration of `task` (all its environments, unsplit):
    /// what evaluation uses, fixed body included.
    pub fn worker_config(&self, task: TaskId) -> WorkerConfig {
        let mut w = WorkerConfig::new(task, self.envs_per_task, self.policy.other_dim);
        w.codesign = CodesignConfig {
            width: self.width,
            height: self.height,
            ..CodesignConfig::default()
        };
        w.codesign.invalid_design = self.invalid_design;
        w.codesign.body_episodes = self.ppo.body_episodes.unwrap_or(1);
        w.gamma = self.ppo.gamma;
        w.empty_floor = self.ppo.empty_floor;
        w.fixed_body = self
            .fixed_robot
            .as_ref()
            .and_then(|rows| preco_sim::Body::from_codes(rows).ok());
        w.fixed_connections = self.fixed_connections.clone();
        if let Some(nca) = &self.nca_design {
            // CuCo (decisions D30): its design steps, growth gate and raw
            // windows, and the stage's initial canvas.
            w.codesign.design_steps = nca.design_steps;
            w.codesign.growth_gate = true;
            w.codesign.design_encoding = preco_envs::DesignEncoding::Raw;
            w.initial_design = nca
                .initial_designs
                .get(task.name())
                .and_then(|rows| preco_sim::Body::from_codes(rows).ok());
        }
        w
    }
}

/// What one iteration did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct IterationReport {
    /// Iteration index (0-based).
    pub iteration: usize,
    /// Environment steps so far, all tasks.
    pub timesteps: u64,
    /// Finished training episodes so far, all tasks.
    pub episodes: u64,
    /// Mean over tasks of the last-10-episode training return.
    pub train_score: f64,
    /// Mean deterministic return over tasks, on evaluation iterations.
    pub eval_score: Option<f64>,
    /// Per-task deterministic returns (evaluation iterations).
    pub eval: Vec<(String, f64)>,
    /// The deterministic design of the first task (evaluation iterations).
    pub eval_design: Option<Vec<Vec<i64>>>,
    /// PPO statistics.
    pub update: UpdateStats,
    /// Share of this iteration's finished episodes with a valid design.
    pub design_success_rate: f64,
    /// Seconds collecting rollouts.
    pub rollout_seconds: f64,
    /// Seconds in the PPO update.
    pub update_seconds: f64,
    /// Wall-clock seconds since the run started (all resumed segments).
    pub wall_seconds: f64,
    /// Transitions collected in this iteration, all tasks.
    pub iteration_steps: u64,
    /// How many versions behind the updated weights the oldest batch was
    /// (0 in synchronous runs; Sample Factory's `version_diff`).
    pub policy_lag: u64,
}

fn one() -> usize {
    1
}

/// A learning rate in short scientific notation: `2.5e-4`, `3e-4`.
pub fn fmt_lr(x: f64) -> String {
    let s = format!("{x:.4e}");
    match s.split_once('e') {
        Some((m, e)) if m.contains('.') => {
            format!("{}e{e}", m.trim_end_matches('0').trim_end_matches('.'))
        }
        _ => s,
    }
}

impl IterationReport {
    /// Every scalar metric of the iteration in `metrics.csv` column order,
    /// `None` where it has no value (`eval_score` off evaluation
    /// iterations): the one list of metric names, behind both the CSV
    /// header and every row.
    fn scalar_metrics(&self) -> [(&'static str, Option<f64>); 21] {
        let r = self;
        let u = &r.update;
        let steps = r.iteration_steps as f64;
        [
            ("timesteps", Some(r.timesteps as f64)),
            ("episodes", Some(r.episodes as f64)),
            ("train_score", Some(r.train_score)),
            ("eval_score", r.eval_score),
            ("policy_loss", Some(u.mean.policy_loss)),
            ("value_loss", Some(u.mean.value_loss)),
            ("entropy", Some(u.mean.entropy)),
            ("approx_kl", Some(u.mean.approx_kl)),
            ("clip_fraction", Some(u.mean.clip_fraction)),
            ("cell_clip_fraction", Some(u.mean.cell_clip_fraction)),
            ("grad_norm", Some(u.mean.grad_norm)),
            ("loss_first_minibatch", Some(u.first_loss)),
            ("loss_first_minibatch_after", Some(u.first_loss_after)),
            ("lr", Some(u.lr)),
            ("design_success_rate", Some(r.design_success_rate)),
            ("design_entropy", Some(u.design_entropy)),
            ("rollout_seconds", Some(r.rollout_seconds)),
            ("update_seconds", Some(r.update_seconds)),
            (
                "env_steps_per_second",
                Some(steps / r.rollout_seconds.max(1e-9)),
            ),
            ("wall_seconds", Some(r.wall_seconds)),
            ("policy_lag", Some(r.policy_lag as f64)),
        ]
    }

    /// The metric columns of a run on `tasks`: the scalar metrics, then
    /// `eval/<task>` for each task.
    pub fn metric_columns(tasks: &[TaskId]) -> Vec<String> {
        let mut c: Vec<String> = IterationReport::default()
            .scalar_metrics()
            .iter()
            .map(|(name, _)| name.to_string())
            .collect();
        c.extend(tasks.iter().map(|t| format!("eval/{}", t.name())));
        c
    }

    /// An iteration's metrics row, by column name (what `metrics.csv`
    /// holds and the service reports): the metrics it has values for, in
    /// column order.
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut values: Vec<(String, f64)> = self
            .scalar_metrics()
            .into_iter()
            .filter_map(|(name, value)| Some((name.to_string(), value?)))
            .collect();
        if self.eval_score.is_some() {
            for (task, ret) in &self.eval {
                values.push((format!("eval/{task}"), *ret));
            }
        }
        values
    }
}

/// A training run: the loop over iterations between a rollout side and an
/// update side, with evaluation, metrics, the best design and checkpoints.
pub struct Trainer {
    config: TrainConfig,
    tasks: Vec<TaskId>,
    rollouts: Box<dyn RolloutSide>,
    updates: Box<dyn UpdateSide>,
    iteration: usize,
    out_dir: PathBuf,
    best_eval: f64,
    wall_before: f64,
    started: Instant,
    metrics: Option<MetricsSink>,
    /// The iteration the run (re)started at.
    resumed_at: usize,
    /// The planned iterations saved in the checkpoint a resumed run started
    /// from (for the learning-rate schedule's log line).
    planned_before: Option<usize>,
    /// Extra metadata written into every checkpoint (CuCo's stage).
    checkpoint_metadata: std::collections::BTreeMap<String, String>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("config", &self.config)
            .field("iteration", &self.iteration)
            .field("out_dir", &self.out_dir)
            .finish_non_exhaustive()
    }
}

/// The run config and completed iterations stored in a checkpoint, after
/// checking its format tag.
pub fn read_run(f: &TensorFile, path: &Path) -> Result<(TrainConfig, usize), TrainError> {
    let err = |message: String| {
        TrainError::Policy(PolicyError::File {
            path: path.to_path_buf(),
            message,
        })
    };
    let format = f.meta("format/checkpoint", path)?;
    if format != CHECKPOINT_FORMAT {
        return Err(err(format!(
            "metadata `format/checkpoint` is {format:?}, expected {CHECKPOINT_FORMAT:?}"
        )));
    }
    let config: TrainConfig = serde_json::from_str(f.meta("train/config", path)?)
        .map_err(|e| err(format!("metadata `train/config`: {e}")))?;
    config
        .policy
        .validate()
        .map_err(|e| err(format!("metadata `train/config`: policy.{e}")))?;
    let iteration = f
        .meta("train/iteration", path)?
        .parse()
        .map_err(|e| err(format!("metadata `train/iteration`: {e}")))?;
    Ok((config, iteration))
}

/// The file beside a checkpoint that holds the run's wall-clock seconds up
/// to it (`checkpoint.timing.json`). Timings are not run state: kept out of
/// the checkpoint, two runs that did the same work write the same
/// checkpoint bytes (decisions D24).
pub fn timing_path(checkpoint: &Path) -> PathBuf {
    checkpoint.with_extension("timing.json")
}

/// The wall-clock seconds a timing file records for `iteration`, or 0 (the
/// resumed segments then count from 0) if it is missing, unreadable or of
/// another iteration (a crash between the checkpoint and its timing file).
fn read_timing(path: &Path, iteration: usize) -> f64 {
    let timing = std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok());
    let recorded = timing.as_ref().and_then(|t| {
        let at = t.get("iteration")?.as_u64()?;
        let s = t.get("wall_seconds")?.as_f64()?;
        (at == iteration as u64 && s.is_finite() && s >= 0.0).then_some(s)
    });
    if recorded.is_none() {
        tracing::info!(
            path = %path.display(),
            iteration,
            "no wall-clock time recorded for this checkpoint; wall_seconds counts from 0"
        );
    }
    recorded.unwrap_or(0.0)
}

/// Where a resumed run continues: the loop's own counters in a checkpoint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunProgress {
    /// Iterations completed.
    pub iteration: usize,
    /// Best mean evaluation return so far.
    pub best_eval: f64,
    /// Wall-clock seconds of the earlier segments.
    pub wall_seconds: f64,
}

impl RunProgress {
    /// A run that has not started.
    pub fn start() -> RunProgress {
        RunProgress {
            iteration: 0,
            best_eval: f64::NEG_INFINITY,
            wall_seconds: 0.0,
        }
    }

    /// The counters saved in the checkpoint `f` read from `path`, and the
    /// wall-clock seconds in its timing file ([`timing_path`]; 0 without
    /// one, or with one of another iteration).
    pub fn read(f: &TensorFile, path: &Path) -> Result<RunProgress, TrainError> {
        let (_, iteration) = read_run(f, path)?;
        let scalar = |name: &str| -> Result<f64, TrainError> { Ok(f.f64(name, &[1], path)?[0]) };
        // Checkpoints written before the timing file held the time themselves.
        let wall_seconds = if f.arrays.contains_key("train/wall_seconds") {
            scalar("train/wall_seconds")?
        } else {
            read_timing(&timing_path(path), iteration)
        };
        Ok(RunProgress {
            iteration,
            best_eval: scalar("train/best_eval")?,
            wall_seconds,
        })
    }
}

/// A checkpoint's config made ready to continue, with `iterations`, if
/// given, as the new total. An explicit learning-rate horizon is kept; a
/// defaulted one (`lr_horizon: None`) stays defaulted, so it follows the new
/// total and extending a run extends the decay (decisions D27).
pub fn resume_config(
    f: &TensorFile,
    path: &Path,
    iterations: Option<usize>,
) -> Result<TrainConfig, TrainError> {
    let (mut config, _) = read_run(f, path)?;
    if let Some(n) = iterations {
        config.iterations = n;
    }
    // A stored config that no longer resolves is the file's fault: say so.
    let (config, _) = config.resolve().map_err(|e| {
        TrainError::Policy(PolicyError::File {
            path: path.to_path_buf(),
            message: format!("metadata `train/config`: {e}"),
        })
    })?;
    Ok(config)
}

/// Refuses a checkpoint whose weights were built for another network than
/// its own `train/config` names.
pub(crate) fn check_weights_config(
    weights: &PolicyConfig,
    config: &TrainConfig,
    path: &Path,
) -> Result<(), TrainError> {
    if weights == &config.policy {
        return Ok(());
    }
    Err(TrainError::Policy(PolicyError::File {
        path: path.to_path_buf(),
        message: "the weights' config differs from `train/config`".into(),
    }))
}

/// A fine-tune run's config: `config` with the trained policy's network and
/// design space, resolved.
pub fn finetune_config(
    mut config: TrainConfig,
    source: &crate::TrainedPolicy,
) -> Result<TrainConfig, TrainError> {
    config = config.on_network_of(&source.config);
    config.policy = source.policy.config().clone();
    let (config, _) = config.resolve()?;
    if config.policy != *source.policy.config() {
        return Err(TrainError::Config(format!(
            "the fine-tune tasks need a {}-wide task vector; the trained network takes {}",
            config.policy.other_dim,
            source.policy.config().other_dim
        )));
    }
    Ok(config)
}

/// The observation statistics a fine-tune run starts from, one per task
/// of `config` (decisions D17).
pub fn finetune_stats(
    config: &TrainConfig,
    source: &crate::TrainedPolicy,
) -> Result<Vec<preco_policy::RunningMeanStd>, TrainError> {
    Ok(config
        .task_ids()?
        .into_iter()
        .map(|t| {
            let (stats, from) = source.stats_for(t);
            tracing::info!(task = t.name(), statistics = ?from, "fine-tune observation statistics");
            stats
        })
        .collect())
}

impl Trainer {
    /// A fresh run writing into `out_dir`, on the CPU.
    pub fn new(config: TrainConfig, out_dir: PathBuf) -> Result<Trainer, TrainError> {
        Trainer::new_on(config, out_dir, &Device::Cpu)
    }

    /// A fresh run whose network lives on `device` (a GPU with the `cuda`
    /// feature; environments always run on the CPU).
    pub fn new_on(
        config: TrainConfig,
        out_dir: PathBuf,
        device: &Device,
    ) -> Result<Trainer, TrainError> {
        let (config, _) = config.resolve()?;
        let policy = Policy::new(config.policy.clone(), config.seed, device)?;
        let learner = Learner::new(policy, config.ppo.clone());
        let rollouts =
            EmbeddedRollouts::new(config.worker_configs()?, config.seed, config.horizon())?;
        Trainer::start_embedded(config, out_dir, learner, rollouts)
    }

    /// A run that starts at iteration 0 in this process (lagged if its
    /// config says so).
    fn start_embedded(
        config: TrainConfig,
        out_dir: PathBuf,
        learner: Learner,
        rollouts: EmbeddedRollouts,
    ) -> Result<Trainer, TrainError> {
        let rollouts = if config.max_policy_lag > 0 {
            rollouts.lagged(None)
        } else {
            rollouts
        };
        Trainer::from_sides(
            config,
            out_dir,
            Box::new(rollouts),
            Box::new(learner),
            RunProgress::start(),
        )
    }

    /// A fresh run (iteration 0, fresh optimiser and statistics) that starts
    /// from `policy`'s weights instead of `config.seed`'s initialisation:
    /// CuCo's next curriculum stage (decisions D30).
    pub fn new_with_policy(
        config: TrainConfig,
        out_dir: PathBuf,
        policy: Policy,
    ) -> Result<Trainer, TrainError> {
        let (config, _) = config.resolve()?;
        let learner = Learner::new(policy, config.ppo.clone());
        let rollouts =
            EmbeddedRollouts::new(config.worker_configs()?, config.seed, config.horizon())?;
        Trainer::start_embedded(config, out_dir, learner, rollouts)
    }

    /// Adds `key = value` to the metadata of every checkpoint this run
    /// writes (CuCo's `cuco/stage`).
    pub fn set_checkpoint_metadata(&mut self, key: &str, value: String) {
        self.checkpoint_metadata.insert(key.to_string(), value);
    }

    /// A fine-tune run (PreCo-FT): a new run on `config`'s tasks from a
    /// trained policy's weights, with a fresh optimiser and each task's
    /// observation statistics from the trained run, pooled for unseen tasks
    /// (decisions D17, D21). The network and design space are the trained
    /// policy's; `config` gives everything else.
    pub fn finetune_on(
        config: TrainConfig,
        out_dir: PathBuf,
        source: &crate::TrainedPolicy,
        device: &Device,
    ) -> Result<Trainer, TrainError> {
        let config = finetune_config(config, source)?;
        let policy = Policy::new(config.policy.clone(), config.seed, device)?;
        policy.set_values(&source.policy.values()?)?;
        let learner = Learner::new(policy, config.ppo.clone());
        let stats = finetune_stats(&config, source)?;
        let rollouts = EmbeddedRollouts::with_stats(
            config.worker_configs()?,
            config.seed,
            config.horizon(),
            &stats,
        )?;
        Trainer::start_embedded(config, out_dir, learner, rollouts)
    }

    /// A run over given sides (the service's learner node passes a rollout
    /// side fed by remote actors), continuing from `progress`.
    pub fn from_sides(
        config: TrainConfig,
        out_dir: PathBuf,
        rollouts: Box<dyn RolloutSide>,
        updates: Box<dyn UpdateSide>,
        progress: RunProgress,
    ) -> Result<Trainer, TrainError> {
        let (config, tasks) = config.resolve()?;
        if updates.policy().config() != &config.policy {
            return Err(TrainError::Config(
                "the weights' network config differs from the run's".into(),
            ));
        }
        Ok(Trainer {
            config,
            tasks,
            rollouts,
            updates,
            iteration: progress.iteration,
            out_dir,
            best_eval: progress.best_eval,
            wall_before: progress.wall_seconds,
            started: Instant::now(),
            metrics: None,
            resumed_at: progress.iteration,
            planned_before: None,
            checkpoint_metadata: Default::default(),
        })
    }

    /// Continues the run saved in `checkpoint`; `iterations`, if given,
    /// replaces the planned total (and the learning-rate horizon with it,
    /// unless the run set one explicitly; decisions D27).
    pub fn resume(
        checkpoint: &Path,
        out_dir: PathBuf,
        iterations: Option<usize>,
    ) -> Result<Trainer, TrainError> {
        Trainer::resume_on(checkpoint, out_dir, iterations, &Device::Cpu)
    }

    /// [`Trainer::resume`] with the network on `device`.
    pub fn resume_on(
        checkpoint: &Path,
        out_dir: PathBuf,
        iterations: Option<usize>,
        device: &Device,
    ) -> Result<Trainer, TrainError> {
        let f = TensorFile::load(checkpoint)?;
        let config = resume_config(&f, checkpoint, iterations)?;
        let learner = Learner::read(&f, checkpoint, device)?;
        check_weights_config(learner.policy.config(), &config, checkpoint)?;
        let mut rollouts = EmbeddedRollouts::restore(
            config.worker_configs()?,
            config.seed,
            config.horizon(),
            &f,
            checkpoint,
        )?;
        if config.max_policy_lag > 0 {
            let acting = crate::sides::read_acting(&f, checkpoint, &learner.policy)?;
            rollouts = rollouts.lagged(acting);
        }
        let progress = RunProgress::read(&f, checkpoint)?;
        let (saved, _) = read_run(&f, checkpoint)?;
        let mut trainer = Trainer::from_sides(
            config,
            out_dir,
            Box::new(rollouts),
            Box::new(learner),
            progress,
        )?;
        trainer.planned_before = Some(saved.iterations);
        Ok(trainer)
    }

    /// The resolved configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Iterations completed.
    pub fn iteration(&self) -> usize {
        self.iteration
    }

    /// The current weights.
    pub fn policy(&self) -> &Policy {
        self.updates.policy()
    }

    /// The run directory.
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }

    /// The learning-rate schedule in words, as the run logs it at its
    /// start: `linear 2.5e-4 → 0 over 5 iterations (horizon extended from 2
    /// by --iterations on resume); resuming at iteration 2 with lr 1.5e-4`.
    pub fn lr_schedule(&self) -> String {
        let c = &self.config;
        let h = c.lr_decay_horizon();
        let mut s = if h == 0 {
            format!("constant {} (--lr-horizon 0)", fmt_lr(c.ppo.lr))
        } else {
            let why = match (c.lr_horizon, self.planned_before) {
                (Some(_), _) => {
                    "a fixed horizon: --lr-horizon, or the main job's (D34)".to_string()
                }
                (None, Some(before)) if before < c.iterations => {
                    format!("horizon extended from {before} by --iterations on resume")
                }
                (None, Some(before)) if before > c.iterations => {
                    format!("horizon shortened from {before} by --iterations on resume")
                }
                (None, _) => "the run's --iterations".to_string(),
            };
            format!(
                "linear {} → 0 over {h} iterations ({why})",
                fmt_lr(c.ppo.lr)
            )
        };
        if self.iteration > 0 {
            s += &format!(
                "; resuming at iteration {} with lr {}",
                self.iteration,
                fmt_lr(c.lr_at(self.iteration))
            );
        }
        let (first_zero, last) = (h.max(self.iteration), c.iterations.saturating_sub(1));
        if h > 0 && first_zero < c.iterations {
            s += &if first_zero == last {
                format!("; iteration {last} runs at lr 0")
            } else {
                format!("; iterations {first_zero}–{last} run at lr 0")
            };
        }
        s
    }

    /// Rollouts of every task, then one PPO update.
    pub fn step(&mut self) -> Result<IterationReport, TrainError> {
        let j = self.iteration;
        let lr = self.config.lr_at(j);
        let t0 = Instant::now();
        let version = self.updates.version();
        let batches: Vec<TrajectoryBatch> =
            self.rollouts.collect(self.updates.policy(), version, j)?;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mut rng = stream(self.config.seed, j, UPDATE_STREAM);
        let design_weight = self.config.ppo.design_weight_at(j);
        let floor = EmptyFloor::of(self.config.ppo.empty_floor.as_ref(), j);
        let update = self
            .updates
            .update(&batches, lr, design_weight, floor, &mut rng)?;
        let update_seconds = t1.elapsed().as_secs_f64();
        let finished: Vec<_> = batches.iter().flat_map(|b| b.episodes.iter()).collect();
        let design_success_rate = if finished.is_empty() {
            f64::NAN
        } else {
            finished.iter().filter(|e| e.design_success).count() as f64 / finished.len() as f64
        };
        self.iteration += 1;
        let scores: Vec<f64> = batches
            .iter()
            .map(|b| b.report.recent_score)
            .filter(|s| s.is_finite())
            .collect();
        Ok(IterationReport {
            iteration: j,
            timesteps: batches.iter().map(|b| b.report.steps).sum(),
            episodes: batches.iter().map(|b| b.report.episodes).sum(),
            train_score: if scores.is_empty() {
                f64::NAN
            } else {
                scores.iter().sum::<f64>() / scores.len() as f64
            },
            eval_score: None,
            eval: Vec::new(),
            eval_design: None,
            update,
            design_success_rate,
            rollout_seconds,
            update_seconds,
            wall_seconds: self.wall_before + self.started.elapsed().as_secs_f64(),
            iteration_steps: batches.iter().map(|b| b.len() as u64).sum(),
            policy_lag: batches
                .iter()
                .map(|b| version.saturating_sub(b.policy_version))
                .max()
                .unwrap_or(0),
        })
    }

    /// Deterministic episodes (argmax design, mean actions), one per task,
    /// with each task's training statistics frozen.
    pub fn evaluate(&self) -> Result<Vec<EvalResult>, TrainError> {
        self.rollouts.evaluate(self.updates.policy())
    }

    /// Runs until the planned number of iterations: evaluation every
    /// `eval_interval` iterations, metrics every iteration, checkpoints every
    /// `checkpoint_interval` and at the end. `observe` sees every report.
    pub fn run(&mut self, mut observe: impl FnMut(&IterationReport)) -> Result<(), TrainError> {
        std::fs::create_dir_all(&self.out_dir).map_err(|source| TrainError::Io {
            path: self.out_dir.clone(),
            source,
        })?;
        let h = self.config.lr_decay_horizon();
        if h > 0 && h.max(self.iteration) < self.config.iterations {
            tracing::warn!("lr schedule: {}", self.lr_schedule());
        } else {
            tracing::info!("lr schedule: {}", self.lr_schedule());
        }
        let p = &self.config.ppo;
        match p.design_weight_iterations {
            _ if p.design_weight == 1.0 => tracing::info!(
                "design rows count as control rows (the reference's plain mean; decisions D33, D37)"
            ),
            Some(0) => tracing::info!(
                "design rows count as control rows (--design-weight-iterations 0; decisions D36)"
            ),
            Some(n) if n < self.config.iterations => tracing::info!(
                "design rows weighted {} for iterations 0–{}, then 1 (decisions D33, D36)",
                p.design_weight,
                n - 1
            ),
            _ => tracing::info!(
                "design rows weighted {} throughout (decisions D33)",
                p.design_weight
            ),
        }
        match p.value_clip {
            ValueClip::Surrogate => {}
            ValueClip::Range(c) => tracing::info!(
                "value loss clipped at ±{c} (the surrogate's ±{}; decisions D39)",
                p.clip
            ),
            ValueClip::Off => tracing::info!("value loss not clipped (decisions D39)"),
        }
        if let Some(s) = p.design_lr_scale {
            tracing::info!(
                "design-only parameters learn at {s} × the learning rate (decisions D43)"
            );
        }
        if let Some(k) = p.design_batch_iterations {
            tracing::info!(
                "the design trains every {k} iterations on all their design rows (decisions D46)"
            );
        }
        if p.design_baseline == DesignBaseline::Population {
            tracing::info!(
                "design rows' advantages taken against the update's bodies (decisions D47)"
            );
        }
        if p.design_baseline == DesignBaseline::Episode {
            tracing::info!(
                "each body judged by its whole episode's return against the bodies whose episodes ended with it (decisions D51)"
            );
        }
        if let Some(f) = &p.empty_floor {
            tracing::info!(
                "sampled designs keep each cell empty with probability at least {} falling to 0 over {} iterations (decisions D60)",
                f.probability,
                f.iterations
            );
        }
        if let Some(n) = p.body_episodes.filter(|&n| n > 1) {
            tracing::info!(
                "each sampled body lives {n} episodes and is judged by its last (decisions D55)"
            );
        }
        if self.config.invalid_design == InvalidDesign::KeepLargestPart {
            tracing::info!(
                "an invalid sampled design keeps its largest actuated part (decisions D44)"
            );
        }
        if let Some(c) = p.design_entropy_coef {
            tracing::info!(
                "design rows' entropy coefficient {c} (control rows' {}; decisions D38)",
                p.entropy_coef
            );
        }
        while self.iteration < self.config.iterations {
            let mut report = self.step()?;
            let j = report.iteration;
            if j.is_multiple_of(self.config.eval_interval.max(1))
                || self.iteration == self.config.iterations
            {
                let results = self.evaluate()?;
                let mean =
                    results.iter().map(|r| r.total_return).sum::<f64>() / results.len() as f64;
                report.eval_score = Some(mean);
                report.eval = results
                    .iter()
                    .map(|r| (r.task.to_string(), r.total_return))
                    .collect();
                report.eval_design = results.first().map(|r| r.design.to_codes());
                if mean > self.best_eval {
                    self.best_eval = mean;
                    self.save_best(&results, j)?;
                }
            }
            self.record(&report)?;
            observe(&report);
            if self
                .iteration
                .is_multiple_of(self.config.checkpoint_interval.max(1))
                || self.iteration == self.config.iterations
            {
                self.save_checkpoint(&self.out_dir.join(CHECKPOINT_FILE))?;
            }
        }
        let notes = serde_json::json!({ "tasks": self.config.tasks, "iteration": self.iteration });
        self.updates
            .policy()
            .save(&self.out_dir.join("policy.safetensors"), notes)?;
        Ok(())
    }

    fn record(&mut self, r: &IterationReport) -> Result<(), TrainError> {
        record_metrics(
            &mut self.metrics,
            &self.out_dir,
            || IterationReport::metric_columns(&self.tasks),
            self.resumed_at,
            r.iteration,
            &r.metrics(),
        )
    }

    fn save_best(&self, results: &[EvalResult], iteration: usize) -> Result<(), TrainError> {
        write_best_design(&self.out_dir, results, iteration, &self.config)
    }

    /// Writes everything needed to continue exactly (weights, optimiser,
    /// statistics, environment logs, counters, config) atomically, then the
    /// wall-clock time beside it ([`timing_path`]).
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), TrainError> {
        let mut f = TensorFile::default();
        self.updates.snapshot(&mut f)?;
        self.rollouts.snapshot(&mut f)?;
        let config =
            serde_json::to_string(&self.config).map_err(|e| TrainError::Config(e.to_string()))?;
        f.metadata
            .insert("format/checkpoint".into(), CHECKPOINT_FORMAT.into());
        f.metadata.insert("train/config".into(), config);
        f.metadata
            .insert("train/iteration".into(), self.iteration.to_string());
        for (k, v) in &self.checkpoint_metadata {
            f.metadata.insert(k.clone(), v.clone());
        }
        f.insert(
            "train/best_eval",
            vec![1],
            ArrayData::F64(vec![self.best_eval]),
        );
        f.save(path)?;
        let wall = self.wall_before + self.started.elapsed().as_secs_f64();
        let timing = serde_json::json!({ "iteration": self.iteration, "wall_seconds": wall });
        preco_fsio::write_atomic_creating_dirs(&timing_path(path), timing.to_string().as_bytes())?;
        tracing::debug!(path = %path.display(), iteration = self.iteration, "checkpoint written");
        Ok(())
    }
}

/// Writes `best_design.json` (a robot file, `preco train --robot` reads it
/// back: a fixed robot keeps its connections, a designed one is fully
/// connected; with every task's evaluation) and `best_design.png` into
/// `out_dir`, atomically: the first task's deterministic body at
/// `iteration`.
pub(crate) fn write_best_design(
    out_dir: &Path,
    results: &[EvalResult],
    iteration: usize,
    config: &TrainConfig,
) -> Result<(), TrainError> {
    let Some(first) = results.first() else {
        return Ok(());
    };
    let json = serde_json::json!({
        "body": first.design.to_codes(),
        "connections": config.fixed_connections,
        "iteration": iteration,
        "eval": results.iter().map(|r| serde_json::json!({
            "task": r.task, "return": r.total_return, "steps": r.steps,
            "design_success": r.design_success,
        })).collect::<Vec<_>>(),
    });
    let path = out_dir.join("best_design.json");
    let text = serde_json::to_vec_pretty(&json).map_err(|e| TrainError::Config(e.to_string()))?;
    preco_fsio::write_atomic_creating_dirs(&path, &text)?;
    if first.design.voxel_count() > 0 {
        preco_render::write_design_png(&first.design, out_dir.join("best_design.png"), 32)?;
    }
    Ok(())
}

/// Appends one row to a run's metrics, opening `sink` on first use; the
/// opening drops the rows a crashed run wrote after its checkpoint at
/// `resumed_at` (D19).
pub(crate) fn record_metrics(
    sink: &mut Option<MetricsSink>,
    out_dir: &Path,
    columns: impl FnOnce() -> Vec<String>,
    resumed_at: usize,
    iteration: usize,
    values: &[(String, f64)],
) -> Result<(), TrainError> {
    if sink.is_none() {
        let cols = columns();
        let refs: Vec<&str> = cols.iter().map(String::as_str).collect();
        *sink = Some(MetricsSink::resume_at(out_dir, &refs, resumed_at as i64)?);
    }
    let refs: Vec<(&str, f64)> = values.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    if let Some(m) = sink.as_mut() {
        m.record(iteration as i64, &refs)?;
    }
    Ok(())
}
