//! The actor process: it holds a lease at the coordinator by heartbeat,
//! takes slot assignments (a shard of a task of a job), and for each slot
//! runs the loop against the job's learner: ask for work, restore the
//! learner's worker state when its own is not the one the learner holds,
//! pull the weights of the version to collect, collect with the slot's
//! random stream, and push the batch with the worker state after it.
//! Everything it computes depends only on (weights, worker state, seed,
//! iteration), so any actor computes the same bytes.

use crate::worker::{TaskWorker, WorkerConfig, WorkerError};
use preco_net::client::{AuthChannel, ClientSecurity};
use preco_policy::store::TensorFile;
use preco_policy::Policy;
use preco_proto::chunks::{receive, split, ReceiveError};
use preco_proto::conversions::{trajectory_to_wire, SlotAssignment, SlotId, WireError};
use preco_proto::v1;
use preco_proto::v1::cluster_client::ClusterClient;
use preco_proto::v1::learner_client::LearnerClient;
use preco_streams::{rollout_stream, stream};
use prost::Message;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;
use tracing::Instrument;

/// Errors of the actor process.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// A bad address.
    #[error("address {address:?}: {message}")]
    Address {
        /// The address.
        address: String,
        /// Why.
        message: String,
    },
    /// A peer sent something invalid.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// An rpc failed.
    #[error("{rpc}: {status}")]
    Rpc {
        /// Which.
        rpc: &'static str,
        /// Status.
        status: Box<tonic::Status>,
    },
    /// Rollouts failed.
    #[error(transparent)]
    Worker(#[from] WorkerError),
    /// Weights or states could not be read.
    #[error(transparent)]
    Policy(#[from] preco_policy::PolicyError),
}

fn rpc(name: &'static str) -> impl FnOnce(tonic::Status) -> ActorError {
    move |status| ActorError::Rpc {
        rpc: name,
        status: Box::new(status),
    }
}

/// How to reach the cluster.
#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// The coordinator's address (`http://host:port`).
    pub coordinator: String,
    /// This actor's id (stable across reconnects).
    pub actor_id: String,
    /// Cores offered.
    pub cores: u32,
    /// TLS and token for every connection this actor opens.
    pub security: ClientSecurity,
}

/// Retry delays: 100 ms doubling to 5 s.
#[derive(Debug)]
pub struct Backoff {
    next: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            next: Duration::from_millis(100),
        }
    }
}

impl Backoff {
    /// Waits the current delay and doubles it.
    pub async fn wait(&mut self) {
        tokio::time::sleep(self.next).await;
        self.next = (self.next * 2).min(Duration::from_secs(5));
    }

    /// Back to the shortest delay after a success.
    pub fn reset(&mut self) {
        self.next = Duration::from_millis(100);
    }
}

/// A lazily connecting channel to `address`.
pub fn channel(address: &str, security: &ClientSecurity) -> Result<AuthChannel, ActorError> {
    preco_net::client::channel(address, security).map_err(|e| ActorError::Address {
        address: address.to_string(),
        message: e.to_string(),
    })
}

/// Runs the actor until `shutdown` resolves.
pub async fn run_actor(
    options: ActorOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), ActorError> {
    let channel = channel(&options.coordinator, &options.security)?;
    let mut cluster = ClusterClient::new(channel);
    let mut slots: BTreeMap<SlotId, (SlotAssignment, tokio::task::JoinHandle<()>)> =
        BTreeMap::new();
    let mut backoff = Backoff::default();
    tokio::pin!(shutdown);
    tracing::info!(actor = %options.actor_id, coordinator = %options.coordinator, "actor started");
    loop {
        let beat = cluster
            .actor_heartbeat(v1::ActorHeartbeatRequest {
                actor_id: options.actor_id.clone(),
                cores: options.cores,
            })
            .await;
        let wait = match beat {
            Ok(r) => {
                backoff.reset();
                let r = r.into_inner();
                let lease = Duration::from_millis(u64::from(r.lease_ms.clamp(300, 600_000)));
                let mut wanted = BTreeMap::new();
                for a in r.assignments {
                    match SlotAssignment::try_from(a) {
                        Ok(a) => {
                            wanted.insert(a.slot.clone(), a);
                        }
                        Err(e) => tracing::warn!(error = %e, "ignoring an invalid assignment"),
                    }
                }
                // A slot whose assignment changed (a learner that came back
                // at another address) restarts with the new one.
                slots.retain(|slot, (held, handle)| {
                    let keep = wanted.get(slot) == Some(held) && !handle.is_finished();
                    if !keep {
                        handle.abort();
                        tracing::info!(job = %slot.job_id, task = slot.task_index, shard = slot.shard, "slot released");
                    }
                    keep
                });
                for (slot, a) in wanted {
                    if let std::collections::btree_map::Entry::Vacant(e) = slots.entry(slot) {
                        tracing::info!(job = %a.slot.job_id, task = a.task.name(), shard = a.slot.shard, learner = %a.learner_address, "slot assigned");
                        let security = options.security.clone();
                        e.insert((a.clone(), tokio::spawn(run_slot(a, security))));
                    }
                }
                lease / 3
            }
            Err(status) => {
                tracing::warn!(error = %status.message(), "heartbeat failed; retrying");
                backoff.wait().await;
                Duration::ZERO
            }
        };
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tokio::time::sleep(wait) => {}
        }
    }
    for (_, (_, h)) in slots {
        h.abort();
    }
    tracing::info!(actor = %options.actor_id, "actor stopped");
    Ok(())
}

/// The worker configuration an assignment describes.
pub fn worker_config(a: &SlotAssignment) -> WorkerConfig {
    WorkerConfig {
        n_envs: a.n_envs,
        shard: a.slot.shard,
        shards: a.shards,
        codesign: a.codesign,
        fixed_body: a.fixed_body.clone(),
        fixed_connections: a.fixed_connections.clone(),
        initial_design: a.initial_design.clone(),
        gamma: a.gamma,
        empty_floor: a.empty_floor,
        ..WorkerConfig::new(a.task, a.n_envs, a.other_dim)
    }
}

/// Runs one slot until its job is done, retrying with backoff through lost
/// connections (a restarted learner answers again at its address).
async fn run_slot(a: SlotAssignment, security: ClientSecurity) {
    let mut backoff = Backoff::default();
    let mut local = SlotState::default();
    let span = tracing::info_span!("slot", job = %a.slot.job_id, task = a.task.name(), shard = a.slot.shard);
    loop {
        match slot_loop(&a, &security, &mut local, &mut backoff)
            .instrument(span.clone())
            .await
        {
            Ok(()) => {
                tracing::info!(job = %a.slot.job_id, task = a.task.name(), shard = a.slot.shard, "job done");
                return;
            }
            Err(e) => {
                tracing::warn!(job = %a.slot.job_id, task = a.task.name(), error = %e, "slot interrupted; retrying");
                backoff.wait().await;
            }
        }
    }
}

#[derive(Default)]
struct SlotState {
    worker: Option<(TaskWorker, i64)>,
    policy: Option<(u64, Policy)>,
}

async fn read_chunks(
    mut stream: tonic::Streaming<v1::DataChunk>,
    field: &'static str,
    limit: usize,
) -> Result<(u64, Vec<u8>), ActorError> {
    let (first, bytes) = receive(&mut stream, field, limit)
        .await
        .map_err(|e| match e {
            ReceiveError::Rpc(status) => ActorError::Rpc { rpc: field, status },
            ReceiveError::Wire(w) => ActorError::Wire(w),
        })?;
    Ok((first.version, bytes))
}

/// Largest weights file or worker state an actor accepts (1 GiB).
const PAYLOAD_LIMIT: usize = 1 << 30;

async fn slot_loop(
    a: &SlotAssignment,
    security: &ClientSecurity,
    local: &mut SlotState,
    backoff: &mut Backoff,
) -> Result<(), ActorError> {
    let mut learner = LearnerClient::new(channel(&a.learner_address, security)?);
    let slot = a.slot.to_wire();
    let config = worker_config(a);
    loop {
        let collected = local.worker.as_ref().map_or(-1, |(_, c)| *c);
        let work = learner
            .next_work(v1::NextWorkRequest {
                slot: Some(slot.clone()),
                collected,
            })
            .await
            .map_err(rpc("NextWork"))?
            .into_inner();
        backoff.reset();
        match v1::WorkKind::try_from(work.kind) {
            Ok(v1::WorkKind::Done) => return Ok(()),
            Ok(v1::WorkKind::Collect) => {}
            _ => continue,
        }
        let span = tracing::info_span!("iteration", iteration = work.iteration);
        collect_iteration(a, &mut learner, local, &work, &config)
            .instrument(span)
            .await?;
    }
}

/// One iteration of a slot: restore if told, adopt merged statistics, pull
/// the weights if not held, collect, push.
async fn collect_iteration(
    a: &SlotAssignment,
    learner: &mut LearnerClient<AuthChannel>,
    local: &mut SlotState,
    work: &v1::NextWorkResponse,
    config: &WorkerConfig,
) -> Result<(), ActorError> {
    let slot = a.slot.to_wire();
    let task_name = a.task.name();
    {
        if work.restore || local.worker.is_none() {
            let stream = learner
                .fetch_worker_state(v1::WorkerStateRequest {
                    slot: Some(slot.clone()),
                })
                .await
                .map_err(rpc("FetchWorkerState"))?
                .into_inner();
            let (count, bytes) = read_chunks(stream, "FetchWorkerState", PAYLOAD_LIMIT).await?;
            let cfg = config.clone();
            let worker = tokio::task::spawn_blocking(move || {
                let f = TensorFile::from_bytes(&bytes, Path::new("worker_state"))?;
                TaskWorker::restore(cfg, &f, Path::new("worker_state"))
            })
            .await
            .map_err(|e| WireError::new("worker_state", e.to_string()))??;
            tracing::info!(collected = count, "worker state restored from the learner");
            local.worker = Some((worker, count as i64));
        }
        let (mut worker, _) = local
            .worker
            .take()
            .ok_or_else(|| WireError::new("worker_state", "missing"))?;
        if !work.merged_stats.is_empty() {
            let f = TensorFile::from_bytes(&work.merged_stats, Path::new("merged_stats"))?;
            worker.adopt_stats_snapshot(&f, Path::new("merged_stats"))?;
        }
        let have = local.policy.as_ref().map(|(v, _)| *v);
        if have != Some(work.version) {
            let t = std::time::Instant::now();
            let stream = learner
                .pull_weights(v1::PullWeightsRequest {
                    job_id: a.slot.job_id.clone(),
                    version: work.version,
                })
                .await
                .map_err(rpc("PullWeights"))?
                .into_inner();
            let (_, bytes) = read_chunks(stream, "PullWeights", PAYLOAD_LIMIT).await?;
            let f = TensorFile::from_bytes(&bytes, Path::new("weights"))?;
            let policy = match local.policy.take() {
                Some((_, p)) => p,
                None => Policy::new(a.policy.clone(), 0, &candle_core::Device::Cpu)?,
            };
            policy.load_tensor_file(&f, Path::new("weights"))?;
            metrics::histogram!("preco_actor_weight_pull_seconds")
                .record(t.elapsed().as_secs_f64());
            local.policy = Some((work.version, policy));
        }
        let (version, policy) = local
            .policy
            .take()
            .ok_or_else(|| WireError::new("weights", "missing"))?;
        let (seed, iteration, horizon) = (a.seed, work.iteration as usize, a.horizon);
        let stream_id = rollout_stream(a.slot.task_index, a.slot.shard);
        let t = std::time::Instant::now();
        let (worker, policy, result) = tokio::task::spawn_blocking(move || {
            let mut rng = stream(seed, iteration, stream_id);
            let r = worker
                .collect(&policy, version, iteration, horizon, &mut rng)
                .and_then(|b| Ok((b, worker.state_bytes()?)));
            (worker, policy, r)
        })
        .await
        .map_err(|e| WireError::new("collect", e.to_string()))?;
        let seconds = t.elapsed().as_secs_f64();
        local.policy = Some((version, policy));
        let (batch, state) = match result {
            Ok(x) => x,
            Err(e) => {
                local.worker = None;
                return Err(e.into());
            }
        };
        metrics::counter!("preco_actor_env_steps_total", "task" => task_name)
            .increment(batch.len() as u64);
        metrics::gauge!("preco_actor_env_steps_per_second", "task" => task_name)
            .set(batch.len() as f64 / seconds.max(1e-9));
        local.worker = Some((worker, iteration as i64 + 1));
        let upload = v1::BatchUpload {
            batch: Some(trajectory_to_wire(&batch)),
            worker_state: state,
        }
        .encode_to_vec();
        let header = v1::BatchHeader {
            slot: Some(slot.clone()),
            iteration: work.iteration,
            version,
            total_size: upload.len() as u64,
        };
        let chunks: Vec<v1::BatchChunk> = split(&upload)
            .into_iter()
            .enumerate()
            .map(|(i, (_, data))| v1::BatchChunk {
                header: (i == 0).then(|| header.clone()),
                data: data.to_vec(),
            })
            .collect();
        let r = learner
            .push_batch(tokio_stream::iter(chunks))
            .await
            .map_err(rpc("PushBatch"))?
            .into_inner();
        tracing::debug!(accepted = r.accepted, reason = %r.reason, seconds, "batch pushed");
    }
    Ok(())
}
