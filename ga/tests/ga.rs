//! End-to-end checks of the GA baseline (release builds; each well under a
//! minute on one core).

use preco_ga::ppo::train_robot;
use preco_ga::{
    GaConfig, GaController, GaRun, InnerConfig, PpoConfig, Progress, CHECKPOINT_FILE, POLICY_FILE,
};
use preco_policy::store::{ArrayData, TensorFile};
use preco_render::{EpisodeGif, View};
use preco_sim::Body;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-ga-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// EvoGym's hand-made 5×5 walker.
fn walker_body() -> Body {
    Body::from_codes(&[
        vec![3, 3, 3, 3, 3],
        vec![3, 3, 3, 3, 3],
        vec![3, 3, 0, 3, 3],
        vec![3, 3, 0, 3, 3],
        vec![3, 3, 0, 3, 3],
    ])
    .unwrap()
}

fn tiny_config() -> GaConfig {
    let mut c = GaConfig::new("Walker-v0");
    c.seed = 5;
    c.population = 4;
    c.max_evaluations = 6;
    c.inner.iterations = 2;
    c.inner.eval_interval = 1;
    c.inner.episode_steps = Some(40);
    c
}

const OUTPUTS: [&str; 4] = [
    "metrics.csv",
    "best_design.json",
    "policy.safetensors",
    CHECKPOINT_FILE,
];

fn outputs(dir: &Path) -> Vec<Vec<u8>> {
    OUTPUTS
        .iter()
        .map(|f| std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")))
        .collect()
}

fn metric_column(dir: &Path, name: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(k).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn inner_ppo_improves_a_walkers_deterministic_return_on_a_tiny_budget() {
    let cfg = InnerConfig {
        task: "Walker-v0".into(),
        iterations: 24,
        eval_interval: 1,
        episode_steps: Some(64),
        ppo: PpoConfig::default(),
    };
    let t = train_robot(&cfg, &walker_body(), 1, 0).unwrap();
    eprintln!("evaluations: {:?}", t.evaluations);
    assert_eq!(t.evaluations.len(), 24);
    let r: Vec<f64> = t.evaluations.iter().map(|e| e.1).collect();
    // Every one of the last five deterministic returns beats all of the
    // first eight, and the last is more than twice the first.
    let early = r[..8].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let late = r[19..].iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        late > early,
        "first eight up to {early}, last five from {late}"
    );
    assert!(r[23] > 2.0 * r[0], "{} vs {}", r[23], r[0]);
    assert_eq!(
        t.fitness,
        t.evaluations
            .iter()
            .map(|e| e.1)
            .fold(f64::NEG_INFINITY, f64::max)
    );
}

#[test]
fn a_tiny_ga_run_ends_after_its_budget_and_repeats_byte_for_byte() {
    let (a, b) = (tmp("det-a"), tmp("det-b"));
    for dir in [&a, &b] {
        let mut run = GaRun::create(tiny_config(), dir.clone()).unwrap();
        let mut reports = Vec::new();
        run.run_to_end(|r| reports.push(r.clone())).unwrap();
        assert_eq!(reports.len(), 6);
        let s = run.state();
        assert!(s.finished);
        assert_eq!((s.trained, s.evaluations, s.seen.len()), (6, 6, 6));
        assert_eq!(s.timesteps, 6 * 2 * 512);
        // Robots are trained in creation order; the best-so-far never falls
        // and ends at least at the first robot's fitness.
        for (k, r) in reports.iter().enumerate() {
            assert_eq!(r.robot, k);
            assert_eq!(r.timesteps, (k as u64 + 1) * 1024);
        }
        let best = s.best.as_ref().unwrap().fitness;
        assert!(best >= reports[0].fitness);
        let eval = metric_column(dir, "eval_score");
        assert!(eval.windows(2).all(|w| w[1] >= w[0]), "{eval:?}");
        assert_eq!(*eval.last().unwrap(), best);
        assert_eq!(metric_column(dir, "timesteps").last(), Some(&6144.0));
        // Generation 0 trains 4 robots; 2 survive (ceil(4·0.6·1/5) = 1 < 2),
        // and 2 children use up the budget.
        assert_eq!(
            metric_column(dir, "generation"),
            vec![0., 0., 0., 0., 1., 1.]
        );
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("best_design.json")).unwrap()).unwrap();
        assert_eq!(json["eval"][0]["return"].as_f64(), Some(best));
        assert_eq!(json["eval"][0]["task"], "Walker-v0");
    }
    assert_eq!(outputs(&a), outputs(&b));
    let mut other = tiny_config();
    other.seed = 6;
    let c = tmp("det-c");
    GaRun::create(other, c.clone())
        .unwrap()
        .run_to_end(|_| {})
        .unwrap();
    assert_ne!(outputs(&a)[0], outputs(&c)[0], "another seed, other robots");
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn survivors_keep_their_fitness_and_children_are_new_mutants() {
    let dir = tmp("breed");
    let mut c = tiny_config();
    c.max_evaluations = 8;
    c.inner.iterations = 1;
    let mut run = GaRun::create(c, dir.clone()).unwrap();
    let mut bred = None;
    while bred.is_none() {
        if let Progress::Bred {
            survivors,
            children,
            ..
        } = run.step().unwrap()
        {
            bred = Some((survivors, children));
        }
    }
    // ceil(4·0.6·(8 − 4 − 1)/7) = ceil(1.03) = 2 survivors, 2 children.
    assert_eq!(bred, Some((2, 2)));
    let s = run.state();
    let fit: Vec<Option<f64>> = s.population.iter().map(|m| m.fitness).collect();
    assert!(fit[0].unwrap() >= fit[1].unwrap());
    assert!(s.population[..2].iter().all(|m| m.survivor));
    assert_eq!(&fit[2..], &[None, None]);
    assert_eq!(
        s.population.iter().map(|m| m.robot).collect::<Vec<_>>()[2..],
        [4, 5]
    );
    let keys: std::collections::HashSet<_> = s.seen.iter().collect();
    assert_eq!(keys.len(), 6);
    // Survivors are the best two of generation 0.
    let mut gen0 = metric_column(&dir, "fitness");
    gen0.sort_by(|a, b| b.total_cmp(a));
    assert_eq!(fit[0], Some(gen0[0]));
    assert_eq!(fit[1], Some(gen0[1]));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_resumed_ga_run_gives_the_same_bytes_as_an_uninterrupted_one() {
    let (whole, parts) = (tmp("whole"), tmp("parts"));
    GaRun::create(tiny_config(), whole.clone())
        .unwrap()
        .run_to_end(|_| {})
        .unwrap();
    {
        // All four of generation 0 train at once: the crash also drops
        // robot 3, trained ahead but not yet recorded.
        let mut run = GaRun::create(tiny_config(), parts.clone())
            .unwrap()
            .with_robots_at_once(NonZeroUsize::new(4).unwrap());
        let mut trained = 0;
        while trained < 3 {
            if let Progress::Trained(_) = run.step().unwrap() {
                trained += 1;
            }
        }
    }
    // A crash after a robot's metrics row but before its checkpoint leaves
    // a row the resumed run must replace.
    let mut csv = std::fs::read_to_string(parts.join("metrics.csv")).unwrap();
    csv.push_str("3,3,0,3072,9,9,9\n");
    std::fs::write(parts.join("metrics.csv"), csv).unwrap();
    let mut run = GaRun::resume(parts.clone()).unwrap();
    assert_eq!(run.state().trained, 3);
    run.run_to_end(|_| {}).unwrap();
    assert_eq!(outputs(&whole), outputs(&parts));
    // Resuming a finished run does nothing.
    let mut again = GaRun::resume(parts.clone()).unwrap();
    assert_eq!(again.step().unwrap(), Progress::Finished);
    for d in [whole, parts] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn robots_trained_in_parallel_give_the_same_bytes_as_one_at_a_time() {
    let dirs: Vec<PathBuf> = [1, 3, 4]
        .iter()
        .map(|&n| {
            let dir = tmp(&format!("at-once-{n}"));
            let mut reports = Vec::new();
            GaRun::create(tiny_config(), dir.clone())
                .unwrap()
                .with_robots_at_once(NonZeroUsize::new(n).unwrap())
                .run_to_end(|r| reports.push(r.robot))
                .unwrap();
            // Recorded in population order whatever the batch.
            assert_eq!(reports, [0, 1, 2, 3, 4, 5], "{n} at once");
            dir
        })
        .collect();
    let one = outputs(&dirs[0]);
    for d in &dirs[1..] {
        assert_eq!(outputs(d), one, "{}", d.display());
    }
    for d in dirs {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn bad_settings_and_bad_checkpoints_are_named() {
    let mut c = tiny_config();
    c.max_evaluations = 3;
    let e = GaRun::create(c, tmp("bad")).unwrap_err().to_string();
    assert!(e.contains("max_evaluations = 3"), "{e}");
    let mut c = tiny_config();
    c.population = 2;
    let e = GaRun::create(c, tmp("bad")).unwrap_err().to_string();
    assert!(e.contains("population = 2"), "{e}");
    let mut c = tiny_config();
    c.inner.task = "Walkr-v0".into();
    let e = GaRun::create(c, tmp("bad")).unwrap_err().to_string();
    assert!(e.contains("Walkr-v0"), "{e}");
    let dir = tmp("badckpt");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(CHECKPOINT_FILE), "{\"format\": 1}").unwrap();
    let e = GaRun::resume(dir.clone()).unwrap_err().to_string();
    assert!(
        e.contains(CHECKPOINT_FILE) && e.contains("not a GA checkpoint"),
        "{e}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn the_best_robot_read_back_replays_the_episode_of_its_fitness_and_draws_it() {
    let dir = tmp("controller");
    let mut run = GaRun::create(tiny_config(), dir.clone()).unwrap();
    run.run_to_end(|_| {}).unwrap();
    let best = run.state().best.clone().unwrap();
    let path = dir.join(POLICY_FILE);
    assert!(GaController::is_ga_policy(&path).unwrap());
    let robot = GaController::load(&path).unwrap();
    assert_eq!(robot.task().name(), "Walker-v0");
    assert_eq!(robot.body().to_codes(), best.body);
    assert_eq!(robot.fitness(), best.fitness);
    // The same episode to the bit, under the run's 40-step limit.
    let mut watched = Vec::new();
    let episode = robot
        .evaluate_watched(|_, steps, total| watched.push((steps, total)))
        .unwrap();
    assert_eq!(episode.total_return.to_bits(), best.fitness.to_bits());
    assert_eq!(episode.steps, best.steps);
    assert_eq!(
        watched.len(),
        best.steps + 1,
        "the first state and every step"
    );
    assert_eq!(watched.last(), Some(&(best.steps, best.fitness)));
    let gif = EpisodeGif::new(View::default(), 4, 1).unwrap();
    let drawn = robot.render_episode(gif).unwrap();
    assert_eq!(drawn.episode, episode);
    assert_eq!(drawn.frames, best.steps + 1);
    assert_eq!(&drawn.gif[..6], b"GIF89a");

    // A PreCo checkpoint is not a GA robot, and a tensor of the wrong shape
    // or a foreign format is refused by name.
    let mut f = TensorFile::load(&path).unwrap();
    f.metadata.remove("format/ga_policy");
    let other = dir.join("other.safetensors");
    f.save(&other).unwrap();
    assert!(!GaController::is_ga_policy(&other).unwrap());
    let mut f = TensorFile::load(&path).unwrap();
    let bias = f.arrays.get_mut("actor/1/bias").unwrap();
    bias.shape = vec![bias.shape[0] - 1];
    if let ArrayData::F32(v) = &mut bias.data {
        v.pop();
    }
    f.save(&other).unwrap();
    let e = GaController::load(&other).unwrap_err().to_string();
    assert!(
        e.contains("actor/1/bias") && e.contains("other.safetensors"),
        "{e}"
    );
    let mut f = TensorFile::load(&path).unwrap();
    f.metadata
        .insert("format/ga_policy".into(), "preco-ga/0".into());
    f.metadata.insert("episode_steps".into(), "0".into());
    f.save(&other).unwrap();
    let e = GaController::load(&other).unwrap_err().to_string();
    assert!(e.contains("preco-ga/0"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}
