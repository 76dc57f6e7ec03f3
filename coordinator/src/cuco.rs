//! The CuCo baseline (`modular-codesign.md` §2.3, §5.2; decisions D30): the
//! NCA designer and a transformer controller trained by PPO over a curriculum
//! of design spaces 3×3, 5×5, …, target.
//!
//! Each stage is an ordinary [`Trainer`] run in its own directory
//! (`stage-3x3/`, `stage-5x5/`: its metrics, checkpoints, best design and
//! weights), so a stage checkpoints and resumes like any run. Between stages
//! ([`hand_over`]): the NCA, controller and critic weights are kept, the
//! position embeddings are drawn afresh for the new sequence length, every
//! task's episodes start from the seed canvas with the previous stage's final
//! evaluated body pasted into its centre, and the new stage has a fresh
//! optimiser, fresh observation and reward statistics and a restarted
//! learning-rate schedule (a new PPO object in the reference).
//!
//! The run directory itself holds `cuco.json` (the run's [`CucoConfig`]),
//! `metrics.csv` over all stages (`iteration` and `timesteps` cumulative, a
//! `stage` column), `best_design.json` (the best body of the latest stage
//! reached, at that stage's size) and, once the last stage is done, its
//! `checkpoint.safetensors` and `policy.safetensors`.

use crate::spec::RunSpec;
use crate::train::{read_run, IterationReport, NcaDesign, TrainConfig, TrainError, Trainer};
use crate::CHECKPOINT_FILE;
use candle_core::Device;
use preco_envs::{curriculum_canvas, TaskId};
use preco_policy::{Policy, PolicyConfig};
use preco_streams::{stream, UPDATE_STREAM};
use preco_telemetry::MetricsSink;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The run file of a CuCo run directory (its [`CucoConfig`]).
pub const CUCO_FILE: &str = "cuco.json";
/// Stream id of the curriculum's per-stage seeds (rollouts use ids below
/// [`UPDATE_STREAM`], the learner that one).
pub const CURRICULUM_STREAM: u64 = UPDATE_STREAM + 1;
/// CuCo's design steps per episode (`design_iterations = 10`).
pub const CUCO_DESIGN_STEPS: usize = 10;
/// The task whose task vector CuCo's reference encodes (D49).
const THROWER: &str = "Thrower-v0";

/// A CuCo run: the shared run settings and the curriculum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CucoConfig {
    /// Tasks, budget per iteration, PPO, seed and network; `width`/`height`
    /// are the last stage's, `iterations` the sum over stages.
    pub train: TrainConfig,
    /// The stages' (square) design-space sizes: 3, 5, …, target.
    pub stages: Vec<usize>,
    /// Iterations of each stage.
    pub stage_iterations: Vec<usize>,
}

impl CucoConfig {
    /// CuCo on `train`'s tasks and budget: stages 3, 5, …, `train.width`
    /// (`np.arange(3, target + 1, 2)`), the CuCo network (the NCA, and the
    /// controller and critic at `train.policy`'s sizes), 10 design steps.
    /// `stage_iterations`: one value for every stage, or one per stage;
    /// `None` splits `train.iterations` evenly, the last stage taking the
    /// remainder.
    pub fn new(
        mut train: TrainConfig,
        stage_iterations: Option<&[usize]>,
    ) -> Result<CucoConfig, TrainError> {
        let bad = |m: String| Err(TrainError::Config(m));
        let target = train.width;
        if train.height != target || target < 3 || target.is_multiple_of(2) {
            return bad(format!(
                "cuco needs a square design space of odd size ≥ 3 (the curriculum 3, 5, …), not {}×{}",
                train.width, train.height
            ));
        }
        if train.fixed_robot.is_some() {
            return bad("cuco designs its robots; --robot does not apply".into());
        }
        let stages: Vec<usize> = (3..=target).step_by(2).collect();
        let k = stages.len();
        let stage_iterations = match stage_iterations {
            None => {
                let each = train.iterations / k;
                let mut v = vec![each; k];
                v[k - 1] += train.iterations - each * k;
                v
            }
            Some([one]) => vec![*one; k],
            Some(list) if list.len() == k => list.to_vec(),
            Some(list) => {
                return bad(format!(
                    "stage_iterations has {} values; the curriculum {:?} has {k} stages",
                    list.len(),
                    stages
                ))
            }
        };
        if let Some(s) = stage_iterations.iter().position(|&i| i == 0) {
            return bad(format!(
                "stage {} ({}×{}) has 0 iterations",
                s, stages[s], stages[s]
            ));
        }
        train.iterations = stage_iterations.iter().sum();
        // CuCo's loss is its reference's plain mean over rows: the design
        // weight is PreCo's remedy for one design row per episode, and the
        // NCA takes 10 design steps in each (decisions D33).
        train.ppo.design_weight = 1.0;
        let p = &train.policy;
        // CuCo reads Thrower-v0's task vector through task encoders
        // (`examples/CuCo/run.py`; D49); a run on several tasks does if any
        // of them is Thrower-v0. A config file may set either option.
        let thrower = train.tasks.iter().any(|t| t == THROWER);
        train.policy = PolicyConfig {
            layers: p.layers,
            heads: p.heads,
            d_model: p.d_model,
            d_ff: p.d_ff,
            decoder_hidden: p.decoder_hidden,
            action_std: p.action_std,
            critic_output_relu: p.critic_output_relu,
            learned_action_std: p.learned_action_std,
            other_encoder: p.other_encoder || thrower,
            ..PolicyConfig::cuco(target * target, p.other_dim)
        };
        let design_steps = train
            .nca_design
            .as_ref()
            .map_or(CUCO_DESIGN_STEPS, |n| n.design_steps);
        train.nca_design = Some(NcaDesign {
            design_steps,
            initial_designs: BTreeMap::new(),
        });
        let c = CucoConfig {
            train,
            stages,
            stage_iterations,
        };
        // Every stage must resolve (the same checks a run makes).
        for s in 0..k {
            c.stage_config(s, BTreeMap::new()).resolved()?;
        }
        Ok(c)
    }

    /// CuCo on the run `spec` describes: `config` is what `spec` made of its
    /// preset (`from_file` false) or of a config file. `preco train --algo
    /// cuco` and a `cuco` job both come here, so the same words give the
    /// same run (decisions D48). The controller and critic are the
    /// reference-small transformer (1 layer, d 64, feed-forward 128) unless
    /// the spec sizes them (D30), and each stage's learning rate decays over
    /// the stage unless the spec names a horizon (the preset's D34 horizon
    /// counts PreCo iterations).
    pub fn from_spec(
        mut config: TrainConfig,
        spec: &RunSpec,
        from_file: bool,
    ) -> Result<CucoConfig, TrainError> {
        if let Some(field) = spec.cuco_refuses() {
            return Err(TrainError::Config(format!(
                "{field} does not apply to cuco (its network is the NCA and a controller, its loss \
                 and optimiser the reference's; decisions D30, D33)"
            )));
        }
        if !from_file {
            config.lr_horizon = spec.lr_horizon;
        }
        let p = &mut config.policy;
        p.layers = spec.layers.unwrap_or(1);
        p.d_model = spec.d_model.unwrap_or(64);
        p.d_ff = spec.d_ff.unwrap_or(128);
        CucoConfig::new(config, spec.stage_iterations.as_deref())
    }

    /// Number of stages.
    pub fn n_stages(&self) -> usize {
        self.stages.len()
    }

    /// The seed of stage `s`'s run (its weights' initialisation, hence the
    /// fresh position embeddings, and its rollout and minibatch streams).
    pub fn stage_seed(&self, s: usize) -> u64 {
        stream(self.train.seed, s, CURRICULUM_STREAM).gen()
    }

    /// Stage `s`'s run: the stage's size, iterations and seed, and its tasks'
    /// initial canvases.
    pub fn stage_config(
        &self,
        s: usize,
        initial_designs: BTreeMap<String, Vec<Vec<i64>>>,
    ) -> TrainConfig {
        let size = self.stages[s];
        let mut c = self.train.clone();
        c.width = size;
        c.height = size;
        c.iterations = self.stage_iterations[s];
        c.seed = self.stage_seed(s);
        c.policy.n_cells = size * size;
        if let Some(n) = c.nca_design.as_mut() {
            n.initial_designs = initial_designs;
        }
        c
    }

    /// Iterations of the stages before `s`.
    pub fn iterations_before(&self, s: usize) -> usize {
        self.stage_iterations[..s].iter().sum()
    }

    /// Environment steps of the stages before `s` (every iteration collects
    /// exactly `steps_per_task` per task).
    pub fn timesteps_before(&self, s: usize) -> u64 {
        let per = (self.train.steps_per_task * self.train.tasks.len()) as u64;
        self.iterations_before(s) as u64 * per
    }

    /// Stage `s`'s run directory under `out`: `stage-3x3`, `stage-5x5`.
    pub fn stage_dir(&self, out: &Path, s: usize) -> PathBuf {
        let size = self.stages[s];
        out.join(format!("stage-{size}x{size}"))
    }
}

/// What one CuCo iteration did: the stage's report and where it stands in
/// the curriculum.
#[derive(Clone, Debug)]
pub struct CucoReport {
    /// Stage index (0 for 3×3).
    pub stage: usize,
    /// The stage's design-space size.
    pub size: usize,
    /// Iteration over all stages.
    pub iteration: usize,
    /// Environment steps over all stages.
    pub timesteps: u64,
    /// The stage run's own report (its iteration and timesteps count from
    /// the stage's start).
    pub report: IterationReport,
}

/// CuCo's hand-over from a finished stage to the next (decisions D30): the
/// next stage's config, each task starting from `prev`'s final deterministic
/// body pasted into the seed canvas's centre, and its network carrying
/// `prev`'s weights but for fresh position embeddings. A fresh optimiser,
/// fresh statistics and a restarted learning rate come with the new run.
pub fn next_stage(
    config: &CucoConfig,
    prev: &Trainer,
    next_stage: usize,
) -> Result<(TrainConfig, Policy), TrainError> {
    let size = config.stages[next_stage];
    let results = prev.evaluate()?;
    let mut initial = BTreeMap::new();
    for r in &results {
        let canvas = curriculum_canvas(&r.design, size, size);
        tracing::info!(
            task = r.task,
            stage = next_stage,
            previous = ?r.design.to_codes(),
            canvas = ?canvas.to_codes(),
            "curriculum: the next stage starts from the previous body"
        );
        initial.insert(r.task.to_string(), canvas.to_codes());
    }
    let next = config.stage_config(next_stage, initial).resolved()?;
    let policy = prev
        .policy()
        .with_new_sequence_length(next.policy.clone(), next.seed)?;
    Ok((next, policy))
}

/// [`next_stage`]'s run in this process, in the stage's directory under
/// `out`.
pub fn hand_over(
    config: &CucoConfig,
    prev: &Trainer,
    next: usize,
    out: &Path,
) -> Result<Trainer, TrainError> {
    hand_over_with(
        &mut EmbeddedStages::new(&Device::Cpu),
        config,
        prev,
        next,
        out,
    )
}

/// [`next_stage`]'s run as `stages` makes it.
fn hand_over_with(
    stages: &mut dyn StageTrainers,
    config: &CucoConfig,
    prev: &Trainer,
    next: usize,
    out: &Path,
) -> Result<Trainer, TrainError> {
    let (stage, policy) = next_stage(config, prev, next)?;
    start_stage(stages, config, out, next, stage, policy)
}

/// Stage `s`'s run `run` in its directory, its checkpoints marked with the
/// stage.
fn start_stage(
    stages: &mut dyn StageTrainers,
    config: &CucoConfig,
    out: &Path,
    s: usize,
    run: TrainConfig,
    policy: Policy,
) -> Result<Trainer, TrainError> {
    let mut t = stages.start(run, config.stage_dir(out, s), policy)?;
    t.set_checkpoint_metadata("cuco/stage", s.to_string());
    Ok(t)
}

/// How a CuCo run makes each curriculum stage's [`Trainer`]: in this process
/// ([`EmbeddedStages`]), or over a learner node's actors (a `cuco` job,
/// decisions D48). The same stage configs and weights give the same bytes
/// either way.
pub trait StageTrainers {
    /// Where new networks live.
    fn device(&self) -> &Device;
    /// The stage run `config` (resolved) in `dir` from `policy`'s weights,
    /// at its iteration 0.
    fn start(
        &mut self,
        config: TrainConfig,
        dir: PathBuf,
        policy: Policy,
    ) -> Result<Trainer, TrainError>;
    /// The stage run saved in `checkpoint`, `iterations` long.
    fn resume(
        &mut self,
        checkpoint: &Path,
        dir: PathBuf,
        iterations: usize,
    ) -> Result<Trainer, TrainError>;
}

/// Stages run in this process (`preco train --algo cuco`).
#[derive(Debug)]
pub struct EmbeddedStages {
    device: Device,
}

impl EmbeddedStages {
    /// Stages whose networks live on `device`.
    pub fn new(device: &Device) -> EmbeddedStages {
        EmbeddedStages {
            device: device.clone(),
        }
    }
}

impl StageTrainers for EmbeddedStages {
    fn device(&self) -> &Device {
        &self.device
    }

    fn start(
        &mut self,
        config: TrainConfig,
        dir: PathBuf,
        policy: Policy,
    ) -> Result<Trainer, TrainError> {
        Trainer::new_with_policy(config, dir, policy)
    }

    fn resume(
        &mut self,
        checkpoint: &Path,
        dir: PathBuf,
        iterations: usize,
    ) -> Result<Trainer, TrainError> {
        Trainer::resume_on(checkpoint, dir, Some(iterations), &self.device)
    }
}

/// A CuCo run in a directory.
pub struct CucoRun {
    config: CucoConfig,
    out_dir: PathBuf,
    stage: usize,
    trainer: Trainer,
    tasks: Vec<TaskId>,
    stages: Box<dyn StageTrainers>,
}

impl std::fmt::Debug for CucoRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CucoRun")
            .field("config", &self.config)
            .field("stage", &self.stage)
            .field("out_dir", &self.out_dir)
            .finish_non_exhaustive()
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), TrainError> {
    let text = serde_json::to_vec_pretty(value).map_err(|e| TrainError::Config(e.to_string()))?;
    preco_fsio::write_atomic_creating_dirs(path, &text)?;
    Ok(())
}

fn copy_atomic(from: &Path, to: &Path) -> Result<(), TrainError> {
    let bytes = std::fs::read(from).map_err(|source| TrainError::Io {
        path: from.to_path_buf(),
        source,
    })?;
    preco_fsio::write_atomic_creating_dirs(to, &bytes)?;
    Ok(())
}

impl CucoRun {
    /// A fresh run in `out_dir` (which must not hold one), on the CPU.
    pub fn new(config: CucoConfig, out_dir: PathBuf) -> Result<CucoRun, TrainError> {
        CucoRun::new_on(config, out_dir, &Device::Cpu)
    }

    /// A fresh run whose networks live on `device`.
    pub fn new_on(
        config: CucoConfig,
        out_dir: PathBuf,
        device: &Device,
    ) -> Result<CucoRun, TrainError> {
        CucoRun::start_with(config, out_dir, Box::new(EmbeddedStages::new(device)))
    }

    /// A fresh run whose stages `stages` makes.
    pub fn start_with(
        config: CucoConfig,
        out_dir: PathBuf,
        mut stages: Box<dyn StageTrainers>,
    ) -> Result<CucoRun, TrainError> {
        let stage0 = config.stage_config(0, BTreeMap::new()).resolved()?;
        let tasks = stage0.task_ids()?;
        let policy = Policy::new(stage0.policy.clone(), stage0.seed, stages.device())?;
        let trainer = start_stage(&mut *stages, &config, &out_dir, 0, stage0, policy)?;
        write_json(&out_dir.join(CUCO_FILE), &config)?;
        Ok(CucoRun {
            config,
            out_dir,
            stage: 0,
            trainer,
            tasks,
            stages,
        })
    }

    /// True if `out_dir` holds a CuCo run.
    pub fn exists(out_dir: &Path) -> bool {
        out_dir.join(CUCO_FILE).exists()
    }

    /// Continues the run in `out_dir` from its latest stage checkpoint (a
    /// finished stage hands over to the next exactly as the uninterrupted
    /// run did).
    pub fn resume(out_dir: PathBuf) -> Result<CucoRun, TrainError> {
        CucoRun::resume_on(out_dir, &Device::Cpu)
    }

    /// [`CucoRun::resume`] with the networks on `device`.
    pub fn resume_on(out_dir: PathBuf, device: &Device) -> Result<CucoRun, TrainError> {
        CucoRun::resume_with(out_dir, Box::new(EmbeddedStages::new(device)))
    }

    /// [`CucoRun::resume`] with the stages `stages` makes.
    pub fn resume_with(
        out_dir: PathBuf,
        mut stages: Box<dyn StageTrainers>,
    ) -> Result<CucoRun, TrainError> {
        let path = out_dir.join(CUCO_FILE);
        let text = std::fs::read(&path).map_err(|source| TrainError::Io {
            path: path.clone(),
            source,
        })?;
        let config: CucoConfig = serde_json::from_slice(&text)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        if config.stages.is_empty() || config.stages.len() != config.stage_iterations.len() {
            return Err(TrainError::Config(format!(
                "{}: stages {:?} and stage_iterations {:?} do not match",
                path.display(),
                config.stages,
                config.stage_iterations
            )));
        }
        let tasks = config.train.task_ids()?;
        let latest = (0..config.n_stages())
            .rev()
            .find(|&s| config.stage_dir(&out_dir, s).join(CHECKPOINT_FILE).exists());
        let Some(s) = latest else {
            // Nothing checkpointed yet: start over (the same bytes).
            return CucoRun::start_with(config, out_dir, stages);
        };
        let dir = config.stage_dir(&out_dir, s);
        let ckpt = dir.join(CHECKPOINT_FILE);
        let mut trainer = stages.resume(&ckpt, dir, config.stage_iterations[s])?;
        trainer.set_checkpoint_metadata("cuco/stage", s.to_string());
        let mut run = CucoRun {
            config,
            out_dir,
            stage: s,
            trainer,
            tasks,
            stages,
        };
        let f = preco_policy::TensorFile::load(&ckpt)?;
        let (_, done) = read_run(&f, &ckpt)?;
        if done >= run.config.stage_iterations[s] && s + 1 < run.config.n_stages() {
            run.advance()?;
        }
        Ok(run)
    }

    /// The run's configuration.
    pub fn config(&self) -> &CucoConfig {
        &self.config
    }

    /// The current stage's index.
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// The current stage's run.
    pub fn trainer(&self) -> &Trainer {
        &self.trainer
    }

    /// Iterations completed over all stages.
    pub fn iteration(&self) -> usize {
        self.config.iterations_before(self.stage) + self.trainer.iteration()
    }

    fn advance(&mut self) -> Result<(), TrainError> {
        let next = self.stage + 1;
        self.trainer = hand_over_with(
            &mut *self.stages,
            &self.config,
            &self.trainer,
            next,
            &self.out_dir,
        )?;
        self.stage = next;
        Ok(())
    }

    /// The columns of the run's `metrics.csv` (after the sink's `step`).
    pub fn metric_columns(tasks: &[TaskId]) -> Vec<String> {
        let mut c = vec![
            "iteration".to_string(),
            "stage".into(),
            "stage_size".into(),
            "stage_iteration".into(),
        ];
        c.extend(IterationReport::metric_columns(tasks));
        c
    }

    /// Runs every remaining stage to its end; `observe` sees every report.
    pub fn run(&mut self, mut observe: impl FnMut(&CucoReport)) -> Result<(), TrainError> {
        let cols = CucoRun::metric_columns(&self.tasks);
        let refs: Vec<&str> = cols.iter().map(String::as_str).collect();
        // Rows after the point this run (re)starts from are cut.
        let mut metrics = MetricsSink::resume_at(&self.out_dir, &refs, self.iteration() as i64)?;
        loop {
            let s = self.stage;
            let size = self.config.stages[s];
            let span = tracing::info_span!("cuco_stage", stage = s, size);
            let _guard = span.enter();
            tracing::info!(
                stage = s,
                size,
                iterations = self.config.stage_iterations[s],
                params = self.trainer.policy().n_params(),
                "cuco stage"
            );
            let it0 = self.config.iterations_before(s);
            let steps0 = self.config.timesteps_before(s);
            let stage_dir = self.config.stage_dir(&self.out_dir, s);
            let out_dir = self.out_dir.clone();
            let mut failed: Option<TrainError> = None;
            self.trainer.run(|r| {
                let cr = CucoReport {
                    stage: s,
                    size,
                    iteration: it0 + r.iteration,
                    timesteps: steps0 + r.timesteps,
                    report: r.clone(),
                };
                if failed.is_none() {
                    let mut row: Vec<(String, f64)> = vec![
                        ("iteration".into(), cr.iteration as f64),
                        ("stage".into(), s as f64),
                        ("stage_size".into(), size as f64),
                        ("stage_iteration".into(), r.iteration as f64),
                    ];
                    for (k, v) in r.metrics() {
                        let v = if k == "timesteps" {
                            cr.timesteps as f64
                        } else {
                            v
                        };
                        row.push((k, v));
                    }
                    let refs: Vec<(&str, f64)> =
                        row.iter().map(|(k, v)| (k.as_str(), *v)).collect();
                    if let Err(e) = metrics.record(cr.iteration as i64, &refs) {
                        failed = Some(e.into());
                    } else if r.eval_score.is_some() {
                        if let Err(e) = publish_best(&stage_dir, &out_dir, s, size, it0) {
                            failed = Some(e);
                        }
                    }
                }
                observe(&cr);
            })?;
            if let Some(e) = failed {
                return Err(e);
            }
            if s + 1 == self.config.n_stages() {
                break;
            }
            self.advance()?;
        }
        let last = self.config.stage_dir(&self.out_dir, self.stage);
        for f in ["policy.safetensors", "policy.json"] {
            if last.join(f).exists() {
                copy_atomic(&last.join(f), &self.out_dir.join(f))?;
            }
        }
        copy_atomic(
            &last.join(CHECKPOINT_FILE),
            &self.out_dir.join(CHECKPOINT_FILE),
        )?;
        Ok(())
    }
}

/// Copies the stage's `best_design.json` (and picture) to the run
/// directory with the stage added: the best body of the latest stage, at its
/// own size (a 3×3 body stays 3×3).
fn publish_best(
    stage_dir: &Path,
    out_dir: &Path,
    stage: usize,
    size: usize,
    iterations_before: usize,
) -> Result<(), TrainError> {
    let path = stage_dir.join("best_design.json");
    let Ok(bytes) = std::fs::read(&path) else {
        return Ok(());
    };
    let mut json: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
    if let Some(obj) = json.as_object_mut() {
        let it = obj
            .get("iteration")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0);
        obj.insert("stage".into(), stage.into());
        obj.insert("width".into(), size.into());
        obj.insert("height".into(), size.into());
        obj.insert("stage_iteration".into(), it.into());
        obj.insert("iteration".into(), (iterations_before as u64 + it).into());
    }
    write_json(&out_dir.join("best_design.json"), &json)?;
    let png = stage_dir.join("best_design.png");
    if png.exists() {
        copy_atomic(&png, &out_dir.join("best_design.png"))?;
    }
    Ok(())
}
