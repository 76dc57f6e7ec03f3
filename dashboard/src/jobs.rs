//! The cluster's jobs, read from a coordinator over gRPC (`ListJobs`), for
//! the `/jobs` page. The dashboard only reads: it never submits or cancels.

use crate::DashboardError;
use preco_net::client::{AuthChannel, ClientSecurity};
use preco_proto::conversions::{job_kind_name, job_state_name};
use preco_proto::v1;
use preco_proto::v1::coordinator_client::CoordinatorClient;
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

    /// Every job the coordinator has, newest change first; an unreachable
    /// coordinator or a failed call is an error naming the address. A call
    /// the transport could not deliver is tried again, with doubling waits
    /// from 100 ms, [`CONNECT_TRIES`] times in all within [`LIST_TIMEOUT`].
    pub async fn list(&self) -> Result<Vec<JobRow>, DashboardError> {
        let address = &self.address.address;
        let unreachable = |message: String| DashboardError::Coordinator {
            address: address.clone(),
            message,
        };
        let call = async {
            let channel = self
                .channel
                .get_or_try_init(|| async {
                    preco_net::client::channel(address, &self.address.security)
                })
                .await
                .map_err(|e| unreachable(e.to_string()))?;
            let mut delay = Duration::from_millis(100);
            let mut tries = 0;
            loop {
                tries += 1;
                let answer = CoordinatorClient::new(channel.clone())
                    .list_jobs(v1::ListJobsRequest {})
                    .await;
                match answer {
                    Ok(response) => return Ok(response.into_inner().jobs),
                    Err(s) if s.code() == tonic::Code::Unavailable && tries < CONNECT_TRIES => {
                        tracing::debug!(
                            message = s.message(),
                            tries,
                            "coordinator not reachable yet"
                        );
                        tokio::time::sleep(delay).await;
                        delay *= 2;
                    }
                    Err(s) => {
                        return Err(unreachable(format!(
                            "ListJobs: {:?}: {}",
                            s.code(),
                            s.message()
                        )))
                    }
                }
            }
        };
        let jobs = tokio::time::timeout(LIST_TIMEOUT, call)
            .await
            .map_err(|_| unreachable(format!("no answer within {LIST_TIMEOUT:?}")))??;
        let mut rows: Vec<JobRow> = jobs.iter().map(JobRow::from).collect();
        rows.sort_by(|a, b| {
            b.updated_ms
                .cmp(&a.updated_ms)
                .then_with(|| a.job_id.cmp(&b.job_id))
        });
        Ok(rows)
    }
}
