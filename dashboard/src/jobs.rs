//! The cluster's jobs, read from a coordinator over gRPC (`ListJobs`), for
//! the `/jobs` page. The dashboard only reads: it never submits or cancels.

use crate::DashboardError;
use preco_net::client::{AuthChannel, ClientSecurity};
use preco_proto::conversions::{job_kind_name, job_state_name};
use preco_proto::v1;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use preco_telemetry::{CsvTable, STEP_COLUMN};
use std::time::Duration;

/// How long one listing may take, connection attempts included.
pub const LIST_TIMEOUT: Duration = Duration::from_secs(5);
/// Tries of a listing within [`LIST_TIMEOUT`], with doubling waits from
/// 100 ms between them.
pub const CONNECT_TRIES: u32 = 3;

/// Where the coordinator is and how to reach it.
#[derive(Clone, Debug)]
pub struct CoordinatorAddress {
    /// `host:port`, or a URL (`https://…` for TLS).
    pub address: String,
    /// TLS and token, as `preco jobs` uses them.
    pub security: ClientSecurity,
}

/// A job as the page shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRow {
    /// The coordinator's id.
    pub job_id: String,
    /// `pretrain`, `finetune`, `evaluate`.
    pub kind: &'static str,
    /// `queued`, `running`, … .
    pub state: &'static str,
    /// Iterations done and planned.
    pub iteration: u32,
    /// Planned iterations (0 when unknown).
    pub iterations: u32,
    /// The last evaluation, if any.
    pub last_eval: Option<f64>,
    /// The job's tasks.
    pub tasks: Vec<String>,
    /// Why it failed, if it did.
    pub error: String,
    /// Milliseconds since the epoch of its last change.
    pub updated_ms: i64,
}

impl From<&v1::Job> for JobRow {
    fn from(j: &v1::Job) -> JobRow {
        let spec = j.spec.clone().unwrap_or_default();
        JobRow {
            job_id: j.job_id.clone(),
            kind: job_kind_name(spec.kind),
            state: job_state_name(j.state),
            iteration: j.iteration,
            iterations: j.iterations,
            last_eval: j.last_eval.is_finite().then_some(j.last_eval),
            tasks: spec.tasks,
            error: j.error.clone(),
            updated_ms: j.updated_ms,
        }
    }
}

/// The coordinator's jobs as `/jobs` lists them, over one channel kept for
/// the dashboard's life: made on the first listing, it reconnects by itself
/// after the coordinator went away, so a page reload does not open a new
/// connection.
#[derive(Debug)]
pub struct JobsSource {
    address: CoordinatorAddress,
    channel: tokio::sync::OnceCell<AuthChannel>,
}

impl JobsSource {
    /// The jobs of the coordinator at `address`; nothing connects yet.
    pub fn new(address: CoordinatorAddress) -> JobsSource {
        JobsSource {
            address,
            channel: tokio::sync::OnceCell::new(),
        }
    }

    /// The coordinator's address, as given.
    pub fn address(&self) -> &str {
        &self.address.address
    }

    /// One call to the coordinator: an unreachable coordinator or a failed
    /// call is an error naming the address and `what`. A call the transport
    /// could not deliver is tried again, with doubling waits from 100 ms,
    /// [`CONNECT_TRIES`] times in all.
    async fn call<T, F, Fut>(&self, what: &str, f: F) -> Result<T, DashboardError>
    where
        F: Fn(CoordinatorClient<AuthChannel>) -> Fut,
        Fut: std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let address = &self.address.address;
        let channel = self
            .channel
            .get_or_try_init(|| async {
                preco_net::client::channel(address, &self.address.security)
            })
            .await
            .map_err(|e| self.unreachable(e.to_string()))?;
        let mut delay = Duration::from_millis(100);
        let mut tries = 0;
        loop {
            tries += 1;
            match f(CoordinatorClient::new(channel.clone())).await {
                Ok(response) => return Ok(response.into_inner()),
                Err(s) if s.code() == tonic::Code::Unavailable && tries < CONNECT_TRIES => {
                    tracing::debug!(
                        message = s.message(),
                        tries,
                        "coordinator not reachable yet"
                    );
                    tokio::time::sleep(delay).await;
                    delay *= 2;
                }
                Err(s) if s.code() == tonic::Code::NotFound => {
                    return Err(DashboardError::NoSuchFile(format!(
                        "{what}: {}",
                        s.message()
                    )))
                }
                Err(s) => {
                    return Err(self.unreachable(format!(
                        "{what}: {:?}: {}",
                        s.code(),
                        s.message()
                    )))
                }
            }
        }
    }

    fn unreachable(&self, message: String) -> DashboardError {
        DashboardError::Coordinator {
            address: self.address.address.clone(),
            message,
        }
    }

    /// Every job the coordinator has, newest change first, within
    /// [`LIST_TIMEOUT`].
    pub async fn list(&self) -> Result<Vec<JobRow>, DashboardError> {
        let call = self.call("ListJobs", |mut c| async move {
            c.list_jobs(v1::ListJobsRequest {}).await
        });
        let jobs = tokio::time::timeout(LIST_TIMEOUT, call)
            .await
            .map_err(|_| self.unreachable(format!("no answer within {LIST_TIMEOUT:?}")))??
            .jobs;
        let mut rows: Vec<JobRow> = jobs.iter().map(JobRow::from).collect();
        rows.sort_by(|a, b| {
            b.updated_ms
                .cmp(&a.updated_ms)
                .then_with(|| a.job_id.cmp(&b.job_id))
        });
        Ok(rows)
    }

    /// One job and what its learner reported of it (decisions D58), page
    /// after page, within [`HISTORY_TIMEOUT`]; an unknown job is not found.
    pub async fn job(&self, job_id: &str) -> Result<JobPage, DashboardError> {
        let fetch = async {
            let job = self
                .call("GetJob", |mut c| async move {
                    c.get_job(v1::GetJobRequest {
                        job_id: job_id.to_string(),
                    })
                    .await
                })
                .await?;
            let mut history = JobHistory::default();
            let mut from = 0;
            loop {
                let page = self
                    .call("GetJobHistory", |mut c| async move {
                        c.get_job_history(v1::GetJobHistoryRequest {
                            job_id: job_id.to_string(),
                            from_iteration: from,
                        })
                        .await
                    })
                    .await?;
                history.add(page.columns, page.iterations, page.evaluations);
                match page.next_iteration {
                    // A page must move on; one that does not would loop.
                    Some(next) if next > from => from = next,
                    Some(next) => {
                        return Err(self.unreachable(format!(
                            "GetJobHistory: page from {from} points back to {next}"
                        )))
                    }
                    None => break,
                }
            }
            Ok(JobPage {
                row: JobRow::from(&job),
                history,
            })
        };
        tokio::time::timeout(HISTORY_TIMEOUT, fetch)
            .await
            .map_err(|_| self.unreachable(format!("no history within {HISTORY_TIMEOUT:?}")))?
    }
}

/// How long one job's page may take to gather, every page of its history
/// included.
pub const HISTORY_TIMEOUT: Duration = Duration::from_secs(20);

/// A job with its history, as `/job` shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct JobPage {
    /// The job.
    pub row: JobRow,
    /// What its learner reported.
    pub history: JobHistory,
}

/// A job's reported iterations as its metrics table: the job's
/// `metrics.csv` columns, one row per reported iteration in order (a value
/// a row lacks is NaN, so the table is the job's `metrics.csv` but for the
/// iterations not reported), and its evaluations.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JobHistory {
    /// The metrics rows, as `metrics.csv` holds them (the iteration in
    /// the `step` column).
    pub table: CsvTable,
    /// The evaluations, by iteration.
    pub evaluations: Vec<v1::EvaluationResult>,
}

impl JobHistory {
    /// Adds one page; `columns` (the job's header) sets the table's columns
    /// when it has none yet, and a name outside them becomes a new last one.
    pub fn add(
        &mut self,
        columns: Vec<String>,
        rows: Vec<v1::IterationMetrics>,
        evaluations: Vec<v1::EvaluationResult>,
    ) {
        if self.table.columns.is_empty() {
            self.table.columns = columns;
        }
        for row in rows {
            let step = (STEP_COLUMN.to_string(), f64::from(row.iteration));
            self.table.push_named_row(
                std::iter::once(step).chain(row.metrics.into_iter().map(|m| (m.name, m.value))),
            );
        }
        self.evaluations.extend(evaluations);
    }
}
