//! The CuCo baseline (decisions D30): the curriculum's hand-over, a tiny run
//! that learns (its updates fit, and on Thrower-v0 its 3×3 stage raises the
//! training return and the share of valid designs), determinism, and
//! resuming mid-stage and across the stage boundary to the same bytes.

mod common;
use common::metrics_without_timings;
use preco_actor::EpisodeFrame;
use preco_coordinator::cuco::{hand_over, CucoConfig, CucoRun, CUCO_FILE};
use preco_coordinator::{IterationReport, TrainConfig, TrainedPolicy, Trainer, CHECKPOINT_FILE};
use preco_envs::{curriculum_canvas, TaskId};
use preco_policy::store::TensorFile;
use preco_policy::{Policy, PolicyConfig};
use preco_sim::Body;
use std::path::{Path, PathBuf};

/// A tiny CuCo run on Walker: 3×3 → 5×5, `iters` iterations per stage.
fn tiny(iters: &[usize]) -> CucoConfig {
    tiny_on(&["Walker-v0"], iters)
}

/// [`tiny`] on other tasks.
fn tiny_on(tasks: &[&str], iters: &[usize]) -> CucoConfig {
    let mut c = TrainConfig::small(tasks.iter().map(|t| t.to_string()).collect());
    c.steps_per_task = 128;
    c.envs_per_task = 4;
    c.eval_interval = 2;
    c.checkpoint_interval = 1;
    c.seed = 7;
    c.policy = PolicyConfig {
        d_model: 16,
        d_ff: 32,
        decoder_hidden: 16,
        ..c.policy
    };
    c.ppo.epochs = 2;
    c.ppo.minibatches = 4;
    CucoConfig::new(c, Some(iters)).unwrap()
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-cuco-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// The files two equal runs must agree on, byte for byte.
const SAME_BYTES: &[&str] = &[
    CHECKPOINT_FILE,
    "policy.safetensors",
    "best_design.json",
    CUCO_FILE,
    "stage-3x3/checkpoint.safetensors",
    "stage-5x5/checkpoint.safetensors",
    "stage-5x5/best_design.json",
];

fn assert_same_run(a: &Path, b: &Path) {
    for f in SAME_BYTES {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
    for f in [
        "metrics.csv",
        "stage-3x3/metrics.csv",
        "stage-5x5/metrics.csv",
    ] {
        assert_eq!(
            metrics_without_timings(&a.join(f)),
            metrics_without_timings(&b.join(f)),
            "{f}"
        );
    }
}

fn values_named(p: &Policy, prefix: &str) -> Vec<Vec<f32>> {
    let v = p.values().unwrap();
    p.names()
        .iter()
        .zip(v)
        .filter(|(n, _)| n.starts_with(prefix))
        .map(|(_, v)| v)
        .collect()
}

/// Runs `config` to its end in a fresh directory; returns the directory,
/// stage 0's last checkpoint and that stage's trainer resumed from it.
fn run_to_the_end(config: &CucoConfig, name: &str) -> (PathBuf, PathBuf, Trainer) {
    let out = dir(name);
    CucoRun::new(config.clone(), out.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    let ck0 = config.stage_dir(&out, 0).join(CHECKPOINT_FILE);
    let t0 = Trainer::resume(&ck0, config.stage_dir(&out, 0), None).unwrap();
    (out, ck0, t0)
}

#[test]
fn the_stage_hand_over_keeps_the_weights_and_pastes_the_body() {
    let config = tiny(&[1, 1]);
    let (_, ck0, t0) = run_to_the_end(&config, "handover");
    assert_eq!(t0.config().width, 3);
    assert_eq!(t0.config().policy.n_cells, 9);
    assert_eq!(t0.iteration(), 1);
    let eval = t0.evaluate().unwrap();
    let next = hand_over(&config, &t0, 1, &dir("handover-next")).unwrap();
    let (p0, p1) = (t0.policy(), next.policy());
    // The NCA, controller and critic weights are kept...
    assert_eq!(values_named(p0, "nca."), values_named(p1, "nca."));
    for (n, (a, b)) in p0
        .names()
        .iter()
        .zip(p0.values().unwrap().iter().zip(p1.values().unwrap()))
    {
        if Policy::depends_on_sequence_length(n) {
            // ...but the position embeddings are new, for 25 tokens.
            assert_eq!(a.len(), 9 * 16, "{n}");
            assert_eq!(b.len(), 25 * 16, "{n}");
            let fresh = Policy::new(
                next.config().policy.clone(),
                next.config().seed,
                p1.device(),
            )
            .unwrap();
            let i = fresh.names().iter().position(|x| x == n).unwrap();
            assert_eq!(&fresh.values().unwrap()[i], &b, "{n}: fresh values");
        } else {
            assert_eq!(a, &b, "{n}");
        }
    }
    // The previous final evaluated body, pasted into the seed's centre.
    let canvas = curriculum_canvas(&eval[0].design, 5, 5);
    let nca = next.config().nca_design.as_ref().unwrap();
    assert_eq!(nca.design_steps, 10);
    assert_eq!(nca.initial_designs["Walker-v0"], canvas.to_codes());
    let w = next.config().worker_config(TaskId::Walker);
    assert_eq!(w.initial_design, Some(canvas.clone()));
    // CuCo's MDP: 10 gated design steps on raw windows.
    assert_eq!(w.codesign.design_steps, 10);
    assert!(w.codesign.growth_gate);
    assert_eq!(w.codesign.design_encoding, preco_envs::DesignEncoding::Raw);
    for r in 0..5 {
        for c in 0..5 {
            let inner = (1..4).contains(&r) && (1..4).contains(&c);
            let expect = if inner {
                eval[0].design.get(r - 1, c - 1)
            } else {
                Body::empty(1, 1).get(0, 0)
            };
            assert_eq!(canvas.get(r, c), expect, "({r}, {c})");
        }
    }
    // A new PPO: iteration 0, fresh Adam, fresh statistics, lr from lr0.
    assert_eq!(next.iteration(), 0);
    let ck = dir("handover-ck").join("c.safetensors");
    next.save_checkpoint(&ck).unwrap();
    let f = TensorFile::load(&ck).unwrap();
    assert_eq!(f.metadata["learner/version"], "0");
    assert_eq!(f.metadata["cuco/stage"], "1");
    assert_eq!(f.i64("adam/step", &[1], &ck).unwrap()[0], 0);
    assert!(f
        .arrays
        .iter()
        .filter(|(k, _)| k.starts_with("adam/m/"))
        .all(|(_, a)| matches!(&a.data, preco_policy::store::ArrayData::F32(v) if v.iter().all(|&x| x == 0.0))));
    let old = TensorFile::load(&ck0).unwrap();
    let count =
        |f: &TensorFile, p: &Path| f.f64("worker/Walker-v0/obs_rms/count", &[1], p).unwrap()[0];
    assert!(
        count(&f, &ck) < count(&old, &ck0),
        "observation statistics start over"
    );
    assert!((next.config().lr_at(0) - config.train.ppo.lr).abs() < 1e-15);
    assert_eq!(next.config().width, 5);
}

#[test]
fn a_tiny_cuco_run_learns_and_its_checkpoint_loads() {
    let mut config = tiny(&[6, 6]);
    config.train.steps_per_task = 512;
    config.train.ppo.epochs = 4;
    config.train.ppo.lr = 3e-3;
    let out = dir("learns");
    let initial = Policy::new(
        config
            .stage_config(0, Default::default())
            .resolved()
            .unwrap()
            .policy,
        config.stage_seed(0),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let mut run = CucoRun::new(config, out.clone()).unwrap();
    let mut reports = Vec::new();
    run.run(|r| reports.push(r.clone())).unwrap();
    // The updates fit their data (both kinds of rows, both stages): the
    // loss of the first minibatch falls in nearly every iteration (at this
    // learning rate one may overshoot)...
    let losses: Vec<(f64, f64)> = reports
        .iter()
        .map(|r| (r.report.update.first_loss, r.report.update.first_loss_after))
        .collect();
    eprintln!("first-minibatch loss before → after: {losses:?}");
    let fitted = losses.iter().filter(|(b, a)| a < b).count();
    assert!(fitted >= 10, "{fitted} of 12 updates fitted: {losses:?}");
    // ...and the designer learns from the advantages: its entropy (summed
    // over the cells) falls in each stage although the entropy bonus pushes
    // it up, and its weights moved.
    for stage in 0..2 {
        let ent: Vec<f64> = reports
            .iter()
            .filter(|r| r.stage == stage && r.report.update.design_entropy.is_finite())
            .map(|r| r.report.update.design_entropy)
            .collect();
        eprintln!("stage {stage} design entropy: {ent:?}");
        assert!(ent.len() >= 2, "stage {stage}: {ent:?}");
        assert!(ent[ent.len() - 1] < ent[0] - 0.1, "stage {stage}: {ent:?}");
    }
    let fin = run.trainer().policy();
    assert_ne!(values_named(fin, "nca."), values_named(&initial, "nca."));
    // The metrics count iterations and timesteps over both stages.
    let m = metrics_without_timings(&out.join("metrics.csv"));
    let col = |name: &str| m[0].iter().position(|h| h == name).unwrap();
    assert_eq!(m.len(), 1 + 12);
    assert_eq!(m[12][col("iteration")], "11");
    assert_eq!(m[12][col("stage")], "1");
    assert_eq!(m[12][col("timesteps")], (12 * 512).to_string());
    // Rows 6 and 7: the last iteration of stage 0, the first of stage 1.
    assert_eq!(m[6][col("stage")], "0");
    assert_eq!(m[6][col("timesteps")], (6 * 512).to_string());
    assert_eq!(m[7][col("stage")], "1");
    assert_eq!(m[7][col("stage_iteration")], "0");
    assert_eq!(m[7][col("timesteps")], (7 * 512).to_string());
    // The best design is a 5×5 body.
    let best: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("best_design.json")).unwrap()).unwrap();
    assert_eq!(best["width"], 5);
    assert_eq!(best["stage"], 1);
    assert_eq!(best["body"].as_array().unwrap().len(), 5);
    // The final checkpoint loads for evaluation: the argmax NCA design in
    // 10 steps, then the controller, as the run's last evaluation did.
    let last = reports.last().unwrap().report.eval_score.unwrap();
    let trained = TrainedPolicy::load(&out.join(CHECKPOINT_FILE)).unwrap();
    let (r, _) = trained.evaluate(TaskId::Walker).unwrap();
    assert_eq!(r.design.width(), 5);
    assert_eq!(r.total_return, last);
    // The same episode watched: the canvas before each of the 10 design
    // steps (from the stage's starting canvas), then the control stage.
    let mut canvases: Vec<(usize, usize, Body)> = Vec::new();
    let (watched, _) = trained
        .evaluate_watched(TaskId::Walker, |frame| {
            if let EpisodeFrame::Design {
                canvas,
                step,
                steps,
            } = frame
            {
                canvases.push((step, steps, canvas.clone()));
            }
        })
        .unwrap();
    assert_eq!(watched.total_return, last);
    let steps: Vec<(usize, usize)> = canvases.iter().map(|c| (c.0, c.1)).collect();
    assert_eq!(steps, (0..10).map(|s| (s, 10)).collect::<Vec<_>>());
    let start = &trained.config.nca_design.as_ref().unwrap().initial_designs["Walker-v0"];
    assert_eq!(&canvases[0].2.to_codes(), start);
    // Its GIF holds a held frame per canvas with a voxel, before the
    // episode's (an invalid body is refused by name, as for any run).
    let designed = canvases.iter().filter(|c| c.2.voxel_count() > 0).count();
    match trained.render_episode(
        TaskId::Walker,
        preco_render::EpisodeGif::with_defaults().unwrap(),
    ) {
        Ok(e) => {
            assert!(e.frames > designed, "{} frames", e.frames);
            let mut options = gif::DecodeOptions::new();
            options.set_color_output(gif::ColorOutput::Indexed);
            let mut decoder = options.read_info(e.gif.as_slice()).unwrap();
            let mut delays = Vec::new();
            while let Some(frame) = decoder.read_next_frame().unwrap() {
                delays.push(frame.delay);
            }
            let held = delays
                .iter()
                .take_while(|d| **d == preco_render::episode::DESIGN_DELAY_CS)
                .count();
            assert_eq!(held, designed, "{delays:?}");
        }
        Err(e) => {
            assert!(!r.design_success, "a valid body failed to render: {e}");
            assert!(e.to_string().contains("body"), "{e}");
        }
    }
    // CuCo-FT: a fine-tune run from it on another task keeps the NCA design
    // MDP, starting from the trained task's canvas, and trains.
    let source_canvas =
        trained.config.nca_design.as_ref().unwrap().initial_designs["Walker-v0"].clone();
    let mut ft = TrainConfig::small(vec!["Climber-v0".into()]);
    ft.iterations = 1;
    ft.steps_per_task = 128;
    ft.envs_per_task = 4;
    let ft_out = dir("finetune");
    let mut t =
        Trainer::finetune_on(ft, ft_out.clone(), &trained, &candle_core::Device::Cpu).unwrap();
    let nca = t.config().nca_design.clone().unwrap();
    assert_eq!(nca.design_steps, 10);
    assert_eq!(nca.initial_designs["Climber-v0"], source_canvas);
    t.run(|_| {}).unwrap();
    assert!(ft_out.join(CHECKPOINT_FILE).exists());
}

#[test]
fn a_cuco_run_learns_to_design_valid_bodies_that_score_in_its_3x3_stage() {
    // Thrower-v0, where a valid body with an untrained controller already
    // scores above an invalid one's 0 (on Walker-v0 early bodies walk
    // backwards, decisions D30), so the designer has something to learn
    // from in a tiny budget: 15 iterations × 1024 steps at 3×3, then one
    // at 5×5 to see the hand-over run. Measured with the CLI twin of this
    // config (`preco train --algo cuco --tasks Thrower-v0 --iterations 16
    // --stage-iterations 15,1 --steps-per-task 1024 --envs-per-task 4
    // --d-model 16 --d-ff 32 --epochs 4 --minibatches 4 --lr 1e-3`) on
    // seeds 1, 2, 3, 7 and 11: the mean training return of the last three
    // 3×3 iterations was 0.24–0.33 against 0.00–0.04 for the first three,
    // and the design success rate 0.64–0.89 against 0.04–0.18.
    let mut c = TrainConfig::small(vec!["Thrower-v0".into()]);
    c.steps_per_task = 1024;
    c.envs_per_task = 4;
    c.eval_interval = 2;
    c.seed = 7;
    c.policy = PolicyConfig {
        d_model: 16,
        d_ff: 32,
        ..c.policy
    };
    c.ppo.epochs = 4;
    c.ppo.minibatches = 4;
    c.ppo.lr = 1e-3;
    let config = CucoConfig::new(c, Some(&[15, 1])).unwrap();
    let out = dir("designs");
    let mut run = CucoRun::new(config, out).unwrap();
    let mut reports = Vec::new();
    run.run(|r| reports.push(r.clone())).unwrap();
    assert_eq!(reports.len(), 16);
    assert_eq!(reports[15].size, 5);
    let stage0: Vec<&IterationReport> = reports
        .iter()
        .filter(|r| r.stage == 0)
        .map(|r| &r.report)
        .collect();
    assert_eq!(stage0.len(), 15);
    let score: Vec<f64> = stage0.iter().map(|r| r.train_score).collect();
    let success: Vec<f64> = stage0.iter().map(|r| r.design_success_rate).collect();
    eprintln!("3×3 training return: {score:?}");
    eprintln!("3×3 design success rate: {success:?}");
    // An iteration in which no episode ended has no score (NaN): the means
    // are over the iterations that have one.
    let mean = |v: &[f64]| {
        let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        assert!(!v.is_empty(), "no finite values");
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(
        mean(&score[12..]) > mean(&score[..3]) + 0.1,
        "training return {score:?}"
    );
    assert!(
        mean(&success[12..]) > mean(&success[..3]) + 0.3,
        "design success rate {success:?}"
    );
}

#[test]
fn a_cuco_run_gives_the_same_bytes_twice_and_resumes_to_them() {
    let config = tiny(&[2, 2]);
    let (a, b) = (dir("same-a"), dir("same-b"));
    // Snapshots of run a as a crash would leave it: mid stage 0 (after
    // iteration 1's checkpoint), just past the boundary (stage 1 begun,
    // nothing of it checkpointed) and mid stage 1.
    let snaps = [
        (1usize, dir("snap-mid0")),
        (2, dir("snap-boundary")),
        (3, dir("snap-mid1")),
    ];
    let mut run = CucoRun::new(config.clone(), a.clone()).unwrap();
    run.run(|r| {
        for (at, d) in &snaps {
            if r.iteration == *at {
                copy_dir(&a, d);
            }
        }
    })
    .unwrap();
    CucoRun::new(config, b.clone())
        .unwrap()
        .run(|_| {})
        .unwrap();
    assert_same_run(&a, &b);
    for (at, d) in &snaps {
        let mut resumed = CucoRun::resume(d.clone()).unwrap();
        assert_eq!(resumed.iteration(), *at, "{}", d.display());
        resumed.run(|_| {}).unwrap();
        assert_same_run(&a, d);
    }
}

/// CuCo's Thrower-v0 exception (decisions D49): the task vector reaches the
/// decoders through task encoders; other tasks keep the plain network, and a
/// config file's learned σ carries through the curriculum, fresh (σ = 1) for
/// each stage's positions as the position embeddings are.
#[test]
fn cuco_reads_throwers_task_vector_through_task_encoders_and_a_learned_sigma_trains() {
    let flags = |c: &CucoConfig| {
        let p = &c.train.policy;
        (p.learned_action_std, p.other_encoder)
    };
    assert_eq!(flags(&tiny(&[1, 1])), (false, false));
    assert_eq!(
        flags(&tiny_on(&["Walker-v0", "Thrower-v0"], &[1, 1])),
        (false, true)
    );

    let mut train = tiny_on(&["Thrower-v0"], &[2, 1]).train;
    train.policy.learned_action_std = true;
    let config = CucoConfig::new(train, Some(&[2, 1])).unwrap();
    assert_eq!(flags(&config), (true, true));
    let (out, _, t0) = run_to_the_end(&config, "thrower");
    let log_std = values_named(t0.policy(), "control_log_std");
    assert_eq!(log_std.len(), 1);
    assert_eq!(log_std[0].len(), 9);
    assert!(
        log_std[0].iter().any(|&l| l != 0.0),
        "two updates leave log σ where it started: {log_std:?}"
    );
    let encoders = values_named(t0.policy(), "actor_task_encoder.");
    assert_eq!(encoders.len(), 4);
    assert_eq!(values_named(t0.policy(), "critic_task_encoder.").len(), 4);
    let fresh = Policy::new(
        t0.config().policy.clone(),
        t0.config().seed,
        t0.policy().device(),
    )
    .unwrap();
    assert_ne!(
        encoders,
        values_named(&fresh, "actor_task_encoder."),
        "the task encoder trains"
    );
    let next = hand_over(&config, &t0, 1, &dir("thrower-next")).unwrap();
    assert_eq!(
        values_named(next.policy(), "control_log_std"),
        vec![vec![0.0f32; 25]]
    );
    assert_eq!(encoders, values_named(next.policy(), "actor_task_encoder."));
    let done = TrainedPolicy::load(&out.join(CHECKPOINT_FILE)).unwrap();
    assert!(done.config.policy.other_encoder && done.config.policy.learned_action_std);
    assert!(done
        .policy
        .names()
        .iter()
        .any(|n| n == "actor_task_encoder.l1.weight"));
}
