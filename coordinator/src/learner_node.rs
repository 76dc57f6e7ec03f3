//! The learner process's job loop: it holds a lease at the coordinator,
//! takes one job at a time, and runs it — the same [`Trainer`] as
//! `preco train`, with the update side in this process and the rollout side
//! fed by actors through the learner service's inbox. A job resumes from
//! its checkpoint in the data folder after a restart; when it ends, its
//! artifacts go to the coordinator.

use crate::cuco::{CucoConfig, CucoRun, StageTrainers, CUCO_FILE};
use crate::eval::TrainedPolicy;
use crate::remote::{initial_states, plan, InitialStates, RemoteRollouts};
use crate::train::{
    finetune_config, finetune_stats, resume_config, IterationReport, RunProgress, TrainConfig,
    TrainError, Trainer, CHECKPOINT_FILE,
};
use candle_core::Device;
use preco_learner::{Inbox, Learner, LearnerService};
use preco_net::client::AuthChannel;
use preco_policy::store::TensorFile;
use preco_policy::Policy;
use preco_proto::chunks::split;
use preco_proto::v1;
use preco_proto::v1::cluster_client::ClusterClient;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Where the learner process reaches the cluster and keeps its files.
#[derive(Clone, Debug)]
pub struct LearnerNodeOptions {
    /// This learner's id (stable across restarts: its jobs come back to it).
    pub learner_id: String,
    /// The address actors reach its Learner service at.
    pub advertise: String,
    /// Data folder: `jobs/<job_id>/` per job.
    pub data: PathBuf,
    /// Where its jobs' networks run (CPU, or a CUDA device).
    pub device: Device,
}

/// Files a finished training job uploads.
const TRAIN_ARTIFACTS: [&str; 8] = [
    "policy.safetensors",
    "policy.json",
    "metrics.csv",
    "best_design.json",
    "best_design.png",
    CHECKPOINT_FILE,
    "train_config.json",
    CUCO_FILE,
];

/// Name of the source checkpoint of a fine-tune or evaluate job.
const SOURCE_FILE: &str = "source.safetensors";

struct RunningJob {
    job_id: String,
    kind: v1::JobKind,
    out: PathBuf,
    iteration: Arc<AtomicUsize>,
    /// A CuCo job's current stage config (JSON; empty for other jobs).
    stage_config: Arc<Mutex<String>>,
    cancelled: Arc<AtomicBool>,
    shutdown: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<(), TrainError>>>,
}

impl RunningJob {
    fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    fn join(&mut self) -> Result<(), TrainError> {
        match self.thread.take() {
            Some(t) => t.join().unwrap_or_else(|_| {
                Err(TrainError::Rollouts("the training thread panicked".into()))
            }),
            None => Ok(()),
        }
    }
}

/// How long a finished job's queued progress reports may take to go out
/// before its end is reported anyway (a coordinator that does not answer).
const REPORT_FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

/// Sends one progress report; one the coordinator does not take is dropped
/// (the job's `metrics.csv` artifact still holds its row).
async fn send_report(cluster: &mut ClusterClient<AuthChannel>, report: v1::ProgressReport) {
    if let Err(s) = cluster.report_progress(report).await {
        tracing::debug!(error = %s.message(), "progress report dropped");
    }
}

/// Runs the learner's job loop until `shutdown` resolves.
pub async fn run_learner_node(
    options: LearnerNodeOptions,
    coordinator: AuthChannel,
    service: LearnerService,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), TrainError> {
    let mut cluster = ClusterClient::new(coordinator.clone());
    let mut jobs = CoordinatorClient::new(coordinator);
    let mut running: Option<RunningJob> = None;
    let mut backoff = Duration::from_millis(100);
    let (progress_tx, mut progress_rx) = tokio::sync::mpsc::channel::<v1::ProgressReport>(1024);
    // Reports go out in order, one at a time. A flush (before a job's end
    // is reported) sends every queued report first, so the coordinator's
    // history of the job (decisions D58) is whole when the job ends.
    let (flush_tx, mut flush_rx) =
        tokio::sync::mpsc::channel::<tokio::sync::oneshot::Sender<()>>(4);
    let mut reporter = cluster.clone();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                biased;
                Some(report) = progress_rx.recv() => send_report(&mut reporter, report).await,
                Some(flushed) = flush_rx.recv() => {
                    while let Ok(report) = progress_rx.try_recv() {
                        send_report(&mut reporter, report).await;
                    }
                    let _ = flushed.send(());
                }
                else => break,
            }
        }
    });
    tokio::pin!(shutdown);
    tracing::info!(learner = %options.learner_id, address = %options.advertise, "learner started");
    loop {
        // A finished job: upload its artifacts and report the end.
        if running.as_ref().is_some_and(RunningJob::is_finished) {
            if let Some(mut job) = running.take() {
                let result = job.join();
                service.clear();
                if job.shutdown.load(Ordering::SeqCst) {
                    break;
                }
                if !job.cancelled.load(Ordering::SeqCst) {
                    let (flushed, sent) = tokio::sync::oneshot::channel();
                    if flush_tx.send(flushed).await.is_ok()
                        && tokio::time::timeout(REPORT_FLUSH_TIMEOUT, sent)
                            .await
                            .is_err()
                    {
                        tracing::warn!(job = %job.job_id, "progress reports still queued at the job's end");
                    }
                    finish(&mut cluster, &options, &job, result).await;
                }
            }
        }
        let beat = cluster
            .learner_heartbeat(v1::LearnerHeartbeatRequest {
                learner_id: options.learner_id.clone(),
                address: options.advertise.clone(),
                job_id: running
                    .as_ref()
                    .map(|r| r.job_id.clone())
                    .unwrap_or_default(),
                iteration: running
                    .as_ref()
                    .map_or(0, |r| r.iteration.load(Ordering::SeqCst) as u32),
                stage_config_json: running
                    .as_ref()
                    .and_then(|r| r.stage_config.lock().ok().map(|s| s.clone()))
                    .unwrap_or_default(),
            })
            .await;
        let wait = match beat {
            Ok(r) => {
                backoff = Duration::from_millis(100);
                let r = r.into_inner();
                if r.cancel {
                    if let Some(job) = &running {
                        tracing::info!(job = %job.job_id, "job cancelled; stopping");
                        job.cancelled.store(true, Ordering::SeqCst);
                    }
                }
                if let (None, Some(job)) = (&running, r.job) {
                    match start_job(&options, &mut jobs, &service, job, progress_tx.clone()).await {
                        Ok(j) => running = Some(j),
                        Err(e) => tracing::warn!(error = %e, "could not start the job; retrying"),
                    }
                }
                Duration::from_millis(u64::from(r.lease_ms.clamp(300, 600_000)) / 3)
            }
            Err(s) => {
                tracing::warn!(error = %s.message(), "heartbeat failed; retrying");
                backoff = (backoff * 2).min(Duration::from_secs(5));
                backoff
            }
        };
        tokio::select! {
            _ = &mut shutdown => {
                if let Some(mut job) = running.take() {
                    job.shutdown.store(true, Ordering::SeqCst);
                    let _ = tokio::task::spawn_blocking(move || job.join()).await;
                }
                break;
            }
            _ = tokio::time::sleep(wait) => {}
        }
    }
    tracing::info!(learner = %options.learner_id, "learner stopped");
    Ok(())
}

async fn finish(
    cluster: &mut ClusterClient<AuthChannel>,
    options: &LearnerNodeOptions,
    job: &RunningJob,
    result: Result<(), TrainError>,
) {
    let iteration = job.iteration.load(Ordering::SeqCst) as u32;
    let (succeeded, error) = match &result {
        Ok(()) => (true, String::new()),
        Err(e) => (false, e.to_string()),
    };
    if succeeded {
        let names: Vec<&str> = if job.kind == v1::JobKind::Evaluate {
            vec!["evaluation.json"]
        } else {
            TRAIN_ARTIFACTS.to_vec()
        };
        for name in names {
            let path = job.out.join(name);
            let Ok(bytes) = tokio::fs::read(&path).await else {
                continue;
            };
            let mut delay = Duration::from_millis(100);
            loop {
                match upload(cluster, &job.job_id, name, &bytes).await {
                    Ok(()) => break,
                    Err(s) => {
                        tracing::warn!(job = %job.job_id, artifact = name, error = %s.message(), "upload failed; retrying");
                        tokio::time::sleep(delay).await;
                        delay = (delay * 2).min(Duration::from_secs(5));
                    }
                }
            }
        }
    } else {
        tracing::error!(job = %job.job_id, error = %error, "job failed");
    }
    let mut delay = Duration::from_millis(100);
    loop {
        let r = cluster
            .finish_job(v1::FinishJobRequest {
                job_id: job.job_id.clone(),
                learner_id: options.learner_id.clone(),
                succeeded,
                error: error.clone(),
                iteration,
            })
            .await;
        match r {
            Ok(_) => break,
            Err(s)
                if s.code() == tonic::Code::FailedPrecondition
                    || s.code() == tonic::Code::NotFound =>
            {
                tracing::warn!(job = %job.job_id, error = %s.message(), "the coordinator no longer gives this job to us");
                break;
            }
            Err(s) => {
                tracing::warn!(job = %job.job_id, error = %s.message(), "finish report failed; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
    tracing::info!(job = %job.job_id, succeeded, "job reported");
}

async fn upload(
    cluster: &mut ClusterClient<AuthChannel>,
    job_id: &str,
    name: &str,
    bytes: &[u8],
) -> Result<(), tonic::Status> {
    let total = bytes.len() as u64;
    let chunks: Vec<v1::ArtifactUpload> = split(bytes)
        .into_iter()
        .map(|(offset, data)| v1::ArtifactUpload {
            job_id: job_id.to_string(),
            name: name.to_string(),
            data: data.to_vec(),
            offset,
            total_size: total,
        })
        .collect();
    cluster.upload_artifact(tokio_stream::iter(chunks)).await?;
    Ok(())
}

/// Downloads an artifact of a job (the source of a fine-tune or evaluate
/// job) to `path`.
pub async fn download(
    jobs: &mut CoordinatorClient<AuthChannel>,
    job_id: &str,
    name: &str,
    path: &Path,
) -> Result<(), TrainError> {
    let mut stream = jobs
        .fetch_artifact(v1::FetchArtifactRequest {
            job_id: job_id.to_string(),
            name: name.to_string(),
        })
        .await
        .map_err(|s| {
            TrainError::Rollouts(format!("FetchArtifact {job_id}/{name}: {}", s.message()))
        })?
        .into_inner();
    let (_, bytes) = preco_proto::chunks::receive(&mut stream, "FetchArtifact", 1 << 30)
        .await
        .map_err(|e| TrainError::Rollouts(format!("FetchArtifact {job_id}/{name}: {e}")))?;
    preco_fsio::write_atomic_creating_dirs(path, &bytes)?;
    Ok(())
}

async fn start_job(
    options: &LearnerNodeOptions,
    jobs: &mut CoordinatorClient<AuthChannel>,
    service: &LearnerService,
    job: v1::LearnerJob,
    progress: tokio::sync::mpsc::Sender<v1::ProgressReport>,
) -> Result<RunningJob, TrainError> {
    let spec = job.spec.clone().unwrap_or_default();
    let kind = v1::JobKind::try_from(spec.kind).unwrap_or(v1::JobKind::Unspecified);
    let config: TrainConfig = serde_json::from_str(&job.train_config_json)
        .map_err(|e| TrainError::Config(format!("train_config_json: {e}")))?;
    let cuco: Option<CucoConfig> = if job.cuco_config_json.is_empty() {
        None
    } else {
        Some(
            serde_json::from_str(&job.cuco_config_json)
                .map_err(|e| TrainError::Config(format!("cuco_config_json: {e}")))?,
        )
    };
    let out = options.data.join("jobs").join(&job.job_id);
    std::fs::create_dir_all(&out).map_err(|source| TrainError::Io {
        path: out.clone(),
        source,
    })?;
    if kind != v1::JobKind::Pretrain {
        let source = out.join(SOURCE_FILE);
        if !source.exists() {
            download(jobs, &spec.from_job, CHECKPOINT_FILE, &source).await?;
        }
    }
    let iteration = Arc::new(AtomicUsize::new(0));
    let stage_config = Arc::new(Mutex::new(String::new()));
    let cancelled = Arc::new(AtomicBool::new(false));
    let shutdown = Arc::new(AtomicBool::new(false));
    let (job_id, learner_id) = (job.job_id.clone(), options.learner_id.clone());
    let thread = {
        let (job_out, service, iteration, stage, cancelled, shutdown) = (
            out.clone(),
            service.clone(),
            iteration.clone(),
            stage_config.clone(),
            cancelled.clone(),
            shutdown.clone(),
        );
        let job_id = job_id.clone();
        let device = options.device.clone();
        std::thread::Builder::new()
            .name(format!("job-{job_id}"))
            .spawn(move || {
                let span = tracing::info_span!("job", job = %job_id);
                let _enter = span.enter();
                let stop = Arc::new(move || {
                    if cancelled.load(Ordering::SeqCst) {
                        Some("job cancelled".to_string())
                    } else if shutdown.load(Ordering::SeqCst) {
                        Some("learner shutting down".into())
                    } else {
                        None
                    }
                });
                let report = |r: &IterationReport| {
                    iteration.store(r.iteration + 1, Ordering::SeqCst);
                    record_metrics(r);
                    let _ = progress.try_send(progress_report(&job_id, &learner_id, r));
                };
                match (kind, cuco) {
                    (v1::JobKind::Evaluate, _) => {
                        evaluate_job(&job_out, &config, &job_id, &learner_id, &progress)
                    }
                    (_, Some(cuco)) => {
                        let stages = RemoteStages {
                            job_id: job_id.clone(),
                            service,
                            device,
                            stop,
                            stage_config: stage,
                            inbox: None,
                        };
                        cuco_job(&job_out, cuco, stages, report)
                    }
                    (_, None) => train_job(
                        &job_out, config, kind, &job_id, &service, &device, stop, report,
                    ),
                }
            })
            .map_err(|source| TrainError::Io {
                path: out.clone(),
                source,
            })?
    };
    tracing::info!(job = %job.job_id, kind = ?kind, "job running");
    Ok(RunningJob {
        job_id,
        kind,
        out,
        iteration,
        stage_config,
        cancelled,
        shutdown: shutdown.clone(),
        thread: Some(thread),
    })
}

/// The learner's Prometheus gauges of an iteration.
fn record_metrics(r: &IterationReport) {
    let u = &r.update;
    // Transitions the update consumed per second (each seen `epochs` times).
    let samples = u.samples as f64;
    metrics::gauge!("preco_learner_iteration").set(r.iteration as f64);
    metrics::gauge!("preco_learner_iteration_seconds").set(r.rollout_seconds + r.update_seconds);
    metrics::gauge!("preco_learner_rollout_wait_seconds").set(r.rollout_seconds);
    metrics::gauge!("preco_learner_update_seconds").set(r.update_seconds);
    metrics::gauge!("preco_learner_samples_per_second").set(samples / r.update_seconds.max(1e-9));
    metrics::gauge!("preco_env_steps_per_second")
        .set(r.iteration_steps as f64 / r.rollout_seconds.max(1e-9));
    metrics::gauge!("preco_policy_lag").set(r.policy_lag as f64);
    metrics::counter!("preco_learner_iterations_total").increment(1);
}

fn progress_report(job_id: &str, learner_id: &str, r: &IterationReport) -> v1::ProgressReport {
    let metrics = v1::IterationMetrics {
        iteration: r.iteration as u32,
        metrics: r
            .metrics()
            .into_iter()
            .map(|(name, value)| v1::Metric { name, value })
            .collect(),
    };
    let evaluation = r.eval_score.map(|mean| v1::EvaluationResult {
        iteration: r.iteration as u32,
        mean_return: mean,
        tasks: r
            .eval
            .iter()
            .map(|(task, ret)| v1::TaskReturn {
                task: task.clone(),
                total_return: *ret,
                ..Default::default()
            })
            .collect(),
    });
    v1::ProgressReport {
        job_id: job_id.to_string(),
        learner_id: learner_id.to_string(),
        metrics: Some(metrics),
        evaluation,
    }
}

/// Where a run on this learner starts: its config, the update side, the
/// worker states its slots start from, its progress and (a resumed lagged
/// run) the weights its next iteration collects with.
struct RunStart {
    config: TrainConfig,
    learner: Learner,
    states: Vec<Vec<u8>>,
    progress: RunProgress,
    acting: Option<(u64, Policy)>,
}

impl RunStart {
    /// The run saved in `checkpoint` (`iterations`, if given, its planned
    /// total).
    fn resumed(
        checkpoint: &Path,
        iterations: Option<usize>,
        device: &Device,
    ) -> Result<RunStart, TrainError> {
        let f = TensorFile::load(checkpoint)?;
        let config = resume_config(&f, checkpoint, iterations)?;
        let learner = Learner::read(&f, checkpoint, device)?;
        let (_, configs) = plan(&config)?;
        let states = initial_states(&configs, InitialStates::Checkpoint(&f, checkpoint))?;
        let progress = RunProgress::read(&f, checkpoint)?;
        let acting = crate::sides::read_acting(&f, checkpoint, &learner.policy)?;
        tracing::info!(
            iteration = progress.iteration,
            "resuming from the checkpoint"
        );
        Ok(RunStart {
            config,
            learner,
            states,
            progress,
            acting,
        })
    }

    /// A run of the resolved `config` at iteration 0 from `policy`'s weights.
    fn fresh(
        config: TrainConfig,
        policy: Policy,
        states: InitialStates<'_>,
    ) -> Result<RunStart, TrainError> {
        let (_, configs) = plan(&config)?;
        let states = initial_states(&configs, states)?;
        let learner = Learner::new(policy, config.ppo.clone());
        Ok(RunStart {
            config,
            learner,
            states,
            progress: RunProgress::start(),
            acting: None,
        })
    }

    /// The run in `out` (its `train_config.json` written there), its
    /// batches from actors through a fresh inbox that `service` serves.
    fn serve(
        self,
        out: &Path,
        job_id: &str,
        service: &LearnerService,
        stop: crate::remote::StopCheck,
    ) -> Result<(Trainer, Arc<Inbox>), TrainError> {
        write_train_config(out, &self.config)?;
        let (slots, _) = plan(&self.config)?;
        let inbox = Inbox::new(
            job_id.to_string(),
            self.config.policy.clone(),
            slots,
            self.states,
            self.progress.iteration as u64,
        );
        service.serve(inbox.clone());
        let rollouts = RemoteRollouts::new(&self.config, inbox.clone(), stop, self.acting)?;
        let trainer = Trainer::from_sides(
            self.config,
            out.to_path_buf(),
            Box::new(rollouts),
            Box::new(self.learner),
            self.progress,
        )?;
        Ok((trainer, inbox))
    }
}

/// A fresh start: nothing of an earlier attempt may stay behind.
fn clear_artifacts(out: &Path) {
    for name in TRAIN_ARTIFACTS {
        let _ = std::fs::remove_file(out.join(name));
    }
}

fn write_train_config(out: &Path, config: &TrainConfig) -> Result<(), TrainError> {
    let text = serde_json::to_vec_pretty(config).map_err(|e| TrainError::Config(e.to_string()))?;
    preco_fsio::write_atomic_creating_dirs(&out.join("train_config.json"), &text)?;
    Ok(())
}

/// A pretrain or fine-tune job: fresh, fine-tuned from the source, or
/// resumed from this learner's checkpoint of it.
#[allow(clippy::too_many_arguments)] // the job, its place, its device and its two callbacks
fn train_job(
    out: &Path,
    config: TrainConfig,
    kind: v1::JobKind,
    job_id: &str,
    service: &LearnerService,
    device: &Device,
    stop: crate::remote::StopCheck,
    report: impl FnMut(&IterationReport),
) -> Result<(), TrainError> {
    let checkpoint = out.join(CHECKPOINT_FILE);
    let start = if checkpoint.exists() {
        RunStart::resumed(&checkpoint, None, device)?
    } else {
        clear_artifacts(out);
        if kind == v1::JobKind::Finetune {
            let source = TrainedPolicy::load(&out.join(SOURCE_FILE))?;
            let config = finetune_config(config, &source)?;
            let policy = Policy::new(config.policy.clone(), config.seed, device)?;
            policy.set_values(&source.policy.values()?)?;
            let stats = finetune_stats(&config, &source)?;
            RunStart::fresh(config, policy, InitialStates::WithStats(&stats))?
        } else {
            let config = config.resolved()?;
            let policy = Policy::new(config.policy.clone(), config.seed, device)?;
            RunStart::fresh(config, policy, InitialStates::Fresh)?
        }
    };
    let (mut trainer, inbox) = start.serve(out, job_id, service, stop)?;
    let result = trainer.run(report);
    inbox.finish();
    result
}

/// A CuCo job's stages on this learner (decisions D48): each stage is a run
/// over the job's actors with an inbox of its own; as a stage starts, its
/// config goes into `stage_config`, which the heartbeat carries to the
/// coordinator, so the actors' assignments follow the stage.
struct RemoteStages {
    job_id: String,
    service: LearnerService,
    device: Device,
    stop: crate::remote::StopCheck,
    stage_config: Arc<Mutex<String>>,
    inbox: Option<Arc<Inbox>>,
}

impl RemoteStages {
    fn serve(&mut self, start: RunStart, dir: PathBuf) -> Result<Trainer, TrainError> {
        if let Some(previous) = self.inbox.take() {
            previous.finish();
        }
        let text =
            serde_json::to_string(&start.config).map_err(|e| TrainError::Config(e.to_string()))?;
        if let Ok(mut held) = self.stage_config.lock() {
            *held = text;
        }
        let (trainer, inbox) = start.serve(&dir, &self.job_id, &self.service, self.stop.clone())?;
        self.inbox = Some(inbox);
        Ok(trainer)
    }
}

impl Drop for RemoteStages {
    fn drop(&mut self) {
        if let Some(inbox) = self.inbox.take() {
            inbox.finish();
        }
    }
}

impl StageTrainers for RemoteStages {
    fn device(&self) -> &Device {
        &self.device
    }

    fn start(
        &mut self,
        config: TrainConfig,
        dir: PathBuf,
        policy: Policy,
    ) -> Result<Trainer, TrainError> {
        let config = config.resolved()?;
        self.serve(RunStart::fresh(config, policy, InitialStates::Fresh)?, dir)
    }

    fn resume(
        &mut self,
        checkpoint: &Path,
        dir: PathBuf,
        iterations: usize,
    ) -> Result<Trainer, TrainError> {
        let start = RunStart::resumed(checkpoint, Some(iterations), &self.device)?;
        self.serve(start, dir)
    }
}

/// A CuCo job: fresh, or resumed from this learner's stage checkpoints.
fn cuco_job(
    out: &Path,
    config: CucoConfig,
    stages: RemoteStages,
    mut report: impl FnMut(&IterationReport),
) -> Result<(), TrainError> {
    let stages = Box::new(stages);
    let mut run = if CucoRun::exists(out) {
        CucoRun::resume_with(out.to_path_buf(), stages)?
    } else {
        clear_artifacts(out);
        CucoRun::start_with(config, out.to_path_buf(), stages)?
    };
    // The job's iterations and steps count over all stages.
    run.run(|r| {
        let mut whole = r.report.clone();
        whole.iteration = r.iteration;
        whole.timesteps = r.timesteps;
        report(&whole);
    })?;
    let last = run.trainer().config().clone();
    write_train_config(out, &last)
}

/// An evaluate job: one deterministic episode per task with the source's
/// policy, written to `evaluation.json`.
fn evaluate_job(
    out: &Path,
    config: &TrainConfig,
    job_id: &str,
    learner_id: &str,
    progress: &tokio::sync::mpsc::Sender<v1::ProgressReport>,
) -> Result<(), TrainError> {
    let source = TrainedPolicy::load(&out.join(SOURCE_FILE))?;
    let mut results = Vec::new();
    let mut wire = Vec::new();
    for t in config.task_ids()? {
        let (r, from) = source.evaluate(t)?;
        let codes = r.design.to_codes();
        wire.push(v1::TaskReturn {
            task: r.task.to_string(),
            total_return: r.total_return,
            steps: r.steps as u32,
            design_success: r.design_success,
            body_width: codes.first().map_or(0, Vec::len) as u32,
            body: codes.iter().flatten().map(|&c| c as i32).collect(),
        });
        results.push(serde_json::json!({
            "task": r.task, "return": r.total_return, "steps": r.steps,
            "design_success": r.design_success, "body": codes,
            "statistics": format!("{from:?}"),
        }));
    }
    let mean = wire.iter().map(|t| t.total_return).sum::<f64>() / wire.len().max(1) as f64;
    let json = serde_json::json!({ "iteration": source.iteration, "results": results });
    let text = serde_json::to_vec_pretty(&json).map_err(|e| TrainError::Config(e.to_string()))?;
    preco_fsio::write_atomic_creating_dirs(&out.join("evaluation.json"), &text)?;
    let _ = progress.try_send(v1::ProgressReport {
        job_id: job_id.to_string(),
        learner_id: learner_id.to_string(),
        metrics: None,
        evaluation: Some(v1::EvaluationResult {
            iteration: source.iteration as u32,
            mean_return: mean,
            tasks: wire,
        }),
    });
    Ok(())
}
