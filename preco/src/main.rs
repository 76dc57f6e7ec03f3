//! `preco`: the command line of the preco co-design system.
//!
//! Today it holds the simulator tools (`preco sim replay`, `preco sim compare`)
//! and benchmarks (`preco bench sim`), and the EvoGym tasks (`preco env run`,
//! `preco env replay`); training and the services join it as
//! their crates land.

mod bench;
mod env_cmd;
mod sim_cmd;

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
}

fn main() -> std::process::ExitCode {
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

fn run(cli: Cli) -> Result<std::process::ExitCode> {
    match cli.command {
        Command::Sim(c) => sim_cmd::run(c),
        Command::Env(c) => env_cmd::run(c),
        Command::Bench(c) => bench::run(c),
    }
}
