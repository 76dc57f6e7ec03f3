//! MeCo, the meta-learning baseline of the PreCo paper (Appendix C.2): the
//! same universal co-design network and PPO as PreCo, trained with Reptile
//! over the K pre-training tasks (`modular-codesign.md` §5.3, decisions D31).
//!
//! Each outer step starts K inner loops from the meta-parameters θ, one per
//! task, all from the same θ and each with a fresh Adam: `inner_iterations`
//! PPO iterations on that task alone give θ'_k. Then
//! `θ ← θ + meta_lr·(mean_k θ'_k − θ)`. One outer step costs
//! `inner_iterations·K` policy iterations; `timesteps` counts every inner
//! iteration of every task.
//!
//! The pieces are PreCo's: each task's rollouts are an [`EmbeddedRollouts`]
//! of that task alone (its own observation and reward statistics, its
//! episodes running on across inner loops), each inner loop a [`Learner`].
//! The checkpoint has the layout a [`crate::Trainer`] writes (θ as the
//! weights, every task's worker state, `train/config` with all K tasks), so
//! [`crate::TrainedPolicy::load`], `preco eval` and fine-tuning read it as
//! they read a PreCo run; `meco/config` marks it as MeCo's.
//!
//! ```no_run
//! use preco_coordinator::meco::{MecoSettings, MecoTrainer};
//! use preco_coordinator::TrainConfig;
//! let mut config = TrainConfig::small(vec!["Walker-v0".into(), "UpStepper-v0".into()]);
//! config.iterations = 2; // outer steps
//! let mut t = MecoTrainer::new(config, MecoSettings::default(), "runs/meco".into()).unwrap();
//! t.run(|r| println!("{}: {:?}", r.report.iteration, r.report.eval_score)).unwrap();
//! ```

use crate::sides::{EmbeddedRollouts, RolloutSide};
use crate::train::{
    check_weights_config, resume_config, timing_path, IterationReport, RunProgress, TrainConfig,
    TrainError, CHECKPOINT_FORMAT,
};
use candle_core::Device;
use preco_actor::EvalResult;
use preco_envs::TaskId;
use preco_learner::{linear_lr, DesignBaseline, Learner, LossStats, UpdateStats};
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::{Policy, PolicyError};
use preco_streams::{stream, UPDATE_STREAM};
use preco_telemetry::MetricsSink;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Checkpoint metadata key of the MeCo settings (its presence marks a MeCo
/// checkpoint).
pub const MECO_META: &str = "meco/config";

/// The metric columns MeCo adds after PreCo's.
pub const MECO_COLUMNS: [&str; 2] = ["policy_iterations", "meta_step_norm"];

/// What MeCo adds to a PreCo run's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MecoSettings {
    /// PPO iterations of each task's inner loop per outer step (the paper's
    /// 20).
    pub inner_iterations: usize,
    /// Reptile's meta learning rate (the paper's 0.25), constant.
    pub meta_lr: f64,
}

impl Default for MecoSettings {
    fn default() -> MecoSettings {
        MecoSettings {
            inner_iterations: 20,
            meta_lr: 0.25,
        }
    }
}

impl MecoSettings {
    /// Checks the values, naming the field.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.inner_iterations == 0 {
            return Err(TrainError::Config("meco.inner_iterations is 0".into()));
        }
        if !(self.meta_lr.is_finite() && self.meta_lr > 0.0 && self.meta_lr <= 1.0) {
            return Err(TrainError::Config(format!(
                "meco.meta_lr {} is outside (0, 1]",
                self.meta_lr
            )));
        }
        Ok(())
    }

    /// Outer steps that match a PreCo run of `policy_iterations` in policy
    /// iterations on `tasks` tasks: one outer step costs
    /// `inner_iterations·tasks`, rounded up so the budget is at least met.
    pub fn outer_steps_for(&self, policy_iterations: usize, tasks: usize) -> usize {
        let per_step = self.inner_iterations.saturating_mul(tasks).max(1);
        policy_iterations.div_ceil(per_step).max(1)
    }
}

/// Reptile's meta update, parameter by parameter:
/// `θ + meta_lr·(mean_k θ'_k − θ)`, computed in f64 and rounded once to
/// f32. A parameter that no inner loop changed keeps its exact value.
pub fn reptile_update(
    theta: &[Vec<f32>],
    adapted: &[Vec<Vec<f32>>],
    meta_lr: f64,
) -> Result<Vec<Vec<f32>>, TrainError> {
    if adapted.is_empty() {
        return Err(TrainError::Config(
            "reptile update without adapted weights".into(),
        ));
    }
    for (k, a) in adapted.iter().enumerate() {
        let same = a.len() == theta.len() && a.iter().zip(theta).all(|(x, t)| x.len() == t.len());
        if !same {
            return Err(TrainError::Config(format!(
                "reptile update: adapted weights {k} do not have θ's shapes"
            )));
        }
    }
    let k = adapted.len() as f64;
    Ok(theta
        .iter()
        .enumerate()
        .map(|(p, t)| {
            t.iter()
                .enumerate()
                .map(|(i, &x)| {
                    let mean = adapted.iter().map(|a| f64::from(a[p][i])).sum::<f64>() / k;
                    let x = f64::from(x);
                    (x + meta_lr * (mean - x)) as f32
                })
                .collect()
        })
        .collect())
}

/// Global L2 norm of `b − a` over all parameters.
fn step_norm(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| x.iter().zip(y))
        .map(|(&x, &y)| (f64::from(y) - f64::from(x)).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// What one outer step did: PreCo's report (`iteration` = outer step, the
/// update statistics averaged over all inner iterations of all tasks, the
/// times summed over tasks) and MeCo's own numbers.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MecoReport {
    /// The step as PreCo's loop reports an iteration.
    pub report: IterationReport,
    /// Policy iterations so far (outer steps × inner iterations × tasks).
    pub policy_iterations: u64,
    /// L2 norm of the meta update θ_new − θ.
    pub meta_step_norm: f64,
    /// Each task's inner loop, in task order.
    pub inner: Vec<InnerReport>,
}

/// What one task's inner loop did in an outer step.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct InnerReport {
    /// Task name.
    pub task: String,
    /// Mean raw return of the task's last 10 training episodes at the end
    /// of the loop (NaN before any).
    pub train_score: f64,
    /// Each inner PPO update's statistics, in order.
    pub updates: Vec<UpdateStats>,
}

impl MecoReport {
    /// The metrics row: `iteration` (the outer step), PreCo's columns,
    /// then [`MECO_COLUMNS`].
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut m = vec![("iteration".to_string(), self.report.iteration as f64)];
        m.extend(self.report.metrics());
        m.push((MECO_COLUMNS[0].into(), self.policy_iterations as f64));
        m.push((MECO_COLUMNS[1].into(), self.meta_step_norm));
        m
    }

    /// The metric columns of a MeCo run on `tasks`.
    pub fn metric_columns(tasks: &[TaskId]) -> Vec<String> {
        let mut c = vec!["iteration".to_string()];
        c.extend(IterationReport::metric_columns(tasks));
        c.extend(MECO_COLUMNS.iter().map(|s| s.to_string()));
        c
    }
}

/// One task's inner loop's outcome.
struct InnerResult {
    adapted: Vec<Vec<f32>>,
    updates: Vec<UpdateStats>,
    steps: u64,
    episodes: u64,
    train_score: f64,
    finished: usize,
    successes: usize,
    collected: u64,
    rollout_seconds: f64,
    update_seconds: f64,
}

/// A MeCo run: Reptile's outer loop over per-task PPO inner loops, with
/// evaluation of θ, metrics, the best design and checkpoints.
pub struct MecoTrainer {
    config: TrainConfig,
    settings: MecoSettings,
    tasks: Vec<TaskId>,
    /// Each task's rollouts (that task alone), in task order.
    rollouts: Vec<EmbeddedRollouts>,
    /// The meta-parameters θ.
    theta: Policy,
    outer: usize,
    out_dir: PathBuf,
    best_eval: f64,
    wall_before: f64,
    started: Instant,
    metrics: Option<MetricsSink>,
    resumed_at: usize,
}

impl std::fmt::Debug for MecoTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MecoTrainer")
            .field("config", &self.config)
            .field("settings", &self.settings)
            .field("outer", &self.outer)
            .field("out_dir", &self.out_dir)
            .finish_non_exhaustive()
    }
}

/// Whether the file at `path` is a MeCo checkpoint (false when it is
/// missing or unreadable: the caller's own load reports why).
pub fn is_meco_checkpoint(path: &Path) -> bool {
    TensorFile::load(path).is_ok_and(|f| f.metadata.contains_key(MECO_META))
}

/// The MeCo settings of a checkpoint, naming the file when they are missing
/// (a PreCo checkpoint) or malformed.
pub fn read_settings(f: &TensorFile, path: &Path) -> Result<MecoSettings, TrainError> {
    let err = |message: String| {
        TrainError::Policy(PolicyError::File {
            path: path.to_path_buf(),
            message,
        })
    };
    let text = f.metadata.get(MECO_META).ok_or_else(|| {
        err(format!(
            "no metadata `{MECO_META}`: not a MeCo checkpoint (resume it without --algo meco)"
        ))
    })?;
    let s: MecoSettings =
        serde_json::from_str(text).map_err(|e| err(format!("metadata `{MECO_META}`: {e}")))?;
    s.validate()
        .map_err(|e| err(format!("metadata `{MECO_META}`: {e}")))?;
    Ok(s)
}

impl MecoTrainer {
    /// A fresh run on the CPU; `config.iterations` counts outer steps,
    /// `eval_interval`, `checkpoint_interval` and `lr_horizon` too.
    pub fn new(
        config: TrainConfig,
        settings: MecoSettings,
        out_dir: PathBuf,
    ) -> Result<MecoTrainer, TrainError> {
        MecoTrainer::new_on(config, settings, out_dir, &Device::Cpu)
    }

    /// A fresh run whose networks live on `device`.
    pub fn new_on(
        config: TrainConfig,
        settings: MecoSettings,
        out_dir: PathBuf,
        device: &Device,
    ) -> Result<MecoTrainer, TrainError> {
        let config = check_config(config.resolved()?, &settings)?;
        // θ₀ is the initialisation a PreCo run of the same seed starts from.
        let theta = Policy::new(config.policy.clone(), config.seed, device)?;
        let rollouts = config
            .worker_configs()?
            .into_iter()
            .map(|shards| EmbeddedRollouts::new(vec![shards], config.seed, config.horizon()))
            .collect::<Result<Vec<_>, _>>()?;
        MecoTrainer::assemble(
            config,
            settings,
            out_dir,
            rollouts,
            theta,
            RunProgress::start(),
        )
    }

    /// Continues the MeCo run saved in `checkpoint`; `iterations`, if given,
    /// is the new total of outer steps (and the learning-rate horizon with
    /// it, unless the run set one; decisions D27).
    pub fn resume(
        checkpoint: &Path,
        out_dir: PathBuf,
        iterations: Option<usize>,
    ) -> Result<MecoTrainer, TrainError> {
        MecoTrainer::resume_on(checkpoint, out_dir, iterations, &Device::Cpu)
    }

    /// [`MecoTrainer::resume`] with the networks on `device`.
    pub fn resume_on(
        checkpoint: &Path,
        out_dir: PathBuf,
        iterations: Option<usize>,
        device: &Device,
    ) -> Result<MecoTrainer, TrainError> {
        let f = TensorFile::load(checkpoint)?;
        let settings = read_settings(&f, checkpoint)?;
        let config = resume_config(&f, checkpoint, iterations)?;
        let config = check_config(config, &settings)?;
        let pc = preco_policy::weights::config_from_file(&f, checkpoint)?;
        check_weights_config(&pc, &config, checkpoint)?;
        let theta = Policy::new(pc, 0, device)?;
        theta.load_tensor_file(&f, checkpoint)?;
        let rollouts = config
            .worker_configs()?
            .into_iter()
            .map(|shards| {
                EmbeddedRollouts::restore(
                    vec![shards],
                    config.seed,
                    config.horizon(),
                    &f,
                    checkpoint,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let progress = RunProgress::read(&f, checkpoint)?;
        MecoTrainer::assemble(config, settings, out_dir, rollouts, theta, progress)
    }

    fn assemble(
        config: TrainConfig,
        settings: MecoSettings,
        out_dir: PathBuf,
        rollouts: Vec<EmbeddedRollouts>,
        theta: Policy,
        progress: RunProgress,
    ) -> Result<MecoTrainer, TrainError> {
        let tasks = config.task_ids()?;
        Ok(MecoTrainer {
            config,
            settings,
            tasks,
            rollouts,
            theta,
            outer: progress.iteration,
            out_dir,
            best_eval: progress.best_eval,
            wall_before: progress.wall_seconds,
            started: Instant::now(),
            metrics: None,
            resumed_at: progress.iteration,
        })
    }

    /// The resolved configuration (`iterations` = outer steps).
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The MeCo settings.
    pub fn settings(&self) -> &MecoSettings {
        &self.settings
    }

    /// Outer steps completed.
    pub fn iteration(&self) -> usize {
        self.outer
    }

    /// The meta-parameters θ.
    pub fn policy(&self) -> &Policy {
        &self.theta
    }

    /// The run directory.
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }

    /// The learning rate of inner iteration `i` of outer step `outer`: the
    /// linear decay of PreCo (decisions D15, D27) over the run's
    /// `horizon·inner_iterations` inner iterations per task, so the inner
    /// loops of outer step j run where a PreCo run at the same share of its
    /// length would (decisions D31).
    pub fn lr_at(&self, outer: usize, i: usize) -> f64 {
        let n = self.settings.inner_iterations;
        linear_lr(
            self.config.ppo.lr,
            outer * n + i,
            self.config.lr_decay_horizon() * n,
        )
    }

    /// The schedule in words, as the run logs it.
    pub fn schedule(&self) -> String {
        let c = &self.config;
        let s = &self.settings;
        format!(
            "MeCo: {} outer steps × {} tasks × {} inner PPO iterations ({} policy iterations), meta-lr {}; inner lr linear {} → 0 over {} outer steps{}",
            c.iterations,
            self.tasks.len(),
            s.inner_iterations,
            c.iterations * self.tasks.len() * s.inner_iterations,
            s.meta_lr,
            crate::fmt_lr(c.ppo.lr),
            c.lr_decay_horizon(),
            if self.outer > 0 {
                format!("; resuming at outer step {}", self.outer)
            } else {
                String::new()
            }
        )
    }

    /// One outer step: every task's inner loop from θ (in parallel; each
    /// depends only on θ and its own task's state), then Reptile's update.
    pub fn step(&mut self) -> Result<MecoReport, TrainError> {
        let o = self.outer;
        let span = tracing::info_span!("meco_outer", iteration = o);
        let _guard = span.enter();
        let theta = self.theta.values()?;
        let config = &self.config;
        let settings = &self.settings;
        let tasks = &self.tasks;
        let device = self.theta.device().clone();
        let k_tasks = tasks.len();
        let lrs: Vec<f64> = (0..settings.inner_iterations)
            .map(|i| self.lr_at(o, i))
            .collect();
        let mut results: Vec<InnerResult> = self
            .rollouts
            .par_iter_mut()
            .enumerate()
            .map(|(k, side)| {
                inner_loop(
                    side, k, k_tasks, tasks[k], o, &theta, config, settings, &device, &lrs,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let adapted: Vec<Vec<Vec<f32>>> = results
            .iter_mut()
            .map(|r| std::mem::take(&mut r.adapted))
            .collect();
        let next = reptile_update(&theta, &adapted, settings.meta_lr)?;
        let meta_step_norm = step_norm(&theta, &next);
        self.theta.set_values(&next)?;
        self.outer += 1;
        tracing::debug!(iteration = o, meta_step_norm, "meta update");

        let updates: Vec<&UpdateStats> = results.iter().flat_map(|r| r.updates.iter()).collect();
        let scores: Vec<f64> = results
            .iter()
            .map(|r| r.train_score)
            .filter(|s| s.is_finite())
            .collect();
        let finished: usize = results.iter().map(|r| r.finished).sum();
        let successes: usize = results.iter().map(|r| r.successes).sum();
        let report = IterationReport {
            iteration: o,
            timesteps: results.iter().map(|r| r.steps).sum(),
            episodes: results.iter().map(|r| r.episodes).sum(),
            train_score: if scores.is_empty() {
                f64::NAN
            } else {
                scores.iter().sum::<f64>() / scores.len() as f64
            },
            eval_score: None,
            eval: Vec::new(),
            eval_design: None,
            update: mean_update(&updates, self.lr_at(o, 0)),
            design_success_rate: if finished == 0 {
                f64::NAN
            } else {
                successes as f64 / finished as f64
            },
            rollout_seconds: results.iter().map(|r| r.rollout_seconds).sum(),
            update_seconds: results.iter().map(|r| r.update_seconds).sum(),
            wall_seconds: self.wall_before + self.started.elapsed().as_secs_f64(),
            iteration_steps: results.iter().map(|r| r.collected).sum(),
            policy_lag: 0,
        };
        Ok(MecoReport {
            report,
            policy_iterations: (self.outer * k_tasks * settings.inner_iterations) as u64,
            meta_step_norm,
            inner: tasks
                .iter()
                .zip(results)
                .map(|(t, r)| InnerReport {
                    task: t.name().to_string(),
                    train_score: r.train_score,
                    updates: r.updates,
                })
                .collect(),
        })
    }

    /// Deterministic episodes of θ (argmax design, mean actions), one per
    /// task, with each task's training statistics frozen.
    pub fn evaluate(&self) -> Result<Vec<EvalResult>, TrainError> {
        let per_task = self
            .rollouts
            .par_iter()
            .map(|side| side.evaluate(&self.theta))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(per_task.into_iter().flatten().collect())
    }

    /// Runs until the planned number of outer steps: evaluation of θ every
    /// `eval_interval` outer steps (and after the last), metrics every
    /// step, checkpoints every `checkpoint_interval` and at the end, then
    /// the final θ as `policy.safetensors`. `observe` sees every report.
    pub fn run(&mut self, mut observe: impl FnMut(&MecoReport)) -> Result<(), TrainError> {
        std::fs::create_dir_all(&self.out_dir).map_err(|source| TrainError::Io {
            path: self.out_dir.clone(),
            source,
        })?;
        tracing::info!("{}", self.schedule());
        while self.outer < self.config.iterations {
            let mut r = self.step()?;
            let j = r.report.iteration;
            if j.is_multiple_of(self.config.eval_interval.max(1))
                || self.outer == self.config.iterations
            {
                let results = self.evaluate()?;
                let mean =
                    results.iter().map(|r| r.total_return).sum::<f64>() / results.len() as f64;
                r.report.eval_score = Some(mean);
                r.report.eval = results
                    .iter()
                    .map(|r| (r.task.to_string(), r.total_return))
                    .collect();
                r.report.eval_design = results.first().map(|r| r.design.to_codes());
                tracing::info!(iteration = j, eval = mean, "evaluation of θ");
                if mean > self.best_eval {
                    self.best_eval = mean;
                    self.save_best(&results, j)?;
                }
            }
            self.record(&r)?;
            observe(&r);
            if self
                .outer
                .is_multiple_of(self.config.checkpoint_interval.max(1))
                || self.outer == self.config.iterations
            {
                self.save_checkpoint(&self.out_dir.join(crate::CHECKPOINT_FILE))?;
            }
        }
        let notes = serde_json::json!({
            "algo": "meco",
            "tasks": self.config.tasks,
            "iteration": self.outer,
            "meco": self.settings,
        });
        self.theta
            .save(&self.out_dir.join("policy.safetensors"), notes)?;
        Ok(())
    }

    fn record(&mut self, r: &MecoReport) -> Result<(), TrainError> {
        crate::train::record_metrics(
            &mut self.metrics,
            &self.out_dir,
            || MecoReport::metric_columns(&self.tasks),
            self.resumed_at,
            r.report.iteration,
            &r.metrics(),
        )
    }

    /// `best_design.json` (and `.png`) in the schema `Trainer` writes: the
    /// first task's deterministic body, its connections, the outer step and
    /// every task's evaluation.
    fn save_best(&self, results: &[EvalResult], iteration: usize) -> Result<(), TrainError> {
        crate::train::write_best_design(&self.out_dir, results, iteration, &self.config)
    }

    /// Writes the run's state at an outer-step boundary atomically, in the
    /// layout of `Trainer`'s checkpoints: θ as the weights, each task's
    /// worker state (statistics, counters, episode logs), the run config and
    /// counters, plus `meco/config`. No optimiser state: every inner loop
    /// starts a fresh Adam. The wall-clock time goes beside it (D24).
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), TrainError> {
        let mut f = self.theta.to_tensor_file()?;
        for side in &self.rollouts {
            side.snapshot(&mut f)?;
        }
        let config =
            serde_json::to_string(&self.config).map_err(|e| TrainError::Config(e.to_string()))?;
        let settings =
            serde_json::to_string(&self.settings).map_err(|e| TrainError::Config(e.to_string()))?;
        f.metadata
            .insert("format/checkpoint".into(), CHECKPOINT_FORMAT.into());
        f.metadata.insert("train/config".into(), config);
        f.metadata
            .insert("train/iteration".into(), self.outer.to_string());
        f.metadata.insert(MECO_META.into(), settings);
        f.insert(
            "train/best_eval",
            vec![1],
            ArrayData::F64(vec![self.best_eval]),
        );
        f.save(path)?;
        let wall = self.wall_before + self.started.elapsed().as_secs_f64();
        let timing = serde_json::json!({ "iteration": self.outer, "wall_seconds": wall });
        preco_fsio::write_atomic_creating_dirs(&timing_path(path), timing.to_string().as_bytes())?;
        tracing::debug!(path = %path.display(), iteration = self.outer, "checkpoint written");
        Ok(())
    }
}

/// The run config checked for what MeCo needs.
fn check_config(config: TrainConfig, settings: &MecoSettings) -> Result<TrainConfig, TrainError> {
    settings.validate()?;
    if config.max_policy_lag > 0 {
        return Err(TrainError::Config(format!(
            "max_policy_lag {}: MeCo's inner loops are synchronous (0)",
            config.max_policy_lag
        )));
    }
    if let Some(k) = config.ppo.design_batch_iterations {
        // An inner loop starts from θ with a fresh learner each outer step:
        // held rows would not outlive it (D46).
        return Err(TrainError::Config(format!(
            "ppo.design_batch_iterations = {k}: MeCo's inner loops update the design every iteration"
        )));
    }
    if config.ppo.empty_floor.is_some() {
        // An inner loop's iterations are not the run's (D60).
        return Err(TrainError::Config(
            "ppo.empty_floor: MeCo's inner loops sample from the policy's own design distribution"
                .into(),
        ));
    }
    if config.ppo.design_baseline == DesignBaseline::Episode {
        // An episode open at the end of an inner loop would never close:
        // the next loop starts a fresh learner (D51).
        return Err(TrainError::Config(
            "ppo.design_baseline = episode: MeCo's inner learners live one outer step, shorter than the episodes they would follow".into(),
        ));
    }
    Ok(config)
}

/// Task `k`'s inner loop of outer step `outer`: a fresh learner (θ, new
/// Adam) and `inner_iterations` PPO iterations on the task alone. Inner
/// iteration i draws its rollout and minibatch streams at the policy
/// iteration `(outer·K + k)·inner_iterations + i`, so every inner iteration
/// of the run has streams of its own (decisions D31).
#[allow(clippy::too_many_arguments)]
fn inner_loop(
    side: &mut EmbeddedRollouts,
    k: usize,
    k_tasks: usize,
    task: TaskId,
    outer: usize,
    theta: &[Vec<f32>],
    config: &TrainConfig,
    settings: &MecoSettings,
    device: &Device,
    lrs: &[f64],
) -> Result<InnerResult, TrainError> {
    let n = settings.inner_iterations;
    let policy = Policy::new(config.policy.clone(), config.seed, device)?;
    policy.set_values(theta)?;
    let mut learner = Learner::new(policy, config.ppo.clone());
    let mut out = InnerResult {
        adapted: Vec::new(),
        updates: Vec::with_capacity(n),
        steps: 0,
        episodes: 0,
        train_score: f64::NAN,
        finished: 0,
        successes: 0,
        collected: 0,
        rollout_seconds: 0.0,
        update_seconds: 0.0,
    };
    for (i, &lr) in lrs.iter().enumerate().take(n) {
        let g = (outer * k_tasks + k) * n + i;
        let span = tracing::debug_span!("meco_inner", task = task.name(), iteration = g);
        let _guard = span.enter();
        let t0 = Instant::now();
        let batches = side.collect(&learner.policy, learner.version, g)?;
        out.rollout_seconds += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mut rng = stream(config.seed, g, UPDATE_STREAM);
        // The design weight's schedule counts a task's inner iterations,
        // each one PreCo iteration's steps per task, as the lr does (D31, D36).
        let w = config.ppo.design_weight_at(outer * n + i);
        let stats = learner.update_weighted(&batches, lr, w, 0.0, &mut rng)?;
        out.update_seconds += t1.elapsed().as_secs_f64();
        for b in &batches {
            out.finished += b.episodes.len();
            out.successes += b.episodes.iter().filter(|e| e.design_success).count();
            out.collected += b.len() as u64;
        }
        // Each shard counts its own environments; summed over shards as
        // PreCo's loop sums its batches.
        out.steps = batches.iter().map(|b| b.report.steps).sum();
        out.episodes = batches.iter().map(|b| b.report.episodes).sum();
        let scores: Vec<f64> = batches
            .iter()
            .map(|b| b.report.recent_score)
            .filter(|s| s.is_finite())
            .collect();
        out.train_score = if scores.is_empty() {
            f64::NAN
        } else {
            scores.iter().sum::<f64>() / scores.len() as f64
        };
        tracing::debug!(lr, loss = stats.mean.loss, "inner update");
        out.updates.push(stats);
    }
    out.adapted = learner.policy.values()?;
    Ok(out)
}

/// The inner updates' statistics averaged (loss terms, first/last losses,
/// mean return, design entropy over those that had design rows); sample and
/// gradient-step counts summed; `lr` as given.
fn mean_update(updates: &[&UpdateStats], lr: f64) -> UpdateStats {
    let n = updates.len().max(1) as f64;
    let mut mean = LossStats::default();
    for u in updates {
        mean.add_weighted(&u.mean, 1.0);
    }
    mean.mean_of(n);
    let avg = |f: fn(&UpdateStats) -> f64| updates.iter().map(|u| f(u)).sum::<f64>() / n;
    let entropies: Vec<f64> = updates
        .iter()
        .map(|u| u.design_entropy)
        .filter(|e| e.is_finite())
        .collect();
    UpdateStats {
        samples: updates.iter().map(|u| u.samples).sum(),
        design_samples: updates.iter().map(|u| u.design_samples).sum(),
        gradient_steps: updates.iter().map(|u| u.gradient_steps).sum(),
        lr,
        mean,
        first_loss: avg(|u| u.first_loss),
        last_loss: avg(|u| u.last_loss),
        first_loss_after: avg(|u| u.first_loss_after),
        mean_return: avg(|u| u.mean_return),
        design_entropy: if entropies.is_empty() {
            f64::NAN
        } else {
            entropies.iter().sum::<f64>() / entropies.len() as f64
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reptile_update_is_theta_plus_meta_lr_times_the_mean_adapted_step() {
        let theta = vec![vec![1.0f32, 2.0, -0.5], vec![0.125]];
        let adapted = vec![
            vec![vec![2.0f32, 2.0, -0.5], vec![1.125]],
            vec![vec![4.0f32, 0.0, -0.5], vec![0.125]],
        ];
        let next = reptile_update(&theta, &adapted, 0.25).unwrap();
        // mean θ' = [3, 1, −0.5], [0.625]; θ + 0.25·(mean − θ):
        assert_eq!(next, vec![vec![1.5f32, 1.75, -0.5], vec![0.25]]);
        // Against the formula on arbitrary values, and a parameter no task
        // moved keeps its exact bits.
        let theta = vec![vec![0.1f32, -3.7, 1e-3, 7.0]];
        let adapted = vec![
            vec![vec![0.3f32, -3.1, 2e-3, 7.0]],
            vec![vec![-0.2f32, -3.9, 5e-4, 7.0]],
            vec![vec![0.15f32, -3.6, 1e-3, 7.0]],
        ];
        let next = reptile_update(&theta, &adapted, 0.25).unwrap();
        for i in 0..4 {
            let t = f64::from(theta[0][i]);
            let mean = adapted.iter().map(|a| f64::from(a[0][i])).sum::<f64>() / 3.0;
            let want = t + 0.25 * (mean - t);
            assert!(
                (f64::from(next[0][i]) - want).abs() <= 1e-7 * want.abs().max(1.0),
                "{i}: {} vs {want}",
                next[0][i]
            );
        }
        assert_eq!(next[0][3], 7.0);
        // meta-lr 1 with one task is that task's weights.
        let one = reptile_update(&theta, &adapted[..1], 1.0).unwrap();
        assert_eq!(one, adapted[0]);
    }

    #[test]
    fn the_reptile_update_refuses_weights_of_other_shapes() {
        let theta = vec![vec![1.0f32, 2.0]];
        let e = reptile_update(&theta, &[vec![vec![1.0f32]]], 0.25).unwrap_err();
        assert!(e.to_string().contains("shapes"), "{e}");
        assert!(reptile_update(&theta, &[], 0.25).is_err());
    }

    #[test]
    fn bad_meco_settings_are_refused_naming_the_field() {
        let s = MecoSettings {
            inner_iterations: 0,
            ..MecoSettings::default()
        };
        assert!(s
            .validate()
            .unwrap_err()
            .to_string()
            .contains("inner_iterations"));
        for lr in [0.0, -0.1, 1.5, f64::NAN] {
            let s = MecoSettings {
                meta_lr: lr,
                ..MecoSettings::default()
            };
            assert!(s.validate().unwrap_err().to_string().contains("meta_lr"));
        }
        // The paper's budget: 2000 PreCo iterations on 4 tasks = 25 outer steps.
        assert_eq!(MecoSettings::default().outer_steps_for(2000, 4), 25);
        assert_eq!(MecoSettings::default().outer_steps_for(20, 4), 1);
    }
}
