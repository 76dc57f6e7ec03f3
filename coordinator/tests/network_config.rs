//! A network size of 0 (or a width the heads do not divide) is an error
//! naming the field, wherever it comes from: a run spec, a job spec, a
//! checkpoint's metadata. Nothing panics in the weight initialisation.

use preco_coordinator::core::{CoordinatorCore, CoordinatorError, CoordinatorOptions, JobLimits};
use preco_coordinator::store::JobStore;
use preco_coordinator::{RunSpec, TrainConfig, TrainedPolicy, Trainer, CHECKPOINT_FILE};
use preco_policy::store::TensorFile;
use preco_proto::v1;
use std::path::PathBuf;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-netcfg-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

type Spoil = fn(&mut RunSpec);

const ZERO_SIZES: [(&str, Spoil); 3] = [
    ("layers", |s| s.layers = Some(0)),
    ("d_model", |s| s.d_model = Some(0)),
    ("d_ff", |s| s.d_ff = Some(0)),
];

#[test]
fn zero_network_sizes_in_a_run_spec_are_errors_naming_the_field() {
    for (field, spoil) in ZERO_SIZES {
        let mut spec = RunSpec {
            tasks: vec!["Walker-v0".into()],
            ..RunSpec::default()
        };
        spoil(&mut spec);
        let e = Trainer::new(spec.to_config(None), dir("spec"))
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("{field}: 0 (must be ≥ 1)")), "{e}");
    }
    // A config (file) whose heads do not divide its width.
    let mut c = TrainConfig::small(vec!["Walker-v0".into()]);
    c.policy.heads = 3;
    let e = Trainer::new(c, dir("spec")).unwrap_err().to_string();
    assert!(
        e.contains("d_model: 64 (must be a multiple of heads = 3)"),
        "{e}"
    );
}

#[test]
fn a_job_spec_with_zero_network_sizes_is_refused_naming_the_spec_field() {
    let d = dir("jobs");
    let core = CoordinatorCore::new(
        JobStore::open(&d.join("jobs.redb")).unwrap(),
        CoordinatorOptions {
            lease: std::time::Duration::from_secs(3),
            artifacts: d.join("artifacts"),
            limits: JobLimits::default(),
        },
    );
    let spec = |layers, d_model, d_ff| v1::JobSpec {
        kind: v1::JobKind::Pretrain as i32,
        tasks: vec!["Walker-v0".into()],
        iterations: Some(2),
        layers: Some(layers),
        d_model: Some(d_model),
        d_ff: Some(d_ff),
        ..Default::default()
    };
    for (field, s) in [
        ("layers", spec(0, 16, 32)),
        ("d_model", spec(1, 0, 32)),
        ("d_ff", spec(1, 16, 0)),
    ] {
        let submission = preco_coordinator::wire::submission_from_wire(Some(s)).unwrap();
        match core.submit(submission, "tester") {
            Err(CoordinatorError::Invalid { field: f, message }) => {
                assert_eq!(f, format!("spec.{field}"));
                assert_eq!(message, format!("{field}: 0 (must be ≥ 1)"));
            }
            other => panic!("{field}: expected an invalid-field error, got {other:?}"),
        }
    }
    assert!(core
        .submit(
            preco_coordinator::wire::submission_from_wire(Some(spec(1, 16, 32))).unwrap(),
            "tester"
        )
        .is_ok());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_checkpoint_with_zero_sizes_in_its_metadata_is_an_error_naming_the_file_and_field() {
    let d = dir("ckpt");
    let mut c = TrainConfig::small(vec!["Walker-v0".into()]);
    c.iterations = 1;
    c.steps_per_task = 32;
    c.envs_per_task = 2;
    c.eval_interval = 10;
    c.policy.d_model = 16;
    c.policy.d_ff = 32;
    c.policy.decoder_hidden = 16;
    c.ppo.minibatches = 2;
    c.ppo.epochs = 1;
    Trainer::new(c, d.clone()).unwrap().run(|_| {}).unwrap();
    let good = TensorFile::load(&d.join(CHECKPOINT_FILE)).unwrap();
    // The run's config (`train/config`) and the weights' config (`config`).
    for key in ["train/config", "config"] {
        for field in ["layers", "d_model", "d_ff", "heads"] {
            let mut f = good.clone();
            let mut v: serde_json::Value = serde_json::from_str(&f.metadata[key]).unwrap();
            let policy = if key == "config" {
                &mut v
            } else {
                &mut v["policy"]
            };
            policy[field] = 0.into();
            f.metadata.insert(key.into(), v.to_string());
            let crafted = d.join("crafted.safetensors");
            f.save(&crafted).unwrap();
            for e in [
                Trainer::resume(&crafted, d.clone(), None)
                    .unwrap_err()
                    .to_string(),
                TrainedPolicy::load(&crafted).unwrap_err().to_string(),
            ] {
                assert!(
                    e.contains("crafted.safetensors")
                        && e.contains(&format!("`{key}`"))
                        && e.contains(&format!("{field}: 0 (must be ≥ 1)")),
                    "{key} {field}: {e}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&d).ok();
}
