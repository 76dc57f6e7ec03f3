//! The cluster's processes: `preco coordinator`, `preco learner`,
//! `preco actor`, `preco cluster` (all of them on loopback as child
//! processes) and `preco healthcheck`.

use crate::serve::{bind, endpoint, metrics, shutdown_signal, standard_services};
use anyhow::{bail, Context, Result};
use clap::Args;
use preco_coordinator::core::{CoordinatorCore, CoordinatorOptions, JobLimits};
use preco_coordinator::learner_node::{run_learner_node, LearnerNodeOptions};
use preco_coordinator::service::CoordinatorService;
use preco_coordinator::store::JobStore;
use preco_learner::LearnerService;
use preco_proto::v1::cluster_server::ClusterServer;
use preco_proto::v1::coordinator_server::CoordinatorServer;
use preco_proto::v1::learner_server::LearnerServer;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// `preco coordinator` options.
#[derive(Args, Debug)]
pub struct CoordinatorArgs {
    /// Address to serve the job API and the cluster protocol on.
    #[arg(long, env = "PRECO_LISTEN", default_value = "127.0.0.1:50051")]
    listen: String,
    /// The job store file (redb).
    #[arg(
        long,
        env = "PRECO_STORE",
        default_value = "preco-coordinator/jobs.redb"
    )]
    store: PathBuf,
    /// Folder for job artifacts (default: `artifacts/` beside the store).
    #[arg(long, env = "PRECO_ARTIFACTS")]
    artifacts: Option<PathBuf>,
    /// Lease of actors and learners, in milliseconds.
    #[arg(long, env = "PRECO_LEASE_MS", default_value_t = 3000)]
    lease_ms: u64,
    /// Prometheus metrics address (`/metrics`).
    #[arg(long, env = "PRECO_METRICS")]
    metrics: Option<String>,
}

/// Waits for a server to finish its in-flight rpcs after the shutdown
/// signal, at most 5 s (watch streams and idle client connections would
/// hold a graceful shutdown open forever).
async fn drain(
    server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    role: &str,
) -> Result<()> {
    match tokio::time::timeout(Duration::from_secs(5), server).await {
        Ok(joined) => joined
            .context("server task")?
            .with_context(|| format!("{role} server")),
        Err(_) => {
            tracing::warn!(role, "open streams after 5 s; stopping anyway");
            Ok(())
        }
    }
}

/// The span of one rpc; handlers record the job and iteration they serve.
fn rpc_span<B>(request: &tonic::codegen::http::Request<B>) -> tracing::Span {
    tracing::info_span!(
        "rpc",
        path = %request.uri().path(),
        job = tracing::field::Empty,
        iteration = tracing::field::Empty,
    )
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

pub fn coordinator(a: CoordinatorArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        metrics(a.metrics.as_deref())?;
        let store = JobStore::open(&a.store)?;
        let artifacts = a.artifacts.clone().unwrap_or_else(|| {
            a.store
                .parent()
                .map_or_else(|| PathBuf::from("artifacts"), |p| p.join("artifacts"))
        });
        let core = CoordinatorCore::new(
            store,
            CoordinatorOptions {
                lease: Duration::from_millis(a.lease_ms.max(100)),
                artifacts,
                limits: JobLimits::default(),
            },
        );
        let tick = core.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(250)).await;
                let c = tick.clone();
                let _ = tokio::task::spawn_blocking(move || c.schedule()).await;
            }
        });
        let service = CoordinatorService::new(core);
        let (_reporter, health, reflection) =
            standard_services(&["preco.v1.Coordinator", "preco.v1.Cluster"]).await?;
        let (incoming, _) = bind(&a.listen, "coordinator").await?;
        let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .trace_fn(rpc_span)
                .add_service(health)
                .add_service(reflection)
                .add_service(CoordinatorServer::new(service.clone()))
                .add_service(ClusterServer::new(service))
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = stop_rx.changed().await;
                }),
        );
        shutdown_signal().await;
        let _ = stop_tx.send(true);
        drain(server, "coordinator").await?;
        tracing::info!("coordinator stopped");
        Ok(ExitCode::SUCCESS)
    })
}

/// `preco learner` options.
#[derive(Args, Debug)]
pub struct LearnerArgs {
    /// The coordinator's address.
    #[arg(long, env = "PRECO_COORDINATOR", default_value = "127.0.0.1:50051")]
    coordinator: String,
    /// Address to serve the Learner service on.
    #[arg(long, env = "PRECO_LISTEN", default_value = "127.0.0.1:50052")]
    listen: String,
    /// Address actors reach this learner at (default: the bound address).
    #[arg(long, env = "PRECO_ADVERTISE")]
    advertise: Option<String>,
    /// Data folder (checkpoints and outputs of each job).
    #[arg(long, env = "PRECO_DATA", default_value = "preco-learner")]
    data: PathBuf,
    /// This learner's id (default: kept in the data folder, made once).
    #[arg(long, env = "PRECO_LEARNER_ID")]
    learner_id: Option<String>,
    /// Prometheus metrics address (`/metrics`).
    #[arg(long, env = "PRECO_METRICS")]
    metrics: Option<String>,
}

/// An id kept in `dir/name`, made once from the host name and process.
fn stable_id(dir: &std::path::Path, prefix: &str) -> Result<String> {
    let path = dir.join("node-id");
    if let Ok(id) = std::fs::read_to_string(&path) {
        let id = id.trim().to_string();
        if !id.is_empty() {
            return Ok(id);
        }
    }
    let id = format!("{prefix}-{}-{}", hostname(), std::process::id());
    preco_fsio::write_atomic_creating_dirs(&path, id.as_bytes())?;
    Ok(id)
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "host".into())
}

pub fn learner(a: LearnerArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        metrics(a.metrics.as_deref())?;
        std::fs::create_dir_all(&a.data)
            .with_context(|| format!("--data {}: cannot create", a.data.display()))?;
        let learner_id = match a.learner_id {
            Some(id) => id,
            None => stable_id(&a.data, "learner")?,
        };
        let service = LearnerService::new();
        let (_reporter, health, reflection) = standard_services(&["preco.v1.Learner"]).await?;
        let (incoming, local) = bind(&a.listen, "learner").await?;
        let advertise = endpoint(&a.advertise.unwrap_or_else(|| local.to_string()));
        let server = tonic::transport::Server::builder()
            .trace_fn(rpc_span)
            .add_service(health)
            .add_service(reflection)
            .add_service(LearnerServer::new(service.clone()));
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let mut server_stop = stop_rx.clone();
        let server = tokio::spawn(async move {
            server
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = server_stop.changed().await;
                })
                .await
        });
        let channel = preco_actor::service::channel(&endpoint(&a.coordinator), None)?;
        let options = LearnerNodeOptions {
            learner_id,
            advertise,
            data: a.data.clone(),
        };
        let mut node_stop = stop_rx;
        let node = tokio::spawn(run_learner_node(options, channel, service, async move {
            let _ = node_stop.changed().await;
        }));
        shutdown_signal().await;
        let _ = stop_tx.send(true);
        node.await.context("learner loop")??;
        drain(server, "learner").await?;
        tracing::info!("learner stopped");
        Ok(ExitCode::SUCCESS)
    })
}

/// `preco actor` options.
#[derive(Args, Debug)]
pub struct ActorArgs {
    /// The coordinator's address.
    #[arg(long, env = "PRECO_COORDINATOR", default_value = "127.0.0.1:50051")]
    coordinator: String,
    /// This actor's id (default: host name and process id).
    #[arg(long, env = "PRECO_ACTOR_ID")]
    actor_id: Option<String>,
    /// Prometheus metrics address (`/metrics`).
    #[arg(long, env = "PRECO_METRICS")]
    metrics: Option<String>,
}

pub fn actor(a: ActorArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        metrics(a.metrics.as_deref())?;
        let options = preco_actor::service::ActorOptions {
            coordinator: endpoint(&a.coordinator),
            actor_id: a
                .actor_id
                .unwrap_or_else(|| format!("actor-{}-{}", hostname(), std::process::id())),
            cores: rayon::current_num_threads() as u32,
            tls: None,
        };
        preco_actor::service::run_actor(options, shutdown_signal()).await?;
        Ok(ExitCode::SUCCESS)
    })
}

/// `preco healthcheck` options.
#[derive(Args, Debug)]
pub struct HealthArgs {
    /// The server's address.
    addr: String,
    /// Service name to check (default: the whole server).
    #[arg(long, default_value = "")]
    service: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 3)]
    timeout: u64,
}

pub fn healthcheck(a: HealthArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        let channel = tonic::transport::Endpoint::from_shared(endpoint(&a.addr))
            .with_context(|| format!("{}: not an address", a.addr))?
            .connect_timeout(Duration::from_secs(a.timeout))
            .timeout(Duration::from_secs(a.timeout))
            .connect()
            .await
            .with_context(|| format!("{}: cannot connect", a.addr))?;
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = client
            .check(tonic_health::pb::HealthCheckRequest {
                service: a.service.clone(),
            })
            .await
            .with_context(|| format!("{}: health check failed", a.addr))?
            .into_inner();
        let serving =
            r.status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
        println!(
            "{}: {}",
            a.addr,
            if serving { "SERVING" } else { "NOT_SERVING" }
        );
        Ok(if serving {
            ExitCode::SUCCESS
        } else {
            ExitCode::from(1)
        })
    })
}

/// `preco cluster` options.
#[derive(Args, Debug)]
pub struct ClusterArgs {
    /// Actor processes.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Folder for the store, the learner's data and the logs.
    #[arg(long, default_value = "preco-cluster")]
    dir: PathBuf,
    /// The coordinator's job port on loopback.
    #[arg(long, default_value_t = 50051)]
    port: u16,
    /// Lease in milliseconds.
    #[arg(long, default_value_t = 3000)]
    lease_ms: u64,
}

pub fn cluster(a: ClusterArgs) -> Result<ExitCode> {
    if a.actors == 0 {
        bail!("--actors 0: a cluster needs at least one actor");
    }
    let exe = std::env::current_exe().context("locating the preco binary")?;
    std::fs::create_dir_all(a.dir.join("logs"))?;
    let log = |name: &str| -> Result<std::fs::File> {
        let path = a.dir.join("logs").join(format!("{name}.log"));
        std::fs::File::create(&path).with_context(|| format!("{}: cannot create", path.display()))
    };
    let coordinator_addr = format!("127.0.0.1:{}", a.port);
    let spawn = |name: &str, args: Vec<String>| -> Result<std::process::Child> {
        let err = log(name)?;
        std::process::Command::new(&exe)
            .args(&args)
            // This process set RAYON_NUM_THREADS=1 for candle's products
            // (D18); children size their own pools as this one was sized.
            .env(
                "RAYON_NUM_THREADS",
                rayon::current_num_threads().to_string(),
            )
            .stdout(std::process::Stdio::null())
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting the {name}"))
    };
    let mut children = vec![spawn(
        "coordinator",
        vec![
            "coordinator".into(),
            "--listen".into(),
            coordinator_addr.clone(),
            "--store".into(),
            a.dir.join("store/jobs.redb").display().to_string(),
            "--lease-ms".into(),
            a.lease_ms.to_string(),
        ],
    )?];
    children.push(spawn(
        "learner",
        vec![
            "learner".into(),
            "--coordinator".into(),
            coordinator_addr.clone(),
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--data".into(),
            a.dir.join("learner").display().to_string(),
        ],
    )?);
    for i in 0..a.actors {
        children.push(spawn(
            &format!("actor{i}"),
            vec![
                "actor".into(),
                "--coordinator".into(),
                coordinator_addr.clone(),
                "--actor-id".into(),
                format!("actor-{i}"),
            ],
        )?);
    }
    println!(
        "cluster up: coordinator on {coordinator_addr}, 1 learner, {} actors; logs in {}; Ctrl-C stops it",
        a.actors,
        a.dir.join("logs").display()
    );
    runtime()?.block_on(shutdown_signal());
    for c in &children {
        terminate(c.id());
    }
    for mut c in children {
        let _ = c.wait();
    }
    println!("cluster stopped");
    Ok(ExitCode::SUCCESS)
}

/// Sends SIGTERM (a graceful stop) to a child.
pub fn terminate(pid: u32) {
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
}
