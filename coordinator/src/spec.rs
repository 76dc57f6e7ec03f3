//! A run as a user states it: a preset and the settings that override it.
//! `preco train` flags and a service job spec both become a [`RunSpec`], so
//! the same words give the same [`TrainConfig`] embedded and as a job.

use crate::train::TrainConfig;
use preco_envs::InvalidDesign;
use preco_learner::{ActionRatio, DesignBaseline, ValueClip};
use preco_policy::{EmptyFloor, Variant};
use serde::{Deserialize, Serialize};

/// The small preset's learning-rate horizon when a run keeps its iterations
/// (decisions D34).
pub const SMALL_LR_HORIZON: usize = 150;

/// Budget presets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// 1 layer, d = 64, 2048 steps per task per iteration, 60 iterations
    /// with the learning rate decaying over 150 (decisions D34): the main
    /// job, half an hour on 2 cores.
    #[default]
    Small,
    /// The paper: 3 layers, d = 128, 5120 steps per task, 2000 iterations.
    Paper,
}

impl Preset {
    /// The preset by name (`small`, `paper`).
    pub fn from_name(name: &str) -> Option<Preset> {
        match name {
            "small" => Some(Preset::Small),
            "paper" => Some(Preset::Paper),
            _ => None,
        }
    }

    /// The learning-rate horizon of a run on the preset's own iterations:
    /// the small preset's 60 iterations are the first 60 of the reduced
    /// pre-training's 150-iteration decay (decisions D34); `None` decays
    /// over the run's iterations, as the reference does.
    pub fn lr_horizon(self) -> Option<usize> {
        match self {
            Preset::Small => Some(SMALL_LR_HORIZON),
            Preset::Paper => None,
        }
    }

    /// The preset's configuration on these tasks.
    pub fn config(self, tasks: Vec<String>) -> TrainConfig {
        match self {
            Preset::Small => TrainConfig::small(tasks),
            Preset::Paper => TrainConfig::paper(tasks),
        }
    }
}

/// A preset plus overrides; `None` keeps the preset's value.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Task names.
    pub tasks: Vec<String>,
    /// Budget preset.
    #[serde(default)]
    pub preset: Preset,
    /// PPO iterations.
    pub iterations: Option<usize>,
    /// Transitions per task per iteration.
    pub steps_per_task: Option<usize>,
    /// Parallel environments per task.
    pub envs_per_task: Option<usize>,
    /// Shards per task.
    pub shards_per_task: Option<usize>,
    /// Seed.
    pub seed: Option<u64>,
    /// Encoder layers.
    pub layers: Option<usize>,
    /// Embedding width.
    pub d_model: Option<usize>,
    /// Feed-forward width.
    pub d_ff: Option<usize>,
    /// Network variant.
    pub variant: Option<Variant>,
    /// Iterations between evaluations.
    pub eval_interval: Option<usize>,
    /// Iterations between checkpoints.
    pub checkpoint_interval: Option<usize>,
    /// PPO epochs per iteration.
    pub epochs: Option<usize>,
    /// Minibatches per epoch.
    pub minibatches: Option<usize>,
    /// Learning rate.
    pub lr: Option<f64>,
    /// Learning-rate decay horizon.
    pub lr_horizon: Option<usize>,
    /// PPO ratio of design steps.
    pub design_ratio: Option<ActionRatio>,
    /// PPO ratio of control steps.
    pub control_ratio: Option<ActionRatio>,
    /// Weight of design rows in the PPO loss (D33).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_weight: Option<f64>,
    /// Iterations the design weight holds for (D36).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_weight_iterations: Option<usize>,
    /// Entropy coefficient of design rows (D38).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_entropy_coef: Option<f64>,
    /// Range of the clipped value loss (D39).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_clip: Option<ValueClip>,
    /// Learning-rate factor of the design-only parameters (D43).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_lr_scale: Option<f64>,
    /// Iterations whose design rows make one design update (D46).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_batch_iterations: Option<usize>,
    /// What design rows' advantages are measured against (D47).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_baseline: Option<DesignBaseline>,
    /// What a sampled design that breaks the validity rule becomes (D44).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub invalid_design: Option<InvalidDesign>,
    /// Episodes each sampled body lives (D55).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_episodes: Option<usize>,
    /// The floor on the empty material's probability at iteration 0 (D60).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub empty_floor: Option<f64>,
    /// Iterations the floor falls to 0 over (default: half the run; D60).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub empty_floor_iterations: Option<usize>,
    /// Policy lag (0: synchronous).
    #[serde(default)]
    pub max_policy_lag: Option<usize>,
    /// CuCo: iterations of each curriculum stage, one value for every stage
    /// or one per stage (`None`: `iterations` split evenly; D30).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage_iterations: Option<Vec<usize>>,
    /// Control only: a fixed body (rows of material codes, top first).
    pub fixed_robot: Option<Vec<Vec<i64>>>,
    /// Its connections (flat top-row-first index pairs; `None`: full
    /// connectivity).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixed_connections: Option<Vec<(usize, usize)>>,
}

impl RunSpec {
    /// The first setting the spec gives that a CuCo run does not take, by
    /// field name: the PreCo network variants, and the design-row remedies
    /// of PreCo's loss and optimiser (CuCo's are the reference's; decisions
    /// D30, D33, D38, D43, D46, D47).
    pub fn cuco_refuses(&self) -> Option<&'static str> {
        [
            ("variant", self.variant.is_some_and(|v| v != Variant::Cuco)),
            ("design_weight", self.design_weight.is_some()),
            (
                "design_weight_iterations",
                self.design_weight_iterations.is_some(),
            ),
            ("design_entropy_coef", self.design_entropy_coef.is_some()),
            ("design_lr_scale", self.design_lr_scale.is_some()),
            (
                "design_batch_iterations",
                self.design_batch_iterations.is_some(),
            ),
            ("design_baseline", self.design_baseline.is_some()),
            ("body_episodes", self.body_episodes.is_some()),
            ("empty_floor", self.empty_floor.is_some()),
            (
                "empty_floor_iterations",
                self.empty_floor_iterations.is_some(),
            ),
        ]
        .into_iter()
        .find_map(|(field, given)| given.then_some(field))
    }

    /// The configuration: `base` (a config file) or the preset on the
    /// spec's tasks, then every override that is set.
    pub fn to_config(&self, base: Option<TrainConfig>) -> TrainConfig {
        let from_preset = base.is_none();
        let mut c = match base {
            Some(mut c) => {
                if !self.tasks.is_empty() {
                    c.tasks = self.tasks.clone();
                }
                c
            }
            None => self.preset.config(self.tasks.clone()),
        };
        macro_rules! set {
            ($field:expr, $opt:expr) => {
                if let Some(v) = $opt {
                    $field = v;
                }
            };
        }
        // D34: the preset's horizon goes with the preset's iterations; a run
        // that names its iterations decays over them unless it names a
        // horizon too.
        if from_preset && self.iterations.is_none() {
            c.lr_horizon = self.preset.lr_horizon();
        }
        set!(c.iterations, self.iterations);
        set!(c.steps_per_task, self.steps_per_task);
        set!(c.envs_per_task, self.envs_per_task);
        set!(c.shards_per_task, self.shards_per_task);
        set!(c.seed, self.seed);
        set!(c.policy.layers, self.layers);
        set!(c.policy.d_model, self.d_model);
        set!(c.policy.d_ff, self.d_ff);
        set!(c.policy.variant, self.variant);
        set!(c.eval_interval, self.eval_interval);
        set!(c.checkpoint_interval, self.checkpoint_interval);
        set!(c.ppo.epochs, self.epochs);
        set!(c.ppo.minibatches, self.minibatches);
        set!(c.ppo.lr, self.lr);
        set!(c.lr_horizon, self.lr_horizon.map(Some));
        set!(c.ppo.design_ratio, self.design_ratio);
        set!(c.ppo.control_ratio, self.control_ratio);
        set!(c.ppo.design_weight, self.design_weight);
        set!(
            c.ppo.design_weight_iterations,
            self.design_weight_iterations.map(Some)
        );
        set!(
            c.ppo.design_entropy_coef,
            self.design_entropy_coef.map(Some)
        );
        set!(c.ppo.value_clip, self.value_clip);
        set!(c.ppo.design_lr_scale, self.design_lr_scale.map(Some));
        set!(
            c.ppo.design_batch_iterations,
            self.design_batch_iterations.map(Some)
        );
        set!(c.ppo.design_baseline, self.design_baseline);
        set!(c.ppo.body_episodes, self.body_episodes.map(Some));
        set!(c.invalid_design, self.invalid_design);
        // D60: the floor falls over half the run unless the spec says.
        if let Some(probability) = self.empty_floor {
            c.ppo.empty_floor = Some(EmptyFloor {
                probability,
                iterations: self
                    .empty_floor_iterations
                    .unwrap_or((c.iterations / 2).max(1)),
            });
        }
        set!(c.max_policy_lag, self.max_policy_lag);
        if let Some(rows) = &self.fixed_robot {
            c.height = rows.len();
            c.width = rows.first().map_or(0, Vec::len);
            c.fixed_robot = Some(rows.clone());
            c.fixed_connections = self.fixed_connections.clone();
        }
        c
    }
}
