//! MeCo runs: a tiny run adapts every task, a small one raises every task's
//! deterministic return, a seeded run gives the same bytes twice, a
//! resumed run equals the uninterrupted one, one task at meta-lr 1 is plain
//! PPO, the checkpoint loads as a trained policy, and a checkpoint whose
//! weights are not its config's network is refused.

mod common;
use common::{metrics_without_timings, walker_body};
use preco_coordinator::meco::{MecoReport, MecoSettings, MecoTrainer, MECO_META};
use preco_coordinator::{TrainConfig, TrainedPolicy, Trainer, CHECKPOINT_FILE};
use preco_envs::TaskId;
use preco_policy::store::TensorFile;
use preco_policy::PolicyConfig;
use std::path::{Path, PathBuf};

const TASKS: [&str; 2] = ["Walker-v0", "UpStepper-v0"];

/// A tiny run on `tasks` of `outer` outer steps.
fn tiny(tasks: &[&str], outer: usize) -> TrainConfig {
    let mut c = TrainConfig::small(tasks.iter().map(|s| s.to_string()).collect());
    c.iterations = outer;
    c.steps_per_task = 96;
    c.envs_per_task = 3;
    c.eval_interval = 1;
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

fn inner(n: usize) -> MecoSettings {
    MecoSettings {
        inner_iterations: n,
        meta_lr: 0.25,
    }
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-meco-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

/// Asserts that `files` have the same bytes in both run folders, naming the
/// checkpoint entries that differ.
fn assert_same_bytes(a: &Path, b: &Path, files: &[&str]) {
    for file in files {
        let x = std::fs::read(a.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let y = std::fs::read(b.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        if x == y {
            continue;
        }
        let mut differ = Vec::new();
        if let (Ok(fa), Ok(fb)) = (
            TensorFile::load(&a.join(file)),
            TensorFile::load(&b.join(file)),
        ) {
            differ.extend(
                fa.metadata
                    .iter()
                    .filter(|(k, v)| fb.metadata.get(*k) != Some(v))
                    .map(|(k, _)| format!("metadata {k}")),
            );
            differ.extend(
                fa.arrays
                    .iter()
                    .filter(|(k, v)| fb.arrays.get(*k) != Some(v))
                    .map(|(k, _)| format!("array {k}")),
            );
        }
        panic!(
            "{file} differs between {} and {}: {differ:?}",
            a.display(),
            b.display()
        );
    }
}

fn run(config: TrainConfig, settings: MecoSettings, out: &Path) -> (MecoTrainer, Vec<MecoReport>) {
    let mut t = MecoTrainer::new(config, settings, out.to_path_buf()).unwrap();
    let mut reports = Vec::new();
    t.run(|r| reports.push(r.clone())).unwrap();
    (t, reports)
}

#[test]
fn a_seeded_meco_run_gives_the_same_bytes_twice_and_resumes_to_them() {
    let (a, b, h) = (dir("seed-a"), dir("seed-b"), dir("seed-half"));
    let (ta, reports) = run(tiny(&TASKS, 3), inner(2), &a);
    let (tb, _) = run(tiny(&TASKS, 3), inner(2), &b);
    assert!(ta.policy().values().unwrap() == tb.policy().values().unwrap());
    let files = [
        CHECKPOINT_FILE,
        "policy.safetensors",
        "policy.json",
        "best_design.json",
    ];
    assert_same_bytes(&a, &b, &files);
    assert_eq!(
        metrics_without_timings(&a.join("metrics.csv")),
        metrics_without_timings(&b.join("metrics.csv"))
    );
    // Timesteps count every inner iteration of every task: 2 tasks × 2
    // inner iterations × 96 steps per outer step.
    let steps: Vec<u64> = reports.iter().map(|r| r.report.timesteps).collect();
    assert_eq!(steps, vec![384, 768, 1152]);
    assert_eq!(reports[2].policy_iterations, 12);
    assert!(reports.iter().all(|r| r.meta_step_norm > 0.0));

    // Stop after 1 outer step (as a crash would), resume to 3.
    // The first half plans 3 outer steps' learning-rate decay.
    let mut half = tiny(&TASKS, 3);
    half.iterations = 1;
    half.lr_horizon = Some(3);
    let mut whole_cfg = tiny(&TASKS, 3);
    whole_cfg.lr_horizon = Some(3);
    let w = dir("seed-whole");
    let (tw, _) = run(whole_cfg, inner(2), &w);
    run(half, inner(2), &h);
    let mut second = MecoTrainer::resume(&h.join(CHECKPOINT_FILE), h.clone(), Some(3)).unwrap();
    assert_eq!(second.iteration(), 1);
    second.run(|_| {}).unwrap();
    assert!(tw.policy().values().unwrap() == second.policy().values().unwrap());
    assert_same_bytes(&w, &h, &files);
    assert_eq!(
        metrics_without_timings(&w.join("metrics.csv")),
        metrics_without_timings(&h.join("metrics.csv"))
    );
    // Another seed is another run.
    let mut other = tiny(&TASKS, 1);
    other.seed = 1;
    let o = dir("seed-other");
    let (to, _) = run(other, inner(2), &o);
    let mut first = MecoTrainer::new(tiny(&TASKS, 1), inner(2), dir("seed-first")).unwrap();
    first.step().unwrap();
    assert!(to.policy().values().unwrap() != first.policy().values().unwrap());
    for d in [a, b, h, w, o, dir("seed-first")] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn meco_on_one_task_at_meta_lr_one_is_plain_ppo() {
    // One task, θ ← θ'_1: the outer step is the inner loop, which must be
    // exactly a PreCo run of as many iterations (same streams, learning
    // rates, fresh optimiser, statistics).
    // The horizon counts outer steps for MeCo, iterations for PreCo: both
    // decay over the same 3 PPO iterations.
    let mut c = tiny(&["Walker-v0"], 1);
    c.lr_horizon = Some(1);
    let settings = MecoSettings {
        inner_iterations: 3,
        meta_lr: 1.0,
    };
    let mut meco = MecoTrainer::new(c.clone(), settings, dir("one-meco")).unwrap();
    let r = meco.step().unwrap();
    let mut ppo = c;
    ppo.iterations = 3;
    ppo.lr_horizon = Some(3);
    let mut trainer = Trainer::new(ppo, dir("one-ppo")).unwrap();
    let mut timesteps = 0;
    for _ in 0..3 {
        timesteps = trainer.step().unwrap().timesteps;
    }
    assert!(meco.policy().values().unwrap() == trainer.policy().values().unwrap());
    assert_eq!(r.report.timesteps, timesteps);
    // At meta-lr 0.25 θ moves a quarter of the way.
    let mut c = tiny(&["Walker-v0"], 1);
    c.lr_horizon = Some(1);
    let mut quarter = MecoTrainer::new(
        c,
        MecoSettings {
            inner_iterations: 3,
            meta_lr: 0.25,
        },
        dir("one-quarter"),
    )
    .unwrap();
    let theta0 = quarter.policy().values().unwrap();
    quarter.step().unwrap();
    let adapted = trainer.policy().values().unwrap();
    for (p, t) in quarter.policy().values().unwrap().iter().enumerate() {
        for (i, &x) in t.iter().enumerate() {
            let t0 = f64::from(theta0[p][i]);
            let want = (t0 + 0.25 * (f64::from(adapted[p][i]) - t0)) as f32;
            assert_eq!(x, want, "parameter {p}[{i}]");
        }
    }
}

#[test]
fn a_meco_checkpoint_loads_as_a_trained_policy() {
    let d = dir("load");
    let (t, _) = run(tiny(&TASKS, 1), inner(1), &d);
    let path = d.join(CHECKPOINT_FILE);
    let trained = TrainedPolicy::load(&path).unwrap();
    assert!(trained.policy.values().unwrap() == t.policy().values().unwrap());
    assert_eq!(trained.iteration, 1);
    assert_eq!(trained.config.tasks, TASKS.map(String::from).to_vec());
    let tasks: Vec<TaskId> = trained.stats.iter().map(|(t, _)| *t).collect();
    assert_eq!(tasks, vec![TaskId::Walker, TaskId::UpStepper]);
    // Each task kept statistics of its own inner loops.
    assert!(trained.stats.iter().all(|(_, s)| s.count > 1.0));
    assert!(trained.stats[0].1.mean != trained.stats[1].1.mean);
    // It evaluates on a trained task as the run did, and zero-shot.
    let (r, _) = trained.evaluate(TaskId::Walker).unwrap();
    let ours = t.evaluate().unwrap();
    assert_eq!(r.total_return, ours[0].total_return);
    trained.evaluate(TaskId::BridgeWalker).unwrap();
    // Fine-tuning (PreCo-FT's path, here MeCo-FT) starts from θ.
    let ft_dir = dir("load-ft");
    let mut ft = Trainer::finetune_on(
        tiny(&["BridgeWalker-v0"], 1),
        ft_dir.clone(),
        &trained,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert!(ft.policy().values().unwrap() == t.policy().values().unwrap());
    ft.run(|_| {}).unwrap();
    std::fs::remove_dir_all(&ft_dir).ok();
    // A plain PreCo resume refuses it; MeCo's resume refuses a PreCo one.
    assert!(TensorFile::load(&path)
        .unwrap()
        .metadata
        .contains_key(MECO_META));
    assert!(Trainer::resume(&path, d.clone(), None).is_err());
    let p = dir("load-preco");
    let mut preco = Trainer::new(tiny(&["Walker-v0"], 1), p.clone()).unwrap();
    preco.run(|_| {}).unwrap();
    let e = MecoTrainer::resume(&p.join(CHECKPOINT_FILE), p.clone(), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains(MECO_META) && e.contains(CHECKPOINT_FILE), "{e}");
    for d in [d, p] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn bad_meco_runs_are_refused_naming_the_setting() {
    let mut c = tiny(&TASKS, 1);
    c.max_policy_lag = 1;
    let e = MecoTrainer::new(c, inner(1), dir("bad")).unwrap_err();
    assert!(e.to_string().contains("max_policy_lag"), "{e}");
    let e = MecoTrainer::new(tiny(&TASKS, 1), inner(0), dir("bad")).unwrap_err();
    assert!(e.to_string().contains("inner_iterations"), "{e}");
    let e = MecoTrainer::new(tiny(&["Walker-v9"], 1), inner(1), dir("bad")).unwrap_err();
    assert!(e.to_string().contains("Walker-v9"), "{e}");
}

#[test]
fn a_checkpoint_whose_weights_are_not_the_network_its_config_names_is_refused() {
    // `train/config` says d_ff 48; the weights were built with 32.
    let widen = |ckpt: &Path| {
        let mut f = TensorFile::load(ckpt).unwrap();
        let mut config: serde_json::Value =
            serde_json::from_str(&f.metadata["train/config"]).unwrap();
        assert_eq!(config["policy"]["d_ff"], 32);
        config["policy"]["d_ff"] = 48.into();
        f.metadata.insert("train/config".into(), config.to_string());
        f.save(ckpt).unwrap();
    };
    let refused = |e: String| {
        assert!(
            e.contains("differs from `train/config`") && e.contains(CHECKPOINT_FILE),
            "{e}"
        );
    };
    let (m, p) = (dir("mismatch-meco"), dir("mismatch-ppo"));
    run(tiny(&TASKS, 1), inner(1), &m);
    widen(&m.join(CHECKPOINT_FILE));
    let e = MecoTrainer::resume(&m.join(CHECKPOINT_FILE), m.clone(), Some(2)).err();
    refused(
        e.expect("a MeCo checkpoint with other weights resumed")
            .to_string(),
    );

    Trainer::new(tiny(&TASKS, 1), p.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    widen(&p.join(CHECKPOINT_FILE));
    let e = Trainer::resume(&p.join(CHECKPOINT_FILE), p.clone(), Some(2)).err();
    refused(
        e.expect("a PPO checkpoint with other weights resumed")
            .to_string(),
    );
    for d in [m, p] {
        std::fs::remove_dir_all(d).ok();
    }
}

/// One column of a metrics file, by header name.
fn column(dir: &Path, name: &str) -> Vec<String> {
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    lines
        .map(|l| l.split(',').nth(col).unwrap_or("").to_string())
        .collect()
}

#[test]
fn a_tiny_meco_run_adapts_every_task_and_writes_its_outputs() {
    let d = dir("tiny");
    let mut c = tiny(&TASKS, 3);
    c.ppo.epochs = 4;
    let (t, reports) = run(c, inner(2), &d);
    assert_eq!(t.iteration(), 3);
    assert_eq!(reports.len(), 3);
    for r in &reports {
        assert_eq!(r.inner.len(), 2);
        for task in &r.inner {
            assert_eq!(task.updates.len(), 2);
            // Every inner PPO update fits its task's fresh data: the first
            // minibatch's loss is lower after the update's steps.
            for (i, u) in task.updates.iter().enumerate() {
                assert!(
                    u.first_loss_after < u.first_loss,
                    "outer {} {} inner {i}: loss {} → {}",
                    r.report.iteration,
                    task.task,
                    u.first_loss,
                    u.first_loss_after
                );
                assert_eq!(u.samples, 96);
            }
        }
        assert!(r.meta_step_norm > 0.0 && r.meta_step_norm.is_finite());
        let e = r.report.eval_score.expect("evaluated every outer step");
        assert!(e.is_finite());
        assert_eq!(r.report.eval.len(), 2);
    }
    // The inner learning rate decays over the run: outer step j starts at
    // lr0·(1 − j/3).
    let lr0 = t.config().ppo.lr;
    for (j, r) in reports.iter().enumerate() {
        assert!((r.report.update.lr - lr0 * (1.0 - j as f64 / 3.0)).abs() < 1e-15);
        let inner_lrs: Vec<f64> = r.inner[0].updates.iter().map(|u| u.lr).collect();
        let want = [
            lr0 * (1.0 - (2 * j) as f64 / 6.0),
            lr0 * (1.0 - (2 * j + 1) as f64 / 6.0),
        ];
        assert!(
            inner_lrs
                .iter()
                .zip(want)
                .all(|(a, b)| (a - b).abs() < 1e-15),
            "{inner_lrs:?} vs {want:?}"
        );
    }
    // metrics.csv: one row per outer step with the columns `preco
    // experiment` reads.
    assert_eq!(column(&d, "iteration"), ["0", "1", "2"]);
    assert_eq!(column(&d, "timesteps"), ["384", "768", "1152"]);
    assert_eq!(column(&d, "policy_iterations"), ["4", "8", "12"]);
    let eval: Vec<f64> = column(&d, "eval_score")
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(eval.len(), 3);
    let per_task = column(&d, "eval/UpStepper-v0");
    assert!(per_task.iter().all(|s| s.parse::<f64>().is_ok()));
    // best_design.json in the Trainer's schema, at the best evaluation.
    let best: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("best_design.json")).unwrap()).unwrap();
    let best_it = best["iteration"].as_u64().unwrap() as usize;
    let top = eval.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(eval[best_it], top);
    assert_eq!(best["body"].as_array().unwrap().len(), 5);
    assert_eq!(best["eval"].as_array().unwrap().len(), 2);
    assert!(best["eval"][0]["task"] == "Walker-v0");
    // The final θ.
    let p = preco_policy::Policy::load(&d.join("policy.safetensors"), &candle_core::Device::Cpu)
        .unwrap();
    assert!(p.values().unwrap() == t.policy().values().unwrap());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_meco_run_raises_every_tasks_deterministic_return_on_a_small_budget() {
    // A walker body fixed on both tasks, so 8 outer steps (2 inner PPO
    // iterations × 1024 steps per task each) are enough to see the control
    // learn: the reference-small network at lr 1e-3 (above the presets',
    // to learn in this budget).
    let d = dir("improves");
    let mut c = tiny(&TASKS, 8);
    c.fixed_robot = Some(walker_body());
    c.steps_per_task = 1024;
    c.envs_per_task = 4;
    c.ppo.epochs = 4;
    c.ppo.lr = 1e-3;
    c.policy = PolicyConfig {
        d_model: 64,
        d_ff: 128,
        decoder_hidden: 64,
        ..c.policy
    };
    let (_, reports) = run(c, inner(2), &d);
    assert_eq!(reports.len(), 8);
    for (k, task) in TASKS.iter().enumerate() {
        let r: Vec<f64> = reports
            .iter()
            .map(|r| {
                assert_eq!(r.report.eval[k].0, *task);
                r.report.eval[k].1
            })
            .collect();
        eprintln!("{task}: {r:?}");
        // The last three evaluations average at least 0.05 above the best
        // of the first three (which are within 0.02 of 0), and the last is
        // above 0.1.
        let early = r[..3].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let late = r[5..].iter().sum::<f64>() / 3.0;
        assert!(late > early + 0.05, "{task}: {r:?}");
        assert!(r[7] > 0.1, "{task}: {r:?}");
    }
}
