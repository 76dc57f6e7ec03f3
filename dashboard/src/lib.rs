//! # preco-dashboard
//!
//! A web page over a directory of runs (`preco train` outputs, an
//! experiment's `seedN/…` tree, fetched job artifacts): every run with its
//! progress and evaluations, each run's learning curves and best body, and
//! its evaluation episode as an animated GIF drawn on request by the code
//! `preco render` uses (decisions D54). It reads the files the runs write
//! and writes nothing. Given a coordinator, `/jobs` lists the cluster's
//! jobs through its gRPC `ListJobs` (with TLS and a token as `preco jobs`),
//! and `/job?id=ID` draws one job's curves from its `GetJobHistory` while it
//! runs (decisions D58).
//!
//! Routes: `/` (the runs), `/run?path=REL`, `/file?path=REL&name=best_design.png`,
//! `/episode.gif?path=REL&task=T`, `/jobs`, `/job?id=ID`, `/healthz`.

#![warn(missing_docs)]

pub mod jobs;
mod pages;
pub mod runs;

use axum::extract::{Query, State};
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use preco_coordinator::TrainedPolicy;
use preco_envs::TaskId;
use preco_render::EpisodeGif;
use serde::Deserialize;
use std::path::PathBuf;
use std::sync::Arc;
use thiserror::Error;
use tokio::sync::{Semaphore, SemaphorePermit};

/// Why a request or the server failed.
#[derive(Debug, Error)]
pub enum DashboardError {
    /// A file-system operation failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The path concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A path that leaves the runs directory.
    #[error("path {0:?} is outside the runs directory")]
    OutsideRoot(String),
    /// A path that names no run.
    #[error("no run at {0:?} (no metrics.csv there)")]
    NoSuchRun(String),
    /// A file the dashboard does not serve, or one the run does not have.
    #[error("{0}")]
    NoSuchFile(String),
    /// A query parameter that is missing or wrong.
    #[error("{0}")]
    BadRequest(String),
    /// Too many episodes are being drawn or waiting; the client should retry.
    #[error("busy: {0} episodes are being drawn or waiting; retry shortly")]
    Busy(usize),
    /// A metrics file that cannot be read.
    #[error(transparent)]
    Metrics(#[from] preco_telemetry::TelemetryError),
    /// Loading the checkpoint or rendering its episode failed.
    #[error(transparent)]
    Render(#[from] preco_coordinator::TrainError),
    /// The coordinator could not be reached or refused the listing.
    #[error("coordinator {address}: {message}")]
    Coordinator {
        /// Its address.
        address: String,
        /// What went wrong.
        message: String,
    },
    /// Loading a GA run's best controller or rendering its episode failed.
    #[error(transparent)]
    GaRender(#[from] preco_ga::GaError),
}

impl IntoResponse for DashboardError {
    fn into_response(self) -> Response {
        let status = match &self {
            DashboardError::OutsideRoot(_) | DashboardError::BadRequest(_) => {
                StatusCode::BAD_REQUEST
            }
            DashboardError::NoSuchRun(_) | DashboardError::NoSuchFile(_) => StatusCode::NOT_FOUND,
            DashboardError::Render(_) | DashboardError::GaRender(_) => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            DashboardError::Busy(_) => StatusCode::SERVICE_UNAVAILABLE,
            DashboardError::Coordinator { .. } => StatusCode::BAD_GATEWAY,
            DashboardError::Io { .. } | DashboardError::Metrics(_) => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
        };
        (status, format!("{self}\n")).into_response()
    }
}

/// How the dashboard serves a directory.
#[derive(Clone, Debug)]
pub struct DashboardConfig {
    /// The directory whose runs it shows.
    pub root: PathBuf,
    /// Seconds between a page's reloads.
    pub refresh_s: u32,
    /// How many episodes may be drawn at once (each runs a whole episode on
    /// a blocking thread); later requests wait.
    pub max_renders: usize,
    /// How many more may wait; beyond that a request is refused as busy
    /// (503), so waiting requests stay bounded.
    pub max_waiting: usize,
    /// The coordinator whose jobs `/jobs` lists, if any.
    pub coordinator: Option<jobs::CoordinatorAddress>,
}

impl DashboardConfig {
    /// Serves `root`, reloading pages every 15 s, one episode drawn at a time.
    pub fn new(root: PathBuf) -> DashboardConfig {
        DashboardConfig {
            root,
            refresh_s: 15,
            max_renders: 1,
            max_waiting: 4,
            coordinator: None,
        }
    }
}

struct AppState {
    config: DashboardConfig,
    renders: EpisodeQueue,
    /// `/jobs`'s coordinator and its one channel, when there is one.
    jobs: Option<jobs::JobsSource>,
}

/// Admission to drawing episodes: at most `drawing` at once, and at most
/// `drawing + waiting` admitted in all.
struct EpisodeQueue {
    admitted: Semaphore,
    drawing: Semaphore,
    capacity: usize,
}

impl EpisodeQueue {
    fn new(drawing: usize, waiting: usize) -> EpisodeQueue {
        let drawing = drawing.max(1);
        EpisodeQueue {
            admitted: Semaphore::new(drawing + waiting),
            drawing: Semaphore::new(drawing),
            capacity: drawing + waiting,
        }
    }

    /// Waits for a turn to draw; refused at once when the queue is full.
    async fn enter(&self) -> Result<(SemaphorePermit<'_>, SemaphorePermit<'_>), DashboardError> {
        let admitted = self
            .admitted
            .try_acquire()
            .map_err(|_| DashboardError::Busy(self.capacity))?;
        let drawing = self
            .drawing
            .acquire()
            .await
            .map_err(|e| DashboardError::BadRequest(e.to_string()))?;
        Ok((admitted, drawing))
    }
}

type Shared = State<Arc<AppState>>;

/// The dashboard's routes; refused when `root` is not a readable directory.
/// The root is resolved to its canonical path here, once, so that every
/// request's path is checked against it without resolving it again.
pub fn router(mut config: DashboardConfig) -> Result<Router, DashboardError> {
    let unreadable = |source| DashboardError::Io {
        action: "list",
        path: config.root.clone(),
        source,
    };
    std::fs::read_dir(&config.root).map_err(unreadable)?;
    config.root = config.root.canonicalize().map_err(unreadable)?;
    // The coordinator's address moves into its `JobsSource`, the one place
    // that keeps it; the index page's link reads it from there.
    let jobs = config.coordinator.take().map(jobs::JobsSource::new);
    let state = Arc::new(AppState {
        renders: EpisodeQueue::new(config.max_renders, config.max_waiting),
        jobs,
        config,
    });
    Ok(Router::new()
        .route("/", get(index))
        .route("/run", get(run))
        .route("/file", get(file))
        .route("/episode.gif", get(episode))
        .route("/jobs", get(jobs_page))
        .route("/job", get(job_page))
        .route("/healthz", get(|| async { "ok\n" }))
        .with_state(state))
}

/// Serves `router` on `listener` until `shutdown` resolves, then lets
/// requests in flight finish.
pub async fn serve(
    listener: tokio::net::TcpListener,
    router: Router,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router)
        .with_graceful_shutdown(shutdown)
        .await
}

/// Runs blocking file or simulation work off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, DashboardError> + Send + 'static,
) -> Result<T, DashboardError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| DashboardError::BadRequest(format!("the request's worker failed: {e}")))?
}

async fn index(State(s): Shared) -> Result<Html<String>, DashboardError> {
    let config = s.config.clone();
    let coordinator = s.jobs.as_ref().map(|j| j.address().to_owned());
    blocking(move || {
        let mut summaries = Vec::new();
        let mut unreadable = Vec::new();
        for rel in runs::discover(&config.root)? {
            match runs::summarise(&config.root.join(&rel), &rel) {
                Ok((summary, _)) => summaries.push(summary),
                Err(e) => unreadable.push((rel.display().to_string(), e.to_string())),
            }
        }
        Ok(Html(pages::index(
            &config.root,
            &summaries,
            &unreadable,
            config.refresh_s,
            coordinator.as_deref(),
        )))
    })
    .await
}

fn no_coordinator() -> DashboardError {
    DashboardError::NoSuchFile(
        "no coordinator to list jobs from (start the dashboard with --coordinator)".into(),
    )
}

async fn jobs_page(State(s): Shared) -> Result<Html<String>, DashboardError> {
    let coordinator = s.jobs.as_ref().ok_or_else(no_coordinator)?;
    let rows = coordinator.list().await?;
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64);
    Ok(Html(pages::jobs(
        coordinator.address(),
        &rows,
        now_ms,
        s.config.refresh_s,
    )))
}

#[derive(Deserialize)]
struct JobQuery {
    id: Option<String>,
}

async fn job_page(
    State(s): Shared,
    Query(q): Query<JobQuery>,
) -> Result<Html<String>, DashboardError> {
    let coordinator = s.jobs.as_ref().ok_or_else(no_coordinator)?;
    let id = required(&q.id, "id")?;
    let shown = coordinator.job(id).await?;
    Ok(Html(pages::job(&shown, s.config.refresh_s)))
}

#[derive(Deserialize)]
struct RunQuery {
    path: Option<String>,
    name: Option<String>,
    task: Option<String>,
}

fn required<'a>(v: &'a Option<String>, name: &str) -> Result<&'a str, DashboardError> {
    v.as_deref()
        .ok_or_else(|| DashboardError::BadRequest(format!("the query needs {name}=")))
}

async fn run(State(s): Shared, Query(q): Query<RunQuery>) -> Result<Html<String>, DashboardError> {
    let config = s.config.clone();
    blocking(move || {
        let rel = required(&q.path, "path")?;
        let dir = runs::resolve(&config.root, rel)?;
        let (summary, table) = runs::summarise(&dir, std::path::Path::new(rel))?;
        // Only a run's own page links episodes, so only it looks for their
        // source (a GA run's controller is read for its task); the index,
        // which summarises every run on each reload, does not.
        let episodes = runs::EpisodeSource::of(&dir);
        Ok(Html(pages::run(
            &summary,
            &table,
            episodes.as_ref(),
            config.refresh_s,
        )))
    })
    .await
}

async fn file(State(s): Shared, Query(q): Query<RunQuery>) -> Result<Response, DashboardError> {
    let config = s.config.clone();
    blocking(move || {
        let rel = required(&q.path, "path")?;
        let name = required(&q.name, "name")?;
        if name != runs::DESIGN_PNG {
            return Err(DashboardError::NoSuchFile(format!(
                "{name:?} is not served (only {})",
                runs::DESIGN_PNG
            )));
        }
        let path = runs::resolve(&config.root, rel)?.join(name);
        let bytes = std::fs::read(&path)
            .map_err(|_| DashboardError::NoSuchFile(format!("run {rel:?} has no {name}")))?;
        Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
    })
    .await
}

async fn episode(State(s): Shared, Query(q): Query<RunQuery>) -> Result<Response, DashboardError> {
    let config = s.config.clone();
    let rel = required(&q.path, "path")?.to_string();
    let task = required(&q.task, "task")?;
    let task = TaskId::from_name(task).map_err(|e| DashboardError::BadRequest(e.to_string()))?;
    let dir = runs::resolve(&config.root, &rel)?;
    let found = {
        let dir = dir.clone();
        blocking(move || runs::EpisodeMaker::open(&dir)).await?
    };
    let maker = found.ok_or_else(|| {
        DashboardError::NoSuchFile(format!(
            "run {rel:?} has no {} (nor a GA run's {})",
            runs::CHECKPOINT,
            preco_ga::POLICY_FILE
        ))
    })?;
    if let runs::EpisodeMaker::GaBest(best) = &maker {
        let evolved = best.task().name();
        if evolved != task.name() {
            return Err(DashboardError::BadRequest(format!(
                "run {rel:?} is a GA run evolved on {evolved}; its robot has no episode on {}",
                task.name()
            )));
        }
    }
    let _turn = s.renders.enter().await?;
    let span = tracing::info_span!("episode", run = %rel, task = task.name());
    let bytes = blocking(move || {
        let _entered = span.enter();
        let gif = EpisodeGif::with_defaults().map_err(|e| DashboardError::Render(e.into()))?;
        let (frames, total_return, gif) = match maker {
            runs::EpisodeMaker::Checkpoint => {
                let trained = TrainedPolicy::load(&dir.join(runs::CHECKPOINT))?;
                let e = trained.render_episode(task, gif)?;
                (e.frames, e.result.total_return, e.gif)
            }
            runs::EpisodeMaker::GaBest(best) => {
                let e = best.render_episode(gif)?;
                (e.frames, e.episode.total_return, e.gif)
            }
        };
        tracing::info!(frames, return_ = total_return, "episode drawn");
        Ok(gif)
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/gif")], bytes).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn the_episode_queue_lets_one_draw_one_wait_and_refuses_the_next_as_busy() {
        let q = EpisodeQueue::new(1, 1);
        let first = q.enter().await.unwrap();
        // The second is admitted, and waits for the first to finish drawing.
        let second = q.enter();
        tokio::pin!(second);
        let waited = tokio::time::timeout(Duration::from_millis(50), &mut second).await;
        assert!(waited.is_err(), "it waits its turn");
        // Full: a third is refused at once.
        let e = q.enter().await.err().unwrap();
        assert!(matches!(e, DashboardError::Busy(2)), "{e}");
        assert!(e.to_string().contains("retry"), "{e}");
        drop(first);
        let turn = second.await.unwrap();
        drop(turn);
        assert!(q.enter().await.is_ok(), "free again");
    }
}
