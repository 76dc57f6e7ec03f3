//! `preco bench train`: rollout (with inference) and PPO-update throughput
//! on the configurations the authors' pipelines use, so the two can be put
//! side by side (issue 4's table).

use anyhow::{bail, Context, Result};
use candle_core::Device;
use preco_actor::{TaskWorker, WorkerConfig};
use preco_envs::{CodesignConfig, CodesignEnv, TaskId};
use preco_learner::{Learner, PpoConfig};
use preco_policy::{Policy, PolicyConfig};
use preco_sim::bench::bench25;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::time::Instant;

/// One measured configuration.
struct Case {
    name: &'static str,
    layers: usize,
    d_model: usize,
    d_ff: usize,
    envs: usize,
    steps_per_iteration: usize,
    /// Fixed robot (control only) or co-design.
    codesign: bool,
}

/// The authors' figures on this machine kind (issue 4).
const CASES: [Case; 3] = [
    Case {
        name: "reference-control",
        layers: 1,
        d_model: 64,
        d_ff: 128,
        envs: 4,
        steps_per_iteration: 2048,
        codesign: false,
    },
    Case {
        name: "cuco-codesign",
        layers: 1,
        d_model: 64,
        d_ff: 128,
        envs: 4,
        steps_per_iteration: 8192,
        codesign: true,
    },
    Case {
        name: "paper-codesign",
        layers: 3,
        d_model: 128,
        d_ff: 256,
        envs: 4,
        steps_per_iteration: 5120,
        codesign: true,
    },
];

fn run_case(
    case: &Case,
    iterations: usize,
    scale: f64,
    chunk_rows: usize,
) -> Result<serde_json::Value> {
    let task = TaskId::Walker;
    let k = task.task_observation_len();
    let steps = ((case.steps_per_iteration as f64 * scale) as usize / case.envs).max(8) * case.envs;
    let policy_cfg = PolicyConfig {
        layers: case.layers,
        d_model: case.d_model,
        d_ff: case.d_ff,
        ..PolicyConfig::paper(25, k)
    };
    let policy = Policy::new(policy_cfg, 0, &Device::Cpu)?;
    let n_params = policy.n_params();
    let mut learner = Learner::new(
        policy,
        PpoConfig {
            chunk_rows,
            ..PpoConfig::default()
        },
    );
    let mut wc = WorkerConfig::new(task, case.envs, k);
    if !case.codesign {
        wc.fixed_body = Some(bench25());
    }
    let mut worker = TaskWorker::new(wc)?;
    let mut rng = StdRng::seed_from_u64(0);
    let horizon = steps / case.envs;
    let (mut rollout_s, mut update_s) = (0.0, 0.0);
    // One warm-up iteration, then the measured ones.
    for it in 0..=iterations {
        let t = Instant::now();
        let batch = worker.collect(&learner.policy, learner.version, it, horizon, &mut rng)?;
        let r = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let lr = learner.config.lr;
        learner.update(&[batch], lr, &mut rng)?;
        let u = t.elapsed().as_secs_f64();
        if it > 0 {
            rollout_s += r;
            update_s += u;
        }
    }
    let n = iterations as f64;
    let epochs = learner.config.epochs as f64;
    Ok(json!({
        "case": case.name,
        "layers": case.layers, "d_model": case.d_model, "d_ff": case.d_ff,
        "params": n_params,
        "envs": case.envs,
        "steps_per_iteration": steps,
        "codesign": case.codesign,
        "rollout_steps_per_sec": steps as f64 * n / rollout_s,
        "update_samples_epochs_per_sec": steps as f64 * epochs * n / update_s,
        "seconds_per_iteration": (rollout_s + update_s) / n,
    }))
}

/// Modular env step alone (random valid actions) and the cost of building
/// the modular observation.
fn env_alone(steps: usize) -> Result<serde_json::Value> {
    let mut env = CodesignEnv::control_only(TaskId::Walker, CodesignConfig::default(), bench25())?;
    let mut rng = StdRng::seed_from_u64(1);
    let t = Instant::now();
    for _ in 0..steps {
        let a: Vec<f64> = (0..25).map(|_| rng.gen_range(-0.4..0.6)).collect();
        let s = env.step(&a)?;
        if s.terminated || s.truncated {
            env.reset();
        }
    }
    let per_step = t.elapsed().as_secs_f64() / steps as f64;
    let reps = 2000;
    let t = Instant::now();
    let mut sink = 0.0;
    for _ in 0..reps {
        sink += env.observation().modular[0];
    }
    std::hint::black_box(sink);
    Ok(json!({
        "env_steps_per_sec": 1.0 / per_step,
        "observation_microseconds": t.elapsed().as_secs_f64() / reps as f64 * 1e6,
    }))
}

/// Runs the PyTorch twin (`bench/torch_twin/ppo_update.py`) on the same
/// model shape and batch, with the same thread count.
fn torch_twin(
    python: &str,
    case: &serde_json::Value,
    iterations: usize,
    threads: usize,
) -> Result<serde_json::Value> {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../bench/torch_twin/ppo_update.py"
    );
    let arg = |k: &str| case[k].to_string();
    let design_fraction = if case["codesign"].as_bool().unwrap_or(false) {
        "0.002"
    } else {
        "0"
    };
    let out = std::process::Command::new(python)
        .arg(script)
        .args(["--layers", &arg("layers"), "--d-model", &arg("d_model")])
        .args(["--d-ff", &arg("d_ff"), "--heads", "1", "--token-dim", "54"])
        .args([
            "--other-dim",
            "2",
            "--cells",
            "25",
            "--epochs",
            "8",
            "--minibatches",
            "8",
        ])
        .args([
            "--batch",
            &arg("steps_per_iteration"),
            "--design-fraction",
            design_fraction,
        ])
        .args([
            "--iterations",
            &iterations.to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .arg("--json")
        .output()
        .with_context(|| format!("cannot run {python} {script}"))?;
    if !out.status.success() {
        bail!("{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    crate::bench::last_json_line(&text).with_context(|| format!("{script} printed no JSON: {text}"))
}

pub fn bench_train(
    iterations: usize,
    scale: f64,
    chunk_rows: usize,
    only: Option<String>,
    torch: Option<String>,
    as_json: bool,
) -> Result<()> {
    let threads = rayon::current_num_threads();
    let mut cases = Vec::new();
    for case in CASES
        .iter()
        .filter(|c| only.as_deref().is_none_or(|o| o == c.name))
    {
        tracing::info!(case = case.name, "measuring");
        let mut c = run_case(case, iterations.max(1), scale, chunk_rows)?;
        if let Some(py) = &torch {
            tracing::info!(case = case.name, "measuring the PyTorch twin");
            let t = torch_twin(py, &c, iterations.max(1), threads)?;
            let ours = c["update_samples_epochs_per_sec"]
                .as_f64()
                .unwrap_or(f64::NAN);
            let theirs = t["samples_epochs_per_sec"].as_f64().unwrap_or(f64::NAN);
            c["torch_update_samples_epochs_per_sec"] = json!(theirs);
            c["update_ratio_vs_torch"] = json!(ours / theirs);
            c["torch"] = t;
        }
        cases.push(c);
    }
    let env = env_alone(2000)?;
    // The authors' pipeline on this machine kind, 2 cores (issue 4).
    let reference = json!({
        "reference-control": {"rollout_steps_per_sec": 400.0, "update_samples_epochs_per_sec_1_thread": 3500.0, "update_samples_epochs_per_sec_2_threads": 4950.0, "seconds_per_iteration": 9.5},
        "cuco-codesign": {"rollout_steps_per_sec": 350.0, "update_samples_epochs_per_sec": 3300.0, "seconds_per_iteration": 45.0},
        "env": {"env_steps_per_sec": 490.0, "observation_microseconds": 220.0},
    });
    let out = json!({ "threads": threads, "chunk_rows": chunk_rows, "cases": cases, "env": env, "reference": reference });
    if as_json {
        println!("{out}");
        return Ok(());
    }
    println!("preco bench train ({threads} threads)");
    println!(
        "{:<20} {:>8} {:>12} {:>16} {:>10}",
        "case", "params", "rollout/s", "update smp·ep/s", "s/iter"
    );
    for c in &cases {
        println!(
            "{:<20} {:>8} {:>12.0} {:>16.0} {:>10.2}",
            c["case"].as_str().unwrap_or("?"),
            c["params"],
            c["rollout_steps_per_sec"].as_f64().unwrap_or(f64::NAN),
            c["update_samples_epochs_per_sec"]
                .as_f64()
                .unwrap_or(f64::NAN),
            c["seconds_per_iteration"].as_f64().unwrap_or(f64::NAN)
        );
        if let Some(r) = c["update_ratio_vs_torch"].as_f64() {
            println!(
                "{:<20} PyTorch twin update {:.0} samples·epochs/s: ours is {r:.2}×",
                "",
                c["torch_update_samples_epochs_per_sec"]
                    .as_f64()
                    .unwrap_or(f64::NAN)
            );
        }
    }
    println!(
        "modular env alone: {:.0} steps/s, observation {:.1} µs (reference: 490 steps/s, 220 µs)",
        env["env_steps_per_sec"].as_f64().unwrap_or(f64::NAN),
        env["observation_microseconds"].as_f64().unwrap_or(f64::NAN)
    );
    println!("reference (authors' code, 2 cores): control rollout 400/s, update 3500 (1 thread) / 4950 (2); CuCo rollout 350/s, update 3300");
    Ok(())
}
