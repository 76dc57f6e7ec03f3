//! Rollouts: structure of the trajectories, normalisation, exact resume.

use candle_core::Device;
use preco_actor::{evaluate, TaskWorker, WorkerConfig};
use preco_envs::TaskId;
use preco_policy::store::TensorFile;
use preco_policy::{Policy, PolicyConfig};
use rand::rngs::StdRng;
use rand::SeedableRng;

fn small_policy(other_dim: usize) -> Policy {
    let c = PolicyConfig {
        layers: 1,
        d_model: 16,
        d_ff: 32,
        decoder_hidden: 16,
        ..PolicyConfig::paper(25, other_dim)
    };
    Policy::new(c, 0, &Device::Cpu).unwrap()
}

#[test]
fn trajectories_start_with_design_and_are_normalised() {
    let policy = small_policy(14);
    let mut w = TaskWorker::new(WorkerConfig::new(TaskId::UpStepper, 3, 14)).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let t = w.collect(&policy, 7, 7, 40, &mut rng).unwrap();
    t.validate().unwrap();
    assert_eq!(t.policy_version, 7);
    assert!(
        (0..3).all(|e| t.obs.design[e]),
        "first row of every env is a design step"
    );
    assert!(t.rewards.iter().all(|r| r.abs() <= 10.0));
    // Control rows: tokens normalised and clipped; design rows: reward 0.
    let f = t.obs.token_dim;
    for i in 0..t.len() {
        let row = t.obs.row(i);
        if row.design {
            assert_eq!(t.rewards[i], 0.0);
            assert!(row
                .tokens
                .chunks(f)
                .all(|c| c[45..].iter().all(|&x| x == 0.0)));
        } else {
            assert!(row.tokens.iter().all(|x| x.abs() <= 10.0));
        }
    }
    // Random designs are often invalid: those episodes end at once.
    assert!(t.episodes.iter().all(|e| e.design_success || e.length == 1));
    let wrong = small_policy(2);
    assert!(w
        .collect(&wrong, 0, 0, 1, &mut rng)
        .unwrap_err()
        .to_string()
        .contains("task-vector width"));
}

#[test]
fn a_restored_worker_continues_exactly() {
    let policy = small_policy(2);
    let config = WorkerConfig::new(TaskId::Walker, 2, 2);
    let mut whole = TaskWorker::new(config.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let a1 = whole.collect(&policy, 0, 0, 30, &mut rng).unwrap();
    let a2 = whole.collect(&policy, 0, 0, 30, &mut rng).unwrap();

    let mut half = TaskWorker::new(config.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let b1 = half.collect(&policy, 0, 0, 30, &mut rng).unwrap();
    let mut f = TensorFile::default();
    half.write(&mut f);
    let dir = std::env::temp_dir().join(format!("preco-actor-{}", std::process::id()));
    let path = dir.join("w.safetensors");
    f.save(&path).unwrap();
    drop(half);
    let mut restored =
        TaskWorker::restore(config, &TensorFile::load(&path).unwrap(), &path).unwrap();
    let b2 = restored.collect(&policy, 0, 0, 30, &mut rng).unwrap();
    assert_eq!(a1, b1);
    assert_eq!(
        a2, b2,
        "the second half after restore equals the uninterrupted run"
    );
    assert_eq!(restored.steps(), 120);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_worker_holding_bodies_starts_their_next_episodes_in_control_and_resumes_them_exactly() {
    let policy = small_policy(2);
    let mut config = WorkerConfig::new(TaskId::Walker, 2, 2);
    config.codesign.body_episodes = 2;
    let run = |halves: bool| {
        let mut w = TaskWorker::new(config.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(5);
        let first = w.collect(&policy, 0, 0, 700, &mut rng).unwrap();
        let mut file = TensorFile::default();
        w.write(&mut file);
        if halves {
            let path = std::path::Path::new("held.safetensors");
            let back = TensorFile::from_bytes(&file.to_bytes().unwrap(), path).unwrap();
            w = TaskWorker::restore(config.clone(), &back, path).unwrap();
        }
        let second = w.collect(&policy, 0, 0, 700, &mut rng).unwrap();
        (first, second, file)
    };
    let (first, second, file) = run(false);
    // Some valid design's episode ended and the next one began in control
    // with its body: no design row after the end.
    let e = first.n_envs;
    let held = (0..e).any(|env| {
        (0..first.horizon - 1).any(|step| {
            let i = step * e + env;
            first.masks[i] == 0.0 && !first.obs.design[i] && !first.obs.design[i + e]
        })
    });
    assert!(held, "no held episode in 700 steps");
    let (first_again, second_again, _) = run(true);
    assert_eq!(first, first_again);
    assert_eq!(
        second, second_again,
        "a resumed worker holds the same bodies"
    );

    // A file whose hold the replay does not rebuild is refused by name.
    let path = std::path::Path::new("held.safetensors");
    let mut bad = file.clone();
    bad.insert(
        "worker/Walker-v0/env0/held",
        vec![2],
        preco_policy::store::ArrayData::I64(vec![5, 0]),
    );
    let e = TaskWorker::restore(config.clone(), &bad, path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("env0/held") && e.contains('5'), "{e}");
}

/// A deterministic evaluation of weights initialised from `weights_seed`,
/// with the observation statistics of rollouts sampled from `rollout_seed`
/// (a fixed body, so that every episode runs its control steps instead of
/// ending at an invalid design).
fn evaluation_after(weights_seed: u64, rollout_seed: u64) -> preco_actor::EvalResult {
    let c = PolicyConfig {
        layers: 1,
        d_model: 16,
        d_ff: 32,
        decoder_hidden: 16,
        ..PolicyConfig::paper(25, 2)
    };
    let policy = Policy::new(c, weights_seed, &Device::Cpu).unwrap();
    let mut config = WorkerConfig::new(TaskId::Walker, 2, 2);
    let body = [
        vec![0, 0, 0, 0, 0],
        vec![0, 0, 0, 0, 0],
        vec![3, 3, 3, 3, 3],
        vec![3, 1, 1, 1, 3],
        vec![3, 0, 0, 0, 3],
    ];
    config.fixed_body = Some(preco_sim::Body::from_codes(&body).unwrap());
    let mut w = TaskWorker::new(config.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(rollout_seed);
    w.collect(&policy, 0, 0, 40, &mut rng).unwrap();
    config.n_envs = 1;
    let first = evaluate(&policy, &config, w.obs_stats()).unwrap();
    let again = evaluate(&policy, &config, w.obs_stats()).unwrap();
    assert_eq!(
        first, again,
        "two evaluations of the same weights and statistics"
    );
    first
}

#[test]
fn evaluation_repeats_for_equal_seeds_and_differs_for_different_ones() {
    // Everything rebuilt from the seeds: the same episode, bit for bit.
    let a = evaluation_after(1, 1);
    assert_eq!(a, evaluation_after(1, 1));
    assert!(a.steps > 1 && a.design_success, "{a:?}");
    // Other weights, or statistics from other sampled rollouts, act
    // differently: the evaluation depends on both seeds.
    let other_weights = evaluation_after(2, 1);
    let other_rollouts = evaluation_after(1, 2);
    assert!(
        other_weights.total_return != a.total_return,
        "weights seeds 1 and 2 give the same return {}",
        a.total_return
    );
    assert!(
        other_rollouts.total_return != a.total_return,
        "rollout seeds 1 and 2 give the same return {}",
        a.total_return
    );
}

/// The materials of the design rows of `t`.
fn designed_cells(t: &preco_policy::trajectory::TrajectoryBatch) -> Vec<f32> {
    let n = t.obs.n_cells;
    (0..t.len())
        .filter(|&i| t.obs.design[i])
        .flat_map(|i| t.actions[i * n..(i + 1) * n].iter().copied())
        .collect()
}

#[test]
fn designs_keep_empty_cells_under_the_floor_of_their_iteration_and_none_after_it() {
    let policy = small_policy(14);
    let floored = WorkerConfig {
        empty_floor: Some(preco_policy::EmptyFloor {
            probability: 0.5,
            iterations: 4,
        }),
        ..WorkerConfig::new(TaskId::UpStepper, 8, 14)
    };
    let plain = WorkerConfig::new(TaskId::UpStepper, 8, 14);
    let run = |config: &WorkerConfig, iteration: usize| {
        let mut w = TaskWorker::new(config.clone()).unwrap();
        w.collect(&policy, 0, iteration, 30, &mut StdRng::seed_from_u64(3))
            .unwrap()
    };
    // From the floor's last iteration on, the same bytes as no floor (D60).
    assert_eq!(run(&floored, 4), run(&plain, 4));
    let share = |t| {
        let cells = designed_cells(&t);
        cells.iter().filter(|&&m| m == 0.0).count() as f64 / cells.len() as f64
    };
    let (with, without) = (share(run(&floored, 0)), share(run(&plain, 0)));
    // Half the cells at least, against about a fifth from the fresh policy.
    assert!(with > 0.45 && without < 0.35, "{with} against {without}");
}
