//! Wire types to domain types and back. Everything a peer sends is checked
//! here before any library code sees it: lengths against the shapes the job
//! implies, finite values, known tasks, sane sizes. Errors name the field
//! and the value, and become `INVALID_ARGUMENT` (or the status
//! [`WireError::code`] picks) with that text.

use crate::v1;
use preco_envs::{CodesignConfig, DesignEncoding, InvalidDesign, TaskId};
use preco_policy::trajectory::{ActorReport, EpisodeStats, TrajectoryBatch};
use preco_policy::{EmptyFloor, ObsBatch, PolicyConfig};
use preco_sim::Body;

/// A job's state as clients print it (`unknown` for a value this build
/// does not know).
pub fn job_state_name(state: i32) -> &'static str {
    match v1::JobState::try_from(state) {
        Ok(v1::JobState::Queued) => "queued",
        Ok(v1::JobState::Running) => "running",
        Ok(v1::JobState::Succeeded) => "succeeded",
        Ok(v1::JobState::Failed) => "failed",
        Ok(v1::JobState::Cancelled) => "cancelled",
        _ => "unknown",
    }
}

/// A job's kind as clients print it (`unknown` for a value this build does
/// not know).
pub fn job_kind_name(kind: i32) -> &'static str {
    match v1::JobKind::try_from(kind) {
        Ok(v1::JobKind::Pretrain) => "pretrain",
        Ok(v1::JobKind::Finetune) => "finetune",
        Ok(v1::JobKind::Evaluate) => "evaluate",
        _ => "unknown",
    }
}

/// A wire message that does not describe a valid domain value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct WireError {
    /// The offending field (dotted path).
    pub field: String,
    /// What is wrong, with the value.
    pub message: String,
    /// The gRPC status it maps to.
    pub code: tonic::Code,
}

impl WireError {
    /// An invalid field.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> WireError {
        WireError {
            field: field.into(),
            message: message.into(),
            code: tonic::Code::InvalidArgument,
        }
    }

    /// A payload larger than the receiver accepts.
    pub fn too_large(field: &str, got: usize, limit: usize) -> WireError {
        WireError {
            code: tonic::Code::ResourceExhausted,
            ..WireError::new(
                field,
                format!("{got} bytes, more than the limit of {limit}"),
            )
        }
    }

    /// The same error under `prefix.` (a field of a nested message).
    pub fn within(mut self, prefix: &str) -> WireError {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

impl From<WireError> for tonic::Status {
    fn from(e: WireError) -> tonic::Status {
        tonic::Status::new(e.code, e.to_string())
    }
}

fn to_usize(field: &str, v: u32, max: usize) -> Result<usize, WireError> {
    let v = v as usize;
    if v > max {
        return Err(WireError::new(field, format!("{v} is larger than {max}")));
    }
    Ok(v)
}

/// A task name, checked.
pub fn task(field: &str, name: &str) -> Result<TaskId, WireError> {
    TaskId::from_name(name).map_err(|_| WireError::new(field, format!("unknown task {name:?}")))
}

fn check_len(field: &str, got: usize, expected: usize) -> Result<(), WireError> {
    if got != expected {
        return Err(WireError::new(
            field,
            format!("{got} values, expected {expected}"),
        ));
    }
    Ok(())
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), WireError> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(WireError::new(
            format!("{field}[{i}]"),
            format!("{} is not finite", values[i]),
        ));
    }
    Ok(())
}

fn check_flags(field: &str, values: &[u8]) -> Result<(), WireError> {
    if let Some(i) = values.iter().position(|&v| v > 1) {
        return Err(WireError::new(
            format!("{field}[{i}]"),
            format!("{} is not a 0/1 flag", values[i]),
        ));
    }
    Ok(())
}

/// What a learner expects of one task shard's batch at one version.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchShape {
    /// Task name.
    pub task: String,
    /// Shard.
    pub shard: usize,
    /// Weights version the batch must have been collected with.
    pub version: u64,
    /// Environments of the shard.
    pub n_envs: usize,
    /// Steps per environment.
    pub horizon: usize,
    /// The policy's shapes.
    pub policy: PolicyConfig,
}

impl BatchShape {
    /// Largest encoded size of such a batch (with room for episode records
    /// and framing): what a receiver accepts.
    pub fn max_encoded_bytes(&self) -> usize {
        let rows = self.n_envs * self.horizon;
        let n = self.policy.n_cells;
        let floats =
            rows * (n * self.policy.token_dim + self.policy.other_dim + n + 6) + self.n_envs;
        let flags = rows * (2 * n + 1);
        // A finished episode per row at most, 32 bytes each, and slack.
        floats * 4 + flags + rows * 32 + 64 * 1024
    }
}

/// A batch as sent.
pub fn trajectory_to_wire(t: &TrajectoryBatch) -> v1::Trajectory {
    v1::Trajectory {
        task: t.task.clone(),
        shard: t.shard as u32,
        policy_version: t.policy_version,
        n_envs: t.n_envs as u32,
        horizon: t.horizon as u32,
        n_cells: t.obs.n_cells as u32,
        token_dim: t.obs.token_dim as u32,
        other_dim: t.obs.other_dim as u32,
        design: t.obs.design.clone(),
        tokens: t.obs.tokens.clone(),
        other: t.obs.other.clone(),
        pad: t.obs.pad.clone(),
        act_mask: t.obs.act_mask.clone(),
        actions: t.actions.clone(),
        log_probs: t.log_probs.clone(),
        values: t.values.clone(),
        rewards: t.rewards.clone(),
        masks: t.masks.clone(),
        timeouts: t.timeouts.clone(),
        last_values: t.last_values.clone(),
        episodes: t
            .episodes
            .iter()
            .map(|e| v1::EpisodeStats {
                total_return: e.total_return,
                length: e.length as u32,
                design_success: e.design_success,
            })
            .collect(),
        report: Some(v1::ActorReport {
            steps: t.report.steps,
            episodes: t.report.episodes,
            recent_score: t.report.recent_score,
        }),
    }
}

/// A received batch, checked against what the learner expects: task,
/// shard, version, every shape and length, finite values, 0/1 masks.
pub fn trajectory_from_wire(
    t: v1::Trajectory,
    expect: &BatchShape,
) -> Result<TrajectoryBatch, WireError> {
    if t.task != expect.task {
        return Err(WireError::new(
            "task",
            format!("{:?}, expected {:?}", t.task, expect.task),
        ));
    }
    let pc = &expect.policy;
    let checks = [
        ("shard", t.shard as usize, expect.shard),
        ("n_envs", t.n_envs as usize, expect.n_envs),
        ("horizon", t.horizon as usize, expect.horizon),
        ("n_cells", t.n_cells as usize, pc.n_cells),
        ("token_dim", t.token_dim as usize, pc.token_dim),
        ("other_dim", t.other_dim as usize, pc.other_dim),
    ];
    for (field, got, want) in checks {
        if got != want {
            return Err(WireError::new(field, format!("{got}, expected {want}")));
        }
    }
    if t.policy_version != expect.version {
        return Err(WireError {
            code: tonic::Code::FailedPrecondition,
            ..WireError::new(
                "policy_version",
                format!(
                    "{} is outside the learner's window (it collects version {})",
                    t.policy_version, expect.version
                ),
            )
        });
    }
    let rows = expect.n_envs * expect.horizon;
    let n = pc.n_cells;
    check_len("design", t.design.len(), rows)?;
    check_len("tokens", t.tokens.len(), rows * n * pc.token_dim)?;
    check_len("other", t.other.len(), rows * pc.other_dim)?;
    check_len("pad", t.pad.len(), rows * n)?;
    check_len("act_mask", t.act_mask.len(), rows * n)?;
    check_len("actions", t.actions.len(), rows * n)?;
    check_len("log_probs", t.log_probs.len(), rows)?;
    check_len("values", t.values.len(), rows)?;
    check_len("rewards", t.rewards.len(), rows)?;
    check_len("masks", t.masks.len(), rows)?;
    check_len("timeouts", t.timeouts.len(), rows)?;
    check_len("last_values", t.last_values.len(), expect.n_envs)?;
    for (field, v) in [
        ("tokens", &t.tokens),
        ("other", &t.other),
        ("actions", &t.actions),
        ("log_probs", &t.log_probs),
        ("values", &t.values),
        ("rewards", &t.rewards),
        ("last_values", &t.last_values),
    ] {
        check_finite(field, v)?;
    }
    for (field, v) in [("masks", &t.masks), ("timeouts", &t.timeouts)] {
        if let Some(i) = v.iter().position(|&x| x != 0.0 && x != 1.0) {
            return Err(WireError::new(
                format!("{field}[{i}]"),
                format!("{} is neither 0 nor 1", v[i]),
            ));
        }
    }
    check_flags("pad", &t.pad)?;
    check_flags("act_mask", &t.act_mask)?;
    if t.episodes.len() > rows {
        return Err(WireError::new(
            "episodes",
            format!("{} episodes in {rows} steps", t.episodes.len()),
        ));
    }
    let mut episodes = Vec::with_capacity(t.episodes.len());
    for (i, e) in t.episodes.iter().enumerate() {
        if !e.total_return.is_finite() {
            return Err(WireError::new(
                format!("episodes[{i}].total_return"),
                format!("{} is not finite", e.total_return),
            ));
        }
        episodes.push(EpisodeStats {
            total_return: e.total_return,
            length: e.length as usize,
            design_success: e.design_success,
        });
    }
    let report = t
        .report
        .ok_or_else(|| WireError::new("report", "missing"))?;
    if report.recent_score.is_infinite() {
        return Err(WireError::new(
            "report.recent_score",
            format!("{} is not finite", report.recent_score),
        ));
    }
    Ok(TrajectoryBatch {
        task: t.task,
        shard: expect.shard,
        policy_version: t.policy_version,
        n_envs: expect.n_envs,
        horizon: expect.horizon,
        obs: ObsBatch {
            n_cells: n,
            token_dim: pc.token_dim,
            other_dim: pc.other_dim,
            design: t.design,
            tokens: t.tokens,
            other: t.other,
            pad: t.pad,
            act_mask: t.act_mask,
        },
        actions: t.actions,
        log_probs: t.log_probs,
        values: t.values,
        rewards: t.rewards,
        masks: t.masks,
        timeouts: t.timeouts,
        last_values: t.last_values,
        episodes,
        report: ActorReport {
            steps: report.steps,
            episodes: report.episodes,
            recent_score: report.recent_score,
        },
    })
}

/// One slot of a job: a shard of a task.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SlotId {
    /// Job.
    pub job_id: String,
    /// Task index in the job's task list.
    pub task_index: usize,
    /// Shard.
    pub shard: usize,
}

impl SlotId {
    /// As sent.
    pub fn to_wire(&self) -> v1::Slot {
        v1::Slot {
            job_id: self.job_id.clone(),
            task_index: self.task_index as u32,
            shard: self.shard as u32,
        }
    }
}

/// Most tasks in a job and shards per task a slot may name.
pub const MAX_SLOT_INDEX: usize = 4096;

impl TryFrom<Option<v1::Slot>> for SlotId {
    type Error = WireError;
    fn try_from(s: Option<v1::Slot>) -> Result<SlotId, WireError> {
        let s = s.ok_or_else(|| WireError::new("slot", "missing"))?;
        if s.job_id.is_empty() {
            return Err(WireError::new("slot.job_id", "empty"));
        }
        Ok(SlotId {
            job_id: s.job_id,
            task_index: to_usize("slot.task_index", s.task_index, MAX_SLOT_INDEX)?,
            shard: to_usize("slot.shard", s.shard, MAX_SLOT_INDEX)?,
        })
    }
}

/// An actor's assignment, checked.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotAssignment {
    /// The slot.
    pub slot: SlotId,
    /// Its task.
    pub task: TaskId,
    /// Shards of the task.
    pub shards: usize,
    /// Environments of this shard.
    pub n_envs: usize,
    /// Steps per environment per iteration.
    pub horizon: usize,
    /// The job's seed.
    pub seed: u64,
    /// The co-design MDP.
    pub codesign: CodesignConfig,
    /// Discount for reward normalisation.
    pub gamma: f64,
    /// The policy's task-vector width.
    pub other_dim: usize,
    /// Control only: the fixed body.
    pub fixed_body: Option<Body>,
    /// Its connections (`None`: full connectivity).
    pub fixed_connections: Option<Vec<(usize, usize)>>,
    /// Designing in CuCo's MDP: the canvas every episode starts from
    /// (`None`: the rigid centre seed; decisions D30, D48).
    pub initial_design: Option<Body>,
    /// The network.
    pub policy: PolicyConfig,
    /// The floor on the empty material designs are sampled under (D60).
    pub empty_floor: Option<EmptyFloor>,
    /// The learner's address.
    pub learner_address: String,
}

/// Most design steps an episode may take (CuCo takes 10).
pub const MAX_DESIGN_STEPS: usize = 1 << 10;
/// Most episodes one designed body may live (D55).
pub const MAX_BODY_EPISODES: usize = 1 << 16;

fn body_codes(b: &Body) -> Vec<i32> {
    b.to_codes()
        .into_iter()
        .flatten()
        .map(|c| c as i32)
        .collect()
}

/// A `width`-wide body from flattened rows, or the error naming `field`.
fn body_from_wire(
    field: &str,
    codes: &[i32],
    width: usize,
    height: usize,
) -> Result<Body, WireError> {
    check_len(field, codes.len(), width * height)?;
    let rows: Vec<Vec<i64>> = codes
        .chunks(width)
        .map(|r| r.iter().map(|&c| i64::from(c)).collect())
        .collect();
    Body::from_codes(&rows).map_err(|e| WireError::new(field, e.to_string()))
}

/// Most environments one shard may run.
pub const MAX_ENVS: usize = 1 << 16;
/// Longest horizon.
pub const MAX_HORIZON: usize = 1 << 20;

impl SlotAssignment {
    /// As sent.
    pub fn to_wire(&self) -> v1::Assignment {
        let (width, fixed_body) = match &self.fixed_body {
            Some(b) => (b.width(), body_codes(b)),
            None => (self.codesign.width, Vec::new()),
        };
        // CuCo's MDP is the growth gate's (with its design steps and raw
        // windows); PreCo's has none.
        let nca_design = self.codesign.growth_gate.then(|| v1::NcaDesign {
            design_steps: self.codesign.design_steps as u32,
            initial_design: self
                .initial_design
                .as_ref()
                .map(body_codes)
                .unwrap_or_default(),
        });
        v1::Assignment {
            slot: Some(self.slot.to_wire()),
            task: self.task.name().to_string(),
            shards: self.shards as u32,
            n_envs: self.n_envs as u32,
            horizon: self.horizon as u32,
            seed: self.seed,
            width: width as u32,
            height: self.codesign.height as u32,
            gamma: self.gamma,
            other_dim: self.other_dim as u32,
            fixed_body,
            policy_config_json: serde_json::to_string(&self.policy).unwrap_or_default(),
            learner_address: self.learner_address.clone(),
            fixed_connections: self
                .fixed_connections
                .iter()
                .flatten()
                .flat_map(|&(a, b)| [a as u32, b as u32])
                .collect(),
            keep_largest_part: self.codesign.invalid_design == InvalidDesign::KeepLargestPart,
            body_episodes: self.codesign.body_episodes as u32,
            nca_design,
            empty_floor: self.empty_floor.map(|f| v1::EmptyFloor {
                probability: f.probability,
                iterations: f.iterations as u32,
            }),
        }
    }
}

impl TryFrom<v1::Assignment> for SlotAssignment {
    type Error = WireError;
    fn try_from(a: v1::Assignment) -> Result<SlotAssignment, WireError> {
        let slot = SlotId::try_from(a.slot)?;
        let task = task("task", &a.task)?;
        let shards = to_usize("shards", a.shards, MAX_SLOT_INDEX)?;
        if shards == 0 || slot.shard >= shards {
            return Err(WireError::new(
                "shards",
                format!("{shards} shards cannot hold shard {}", slot.shard),
            ));
        }
        let n_envs = to_usize("n_envs", a.n_envs, MAX_ENVS)?;
        let horizon = to_usize("horizon", a.horizon, MAX_HORIZON)?;
        if n_envs == 0 || horizon == 0 {
            return Err(WireError::new(
                "n_envs",
                format!("{n_envs} environments × {horizon} steps"),
            ));
        }
        let width = to_usize("width", a.width, 64)?;
        let height = to_usize("height", a.height, 64)?;
        if width == 0 || height == 0 {
            return Err(WireError::new("width", format!("{width}×{height}")));
        }
        if !(a.gamma.is_finite() && (0.0..=1.0).contains(&a.gamma)) {
            return Err(WireError::new(
                "gamma",
                format!("{} is not in [0, 1]", a.gamma),
            ));
        }
        let fixed_body = if a.fixed_body.is_empty() {
            None
        } else {
            Some(body_from_wire("fixed_body", &a.fixed_body, width, height)?)
        };
        let mut codesign = CodesignConfig {
            width,
            height,
            invalid_design: if a.keep_largest_part {
                InvalidDesign::KeepLargestPart
            } else {
                InvalidDesign::End
            },
            ..CodesignConfig::default()
        };
        // D55: a body living more episodes than a checkpoint counts is a
        // peer's mistake; 0 reads as the reference's 1.
        let body_episodes = to_usize("body_episodes", a.body_episodes, MAX_BODY_EPISODES)?;
        codesign.body_episodes = body_episodes.max(1);
        if codesign.body_episodes > 1 && fixed_body.is_some() {
            return Err(WireError::new(
                "body_episodes",
                format!("{body_episodes} with a fixed body (nothing is designed)"),
            ));
        }
        let mut initial_design = None;
        if let Some(nca) = &a.nca_design {
            if fixed_body.is_some() {
                return Err(WireError::new(
                    "nca_design",
                    "a design MDP with a fixed body (nothing to design)",
                ));
            }
            let steps = to_usize(
                "nca_design.design_steps",
                nca.design_steps,
                MAX_DESIGN_STEPS,
            )?;
            if steps == 0 {
                return Err(WireError::new("nca_design.design_steps", "0"));
            }
            codesign.design_steps = steps;
            codesign.growth_gate = true;
            codesign.design_encoding = DesignEncoding::Raw;
            if !nca.initial_design.is_empty() {
                initial_design = Some(body_from_wire(
                    "nca_design.initial_design",
                    &nca.initial_design,
                    width,
                    height,
                )?);
            }
        }
        let fixed_connections = match (&fixed_body, a.fixed_connections.is_empty()) {
            (_, true) => None,
            (None, false) => {
                return Err(WireError::new(
                    "fixed_connections",
                    "connections without a fixed body",
                ))
            }
            (Some(body), false) => {
                if !a.fixed_connections.len().is_multiple_of(2) {
                    return Err(WireError::new(
                        "fixed_connections",
                        format!("{} indices are no list of pairs", a.fixed_connections.len()),
                    ));
                }
                let pairs: Vec<(i64, i64)> = a
                    .fixed_connections
                    .chunks(2)
                    .map(|p| (i64::from(p[0]), i64::from(p[1])))
                    .collect();
                Some(
                    body.validate_connections(&pairs)
                        .map_err(|e| WireError::new("fixed_connections", e.to_string()))?,
                )
            }
        };
        let policy: PolicyConfig = serde_json::from_str(&a.policy_config_json)
            .map_err(|e| WireError::new("policy_config_json", e.to_string()))?;
        policy
            .validate()
            .map_err(|e| WireError::new("policy_config_json", e.to_string()))?;
        let other_dim = to_usize("other_dim", a.other_dim, 4096)?;
        if policy.n_cells != width * height || policy.other_dim != other_dim {
            return Err(WireError::new(
                "policy_config_json",
                format!(
                    "network for {} cells and a {}-wide task vector, assignment {width}×{height} and {other_dim}",
                    policy.n_cells, policy.other_dim
                ),
            ));
        }
        if task.task_observation_len() > other_dim {
            return Err(WireError::new(
                "other_dim",
                format!("{other_dim} is narrower than {}'s task vector", task.name()),
            ));
        }
        if a.learner_address.is_empty() {
            return Err(WireError::new("learner_address", "empty"));
        }
        let empty_floor = match a.empty_floor {
            None => None,
            Some(f) => {
                if fixed_body.is_some() || codesign.growth_gate {
                    return Err(WireError::new(
                        "empty_floor",
                        "a floor on sampled designs needs PreCo's design step (none with a fixed body or CuCo's NCA)",
                    ));
                }
                let floor = EmptyFloor {
                    probability: f.probability,
                    iterations: f.iterations as usize,
                };
                floor.validate().map_err(|e| {
                    WireError::new(e.field, format!("{} {}", e.value, e.requirement))
                })?;
                Some(floor)
            }
        };
        Ok(SlotAssignment {
            slot,
            task,
            shards,
            n_envs,
            horizon,
            seed: a.seed,
            codesign,
            gamma: a.gamma,
            other_dim,
            fixed_body,
            fixed_connections,
            initial_design,
            policy,
            empty_floor,
            learner_address: a.learner_address,
        })
    }
}

/// Values in one iteration's metrics row at most.
pub const MAX_METRICS: usize = 512;
/// Bytes of a metric's name at most.
pub const MAX_METRIC_NAME: usize = 128;
/// Tasks of one evaluation at most.
pub const MAX_EVALUATED_TASKS: usize = 64;
/// Cells of an evaluated body at most.
pub const MAX_BODY_CELLS: usize = 4096;

/// An iteration's metrics row as a learner reports it: at most
/// [`MAX_METRICS`] values, each under a distinct, non-empty name of at most
/// [`MAX_METRIC_NAME`] bytes. The coordinator keeps these rows (decisions
/// D58), so they are bounded before they are stored.
pub fn check_iteration_metrics(m: &v1::IterationMetrics) -> Result<(), WireError> {
    if m.metrics.len() > MAX_METRICS {
        return Err(WireError::new(
            "metrics",
            format!("{} values, more than {MAX_METRICS}", m.metrics.len()),
        ));
    }
    let mut seen = std::collections::HashSet::new();
    for (i, metric) in m.metrics.iter().enumerate() {
        let field = format!("metrics[{i}].name");
        if metric.name.is_empty() || metric.name.len() > MAX_METRIC_NAME {
            return Err(WireError::new(
                field,
                format!(
                    "{:?} is not 1 to {MAX_METRIC_NAME} bytes long",
                    metric
                        .name
                        .chars()
                        .take(MAX_METRIC_NAME)
                        .collect::<String>()
                ),
            ));
        }
        if !seen.insert(metric.name.as_str()) {
            return Err(WireError::new(
                field,
                format!("{:?} appears twice", metric.name),
            ));
        }
    }
    Ok(())
}

/// An evaluation as a learner reports it: at most [`MAX_EVALUATED_TASKS`]
/// known tasks, each body at most [`MAX_BODY_CELLS`] cells in whole rows of
/// its width.
pub fn check_evaluation(e: &v1::EvaluationResult) -> Result<(), WireError> {
    if e.tasks.len() > MAX_EVALUATED_TASKS {
        return Err(WireError::new(
            "tasks",
            format!("{} tasks, more than {MAX_EVALUATED_TASKS}", e.tasks.len()),
        ));
    }
    for (i, t) in e.tasks.iter().enumerate() {
        task(&format!("tasks[{i}].task"), &t.task)?;
        let cells = t.body.len();
        if cells > MAX_BODY_CELLS {
            return Err(WireError::new(
                format!("tasks[{i}].body"),
                format!("{cells} cells, more than {MAX_BODY_CELLS}"),
            ));
        }
        if cells > 0 && (t.body_width == 0 || cells % t.body_width as usize != 0) {
            return Err(WireError::new(
                format!("tasks[{i}].body_width"),
                format!("{} does not divide the body's {cells} cells", t.body_width),
            ));
        }
    }
    Ok(())
}
