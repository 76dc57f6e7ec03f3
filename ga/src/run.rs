//! The GA loop of `examples/ga/run.py`: the untrained robots of a generation
//! train in parallel, and are recorded one at a time in population order,
//! with a checkpoint after each (D29, D35).

use crate::controller::{EPISODE_STEPS_KEY, FORMAT_KEY, POLICY_FILE};
use crate::evolve::{body_key, mutate, sample_body, survival_percent, survivor_count};
use crate::mlp::PARAM_NAMES;
use crate::ppo::{pick, train_robot, InnerConfig, PpoConfig, RobotTraining};
use crate::GaError;
use preco_policy::store::{ArrayData, TensorFile};
use preco_sim::Body;
use preco_streams::stream;
use preco_telemetry::MetricsSink;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// The run's checkpoint in its output directory.
pub const CHECKPOINT_FILE: &str = "ga_checkpoint.json";

/// Stream of the initial population's bodies (iteration slot 0).
pub const SAMPLE_STREAM: u64 = (3 << 32) | 4;
/// Stream of generation g's parent choices and mutations (iteration slot g).
pub const MUTATE_STREAM: u64 = (3 << 32) | 5;

pub(crate) const FORMAT: &str = "preco-ga/1";

/// Consecutive fruitless child attempts after which breeding gives up
/// (the reference would loop forever).
const MAX_CHILD_TRIES: usize = 100_000;

/// The metrics columns (after `step`, which is the robot index).
const COLUMNS: [&str; 6] = [
    "iteration",
    "generation",
    "timesteps",
    "eval_score",
    "fitness",
    "fitness_steps",
];

/// A GA run's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaConfig {
    /// Seed of every stream.
    pub seed: u64,
    /// Population size (the PreCo paper: 12).
    pub population: usize,
    /// Unique robots to train in all (`max_evaluations`).
    pub max_evaluations: usize,
    /// Design-space rows.
    pub height: usize,
    /// Design-space columns.
    pub width: usize,
    /// Each robot's training.
    pub inner: InnerConfig,
}

impl GaConfig {
    /// The paper's GA on `task`: population 12, 5×5 bodies, the reference
    /// PPO, evaluation every 50 updates. The budget (`max_evaluations`,
    /// `inner.iterations`) defaults to 200 robots × 100 updates = 10.24M
    /// steps, PreCo-Scratch's 2000 iterations × 5120 (D29).
    pub fn new(task: &str) -> GaConfig {
        GaConfig {
            seed: 0,
            population: 12,
            max_evaluations: 200,
            height: 5,
            width: 5,
            inner: InnerConfig {
                task: task.to_string(),
                iterations: 100,
                eval_interval: 50,
                episode_steps: None,
                ppo: PpoConfig::default(),
            },
        }
    }

    /// Checks the settings, naming the bad one.
    pub fn validate(&self) -> Result<(), GaError> {
        self.inner.validate()?;
        let bad = |field: &'static str, value: usize, why: &'static str| {
            Err(GaError::Config {
                field,
                value: value.to_string(),
                why,
            })
        };
        // With 2 the two survivors fill the population and no child is
        // ever bred (the reference then loops forever).
        if self.population < 3 {
            return bad("population", self.population, "must be at least 3");
        }
        if self.max_evaluations < self.population {
            return bad(
                "max_evaluations",
                self.max_evaluations,
                "must be at least the population (the first generation trains all of it)",
            );
        }
        if self.height == 0 || self.width == 0 {
            return bad("height", self.height.min(self.width), "must be at least 1");
        }
        Ok(())
    }
}

/// One member of the population.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Member {
    /// Index of the robot in the run (creation order = training order);
    /// names its random streams.
    pub robot: usize,
    /// Material codes, top row first.
    pub body: Vec<Vec<i64>>,
    /// Fitness once trained.
    pub fitness: Option<f64>,
    /// A survivor keeps its fitness and is not retrained.
    pub survivor: bool,
}

/// The best robot so far.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Best {
    /// Robot index.
    pub robot: usize,
    /// Generation it was born in.
    pub generation: usize,
    /// Its fitness.
    pub fitness: f64,
    /// Length of its best evaluation episode.
    pub steps: usize,
    /// Its body.
    pub body: Vec<Vec<i64>>,
}

/// Everything the GA needs to continue (the checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaState {
    /// Current generation.
    pub generation: usize,
    /// Unique robots created so far (`num_evaluations`).
    pub evaluations: usize,
    /// Robots trained so far.
    pub trained: usize,
    /// Training environment steps of all trained robots.
    pub timesteps: u64,
    /// The current generation, survivors first.
    pub population: Vec<Member>,
    /// Keys of every body ever created, in creation order.
    pub seen: Vec<String>,
    /// The best robot so far.
    pub best: Option<Best>,
    /// The run has trained `max_evaluations` robots.
    pub finished: bool,
}

#[derive(Serialize, Deserialize)]
struct CheckpointFile {
    format: String,
    config: GaConfig,
    state: GaState,
}

/// What one robot's training gave.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotReport {
    /// Robot index.
    pub robot: usize,
    /// Generation.
    pub generation: usize,
    /// Its fitness.
    pub fitness: f64,
    /// Best fitness so far (after this robot).
    pub eval_score: f64,
    /// Cumulative training steps.
    pub timesteps: u64,
    /// Its body.
    pub body: Vec<Vec<i64>>,
}

/// What [`GaRun::step`] did.
#[derive(Clone, Debug, PartialEq)]
pub enum Progress {
    /// Trained one robot.
    Trained(RobotReport),
    /// Selected survivors and bred the next generation.
    Bred {
        /// The new generation's index.
        generation: usize,
        /// Survivors kept.
        survivors: usize,
        /// Children created.
        children: usize,
    },
    /// All `max_evaluations` robots are trained.
    Finished,
}

/// A GA run writing into its output directory.
#[derive(Debug)]
pub struct GaRun {
    config: GaConfig,
    state: GaState,
    seen: HashSet<String>,
    out: PathBuf,
    metrics: Option<MetricsSink>,
    /// Robots trained at once (D35); does not change any result.
    robots_at_once: usize,
    /// Robots trained ahead of their turn to be recorded: (robot index,
    /// training). Not checkpointed: a resumed run retrains them, with the
    /// same streams, so the same bytes.
    trained_ahead: Vec<(usize, RobotTraining)>,
}

fn to_body(codes: &[Vec<i64>]) -> Body {
    Body::from_codes(codes).expect("bodies in the state were valid when stored")
}

impl GaRun {
    /// Starts a run: samples the first population (`pop_size` unique
    /// valid robots) and writes the first checkpoint.
    pub fn create(config: GaConfig, out: PathBuf) -> Result<GaRun, GaError> {
        config.validate()?;
        let mut rng = stream(config.seed, 0, SAMPLE_STREAM);
        let mut seen = HashSet::new();
        let mut state = GaState {
            generation: 0,
            evaluations: 0,
            trained: 0,
            timesteps: 0,
            population: Vec::new(),
            seen: Vec::new(),
            best: None,
            finished: false,
        };
        let mut tries = 0;
        while state.population.len() < config.population {
            let body = sample_body(config.height, config.width, &mut rng);
            let key = body_key(&body);
            if seen.insert(key.clone()) {
                state.seen.push(key);
                state.population.push(Member {
                    robot: state.evaluations,
                    body: body.to_codes(),
                    fitness: None,
                    survivor: false,
                });
                state.evaluations += 1;
                tries = 0;
            } else {
                tries += 1;
                if tries > MAX_CHILD_TRIES {
                    return Err(GaError::NoNewChild {
                        generation: 0,
                        tries,
                    });
                }
            }
        }
        let run = GaRun {
            config,
            state,
            seen,
            out,
            metrics: None,
            robots_at_once: rayon::current_num_threads(),
            trained_ahead: Vec::new(),
        };
        run.save_checkpoint()?;
        Ok(run)
    }

    /// Continues the run saved in `out`.
    pub fn resume(out: PathBuf) -> Result<GaRun, GaError> {
        let path = out.join(CHECKPOINT_FILE);
        let err = |why: String| GaError::Checkpoint {
            path: path.clone(),
            why,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| err(format!("cannot read: {e}")))?;
        let c: CheckpointFile =
            serde_json::from_str(&text).map_err(|e| err(format!("not a GA checkpoint: {e}")))?;
        if c.format != FORMAT {
            return Err(err(format!("format {:?}, expected {FORMAT:?}", c.format)));
        }
        c.config.validate()?;
        for m in &c.state.population {
            match Body::from_codes(&m.body) {
                Ok(b) if preco_envs::is_valid_design(&b) => {}
                _ => return Err(err(format!("robot {}: invalid body {:?}", m.robot, m.body))),
            }
        }
        let seen = c.state.seen.iter().cloned().collect();
        Ok(GaRun {
            config: c.config,
            state: c.state,
            seen,
            out,
            metrics: None,
            robots_at_once: rayon::current_num_threads(),
            trained_ahead: Vec::new(),
        })
    }

    /// Trains up to `n` robots of a generation at once (default: the
    /// thread pool's size). Every robot has its own streams and results are
    /// recorded in population order, so any `n` gives the same bytes (D35).
    pub fn with_robots_at_once(mut self, n: std::num::NonZeroUsize) -> GaRun {
        self.robots_at_once = n.get();
        self
    }

    /// The settings.
    pub fn config(&self) -> &GaConfig {
        &self.config
    }

    /// The state.
    pub fn state(&self) -> &GaState {
        &self.state
    }

    /// Output directory.
    pub fn out(&self) -> &Path {
        &self.out
    }

    fn save_checkpoint(&self) -> Result<(), GaError> {
        let c = CheckpointFile {
            format: FORMAT.into(),
            config: self.config.clone(),
            state: self.state.clone(),
        };
        let text = serde_json::to_vec_pretty(&c).map_err(|e| GaError::Checkpoint {
            path: self.out.join(CHECKPOINT_FILE),
            why: e.to_string(),
        })?;
        preco_fsio::write_atomic_creating_dirs(&self.out.join(CHECKPOINT_FILE), &text)?;
        Ok(())
    }

    /// Records the next untrained robot (training it, with up to
    /// `robots_at_once − 1` of the generation's later untrained robots, if
    /// it has not been trained ahead), or breeds the next generation, or
    /// says the run is finished; each step ends with a checkpoint.
    pub fn step(&mut self) -> Result<Progress, GaError> {
        if self.state.finished {
            return Ok(Progress::Finished);
        }
        if let Some(k) = self
            .state
            .population
            .iter()
            .position(|m| m.fitness.is_none())
        {
            return self.train_member(k).map(Progress::Trained);
        }
        self.breed()
    }

    /// Steps until the run is finished, calling `each` after every robot.
    pub fn run_to_end(&mut self, mut each: impl FnMut(&RobotReport)) -> Result<(), GaError> {
        loop {
            match self.step()? {
                Progress::Trained(r) => each(&r),
                Progress::Bred { .. } => {}
                Progress::Finished => return Ok(()),
            }
        }
    }

    /// Trains member `k` and the next untrained members after it, up to
    /// `robots_at_once` in all, in parallel.
    fn train_ahead(&mut self, k: usize) -> Result<(), GaError> {
        let batch: Vec<(usize, Body)> = self.state.population[k..]
            .iter()
            .filter(|m| m.fitness.is_none())
            .take(self.robots_at_once)
            .map(|m| (m.robot, to_body(&m.body)))
            .collect();
        let (inner, seed) = (&self.config.inner, self.config.seed);
        // Pool threads do not inherit the caller's span (job, task).
        let span = tracing::Span::current();
        let trained = batch
            .par_iter()
            .map(|(robot, body)| {
                let t = span.in_scope(|| train_robot(inner, body, seed, *robot))?;
                Ok((*robot, t))
            })
            .collect::<Result<Vec<_>, GaError>>()?;
        self.trained_ahead.extend(trained);
        Ok(())
    }

    /// Removes and returns robot `robot`'s training if `train_ahead` ran it.
    fn take_trained_ahead(&mut self, robot: usize) -> Option<RobotTraining> {
        let at = self.trained_ahead.iter().position(|(r, _)| *r == robot)?;
        Some(self.trained_ahead.remove(at).1)
    }

    fn train_member(&mut self, k: usize) -> Result<RobotReport, GaError> {
        let m = self.state.population[k].clone();
        let body = to_body(&m.body);
        let trained = match self.take_trained_ahead(m.robot) {
            Some(t) => t,
            None => {
                self.train_ahead(k)?;
                self.take_trained_ahead(m.robot)
                    .expect("train_ahead trains member k first")
            }
        };
        self.state.population[k].fitness = Some(trained.fitness);
        self.state.trained += 1;
        self.state.timesteps += self.config.inner.steps_per_robot();
        let improved = self
            .state
            .best
            .as_ref()
            .is_none_or(|b| trained.fitness > b.fitness);
        if improved {
            self.state.best = Some(Best {
                robot: m.robot,
                generation: self.state.generation,
                fitness: trained.fitness,
                steps: trained.fitness_steps,
                body: m.body.clone(),
            });
            self.save_best(&body, &trained)?;
        }
        let best = self.state.best.as_ref().map_or(f64::NAN, |b| b.fitness);
        let report = RobotReport {
            robot: m.robot,
            generation: self.state.generation,
            fitness: trained.fitness,
            eval_score: best,
            timesteps: self.state.timesteps,
            body: m.body,
        };
        self.record(&report, trained.fitness_steps)?;
        tracing::info!(
            task = %self.config.inner.task,
            generation = report.generation,
            robot = report.robot,
            fitness = report.fitness,
            best = report.eval_score,
            timesteps = report.timesteps,
            "robot trained"
        );
        self.save_checkpoint()?;
        Ok(report)
    }

    fn record(&mut self, r: &RobotReport, steps: usize) -> Result<(), GaError> {
        if self.metrics.is_none() {
            // A resumed run drops the rows written after its checkpoint.
            let step = (self.state.trained - 1) as i64;
            self.metrics = Some(MetricsSink::resume_at(&self.out, &COLUMNS, step)?);
        }
        let row = [
            ("iteration", r.robot as f64),
            ("generation", r.generation as f64),
            ("timesteps", r.timesteps as f64),
            ("eval_score", r.eval_score),
            ("fitness", r.fitness),
            ("fitness_steps", steps as f64),
        ];
        if let Some(m) = self.metrics.as_mut() {
            m.record((self.state.trained - 1) as i64, &row)?;
        }
        Ok(())
    }

    /// `best_design.json` (the schema of `Trainer::save_best`, plus the
    /// robot and generation), its picture and the controller that earned
    /// the fitness as `policy.safetensors`.
    fn save_best(&self, body: &Body, t: &RobotTraining) -> Result<(), GaError> {
        let best = self.state.best.as_ref().expect("just set");
        let json = serde_json::json!({
            "body": best.body,
            "connections": null,
            "iteration": best.robot,
            "robot": best.robot,
            "generation": best.generation,
            "eval": [{
                "task": self.config.inner.task, "return": best.fitness,
                "steps": best.steps, "design_success": true,
            }],
        });
        let text = serde_json::to_vec_pretty(&json).map_err(|e| GaError::Checkpoint {
            path: self.out.join("best_design.json"),
            why: e.to_string(),
        })?;
        preco_fsio::write_atomic_creating_dirs(&self.out.join("best_design.json"), &text)?;
        preco_render::write_design_png(body, self.out.join("best_design.png"), 32)?;
        let mut f = TensorFile::default();
        for ((name, shape), p) in PARAM_NAMES.iter().zip(&t.shapes).zip(&t.params) {
            f.insert(*name, shape.clone(), ArrayData::F32(p.clone()));
        }
        t.obs_rms.write(&mut f, "obs_rms");
        f.metadata.insert(FORMAT_KEY.into(), FORMAT.into());
        let task = self.config.inner.validate()?;
        let limit = self
            .config
            .inner
            .episode_steps
            .unwrap_or(task.max_episode_steps());
        f.metadata
            .insert(EPISODE_STEPS_KEY.into(), limit.to_string());
        f.metadata
            .insert("task".into(), self.config.inner.task.clone());
        f.metadata.insert(
            "body".into(),
            serde_json::to_string(&best.body).unwrap_or_default(),
        );
        f.metadata.insert("robot".into(), best.robot.to_string());
        f.metadata
            .insert("fitness".into(), format!("{:?}", best.fitness));
        f.save(&self.out.join(POLICY_FILE))?;
        Ok(())
    }

    /// Sorts by fitness, keeps the survivors and breeds children; or
    /// finishes when the budget is spent (`run_ga`'s loop tail).
    fn breed(&mut self) -> Result<Progress, GaError> {
        let (pop, max) = (self.config.population, self.config.max_evaluations);
        // Python's sorted(reverse=True) is stable: ties keep their order.
        self.state.population.sort_by(|a, b| {
            let (fa, fb) = (
                a.fitness.unwrap_or(f64::NEG_INFINITY),
                b.fitness.unwrap_or(f64::NEG_INFINITY),
            );
            fb.total_cmp(&fa)
        });
        if self.state.evaluations >= max {
            self.state.finished = true;
            self.save_checkpoint()?;
            tracing::info!(
                task = %self.config.inner.task,
                robots = self.state.trained,
                "GA finished: trained exactly max_evaluations robots"
            );
            return Ok(Progress::Finished);
        }
        let survivors = survivor_count(pop, self.state.evaluations, max);
        tracing::info!(
            task = %self.config.inner.task,
            generation = self.state.generation,
            survivors,
            percent = survival_percent(self.state.evaluations, max),
            "generation finished"
        );
        self.state.population.truncate(survivors);
        for m in &mut self.state.population {
            m.survivor = true;
        }
        let parents: Vec<Body> = self
            .state
            .population
            .iter()
            .map(|m| to_body(&m.body))
            .collect();
        let next = self.state.generation + 1;
        let mut rng = stream(self.config.seed, next, MUTATE_STREAM);
        let (mut children, mut tries) = (0, 0);
        while children < pop - survivors && self.state.evaluations < max {
            let parent = &parents[pick(&mut rng, survivors)];
            match mutate(parent, &mut rng) {
                Some(child) if !self.seen.contains(&body_key(&child)) => {
                    let key = body_key(&child);
                    self.seen.insert(key.clone());
                    self.state.seen.push(key);
                    self.state.population.push(Member {
                        robot: self.state.evaluations,
                        body: child.to_codes(),
                        fitness: None,
                        survivor: false,
                    });
                    self.state.evaluations += 1;
                    children += 1;
                    tries = 0;
                }
                _ => {
                    tries += 1;
                    if tries > MAX_CHILD_TRIES {
                        return Err(GaError::NoNewChild {
                            generation: next,
                            tries,
                        });
                    }
                }
            }
        }
        if children == 0 {
            // Unreachable with population ≥ 3 (validate): ceil(0.6·pop) < pop.
            return Err(GaError::NoNewChild {
                generation: next,
                tries,
            });
        }
        self.state.generation = next;
        self.save_checkpoint()?;
        Ok(Progress::Bred {
            generation: next,
            survivors,
            children,
        })
    }
}
