//! `preco`: the command line of the preco co-design system.
//!
//! It holds the simulator tools (`preco sim replay`, `preco sim compare`),
//! the EvoGym tasks (`preco env run`, `preco env replay`), training
//! (`preco train`, `preco eval`) and benchmarks (`preco bench sim|env|train`);
//! the services join it as their crates land.

mod bench;
mod bench_cluster;
mod bench_train;
mod client_cmd;
mod dashboard_cmd;
mod env_cmd;
mod evaluated;
mod experiment_cmd;
mod node_cmd;
mod render_cmd;
mod serve;
mod sim_cmd;
mod train_cmd;

use anyhow::Result;
use clap::{Parser, Subcommand};

/// Co-design of modular soft robots: EvoGym-exact simulation, PPO pre-training.
#[derive(Parser)]
#[command(name = "preco", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulator tools: replay and compare EvoGym reference cases, run a robot.
    #[command(subcommand)]
    Sim(sim_cmd::SimCommand),
    /// EvoGym tasks: run an episode, replay an `env` reference case.
    #[command(subcommand)]
    Env(env_cmd::EnvCommand),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Co-design training: from scratch on one task, or pre-training on several.
    Train(Box<train_cmd::TrainArgs>),
    /// Fine-tune a pre-trained run on new tasks (PreCo-FT).
    Finetune(Box<train_cmd::FinetuneArgs>),
    /// Deterministic evaluation of a checkpoint on trained or unseen tasks.
    Eval(train_cmd::EvalArgs),
    /// An animated GIF of a checkpoint's evaluation episode on a task.
    Render(render_cmd::RenderArgs),
    /// A web page over a directory of runs: curves, bodies, episodes.
    Dashboard(dashboard_cmd::DashboardArgs),
    /// A table of the PreCo paper: all its runs at a budget and seeds,
    /// resumable, and results.md/results.csv with plots.
    Experiment(Box<experiment_cmd::ExperimentArgs>),
    /// The coordinator: job API, actor and learner registry, scheduling.
    Coordinator(node_cmd::CoordinatorArgs),
    /// A learner: runs a job's PPO, fed by actors.
    Learner(node_cmd::LearnerArgs),
    /// An actor: runs rollouts of the task shards it is assigned.
    Actor(node_cmd::ActorArgs),
    /// Coordinator, learner and N actors on loopback as child processes.
    Cluster(node_cmd::ClusterArgs),
    /// Submit a job to a coordinator.
    Submit(Box<client_cmd::SubmitArgs>),
    /// List, show, watch, cancel jobs and fetch their artifacts.
    #[command(subcommand)]
    Jobs(client_cmd::JobsCommand),
    /// Check a server's grpc.health.v1 status (exit 0 when SERVING).
    Healthcheck(node_cmd::HealthArgs),
    /// Make a cluster's CA, node certificate and tokens (kept if present).
    Pki(node_cmd::PkiArgs),
}

fn main() -> std::process::ExitCode {
    configure_threads();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

/// One rayon pool over all cores for preco's own parallelism (environments,
/// tasks, minibatch chunks), and single-threaded matrix products inside
/// candle: its per-product threading costs more than it gains at these sizes
/// (measured: PPO update 1,370 vs 1,910 samples·epochs/s, decisions D18).
/// candle reads `RAYON_NUM_THREADS` for its products, so the requested size
/// is read first, the variable set to 1 while this is still the only thread,
/// and the pool then built with the requested size given explicitly.
fn configure_threads() {
    let threads = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // Before any other thread exists (setting it later would race them).
    std::env::set_var("RAYON_NUM_THREADS", "1");
    if rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .is_err()
    {
        tracing::debug!("rayon pool already initialised");
    }
}

fn run(cli: Cli) -> Result<std::process::ExitCode> {
    match cli.command {
        Command::Sim(c) => sim_cmd::run(c),
        Command::Env(c) => env_cmd::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Train(a) => train_cmd::train(*a),
        Command::Finetune(a) => train_cmd::finetune(*a),
        Command::Eval(a) => train_cmd::eval(a),
        Command::Render(a) => render_cmd::render(a),
        Command::Dashboard(a) => dashboard_cmd::dashboard(a),
        Command::Experiment(a) => experiment_cmd::experiment(*a),
        Command::Coordinator(a) => node_cmd::coordinator(a),
        Command::Learner(a) => node_cmd::learner(a),
        Command::Actor(a) => node_cmd::actor(a),
        Command::Cluster(a) => node_cmd::cluster(a),
        Command::Submit(a) => client_cmd::submit(*a),
        Command::Jobs(c) => client_cmd::jobs(c),
        Command::Healthcheck(a) => node_cmd::healthcheck(a),
        Command::Pki(a) => node_cmd::pki(a),
    }
}
