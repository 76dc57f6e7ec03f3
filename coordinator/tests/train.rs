//! Training runs: resuming equals an uninterrupted run, bit for bit; a short
//! run lowers the loss and writes its outputs; bad configs are rejected.

mod common;
use common::metrics_without_timings;
use preco_coordinator::{timing_path, TrainConfig, Trainer, CHECKPOINT_FILE};
use preco_learner::DesignBaseline;
use preco_policy::store::TensorFile;
use preco_policy::PolicyConfig;
use std::path::{Path, PathBuf};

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

/// `c` run to its end in the fresh folder `name`: the trainer and the folder.
fn run(name: &str, c: TrainConfig) -> (Trainer, PathBuf) {
    let d = dir(name);
    let mut t = Trainer::new(c, d.clone()).unwrap();
    t.run(|_| {}).unwrap();
    (t, d)
}

/// Resumes the run in `half` to `iterations` and asserts that it ends with
/// the same policy, checkpoint and best design as the run in `whole`, which
/// never stopped; removes both folders.
fn resume_to_the_same_bytes(whole: &Path, half: &Path, iterations: usize) {
    let checkpoint = half.join(CHECKPOINT_FILE);
    let mut rest = Trainer::resume(&checkpoint, half.to_path_buf(), Some(iterations)).unwrap();
    rest.run(|_| {}).unwrap();
    assert_same_bytes(
        whole,
        half,
        &["policy.safetensors", CHECKPOINT_FILE, "best_design.json"],
    );
    std::fs::remove_dir_all(whole).ok();
    std::fs::remove_dir_all(half).ok();
}

/// Asserts that `files` have the same bytes in both run folders; a
/// difference names the checkpoint arrays or metadata that differ.
fn assert_same_bytes(a: &Path, b: &Path, files: &[&str]) {
    for file in files {
        let (x, y) = (std::fs::read(a.join(file)), std::fs::read(b.join(file)));
        let (x, y) = (
            x.unwrap_or_else(|e| panic!("{}: {e}", a.join(file).display())),
            y.unwrap_or_else(|e| panic!("{}: {e}", b.join(file).display())),
        );
        if x == y {
            continue;
        }
        let mut differ = Vec::new();
        if let (Ok(fa), Ok(fb)) = (
            TensorFile::load(&a.join(file)),
            TensorFile::load(&b.join(file)),
        ) {
            for (k, v) in &fa.metadata {
                if fb.metadata.get(k) != Some(v) {
                    differ.push(format!("metadata {k}"));
                }
            }
            for (k, v) in &fa.arrays {
                if fb.arrays.get(k) != Some(v) {
                    differ.push(format!("array {k}"));
                }
            }
            differ.extend(
                fb.arrays
                    .keys()
                    .chain(fb.metadata.keys())
                    .filter(|k| !fa.arrays.contains_key(*k) && !fa.metadata.contains_key(*k))
                    .map(|k| format!("only in {}: {k}", b.display())),
            );
        }
        panic!(
            "{file} differs between {} and {}: {differ:?}",
            a.display(),
            b.display()
        );
    }
}

#[test]
fn two_halves_equal_one_whole_run() {
    let tasks = ["Walker-v0", "UpStepper-v0"];
    // Evaluations every iteration: a run also evaluates at its planned end,
    // so the first half, planned to stop at 2, evaluates iteration 1 where
    // the whole run would not with a longer interval, and its best
    // evaluation (in the checkpoint) and best design could differ.
    let planned = |iterations| {
        let mut c = tiny(&tasks, iterations);
        c.lr_horizon = Some(4);
        c.eval_interval = 1;
        c
    };
    let whole_dir = dir("whole");
    let mut whole = Trainer::new(planned(4), whole_dir.clone()).unwrap();
    whole.run(|_| {}).unwrap();

    let half_dir = dir("half");
    // The first half plans the same 4 iterations (same learning-rate decay)
    // but stops after 2, as a crash would.
    let mut first = Trainer::new(planned(2), half_dir.clone()).unwrap();
    first.run(|_| {}).unwrap();
    drop(first);
    let checkpoint = half_dir.join(CHECKPOINT_FILE);
    let timing: serde_json::Value =
        serde_json::from_slice(&std::fs::read(timing_path(&checkpoint)).unwrap()).unwrap();
    assert_eq!(timing["iteration"], 2);
    let first_wall = timing["wall_seconds"].as_f64().unwrap();
    assert!(first_wall > 0.0, "{timing}");
    let mut second = Trainer::resume(&checkpoint, half_dir.clone(), Some(4)).unwrap();
    assert_eq!(second.iteration(), 2);
    second.run(|_| {}).unwrap();

    assert_eq!(whole.iteration(), 4);
    assert!(
        whole.policy().values().unwrap() == second.policy().values().unwrap(),
        "weights differ"
    );
    // The two runs wrote the same files, byte for byte: the final weights
    // and model card, the checkpoint (weights, optimiser, statistics,
    // episode logs, counters, config) and the best design; the metrics
    // are the same but for the timings.
    assert_same_bytes(
        &whole_dir,
        &half_dir,
        &[
            "policy.safetensors",
            "policy.json",
            CHECKPOINT_FILE,
            "best_design.json",
        ],
    );
    assert_eq!(
        metrics_without_timings(&whole_dir.join("metrics.csv")),
        metrics_without_timings(&half_dir.join("metrics.csv"))
    );
    let f = TensorFile::load(&whole_dir.join(CHECKPOINT_FILE)).unwrap();
    assert_eq!(f.meta("learner/version", &whole_dir).unwrap(), "4");
    // The wall clock went on from the first half's.
    let csv = metrics_without_timings(&half_dir.join("metrics.csv"));
    assert_eq!(csv.len(), 5);
    let wall: Vec<f64> = {
        let text = std::fs::read_to_string(half_dir.join("metrics.csv")).unwrap();
        let mut lines = text.lines();
        let col = lines
            .next()
            .unwrap()
            .split(',')
            .position(|h| h == "wall_seconds")
            .unwrap();
        lines
            .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
            .collect()
    };
    assert!(wall[2] > first_wall, "{wall:?}, first half {first_wall}");
    std::fs::remove_dir_all(&whole_dir).ok();
    std::fs::remove_dir_all(&half_dir).ok();
}

#[test]
fn the_design_weight_holds_for_its_iterations_then_design_rows_count_as_control_rows() {
    // Thrower-v0's episodes last 300 steps: with 320 steps per environment
    // every iteration starts new episodes, so every update has design rows.
    let tasks = ["Thrower-v0"];
    let config = |iterations| {
        let mut c = tiny(&tasks, iterations);
        c.steps_per_task = 960;
        c
    };
    let weights = |name: &str, iterations: usize, w: f64, held: Option<usize>| {
        let mut c = config(iterations);
        c.lr_horizon = Some(3);
        c.ppo.design_weight = w;
        c.ppo.design_weight_iterations = held;
        let d = dir(name);
        let mut t = Trainer::new(c, d.clone()).unwrap();
        t.run(|_| {}).unwrap();
        let v = t.policy().values().unwrap();
        std::fs::remove_dir_all(&d).ok();
        v
    };
    let held_throughout = weights("dw-all", 3, 32.0, None);
    assert_eq!(weights("dw-long", 3, 32.0, Some(3)), held_throughout);
    let reference = weights("dw-one", 3, 1.0, None);
    assert_ne!(reference, held_throughout);
    assert_eq!(weights("dw-none", 3, 32.0, Some(0)), reference);
    let held_two = weights("dw-two", 3, 32.0, Some(2));
    assert_ne!(
        held_two, held_throughout,
        "iteration 2 should weight design rows 1"
    );
    assert_ne!(held_two, reference);

    // The schedule is part of the run: it resumes as planned.
    let planned = |iterations| {
        let mut c = config(iterations);
        c.lr_horizon = Some(3);
        c.eval_interval = 1;
        c.ppo.design_weight = 32.0;
        c.ppo.design_weight_iterations = Some(2);
        c
    };
    let half = dir("dw-half");
    Trainer::new(planned(2), half.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    let mut rest = Trainer::resume(&half.join(CHECKPOINT_FILE), half.clone(), Some(3)).unwrap();
    rest.run(|_| {}).unwrap();
    assert_eq!(rest.policy().values().unwrap(), held_two);
    std::fs::remove_dir_all(&half).ok();
}

#[test]
fn design_rows_wait_for_their_batch_and_a_resumed_run_holds_the_same_ones() {
    // Thrower-v0 with 320 steps per environment: every update has design
    // rows (see the test above).
    let tasks = ["Thrower-v0"];
    let config = |iterations, k: Option<usize>| {
        let mut c = tiny(&tasks, iterations);
        c.steps_per_task = 960;
        c.lr_horizon = Some(4);
        c.eval_interval = 1;
        c.ppo.design_batch_iterations = k;
        c
    };
    let design_head = |t: &Trainer| -> Vec<Vec<f32>> {
        let p = t.policy();
        let values = p.values().unwrap();
        p.names()
            .iter()
            .zip(values)
            .filter(|(n, _)| n.starts_with("design_head."))
            .map(|(_, v)| v)
            .collect()
    };
    let held = |d: &Path| {
        let f = TensorFile::load(&d.join(CHECKPOINT_FILE)).unwrap();
        let meta = |k: &str| {
            f.meta(&format!("learner/held_design/{k}"), d)
                .unwrap()
                .to_string()
        };
        (meta("iterations"), meta("rows").parse::<usize>().unwrap())
    };

    // A batch of one iteration is the reference's update, bit for bit.
    let (reference, d) = run("db-ref", config(3, None));
    std::fs::remove_dir_all(&d).ok();
    let (one, d) = run("db-one", config(3, Some(1)));
    assert_eq!(
        one.policy().values().unwrap(),
        reference.policy().values().unwrap()
    );
    std::fs::remove_dir_all(&d).ok();

    // The first update of a batch of 3 leaves the design head as it was
    // (its rows weigh 0, and Adam has no momentum yet) and holds its rows.
    let initial = design_head(&Trainer::new(config(1, Some(3)), dir("db-fresh")).unwrap());
    let (first, d) = run("db-first", config(1, Some(3)));
    assert_eq!(design_head(&first), initial);
    let (iterations, rows) = held(&d);
    assert_eq!(iterations, "1");
    assert!(rows > 0, "no design rows held");
    std::fs::remove_dir_all(&d).ok();
    // The third trains the design on all of them and holds none.
    let (third, d) = run("db-third", config(3, Some(3)));
    assert_ne!(design_head(&third), initial);
    assert_eq!(held(&d), ("0".to_string(), 0));
    assert_ne!(
        third.policy().values().unwrap(),
        reference.policy().values().unwrap()
    );
    std::fs::remove_dir_all(&d).ok();

    // Stopped after 2 iterations (2 held) and resumed, it gives the same
    // bytes as a run that never stopped.
    let (_, whole) = run("db-whole", config(4, Some(3)));
    let half = dir("db-half");
    Trainer::new(config(2, Some(3)), half.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    assert_eq!(held(&half).0, "2");
    resume_to_the_same_bytes(&whole, &half, 4);
}

#[test]
fn bodies_judged_by_whole_episodes_wait_for_them_and_a_resumed_run_follows_the_same_ones() {
    // Thrower-v0 with 320 steps per environment: each iteration ends the
    // episode its first design row opened and opens the next 20 steps
    // before its end, so every checkpoint holds open episodes.
    let tasks = ["Thrower-v0"];
    let config = |iterations, baseline| {
        let mut c = tiny(&tasks, iterations);
        c.steps_per_task = 960;
        c.lr_horizon = Some(4);
        c.eval_interval = 1;
        c.ppo.design_baseline = baseline;
        c
    };
    let open_rows = |d: &Path| -> usize {
        let f = TensorFile::load(&d.join(CHECKPOINT_FILE)).unwrap();
        f.meta("learner/open_episodes/rows", d)
            .unwrap()
            .parse()
            .unwrap()
    };
    let (whole, whole_dir) = run("ep-whole", config(4, DesignBaseline::Episode));
    assert_eq!(open_rows(&whole_dir), 3, "one open episode per environment");
    let (reference, d) = run("ep-ref", config(4, DesignBaseline::Critic));
    assert_ne!(
        whole.policy().values().unwrap(),
        reference.policy().values().unwrap()
    );
    let f = TensorFile::load(&d.join(CHECKPOINT_FILE)).unwrap();
    assert!(
        !f.metadata
            .keys()
            .any(|k| k.starts_with("learner/open_episodes")),
        "the reference's checkpoint keeps its bytes"
    );
    std::fs::remove_dir_all(&d).ok();

    // Stopped after 2 iterations and resumed, it follows the same episodes
    // to the same bytes as the run that never stopped.
    let half = dir("ep-half");
    Trainer::new(config(2, DesignBaseline::Episode), half.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    assert_eq!(open_rows(&half), 3);
    resume_to_the_same_bytes(&whole_dir, &half, 4);
}

#[test]
fn held_bodies_live_their_episodes_through_a_resume_to_the_same_bytes() {
    // Thrower-v0 (300-step episodes) with 320 steps per environment and
    // bodies living 2 episodes: after one iteration each valid body's first
    // episode has ended and its second, held one runs (decisions D55).
    let config = |iterations| {
        let mut c = tiny(&["Thrower-v0"], iterations);
        c.steps_per_task = 960;
        c.lr_horizon = Some(4);
        c.eval_interval = 1;
        c.ppo.design_baseline = DesignBaseline::Episode;
        c.ppo.body_episodes = Some(2);
        c
    };
    let (_, whole) = run("hold-whole", config(4));
    let half = dir("hold-half");
    Trainer::new(config(1), half.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    let f = TensorFile::load(&half.join(CHECKPOINT_FILE)).unwrap();
    let held: Vec<i64> = (0..3)
        .flat_map(|e| {
            f.i64(&format!("worker/Thrower-v0/env{e}/held"), &[2], &half)
                .unwrap()
                .to_vec()
        })
        .collect();
    assert!(
        held.chunks(2).any(|h| h == [0, 1]),
        "no environment is in a held episode: {held:?}"
    );
    assert!(f.arrays.contains_key("learner/open_episodes/ended"));
    resume_to_the_same_bytes(&whole, &half, 4);

    // Holding needs followed episodes, and something to design.
    let mut c = config(1);
    c.ppo.design_baseline = DesignBaseline::Critic;
    let e = Trainer::new(c, dir("hold-bad")).unwrap_err().to_string();
    assert!(
        e.contains("ppo.body_episodes = 2") && e.contains("episode"),
        "{e}"
    );
    let mut c = config(1);
    c.fixed_robot = Some(vec![vec![3, 3, 3, 3, 3]; 5]);
    let e = Trainer::new(c, dir("hold-bad")).unwrap_err().to_string();
    assert!(
        e.contains("ppo.body_episodes = 2") && e.contains("fixed_robot"),
        "{e}"
    );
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
    // Both runs evaluate the same iterations (see two_halves_equal_one_whole_run).
    config.eval_interval = 1;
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
    assert_same_bytes(
        &whole_dir,
        &half_dir,
        &["policy.safetensors", CHECKPOINT_FILE],
    );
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
