//! `preco bench …`: throughput benchmarks with a summary a person can act on.

use anyhow::{bail, Context, Result};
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

/// EvoGym's engine on the same workload (`bench/evogym_twin/sim_steps.py`).
const EVOGYM_TWIN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../bench/evogym_twin/sim_steps.py"
);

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
        /// Also run EvoGym's own engine on the same workload with this Python
        /// (bench/evogym_twin/setup.sh makes one), alternating with ours, and
        /// report the single-core ratio measured in this run (decisions D52).
        #[arg(long)]
        evogym: Option<String>,
        /// Environment steps of each EvoGym timed run.
        #[arg(long, default_value_t = 2000)]
        evogym_steps: usize,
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
            evogym,
            evogym_steps,
            json,
        } => bench_sim(SimBench {
            steps,
            batch,
            batch_steps,
            repeats: repeats.max(1),
            evogym: evogym.map(|python| (python, evogym_steps.max(1))),
            json,
        }),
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

/// `preco bench sim`'s settings.
struct SimBench {
    steps: usize,
    batch: usize,
    batch_steps: usize,
    repeats: usize,
    /// EvoGym's Python and its steps per timed run, when it runs beside ours.
    evogym: Option<(String, usize)>,
    json: bool,
}

fn bench_sim(b: SimBench) -> Result<ExitCode> {
    let (proto, robot) = walker_bench25();
    let model = proto.model();
    let (n_points, n_springs) = (model.n_points(), model.n_edges());
    // Warm-up, then the best of `repeats` single-core runs, each followed by
    // one of EvoGym's where it runs: alternating, the two see the same
    // machine load, so their ratio holds on a noisy machine (D52).
    let mut sim = proto.clone();
    run_sine(&mut sim, robot, 200, 500);
    let mut single = 0.0f64;
    let mut evogym: Option<EvogymRun> = None;
    for _ in 0..b.repeats {
        let mut sim = proto.clone();
        let t = Instant::now();
        run_sine(&mut sim, robot, b.steps, 500);
        single = single.max(b.steps as f64 / t.elapsed().as_secs_f64());
        if let Some((python, steps)) = &b.evogym {
            let run = evogym_run(python, *steps)?;
            if evogym
                .as_ref()
                .is_none_or(|e| run.steps_per_sec > e.steps_per_sec)
            {
                evogym = Some(run);
            }
        }
    }
    let threads = rayon::current_num_threads();
    let mut batch_rate = 0.0f64;
    for _ in 0..b.repeats {
        let mut sims: Vec<_> = (0..b.batch).map(|_| proto.clone()).collect();
        let t = Instant::now();
        sims.par_iter_mut().for_each(|s| {
            run_sine(s, robot, b.batch_steps, 500);
        });
        batch_rate = batch_rate.max((b.batch * b.batch_steps) as f64 / t.elapsed().as_secs_f64());
    }
    let evogym_rate = evogym.as_ref().map(|e| e.steps_per_sec);
    let ratio = evogym_rate.map(|e| single / e);
    if b.json {
        println!(
            "{}",
            json!({
                "workload": "bench25 in Walker-v0, sine schedule, 30 substeps per env step",
                "points_total": n_points,
                "springs_total": n_springs,
                "single_core_steps_per_sec": single,
                "batch_steps_per_sec": batch_rate,
                "batch_envs": b.batch,
                "threads": threads,
                "evogym_single_core_steps_per_sec": evogym_rate,
                "evogym_engine": evogym.as_ref().map(|e| e.engine.clone()),
                "speedup_vs_evogym_single_core": ratio,
            })
        );
    } else {
        println!("workload: bench25 in Walker-v0 ({n_points} points, {n_springs} springs), sine schedule, 30 substeps/step");
        match &evogym {
            Some(e) => println!(
                "single core : {single:>10.0} env steps/s  ({:.1}x {}'s {:.0} steps/s, measured alternately in this run)",
                single / e.steps_per_sec, e.engine, e.steps_per_sec
            ),
            None => println!(
                "single core : {single:>10.0} env steps/s  (EvoGym not run: --evogym PYTHON measures it beside this)"
            ),
        }
        println!(
            "batch of {:<3}: {batch_rate:>10.0} env steps/s on {threads} threads",
            b.batch
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// One timed run of EvoGym's engine on the same workload.
struct EvogymRun {
    engine: String,
    steps_per_sec: f64,
}

/// Runs `bench/evogym_twin/sim_steps.py` once with `python`.
fn evogym_run(python: &str, steps: usize) -> Result<EvogymRun> {
    let out = std::process::Command::new(python)
        .arg(EVOGYM_TWIN)
        .args(["--steps", &steps.to_string(), "--repeats", "1", "--json"])
        .output()
        .with_context(|| format!("--evogym: cannot start `{python} {EVOGYM_TWIN}`"))?;
    if !out.status.success() {
        bail!(
            "--evogym {python}: {EVOGYM_TWIN} failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    parse_evogym_line(&String::from_utf8_lossy(&out.stdout))
        .with_context(|| format!("--evogym {python}: the output of {EVOGYM_TWIN}"))
}

/// The last JSON line a twin script printed (the simulator or a library may
/// print other lines before it); `bench train --torch` reads its twin the same way.
pub(crate) fn last_json_line(stdout: &str) -> Result<serde_json::Value> {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .context("no JSON line")?;
    serde_json::from_str(line).context("not JSON")
}

/// The EvoGym script's JSON line as a run.
fn parse_evogym_line(stdout: &str) -> Result<EvogymRun> {
    let v = last_json_line(stdout)?;
    let steps_per_sec = v["steps_per_sec"]
        .as_f64()
        .filter(|x| x.is_finite() && *x > 0.0)
        .with_context(|| {
            format!(
                "`steps_per_sec` is {}, not a positive number",
                v["steps_per_sec"]
            )
        })?;
    let engine = v["engine"].as_str().unwrap_or("EvoGym").to_string();
    Ok(EvogymRun {
        engine,
        steps_per_sec,
    })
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

#[cfg(test)]
mod tests {
    use super::parse_evogym_line;

    #[test]
    fn the_evogym_line_is_read_after_the_simulators_banner() {
        let out = "Using Evolution Gym Simulator v2.2.5\n{\"engine\": \"evogym 2.0.0\", \"steps_per_sec\": 712.5}\n";
        let run = parse_evogym_line(out).unwrap();
        assert_eq!(run.engine, "evogym 2.0.0");
        assert_eq!(run.steps_per_sec, 712.5);
    }

    #[test]
    fn an_evogym_output_without_a_positive_rate_is_refused_naming_the_field() {
        for out in [
            "",
            "Using Evolution Gym Simulator v2.2.5\n",
            "{\"steps_per_sec\": 0}",
            "{\"steps_per_sec\": \"fast\"}",
            "{not json",
        ] {
            let e = parse_evogym_line(out).err().expect(out);
            let text = format!("{e:#}");
            assert!(
                ["no JSON line", "not JSON", "`steps_per_sec`"]
                    .iter()
                    .any(|w| text.contains(w)),
                "{out:?}: {text}"
            );
        }
    }
}
