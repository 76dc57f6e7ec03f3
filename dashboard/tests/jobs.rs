//! The dashboard's `/jobs` page over a real coordinator service on port 0:
//! jobs submitted through the job API show with their state and tasks, and
//! an unreachable coordinator is a 502 naming it.

use preco_coordinator::core::{CoordinatorCore, CoordinatorOptions, JobLimits};
use preco_coordinator::service::CoordinatorService;
use preco_coordinator::store::{JobKind, JobStore};
use preco_coordinator::wire::spec_to_wire;
use preco_coordinator::RunSpec;
use preco_dashboard::jobs::CoordinatorAddress;
use preco_dashboard::{router, serve, DashboardConfig};
use preco_net::client::ClientSecurity;
use preco_proto::v1;
use preco_proto::v1::cluster_client::ClusterClient;
use preco_proto::v1::cluster_server::ClusterServer;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use preco_proto::v1::coordinator_server::CoordinatorServer;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

fn temp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!(
        "preco-dashboard-jobs-{name}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// The coordinator's services over the job store in `dir`.
fn services(dir: &std::path::Path) -> CoordinatorService {
    let store = JobStore::open(&dir.join("jobs.redb")).unwrap();
    let core = CoordinatorCore::new(
        store,
        CoordinatorOptions {
            lease: Duration::from_secs(60),
            artifacts: dir.join("artifacts"),
            limits: JobLimits::default(),
        },
    );
    CoordinatorService::new(core)
}

/// A coordinator's job API over the job store in `dir`.
fn job_api(dir: &std::path::Path) -> CoordinatorServer<CoordinatorService> {
    CoordinatorServer::new(services(dir))
}

/// A coordinator's job API and cluster API on a port-0 loopback socket.
async fn coordinator(dir: &std::path::Path) -> SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let service = services(dir);
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(CoordinatorServer::new(service.clone()))
            .add_service(ClusterServer::new(service))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    addr
}

async fn dashboard(root: PathBuf, coordinator: Option<String>) -> SocketAddr {
    let mut config = DashboardConfig::new(root);
    config.coordinator = coordinator.map(|address| CoordinatorAddress {
        address,
        security: ClientSecurity::default(),
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(serve(
        listener,
        router(config).unwrap(),
        std::future::pending(),
    ));
    addr
}

async fn get(addr: SocketAddr, target: &str) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("GET {target} HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let text = String::from_utf8_lossy(&raw).to_string();
    let status = text.split(' ').nth(1).unwrap().parse().unwrap();
    let body = text
        .split("\r\n\r\n")
        .nth(1)
        .unwrap_or_default()
        .to_string();
    (status, body)
}

/// Submits a pretraining job on Walker-v0 and Carrier-v0 through the job
/// API.
async fn submit_walker_and_carrier(addr: SocketAddr, iterations: usize) -> v1::Job {
    let mut client = CoordinatorClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let spec = RunSpec {
        tasks: vec!["Walker-v0".into(), "Carrier-v0".into()],
        iterations: Some(iterations),
        ..RunSpec::default()
    };
    client
        .submit_job(v1::SubmitJobRequest {
            spec: Some(spec_to_wire(JobKind::Pretrain, &spec, None)),
        })
        .await
        .unwrap()
        .into_inner()
}

#[tokio::test]
async fn the_jobs_page_lists_the_coordinators_jobs_with_their_state_and_tasks() {
    let dir = temp("list");
    let addr = coordinator(&dir).await;
    let job = submit_walker_and_carrier(addr, 7).await;
    let runs = dir.join("runs");
    std::fs::create_dir_all(&runs).unwrap();
    let web = dashboard(runs, Some(addr.to_string())).await;
    let (status, page) = get(web, "/").await;
    assert_eq!(status, 200);
    assert!(page.contains("<a href=\"jobs\">Cluster jobs</a>"), "{page}");
    let (status, page) = get(web, "/jobs").await;
    assert_eq!(status, 200, "{page}");
    assert!(page.contains("1 jobs at"), "{page}");
    assert!(
        page.contains(&format!(
            "<tr><td><a href=\"job?id={0}\"><code>{0}</code></a></td><td>pretrain</td><td>queued</td>",
            job.job_id
        )),
        "{page}"
    );
    assert!(page.contains("<td>Walker-v0, Carrier-v0</td>"), "{page}");
    std::fs::remove_dir_all(dir).ok();
}

#[tokio::test]
async fn a_running_jobs_page_draws_the_curves_its_learner_reported() {
    let dir = temp("history");
    let addr = coordinator(&dir).await;
    let job = submit_walker_and_carrier(addr, 600).await;
    // A learner takes the job and reports 300 iterations, more than one
    // page of history, with an evaluation every 10.
    let mut cluster = ClusterClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let given = cluster
        .learner_heartbeat(v1::LearnerHeartbeatRequest {
            learner_id: "learner-1".into(),
            address: "127.0.0.1:1".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(given.job.map(|j| j.job_id), Some(job.job_id.clone()));
    let metric = |name: &str, value: f64| v1::Metric {
        name: name.into(),
        value,
    };
    for i in 0..300u32 {
        let x = f64::from(i);
        let mut metrics = vec![
            metric("timesteps", 4096.0 * (x + 1.0)),
            metric("train_score", x / 100.0),
            metric("design_entropy", 40.0 - x / 10.0),
        ];
        let evaluation = (i % 10 == 9).then(|| {
            metrics.push(metric("eval_score", x / 50.0));
            metrics.push(metric("eval/Walker-v0", x / 40.0));
            metrics.push(metric("eval/Carrier-v0", x / 60.0));
            v1::EvaluationResult {
                iteration: i,
                mean_return: x / 50.0,
                tasks: ["Walker-v0", "Carrier-v0"]
                    .iter()
                    .zip([x / 40.0, x / 60.0])
                    .map(|(t, r)| v1::TaskReturn {
                        task: t.to_string(),
                        total_return: r,
                        ..Default::default()
                    })
                    .collect(),
            }
        });
        cluster
            .report_progress(v1::ProgressReport {
                job_id: job.job_id.clone(),
                learner_id: "learner-1".into(),
                metrics: Some(v1::IterationMetrics {
                    iteration: i,
                    metrics,
                }),
                evaluation,
            })
            .await
            .unwrap();
    }
    let runs = dir.join("runs");
    std::fs::create_dir_all(&runs).unwrap();
    let web = dashboard(runs, Some(addr.to_string())).await;
    let (status, page) = get(web, &format!("/job?id={}", job.job_id)).await;
    assert_eq!(status, 200, "{page}");
    assert!(
        page.contains("pretrain job, running; 300 of 600 iterations"),
        "{page}"
    );
    assert!(page.contains("300 iterations reported"), "{page}");
    for curve in [
        "evaluation (argmax body, mean actions)",
        "training (sampled)",
        "evaluation on Walker-v0",
        "evaluation on Carrier-v0",
        "design entropy (nats)",
    ] {
        assert!(page.contains(curve), "no {curve:?} in {page}");
    }
    // The x axis runs to the last reported iteration's steps, on every page.
    assert!(page.contains(">1228800</text>"), "{page}");
    assert!(page.contains("Iteration 299, mean return 5.980."), "{page}");
    assert!(
        page.contains("<tr><td>Walker-v0</td><td>7.475</td></tr>"),
        "{page}"
    );
    let (status, body) = get(web, "/job?id=job-424242").await;
    assert_eq!(status, 404, "{body}");
    assert!(body.contains("job-424242"), "{body}");
    let (status, body) = get(web, "/job").await;
    assert_eq!(status, 400, "{body}");
    std::fs::remove_dir_all(dir).ok();
}

#[tokio::test]
async fn an_unreachable_coordinator_is_a_bad_gateway_naming_it_and_no_coordinator_is_not_found() {
    let dir = temp("down");
    // A port that was just free: nothing listens there.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let web = dashboard(dir.clone(), Some(closed.to_string())).await;
    let (status, body) = get(web, "/jobs").await;
    assert_eq!(status, 502, "{body}");
    assert!(body.contains(&format!("coordinator {closed}")), "{body}");
    let web = dashboard(dir.clone(), None).await;
    let (status, body) = get(web, "/jobs").await;
    assert_eq!(status, 404, "{body}");
    assert!(body.contains("--coordinator"), "{body}");
    let (_, page) = get(web, "/").await;
    assert!(!page.contains("Cluster jobs"), "{page}");
    std::fs::remove_dir_all(dir).ok();
}

#[tokio::test]
async fn reloading_the_jobs_page_reuses_one_connection_and_reconnects_after_the_coordinator_restarts(
) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    use tokio_stream::StreamExt;

    let dir = temp("pooled");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    // Serves the job API on `listener`, counting the connections it accepts,
    // until `stop` fires.
    let serve_counted = |listener: tokio::net::TcpListener,
                         accepted: Arc<AtomicUsize>,
                         stop: tokio::sync::oneshot::Receiver<()>| {
        let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).map(move |c| {
            accepted.fetch_add(1, Ordering::SeqCst);
            c
        });
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(job_api(&dir))
                .serve_with_incoming_shutdown(incoming, async {
                    stop.await.ok();
                }),
        )
    };
    let accepted = Arc::new(AtomicUsize::new(0));
    let (stop, stopped) = tokio::sync::oneshot::channel();
    let server = serve_counted(listener, accepted.clone(), stopped);
    let runs = dir.join("runs");
    std::fs::create_dir_all(&runs).unwrap();
    let web = dashboard(runs, Some(addr.to_string())).await;
    for _ in 0..3 {
        let (status, page) = get(web, "/jobs").await;
        assert_eq!(status, 200, "{page}");
        assert!(page.contains("0 jobs at"), "{page}");
    }
    assert_eq!(
        accepted.load(Ordering::SeqCst),
        1,
        "three reloads, one connection"
    );

    // The coordinator goes away (its store closes with it) and comes back
    // on the same port: the next reloads list its jobs again.
    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(20), server)
        .await
        .expect("the coordinator stops though the dashboard's channel is open")
        .unwrap()
        .unwrap();
    let (status, body) = get(web, "/jobs").await;
    assert_eq!(status, 502, "{body}");
    let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
    let again = Arc::new(AtomicUsize::new(0));
    let (_stop, stopped) = tokio::sync::oneshot::channel();
    let _server = serve_counted(listener, again.clone(), stopped);
    let (status, page) = get(web, "/jobs").await;
    assert_eq!(status, 200, "{page}");
    assert!(page.contains("0 jobs at"), "{page}");
    assert_eq!(again.load(Ordering::SeqCst), 1);
    std::fs::remove_dir_all(dir).ok();
}
