//! Clients of the job API: `preco submit` and `preco jobs`.

use crate::serve::SecurityArgs;
use crate::train_cmd::{run_spec, AlgoArg, RunFlags};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use preco_coordinator::store::JobKind;
use preco_coordinator::wire::{is_terminal, spec_to_wire};
use preco_dashboard::jobs::{CoordinatorAddress, JobsSource};
use preco_net::client::{AuthChannel, ClientSecurity};
use preco_policy::Variant;
use preco_proto::conversions::{job_kind_name, job_state_name};
use preco_proto::v1;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Job kinds on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum KindArg {
    /// Co-design training on the tasks.
    Pretrain,
    /// A new run from a finished job's weights.
    Finetune,
    /// Deterministic evaluation of a finished job's policy.
    Evaluate,
}

/// `preco submit` options.
#[derive(Args, Debug)]
pub struct SubmitArgs {
    /// What the job does.
    #[arg(value_enum)]
    kind: KindArg,
    /// The coordinator's address.
    #[arg(long, env = "PRECO_COORDINATOR", default_value = "127.0.0.1:50051")]
    coordinator: String,
    #[command(flatten)]
    run: RunFlags,
    /// The algorithm: PreCo, PreCo-Sep, or the CuCo baseline (pretrain jobs;
    /// decisions D48). MeCo and the GA run embedded only (`preco train`).
    #[arg(long, value_enum, default_value_t = AlgoArg::Preco)]
    algo: AlgoArg,
    /// CuCo: iterations of each curriculum stage, one value for all or a
    /// comma-separated list, one per stage (default: `--iterations` split
    /// evenly over the stages).
    #[arg(long, value_delimiter = ',')]
    stage_iterations: Option<Vec<usize>>,
    /// The finished job a fine-tune or evaluate job starts from.
    #[arg(long)]
    from_job: Option<String>,
    /// Follow the job to its end (progress bar); exit 1 if it fails.
    #[arg(long)]
    watch: bool,
    /// Print the whole job as JSON instead of its id.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    security: SecurityArgs,
}

/// `preco jobs` commands.
#[derive(Subcommand, Debug)]
pub enum JobsCommand {
    /// Every job, one line each.
    List {
        /// JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        at: At,
    },
    /// One job's fields.
    Show {
        /// Job id.
        job_id: String,
        /// JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        at: At,
    },
    /// Follow a job to its end.
    Watch {
        /// Job id.
        job_id: String,
        #[command(flatten)]
        at: At,
    },
    /// What a job's learner has reported so far, as a metrics CSV on
    /// stdout (one row per iteration, as the job's `metrics.csv` holds it).
    History {
        /// Job id.
        job_id: String,
        /// Its evaluations as JSON lines instead (iteration, mean and per-task
        /// returns).
        #[arg(long)]
        evaluations: bool,
        #[command(flatten)]
        at: At,
    },
    /// Cancel a job.
    Cancel {
        /// Job id.
        job_id: String,
        #[command(flatten)]
        at: At,
    },
    /// Download a job's artifacts.
    Fetch {
        /// Job id.
        job_id: String,
        /// Folder to write them into.
        #[arg(long)]
        out: PathBuf,
        /// Only this artifact (default: all the job has).
        #[arg(long)]
        name: Option<String>,
        #[command(flatten)]
        at: At,
    },
}

/// Where the coordinator is.
#[derive(Args, Debug)]
pub struct At {
    /// The coordinator's address.
    #[arg(long, env = "PRECO_COORDINATOR", default_value = "127.0.0.1:50051")]
    coordinator: String,
    #[command(flatten)]
    security: SecurityArgs,
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")
}

/// A client of the coordinator at `addr`, retrying the connection with
/// backoff for up to 10 s.
pub async fn connect(
    addr: &str,
    security: &ClientSecurity,
) -> Result<CoordinatorClient<AuthChannel>> {
    let mut delay = Duration::from_millis(100);
    let start = std::time::Instant::now();
    loop {
        match preco_net::client::connect(addr, security).await {
            Ok(c) => return Ok(CoordinatorClient::new(c)),
            Err(e) if start.elapsed() < Duration::from_secs(10) => {
                tracing::debug!(error = %e, "coordinator not reachable yet");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(2));
            }
            Err(e) => bail!("--coordinator {e}"),
        }
    }
}

fn status(s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{}: {}", code_name(s.code()), s.message())
}

fn code_name(c: tonic::Code) -> String {
    format!("{c:?}")
}

/// A job as JSON.
pub fn job_json(j: &v1::Job) -> serde_json::Value {
    let spec = j.spec.clone().unwrap_or_default();
    serde_json::json!({
        "job_id": j.job_id,
        "state": job_state_name(j.state),
        "kind": job_kind_name(spec.kind),
        "iteration": j.iteration,
        "iterations": j.iterations,
        "error": j.error,
        "last_eval": if j.last_eval.is_finite() { Some(j.last_eval) } else { None },
        "tasks": spec.tasks,
        "from_job": spec.from_job,
        "seed": spec.seed,
        "steps_per_task": spec.steps_per_task,
        "envs_per_task": spec.envs_per_task,
        "shards_per_task": spec.shards_per_task,
        "layers": spec.layers,
        "d_model": spec.d_model,
        "d_ff": spec.d_ff,
        "artifacts": j.artifacts,
        "created_ms": j.created_ms,
        "updated_ms": j.updated_ms,
    })
}

pub fn submit(a: SubmitArgs) -> Result<ExitCode> {
    let kind = match a.kind {
        KindArg::Pretrain => JobKind::Pretrain,
        KindArg::Finetune => JobKind::Finetune,
        KindArg::Evaluate => JobKind::Evaluate,
    };
    let mut spec = run_spec(&a.run, None)?;
    match a.algo {
        AlgoArg::Preco => {}
        AlgoArg::PrecoSep => spec.variant = Some(Variant::Separate),
        AlgoArg::Cuco => {
            if spec.variant.is_some() {
                bail!("--variant does not apply to --algo cuco (its network is the NCA and a controller)");
            }
            spec.variant = Some(Variant::Cuco);
        }
        AlgoArg::Meco | AlgoArg::Ga => bail!(
            "--algo {} runs embedded only (preco train --algo {0}); a job runs preco, preco-sep or cuco",
            a.algo.to_possible_value().map_or(String::new(), |v| v.get_name().to_string())
        ),
    }
    if a.stage_iterations.is_some() && a.algo != AlgoArg::Cuco {
        bail!("--stage-iterations applies to --algo cuco only");
    }
    spec.stage_iterations = a.stage_iterations.clone();
    let wire = spec_to_wire(kind, &spec, a.from_job.as_deref());
    runtime()?.block_on(async move {
        let mut client = connect(&a.coordinator, &a.security.client()?).await?;
        let job = client
            .submit_job(v1::SubmitJobRequest { spec: Some(wire) })
            .await
            .map_err(status)?
            .into_inner();
        if a.json {
            println!("{}", job_json(&job));
        } else {
            println!("{}", job.job_id);
        }
        if a.watch {
            return watch(&mut client, &job.job_id).await;
        }
        Ok(ExitCode::SUCCESS)
    })
}

async fn watch(client: &mut CoordinatorClient<AuthChannel>, job_id: &str) -> Result<ExitCode> {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} it  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let mut delay = Duration::from_millis(200);
    let mut last: Option<v1::Job> = None;
    // A watch that breaks (a coordinator restart) is opened again.
    loop {
        let stream = client
            .watch_job(v1::WatchJobRequest {
                job_id: job_id.to_string(),
            })
            .await;
        let mut stream = match stream {
            Ok(s) => s.into_inner(),
            Err(s)
                if s.code() == tonic::Code::NotFound
                    || s.code() == tonic::Code::Unauthenticated =>
            {
                return Err(status(s))
            }
            Err(s) => {
                tracing::debug!(error = %s.message(), "watch failed; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(3));
                continue;
            }
        };
        loop {
            match stream.message().await {
                Ok(Some(event)) => {
                    delay = Duration::from_millis(200);
                    match event.event {
                        Some(v1::job_event::Event::Job(j)) => {
                            bar.set_length(u64::from(j.iterations));
                            bar.set_position(u64::from(j.iteration));
                            bar.set_message(job_state_name(j.state).to_string());
                            let done = is_terminal(j.state);
                            last = Some(j);
                            if done {
                                break;
                            }
                        }
                        Some(v1::job_event::Event::Iteration(m)) => {
                            bar.set_position(u64::from(m.iteration) + 1);
                        }
                        Some(v1::job_event::Event::Evaluation(e)) => {
                            bar.set_message(format!(
                                "eval {:.3} at iteration {}",
                                e.mean_return, e.iteration
                            ));
                        }
                        None => {}
                    }
                }
                Ok(None) => break,
                Err(s) => {
                    tracing::debug!(error = %s.message(), "watch interrupted; reopening");
                    break;
                }
            }
        }
        if let Some(j) = &last {
            if is_terminal(j.state) {
                bar.finish_and_clear();
                eprintln!(
                    "job {}: {} after {} of {} iterations{}",
                    j.job_id,
                    job_state_name(j.state),
                    j.iteration,
                    j.iterations,
                    if j.error.is_empty() {
                        String::new()
                    } else {
                        format!(": {}", j.error)
                    }
                );
                return Ok(if j.state == v1::JobState::Succeeded as i32 {
                    ExitCode::SUCCESS
                } else {
                    ExitCode::from(1)
                });
            }
        }
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(3));
    }
}

pub fn jobs(c: JobsCommand) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        match c {
            JobsCommand::List { json, at } => {
                let mut client = connect(&at.coordinator, &at.security.client()?).await?;
                let jobs = client
                    .list_jobs(v1::ListJobsRequest {})
                    .await
                    .map_err(status)?
                    .into_inner()
                    .jobs;
                if json {
                    let all: Vec<_> = jobs.iter().map(job_json).collect();
                    println!("{}", serde_json::Value::Array(all));
                } else {
                    for j in &jobs {
                        let spec = j.spec.clone().unwrap_or_default();
                        println!(
                            "{}  {:9}  {:8}  {}/{}  {}",
                            j.job_id,
                            job_state_name(j.state),
                            job_kind_name(spec.kind),
                            j.iteration,
                            j.iterations,
                            spec.tasks.join(",")
                        );
                    }
                }
            }
            JobsCommand::Show { job_id, json, at } => {
                let mut client = connect(&at.coordinator, &at.security.client()?).await?;
                let j = client
                    .get_job(v1::GetJobRequest { job_id })
                    .await
                    .map_err(status)?
                    .into_inner();
                let v = job_json(&j);
                if json {
                    println!("{v}");
                } else {
                    println!("{}", serde_json::to_string_pretty(&v)?);
                }
            }
            JobsCommand::Watch { job_id, at } => {
                let mut client = connect(&at.coordinator, &at.security.client()?).await?;
                return watch(&mut client, &job_id).await;
            }
            JobsCommand::History {
                job_id,
                evaluations,
                at,
            } => {
                let source = JobsSource::new(CoordinatorAddress {
                    address: at.coordinator.clone(),
                    security: at.security.client()?,
                });
                let history = source.job(&job_id).await?.history;
                if evaluations {
                    for e in &history.evaluations {
                        let tasks: serde_json::Map<String, serde_json::Value> = e
                            .tasks
                            .iter()
                            .map(|t| (t.task.clone(), t.total_return.into()))
                            .collect();
                        println!(
                            "{}",
                            serde_json::json!({
                                "iteration": e.iteration,
                                "mean_return": e.mean_return,
                                "tasks": tasks,
                            })
                        );
                    }
                } else if history.table.rows.is_empty() {
                    bail!("job {job_id} has reported no iterations yet");
                } else {
                    print!("{}", history.table.to_csv()?);
                }
            }
            JobsCommand::Cancel { job_id, at } => {
                let mut client = connect(&at.coordinator, &at.security.client()?).await?;
                let j = client
                    .cancel_job(v1::CancelJobRequest { job_id })
                    .await
                    .map_err(status)?
                    .into_inner();
                println!("{}: {}", j.job_id, job_state_name(j.state));
            }
            JobsCommand::Fetch {
                job_id,
                out,
                name,
                at,
            } => {
                let mut client = connect(&at.coordinator, &at.security.client()?).await?;
                let names = match name {
                    Some(n) => vec![n],
                    None => {
                        client
                            .get_job(v1::GetJobRequest {
                                job_id: job_id.clone(),
                            })
                            .await
                            .map_err(status)?
                            .into_inner()
                            .artifacts
                    }
                };
                if names.is_empty() {
                    bail!("job {job_id} has no artifacts (yet)");
                }
                std::fs::create_dir_all(&out)?;
                for n in names {
                    let mut stream = client
                        .fetch_artifact(v1::FetchArtifactRequest {
                            job_id: job_id.clone(),
                            name: n.clone(),
                        })
                        .await
                        .map_err(status)?
                        .into_inner();
                    let (_, bytes) =
                        preco_proto::chunks::receive(&mut stream, "FetchArtifact", 1 << 30)
                            .await
                            .map_err(|e| anyhow::anyhow!("{n}: {e}"))?;
                    let path = out.join(&n);
                    preco_fsio::write_atomic_creating_dirs(&path, &bytes)?;
                    println!("{} ({} bytes)", path.display(), bytes.len());
                }
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}
