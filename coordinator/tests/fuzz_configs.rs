//! Property tests ("fuzzing") of how runs are stated: the job spec a client
//! sends (`wire::submission_from_wire`, as messages and as bytes), the JSON
//! training configs `preco train --config`, checkpoints and learner jobs
//! carry (`TrainConfig`), the run specs the coordinator stores (`RunSpec`),
//! fixed robots in a config, and the PPO settings (`PpoConfig::validate`).
//! Nothing may panic; an accepted config satisfies what the loop relies on;
//! a refusal names the field.

#[path = "../../fuzz/suite.rs"]
mod suite;

use preco_coordinator::cuco::CucoConfig;
use preco_coordinator::wire::{spec_to_wire, submission_from_wire};
use preco_coordinator::{RunSpec, TrainConfig, TrainError};
use preco_envs::{InvalidDesign, TaskId};
use preco_learner::{ActionRatio, DesignBaseline, PpoConfig, ValueClip};
use preco_proto::v1;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use prost::Message;
use serde_json::{json, Value};
use suite::{apply_edits, edit_strategy, Suite, Verdict};

static SUITE: Suite = Suite::new("fuzz_configs", 6);

fn wild_f64() -> impl Strategy<Value = f64> + Clone {
    prop_oneof![
        4 => prop::num::f64::NORMAL | prop::num::f64::ZERO | prop::num::f64::POSITIVE | prop::num::f64::NEGATIVE,
        2 => 0.0..=1.0f64,
        1 => prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, 1.0, 2.5e-4, f64::MIN_POSITIVE]),
    ]
}

fn wild_count() -> impl Strategy<Value = Option<u32>> + Clone {
    prop::option::weighted(
        0.5,
        prop_oneof![6 => 0..20u32, 1 => prop::sample::select(vec![64, 128, 1024, 5120, u32::MAX])],
    )
}

/// A value clip of each kind; `finite` keeps ranges JSON can hold (a NaN or
/// infinite range is written as null).
fn value_clip(finite: bool) -> impl Strategy<Value = ValueClip> + Clone {
    prop_oneof![
        1 => Just(ValueClip::Surrogate),
        1 => Just(ValueClip::Off),
        2 => wild_f64()
            .prop_map(move |c| if finite && !c.is_finite() { -1.0 } else { c })
            .prop_map(ValueClip::Range),
    ]
}

fn pick(words: &'static [&'static str]) -> impl Strategy<Value = String> + Clone {
    prop_oneof![
        6 => prop::sample::select(words.to_vec()).prop_map(String::from),
        1 => "[a-zA-Z-]{0,8}",
    ]
}

fn task_list() -> impl Strategy<Value = Vec<String>> + Clone {
    let name = prop_oneof![
        8 => prop::sample::select(TaskId::ALL.to_vec()).prop_map(|t| t.name().to_string()),
        1 => "[A-Za-z0-9-]{0,10}",
    ];
    prop::collection::vec(name, 0..4)
}

fn job_spec() -> impl Strategy<Value = v1::JobSpec> {
    (
        (
            prop_oneof![6 => 1..4i32, 1 => any::<i32>()],
            task_list(),
            (wild_count(), prop::option::of(any::<u64>())),
            (
                wild_count(),
                wild_count(),
                wild_count(),
                wild_count(),
                wild_count(),
            ),
            prop_oneof![4 => Just(String::new()), 1 => "[a-z0-9]{1,6}"],
            wild_count(),
        ),
        (
            pick(&["", "small", "paper"]),
            (wild_count(), wild_count(), wild_count(), wild_count()),
            (
                prop::option::weighted(0.5, wild_f64()),
                prop::option::weighted(0.3, wild_f64()),
                wild_count(),
                prop::option::weighted(0.2, wild_f64()),
            ),
            wild_count(),
            pick(&["", "joint", "per-cell"]),
            pick(&["", "joint", "per-cell"]),
            pick(&["", "shared", "separate", "cuco", "Cuco"]),
            wild_count(),
            (
                pick(&["", "surrogate", "off", "0.2", "1", "0", "-1", "nan", "inf"]),
                prop::option::weighted(0.2, wild_f64()),
                pick(&["", "end", "keep-largest-part"]),
                wild_count(),
                pick(&["", "critic", "population", "episode", "Population", "pop"]),
                prop::collection::vec(prop_oneof![4 => 1..5u32, 1 => any::<u32>()], 0..3),
                wild_count(),
                (prop::option::weighted(0.2, wild_f64()), wild_count()),
            ),
        ),
    )
        .prop_map(|(a, b)| {
            let (
                kind,
                tasks,
                (iterations, seed),
                (steps, envs, layers, d_model, d_ff),
                from_job,
                shards,
            ) = a;
            let (
                preset,
                (eval, ckpt, epochs, minibatches),
                (lr, design_weight, design_weight_iterations, design_entropy_coef),
                lr_horizon,
                dr,
                cr,
                variant,
                lag,
                (
                    value_clip,
                    design_lr_scale,
                    invalid_design,
                    design_batch_iterations,
                    design_baseline,
                    stage_iterations,
                    body_episodes,
                    (empty_floor, empty_floor_iterations),
                ),
            ) = b;
            v1::JobSpec {
                kind,
                tasks,
                iterations,
                seed,
                steps_per_task: steps,
                envs_per_task: envs,
                layers,
                d_model,
                d_ff,
                from_job,
                shards_per_task: shards,
                preset,
                eval_interval: eval,
                checkpoint_interval: ckpt,
                epochs,
                minibatches,
                lr,
                lr_horizon,
                design_ratio: dr,
                control_ratio: cr,
                design_weight,
                design_weight_iterations,
                design_entropy_coef,
                value_clip,
                design_lr_scale,
                invalid_design,
                design_batch_iterations,
                design_baseline,
                variant,
                max_policy_lag: lag,
                stage_iterations,
                body_episodes,
                empty_floor,
                empty_floor_iterations,
            }
        })
}

const TRAIN_FIELDS: [&str; 33] = [
    "tasks",
    "task",
    "iterations",
    "steps_per_task",
    "envs_per_task",
    "shards_per_task",
    "seed",
    "width",
    "height",
    "design space",
    "policy",
    "n_cells",
    "token_dim",
    "other_dim",
    "layers",
    "heads",
    "d_model",
    "d_ff",
    "decoder_hidden",
    "action_std",
    "ppo.",
    "minibatches",
    "eval_interval",
    "checkpoint_interval",
    "lr_horizon",
    "max_policy_lag",
    "fixed_robot",
    "variant",
    "critic_output_relu",
    "design_ratio",
    "control_ratio",
    "invalid_design",
    "unknown field",
];

/// Resolves a config: no panic; an accepted one satisfies what the training
/// loop relies on; a refusal says which setting.
/// A submitted spec's run as the coordinator builds it: a CuCo curriculum
/// whose every stage resolves, or a config that resolves, or a refusal
/// naming what is wrong.
fn check_spec(spec: &RunSpec) -> Result<Verdict, TestCaseError> {
    if spec.variant != Some(preco_policy::Variant::Cuco) {
        return check_resolve(spec.to_config(None));
    }
    match CucoConfig::from_spec(spec.to_config(None), spec, false) {
        Ok(c) => {
            prop_assert_eq!(c.stages.len(), c.stage_iterations.len());
            prop_assert_eq!(c.train.iterations, c.stage_iterations.iter().sum::<usize>());
            for s in 0..c.n_stages() {
                prop_assert_eq!(
                    check_resolve(c.stage_config(s, Default::default()))?,
                    Verdict::Accepted
                );
            }
            Ok(Verdict::Accepted)
        }
        Err(e) => {
            prop_assert!(!e.to_string().is_empty());
            Ok(Verdict::Refused)
        }
    }
}

fn check_resolve(c: TrainConfig) -> Result<Verdict, TestCaseError> {
    match c.resolved() {
        Ok(r) => {
            prop_assert!(r.policy.validate().is_ok());
            prop_assert!(r.ppo.validate().is_ok());
            prop_assert!(r.envs_per_task > 0 && r.steps_per_task % r.envs_per_task == 0);
            prop_assert!(r.shards_per_task > 0 && r.envs_per_task % r.shards_per_task == 0);
            prop_assert!(r.horizon() > 0);
            prop_assert_eq!(r.policy.n_cells, r.width * r.height);
            let ids = r
                .task_ids()
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert!(ids
                .iter()
                .all(|t| t.task_observation_len() <= r.policy.other_dim));
            let workers = r
                .worker_configs()
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(workers.len(), ids.len());
            for (t, shards) in ids.iter().zip(&workers) {
                prop_assert_eq!(shards.len(), r.shards_per_task);
                let w = r.worker_config(*t);
                prop_assert_eq!(w.fixed_body.is_some(), r.fixed_robot.is_some());
            }
            // Resolving is idempotent (checkpoints store resolved configs).
            prop_assert_eq!(r.clone().resolved().ok(), Some(r));
            Ok(Verdict::Accepted)
        }
        Err(e) => {
            let text = e.to_string();
            prop_assert!(
                TRAIN_FIELDS.iter().any(|f| text.contains(f)),
                "the refusal names no setting: {text}"
            );
            prop_assert!(matches!(
                e,
                TrainError::Config(_)
                    | TrainError::Task(_)
                    | TrainError::Policy(_)
                    | TrainError::Learner(_)
            ));
            Ok(Verdict::Refused)
        }
    }
}

// ------------------------------------------------------------ (a) job specs

#[test]
fn job_specs_convert_or_name_the_field() {
    SUITE.run("job specs", 3000, job_spec(), |spec| {
        match submission_from_wire(Some(spec.clone())) {
            Ok(s) => {
                // What the service stores and sends back is the same spec.
                let wire = spec_to_wire(s.kind, &s.spec, s.from_job.as_deref());
                let again = submission_from_wire(Some(wire));
                prop_assert_eq!(again.as_ref(), Ok(&s));
                // The coordinator then builds and resolves the config.
                check_spec(&s.spec)
            }
            Err(e) => {
                prop_assert!(e.field.starts_with("spec"), "{e}");
                prop_assert!(!e.message.is_empty());
                prop_assert_eq!(e.code, tonic::Code::InvalidArgument);
                Ok(Verdict::Refused)
            }
        }
    });
}

#[test]
fn job_spec_bytes_never_panic() {
    let edits = prop::collection::vec(edit_strategy(&[0, 1, 0x7f, 0x80, 0xff, 0x0a, 0x12]), 1..4);
    let strategy = (
        job_spec(),
        prop::collection::vec(any::<u8>(), 0..128),
        edits,
        any::<bool>(),
    );
    SUITE.run(
        "job spec bytes",
        1500,
        strategy,
        |(spec, raw, edits, edited)| {
            let bytes = if edited {
                apply_edits(
                    v1::SubmitJobRequest { spec: Some(spec) }.encode_to_vec(),
                    &edits,
                )
            } else {
                raw
            };
            let Ok(req) = v1::SubmitJobRequest::decode(bytes.as_slice()) else {
                return Ok(Verdict::Refused);
            };
            match submission_from_wire(req.spec) {
                Ok(s) => check_spec(&s.spec),
                Err(e) => {
                    prop_assert!(e.field.starts_with("spec"), "{e}");
                    Ok(Verdict::Refused)
                }
            }
        },
    );
}

// ----------------------------------------------------- (b) config files

/// Configs as `preco train --config` files hold them.
fn base_configs() -> Vec<Value> {
    let mut fixed = TrainConfig::small(vec!["UpStepper-v0".into()]);
    fixed.fixed_robot = Some(vec![vec![3, 3, 3], vec![3, 0, 3], vec![3, 0, 3]]);
    fixed.width = 3;
    fixed.height = 3;
    let mut split = TrainConfig::paper(vec!["Walker-v0".into(), "Carrier-v0".into()]);
    split.shards_per_task = 2;
    split.max_policy_lag = 1;
    split.lr_horizon = Some(100);
    split.invalid_design = InvalidDesign::KeepLargestPart;
    [TrainConfig::small(vec!["Walker-v0".into()]), split, fixed]
        .iter()
        .map(|c| serde_json::to_value(c).expect("config JSON"))
        .collect()
}

/// Every object-field path of a JSON document.
fn slots(v: &Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    if let Value::Object(m) = v {
        for (k, x) in m {
            path.push(k.clone());
            out.push(path.clone());
            slots(x, path, out);
            path.pop();
        }
    }
}

/// Values a config field may be set to (sizes stay small: a size that
/// allocates without bound is a known gap, see README.md's fuzzing notes).
fn json_value() -> impl Strategy<Value = Option<Value>> {
    prop_oneof![
        1 => Just(None),
        6 => (-2..70i64).prop_map(|v| Some(json!(v))),
        3 => prop::sample::select(vec![
            json!(0),
            json!(1),
            json!(-1),
            json!(1e300),
            json!(-0.5),
            json!(0.5),
            json!(1.5),
            json!(2.5e-4),
            json!(""),
            json!("x"),
            json!("small"),
            json!("per-cell"),
            json!("separate"),
            json!("Walker-v0"),
            json!("Nowhere-v9"),
            json!(null),
            json!(true),
            json!([]),
            json!({}),
            json!(["Walker-v0", "Walker-v0"]),
            json!(["Carrier-v0", "Thrower-v0"]),
            json!([[3, 3], [3, 3]]),
            json!([[3, 0], [0, 3]]),
            json!([[9]]),
            json!([[1, 1], [1]]),
            json!([]),
        ])
        .prop_map(Some),
        1 => (0..8u64).prop_map(|k| Some(json!(1u64 << (60 + k % 4)))),
    ]
}

/// Sets (or removes) the field at `path`.
fn set_field(doc: &mut Value, path: &[String], v: Option<Value>) {
    let mut parent = doc;
    for p in &path[..path.len() - 1] {
        parent = &mut parent[p.as_str()];
    }
    if let Some(obj) = parent.as_object_mut() {
        let key = path.last().expect("a key").clone();
        match v {
            Some(x) => {
                obj.insert(key, x);
            }
            None => {
                obj.remove(&key);
            }
        }
    }
}

/// Huge sizes (2^60 and more) are kept out of fields that size what the run
/// allocates; elsewhere they test overflow.
const SIZE_FIELDS: [&str; 12] = [
    "n_cells",
    "token_dim",
    "other_dim",
    "layers",
    "heads",
    "d_model",
    "d_ff",
    "decoder_hidden",
    "envs_per_task",
    "width",
    "height",
    "chunk_rows",
];

#[test]
fn edited_train_configs_resolve_or_refuse() {
    let bases = base_configs();
    let n = bases.len();
    let edit = (any::<usize>(), json_value());
    let strategy = (0..n, prop::collection::vec(edit, 1..4));
    SUITE.run("edited train configs", 3000, strategy, |(k, edits)| {
        let mut doc = bases[k].clone();
        for (at, v) in edits {
            let mut all = Vec::new();
            slots(&doc, &mut Vec::new(), &mut all);
            if all.is_empty() {
                break;
            }
            let path = &all[at % all.len()];
            let huge = v
                .as_ref()
                .and_then(Value::as_u64)
                .is_some_and(|x| x >= 1 << 60);
            let field = path.last().expect("a key").as_str();
            if huge && SIZE_FIELDS.contains(&field) {
                continue;
            }
            set_field(&mut doc, path, v);
        }
        let text = doc.to_string();
        match serde_json::from_str::<TrainConfig>(&text) {
            Ok(c) => check_resolve(c),
            Err(e) => {
                prop_assert!(!e.to_string().is_empty());
                Ok(Verdict::Refused)
            }
        }
    });
}

#[test]
fn edited_config_text_never_panics() {
    let texts: Vec<String> = base_configs().iter().map(Value::to_string).collect();
    let n = texts.len();
    let edits = prop::collection::vec(edit_strategy(b"0123456789-.,:[]{}\"e "), 1..5);
    SUITE.run("edited config text", 2000, (0..n, edits), |(k, edits)| {
        let bytes = apply_edits(texts[k].clone().into_bytes(), &edits);
        let text = String::from_utf8_lossy(&bytes);
        match serde_json::from_str::<TrainConfig>(&text) {
            Ok(c) => {
                // No allocation-sized edits in text either (see SIZE_FIELDS).
                if c.policy.d_model > 4096
                    || c.policy.d_ff > 4096
                    || c.policy.layers > 64
                    || c.envs_per_task > 4096
                    || c.width * c.height > 4096
                {
                    return Ok(Verdict::Refused);
                }
                check_resolve(c)
            }
            Err(_) => Ok(Verdict::Refused),
        }
    });
}

// --------------------------------------------------------- (c) run specs

fn run_spec() -> impl Strategy<Value = RunSpec> {
    let opt = |s: BoxedStrategy<usize>| prop::option::weighted(0.4, s);
    let count =
        || prop_oneof![6 => 0..20usize, 1 => prop::sample::select(vec![64, 1024, 5120])].boxed();
    let ratio = prop::option::of(prop::sample::select(vec![
        ActionRatio::Joint,
        ActionRatio::PerCell,
    ]));
    let body = prop::option::weighted(
        0.2,
        (1..4usize, 1..4usize).prop_flat_map(|(w, h)| {
            prop::collection::vec(
                prop::collection::vec(prop_oneof![6 => 0..=5i64, 1 => -1..9i64], w),
                h,
            )
        }),
    );
    (
        (
            task_list(),
            prop::sample::select(vec![
                preco_coordinator::Preset::Small,
                preco_coordinator::Preset::Paper,
            ]),
            opt(count()),
            opt(count()),
            opt(count()),
            opt(count()),
            prop::option::of(any::<u64>()),
        ),
        (
            opt(count()),
            opt(prop_oneof![0..40usize, Just(64), Just(128)].boxed()),
            opt(count()),
            prop::option::of(prop::sample::select(vec![
                preco_policy::Variant::Shared,
                preco_policy::Variant::Separate,
            ])),
            opt(count()),
            opt(count()),
        ),
        (
            opt(count()),
            opt(count()),
            (
                prop::option::weighted(0.3, wild_f64()),
                prop::option::weighted(0.2, wild_f64()),
                opt(count()),
                prop::option::weighted(0.2, wild_f64()),
            ),
            opt(count()),
            ratio.clone(),
            ratio,
            opt(count()),
            body,
            (
                prop::option::weighted(0.3, value_clip(true)),
                prop::option::weighted(0.2, wild_f64()),
                prop::option::of(prop::sample::select(vec![
                    InvalidDesign::End,
                    InvalidDesign::KeepLargestPart,
                ])),
                opt(count()),
                prop::option::of(prop::sample::select(vec![
                    DesignBaseline::Critic,
                    DesignBaseline::Population,
                    DesignBaseline::Episode,
                ])),
                opt(count()),
                (prop::option::weighted(0.2, wild_f64()), opt(count())),
            ),
        ),
    )
        .prop_map(|(a, b, c)| {
            let (tasks, preset, iterations, steps_per_task, envs_per_task, shards_per_task, seed) =
                a;
            let (layers, d_model, d_ff, variant, eval_interval, checkpoint_interval) = b;
            let (
                epochs,
                minibatches,
                (lr, design_weight, design_weight_iterations, design_entropy_coef),
                lr_horizon,
                design_ratio,
                control_ratio,
                max_policy_lag,
                fixed_robot,
                (
                    value_clip,
                    design_lr_scale,
                    invalid_design,
                    design_batch_iterations,
                    design_baseline,
                    body_episodes,
                    (empty_floor, empty_floor_iterations),
                ),
            ) = c;
            RunSpec {
                tasks,
                preset,
                iterations,
                steps_per_task,
                envs_per_task,
                shards_per_task,
                seed,
                layers,
                d_model,
                d_ff,
                variant,
                eval_interval,
                checkpoint_interval,
                epochs,
                minibatches,
                lr,
                lr_horizon,
                design_ratio,
                control_ratio,
                design_weight,
                design_weight_iterations,
                design_entropy_coef,
                value_clip,
                design_lr_scale,
                design_batch_iterations,
                design_baseline,
                body_episodes,
                empty_floor,
                empty_floor_iterations,
                invalid_design,
                max_policy_lag,
                stage_iterations: None,
                fixed_robot,
                // Connections are fuzzed with the robot files
                // (replay/tests/fuzz_files.rs).
                fixed_connections: None,
            }
        })
}

#[test]
fn run_specs_resolve_or_refuse() {
    let bases: Vec<TrainConfig> = base_configs()
        .into_iter()
        .map(|v| serde_json::from_value(v).expect("base config"))
        .collect();
    let n = bases.len();
    let strategy = (run_spec(), prop::option::of(0..n));
    SUITE.run("run specs", 3000, strategy, |(spec, base)| {
        // As the coordinator stores it (JSON) and reads it back.
        let text = serde_json::to_string(&spec).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let back: RunSpec =
            serde_json::from_str(&text).map_err(|e| TestCaseError::fail(format!("{e}: {text}")))?;
        if [
            spec.lr,
            spec.design_weight,
            spec.design_entropy_coef,
            spec.design_lr_scale,
            spec.empty_floor,
        ]
        .iter()
        .all(|v| v.is_none_or(f64::is_finite))
        {
            prop_assert_eq!(&back, &spec);
        }
        check_resolve(spec.to_config(base.map(|k| bases[k].clone())))
    });
}

// ------------------------------------------------------- (d) PPO settings

#[test]
fn ppo_settings_are_checked() {
    let count = prop_oneof![4 => 0..10usize, 1 => Just(usize::MAX)];
    let strategy = (
        (wild_f64(), wild_f64(), wild_f64(), wild_f64()),
        (wild_f64(), wild_f64(), wild_f64(), wild_f64()),
        (
            count.clone(),
            count.clone(),
            count,
            wild_f64(),
            prop::option::of(wild_f64()),
            value_clip(false),
            prop::option::of(wild_f64()),
            prop::option::of(0..4usize),
        ),
    );
    SUITE.run("PPO settings", 4000, strategy, |(a, b, c)| {
        let p = PpoConfig {
            gamma: a.0,
            gae_lambda: a.1,
            clip: a.2,
            value_coef: a.3,
            entropy_coef: b.0,
            lr: b.1,
            adam_eps: b.2,
            max_grad_norm: b.3,
            epochs: c.0,
            minibatches: c.1,
            chunk_rows: c.2,
            design_weight: c.3,
            design_entropy_coef: c.4,
            value_clip: c.5,
            design_lr_scale: c.6,
            design_batch_iterations: c.7,
            ..PpoConfig::default()
        };
        // The rules, in the order they are checked.
        let counts = [
            ("epochs", p.epochs),
            ("minibatches", p.minibatches),
            ("chunk_rows", p.chunk_rows),
            (
                "design_batch_iterations",
                p.design_batch_iterations.unwrap_or(1),
            ),
        ];
        let unit = [("gamma", p.gamma), ("gae_lambda", p.gae_lambda)];
        let positive = [
            ("lr", p.lr),
            ("clip", p.clip),
            ("adam_eps", p.adam_eps),
            ("max_grad_norm", p.max_grad_norm),
            ("design_lr_scale", p.design_lr_scale.unwrap_or(1.0)),
        ];
        let non_negative = [
            ("value_coef", p.value_coef),
            ("entropy_coef", p.entropy_coef),
            ("design_weight", p.design_weight),
            ("design_entropy_coef", p.design_entropy_coef.unwrap_or(0.0)),
        ];
        let first_bad = counts
            .iter()
            .find(|(_, v)| *v == 0)
            .map(|(f, v)| (*f, v.to_string()))
            .or_else(|| {
                unit.iter()
                    .find(|(_, v)| !(v.is_finite() && (0.0..=1.0).contains(v)))
                    .map(|(f, v)| (*f, v.to_string()))
            })
            .or_else(|| {
                positive
                    .iter()
                    .find(|(_, v)| !(v.is_finite() && *v > 0.0))
                    .map(|(f, v)| (*f, v.to_string()))
            })
            .or_else(|| {
                non_negative
                    .iter()
                    .find(|(_, v)| !(v.is_finite() && *v >= 0.0))
                    .map(|(f, v)| (*f, v.to_string()))
            })
            .or_else(|| match p.value_clip {
                ValueClip::Range(c) if !(c.is_finite() && c > 0.0) => {
                    Some(("value_clip", c.to_string()))
                }
                _ => None,
            });
        match (p.validate(), first_bad) {
            (Ok(()), None) => Ok(true),
            (Err(e), Some((field, value))) => {
                let text = e.to_string();
                prop_assert!(
                    text.starts_with(&format!("ppo.{field} = {value}")),
                    "{text} (expected ppo.{field} = {value})"
                );
                Ok(false)
            }
            (got, want) => Err(TestCaseError::fail(format!(
                "{got:?}, the rules say {want:?}"
            ))),
        }
    });
}
