//! The coordinator's logic, without the wire: jobs (submit, cancel, watch),
//! the registry of actors and learners with their leases, and scheduling —
//! a queued job goes to an idle learner; every task shard of a running job
//! goes to a live actor, and a lost actor's shards move to others on the
//! next scheduling pass (at most a lease plus the 250 ms tick after its last
//! heartbeat).

use crate::cuco::CucoConfig;
use crate::spec::RunSpec;
use crate::store::{now_ms, HistoryPage, JobKind, JobRecord, JobState, JobStore, StoreError};
use crate::train::{IterationReport, TrainConfig, TrainError};
use preco_proto::conversions::{
    check_evaluation, check_iteration_metrics, SlotAssignment, SlotId, WireError,
};
use preco_proto::v1;
use preco_telemetry::STEP_COLUMN;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// Errors of the coordinator's operations.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    /// A bad job spec or request field.
    #[error("{field}: {message}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// No such job or artifact.
    #[error("{0}")]
    NotFound(String),
    /// Not possible in the job's state.
    #[error("{0}")]
    State(String),
    /// Over a limit.
    #[error("{0}")]
    Limit(String),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A file failed.
    #[error("{path}: {message}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        message: String,
    },
}

fn invalid(field: &str, message: impl Into<String>) -> CoordinatorError {
    CoordinatorError::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

/// A submitted spec's config that does not resolve, named by the spec's
/// field where one is to blame.
fn config_error(e: TrainError) -> CoordinatorError {
    match e {
        TrainError::Task(e) => invalid("spec.tasks", e.to_string()),
        // The network settings a spec can give are named as its fields.
        TrainError::Policy(preco_policy::PolicyError::InvalidConfig(e))
            if matches!(e.field, "layers" | "d_model" | "d_ff") =>
        {
            invalid(&format!("spec.{}", e.field), e.to_string())
        }
        other => invalid("spec", other.to_string()),
    }
}

/// A CuCo job's stage config as its learner reports it, checked to be one of
/// the curriculum's stages (only the initial canvases are the learner's to
/// choose: they are the previous stage's bodies), as stored JSON.
fn stage_config_of(cuco: &CucoConfig, text: &str) -> Result<String, CoordinatorError> {
    let field = "stage_config_json";
    let c: TrainConfig = serde_json::from_str(text).map_err(|e| invalid(field, e.to_string()))?;
    let s = cuco
        .stages
        .iter()
        .position(|&n| n == c.width)
        .ok_or_else(|| {
            invalid(
                field,
                format!(
                    "width {} is no stage of the curriculum {:?}",
                    c.width, cuco.stages
                ),
            )
        })?;
    let designs = c
        .nca_design
        .as_ref()
        .map(|n| n.initial_designs.clone())
        .unwrap_or_default();
    let expected = cuco
        .stage_config(s, designs)
        .resolved()
        .map_err(|e| invalid(field, e.to_string()))?;
    if expected != c {
        return Err(invalid(
            field,
            format!("not stage {s} of the job's curriculum"),
        ));
    }
    serde_json::to_string(&expected).map_err(|e| invalid(field, e.to_string()))
}

/// Limits on what one job may ask for.
#[derive(Clone, Debug)]
pub struct JobLimits {
    /// Tasks per job.
    pub max_tasks: usize,
    /// Iterations per job.
    pub max_iterations: usize,
    /// Environments per task.
    pub max_envs_per_task: usize,
    /// Transitions per task per iteration.
    pub max_steps_per_task: usize,
    /// Jobs queued or running at once per owner.
    pub max_active_jobs_per_owner: usize,
}

impl Default for JobLimits {
    fn default() -> Self {
        JobLimits {
            max_tasks: 16,
            max_iterations: 100_000,
            max_envs_per_task: 1024,
            max_steps_per_task: 1 << 18,
            max_active_jobs_per_owner: 64,
        }
    }
}

/// Coordinator settings.
#[derive(Clone, Debug)]
pub struct CoordinatorOptions {
    /// How long an actor or learner stays registered without a heartbeat.
    pub lease: Duration,
    /// Where uploaded artifacts are kept (one folder per job).
    pub artifacts: PathBuf,
    /// Per-job limits.
    pub limits: JobLimits,
}

/// A submission, validated into domain terms.
#[derive(Clone, Debug, PartialEq)]
pub struct Submission {
    /// Kind.
    pub kind: JobKind,
    /// The run.
    pub spec: RunSpec,
    /// Source job.
    pub from_job: Option<String>,
}

#[derive(Debug)]
struct Member {
    last_seen: Instant,
    address: String,
    job: Option<String>,
}

#[derive(Debug, Default)]
struct Registry {
    actors: BTreeMap<String, Member>,
    learners: BTreeMap<String, Member>,
    slots: BTreeMap<SlotId, String>,
}

/// The coordinator.
#[derive(Debug)]
pub struct CoordinatorCore {
    store: JobStore,
    registry: Mutex<Registry>,
    events: Mutex<HashMap<String, broadcast::Sender<v1::JobEvent>>>,
    options: CoordinatorOptions,
    started: Instant,
}

/// One page of a job's history and the columns its rows are written in.
#[derive(Clone, Debug, PartialEq)]
pub struct JobHistory {
    /// The job's `metrics.csv` header: `step`, then the metric names.
    pub columns: Vec<String>,
    /// The page.
    pub page: HistoryPage,
}

/// Metrics rows in one page of a job's history: about 1 KiB each at the
/// learner's 30-odd values, so a page stays far below the message limit.
pub const HISTORY_PAGE_ROWS: usize = 256;

/// The artifact names a job may have.
pub const ARTIFACTS: [&str; 9] = [
    "policy.safetensors",
    "policy.json",
    "metrics.csv",
    "best_design.json",
    "best_design.png",
    "checkpoint.safetensors",
    "evaluation.json",
    "train_config.json",
    crate::cuco::CUCO_FILE,
];

impl CoordinatorCore {
    /// A coordinator over `store`.
    pub fn new(store: JobStore, options: CoordinatorOptions) -> Arc<CoordinatorCore> {
        Arc::new(CoordinatorCore {
            store,
            registry: Mutex::new(Registry::default()),
            events: Mutex::new(HashMap::new()),
            options,
            started: Instant::now(),
        })
    }

    /// The lease.
    pub fn lease(&self) -> Duration {
        self.options.lease
    }

    fn registry(&self) -> MutexGuard<'_, Registry> {
        self.registry.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn sender(&self, job_id: &str) -> broadcast::Sender<v1::JobEvent> {
        let mut map = self.events.lock().unwrap_or_else(|p| p.into_inner());
        map.entry(job_id.to_string())
            .or_insert_with(|| broadcast::channel(256).0)
            .clone()
    }

    fn publish(&self, job_id: &str, event: v1::job_event::Event) {
        let _ = self
            .sender(job_id)
            .send(v1::JobEvent { event: Some(event) });
    }

    fn save(&self, job: &mut JobRecord) -> Result<(), CoordinatorError> {
        job.updated_ms = now_ms();
        self.store.put(job)?;
        self.publish(
            &job.job_id,
            v1::job_event::Event::Job(crate::wire::job_to_wire(job)),
        );
        Ok(())
    }

    /// A job by id.
    pub fn job(&self, job_id: &str) -> Result<JobRecord, CoordinatorError> {
        self.store
            .get(job_id)?
            .ok_or_else(|| CoordinatorError::NotFound(format!("job_id: no job {job_id:?}")))
    }

    /// Every job.
    pub fn jobs(&self) -> Result<Vec<JobRecord>, CoordinatorError> {
        Ok(self.store.list()?)
    }

    /// Validates and queues a job for `owner`.
    pub fn submit(&self, s: Submission, owner: &str) -> Result<JobRecord, CoordinatorError> {
        let limits = &self.options.limits;
        let active = self
            .store
            .list()?
            .iter()
            .filter(|j| j.owner == owner && !j.state.is_terminal())
            .count();
        if active >= limits.max_active_jobs_per_owner {
            return Err(CoordinatorError::Limit(format!(
                "{active} jobs are queued or running for this client (limit {})",
                limits.max_active_jobs_per_owner
            )));
        }
        if s.spec.tasks.is_empty() {
            return Err(invalid("spec.tasks", "no tasks given"));
        }
        if s.spec.tasks.len() > limits.max_tasks {
            return Err(invalid(
                "spec.tasks",
                format!(
                    "{} tasks, more than the limit of {}",
                    s.spec.tasks.len(),
                    limits.max_tasks
                ),
            ));
        }
        // CuCo (decisions D30, D48): a curriculum of runs; the job's config
        // is its current stage's, the first one's until its learner reports
        // the next.
        let cuco_job = s.spec.variant == Some(preco_policy::Variant::Cuco);
        if s.spec.stage_iterations.is_some() && !cuco_job {
            return Err(invalid(
                "spec.stage_iterations",
                "applies to variant cuco only",
            ));
        }
        if cuco_job && s.kind != JobKind::Pretrain {
            return Err(invalid(
                "spec.variant",
                "cuco trains as a pretrain job; a finetune job of a finished cuco job keeps its network without naming it",
            ));
        }
        let source = match (&s.from_job, s.kind) {
            (None, JobKind::Pretrain) => None,
            (Some(_), JobKind::Pretrain) => {
                return Err(invalid(
                    "spec.from_job",
                    "a pretrain job starts from scratch",
                ))
            }
            (None, _) => {
                return Err(invalid(
                    "spec.from_job",
                    "required for finetune and evaluate jobs",
                ))
            }
            (Some(id), _) => {
                let src = self
                    .store
                    .get(id)?
                    .ok_or_else(|| invalid("spec.from_job", format!("no job {id:?}")))?;
                if src.state != JobState::Succeeded || src.kind == JobKind::Evaluate {
                    return Err(invalid(
                        "spec.from_job",
                        format!("job {id} is not a finished training job ({:?})", src.state),
                    ));
                }
                let config: TrainConfig = serde_json::from_str(&src.train_config)
                    .map_err(|e| invalid("spec.from_job", format!("job {id}'s config: {e}")))?;
                Some(config)
            }
        };
        let mut config = s.spec.to_config(None);
        if let Some(src) = &source {
            config = config.on_network_of(src);
        }
        let cuco = if cuco_job {
            if let Some(field) = s.spec.cuco_refuses() {
                return Err(invalid(
                    &format!("spec.{field}"),
                    "does not apply to variant cuco (its loss and optimiser are the reference's; decisions D30, D33)",
                ));
            }
            let c = CucoConfig::from_spec(config, &s.spec, false).map_err(config_error)?;
            config = c.stage_config(0, BTreeMap::new());
            Some(c)
        } else {
            None
        };
        let config = config.resolved().map_err(config_error)?;
        let planned = cuco
            .as_ref()
            .map_or(config.iterations, |c| c.train.iterations);
        if let Some(src) = &source {
            if config.policy != src.policy {
                return Err(invalid(
                    "spec.tasks",
                    format!(
                        "the tasks need a {}-wide task vector; job {}'s network takes {}",
                        config.policy.other_dim,
                        s.from_job.as_deref().unwrap_or_default(),
                        src.policy.other_dim
                    ),
                ));
            }
        }
        for (field, got, max) in [
            ("spec.iterations", planned, limits.max_iterations),
            (
                "spec.envs_per_task",
                config.envs_per_task,
                limits.max_envs_per_task,
            ),
            (
                "spec.steps_per_task",
                config.steps_per_task,
                limits.max_steps_per_task,
            ),
        ] {
            if got > max {
                return Err(invalid(
                    field,
                    format!("{got} is more than the limit of {max}"),
                ));
            }
        }
        if planned == 0 && s.kind != JobKind::Evaluate {
            return Err(invalid("spec.iterations", "0"));
        }
        let train_config =
            serde_json::to_string(&config).map_err(|e| invalid("spec", e.to_string()))?;
        let now = now_ms();
        let mut job = JobRecord {
            job_id: self.store.next_id()?,
            kind: s.kind,
            iterations: if s.kind == JobKind::Evaluate {
                0
            } else {
                planned
            },
            spec: s.spec,
            from_job: s.from_job,
            train_config,
            cuco,
            state: JobState::Queued,
            iteration: 0,
            error: String::new(),
            last_eval: None,
            learner: None,
            artifacts: Vec::new(),
            owner: owner.to_string(),
            created_ms: now,
            updated_ms: now,
        };
        self.save(&mut job)?;
        tracing::info!(job = %job.job_id, kind = ?job.kind, tasks = ?job.spec.tasks, "job queued");
        metrics::counter!("preco_jobs_submitted_total").increment(1);
        self.schedule();
        Ok(job)
    }

    /// Cancels a job that has not ended.
    pub fn cancel(&self, job_id: &str) -> Result<JobRecord, CoordinatorError> {
        let mut job = self.job(job_id)?;
        if !job.state.is_terminal() {
            job.state = JobState::Cancelled;
            self.save(&mut job)?;
            self.registry().slots.retain(|s, _| s.job_id != job_id);
            tracing::info!(job = %job_id, "job cancelled");
        }
        Ok(job)
    }

    /// Events of a job from now on (subscribe before reading its state).
    pub fn subscribe(&self, job_id: &str) -> broadcast::Receiver<v1::JobEvent> {
        self.sender(job_id).subscribe()
    }

    /// An actor's heartbeat: renews its lease and returns its assignments.
    pub fn actor_heartbeat(&self, actor_id: &str) -> Result<Vec<SlotAssignment>, CoordinatorError> {
        if actor_id.is_empty() {
            return Err(invalid("actor_id", "empty"));
        }
        {
            let mut r = self.registry();
            let fresh = !r.actors.contains_key(actor_id);
            r.actors
                .entry(actor_id.to_string())
                .or_insert_with(|| Member {
                    last_seen: Instant::now(),
                    address: String::new(),
                    job: None,
                })
                .last_seen = Instant::now();
            if fresh {
                tracing::info!(actor = %actor_id, "actor registered");
            }
        }
        self.schedule();
        let r = self.registry();
        let mine: Vec<SlotId> = r
            .slots
            .iter()
            .filter(|(_, a)| a.as_str() == actor_id)
            .map(|(s, _)| s.clone())
            .collect();
        let learners: HashMap<String, String> = r
            .learners
            .values()
            .filter_map(|m| m.job.clone().map(|j| (j, m.address.clone())))
            .collect();
        drop(r);
        let mut out = Vec::new();
        let mut configs: HashMap<String, TrainConfig> = HashMap::new();
        for slot in mine {
            let Some(address) = learners.get(&slot.job_id) else {
                continue;
            };
            if !configs.contains_key(&slot.job_id) {
                let job = self.job(&slot.job_id)?;
                let c: TrainConfig = serde_json::from_str(&job.train_config)
                    .map_err(|e| invalid("train_config", e.to_string()))?;
                configs.insert(slot.job_id.clone(), c);
            }
            let c = &configs[&slot.job_id];
            if let Some(a) = assignment(c, &slot, address) {
                out.push(a);
            }
        }
        Ok(out)
    }

    /// A learner's heartbeat: renews its lease; returns the job it should
    /// run, and whether its running job was cancelled.
    pub fn learner_heartbeat(
        &self,
        learner_id: &str,
        address: &str,
        running: Option<&str>,
        iteration: usize,
        stage_config: &str,
    ) -> Result<(Option<JobRecord>, bool), CoordinatorError> {
        if learner_id.is_empty() || address.is_empty() {
            return Err(invalid("learner_id", "learner_id and address must be set"));
        }
        {
            let mut r = self.registry();
            let fresh = !r.learners.contains_key(learner_id);
            let m = r
                .learners
                .entry(learner_id.to_string())
                .or_insert_with(|| Member {
                    last_seen: Instant::now(),
                    address: address.to_string(),
                    job: None,
                });
            m.last_seen = Instant::now();
            m.address = address.to_string();
            if fresh {
                tracing::info!(learner = %learner_id, address, "learner registered");
            }
        }
        // A learner that reports a job keeps it (a coordinator restart, a
        // lease that lapsed while it kept running).
        if let Some(job_id) = running {
            let mut job = self.job(job_id)?;
            if job.state.is_terminal() {
                return Ok((None, true));
            }
            // Another live learner holds it (it was requeued and taken while
            // this one was away): this one stops.
            let held_elsewhere = job.learner.as_deref().is_some_and(|l| {
                l != learner_id
                    && self
                        .registry()
                        .learners
                        .get(l)
                        .is_some_and(|m| m.job.as_deref() == Some(job_id))
            });
            if held_elsewhere {
                return Ok((None, true));
            }
            if job.learner.as_deref() != Some(learner_id) || job.state != JobState::Running {
                job.learner = Some(learner_id.to_string());
                job.state = JobState::Running;
            }
            if iteration > job.iteration {
                job.iteration = iteration;
            }
            // A CuCo job's actors follow its learner's stage (D48); a stage
            // already stored needs no second check.
            if let (Some(cuco), false) = (
                &job.cuco,
                stage_config.is_empty() || stage_config == job.train_config,
            ) {
                let stage = stage_config_of(cuco, stage_config)?;
                if stage != job.train_config {
                    tracing::info!(job = %job_id, "curriculum stage reported");
                    job.train_config = stage;
                }
            }
            self.save(&mut job)?;
            if let Some(m) = self.registry().learners.get_mut(learner_id) {
                m.job = Some(job_id.to_string());
            }
        }
        self.schedule();
        let current = self
            .registry()
            .learners
            .get(learner_id)
            .and_then(|m| m.job.clone());
        match current {
            Some(id) if running != Some(id.as_str()) => Ok((Some(self.job(&id)?), false)),
            _ => Ok((None, false)),
        }
    }

    /// An iteration's metrics or evaluation from the learner running the
    /// job: checked, kept in the job's history (decisions D58) and sent to
    /// its watchers. A learner the job is not on is refused as stale. A
    /// report that arrives after its job ended (it left the learner before
    /// the job's end did) joins the history and changes nothing else.
    pub fn progress(
        &self,
        job_id: &str,
        learner_id: &str,
        metrics: Option<v1::IterationMetrics>,
        evaluation: Option<v1::EvaluationResult>,
    ) -> Result<(), CoordinatorError> {
        let mut job = self.job(job_id)?;
        if job.learner.as_deref() != Some(learner_id) {
            return Err(CoordinatorError::State(format!(
                "job {job_id} is not running on learner {learner_id:?}"
            )));
        }
        let wire = |e: WireError, within: &str| {
            let e = e.within(within);
            invalid(&e.field, e.message)
        };
        if let Some(m) = &metrics {
            check_iteration_metrics(m).map_err(|e| wire(e, "metrics"))?;
            if m.iteration as usize >= job.iterations {
                return Err(invalid(
                    "metrics.iteration",
                    format!(
                        "{} is past the job's {} iterations",
                        m.iteration, job.iterations
                    ),
                ));
            }
            job.iteration = job.iteration.max(m.iteration as usize + 1);
        }
        if let Some(e) = &evaluation {
            check_evaluation(e).map_err(|e| wire(e, "evaluation"))?;
            let limit = self.options.limits.max_iterations;
            if e.iteration as usize > limit {
                return Err(invalid(
                    "evaluation.iteration",
                    format!("{} is larger than {limit}", e.iteration),
                ));
            }
            job.last_eval = Some(e.mean_return);
        }
        if job.state.is_terminal() {
            self.store
                .put_progress(job_id, None, metrics.as_ref(), evaluation.as_ref())?;
            return Ok(());
        }
        job.updated_ms = now_ms();
        self.store
            .put_progress(job_id, Some(&job), metrics.as_ref(), evaluation.as_ref())?;
        self.publish(
            job_id,
            v1::job_event::Event::Job(crate::wire::job_to_wire(&job)),
        );
        if let Some(m) = metrics {
            self.publish(job_id, v1::job_event::Event::Iteration(m));
        }
        if let Some(e) = evaluation {
            self.publish(job_id, v1::job_event::Event::Evaluation(e));
        }
        Ok(())
    }

    /// One page of what a job's learner reported, from iteration `from` on
    /// ([`HISTORY_PAGE_ROWS`] metrics rows at most), with the job's
    /// `metrics.csv` header, in which its rows' values are written.
    pub fn history(&self, job_id: &str, from: u32) -> Result<JobHistory, CoordinatorError> {
        let job = self.job(job_id)?;
        let config: TrainConfig = serde_json::from_str(&job.train_config)
            .map_err(|e| CoordinatorError::State(format!("job {job_id}'s config: {e}")))?;
        let tasks = config
            .task_ids()
            .map_err(|e| CoordinatorError::State(format!("job {job_id}'s config: {e}")))?;
        let mut columns = vec![STEP_COLUMN.to_string()];
        columns.extend(IterationReport::metric_columns(&tasks));
        Ok(JobHistory {
            columns,
            page: self.store.history(job_id, from, HISTORY_PAGE_ROWS)?,
        })
    }

    /// The path an artifact of a job is kept at, checking the name.
    pub fn artifact_path(&self, job_id: &str, name: &str) -> Result<PathBuf, CoordinatorError> {
        if !ARTIFACTS.contains(&name) {
            return Err(invalid(
                "name",
                format!(
                    "{name:?} is not an artifact name (one of {})",
                    ARTIFACTS.join(", ")
                ),
            ));
        }
        if job_id.is_empty()
            || !job_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-')
        {
            return Err(invalid("job_id", format!("{job_id:?} is not a job id")));
        }
        Ok(self.options.artifacts.join(job_id).join(name))
    }

    /// Stores an uploaded artifact of a running job.
    pub fn store_artifact(
        &self,
        job_id: &str,
        name: &str,
        bytes: &[u8],
    ) -> Result<(), CoordinatorError> {
        let mut job = self.job(job_id)?;
        let path = self.artifact_path(job_id, name)?;
        preco_fsio::write_atomic_creating_dirs(&path, bytes).map_err(|e| CoordinatorError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if !job.artifacts.iter().any(|a| a == name) {
            job.artifacts.push(name.to_string());
            job.artifacts.sort();
            self.save(&mut job)?;
        }
        Ok(())
    }

    /// The learner's word that a job ended.
    pub fn finish(
        &self,
        job_id: &str,
        learner_id: &str,
        succeeded: bool,
        error: &str,
        iteration: usize,
    ) -> Result<(), CoordinatorError> {
        let mut job = self.job(job_id)?;
        if job.state.is_terminal() {
            return Ok(());
        }
        if job.learner.as_deref() != Some(learner_id) {
            return Err(CoordinatorError::State(format!(
                "job {job_id} is not running on learner {learner_id}"
            )));
        }
        job.state = if succeeded {
            JobState::Succeeded
        } else {
            JobState::Failed
        };
        job.error = error.to_string();
        job.iteration = job.iteration.max(iteration);
        self.save(&mut job)?;
        let mut r = self.registry();
        r.slots.retain(|s, _| s.job_id != job_id);
        if let Some(m) = r.learners.get_mut(learner_id) {
            m.job = None;
        }
        drop(r);
        tracing::info!(job = %job_id, state = ?job.state, "job ended");
        self.schedule();
        Ok(())
    }

    /// Live actors and learners.
    pub fn live(&self) -> (usize, usize) {
        let r = self.registry();
        (r.actors.len(), r.learners.len())
    }

    /// One scheduling pass: expire silent members, give queued jobs to idle
    /// learners, and every slot of a running job to a live actor.
    pub fn schedule(&self) {
        if let Err(e) = self.schedule_inner() {
            tracing::warn!(error = %e, "scheduling pass failed");
        }
    }

    fn schedule_inner(&self) -> Result<(), CoordinatorError> {
        let lease = self.options.lease;
        let jobs = self.store.list()?;
        let mut changed: Vec<JobRecord> = Vec::new();
        {
            let mut r = self.registry();
            let now = Instant::now();
            let lost: Vec<String> = r
                .actors
                .iter()
                .filter(|(_, m)| now.duration_since(m.last_seen) > lease)
                .map(|(id, _)| id.clone())
                .collect();
            for id in lost {
                r.actors.remove(&id);
                r.slots.retain(|_, a| *a != id);
                tracing::warn!(actor = %id, "actor lease expired; its slots move");
                metrics::counter!("preco_actors_lost_total").increment(1);
            }
            let lost: Vec<String> = r
                .learners
                .iter()
                .filter(|(_, m)| now.duration_since(m.last_seen) > lease)
                .map(|(id, _)| id.clone())
                .collect();
            for id in lost {
                r.learners.remove(&id);
                tracing::warn!(learner = %id, "learner lease expired");
            }
            // Running jobs whose learner is gone go back to the queue; for
            // two leases after a (re)start, their learners may still report.
            let settled = now.duration_since(self.started) > 2 * lease;
            for j in jobs.iter().filter(|_| settled) {
                if j.state == JobState::Running {
                    let alive = j
                        .learner
                        .as_ref()
                        .is_some_and(|l| r.learners.contains_key(l));
                    if !alive {
                        let mut j = j.clone();
                        j.state = JobState::Queued;
                        j.learner = None;
                        r.slots.retain(|s, _| s.job_id != j.job_id);
                        changed.push(j);
                    }
                }
            }
            let assigned: Vec<String> = r.learners.values().filter_map(|m| m.job.clone()).collect();
            for (_, m) in r.learners.iter_mut() {
                if let Some(job) = &m.job {
                    let ended = jobs
                        .iter()
                        .find(|j| &j.job_id == job)
                        .is_none_or(|j| j.state.is_terminal());
                    if ended {
                        m.job = None;
                    }
                }
            }
            // Queued jobs in submission order to idle learners.
            let mut queued: Vec<JobRecord> = jobs
                .iter()
                .filter(|j| {
                    (j.state == JobState::Queued && !assigned.contains(&j.job_id))
                        || changed.iter().any(|c| c.job_id == j.job_id)
                })
                .cloned()
                .collect();
            queued.sort_by(|a, b| a.job_id.cmp(&b.job_id));
            for job in queued {
                let idle = r
                    .learners
                    .iter()
                    .find(|(_, m)| m.job.is_none())
                    .map(|(id, _)| id.clone());
                let Some(learner) = idle else { break };
                if let Some(m) = r.learners.get_mut(&learner) {
                    m.job = Some(job.job_id.clone());
                }
                let mut job = changed
                    .iter()
                    .find(|c| c.job_id == job.job_id)
                    .cloned()
                    .unwrap_or(job);
                job.state = JobState::Running;
                job.learner = Some(learner.clone());
                tracing::info!(job = %job.job_id, learner = %learner, "job started");
                changed.retain(|c| c.job_id != job.job_id);
                changed.push(job);
            }
            // Slots of running jobs onto live actors, fewest slots first.
            let running: Vec<(String, usize, usize)> = r
                .learners
                .values()
                .filter_map(|m| m.job.clone())
                .filter_map(|id| {
                    let j = jobs.iter().find(|j| j.job_id == id)?;
                    if j.kind == JobKind::Evaluate {
                        return None;
                    }
                    let c: TrainConfig = serde_json::from_str(&j.train_config).ok()?;
                    Some((id, c.tasks.len(), c.shards_per_task.max(1)))
                })
                .collect();
            // Slots held per live actor, kept up to date as slots are given.
            let mut load: BTreeMap<String, usize> =
                r.actors.keys().map(|a| (a.clone(), 0)).collect();
            for a in r.slots.values() {
                if let Some(n) = load.get_mut(a) {
                    *n += 1;
                }
            }
            for (job_id, tasks, shards) in running {
                for k in 0..tasks {
                    for s in 0..shards {
                        let slot = SlotId {
                            job_id: job_id.clone(),
                            task_index: k,
                            shard: s,
                        };
                        if r.slots.contains_key(&slot) {
                            continue;
                        }
                        let best = load
                            .iter()
                            .min_by_key(|(id, n)| (**n, (*id).clone()))
                            .map(|(id, _)| id.clone());
                        if let Some(actor) = best {
                            tracing::info!(job = %job_id, task = k, shard = s, actor = %actor, "slot assigned");
                            if let Some(n) = load.get_mut(&actor) {
                                *n += 1;
                            }
                            r.slots.insert(slot, actor);
                        }
                    }
                }
            }
            metrics::gauge!("preco_live_actors").set(r.actors.len() as f64);
            metrics::gauge!("preco_live_learners").set(r.learners.len() as f64);
        }
        for mut j in changed {
            self.save(&mut j)?;
        }
        let queued = jobs.iter().filter(|j| j.state == JobState::Queued).count();
        metrics::gauge!("preco_queued_jobs").set(queued as f64);
        Ok(())
    }
}

/// The assignment of `slot` of a job with config `c`.
fn assignment(c: &TrainConfig, slot: &SlotId, learner: &str) -> Option<SlotAssignment> {
    let configs = c.worker_configs().ok()?;
    let w = configs.get(slot.task_index)?.get(slot.shard)?;
    Some(SlotAssignment {
        slot: slot.clone(),
        task: w.task,
        shards: w.shards,
        n_envs: w.n_envs,
        horizon: c.horizon(),
        seed: c.seed,
        codesign: w.codesign,
        gamma: w.gamma,
        other_dim: w.other_dim,
        fixed_body: w.fixed_body.clone(),
        fixed_connections: w.fixed_connections.clone(),
        initial_design: w.initial_design.clone(),
        policy: c.policy.clone(),
        empty_floor: w.empty_floor,
        learner_address: learner.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use preco_policy::Variant;

    fn core(name: &str) -> Arc<CoordinatorCore> {
        let dir = std::env::temp_dir().join(format!("preco-core-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let store = JobStore::open(&dir.join("jobs.redb")).expect("store");
        CoordinatorCore::new(
            store,
            CoordinatorOptions {
                lease: Duration::from_secs(60),
                artifacts: dir.join("artifacts"),
                limits: JobLimits::default(),
            },
        )
    }

    fn cuco_spec() -> RunSpec {
        RunSpec {
            tasks: vec!["Walker-v0".into(), "UpStepper-v0".into()],
            iterations: Some(4),
            stage_iterations: Some(vec![1, 3]),
            steps_per_task: Some(64),
            envs_per_task: Some(2),
            variant: Some(Variant::Cuco),
            ..RunSpec::default()
        }
    }

    fn pretrain(spec: RunSpec) -> Submission {
        Submission {
            kind: JobKind::Pretrain,
            spec,
            from_job: None,
        }
    }

    fn refused_field(r: Result<JobRecord, CoordinatorError>) -> String {
        match r {
            Err(CoordinatorError::Invalid { field, .. }) => field,
            other => panic!("not refused as invalid: {other:?}"),
        }
    }

    fn row(iteration: u32, names: &[&str]) -> v1::IterationMetrics {
        v1::IterationMetrics {
            iteration,
            metrics: names
                .iter()
                .enumerate()
                .map(|(i, n)| v1::Metric {
                    name: n.to_string(),
                    value: f64::from(iteration) * 10.0 + i as f64,
                })
                .collect(),
        }
    }

    fn evaluation(iteration: u32, task: &str) -> v1::EvaluationResult {
        v1::EvaluationResult {
            iteration,
            mean_return: f64::from(iteration) / 2.0,
            tasks: vec![v1::TaskReturn {
                task: task.into(),
                total_return: f64::from(iteration) / 2.0,
                body: vec![3; 25],
                body_width: 5,
                ..Default::default()
            }],
        }
    }

    #[test]
    fn a_jobs_history_keeps_what_its_learner_reported_and_refuses_stale_or_malformed_reports() {
        let c = core("history");
        let spec = RunSpec {
            tasks: vec!["Walker-v0".into()],
            iterations: Some(3),
            ..RunSpec::default()
        };
        let job = c.submit(pretrain(spec), "").expect("submitted").job_id;
        c.learner_heartbeat("l1", "127.0.0.1:1", None, 0, "")
            .expect("heartbeat");
        let names = ["timesteps", "train_score", "eval_score"];
        for i in 0..3 {
            let e = (i == 2).then(|| evaluation(i, "Walker-v0"));
            c.progress(&job, "l1", Some(row(i, &names)), e)
                .expect("reported");
        }
        // A resumed learner reports iteration 1 again: it replaces the row.
        c.progress(&job, "l1", Some(row(1, &names)), None)
            .expect("reported again");
        let history = c.history(&job, 0).expect("history");
        assert_eq!(history.columns[..3], ["step", "timesteps", "episodes"]);
        assert_eq!(
            history.columns.last().map(String::as_str),
            Some("eval/Walker-v0")
        );
        let page = history.page;
        let iterations: Vec<u32> = page.iterations.iter().map(|m| m.iteration).collect();
        assert_eq!(iterations, [0, 1, 2]);
        assert_eq!(page.iterations[2], row(2, &names));
        assert_eq!(page.evaluations, [evaluation(2, "Walker-v0")]);
        assert_eq!(page.next_iteration, None);
        assert_eq!(
            c.history(&job, 2).expect("history").page.iterations.len(),
            1
        );
        let record = c.job(&job).expect("job");
        assert_eq!((record.iteration, record.last_eval), (3, Some(1.0)));

        let refused = |learner: &str, m: Option<v1::IterationMetrics>, e| match c
            .progress(&job, learner, m, e)
        {
            Err(CoordinatorError::Invalid { field, .. }) => field,
            Err(CoordinatorError::State(message)) => format!("state: {message}"),
            other => panic!("taken: {other:?}"),
        };
        assert!(refused("l2", Some(row(0, &names)), None).contains("not running on learner"));
        assert_eq!(
            refused("l1", Some(row(3, &names)), None),
            "metrics.iteration"
        );
        assert_eq!(
            refused("l1", Some(row(0, &["a", "b", "a"])), None),
            "metrics.metrics[2].name"
        );
        assert_eq!(
            refused("l1", Some(row(0, &[""])), None),
            "metrics.metrics[0].name"
        );
        assert_eq!(
            refused("l1", None, Some(evaluation(1, "Nowhere-v0"))),
            "evaluation.tasks[0].task"
        );
        let mut ragged = evaluation(1, "Walker-v0");
        ragged.tasks[0].body.pop();
        assert_eq!(
            refused("l1", None, Some(ragged)),
            "evaluation.tasks[0].body_width"
        );
        // Nothing refused reached the history.
        assert_eq!(c.history(&job, 0).expect("history").page, page);
        // A report that left the learner before the job's end did joins the
        // history; the ended job's record stays as it ended.
        c.finish(&job, "l1", true, "", 3).expect("finished");
        let ended = c.job(&job).expect("job");
        c.progress(&job, "l1", None, Some(evaluation(1, "Walker-v0")))
            .expect("a late report");
        assert_eq!(c.job(&job).expect("job"), ended);
        let evals: Vec<u32> = c
            .history(&job, 0)
            .expect("history")
            .page
            .evaluations
            .iter()
            .map(|e| e.iteration)
            .collect();
        assert_eq!(evals, [1, 2]);
        assert!(refused("l2", None, Some(evaluation(1, "Walker-v0")))
            .contains("not running on learner"));
        match c.history("job-999999", 0) {
            Err(CoordinatorError::NotFound(m)) => assert!(m.contains("job-999999"), "{m}"),
            other => panic!("an unknown job's history: {other:?}"),
        }
    }

    #[test]
    fn a_history_comes_in_pages_each_with_the_evaluations_of_its_iterations() {
        let dir = std::env::temp_dir().join(format!("preco-history-pages-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let path = dir.join("jobs.redb");
        let store = JobStore::open(&path).expect("store");
        let c = core("history-pages");
        let job = c
            .submit(
                pretrain(RunSpec {
                    tasks: vec!["Walker-v0".into()],
                    iterations: Some(10),
                    ..RunSpec::default()
                }),
                "",
            )
            .expect("submitted");
        for i in 0..10 {
            let e = (i % 3 == 0).then(|| evaluation(i, "Walker-v0"));
            store
                .put_progress(
                    &job.job_id,
                    Some(&job),
                    Some(&row(i, &["timesteps"])),
                    e.as_ref(),
                )
                .expect("stored");
        }
        // Another job's rows stay out of this one's pages.
        store
            .put_progress("job-000002", None, Some(&row(4, &["timesteps"])), None)
            .expect("stored");
        drop(store);
        let store = JobStore::open(&path).expect("reopened");
        let mut from = 0;
        let mut pages = Vec::new();
        loop {
            let page = store.history(&job.job_id, from, 4).expect("page");
            let its: Vec<u32> = page.iterations.iter().map(|m| m.iteration).collect();
            let evals: Vec<u32> = page.evaluations.iter().map(|e| e.iteration).collect();
            pages.push((its, evals));
            match page.next_iteration {
                Some(next) => from = next,
                None => break,
            }
        }
        assert_eq!(
            pages,
            [
                (vec![0, 1, 2, 3], vec![0, 3]),
                (vec![4, 5, 6, 7], vec![6]),
                (vec![8, 9], vec![9]),
            ]
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_cuco_job_is_queued_with_its_curriculum_and_its_first_stage_as_its_config() {
        let c = core("cuco-submit");
        let job = c.submit(pretrain(cuco_spec()), "").expect("submitted");
        let cuco = job.cuco.as_ref().expect("the curriculum is stored");
        assert_eq!(cuco.stages, [3, 5]);
        assert_eq!(cuco.stage_iterations, [1, 3]);
        assert_eq!(job.iterations, 4);
        let stage: TrainConfig = serde_json::from_str(&job.train_config).expect("config");
        assert_eq!(
            stage,
            cuco.stage_config(0, BTreeMap::new())
                .resolved()
                .expect("stage 0")
        );
        assert_eq!(stage.policy.variant, Variant::Cuco);
        // The same words make the same curriculum as `preco train --algo cuco`.
        let spec = cuco_spec();
        let embedded = CucoConfig::from_spec(spec.to_config(None), &spec, false).expect("cuco");
        assert_eq!(cuco, &embedded);
    }

    #[test]
    fn settings_a_cuco_job_does_not_take_are_refused_naming_the_spec_field() {
        let c = core("cuco-refused");
        let spec = RunSpec {
            design_weight: Some(2.0),
            ..cuco_spec()
        };
        assert_eq!(
            refused_field(c.submit(pretrain(spec), "")),
            "spec.design_weight"
        );
        let spec = RunSpec {
            variant: None,
            ..cuco_spec()
        };
        assert_eq!(
            refused_field(c.submit(pretrain(spec), "")),
            "spec.stage_iterations"
        );
        let finetune = Submission {
            kind: JobKind::Finetune,
            spec: cuco_spec(),
            from_job: Some("job-000001".into()),
        };
        assert_eq!(refused_field(c.submit(finetune, "")), "spec.variant");
    }

    #[test]
    fn a_learner_moves_a_cuco_job_to_its_next_stage_and_to_nothing_else() {
        let c = core("cuco-stage");
        let job = c.submit(pretrain(cuco_spec()), "").expect("submitted");
        let (given, _) = c
            .learner_heartbeat("l1", "127.0.0.1:1", None, 0, "")
            .expect("heartbeat");
        assert_eq!(given.map(|j| j.job_id), Some(job.job_id.clone()));
        let cuco = job.cuco.clone().expect("curriculum");
        let canvas: Vec<Vec<i64>> = (0..5)
            .map(|r| {
                (0..5)
                    .map(|k| if r == 2 && k >= 1 { 3 } else { 0 })
                    .collect()
            })
            .collect();
        let designs: BTreeMap<String, Vec<Vec<i64>>> = ["Walker-v0", "UpStepper-v0"]
            .into_iter()
            .map(|t| (t.to_string(), canvas.clone()))
            .collect();
        let next = cuco.stage_config(1, designs).resolved().expect("stage 1");
        let beat =
            |text: &str| c.learner_heartbeat("l1", "127.0.0.1:1", Some(&job.job_id), 1, text);
        // Anything but one of the curriculum's stages is refused, naming the
        // field, and the job keeps its stage.
        let mut other = next.clone();
        other.ppo.lr *= 2.0;
        let mut off_curriculum = next.clone();
        off_curriculum.width = 4;
        for bad in [
            "{".to_string(),
            serde_json::to_string(&other).expect("json"),
            serde_json::to_string(&off_curriculum).expect("json"),
        ] {
            match beat(&bad) {
                Err(CoordinatorError::Invalid { field, .. }) => {
                    assert_eq!(field, "stage_config_json")
                }
                r => panic!("a bad stage config was taken: {r:?}"),
            }
        }
        assert_eq!(
            c.job(&job.job_id).expect("job").train_config,
            job.train_config
        );
        beat(&serde_json::to_string(&next).expect("json")).expect("the next stage");
        let now: TrainConfig =
            serde_json::from_str(&c.job(&job.job_id).expect("job").train_config).expect("config");
        assert_eq!(now, next);
        // Its actors' assignments follow: the 5×5 canvas travels with them.
        c.actor_heartbeat("a1").expect("actor");
        let slots = c.actor_heartbeat("a1").expect("actor");
        assert!(!slots.is_empty(), "the actor got no slot");
        for a in slots {
            assert_eq!((a.codesign.width, a.codesign.design_steps), (5, 10));
            assert!(a.codesign.growth_gate);
            let held = a.initial_design.expect("the stage's canvas").to_codes();
            assert_eq!(held, canvas);
        }
    }
}
