//! Property tests ("fuzzing") of the weights and checkpoint loaders:
//! `TensorFile::from_bytes`/`load` (safetensors), `Policy::load`,
//! `config_from_file`, `Learner::read` (with `Adam::read`), `read_run`,
//! `RunProgress::read`, `TrainedPolicy::load`, `read_stats` and
//! `Trainer::resume`, fed with real checkpoints that are truncated, edited
//! byte by byte, given huge or garbage headers, or rewritten with missing
//! tensors, other dtypes (F16, BF16, I32, ...), other shapes, zero-sized
//! dimensions and edited metadata (model card, run config, PPO settings).
//! Nothing may panic; every error names the file, and an error caused by one
//! edit names the edited tensor, metadata entry or config field.

mod common;
use common::walker_body;

#[path = "../../fuzz/suite.rs"]
mod suite;

use candle_core::Device;
use preco_actor::read_stats;
use preco_coordinator::{read_run, RunProgress, TrainConfig, TrainedPolicy, Trainer};
use preco_envs::TaskId;
use preco_learner::Learner;
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::{weights::config_from_file, Policy, PolicyConfig};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use suite::{apply_edits, edit_strategy, Suite, Verdict};

static SUITE: Suite = Suite::new("fuzz_checkpoints", 6);

// --------------------------------------------------------------- fixtures

fn tiny(tasks: &[&str]) -> TrainConfig {
    let mut c = TrainConfig::small(tasks.iter().map(|s| s.to_string()).collect());
    c.iterations = 2;
    c.steps_per_task = 16;
    c.envs_per_task = 2;
    c.policy = PolicyConfig {
        layers: 1,
        d_model: 8,
        d_ff: 8,
        decoder_hidden: 8,
        ..c.policy
    };
    c.ppo.epochs = 1;
    c.ppo.minibatches = 2;
    c
}

fn scratch(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "preco-fuzz-ckpt-{}-{name}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&d).expect("scratch folder");
    d
}

/// Checkpoints of three runs: a fresh one-task run; a two-task run split in
/// two shards, lagged, after one iteration (episode logs, acting weights); a
/// control-only run on a fixed robot. Built once.
fn fixtures() -> &'static [Vec<u8>] {
    static FILES: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    FILES.get_or_init(|| {
        let fresh = tiny(&["Walker-v0"]);
        let mut split = tiny(&["Walker-v0", "Carrier-v0"]);
        split.shards_per_task = 2;
        split.max_policy_lag = 1;
        let mut fixed = tiny(&["UpStepper-v0"]);
        fixed.fixed_robot = Some(walker_body());
        [(fresh, 0), (split, 1), (fixed, 0)]
            .into_iter()
            .map(|(config, steps)| {
                let dir = scratch("fixture");
                let mut t = Trainer::new(config, dir.clone()).expect("fixture run");
                for _ in 0..steps {
                    t.step().expect("fixture step");
                }
                let path = dir.join("checkpoint.safetensors");
                t.save_checkpoint(&path).expect("fixture checkpoint");
                let bytes = std::fs::read(&path).expect("fixture bytes");
                std::fs::remove_dir_all(&dir).ok();
                bytes
            })
            .collect()
    })
}

// ---------------------------------------------------------------- loaders

/// What one edit touched, which an error it causes must name.
#[derive(Clone, Debug, Default)]
struct Expect {
    /// Names any of which the error text must contain (empty: any error).
    names: Vec<String>,
}

/// Zero network sizes were a known panic until `PolicyConfig::validate`
/// refused them; no panic is tolerated now.
fn zero_width(_: &TensorFile) -> bool {
    false
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default()
}

/// Runs `load`; a panic is a failure unless the file asks for a zero width.
fn guarded<T>(
    what: &str,
    zero: bool,
    load: impl FnOnce() -> T,
) -> Result<Result<T, ()>, TestCaseError> {
    match catch_unwind(AssertUnwindSafe(load)) {
        Ok(v) => Ok(Ok(v)),
        Err(_) if zero => Ok(Err(())),
        Err(p) => Err(TestCaseError::fail(format!(
            "{what} panicked: {}",
            panic_text(&*p)
        ))),
    }
}

/// An error must name the file, and the edited thing when one edit caused it.
fn check_error(
    what: &str,
    e: &dyn std::fmt::Display,
    path: &Path,
    expect: &Expect,
) -> Result<(), TestCaseError> {
    let text = e.to_string();
    prop_assert!(
        text.contains(&path.display().to_string()),
        "{what}: the error does not name the file: {text}"
    );
    if !expect.names.is_empty() {
        prop_assert!(
            expect.names.iter().any(|n| text.contains(n.as_str())),
            "{what}: the error names none of {:?}: {text}",
            expect.names
        );
    }
    Ok(())
}

/// Feeds `bytes` to every loader. Returns whether all of them accepted it.
fn load_all(bytes: &[u8], expect: &Expect, resume: bool) -> Result<Verdict, TestCaseError> {
    let dir = scratch("case");
    let path = dir.join("checkpoint.safetensors");
    std::fs::write(&path, bytes).expect("case file");
    let verdict = load_all_at(&path, bytes, expect, resume);
    std::fs::remove_dir_all(&dir).ok();
    verdict
}

fn load_all_at(
    path: &Path,
    bytes: &[u8],
    expect: &Expect,
    resume: bool,
) -> Result<Verdict, TestCaseError> {
    let f = match guarded("TensorFile::from_bytes", false, || {
        TensorFile::from_bytes(bytes, path)
    })? {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => {
            check_error("TensorFile::from_bytes", &e, path, &Expect::default())?;
            // The file reader sees the same bytes.
            prop_assert!(TensorFile::load(path).is_err());
            return Ok(Verdict::Refused);
        }
        Err(()) => unreachable!(),
    };
    let zero = zero_width(&f);
    let mut all = true;
    let mut known = false;
    let dev = Device::Cpu;

    // The model card and the weights.
    match guarded("Policy::load", zero, || Policy::load(path, &dev))? {
        Ok(Ok(p)) => prop_assert!(p.config().validate().is_ok()),
        Ok(Err(e)) => {
            all = false;
            check_error("Policy::load", &e, path, expect)?;
        }
        Err(()) => known = true,
    }
    if let Err(e) = config_from_file(&f, path) {
        check_error("config_from_file", &e, path, expect)?;
    }

    // The learner: weights, optimiser, PPO settings, version.
    match guarded("Learner::read", zero, || Learner::read(&f, path, &dev))? {
        Ok(Ok(l)) => {
            prop_assert!(
                l.config.validate().is_ok(),
                "Learner::read accepted PPO settings that do not validate: {:?}",
                l.config
            );
            prop_assert_eq!(l.adam.m.len(), l.policy.names().len());
        }
        Ok(Err(e)) => {
            all = false;
            check_error("Learner::read", &e, path, expect)?;
        }
        Err(()) => known = true,
    }

    // The run: config, counters.
    match read_run(&f, path) {
        Ok((config, _)) => {
            if let Err(e) = RunProgress::read(&f, path) {
                all = false;
                check_error("RunProgress::read", &e, path, expect)?;
            }
            // Every shard's statistics of a config that resolves.
            if let Ok(resolved) = config.resolved() {
                if let Ok(shards) = resolved.worker_configs() {
                    for w in shards.iter().flatten() {
                        match guarded("read_stats", false, || read_stats(w, &f, path))? {
                            Ok(Ok(s)) => prop_assert_eq!(s.obs.len(), s.obs_delta.len()),
                            Ok(Err(e)) => {
                                all = false;
                                check_error("read_stats", &e, path, expect)?;
                            }
                            Err(()) => unreachable!(),
                        }
                    }
                }
            }
        }
        Err(e) => {
            all = false;
            check_error("read_run", &e, path, expect)?;
        }
    }

    // The evaluator's loader, and what it derives for every task.
    match guarded("TrainedPolicy::load", zero, || TrainedPolicy::load(path))? {
        Ok(Ok(t)) => {
            let n = t.policy.config().n_cells;
            for task in TaskId::ALL {
                let (stats, _) = guarded("TrainedPolicy::stats_for", false, || t.stats_for(task))?
                    .map_err(|()| TestCaseError::fail("unreachable"))?;
                prop_assert_eq!(
                    stats.len(),
                    n * preco_envs::CONTROL_TOKEN_DIM + task.task_observation_len(),
                    "statistics of {} from a loaded checkpoint",
                    task.name()
                );
            }
        }
        Ok(Err(e)) => {
            all = false;
            check_error("TrainedPolicy::load", &e, path, expect)?;
        }
        Err(()) => known = true,
    }

    // The whole resume (environments rebuilt, episode logs replayed).
    if resume {
        let out = path.parent().expect("case folder").join("out");
        match guarded("Trainer::resume", zero, || {
            Trainer::resume(path, out.clone(), None)
        })? {
            Ok(Ok(t)) => prop_assert!(t.config().clone().resolved().is_ok()),
            Ok(Err(e)) => {
                all = false;
                check_error("Trainer::resume", &e, path, expect)?;
            }
            Err(()) => known = true,
        }
    }
    Ok(if known {
        Verdict::KnownPanic
    } else {
        all.into()
    })
}

// ------------------------------------------------------ (a) byte level

/// A header-length prefix that lies.
fn header_len() -> impl Strategy<Value = Option<u64>> {
    prop_oneof![
        3 => Just(None),
        1 => prop::sample::select(vec![
            u64::MAX,
            1 << 40,
            100_000_001,
            100_000_000,
            u64::from(u32::MAX),
            0,
            1,
            7,
        ])
        .prop_map(Some),
        1 => (0..64u64).prop_map(Some),
    ]
}

#[test]
fn edited_checkpoint_bytes_never_panic() {
    let n = fixtures().len();
    let edits = prop::collection::vec(
        edit_strategy(&[0, 1, 0xff, b'{', b'}', b'"', b':', b',', b'[', b'0', b'9']),
        1..5,
    );
    let strategy = (0..n, edits, header_len());
    SUITE.run(
        "edited checkpoint bytes",
        250,
        strategy,
        |(k, edits, len)| {
            let mut bytes = apply_edits(fixtures()[k].clone(), &edits);
            if let Some(len) = len {
                let v = if len < 64 {
                    // Near the true length.
                    let real = bytes
                        .get(..8)
                        .map_or(0, |b| u64::from_le_bytes(b.try_into().unwrap()));
                    real.wrapping_add(len).wrapping_sub(32)
                } else {
                    len
                };
                if bytes.len() >= 8 {
                    bytes[..8].copy_from_slice(&v.to_le_bytes());
                }
            }
            load_all(&bytes, &Expect::default(), false)
        },
    );
}

/// Fully arbitrary bytes and garbage headers.
#[test]
fn garbage_files_are_refused() {
    let header = prop_oneof![
        "\\PC{0,40}",
        Just("{}".to_string()),
        Just("{\"__metadata__\": 5}".to_string()),
        Just("{\"a\": {\"dtype\": \"F32\", \"shape\": [2], \"data_offsets\": [0, 8]}}".to_string()),
        Just("{\"a\": {\"dtype\": \"F32\", \"shape\": [1099511627776, 1099511627776], \"data_offsets\": [0, 8]}}".to_string()),
        Just("{\"a\": {\"dtype\": \"F32\", \"shape\": [2], \"data_offsets\": [8, 0]}}".to_string()),
        Just("{\"a\": {\"dtype\": \"Q4\", \"shape\": [2], \"data_offsets\": [0, 8]}}".to_string()),
    ];
    let strategy = (
        prop_oneof![
            1 => prop::collection::vec(any::<u8>(), 0..64).prop_map(|b| (b, None)),
            2 => (header, prop::collection::vec(any::<u8>(), 0..24)).prop_map(|(h, d)| (d, Some(h))),
        ],
        header_len(),
    );
    SUITE.run("garbage files", 400, strategy, |((data, header), len)| {
        let mut bytes = Vec::new();
        match header {
            Some(h) => {
                let n = len.unwrap_or(h.len() as u64);
                bytes.extend_from_slice(&n.to_le_bytes());
                bytes.extend_from_slice(h.as_bytes());
                bytes.extend_from_slice(&data);
            }
            None => bytes = data,
        }
        load_all(&bytes, &Expect::default(), false)
    });
}

// -------------------------------------------------- (b) structured edits

/// A tensor as written in a safetensors header: any dtype name, any shape.
#[derive(Clone, Debug)]
struct RawTensor {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    data: Vec<u8>,
}

fn dtype_size(dtype: &str) -> usize {
    match dtype {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        _ => 1,
    }
}

fn raw_tensors(f: &TensorFile) -> Vec<RawTensor> {
    f.arrays
        .iter()
        .map(|(name, a)| {
            let (dtype, data): (&str, Vec<u8>) = match &a.data {
                ArrayData::F32(v) => ("F32", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                ArrayData::F64(v) => ("F64", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                ArrayData::I64(v) => ("I64", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            };
            RawTensor {
                name: name.clone(),
                dtype: dtype.into(),
                shape: a.shape.iter().map(|&d| d as u64).collect(),
                data,
            }
        })
        .collect()
}

/// Writes a safetensors file by hand (so any dtype, shape and offset can be
/// written).
fn write_raw(tensors: &[RawTensor], metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for t in tensors {
        let start = data.len();
        data.extend_from_slice(&t.data);
        header.insert(
            t.name.clone(),
            json!({"dtype": t.dtype, "shape": t.shape, "data_offsets": [start, data.len()]}),
        );
    }
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), json!(metadata));
    }
    let mut text = Value::Object(header).to_string();
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&data);
    out
}

/// One edit of a checkpoint's contents.
#[derive(Clone, Debug)]
enum Change {
    Remove(usize),
    /// Another dtype, data resized to fit.
    Dtype(usize, &'static str),
    /// One dimension set to this size (0 included), data resized to fit.
    Dim(usize, usize, u64),
    /// A dimension added or dropped, data resized to fit.
    Rank(usize, bool),
    /// The same values under a permuted or flattened shape.
    Reshape(usize),
    /// One value replaced by NaN, ±∞ or an extreme.
    Value(usize, usize, f64),
    MetaRemove(usize),
    MetaText(usize, String),
    /// A JSON metadata entry with one value (found by walking the JSON)
    /// replaced, or its key removed.
    MetaJson(usize, usize, Option<Value>),
}

const DTYPES: [&str; 10] = [
    "F16", "BF16", "F32", "F64", "I64", "I32", "U8", "BOOL", "F8_E4M3", "U64",
];

/// Config fields that size allocations: never set huge (a crafted size
/// allocates without bound; see the fuzzing notes in README.md).
const SIZE_FIELDS: [&str; 14] = [
    "n_cells",
    "token_dim",
    "other_dim",
    "layers",
    "heads",
    "d_model",
    "d_ff",
    "decoder_hidden",
    "steps_per_task",
    "envs_per_task",
    "shards_per_task",
    "width",
    "height",
    "chunk_rows",
];

fn json_value() -> impl Strategy<Value = Option<Value>> {
    prop_oneof![
        1 => Just(None),
        6 => (-2..70i64).prop_map(|v| Some(json!(v))),
        2 => prop::sample::select(vec![
            json!(0),
            json!(1),
            json!(u64::MAX),
            json!(i64::MIN),
            json!(1e300),
            json!(-0.5),
            json!(0.5),
            json!(2.5e-4),
            json!("x"),
            json!("Walker-v0"),
            json!("Nowhere-v9"),
            json!(null),
            json!(true),
            json!([]),
            json!({}),
            json!([[1, 1], [3, 3]]),
        ])
        .prop_map(Some),
    ]
}

fn change() -> impl Strategy<Value = Change> {
    prop_oneof![
        2 => any::<usize>().prop_map(Change::Remove),
        2 => (any::<usize>(), prop::sample::select(DTYPES.to_vec())).prop_map(|(i, d)| Change::Dtype(i, d)),
        2 => (any::<usize>(), any::<usize>(), prop_oneof![Just(0u64), 1..9u64]).prop_map(|(i, d, v)| Change::Dim(i, d, v)),
        1 => (any::<usize>(), any::<bool>()).prop_map(|(i, a)| Change::Rank(i, a)),
        1 => any::<usize>().prop_map(Change::Reshape),
        1 => (any::<usize>(), any::<usize>(), prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1.0, 1e300, -9.2e18]))
            .prop_map(|(i, j, v)| Change::Value(i, j, v)),
        1 => any::<usize>().prop_map(Change::MetaRemove),
        1 => (any::<usize>(), prop_oneof![
            Just(String::new()),
            Just("-1".to_string()),
            Just("18446744073709551616".to_string()),
            Just("preco-policy-v2".to_string()),
            Just("{}".to_string()),
            "\\PC{0,12}",
        ]).prop_map(|(i, s)| Change::MetaText(i, s)),
        4 => (any::<usize>(), any::<usize>(), json_value()).prop_map(|(i, j, v)| Change::MetaJson(i, j, v)),
    ]
}

/// Every (path, key) of a JSON value's object fields, depth first.
fn json_slots(v: &Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    if let Value::Object(m) = v {
        for (k, x) in m {
            path.push(k.clone());
            out.push(path.clone());
            json_slots(x, path, out);
            path.pop();
        }
    }
}

fn resize(t: &mut RawTensor) {
    let n: u64 = t.shape.iter().product();
    t.data.resize(n as usize * dtype_size(&t.dtype), 0);
}

/// Applies `c`; returns what an error it causes must name.
fn apply_change(
    tensors: &mut Vec<RawTensor>,
    meta: &mut BTreeMap<String, String>,
    c: &Change,
) -> Expect {
    // (Backticked in the store's messages; plain where a check names the
    // array as its key, e.g. a replayed episode log.)
    let named = |n: &str| Expect {
        names: vec![format!("`{n}`"), format!("{n}: ")],
    };
    let nt = tensors.len();
    let keys: Vec<String> = meta.keys().cloned().collect();
    match c {
        Change::Remove(i) => named(&tensors.remove(i % nt).name),
        Change::Dtype(i, d) => {
            let t = &mut tensors[i % nt];
            t.dtype = d.to_string();
            resize(t);
            named(&t.name)
        }
        Change::Dim(i, d, v) => {
            let t = &mut tensors[i % nt];
            if !t.shape.is_empty() {
                let d = d % t.shape.len();
                t.shape[d] = *v;
            }
            resize(t);
            named(&t.name)
        }
        Change::Rank(i, add) => {
            let t = &mut tensors[i % nt];
            if *add {
                t.shape.push(1);
            } else {
                t.shape.pop();
            }
            resize(t);
            named(&t.name)
        }
        Change::Reshape(i) => {
            let t = &mut tensors[i % nt];
            if t.shape.len() >= 2 {
                t.shape.reverse();
            } else {
                let n: u64 = t.shape.iter().product();
                t.shape = vec![1, n];
            }
            named(&t.name)
        }
        Change::Value(i, j, v) => {
            let t = &mut tensors[i % nt];
            let size = dtype_size(&t.dtype);
            let n = t.data.len() / size;
            if n > 0 {
                let at = (j % n) * size;
                let bytes = match t.dtype.as_str() {
                    "F32" => (*v as f32).to_le_bytes().to_vec(),
                    "F64" => v.to_le_bytes().to_vec(),
                    _ => (*v as i64).to_le_bytes().to_vec(),
                };
                t.data[at..at + size].copy_from_slice(&bytes);
            }
            Expect::default()
        }
        Change::MetaRemove(i) => {
            let k = &keys[i % keys.len()];
            meta.remove(k);
            named(k)
        }
        Change::MetaText(i, s) => {
            let k = &keys[i % keys.len()];
            meta.insert(k.clone(), s.clone());
            named(k)
        }
        Change::MetaJson(i, j, v) => {
            let json_keys: Vec<&String> =
                keys.iter().filter(|k| meta[*k].starts_with('{')).collect();
            let k = json_keys[i % json_keys.len()].clone();
            let mut doc: Value = serde_json::from_str(&meta[&k]).expect("JSON metadata");
            let mut slots = Vec::new();
            json_slots(&doc, &mut Vec::new(), &mut slots);
            let slot = &slots[j % slots.len()];
            let field = slot.last().expect("a key").clone();
            let v = match v {
                // No huge sizes (see SIZE_FIELDS).
                Some(x)
                    if SIZE_FIELDS.contains(&field.as_str())
                        && x.as_i64().is_none_or(|n| n >= 1000) =>
                {
                    Some(json!(0))
                }
                other => other.clone(),
            };
            let mut parent = &mut doc;
            for p in &slot[..slot.len() - 1] {
                parent = &mut parent[p.as_str()];
            }
            let obj = parent.as_object_mut().expect("an object");
            match v {
                Some(x) => {
                    obj.insert(field.clone(), x);
                }
                None => {
                    obj.remove(&field);
                }
            }
            meta.insert(k.clone(), doc.to_string());
            // The error may name the entry, the field, or (for a task list)
            // the task; for values a field takes but a later check refuses
            // (a shape, a count), the check's own words.
            let mut names = vec![format!("`{k}`"), field.clone()];
            names.extend(
                [
                    "task",
                    "tensor",
                    "shape",
                    "config",
                    "design",
                    "fixed_robot",
                    "ppo.",
                ]
                .map(String::from),
            );
            Expect { names }
        }
    }
}

#[test]
fn rewritten_checkpoints_name_what_is_wrong() {
    let n = fixtures().len();
    let strategy = (0..n, prop::collection::vec(change(), 1..2));
    SUITE.run("rewritten checkpoints", 300, strategy, |(k, changes)| {
        let f = TensorFile::from_bytes(&fixtures()[k], Path::new("fixture"))
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut tensors = raw_tensors(&f);
        let mut meta = f.metadata.clone();
        let mut expect = Expect::default();
        for c in &changes {
            expect = apply_change(&mut tensors, &mut meta, c);
        }
        load_all(&write_raw(&tensors, &meta), &expect, false)
    });
}

#[test]
fn rewritten_checkpoints_resume_or_refuse() {
    // The same edits through the whole resume (slower: environments are
    // rebuilt and episode logs replayed).
    let n = fixtures().len();
    let strategy = (0..n, change());
    SUITE.run("resumed checkpoints", 60, strategy, |(k, c)| {
        let f = TensorFile::from_bytes(&fixtures()[k], Path::new("fixture"))
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut tensors = raw_tensors(&f);
        let mut meta = f.metadata.clone();
        let expect = apply_change(&mut tensors, &mut meta, &c);
        load_all(&write_raw(&tensors, &meta), &expect, true)
    });
}

#[test]
fn unedited_checkpoints_load() {
    // The fixtures themselves, through our own writer too: every loader
    // accepts them (the harness is not refusing everything).
    let n = fixtures().len();
    SUITE.run(
        "unedited checkpoints",
        6,
        (0..n, any::<bool>()),
        |(k, raw)| {
            let bytes = if raw {
                let f = TensorFile::from_bytes(&fixtures()[k], Path::new("fixture"))
                    .map_err(|e| TestCaseError::fail(e.to_string()))?;
                write_raw(&raw_tensors(&f), &f.metadata)
            } else {
                fixtures()[k].clone()
            };
            let v = load_all(&bytes, &Expect::default(), true)?;
            prop_assert_eq!(v, Verdict::Accepted);
            Ok(v)
        },
    );
}

#[test]
fn model_cards_with_small_widths() {
    // Weights files whose model card asks for 0 or tiny layers, heads and
    // widths: `validate` must refuse what `Policy::new` cannot build. The
    // tensors are a real network's of the nearest buildable shape, so small
    // cards that match load.
    let small = || prop_oneof![1 => Just(0usize), 4 => 1..4usize];
    let strategy = (
        (
            small(),
            small(),
            prop_oneof![1 => Just(0usize), 4 => 1..7usize],
            small(),
        ),
        (small(), small(), 8..11usize, 0..3usize),
        any::<bool>(),
    );
    SUITE.run(
        "model cards with small widths",
        200,
        strategy,
        |((layers, heads, d_model, d_ff), (decoder_hidden, n_cells, token_dim, other_dim), sep)| {
            let card = PolicyConfig {
                variant: if sep {
                    preco_policy::Variant::Separate
                } else {
                    preco_policy::Variant::Shared
                },
                n_cells,
                token_dim,
                other_dim,
                layers,
                heads,
                d_model,
                d_ff,
                decoder_hidden,
                ..PolicyConfig::reference_small(1, 0)
            };
            // The network the tensors come from: the card with every size
            // made buildable.
            let buildable = PolicyConfig {
                n_cells: n_cells.max(1),
                token_dim: token_dim.max(9),
                layers: layers.max(1),
                heads: 1,
                d_model: d_model.max(1),
                d_ff: d_ff.max(1),
                decoder_hidden: decoder_hidden.max(1),
                ..card.clone()
            };
            let mut f = Policy::new(buildable, 0, &Device::Cpu)
                .and_then(|p| p.to_tensor_file())
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            f.metadata.insert(
                "config".into(),
                serde_json::to_string(&card).map_err(|e| TestCaseError::fail(e.to_string()))?,
            );
            let zero = card.d_model == 0;
            let mut verdict = Verdict::from(card.validate().is_ok());
            // What the card's own check lets through must build.
            if card.validate().is_ok() {
                match guarded("Policy::new", zero, || {
                    Policy::new(card.clone(), 0, &Device::Cpu)
                })? {
                    Ok(r) => {
                        prop_assert!(r.is_ok(), "Policy::new refused a valid card: {:?}", r.err())
                    }
                    Err(()) => verdict = Verdict::KnownPanic,
                }
            }
            let bytes = f.to_bytes().map_err(TestCaseError::fail)?;
            let expect = Expect {
                names: vec!["tensor `".into(), "field `".into(), "metadata `".into()],
            };
            match load_all(&bytes, &expect, false)? {
                Verdict::KnownPanic => Ok(Verdict::KnownPanic),
                _ => Ok(verdict),
            }
        },
    );
}

#[test]
fn a_poisoned_episode_log_names_the_file() {
    // Rare in the random properties: one value of a logged episode (replayed
    // on resume) made NaN, negative or huge.
    let f = TensorFile::from_bytes(&fixtures()[1], Path::new("fixture")).expect("fixture");
    let tensors = raw_tensors(&f);
    let logs: Vec<usize> = tensors
        .iter()
        .enumerate()
        .filter(|(_, t)| t.name.ends_with("/actions") && !t.data.is_empty())
        .map(|(i, _)| i)
        .collect();
    assert!(!logs.is_empty(), "the fixture has no episode logs");
    for &i in &logs {
        for v in [f64::NAN, -1.0, 1e300] {
            let mut t = tensors.clone();
            let mut meta = f.metadata.clone();
            apply_change(&mut t, &mut meta, &Change::Value(i, 0, v));
            let v = load_all(&write_raw(&t, &meta), &Expect::default(), true);
            assert!(v.is_ok(), "{}: {v:?}", tensors[i].name);
        }
    }
}
