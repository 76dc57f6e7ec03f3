//! The learner's gRPC service (`preco.v1.Learner`): a thin adapter from the
//! wire to the [`Inbox`]. Actors long-poll `NextWork`, pull the published
//! weights, fetch a worker state to restore, and push their batches in
//! chunks. Every message is validated by `preco_proto::conversions` against
//! the job's shapes before it reaches the inbox; rejections are counted by
//! reason.

use crate::inbox::{Accepted, Inbox, InboxError, Work};
use preco_policy::store::TensorFile;
use preco_proto::chunks::{split, Reassembly};
use preco_proto::conversions::{trajectory_from_wire, SlotId, WireError};
use preco_proto::v1;
use preco_proto::v1::learner_server::Learner as LearnerRpc;
use prost::Message;
use std::path::Path;
use std::pin::Pin;
use std::sync::{Arc, RwLock};
use std::time::Duration;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

/// How long `NextWork` holds a request open when there is nothing to do.
const LONG_POLL: Duration = Duration::from_millis(1000);

impl From<InboxError> for Status {
    fn from(e: InboxError) -> Status {
        let code = match &e {
            InboxError::UnknownJob { .. } => tonic::Code::NotFound,
            InboxError::UnknownSlot { .. } => tonic::Code::InvalidArgument,
            InboxError::Stale { .. } => tonic::Code::FailedPrecondition,
            InboxError::Stopped(_) => tonic::Code::Aborted,
        };
        Status::new(code, e.to_string())
    }
}

/// Counts a rejected message by reason, and passes the status on.
fn rejected(reason: &'static str, status: Status) -> Status {
    metrics::counter!("preco_rejected_messages_total", "service" => "learner", "reason" => reason)
        .increment(1);
    tracing::warn!(reason, status = %status.message(), "rejected message");
    status
}

/// The learner's service; which job it serves changes as jobs come and go.
#[derive(Clone, Debug, Default)]
pub struct LearnerService {
    current: Arc<RwLock<Option<Arc<Inbox>>>>,
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::DataChunk, Status>> + Send>>;

fn chunk_stream(bytes: Arc<Vec<u8>>, version: u64) -> ChunkStream {
    let total = bytes.len() as u64;
    let chunks: Vec<Result<v1::DataChunk, Status>> = split(&bytes)
        .into_iter()
        .map(|(offset, data)| {
            Ok(v1::DataChunk {
                data: data.to_vec(),
                offset,
                total_size: total,
                version,
            })
        })
        .collect();
    Box::pin(tokio_stream::iter(chunks))
}

impl LearnerService {
    /// A service that serves no job yet.
    pub fn new() -> LearnerService {
        LearnerService::default()
    }

    /// Serves `inbox`'s job from now on.
    pub fn serve(&self, inbox: Arc<Inbox>) {
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = Some(inbox);
    }

    /// Serves no job.
    pub fn clear(&self) {
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = None;
    }

    fn inbox(&self, job_id: &str) -> Result<Arc<Inbox>, Status> {
        let guard = self.current.read().unwrap_or_else(|p| p.into_inner());
        match guard.as_ref() {
            Some(i) if i.job_id() == job_id => Ok(i.clone()),
            Some(i) => Err(InboxError::UnknownJob {
                got: job_id.to_string(),
                running: i.job_id().to_string(),
            }
            .into()),
            None => Err(Status::not_found(format!(
                "job_id: unknown job {job_id:?} (this learner runs none)"
            ))),
        }
    }

    fn slot(&self, slot: Option<v1::Slot>) -> Result<(Arc<Inbox>, usize), Status> {
        let slot = SlotId::try_from(slot).map_err(|e| rejected("malformed", e.into()))?;
        tracing::Span::current().record("job", slot.job_id.as_str());
        let inbox = self
            .inbox(&slot.job_id)
            .map_err(|s| rejected("unknown_job", s))?;
        let index = inbox
            .slot_index(&slot)
            .map_err(|e| rejected("unknown_slot", e.into()))?;
        Ok((inbox, index))
    }
}

/// Largest worker state accepted: statistics plus the current episodes'
/// action logs (at most 2,048 steps of every environment).
fn state_limit(n_envs: usize, n_cells: usize) -> usize {
    (16 << 20) + n_envs * 2048 * n_cells * 8
}

#[tonic::async_trait]
impl LearnerRpc for LearnerService {
    async fn next_work(
        &self,
        request: Request<v1::NextWorkRequest>,
    ) -> Result<Response<v1::NextWorkResponse>, Status> {
        let r = request.into_inner();
        let (inbox, index) = self.slot(r.slot)?;
        if let Some((_, iteration)) = inbox.open_version() {
            tracing::Span::current().record("iteration", iteration);
        }
        let mut work = inbox.work(index, r.collected);
        if work == Work::Wait {
            inbox.changed(LONG_POLL).await;
            work = inbox.work(index, r.collected);
        }
        let response = match work {
            Work::Collect {
                iteration,
                version,
                restore,
                merged_stats,
            } => v1::NextWorkResponse {
                kind: v1::WorkKind::Collect as i32,
                iteration: iteration as u32,
                version,
                restore,
                merged_stats: merged_stats.map(|m| m.to_vec()).unwrap_or_default(),
            },
            Work::Wait => v1::NextWorkResponse {
                kind: v1::WorkKind::Wait as i32,
                ..Default::default()
            },
            Work::Done => v1::NextWorkResponse {
                kind: v1::WorkKind::Done as i32,
                ..Default::default()
            },
        };
        Ok(Response::new(response))
    }

    type PullWeightsStream = ChunkStream;

    async fn pull_weights(
        &self,
        request: Request<v1::PullWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        let r = request.into_inner();
        let inbox = self
            .inbox(&r.job_id)
            .map_err(|s| rejected("unknown_job", s))?;
        let weights = inbox
            .weights(r.version)
            .map_err(|e| rejected("stale_version", e.into()))?;
        metrics::counter!("preco_learner_weight_pulls_total").increment(1);
        Ok(Response::new(chunk_stream(weights, r.version)))
    }

    type FetchWorkerStateStream = ChunkStream;

    async fn fetch_worker_state(
        &self,
        request: Request<v1::WorkerStateRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        let (inbox, index) = self.slot(request.into_inner().slot)?;
        let (collected, state) = inbox.state(index);
        Ok(Response::new(chunk_stream(state, collected)))
    }

    async fn push_batch(
        &self,
        request: Request<Streaming<v1::BatchChunk>>,
    ) -> Result<Response<v1::PushBatchResponse>, Status> {
        let mut stream = request.into_inner();
        let first = stream.next().await.ok_or_else(|| {
            rejected("malformed", Status::invalid_argument("the stream is empty"))
        })??;
        let header = first.header.ok_or_else(|| {
            rejected(
                "malformed",
                WireError::new("header", "missing in the first chunk").into(),
            )
        })?;
        let (inbox, index) = self.slot(header.slot)?;
        let shape = inbox.shape(index, header.version);
        let limit = shape.max_encoded_bytes() + state_limit(shape.n_envs, shape.policy.n_cells);
        let mut data = Reassembly::new("header.total_size", header.total_size, limit)
            .map_err(|e| rejected("oversized", e.into()))?;
        let mut offset = 0u64;
        let mut chunk = first.data;
        loop {
            data.push(offset, &chunk)
                .map_err(|e| rejected("malformed", e.into()))?;
            offset += chunk.len() as u64;
            match stream.next().await {
                None => break,
                Some(next) => {
                    let next = next?;
                    if next.header.is_some() {
                        return Err(rejected(
                            "malformed",
                            WireError::new("header", "set on a chunk after the first").into(),
                        ));
                    }
                    chunk = next.data;
                }
            }
        }
        let bytes = data.finish().map_err(|e| rejected("malformed", e.into()))?;
        let upload = v1::BatchUpload::decode(bytes.as_slice()).map_err(|e| {
            rejected(
                "malformed",
                Status::invalid_argument(format!("BatchUpload: not a valid message: {e}")),
            )
        })?;
        let wire = upload
            .batch
            .ok_or_else(|| rejected("malformed", WireError::new("batch", "missing").into()))?;
        // A batch of an older version is a late duplicate: count and drop it
        // unread. One for a version not being collected is refused.
        let open = inbox.open_version().map(|(v, _)| v);
        match open {
            Some(v) if header.version < v => {
                inbox.note_duplicate();
                metrics::counter!("preco_learner_duplicates_total").increment(1);
                return Ok(Response::new(v1::PushBatchResponse {
                    accepted: false,
                    reason: format!(
                        "version {} is older than the open {v}: dropped",
                        header.version
                    ),
                }));
            }
            Some(v) if header.version == v => {}
            _ => {
                return Err(rejected(
                    "stale_version",
                    Status::failed_precondition(format!(
                        "header.version: {} is not being collected ({})",
                        header.version,
                        open.map_or("collection is closed".to_string(), |v| format!(
                            "version {v} is"
                        ))
                    )),
                ))
            }
        }
        let batch = trajectory_from_wire(wire, &shape).map_err(|e| {
            let reason = if e.code == tonic::Code::FailedPrecondition {
                "stale_version"
            } else {
                "invalid"
            };
            rejected(reason, WireError::within(e, "batch").into())
        })?;
        TensorFile::from_bytes(&upload.worker_state, Path::new("worker_state")).map_err(|e| {
            rejected(
                "invalid",
                Status::invalid_argument(format!("worker_state: {e}")),
            )
        })?;
        match inbox.accept(index, header.version, batch, upload.worker_state) {
            Ok(Accepted::New) => {
                metrics::counter!("preco_learner_batches_total").increment(1);
                metrics::counter!("preco_learner_batch_bytes_total").increment(bytes.len() as u64);
                Ok(Response::new(v1::PushBatchResponse {
                    accepted: true,
                    reason: String::new(),
                }))
            }
            Ok(Accepted::Duplicate) => {
                metrics::counter!("preco_learner_duplicates_total").increment(1);
                Ok(Response::new(v1::PushBatchResponse {
                    accepted: false,
                    reason: "duplicate: a batch for this version and slot is held".into(),
                }))
            }
            Err(e) => Err(rejected("stale_version", e.into())),
        }
    }
}
