//! The cluster's processes: `preco coordinator`, `preco learner`,
//! `preco actor`, `preco cluster` (all of them on loopback as child
//! processes) and `preco healthcheck`.

use crate::serve::{
    bind, metrics, serve_health, shutdown_signal, standard_services, Guard, ListenArgs,
    SecurityArgs,
};
use anyhow::{bail, Context, Result};
use clap::Args;
use preco_coordinator::core::{CoordinatorCore, CoordinatorOptions, JobLimits};
use preco_coordinator::learner_node::{run_learner_node, LearnerNodeOptions};
use preco_coordinator::service::CoordinatorService;
use preco_coordinator::store::JobStore;
use preco_learner::LearnerService;
use preco_net::client::url;
use preco_net::layers::{RateLayer, RateLimit};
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
    #[command(flatten)]
    limits: LimitArgs,
    #[command(flatten)]
    security: SecurityArgs,
    #[command(flatten)]
    listen_opts: ListenArgs,
}

/// What one job, and one caller, may ask of the coordinator.
#[derive(Args, Debug)]
pub struct LimitArgs {
    /// Tasks per job.
    #[arg(long, env = "PRECO_MAX_TASKS", default_value_t = JobLimits::default().max_tasks)]
    max_tasks: usize,
    /// Iterations per job.
    #[arg(long, env = "PRECO_MAX_ITERATIONS", default_value_t = JobLimits::default().max_iterations)]
    max_iterations: usize,
    /// Environments per task of a job.
    #[arg(long, env = "PRECO_MAX_ENVS_PER_TASK", default_value_t = JobLimits::default().max_envs_per_task)]
    max_envs_per_task: usize,
    /// Jobs queued or running at once per token.
    #[arg(long, env = "PRECO_MAX_JOBS_PER_TOKEN", default_value_t = JobLimits::default().max_active_jobs_per_owner)]
    max_jobs_per_token: usize,
    /// SubmitJob calls per minute per token (0: no limit).
    #[arg(long, env = "PRECO_SUBMITS_PER_MINUTE", default_value_t = 30)]
    submits_per_minute: u32,
}

/// Largest decoded message per service: job API requests are small specs;
/// cluster and learner messages carry 1 MiB chunks (`preco_proto::chunks`)
/// with their envelope.
const JOB_API_MAX_MESSAGE: usize = 256 << 10;
const CLUSTER_MAX_MESSAGE: usize = 2 << 20;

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
        let stop = shutdown_signal();
        metrics(a.metrics.as_deref())?;
        let store = JobStore::open(&a.store)?;
        let artifacts = a.artifacts.clone().unwrap_or_else(|| {
            a.store
                .parent()
                .map_or_else(|| PathBuf::from("artifacts"), |p| p.join("artifacts"))
        });
        let limits = JobLimits {
            max_tasks: a.limits.max_tasks,
            max_iterations: a.limits.max_iterations,
            max_envs_per_task: a.limits.max_envs_per_task,
            max_active_jobs_per_owner: a.limits.max_jobs_per_token,
            ..JobLimits::default()
        };
        let guard = Guard::new(&a.security, &a.listen_opts, &["/preco.v1.Cluster/"])?;
        let core = CoordinatorCore::new(
            store,
            CoordinatorOptions {
                lease: Duration::from_millis(a.lease_ms.max(100)),
                artifacts,
                limits,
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
        let (incoming, _) = bind(&a.listen, "coordinator", &guard).await?;
        let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
        let health_only = match &a.listen_opts.health_listen {
            Some(addr) => Some(serve_health(addr, health.clone(), stop_rx.clone()).await?),
            None => None,
        };
        let rate = RateLayer::new(RateLimit::new(
            vec!["/preco.v1.Coordinator/SubmitJob".into()],
            a.limits.submits_per_minute,
        ));
        let server = tokio::spawn(
            guard
                .server(rpc_span, rate)?
                .add_service(health)
                .add_service(reflection)
                .add_service(
                    CoordinatorServer::new(service.clone())
                        .max_decoding_message_size(JOB_API_MAX_MESSAGE),
                )
                .add_service(
                    ClusterServer::new(service).max_decoding_message_size(CLUSTER_MAX_MESSAGE),
                )
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = stop_rx.changed().await;
                }),
        );
        stop.await;
        let _ = stop_tx.send(true);
        drain(server, "coordinator").await?;
        if let Some(h) = health_only {
            let _ = h.await;
        }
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
    /// Where the network runs: cpu, or cuda / cuda:N (built with
    /// `--features cuda`).
    #[arg(long, env = "PRECO_DEVICE", default_value = "cpu")]
    device: String,
    /// Prometheus metrics address (`/metrics`).
    #[arg(long, env = "PRECO_METRICS")]
    metrics: Option<String>,
    #[command(flatten)]
    security: SecurityArgs,
    #[command(flatten)]
    listen_opts: ListenArgs,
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
        let stop = shutdown_signal();
        metrics(a.metrics.as_deref())?;
        std::fs::create_dir_all(&a.data)
            .with_context(|| format!("--data {}: cannot create", a.data.display()))?;
        let learner_id = match a.learner_id {
            Some(id) => id,
            None => stable_id(&a.data, "learner")?,
        };
        let service = LearnerService::new();
        let guard = Guard::new(&a.security, &a.listen_opts, &["/preco.v1.Learner/"])?;
        let client = a.security.client()?;
        let (_reporter, health, reflection) = standard_services(&["preco.v1.Learner"]).await?;
        let (incoming, local) = bind(&a.listen, "learner", &guard).await?;
        let advertise = url(
            &a.advertise.unwrap_or_else(|| local.to_string()),
            guard.tls(),
        );
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let health_only = match &a.listen_opts.health_listen {
            Some(addr) => Some(serve_health(addr, health.clone(), stop_rx.clone()).await?),
            None => None,
        };
        let server = guard
            .server(rpc_span, RateLayer::new(RateLimit::new(Vec::new(), 0)))?
            .add_service(health)
            .add_service(reflection)
            .add_service(
                LearnerServer::new(service.clone()).max_decoding_message_size(CLUSTER_MAX_MESSAGE),
            );
        let mut server_stop = stop_rx.clone();
        let server = tokio::spawn(async move {
            server
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = server_stop.changed().await;
                })
                .await
        });
        let channel = preco_net::client::channel(&a.coordinator, &client)?;
        let options = LearnerNodeOptions {
            learner_id,
            advertise,
            data: a.data.clone(),
            device: preco_policy::device(&a.device)?,
        };
        let mut node_stop = stop_rx;
        let node = tokio::spawn(run_learner_node(options, channel, service, async move {
            let _ = node_stop.changed().await;
        }));
        stop.await;
        let _ = stop_tx.send(true);
        node.await.context("learner loop")??;
        drain(server, "learner").await?;
        if let Some(h) = health_only {
            let _ = h.await;
        }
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
    #[command(flatten)]
    security: SecurityArgs,
    /// Plaintext address serving only grpc.health.v1 (SERVING while the
    /// actor runs), for container probes.
    #[arg(long, env = "PRECO_HEALTH_LISTEN")]
    health_listen: Option<String>,
}

pub fn actor(a: ActorArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        let stop = shutdown_signal();
        metrics(a.metrics.as_deref())?;
        let options = preco_actor::service::ActorOptions {
            coordinator: a.coordinator.clone(),
            actor_id: a
                .actor_id
                .unwrap_or_else(|| format!("actor-{}-{}", hostname(), std::process::id())),
            cores: rayon::current_num_threads() as u32,
            security: a.security.client()?,
        };
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let health_only = match &a.health_listen {
            Some(addr) => {
                let (_reporter, health, _) = standard_services(&["preco.v1.Actor"]).await?;
                Some(serve_health(addr, health, stop_rx).await?)
            }
            None => None,
        };
        preco_actor::service::run_actor(options, stop).await?;
        let _ = stop_tx.send(true);
        if let Some(h) = health_only {
            let _ = h.await;
        }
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
    /// Plaintext, whatever TLS settings the environment holds (for the
    /// health-only listener, `--health-listen`, from inside a node's
    /// container).
    #[arg(long)]
    plaintext: bool,
    #[command(flatten)]
    security: SecurityArgs,
}

pub fn healthcheck(a: HealthArgs) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        let security = if a.plaintext {
            preco_net::client::ClientSecurity::default()
        } else {
            a.security.client()?
        };
        let channel = tokio::time::timeout(
            Duration::from_secs(a.timeout),
            preco_net::client::connect(&a.addr, &security),
        )
        .await
        .map_err(|_| anyhow::anyhow!("{}: no answer in {} s", a.addr, a.timeout))??;
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = tokio::time::timeout(
            Duration::from_secs(a.timeout),
            client.check(tonic_health::pb::HealthCheckRequest {
                service: a.service.clone(),
            }),
        )
        .await
        .map_err(|_| anyhow::anyhow!("{}: no answer in {} s", a.addr, a.timeout))?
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

/// `preco pki` options.
#[derive(Args, Debug)]
pub struct PkiArgs {
    /// Folder for ca.crt, ca.key, tls.crt, tls.key, token, user-token and
    /// tokens.
    #[arg(long)]
    out: PathBuf,
    /// Host names and addresses the node certificate covers.
    #[arg(long, value_delimiter = ',', default_value = "localhost,127.0.0.1")]
    hosts: Vec<String>,
}

pub fn pki(a: PkiArgs) -> Result<ExitCode> {
    match preco_net::pki::ensure(&a.out, &a.hosts)? {
        preco_net::pki::Outcome::Kept => println!("{}: PKI already there, kept", a.out.display()),
        preco_net::pki::Outcome::Made => println!(
            "{}: made a CA, a node certificate for {} and tokens",
            a.out.display(),
            a.hosts.join(", ")
        ),
    }
    Ok(ExitCode::SUCCESS)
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
    runtime()?.block_on(async { shutdown_signal().await });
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
