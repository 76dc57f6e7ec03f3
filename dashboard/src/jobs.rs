//! The cluster's jobs, read from a coordinator over gRPC (`ListJobs`), for
//! the `/jobs` page. The dashboard only reads: it never submits or cancels.

use crate::DashboardError;
use preco_net::client::ClientSecurity;
use preco_proto::conversions::{job_kind_name, job_state_name};
use preco_proto::v1;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use std::time::Duration;

/// How long one listing may take, connection attempts included.
pub const LIST_TIMEOUT: Duration = Duration::from_secs(5);
/// Connection attempts within [`LIST_TIMEOUT`], with doubling waits from
/// 100 ms between them.
const CONNECT_TRIES: u32 = 3;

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

impl CoordinatorAddress {
    /// Every job the coordinator has, newest change first; an unreachable
    /// coordinator or a failed call is an error naming the address.
    pub async fn list(&self) -> Result<Vec<JobRow>, DashboardError> {
        let unreachable = |message: String| DashboardError::Coordinator {
            address: self.address.clone(),
            message,
        };
        let call = async {
            let mut delay = Duration::from_millis(100);
            let mut tries = 0;
            let channel = loop {
                tries += 1;
                match preco_net::client::connect(&self.address, &self.security).await {
                    Ok(c) => break c,
                    Err(e) if tries < CONNECT_TRIES => {
                        tracing::debug!(error = %e, tries, "coordinator not reachable yet");
                        tokio::time::sleep(delay).await;
                        delay *= 2;
                    }
                    Err(e) => return Err(unreachable(e.to_string())),
                }
            };
            let response = CoordinatorClient::new(channel)
                .list_jobs(v1::ListJobsRequest {})
                .await
                .map_err(|s| unreachable(format!("ListJobs: {:?}: {}", s.code(), s.message())))?;
            Ok(response.into_inner().jobs)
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
