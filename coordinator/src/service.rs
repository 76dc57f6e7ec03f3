//! The coordinator's gRPC services, thin adapters over [`CoordinatorCore`]:
//! `preco.v1.Coordinator` (the job API) and `preco.v1.Cluster` (actors and
//! learners). Domain errors become statuses naming the field.

use crate::core::{CoordinatorCore, CoordinatorError, ARTIFACTS};
use crate::wire::{is_terminal, job_to_wire, submission_from_wire};
use preco_proto::chunks::{split, Reassembly};
use preco_proto::v1;
use preco_proto::v1::cluster_server::Cluster;
use preco_proto::v1::coordinator_server::Coordinator;
use std::pin::Pin;
use std::sync::Arc;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

impl From<CoordinatorError> for Status {
    fn from(e: CoordinatorError) -> Status {
        let code = match &e {
            CoordinatorError::Invalid { .. } => tonic::Code::InvalidArgument,
            CoordinatorError::NotFound(_) => tonic::Code::NotFound,
            CoordinatorError::State(_) => tonic::Code::FailedPrecondition,
            CoordinatorError::Limit(_) => tonic::Code::ResourceExhausted,
            CoordinatorError::Store(_) | CoordinatorError::Io { .. } => tonic::Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}

/// Largest artifact a learner may upload (1 GiB).
pub const MAX_ARTIFACT_BYTES: usize = 1 << 30;

fn caller<T>(r: &Request<T>) -> String {
    preco_net::Caller::of(r)
}

/// Both coordinator services over one core.
#[derive(Clone, Debug)]
pub struct CoordinatorService {
    core: Arc<CoordinatorCore>,
}

impl CoordinatorService {
    /// The services of `core`.
    pub fn new(core: Arc<CoordinatorCore>) -> CoordinatorService {
        CoordinatorService { core }
    }
}

type EventStream = Pin<Box<dyn Stream<Item = Result<v1::JobEvent, Status>> + Send>>;
type ArtifactStream = Pin<Box<dyn Stream<Item = Result<v1::ArtifactChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn submit_job(
        &self,
        request: Request<v1::SubmitJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let owner = caller(&request);
        let submission = submission_from_wire(request.into_inner().spec)?;
        let core = self.core.clone();
        let job = tokio::task::spawn_blocking(move || core.submit(submission, &owner))
            .await
            .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(job_to_wire(&job)))
    }

    async fn get_job(
        &self,
        request: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let job_id = request.into_inner().job_id;
        tracing::Span::current().record("job", job_id.as_str());
        let job = self.core.job(&job_id)?;
        Ok(Response::new(job_to_wire(&job)))
    }

    async fn list_jobs(
        &self,
        _request: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let jobs = self.core.jobs()?.iter().map(job_to_wire).collect();
        Ok(Response::new(v1::ListJobsResponse { jobs }))
    }

    async fn cancel_job(
        &self,
        request: Request<v1::CancelJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let job = self.core.cancel(&request.into_inner().job_id)?;
        Ok(Response::new(job_to_wire(&job)))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        request: Request<v1::WatchJobRequest>,
    ) -> Result<Response<EventStream>, Status> {
        let job_id = request.into_inner().job_id;
        let mut events = self.core.subscribe(&job_id);
        let job = self.core.job(&job_id)?;
        let core = self.core.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            let first = job_to_wire(&job);
            let done = is_terminal(first.state);
            if tx
                .send(Ok(v1::JobEvent {
                    event: Some(v1::job_event::Event::Job(first)),
                }))
                .await
                .is_err()
                || done
            {
                return;
            }
            loop {
                let event = match events.recv().await {
                    Ok(e) => e,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                        // Fell behind: resend the current state.
                        match core.job(&job_id) {
                            Ok(j) => v1::JobEvent {
                                event: Some(v1::job_event::Event::Job(job_to_wire(&j))),
                            },
                            Err(e) => {
                                let _ = tx.send(Err(e.into())).await;
                                return;
                            }
                        }
                    }
                    Err(_) => return,
                };
                let end = matches!(&event.event, Some(v1::job_event::Event::Job(j)) if is_terminal(j.state));
                if tx.send(Ok(event)).await.is_err() || end {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_job_history(
        &self,
        request: Request<v1::GetJobHistoryRequest>,
    ) -> Result<Response<v1::JobHistory>, Status> {
        let r = request.into_inner();
        tracing::Span::current().record("job", r.job_id.as_str());
        let core = self.core.clone();
        let history =
            tokio::task::spawn_blocking(move || core.history(&r.job_id, r.from_iteration))
                .await
                .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::JobHistory {
            iterations: history.page.iterations,
            evaluations: history.page.evaluations,
            next_iteration: history.page.next_iteration,
            columns: history.columns,
        }))
    }

    type FetchArtifactStream = ArtifactStream;

    async fn fetch_artifact(
        &self,
        request: Request<v1::FetchArtifactRequest>,
    ) -> Result<Response<ArtifactStream>, Status> {
        let r = request.into_inner();
        let job = self.core.job(&r.job_id)?;
        let path = self.core.artifact_path(&r.job_id, &r.name)?;
        if !job.artifacts.contains(&r.name) {
            return Err(Status::not_found(format!(
                "name: job {} has no artifact {:?} (it has: {})",
                r.job_id,
                r.name,
                if job.artifacts.is_empty() {
                    "none yet".to_string()
                } else {
                    job.artifacts.join(", ")
                }
            )));
        }
        let bytes = tokio::fs::read(&path)
            .await
            .map_err(|e| Status::internal(format!("{}: {e}", path.display())))?;
        let total = bytes.len() as u64;
        let chunks: Vec<Result<v1::ArtifactChunk, Status>> = split(&bytes)
            .into_iter()
            .map(|(offset, data)| {
                Ok(v1::ArtifactChunk {
                    data: data.to_vec(),
                    offset,
                    total_size: total,
                })
            })
            .collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }
}

#[tonic::async_trait]
impl Cluster for CoordinatorService {
    async fn actor_heartbeat(
        &self,
        request: Request<v1::ActorHeartbeatRequest>,
    ) -> Result<Response<v1::ActorHeartbeatResponse>, Status> {
        let r = request.into_inner();
        let core = self.core.clone();
        let assignments = tokio::task::spawn_blocking(move || core.actor_heartbeat(&r.actor_id))
            .await
            .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::ActorHeartbeatResponse {
            lease_ms: self.core.lease().as_millis() as u32,
            assignments: assignments.iter().map(|a| a.to_wire()).collect(),
        }))
    }

    async fn learner_heartbeat(
        &self,
        request: Request<v1::LearnerHeartbeatRequest>,
    ) -> Result<Response<v1::LearnerHeartbeatResponse>, Status> {
        let r = request.into_inner();
        let core = self.core.clone();
        let (job, cancel) = tokio::task::spawn_blocking(move || {
            let running = (!r.job_id.is_empty()).then_some(r.job_id.as_str());
            core.learner_heartbeat(
                &r.learner_id,
                &r.address,
                running,
                r.iteration as usize,
                &r.stage_config_json,
            )
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::LearnerHeartbeatResponse {
            lease_ms: self.core.lease().as_millis() as u32,
            job: job.map(|j| v1::LearnerJob {
                spec: job_to_wire(&j).spec,
                job_id: j.job_id,
                train_config_json: j.train_config,
                cuco_config_json: j
                    .cuco
                    .as_ref()
                    .and_then(|c| serde_json::to_string(c).ok())
                    .unwrap_or_default(),
            }),
            cancel,
        }))
    }

    async fn report_progress(
        &self,
        request: Request<v1::ProgressReport>,
    ) -> Result<Response<v1::ProgressAck>, Status> {
        let r = request.into_inner();
        tracing::Span::current().record("job", r.job_id.as_str());
        if let Some(m) = &r.metrics {
            tracing::Span::current().record("iteration", m.iteration);
        }
        self.core
            .progress(&r.job_id, &r.learner_id, r.metrics, r.evaluation)?;
        Ok(Response::new(v1::ProgressAck {}))
    }

    async fn upload_artifact(
        &self,
        request: Request<Streaming<v1::ArtifactUpload>>,
    ) -> Result<Response<v1::UploadAck>, Status> {
        let mut stream = request.into_inner();
        let first = stream
            .next()
            .await
            .ok_or_else(|| Status::invalid_argument("the stream is empty"))??;
        if !ARTIFACTS.contains(&first.name.as_str()) {
            return Err(Status::invalid_argument(format!(
                "name: {:?} is not an artifact name",
                first.name
            )));
        }
        let (job_id, name) = (first.job_id.clone(), first.name.clone());
        let mut data = Reassembly::new("total_size", first.total_size, MAX_ARTIFACT_BYTES)?;
        data.push(first.offset, &first.data)?;
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            data.push(chunk.offset, &chunk.data)?;
        }
        let bytes = data.finish()?;
        let n = bytes.len() as u64;
        let core = self.core.clone();
        tokio::task::spawn_blocking(move || core.store_artifact(&job_id, &name, &bytes))
            .await
            .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::UploadAck { bytes: n }))
    }

    async fn finish_job(
        &self,
        request: Request<v1::FinishJobRequest>,
    ) -> Result<Response<v1::FinishJobResponse>, Status> {
        let r = request.into_inner();
        let core = self.core.clone();
        tokio::task::spawn_blocking(move || {
            core.finish(
                &r.job_id,
                &r.learner_id,
                r.succeeded,
                &r.error,
                r.iteration as usize,
            )
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::FinishJobResponse {}))
    }
}
