//! Training runs: resuming equals an uninterrupted run, bit for bit; a short
//! run lowers the loss and writes its outputs; bad configs are rejected.

use preco_coordinator::{TrainConfig, Trainer, CHECKPOINT_FILE};
use preco_policy::store::TensorFile;
use preco_policy::PolicyConfig;
use std::path::PathBuf;

fn tiny(tasks: &[&str], iterations: usize) -> TrainConfig {
    let mut c = TrainConfig::small(tasks.iter().map(|s| s.to_string()).collect());
    c.iterations = iterations;
    c.steps_per_task = 96;
    c.envs_per_task = 3;
    c.eval_interval = 2;
    c.checkpoint_interval = 1;
    c.policy = PolicyConfig {
        layers: 1,
        d_model: 16,
        d_ff: 32,
        decoder_hidden: 16,
        ..c.policy
    };
    c.ppo.epochs = 2;
    c.ppo.minibatches = 4;
    c
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-train-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

#[test]
fn two_halves_equal_one_whole_run() {
    let tasks = ["Walker-v0", "UpStepper-v0"];
    let whole_dir = dir("whole");
    let mut whole_config = tiny(&tasks, 4);
    whole_config.lr_horizon = Some(4);
    let mut whole = Trainer::new(whole_config, whole_dir.clone()).unwrap();
    whole.run(|_| {}).unwrap();

    let half_dir = dir("half");
    // The first half plans the same 4 iterations (same learning-rate decay)
    // but stops after 2, as a crash would.
    let mut half_config = tiny(&tasks, 2);
    half_config.lr_horizon = Some(4);
    let mut first = Trainer::new(half_config, half_dir.clone()).unwrap();
    first.run(|_| {}).unwrap();
    drop(first);
    let mut second =
        Trainer::resume(&half_dir.join(CHECKPOINT_FILE), half_dir.clone(), Some(4)).unwrap();
    assert_eq!(second.iteration(), 2);
    second.run(|_| {}).unwrap();

    assert_eq!(whole.iteration(), 4);
    assert!(
        whole.policy().values().unwrap() == second.policy().values().unwrap(),
        "weights differ"
    );
    // The final weights files are the same bytes, and the checkpoints hold
    // the same arrays (optimiser, statistics, episode logs) and metadata,
    // wall-clock time aside, and the best evaluation: the first half ran the
    // evaluation every run makes at its planned end, the whole run did not.
    let bytes = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert!(bytes(&whole_dir, "policy.safetensors") == bytes(&half_dir, "policy.safetensors"));
    let load = |d: &std::path::Path| {
        let mut f = TensorFile::load(&d.join(CHECKPOINT_FILE)).unwrap();
        f.arrays.remove("train/wall_seconds");
        f.arrays.remove("train/best_eval");
        f
    };
    let (ca, cb) = (load(&whole_dir), load(&half_dir));
    assert_eq!(ca.metadata, cb.metadata);
    assert_eq!(ca.arrays.len(), cb.arrays.len());
    for (name, x) in &ca.arrays {
        assert!(
            cb.arrays.get(name) == Some(x),
            "checkpoint array {name} differs"
        );
    }
    assert_eq!(ca.meta("learner/version", &whole_dir).unwrap(), "4");
    std::fs::remove_dir_all(&whole_dir).ok();
    std::fs::remove_dir_all(&half_dir).ok();
}

/// A change that spoils a config.
type Spoil = fn(&mut TrainConfig);

#[test]
fn bad_ppo_settings_are_refused_naming_the_field() {
    let cases: [(&str, Spoil); 6] = [
        ("ppo.epochs", |c| c.ppo.epochs = 0),
        ("ppo.minibatches", |c| c.ppo.minibatches = 0),
        ("ppo.lr", |c| c.ppo.lr = f64::NAN),
        ("ppo.lr", |c| c.ppo.lr = -1.0),
        ("ppo.clip", |c| c.ppo.clip = 0.0),
        ("ppo.gamma", |c| c.ppo.gamma = 1.5),
    ];
    for (field, spoil) in cases {
        let mut c = tiny(&["Walker-v0"], 1);
        spoil(&mut c);
        let e = Trainer::new(c, dir("bad-ppo")).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
}

#[test]
fn a_lagged_run_resumes_exactly_and_differs_from_a_synchronous_one() {
    let tasks = ["Walker-v0"];
    let mut config = tiny(&tasks, 4);
    config.lr_horizon = Some(4);
    config.max_policy_lag = 1;
    let whole_dir = dir("lag-whole");
    let mut whole = Trainer::new(config.clone(), whole_dir.clone()).unwrap();
    whole.run(|_| {}).unwrap();
    let half_dir = dir("lag-half");
    let mut half = config.clone();
    half.iterations = 2;
    Trainer::new(half, half_dir.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    let mut second =
        Trainer::resume(&half_dir.join(CHECKPOINT_FILE), half_dir.clone(), Some(4)).unwrap();
    second.run(|_| {}).unwrap();
    assert!(whole.policy().values().unwrap() == second.policy().values().unwrap());
    let sync_dir = dir("lag-sync");
    let mut sync = config;
    sync.max_policy_lag = 0;
    let mut sync = Trainer::new(sync, sync_dir.clone()).unwrap();
    sync.run(|_| {}).unwrap();
    assert!(whole.policy().values().unwrap() != sync.policy().values().unwrap());
    for d in [whole_dir, half_dir, sync_dir] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn a_short_run_lowers_the_loss_on_its_data() {
    let d = dir("loss");
    let mut c = tiny(&["Walker-v0"], 3);
    c.ppo.epochs = 4;
    let mut t = Trainer::new(c, d.clone()).unwrap();
    let mut reports = Vec::new();
    t.run(|r| reports.push(r.clone())).unwrap();
    assert_eq!(reports.len(), 3);
    for r in &reports {
        assert!(
            r.update.first_loss_after < r.update.first_loss,
            "iteration {}: loss {} → {}",
            r.iteration,
            r.update.first_loss,
            r.update.first_loss_after
        );
        assert_eq!(r.update.samples, 96);
    }
    assert!(reports[0].eval_score.is_some() && reports[2].eval_score.is_some());
    let csv = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "header and 3 rows");
    assert!(csv.lines().next().unwrap().contains("eval/Walker-v0"));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn bad_configs_are_rejected() {
    let e = Trainer::new(tiny(&["Walker-v9"], 1), dir("bad"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("Walker-v9"), "{e}");
    let mut c = tiny(&["Walker-v0"], 1);
    c.envs_per_task = 5;
    let e = Trainer::new(c, dir("bad")).unwrap_err().to_string();
    assert!(e.contains("multiple of envs_per_task"), "{e}");
    let e = Trainer::new(tiny(&["Walker-v0", "Walker-v0"], 1), dir("bad"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("twice"), "{e}");
    let p = dir("nockpt").join("missing.safetensors");
    assert!(Trainer::resume(&p, dir("nockpt"), None)
        .unwrap_err()
        .to_string()
        .contains("missing.safetensors"));
}

#[test]
fn zero_shot_statistics_pool_tasks_of_the_same_family() {
    use candle_core::Device;
    use preco_coordinator::{StatsSource, TrainedPolicy};
    use preco_envs::TaskId;
    use preco_policy::{Policy, RunningMeanStd};
    let config = tiny(&["Walker-v0", "UpStepper-v0"], 1);
    let pc = PolicyConfig {
        other_dim: 14,
        n_cells: 25,
        ..config.policy.clone()
    };
    let n = 25 * 9;
    let stats = |k: usize, m: f64| RunningMeanStd {
        mean: vec![m; n + k],
        var: vec![1.0; n + k],
        count: 100.0,
    };
    let tp = TrainedPolicy {
        policy: Policy::new(pc, 0, &Device::Cpu).unwrap(),
        config,
        stats: vec![
            (TaskId::Walker, stats(2, 1.0)),
            (TaskId::UpStepper, stats(14, 3.0)),
        ],
        iteration: 0,
    };
    assert_eq!(tp.stats_for(TaskId::UpStepper).1, StatsSource::Own);
    let (s, source) = tp.stats_for(TaskId::Hurdler);
    assert_eq!(
        source,
        StatsSource::Pooled(vec!["Walker-v0", "UpStepper-v0"])
    );
    // Control tokens and the COM velocity: both tasks, equal counts: mean 2,
    // variance 1 within + 1 between.
    for i in [0, n - 1, n, n + 1] {
        assert!(
            (s.mean[i] - 2.0).abs() < 1e-12 && (s.var[i] - 2.0).abs() < 1e-12,
            "element {i}"
        );
    }
    // Orientation and floor: only UpStepper has them.
    for i in [n + 2, n + 13] {
        assert!(
            (s.mean[i] - 3.0).abs() < 1e-12 && (s.var[i] - 1.0).abs() < 1e-12,
            "element {i}"
        );
    }
    // A package task shares only the control-token statistics.
    let (p, _) = tp.stats_for(TaskId::Pusher);
    assert!((p.mean[0] - 2.0).abs() < 1e-12);
    assert_eq!((p.mean[n], p.var[n]), (0.0, 1.0));
}
