//! `preco bench …`: throughput benchmarks with a summary a person can act on.

use anyhow::Result;
use clap::Subcommand;
use preco_envs::{sample_robot, TaskEnv, TaskId};
use preco_sim::bench::{bench25, run_sine, sine_action, walker_bench25};
use preco_sim::Body;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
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
    /// Env steps/s per task on one core (observation and reward included), for
    /// bench25 and for a random valid robot, and the cost of building an
    /// observation relative to a physics step.
    Env {
        /// Environment steps per task and robot.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Seed of the random robot.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Rollout (with inference) and PPO-update throughput on the authors'
    /// configurations (fixed-robot control, CuCo co-design, the paper's net).
    Train {
        /// Measured iterations per case (after one warm-up).
        #[arg(long, default_value_t = 2)]
        iterations: usize,
        /// Scale of each case's steps per iteration (CI uses a small one).
        #[arg(long, default_value_t = 1.0)]
        scale: f64,
        /// Only this case (reference-control, cuco-codesign, paper-codesign).
        #[arg(long)]
        case: Option<String>,
        /// Rows per minibatch chunk (parallel forward/backward passes).
        #[arg(long, default_value_t = 64)]
        chunk_rows: usize,
        /// Also run the PyTorch twin (bench/torch_twin) with this Python, on
        /// the same model and batch, and report the update ratio.
        #[arg(long)]
        torch: Option<String>,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The same small job embedded and as a loopback cluster (coordinator,
    /// learner, N actor processes): seconds per iteration of both, the
    /// overhead ratio, trajectory MB/s and the weight broadcast time.
    Cluster {
        /// Actor processes.
        #[arg(long, default_value_t = 2)]
        actors: usize,
        /// Tasks.
        #[arg(long, default_value = "Walker-v0,UpStepper-v0")]
        tasks: String,
        /// Iterations of each run.
        #[arg(long, default_value_t = 6)]
        iterations: usize,
        /// Transitions per task per iteration.
        #[arg(long, default_value_t = 1024)]
        steps_per_task: usize,
        /// Shards per task.
        #[arg(long, default_value_t = 1)]
        shards_per_task: usize,
        /// Policy lag (0: synchronous; 1: actors collect while the learner
        /// updates).
        #[arg(long, default_value_t = 0)]
        max_policy_lag: usize,
        /// Embedded/cluster pairs, alternating; the median ratio is reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Print one JSON object.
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
        BenchCommand::Env { steps, seed, json } => bench_env(steps, seed, json),
        BenchCommand::Train {
            iterations,
            scale,
            case,
            chunk_rows,
            torch,
            json,
        } => {
            crate::bench_train::bench_train(iterations, scale, chunk_rows, case, torch, json)?;
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Cluster {
            actors,
            tasks,
            iterations,
            steps_per_task,
            shards_per_task,
            max_policy_lag,
            repeats,
            json,
        } => {
            crate::bench_cluster::bench_cluster(crate::bench_cluster::ClusterBench {
                actors,
                tasks,
                iterations: iterations.max(2),
                steps_per_task,
                shards_per_task,
                max_policy_lag,
                repeats,
                json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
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

/// One task and robot: env steps/s; the time the task adds to the physics
/// (action checks, observation, reward) over the physics-step time, comparing
/// each round of env steps with the same steps replayed on a bare copy of the
/// simulator (same states, same resets), fastest round of each (this machine
/// is noisy); and the time of one observation over the physics-step time.
fn bench_task(task: TaskId, body: Body, steps: usize) -> Result<(f64, f64, f64)> {
    let mut env = TaskEnv::new(task, body, None)?;
    let n = env.n_actuators();
    env.reset();
    let robot = env.robot();
    let rounds = 10;
    let per_round = (steps / rounds).max(1);
    let mut actions = vec![0.0; n];
    let (mut best_env, mut best_phys) = (f64::MAX, f64::MAX);
    let (mut k, mut total_env) = (0, 0.0);
    for _ in 0..rounds {
        let mut sim = env.sim().clone();
        let mut resets = Vec::new();
        let k_start = k;
        let t = Instant::now();
        for step in 0..per_round {
            for (i, a) in actions.iter_mut().enumerate() {
                *a = sine_action(k, i);
            }
            let s = env.step(&actions)?;
            k += 1;
            if s.terminated || s.truncated {
                env.reset();
                resets.push(step);
                k = 0;
            }
        }
        let dt = t.elapsed().as_secs_f64();
        total_env += dt;
        best_env = best_env.min(dt / per_round as f64);
        let mut kk = k_start;
        let t = Instant::now();
        for step in 0..per_round {
            for (i, a) in actions.iter_mut().enumerate() {
                // The tasks clip to [0.6, 1.6]; the sine schedule already is.
                *a = sine_action(kk, i);
            }
            sim.set_action(robot, &actions)?;
            sim.step();
            kk += 1;
            if resets.contains(&step) {
                sim.reset();
                kk = 0;
            }
        }
        best_phys = best_phys.min(t.elapsed().as_secs_f64() / per_round as f64);
    }
    let reps = 1000;
    let t = Instant::now();
    let mut sink = 0.0;
    for _ in 0..reps {
        sink += env.observation()[0];
    }
    std::hint::black_box(sink);
    let per_obs = t.elapsed().as_secs_f64() / reps as f64;
    Ok((
        (per_round * rounds) as f64 / total_env,
        ((best_env - best_phys) / best_phys).max(0.0),
        per_obs / best_phys,
    ))
}

fn bench_env(steps: usize, seed: u64, as_json: bool) -> Result<ExitCode> {
    let mut rng = StdRng::seed_from_u64(seed);
    let random = sample_robot(5, 5, &preco_envs::robot::DEFAULT_WEIGHTS, || {
        rng.gen::<f64>()
    });
    let mut rows = Vec::new();
    for task in TaskId::ALL {
        let (b_rate, b_task, b_obs) = bench_task(task, bench25(), steps)?;
        let (r_rate, r_task, r_obs) = bench_task(task, random.clone(), steps)?;
        rows.push(json!({
            "task": task.name(),
            "bench25_steps_per_sec": b_rate,
            "bench25_task_overhead": b_task,
            "bench25_observation_fraction": b_obs,
            "random_steps_per_sec": r_rate,
            "random_task_overhead": r_task,
            "random_observation_fraction": r_obs,
        }));
    }
    if as_json {
        println!(
            "{}",
            json!({"random_robot": random.to_codes(), "tasks": rows})
        );
    } else {
        println!("random robot (seed {seed}): {:?}", random.to_codes());
        println!(
            "{:<22} {:>13} {:>10} {:>9} {:>13} {:>10} {:>9}",
            "task", "bench25 st/s", "task/phys", "obs/phys", "random st/s", "task/phys", "obs/phys"
        );
        let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or(0.0);
        for r in &rows {
            println!(
                "{:<22} {:>13.0} {:>9.1}% {:>8.1}% {:>13.0} {:>9.1}% {:>8.1}%",
                r["task"].as_str().unwrap_or(""),
                f(r, "bench25_steps_per_sec"),
                100.0 * f(r, "bench25_task_overhead"),
                100.0 * f(r, "bench25_observation_fraction"),
                f(r, "random_steps_per_sec"),
                100.0 * f(r, "random_task_overhead"),
                100.0 * f(r, "random_observation_fraction"),
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
