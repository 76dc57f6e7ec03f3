//! `preco bench …`: throughput benchmarks with a summary a person can act on.

use anyhow::Result;
use clap::Subcommand;
use preco_sim::bench::{run_sine, walker_bench25};
use rayon::prelude::*;
use serde_json::json;
use std::process::ExitCode;
use std::time::Instant;

/// EvoGym's C++ engine on this machine kind, one core, same workload (issue 2).
const EVOGYM_STEPS_PER_SEC: f64 = 610.0;

/// Benchmark subcommands.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env steps/s (30 substeps each) of bench25 in Walker-v0 under the sine schedule.
    Sim {
        /// Environment steps per measurement on one core.
        #[arg(long, default_value_t = 6000)]
        steps: usize,
        /// Independent environments in the batch measurement.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Environment steps per environment in the batch measurement.
        #[arg(long, default_value_t = 1000)]
        batch_steps: usize,
        /// Repetitions; the best is reported (these machines are noisy).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Sim {
            steps,
            batch,
            batch_steps,
            repeats,
            json,
        } => bench_sim(steps, batch, batch_steps, repeats.max(1), json),
    }
}

fn bench_sim(
    steps: usize,
    batch: usize,
    batch_steps: usize,
    repeats: usize,
    as_json: bool,
) -> Result<ExitCode> {
    let (proto, robot) = walker_bench25();
    let model = proto.model();
    let (n_points, n_springs) = (model.n_points(), model.n_edges());
    // Warm-up, then the best of `repeats` single-core runs.
    let mut sim = proto.clone();
    run_sine(&mut sim, robot, 200, 500);
    let mut single = 0.0f64;
    for _ in 0..repeats {
        let mut sim = proto.clone();
        let t = Instant::now();
        run_sine(&mut sim, robot, steps, 500);
        single = single.max(steps as f64 / t.elapsed().as_secs_f64());
    }
    let threads = rayon::current_num_threads();
    let mut batch_rate = 0.0f64;
    for _ in 0..repeats {
        let mut sims: Vec<_> = (0..batch).map(|_| proto.clone()).collect();
        let t = Instant::now();
        sims.par_iter_mut().for_each(|s| {
            run_sine(s, robot, batch_steps, 500);
        });
        batch_rate = batch_rate.max((batch * batch_steps) as f64 / t.elapsed().as_secs_f64());
    }
    let ratio = single / EVOGYM_STEPS_PER_SEC;
    if as_json {
        println!(
            "{}",
            json!({
                "workload": "bench25 in Walker-v0, sine schedule, 30 substeps per env step",
                "points_total": n_points,
                "springs_total": n_springs,
                "single_core_steps_per_sec": single,
                "batch_steps_per_sec": batch_rate,
                "batch_envs": batch,
                "threads": threads,
                "evogym_single_core_steps_per_sec": EVOGYM_STEPS_PER_SEC,
                "speedup_vs_evogym_single_core": ratio,
            })
        );
    } else {
        println!("workload: bench25 in Walker-v0 ({n_points} points, {n_springs} springs), sine schedule, 30 substeps/step");
        println!("single core : {single:>10.0} env steps/s  ({ratio:.1}x EvoGym's {EVOGYM_STEPS_PER_SEC} steps/s)");
        println!("batch of {batch:<3}: {batch_rate:>10.0} env steps/s on {threads} threads");
    }
    Ok(ExitCode::SUCCESS)
}
