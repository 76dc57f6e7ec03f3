//! Malformed, oversized, NaN-carrying, wrong-version and unknown-job
//! messages get a clear status naming the field, and the services keep
//! serving.

use preco_policy::store::TensorFile;
use preco_policy::PolicyConfig;
use preco_proto::v1;
use preco_proto::v1::cluster_client::ClusterClient;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use preco_proto::v1::learner_client::LearnerClient;
use preco_system_tests::{scratch, start_coordinator, Proc};
use prost::Message;
use std::path::Path;
use std::time::Duration;
use tonic::Code;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime")
}

async fn channel(addr: &str) -> tonic::transport::Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("address")
        .connect()
        .await
        .expect("connect")
}

fn expect_status<T: std::fmt::Debug>(r: Result<T, tonic::Status>, code: Code, field: &str) {
    match r {
        Ok(v) => panic!("expected {code:?} naming {field}, got {v:?}"),
        Err(s) => {
            assert_eq!(s.code(), code, "{}", s.message());
            assert!(
                s.message().contains(field),
                "{:?} does not name {field}",
                s.message()
            );
        }
    }
}

/// Pushes one upload in a single chunk.
async fn push(
    learner: &mut LearnerClient<tonic::transport::Channel>,
    (header, bytes): (v1::BatchHeader, Vec<u8>),
) -> Result<tonic::Response<v1::PushBatchResponse>, tonic::Status> {
    learner
        .push_batch(tokio_stream::iter(chunks(header, bytes)))
        .await
}

fn chunks(header: v1::BatchHeader, data: Vec<u8>) -> Vec<v1::BatchChunk> {
    vec![v1::BatchChunk {
        header: Some(header),
        data,
    }]
}

#[test]
fn bad_messages_get_a_status_naming_the_field_and_the_services_keep_serving() {
    let dir = scratch("bad-messages");
    let coordinator = start_coordinator(&dir, "127.0.0.1:0", 1000);
    let caddr = coordinator.addr().to_string();
    let data = dir.join("learner").display().to_string();
    let learner = Proc::start(
        &dir,
        "learner",
        &[
            "learner",
            "--coordinator",
            &caddr,
            "--listen",
            "127.0.0.1:0",
            "--data",
            &data,
            "--learner-id",
            "learner-bad",
        ],
        true,
    );
    let laddr = learner.addr().to_string();
    runtime().block_on(async move {
        let mut jobs = CoordinatorClient::new(channel(&caddr).await);
        let mut learner = LearnerClient::new(channel(&laddr).await);

        // The job API: unknown task, unknown job, bad artifact name, no spec.
        let spec = |tasks: Vec<&str>| v1::JobSpec {
            kind: v1::JobKind::Pretrain as i32,
            tasks: tasks.into_iter().map(String::from).collect(),
            iterations: Some(2),
            steps_per_task: Some(64),
            envs_per_task: Some(2),
            layers: Some(1),
            d_model: Some(16),
            d_ff: Some(32),
            ..Default::default()
        };
        expect_status(
            jobs.submit_job(v1::SubmitJobRequest {
                spec: Some(spec(vec!["Flyer-v9"])),
            })
            .await,
            Code::InvalidArgument,
            "spec.tasks[0]",
        );
        expect_status(
            jobs.submit_job(v1::SubmitJobRequest { spec: None }).await,
            Code::InvalidArgument,
            "spec",
        );
        let mut zero = spec(vec!["Walker-v0"]);
        zero.envs_per_task = Some(0);
        expect_status(
            jobs.submit_job(v1::SubmitJobRequest { spec: Some(zero) })
                .await,
            Code::InvalidArgument,
            "spec.envs_per_task",
        );
        let mut huge = spec(vec!["Walker-v0"]);
        huge.iterations = Some(10_000_000);
        expect_status(
            jobs.submit_job(v1::SubmitJobRequest { spec: Some(huge) })
                .await,
            Code::InvalidArgument,
            "spec.iterations",
        );
        expect_status(
            jobs.get_job(v1::GetJobRequest {
                job_id: "job-424242".into(),
            })
            .await,
            Code::NotFound,
            "job_id",
        );

        // A job with no actors: the learner opens iteration 0 and waits.
        let job = jobs
            .submit_job(v1::SubmitJobRequest {
                spec: Some(spec(vec!["Walker-v0"])),
            })
            .await
            .expect("submit")
            .into_inner();
        expect_status(
            jobs.fetch_artifact(v1::FetchArtifactRequest {
                job_id: job.job_id.clone(),
                name: "../../etc/passwd".into(),
            })
            .await,
            Code::InvalidArgument,
            "name",
        );
        let slot = v1::Slot {
            job_id: job.job_id.clone(),
            task_index: 0,
            shard: 0,
        };
        let mut work = None;
        for _ in 0..100 {
            if let Ok(r) = learner
                .next_work(v1::NextWorkRequest {
                    slot: Some(slot.clone()),
                    collected: -1,
                })
                .await
            {
                let r = r.into_inner();
                if r.kind == v1::WorkKind::Collect as i32 {
                    work = Some(r);
                    break;
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let work = work.expect("the learner never opened collection");

        // Progress reports: stale (another learner), oversized or malformed;
        // none of them reaches the job's history.
        let mut cluster = ClusterClient::new(channel(&caddr).await);
        let report = |learner: &str, metrics: Vec<v1::Metric>| v1::ProgressReport {
            job_id: job.job_id.clone(),
            learner_id: learner.into(),
            metrics: Some(v1::IterationMetrics {
                iteration: 0,
                metrics,
            }),
            evaluation: None,
        };
        let metric = |name: String| v1::Metric { name, value: 1.0 };
        expect_status(
            cluster
                .report_progress(report("learner-gone", vec![metric("timesteps".into())]))
                .await,
            Code::FailedPrecondition,
            "learner-gone",
        );
        let flood: Vec<v1::Metric> = (0..600).map(|i| metric(format!("m{i}"))).collect();
        expect_status(
            cluster.report_progress(report("learner-bad", flood)).await,
            Code::InvalidArgument,
            "metrics.metrics",
        );
        expect_status(
            cluster
                .report_progress(report("learner-bad", vec![metric("x".repeat(4096))]))
                .await,
            Code::InvalidArgument,
            "metrics.metrics[0].name",
        );
        let history = jobs
            .get_job_history(v1::GetJobHistoryRequest {
                job_id: job.job_id.clone(),
                from_iteration: 0,
            })
            .await
            .expect("history")
            .into_inner();
        assert!(history.iterations.is_empty(), "{history:?}");
        expect_status(
            jobs.get_job_history(v1::GetJobHistoryRequest {
                job_id: "job-424242".into(),
                from_iteration: 0,
            })
            .await,
            Code::NotFound,
            "job_id",
        );

        // Unknown job and unknown slot.
        expect_status(
            learner
                .next_work(v1::NextWorkRequest {
                    slot: Some(v1::Slot {
                        job_id: "job-777".into(),
                        ..slot.clone()
                    }),
                    collected: -1,
                })
                .await,
            Code::NotFound,
            "job_id",
        );
        expect_status(
            learner
                .next_work(v1::NextWorkRequest {
                    slot: Some(v1::Slot {
                        task_index: 5,
                        ..slot.clone()
                    }),
                    collected: -1,
                })
                .await,
            Code::InvalidArgument,
            "slot",
        );
        expect_status(
            learner
                .pull_weights(v1::PullWeightsRequest {
                    job_id: job.job_id.clone(),
                    version: 99,
                })
                .await,
            Code::FailedPrecondition,
            "version",
        );

        // The shapes the learner expects, from the weights it serves.
        let mut stream = learner
            .pull_weights(v1::PullWeightsRequest {
                job_id: job.job_id.clone(),
                version: work.version,
            })
            .await
            .expect("weights")
            .into_inner();
        let mut weights = Vec::new();
        while let Some(c) = stream.message().await.expect("chunk") {
            weights.extend_from_slice(&c.data);
        }
        let f = TensorFile::from_bytes(&weights, Path::new("weights")).expect("weights file");
        let pc: PolicyConfig =
            serde_json::from_str(f.meta("config", Path::new("w")).expect("config"))
                .expect("config JSON");
        let (envs, horizon) = (2usize, 32usize);
        let rows = envs * horizon;
        let n = pc.n_cells;
        let good = v1::Trajectory {
            task: "Walker-v0".into(),
            shard: 0,
            policy_version: work.version,
            n_envs: envs as u32,
            horizon: horizon as u32,
            n_cells: n as u32,
            token_dim: pc.token_dim as u32,
            other_dim: pc.other_dim as u32,
            design: vec![false; rows],
            tokens: vec![0.0; rows * n * pc.token_dim],
            other: vec![0.0; rows * pc.other_dim],
            pad: vec![0; rows * n],
            act_mask: vec![0; rows * n],
            actions: vec![1.0; rows * n],
            log_probs: vec![0.0; rows],
            values: vec![0.0; rows],
            rewards: vec![0.0; rows],
            masks: vec![1.0; rows],
            timeouts: vec![1.0; rows],
            last_values: vec![0.0; envs],
            episodes: vec![],
            report: Some(v1::ActorReport::default()),
        };
        let state = TensorFile::default().to_bytes().expect("state");
        let upload = |t: v1::Trajectory| {
            v1::BatchUpload {
                batch: Some(t),
                worker_state: state.clone(),
            }
            .encode_to_vec()
        };
        let header = |version: u64, size: usize| v1::BatchHeader {
            slot: Some(slot.clone()),
            iteration: work.iteration,
            version,
            total_size: size as u64,
        };
        // A whole upload of trajectory `t` under a header for `version`.
        let batch = |version: u64, t: v1::Trajectory| {
            let bytes = upload(t);
            (header(version, bytes.len()), bytes)
        };

        // No header.
        expect_status(
            learner
                .push_batch(tokio_stream::iter(vec![v1::BatchChunk {
                    header: None,
                    data: vec![1, 2, 3],
                }]))
                .await,
            Code::InvalidArgument,
            "header",
        );
        // Oversized announcement.
        expect_status(
            learner
                .push_batch(tokio_stream::iter(chunks(
                    header(work.version, 1 << 40),
                    vec![],
                )))
                .await,
            Code::ResourceExhausted,
            "total_size",
        );
        // Not a message at all.
        let junk = vec![0xff; 64];
        expect_status(
            learner
                .push_batch(tokio_stream::iter(chunks(
                    header(work.version, junk.len()),
                    junk,
                )))
                .await,
            Code::InvalidArgument,
            "BatchUpload",
        );
        // A NaN reward.
        let mut nan = good.clone();
        nan.rewards[5] = f32::NAN;
        expect_status(
            push(&mut learner, batch(work.version, nan)).await,
            Code::InvalidArgument,
            "batch.rewards[5]",
        );
        // A wrong length.
        let mut short = good.clone();
        short.values.pop();
        expect_status(
            push(&mut learner, batch(work.version, short)).await,
            Code::InvalidArgument,
            "batch.values",
        );
        // A version from the future.
        let mut future = good.clone();
        future.policy_version = work.version + 7;
        expect_status(
            push(&mut learner, batch(work.version + 7, future)).await,
            Code::FailedPrecondition,
            "header.version",
        );
        // The right header, a batch collected with other weights.
        let mut other = good.clone();
        other.policy_version = work.version + 1;
        expect_status(
            push(&mut learner, batch(work.version, other)).await,
            Code::FailedPrecondition,
            "batch.policy_version",
        );

        // Both services still answer, and the job still waits for its batch.
        for addr in [&caddr, &laddr] {
            let mut h = tonic_health::pb::health_client::HealthClient::new(channel(addr).await);
            let r = h
                .check(tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .expect("health")
                .into_inner();
            assert_eq!(
                r.status,
                tonic_health::pb::health_check_response::ServingStatus::Serving as i32
            );
        }
        let r = learner
            .next_work(v1::NextWorkRequest {
                slot: Some(slot.clone()),
                collected: -1,
            })
            .await
            .expect("next work")
            .into_inner();
        assert_eq!(r.kind, v1::WorkKind::Collect as i32);
        let shown = jobs
            .get_job(v1::GetJobRequest {
                job_id: job.job_id.clone(),
            })
            .await
            .expect("job")
            .into_inner();
        assert_eq!(shown.state, v1::JobState::Running as i32);
    });
    drop(learner);
    drop(coordinator);
}
