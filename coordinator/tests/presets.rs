//! The presets' learning-rate schedules (decisions D34): the small preset's
//! main job is the first 60 iterations of a 150-iteration decay; a run that
//! names its iterations decays over them, as the reference does. The small
//! preset weights design rows 32× on several tasks and 1× on one (D33, D37),
//! throughout unless a run says for how long (D36). An invalid sampled
//! design ends its episode unless a run says otherwise (D44).

use preco_coordinator::{
    small_design_weight, Preset, RunSpec, TrainConfig, SMALL_DESIGN_WEIGHT, SMALL_LR_HORIZON,
};
use preco_envs::{InvalidDesign, TaskId};
use preco_learner::{DesignBaseline, ValueClip};

fn spec(preset: Preset) -> RunSpec {
    RunSpec {
        tasks: vec!["Walker-v0".into()],
        preset,
        ..RunSpec::default()
    }
}

#[test]
fn the_main_job_runs_60_iterations_of_a_150_iteration_decay() {
    let c = spec(Preset::Small).to_config(None);
    assert_eq!((c.iterations, c.steps_per_task), (60, 2048));
    assert_eq!(c.lr_horizon, Some(SMALL_LR_HORIZON));
    assert_eq!(SMALL_LR_HORIZON, 150);
    // At the last iteration the rate is still 61 % of its start.
    let last = c.lr_at(c.iterations - 1) / c.ppo.lr;
    assert!((last - (1.0 - 59.0 / 150.0)).abs() < 1e-12, "{last}");
}

#[test]
fn a_preset_run_that_names_its_iterations_decays_over_them() {
    let mut s = spec(Preset::Small);
    s.iterations = Some(300);
    let c = s.to_config(None);
    assert_eq!(c.lr_horizon, None);
    assert_eq!(c.lr_decay_horizon(), 300);
    s.iterations = Some(60);
    assert_eq!(s.to_config(None).lr_decay_horizon(), 60);
}

#[test]
fn a_named_horizon_wins_with_or_without_iterations() {
    let mut s = spec(Preset::Small);
    s.lr_horizon = Some(7);
    assert_eq!(s.to_config(None).lr_horizon, Some(7));
    s.iterations = Some(3);
    assert_eq!(s.to_config(None).lr_horizon, Some(7));
}

#[test]
fn the_paper_preset_decays_over_its_iterations() {
    let c = spec(Preset::Paper).to_config(None);
    assert_eq!(c.lr_horizon, None);
    assert_eq!(c.lr_decay_horizon(), 2000);
}

#[test]
fn a_config_file_keeps_its_own_horizon() {
    let mut base = TrainConfig::small(vec!["Walker-v0".into()]);
    base.lr_horizon = None;
    let c = spec(Preset::Small).to_config(Some(base.clone()));
    assert_eq!(c.lr_horizon, None);
    base.lr_horizon = Some(9);
    let mut s = spec(Preset::Small);
    s.iterations = Some(4);
    assert_eq!(s.to_config(Some(base)).lr_horizon, Some(9));
}

#[test]
fn the_small_preset_weights_design_rows_on_several_tasks_throughout_unless_told_for_how_long() {
    let mut s = spec(Preset::Small);
    s.tasks = [
        "Walker-v0",
        "PlatformJumper-v0",
        "UpStepper-v0",
        "ObstacleTraverser-v0",
    ]
    .map(String::from)
    .to_vec();
    s.iterations = Some(200);
    let c = s.to_config(None);
    assert_eq!(SMALL_DESIGN_WEIGHT, 32.0);
    assert_eq!(c.ppo.design_weight, SMALL_DESIGN_WEIGHT);
    assert_eq!(c.ppo.design_weight_iterations, None);
    assert_eq!(c.ppo.design_weight_at(0), SMALL_DESIGN_WEIGHT);
    assert_eq!(c.ppo.design_weight_at(199), SMALL_DESIGN_WEIGHT);
    // Held for 60 (D36's measured option), or for none of the run.
    s.design_weight_iterations = Some(60);
    let held = s.to_config(None);
    assert_eq!(held.ppo.design_weight_at(59), SMALL_DESIGN_WEIGHT);
    assert_eq!(held.ppo.design_weight_at(60), 1.0);
    s.design_weight_iterations = Some(0);
    assert_eq!(s.to_config(None).ppo.design_weight_at(0), 1.0);
    // Two tasks are several; a weight given by name wins.
    s.tasks.truncate(2);
    s.design_weight_iterations = None;
    assert_eq!(s.to_config(None).ppo.design_weight, SMALL_DESIGN_WEIGHT);
    s.design_weight = Some(4.0);
    assert_eq!(s.to_config(None).ppo.design_weight, 4.0);
    // The paper preset keeps the reference's plain mean.
    let paper = spec(Preset::Paper).to_config(None);
    assert_eq!(paper.ppo.design_weight_at(0), 1.0);
    assert_eq!(paper.ppo.design_weight_iterations, None);
}

#[test]
fn a_small_run_on_one_task_counts_design_rows_as_control_rows_unless_told() {
    // From scratch and fine-tuning alike: one task (D37).
    let mut s = spec(Preset::Small);
    s.iterations = Some(200);
    let c = s.to_config(None);
    assert_eq!(c.ppo.design_weight, 1.0);
    assert_eq!(c.ppo.design_weight_at(199), 1.0);
    assert_eq!(small_design_weight(1), 1.0);
    assert_eq!(small_design_weight(4), SMALL_DESIGN_WEIGHT);
    s.design_weight = Some(SMALL_DESIGN_WEIGHT);
    assert_eq!(
        s.to_config(None).ppo.design_weight_at(0),
        SMALL_DESIGN_WEIGHT
    );
}

/// A named option left unset stays out of a config's bytes (and so out of
/// every checkpoint written before it existed).
fn stays_out_of_the_config(c: &TrainConfig, key: &str) {
    let text = serde_json::to_string(&c.ppo).unwrap();
    assert!(!text.contains(key), "{text}");
}

#[test]
fn design_rows_share_the_entropy_coefficient_of_control_rows_unless_told() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        assert_eq!(s.to_config(None).ppo.design_entropy_coef, None);
        // D38's option, by name, on any preset.
        s.design_entropy_coef = Some(0.05);
        assert_eq!(s.to_config(None).ppo.design_entropy_coef, Some(0.05));
    }
}

#[test]
fn the_value_loss_is_clipped_at_the_surrogates_clip_unless_told() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.value_clip, ValueClip::Surrogate);
        assert_eq!(c.ppo.clip, 0.1);
        // D39's option, by name, on any preset; a config written before D39
        // (no value_clip) reads as the surrogate's clip.
        for v in [ValueClip::Off, ValueClip::Range(0.5)] {
            s.value_clip = Some(v);
            assert_eq!(s.to_config(None).ppo.value_clip, v);
        }
        stays_out_of_the_config(&c, "value_clip");
    }
}

#[test]
fn the_design_head_learns_at_the_shared_rate_unless_told() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.design_lr_scale, None);
        // Unset, the setting stays out of configs and checkpoints (D43).
        stays_out_of_the_config(&c, "design_lr_scale");
        s.design_lr_scale = Some(0.25);
        assert_eq!(s.to_config(None).ppo.design_lr_scale, Some(0.25));
    }
}

#[test]
fn design_rows_train_the_design_every_iteration_unless_told() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.design_batch_iterations, None);
        // Unset, the setting stays out of configs and checkpoints (D46).
        stays_out_of_the_config(&c, "design_batch_iterations");
        s.design_batch_iterations = Some(4);
        assert_eq!(s.to_config(None).ppo.design_batch_iterations, Some(4));
    }
}

#[test]
fn design_rows_are_measured_against_the_critic_unless_told() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.design_baseline, DesignBaseline::Critic);
        // The reference's setting stays out of configs and checkpoints (D47).
        stays_out_of_the_config(&c, "design_baseline");
        s.design_baseline = Some(DesignBaseline::Population);
        assert_eq!(
            s.to_config(None).ppo.design_baseline,
            DesignBaseline::Population
        );
    }
}

#[test]
fn every_episode_designs_unless_told_and_a_bodys_lifetime_reaches_every_environment() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.body_episodes, None);
        // Unset, the setting stays out of configs and checkpoints (D55).
        stays_out_of_the_config(&c, "body_episodes");
        s.design_baseline = Some(DesignBaseline::Episode);
        s.body_episodes = Some(3);
        let resolved = s.to_config(None).resolved().unwrap();
        assert_eq!(resolved.ppo.body_episodes, Some(3));
        for shards in resolved.worker_configs().unwrap() {
            for w in shards {
                assert_eq!(w.codesign.body_episodes, 3);
            }
        }
    }
}

#[test]
fn designs_have_no_empty_floor_unless_told_and_a_floor_reaches_every_environment_over_half_the_run_by_default(
) {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.ppo.empty_floor, None);
        // Unset, the setting stays out of configs and checkpoints (D60).
        stays_out_of_the_config(&c, "empty_floor");
        s.iterations = Some(40);
        s.empty_floor = Some(0.2);
        let resolved = s.to_config(None).resolved().unwrap();
        let half = preco_policy::EmptyFloor {
            probability: 0.2,
            iterations: 20,
        };
        assert_eq!(resolved.ppo.empty_floor, Some(half));
        for shards in resolved.worker_configs().unwrap() {
            for w in shards {
                assert_eq!(w.empty_floor, Some(half));
            }
        }
        s.empty_floor_iterations = Some(7);
        assert_eq!(
            s.to_config(None).ppo.empty_floor.map(|f| f.iterations),
            Some(7)
        );
        // A fixed robot designs nothing to floor.
        s.fixed_robot = Some(vec![vec![3, 3], vec![3, 3]]);
        let e = s
            .to_config(None)
            .resolved()
            .expect_err("refused")
            .to_string();
        assert!(e.contains("ppo.empty_floor: a fixed_robot"), "{e}");
    }
}

#[test]
fn an_invalid_design_ends_its_episode_unless_told_and_the_rule_reaches_every_environment() {
    for preset in [Preset::Small, Preset::Paper] {
        let mut s = spec(preset);
        let c = s.to_config(None);
        assert_eq!(c.invalid_design, InvalidDesign::End);
        // The reference's rule stays out of configs and checkpoints (D44).
        let text = serde_json::to_string(&c).unwrap();
        assert!(!text.contains("invalid_design"), "{text}");
        s.invalid_design = Some(InvalidDesign::KeepLargestPart);
        let c = s.to_config(None);
        let text = serde_json::to_string(&c).unwrap();
        assert!(
            text.contains(r#""invalid_design":"keep-largest-part""#),
            "{text}"
        );
        let back: preco_coordinator::TrainConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, c);
        let resolved = c.resolved().unwrap();
        let id = TaskId::from_name(&resolved.tasks[0]).unwrap();
        assert_eq!(
            resolved.worker_config(id).codesign.invalid_design,
            InvalidDesign::KeepLargestPart
        );
        for shards in resolved.worker_configs().unwrap() {
            for w in shards {
                assert_eq!(w.codesign.invalid_design, InvalidDesign::KeepLargestPart);
            }
        }
    }
    // A fixed robot has nothing to repair: refused by name.
    let mut s = spec(Preset::Small);
    s.invalid_design = Some(InvalidDesign::KeepLargestPart);
    s.fixed_robot = Some(vec![vec![3, 3], vec![3, 3]]);
    let err = s.to_config(None).resolved().unwrap_err().to_string();
    assert!(
        err.contains("invalid_design = keep-largest-part: a fixed_robot has no design"),
        "{err}"
    );
}
