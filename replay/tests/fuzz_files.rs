//! Property tests ("fuzzing") of the robot files and reference case files
//! preco reads: robot files (`{"body": [[...]], "connections": ...}`, read
//! by `preco env run --robot` and `preco train --robot`) through the library
//! calls the command makes (`Body::from_codes`, `Body::validate_connections`,
//! `TaskEnv::new`, a reset and a step); EvoGym case files (`construction`,
//! `passive`, `active`, `env`; `shared/reference/evogym`) through
//! `preco_replay::sim::{replay, compare}` and `preco_replay::env::replay_env`,
//! with their values edited at random. Nothing may panic; every refusal is a
//! typed error naming the file.

#[path = "../../fuzz/suite.rs"]
mod suite;

use preco_envs::{TaskEnv, TaskId};
use preco_replay::env::replay_env;
use preco_replay::sim::{compare, replay, WorldSource};
use preco_sim::Body;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::OnceLock;
use suite::{apply_edits, edit_strategy, Suite, Verdict};

static SUITE: Suite = Suite::new("fuzz_files", 5);

// ------------------------------------------------------------- robot files

/// A robot file's contents: rows of codes and connections.
fn robot_json() -> impl Strategy<Value = Value> {
    let code = prop_oneof![12 => 0..=4i64, 1 => Just(5i64), 1 => -2..9i64, 1 => any::<i64>()];
    let rows = (0..6usize, 0..6usize).prop_flat_map(move |(w, h)| {
        prop::collection::vec(
            prop_oneof![8 => prop::collection::vec(code.clone(), w), 1 => prop::collection::vec(code.clone(), 0..7)],
            h,
        )
    });
    let index = prop_oneof![6 => 0..36i64, 1 => -3..40i64, 1 => any::<i64>()];
    let connections = prop_oneof![
        3 => Just(Value::Null),
        1 => Just(json!("full")),
        3 => prop::collection::vec((index.clone(), index), 0..10).prop_map(|p| json!(p)),
        1 => Just(json!([[0]])),
    ];
    (rows, connections, 0..4u8).prop_map(|(rows, connections, mode)| match mode {
        0 => json!({"body": rows}),
        1 => json!({"body": rows, "connections": connections}),
        2 => json!({"body": rows, "connections": Value::Null, "extra": 1}),
        _ => json!({"bodyy": rows}),
    })
}

/// What `preco env run --robot` does with a robot file (its reader lives in
/// the binary; these are the library calls it makes), then a reset and a
/// step of the task.
fn use_robot(v: &Value, task: TaskId) -> Result<Verdict, TestCaseError> {
    let Some(body) = v.get("body") else {
        return Ok(Verdict::Refused);
    };
    let Ok(rows) = serde_json::from_value::<Vec<Vec<i64>>>(body.clone()) else {
        return Ok(Verdict::Refused);
    };
    let body = match Body::from_codes(&rows) {
        Ok(b) => b,
        Err(e) => {
            prop_assert!(!e.to_string().is_empty());
            return Ok(Verdict::Refused);
        }
    };
    let connections = match v.get("connections") {
        None | Some(Value::Null) => None,
        Some(c) => {
            let Ok(pairs) = serde_json::from_value::<Vec<(i64, i64)>>(c.clone()) else {
                return Ok(Verdict::Refused);
            };
            match body.validate_connections(&pairs) {
                Ok(p) => Some(p),
                Err(e) => {
                    prop_assert!(!e.to_string().is_empty());
                    return Ok(Verdict::Refused);
                }
            }
        }
    };
    // A fixed robot of a training config is checked by this predicate.
    let _ = preco_envs::is_valid_design(&body);
    match TaskEnv::new(task, body, connections) {
        Ok(mut env) => {
            let obs = env.reset();
            prop_assert_eq!(obs.len(), env.observation_len());
            let n = env.n_actuators();
            prop_assert!(n > 0);
            let s = env
                .step(&vec![1.0; n])
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(s.obs.len(), env.observation_len());
            // A wrong-length action is refused, not a panic.
            prop_assert!(env.step(&vec![1.0; n + 1]).is_err());
            Ok(Verdict::Accepted)
        }
        Err(e) => {
            prop_assert!(!e.to_string().is_empty());
            Ok(Verdict::Refused)
        }
    }
}

fn any_task() -> impl Strategy<Value = TaskId> {
    prop::sample::select(TaskId::ALL.to_vec())
}

#[test]
fn robot_files_build_or_refuse() {
    SUITE.run(
        "robot files",
        600,
        (robot_json(), any_task()),
        |(v, task)| use_robot(&v, task),
    );
}

#[test]
fn edited_robot_file_text_never_panics() {
    let base = json!({
        "body": [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]],
        "connections": null,
    })
    .to_string();
    let edits = prop::collection::vec(edit_strategy(b"0123456789-,[]{}\" n"), 1..5);
    SUITE.run(
        "edited robot file text",
        600,
        (edits, any_task()),
        |(edits, task)| {
            let bytes = apply_edits(base.clone().into_bytes(), &edits);
            match serde_json::from_slice::<Value>(&bytes) {
                Ok(v) => use_robot(&v, task),
                Err(_) => Ok(Verdict::Refused),
            }
        },
    );
}

// -------------------------------------------------------------- case files

fn reference_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/evogym");
    assert!(
        dir.is_dir(),
        "EvoGym reference data not found at {}",
        dir.display()
    );
    dir
}

/// Every reference case (file name, contents), read once.
fn cases() -> &'static [(String, Value)] {
    static CASES: OnceLock<Vec<(String, Value)>> = OnceLock::new();
    CASES.get_or_init(|| {
        let mut out = Vec::new();
        for sub in ["construction", "physics", "env"] {
            let dir = reference_dir().join(sub);
            let mut names: Vec<_> = std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .map(|e| e.expect("entry").path())
                .filter(|p| p.extension().is_some_and(|x| x == "json"))
                .collect();
            names.sort();
            for p in names {
                let text = std::fs::read_to_string(&p).expect("case file");
                let v: Value = serde_json::from_str(&text).expect("case JSON");
                out.push((p.file_name().unwrap().to_string_lossy().into_owned(), v));
            }
        }
        assert!(out.len() >= 30, "only {} reference cases", out.len());
        out
    })
}

/// A case's inputs only (what `replay` reads), its action list cut short.
fn inputs(case: &Value) -> Value {
    let mut out = serde_json::Map::new();
    for key in [
        "schema_version",
        "kind",
        "case_id",
        "env_id",
        "robot",
        "action_schedule",
        "steps",
        "snapshot_steps",
    ] {
        if let Some(v) = case.get(key) {
            out.insert(key.into(), v.clone());
        }
    }
    if let Some(a) = case.get("actions").and_then(Value::as_array) {
        out.insert("actions".into(), json!(a[..a.len().min(6)]));
    }
    Value::Object(out)
}

/// A step in a JSON path.
#[derive(Clone, Debug)]
enum Key {
    Field(String),
    Index(usize),
}

/// Every path into objects and (the first few elements of) arrays.
fn paths(v: &Value, path: &mut Vec<Key>, out: &mut Vec<Vec<Key>>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                path.push(Key::Field(k.clone()));
                out.push(path.clone());
                paths(x, path, out);
                path.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate().take(8) {
                path.push(Key::Index(i));
                out.push(path.clone());
                paths(x, path, out);
                path.pop();
            }
        }
        _ => {}
    }
}

/// Replaces (`Some`) or removes (`None`) the value at `path`.
fn set_path(doc: &mut Value, path: &[Key], v: Option<Value>) {
    let Some((last, parents)) = path.split_last() else {
        return;
    };
    let mut cur = doc;
    for k in parents {
        cur = match k {
            Key::Field(f) => &mut cur[f.as_str()],
            Key::Index(i) => &mut cur[*i],
        };
    }
    match (last, v, cur) {
        (Key::Field(f), Some(x), Value::Object(m)) => {
            m.insert(f.clone(), x);
        }
        (Key::Field(f), None, Value::Object(m)) => {
            m.remove(f);
        }
        (Key::Index(i), Some(x), Value::Array(a)) if *i < a.len() => a[*i] = x,
        (Key::Index(i), None, Value::Array(a)) if *i < a.len() => {
            a.remove(*i);
        }
        _ => {}
    }
}

fn json_value() -> impl Strategy<Value = Option<Value>> {
    prop_oneof![
        1 => Just(None),
        4 => (-3..30i64).prop_map(|v| Some(json!(v))),
        4 => prop::sample::select(vec![
            json!(0),
            json!(-1),
            json!(1e12),
            json!(u64::MAX),
            json!(i64::MIN),
            json!(9007199254740993u64),
            json!(0.5),
            json!(2.0),
            json!(1e300),
            json!(-1e300),
            json!(-0.0),
            json!(""),
            json!("sin"),
            json!("constant"),
            json!("construction"),
            json!("passive"),
            json!("active"),
            json!("env"),
            json!("Walker-v0"),
            json!("Carrier-v0"),
            json!("Nowhere-v9"),
            json!(null),
            json!(true),
            json!([]),
            json!({}),
            json!([0, 1]),
            json!([[1, 1]]),
            json!([[3, 3], [3, 3]]),
            json!([[3, 0], [0, 3]]),
            json!({"x": 1, "y": 1}),
        ])
        .prop_map(Some),
    ]
}

/// The case edited at random; `steps` kept short so a replay stays quick
/// (a huge step count is a long run, not an error).
fn edited_case(k: usize, edits: &[(usize, Option<Value>)], keep_results: bool) -> (String, Value) {
    let (name, case) = &cases()[k % cases().len()];
    let mut doc = if keep_results {
        case.clone()
    } else {
        inputs(case)
    };
    for (at, v) in edits {
        let mut all = Vec::new();
        paths(&doc, &mut Vec::new(), &mut all);
        if all.is_empty() {
            break;
        }
        set_path(&mut doc, &all[at % all.len()], v.clone());
    }
    if !keep_results {
        if let Some(s) = doc.get_mut("steps") {
            if s.as_u64().is_some_and(|n| n > 8) {
                *s = json!(8);
            }
        }
    }
    (name.clone(), doc)
}

fn check_replay_error(e: &dyn std::fmt::Display, source: &str) -> Result<(), TestCaseError> {
    let text = e.to_string();
    prop_assert!(
        text.contains(source),
        "the error does not name the case: {text}"
    );
    Ok(())
}

#[test]
fn edited_cases_replay_or_refuse() {
    let n = cases().len();
    let edits = prop::collection::vec((any::<usize>(), json_value()), 0..4);
    SUITE.run("edited cases (replay)", 400, (0..n, edits), |(k, edits)| {
        let (name, doc) = edited_case(k, &edits, false);
        // (An env case is refused here: it replays with `replay_env`, below.)
        match replay(&doc, &name, &WorldSource::Builtin) {
            Ok(out) => {
                prop_assert!(out.get("kind").is_some());
                // Our own output compares with the case without error.
                compare(&doc, &out, &name).map_err(|e| TestCaseError::fail(e.to_string()))?;
                Ok(Verdict::Accepted)
            }
            Err(e) => {
                check_replay_error(&e, &name)?;
                Ok(Verdict::Refused)
            }
        }
    });
}

#[test]
fn edited_env_cases_replay_or_refuse() {
    let env_cases: Vec<usize> = cases()
        .iter()
        .enumerate()
        .filter(|(_, (_, c))| c.get("kind") == Some(&json!("env")))
        .map(|(i, _)| i)
        .collect();
    let edits = prop::collection::vec((any::<usize>(), json_value()), 0..3);
    let strategy = (prop::sample::select(env_cases), edits);
    SUITE.run("edited env cases", 25, strategy, |(k, edits)| {
        let (name, doc) = edited_case(k, &edits, false);
        match replay_env(&doc, &name) {
            Ok(out) => {
                prop_assert!(out.get("n_steps").and_then(Value::as_u64).is_some());
                Ok(Verdict::Accepted)
            }
            Err(e) => {
                check_replay_error(&e, &name)?;
                Ok(Verdict::Refused)
            }
        }
    });
}

#[test]
fn edited_results_compare_without_panic() {
    let n = cases().len();
    let edits = prop::collection::vec((any::<usize>(), json_value()), 0..6);
    SUITE.run(
        "edited results (compare)",
        300,
        (0..n, edits, any::<bool>()),
        |(k, edits, swap)| {
            let (name, edited) = edited_case(k, &edits, true);
            let original = &cases()[k].1;
            let (reference, ours) = if swap {
                (&edited, original)
            } else {
                (original, &edited)
            };
            match compare(reference, ours, &name) {
                Ok(reports) => {
                    for r in &reports {
                        prop_assert!(!r.field.is_empty());
                        prop_assert!(r.max_abs_error >= 0.0 && r.tolerance >= 0.0);
                    }
                    if edits.is_empty() {
                        prop_assert!(reports.iter().all(|r| r.passed()));
                    }
                    Ok(Verdict::Accepted)
                }
                Err(e) => {
                    check_replay_error(&e, &name)?;
                    Ok(Verdict::Refused)
                }
            }
        },
    );
}
