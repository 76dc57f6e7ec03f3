//! Property tests ("fuzzing") of everything a peer sends: the wire → domain
//! conversions of `preco_proto::conversions` (trajectory batches, slots,
//! assignments) and the chunk reassembly of `preco_proto::chunks`, fed with
//! valid messages (which must round-trip), single mutations of valid ones
//! (which must be refused naming the mutated field), arbitrary messages and
//! arbitrary or edited bytes through `prost::Message::decode`. Nothing may
//! panic. Counts go to stderr (`fuzz/suite.rs`).

#[path = "../../fuzz/suite.rs"]
mod suite;

use preco_envs::TaskId;
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::trajectory::{ActorReport, EpisodeStats, TrajectoryBatch};
use preco_policy::{ObsBatch, PolicyConfig};
use preco_proto::chunks::{split, Reassembly, CHUNK_BYTES};
use preco_proto::conversions::{
    trajectory_from_wire, trajectory_to_wire, BatchShape, SlotAssignment, SlotId, MAX_SLOT_INDEX,
};
use preco_proto::{v1, WireError};
use preco_sim::Body;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use prost::Message;
use std::path::Path;
use suite::{apply_edits, edit_strategy, Suite, Verdict};

static SUITE: Suite = Suite::new("fuzz_conversions", 11);

// ------------------------------------------------------------ strategies

/// Finite f32 values of every class (normal, subnormal, ±0, the extremes).
fn finite_f32() -> impl Strategy<Value = f32> + Clone {
    use prop::num::f32;
    prop_oneof![
        8 => f32::POSITIVE | f32::NEGATIVE | f32::NORMAL | f32::SUBNORMAL | f32::ZERO,
        1 => prop::sample::select(vec![0.0, -0.0, 1.0, -1.0, f32::MAX, f32::MIN, f32::MIN_POSITIVE]),
    ]
}

/// Any f32, NaN and infinities included.
fn wild_f32() -> impl Strategy<Value = f32> + Clone {
    prop_oneof![
        4 => finite_f32(),
        1 => prop::sample::select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN]),
        1 => prop::num::f32::ANY,
    ]
}

fn wild_f64() -> impl Strategy<Value = f64> + Clone {
    prop_oneof![
        4 => prop::num::f64::NORMAL | prop::num::f64::ZERO | prop::num::f64::NEGATIVE | prop::num::f64::POSITIVE,
        1 => prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, 0.0, -0.0]),
    ]
}

/// A u32 near the interesting edges or arbitrary.
fn wild_u32() -> impl Strategy<Value = u32> + Clone {
    prop_oneof![
        4 => 0..8u32,
        1 => (MAX_SLOT_INDEX as u32 - 2)..(MAX_SLOT_INDEX as u32 + 3),
        1 => prop::sample::select(vec![u32::MAX, u32::MAX - 1, 1 << 16, (1 << 16) + 1, 1 << 20, (1 << 20) + 1, 64, 65]),
        1 => any::<u32>(),
    ]
}

fn task_name() -> impl Strategy<Value = String> + Clone {
    prop_oneof![
        4 => prop::sample::select(TaskId::ALL.to_vec()).prop_map(|t| t.name().to_string()),
        1 => "[A-Za-z0-9-]{0,12}",
        1 => any::<String>(),
    ]
}

fn shape_strategy() -> impl Strategy<Value = BatchShape> {
    (
        prop::sample::select(TaskId::ALL.to_vec()),
        0..4usize,
        any::<u64>(),
        1..4usize,
        1..5usize,
        1..7usize,
        9..12usize,
        0..5usize,
    )
        .prop_map(
            |(task, shard, version, n_envs, horizon, n_cells, token_dim, other_dim)| BatchShape {
                task: task.name().to_string(),
                shard,
                version,
                n_envs,
                horizon,
                policy: PolicyConfig {
                    token_dim,
                    ..PolicyConfig::reference_small(n_cells, other_dim)
                },
            },
        )
}

fn flags(n: usize) -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(0..=1u8, n)
}

fn zero_one(n: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(prop::sample::select(vec![0.0f32, 1.0]), n)
}

/// A valid batch of `shape`.
fn batch_for(shape: BatchShape) -> impl Strategy<Value = (BatchShape, TrajectoryBatch)> {
    let rows = shape.n_envs * shape.horizon;
    let pc = shape.policy.clone();
    let n = pc.n_cells;
    let f = |len: usize| prop::collection::vec(finite_f32(), len);
    let obs = (
        prop::collection::vec(any::<bool>(), rows),
        f(rows * n * pc.token_dim),
        f(rows * pc.other_dim),
        flags(rows * n),
        flags(rows * n),
    );
    let steps = (
        f(rows * n),
        f(rows),
        f(rows),
        f(rows),
        zero_one(rows),
        zero_one(rows),
        f(shape.n_envs),
    );
    let episode = (
        prop::num::f64::NORMAL
            | prop::num::f64::ZERO
            | prop::num::f64::NEGATIVE
            | prop::num::f64::POSITIVE,
        any::<u32>(),
        any::<bool>(),
    )
        .prop_map(|(total_return, length, design_success)| EpisodeStats {
            total_return,
            length: length as usize,
            design_success,
        });
    let report = (
        any::<u64>(),
        any::<u64>(),
        prop_oneof![4 => prop::num::f64::NORMAL | prop::num::f64::ZERO, 1 => Just(f64::NAN)],
    )
        .prop_map(|(steps, episodes, recent_score)| ActorReport {
            steps,
            episodes,
            recent_score,
        });
    (
        obs,
        steps,
        prop::collection::vec(episode, 0..=rows.min(6)),
        report,
    )
        .prop_map(move |(obs, steps, episodes, report)| {
            let (design, tokens, other, pad, act_mask) = obs;
            let (actions, log_probs, values, rewards, masks, timeouts, last_values) = steps;
            let batch = TrajectoryBatch {
                task: shape.task.clone(),
                shard: shape.shard,
                policy_version: shape.version,
                n_envs: shape.n_envs,
                horizon: shape.horizon,
                obs: ObsBatch {
                    n_cells: n,
                    token_dim: pc.token_dim,
                    other_dim: pc.other_dim,
                    design,
                    tokens,
                    other,
                    pad,
                    act_mask,
                },
                actions,
                log_probs,
                values,
                rewards,
                masks,
                timeouts,
                last_values,
                episodes,
                report,
            };
            (shape.clone(), batch)
        })
}

fn valid_batch() -> impl Strategy<Value = (BatchShape, TrajectoryBatch)> {
    shape_strategy().prop_flat_map(batch_for)
}

/// Every field name a trajectory error may carry (before any `[i]`).
const TRAJECTORY_FIELDS: [&str; 23] = [
    "task",
    "shard",
    "n_envs",
    "horizon",
    "n_cells",
    "token_dim",
    "other_dim",
    "policy_version",
    "design",
    "tokens",
    "other",
    "pad",
    "act_mask",
    "actions",
    "log_probs",
    "values",
    "rewards",
    "masks",
    "timeouts",
    "last_values",
    "episodes",
    "report",
    "report.recent_score",
];

/// The field an error names, without its element index.
fn field_root(field: &str) -> &str {
    let end = field.find('[').unwrap_or(field.len());
    &field[..end]
}

/// A refusal must name one of `fields` and say what is wrong.
fn check_refusal(e: &WireError, fields: &[&str]) -> Result<(), TestCaseError> {
    prop_assert!(
        fields.contains(&field_root(&e.field)),
        "unexpected field in {e:?}"
    );
    prop_assert!(!e.message.is_empty(), "{e:?}");
    prop_assert!(e.to_string().starts_with(&e.field), "{e}");
    Ok(())
}

/// Converts `wire` against `shape`: no panic; an accepted batch must be
/// exactly what was sent (re-encoding gives the same bytes); a refusal names
/// a trajectory field.
fn convert(wire: v1::Trajectory, shape: &BatchShape) -> Result<Verdict, TestCaseError> {
    let sent = wire.encode_to_vec();
    match trajectory_from_wire(wire, shape) {
        Ok(batch) => {
            prop_assert_eq!(batch.validate(), Ok(()));
            prop_assert_eq!(trajectory_to_wire(&batch).encode_to_vec(), sent);
            Ok(Verdict::Accepted)
        }
        Err(e) => {
            check_refusal(&e, &TRAJECTORY_FIELDS)?;
            let stale = e.field == "policy_version";
            prop_assert_eq!(
                e.code,
                if stale {
                    tonic::Code::FailedPrecondition
                } else {
                    tonic::Code::InvalidArgument
                }
            );
            Ok(Verdict::Refused)
        }
    }
}

// ------------------------------------------------- (a) trajectory batches

#[test]
fn valid_batches_round_trip() {
    SUITE.run(
        "trajectory round trip",
        400,
        valid_batch(),
        |(shape, batch)| {
            let wire = trajectory_to_wire(&batch);
            let bytes = wire.encode_to_vec();
            // The receiver's limit must admit every valid batch of its shape.
            prop_assert!(
                bytes.len() <= shape.max_encoded_bytes(),
                "{} bytes > limit {}",
                bytes.len(),
                shape.max_encoded_bytes()
            );
            let decoded = v1::Trajectory::decode(bytes.as_slice())
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            match trajectory_from_wire(decoded, &shape) {
                Ok(back) => prop_assert_eq!(back, batch),
                Err(e) => prop_assert!(false, "a valid batch was refused: {e}"),
            }
            Ok(true)
        },
    );
}

/// One change to a valid wire batch.
#[derive(Clone, Debug)]
enum TrajMutation {
    Task(String),
    Scalar(usize, u32),
    Version(u64),
    /// Resize vector field `k` to this length.
    Resize(usize, usize),
    /// Set element `i` (mod length) of float field `k`.
    Poison(usize, usize, f32),
    /// Set element `i` of `pad` (false) or `act_mask` (true).
    Flag(bool, usize, u8),
    ExtraEpisodes(usize),
    EpisodeReturn(usize, f64),
    DropReport,
    ReportScore(f64),
}

const SCALARS: [&str; 6] = [
    "shard",
    "n_envs",
    "horizon",
    "n_cells",
    "token_dim",
    "other_dim",
];
/// Float fields in the order the receiver checks them.
const FLOATS: [&str; 9] = [
    "tokens",
    "other",
    "actions",
    "log_probs",
    "values",
    "rewards",
    "masks",
    "timeouts",
    "last_values",
];
const VECTORS: [&str; 12] = [
    "design",
    "tokens",
    "other",
    "pad",
    "act_mask",
    "actions",
    "log_probs",
    "values",
    "rewards",
    "masks",
    "timeouts",
    "last_values",
];

fn traj_mutation() -> impl Strategy<Value = TrajMutation> {
    prop_oneof![
        1 => task_name().prop_map(TrajMutation::Task),
        2 => (0..SCALARS.len(), wild_u32()).prop_map(|(k, v)| TrajMutation::Scalar(k, v)),
        1 => any::<u64>().prop_map(TrajMutation::Version),
        3 => (0..VECTORS.len(), prop_oneof![0..64usize, Just(1 << 20)])
            .prop_map(|(k, n)| TrajMutation::Resize(k, n)),
        4 => (0..FLOATS.len(), any::<usize>(), wild_f32())
            .prop_map(|(k, i, v)| TrajMutation::Poison(k, i, v)),
        2 => (any::<bool>(), any::<usize>(), any::<u8>()).prop_map(|(a, i, b)| TrajMutation::Flag(a, i, b)),
        1 => (1..4usize).prop_map(TrajMutation::ExtraEpisodes),
        1 => (any::<usize>(), wild_f64()).prop_map(|(i, v)| TrajMutation::EpisodeReturn(i, v)),
        1 => Just(TrajMutation::DropReport),
        1 => wild_f64().prop_map(TrajMutation::ReportScore),
    ]
}

fn float_field(t: &mut v1::Trajectory, k: usize) -> &mut Vec<f32> {
    match k {
        0 => &mut t.tokens,
        1 => &mut t.other,
        2 => &mut t.actions,
        3 => &mut t.log_probs,
        4 => &mut t.values,
        5 => &mut t.rewards,
        6 => &mut t.masks,
        7 => &mut t.timeouts,
        _ => &mut t.last_values,
    }
}

/// Applies `m`; returns the field the receiver must name (None when the
/// change leaves the batch valid).
fn mutate(t: &mut v1::Trajectory, m: &TrajMutation, shape: &BatchShape) -> Option<String> {
    let rows = shape.n_envs * shape.horizon;
    match m {
        TrajMutation::Task(s) => {
            t.task = s.clone();
            (*s != shape.task).then(|| "task".into())
        }
        TrajMutation::Scalar(k, v) => {
            let slot = match *k {
                0 => &mut t.shard,
                1 => &mut t.n_envs,
                2 => &mut t.horizon,
                3 => &mut t.n_cells,
                4 => &mut t.token_dim,
                _ => &mut t.other_dim,
            };
            let changed = *slot != *v;
            *slot = *v;
            changed.then(|| SCALARS[*k].into())
        }
        TrajMutation::Version(v) => {
            t.policy_version = *v;
            (*v != shape.version).then(|| "policy_version".into())
        }
        TrajMutation::Resize(k, n) => {
            let old = match *k {
                0 => {
                    let old = t.design.len();
                    t.design.resize(*n, true);
                    old
                }
                3 | 4 => {
                    let v = if *k == 3 { &mut t.pad } else { &mut t.act_mask };
                    let old = v.len();
                    v.resize(*n, 0);
                    old
                }
                k => {
                    let idx = FLOATS.iter().position(|f| *f == VECTORS[k]).unwrap();
                    let v = float_field(t, idx);
                    let old = v.len();
                    v.resize(*n, 0.0);
                    old
                }
            };
            (old != *n).then(|| VECTORS[*k].into())
        }
        TrajMutation::Poison(k, i, v) => {
            let name = FLOATS[*k];
            let field = float_field(t, *k);
            if field.is_empty() {
                return None;
            }
            let i = i % field.len();
            field[i] = *v;
            let bad = if name == "masks" || name == "timeouts" {
                *v != 0.0 && *v != 1.0
            } else {
                !v.is_finite()
            };
            bad.then(|| format!("{name}[{i}]"))
        }
        TrajMutation::Flag(act, i, b) => {
            let (name, field) = if *act {
                ("act_mask", &mut t.act_mask)
            } else {
                ("pad", &mut t.pad)
            };
            let i = i % field.len();
            field[i] = *b;
            (*b > 1).then(|| format!("{name}[{i}]"))
        }
        TrajMutation::ExtraEpisodes(k) => {
            let extra = rows + k - t.episodes.len().min(rows);
            for _ in 0..extra {
                t.episodes.push(v1::EpisodeStats::default());
            }
            Some("episodes".into())
        }
        TrajMutation::EpisodeReturn(i, v) => {
            if t.episodes.is_empty() {
                return None;
            }
            let i = i % t.episodes.len();
            t.episodes[i].total_return = *v;
            (!v.is_finite()).then(|| format!("episodes[{i}].total_return"))
        }
        TrajMutation::DropReport => {
            t.report = None;
            Some("report".into())
        }
        TrajMutation::ReportScore(v) => {
            if let Some(r) = t.report.as_mut() {
                r.recent_score = *v;
            }
            v.is_infinite().then(|| "report.recent_score".into())
        }
    }
}

#[test]
fn mutated_batches_name_the_field() {
    let strategy = (valid_batch(), traj_mutation());
    SUITE.run(
        "mutated trajectory",
        1500,
        strategy,
        |((shape, batch), m)| {
            let mut wire = trajectory_to_wire(&batch);
            let expected = mutate(&mut wire, &m, &shape);
            let verdict = convert(wire.clone(), &shape)?;
            let result = trajectory_from_wire(wire, &shape);
            match (&expected, result) {
                (None, Ok(_)) => {}
                (Some(field), Err(e)) => prop_assert_eq!(&e.field, field, "{}", e),
                (None, Err(e)) => prop_assert!(false, "{m:?} kept the batch valid but: {e}"),
                (Some(field), Ok(_)) => prop_assert!(false, "{m:?} accepted (expected {field})"),
            }
            Ok(verdict)
        },
    );
}

/// A wire batch loosely shaped like `shape`: every scalar and length right
/// with a high probability, every value wild.
fn wild_trajectory(shape: &BatchShape) -> impl Strategy<Value = v1::Trajectory> {
    let rows = shape.n_envs * shape.horizon;
    let n = shape.policy.n_cells;
    let td = shape.policy.token_dim;
    let od = shape.policy.other_dim;
    let near = |v: usize| -> BoxedStrategy<u32> {
        prop_oneof![30 => Just(v as u32), 1 => wild_u32()].boxed()
    };
    let len = |v: usize| -> BoxedStrategy<usize> {
        prop_oneof![30 => Just(v), 1 => 0..(2 * v + 2)].boxed()
    };
    let floats = move |l: BoxedStrategy<usize>| {
        l.prop_flat_map(|k| {
            prop::collection::vec(prop_oneof![200 => finite_f32(), 1 => wild_f32()], k)
        })
    };
    let zo = move |l: BoxedStrategy<usize>| {
        l.prop_flat_map(|k| {
            prop::collection::vec(
                prop_oneof![200 => prop::sample::select(vec![0.0f32, 1.0]), 1 => wild_f32()],
                k,
            )
        })
    };
    let bytes = move |l: BoxedStrategy<usize>| {
        l.prop_flat_map(|k| prop::collection::vec(prop_oneof![200 => 0..=1u8, 1 => any::<u8>()], k))
    };
    let task = shape.task.clone();
    let head = (
        prop_oneof![30 => Just(task), 1 => task_name()],
        near(shape.shard),
        prop_oneof![30 => Just(shape.version), 1 => any::<u64>()],
        near(shape.n_envs),
        near(shape.horizon),
        near(n),
        near(td),
        near(od),
    );
    let obs = (
        len(rows).prop_flat_map(|k| prop::collection::vec(any::<bool>(), k)),
        floats(len(rows * n * td)),
        floats(len(rows * od)),
        bytes(len(rows * n)),
        bytes(len(rows * n)),
    );
    let steps = (
        floats(len(rows * n)),
        floats(len(rows)),
        floats(len(rows)),
        floats(len(rows)),
        zo(len(rows)),
        zo(len(rows)),
        floats(len(shape.n_envs)),
    );
    let episodes = prop::collection::vec(
        (wild_f64(), any::<u32>(), any::<bool>()).prop_map(|(r, l, d)| v1::EpisodeStats {
            total_return: r,
            length: l,
            design_success: d,
        }),
        0..rows + 3,
    );
    let report = prop::option::weighted(
        0.9,
        (any::<u64>(), any::<u64>(), wild_f64()).prop_map(|(s, e, r)| v1::ActorReport {
            steps: s,
            episodes: e,
            recent_score: r,
        }),
    );
    (head, obs, steps, episodes, report).prop_map(|(head, obs, steps, episodes, report)| {
        let (task, shard, policy_version, n_envs, horizon, n_cells, token_dim, other_dim) = head;
        let (design, tokens, other, pad, act_mask) = obs;
        let (actions, log_probs, values, rewards, masks, timeouts, last_values) = steps;
        v1::Trajectory {
            task,
            shard,
            policy_version,
            n_envs,
            horizon,
            n_cells,
            token_dim,
            other_dim,
            design,
            tokens,
            other,
            pad,
            act_mask,
            actions,
            log_probs,
            values,
            rewards,
            masks,
            timeouts,
            last_values,
            episodes,
            report,
        }
    })
}

#[test]
fn arbitrary_trajectories_never_panic() {
    let strategy =
        shape_strategy().prop_flat_map(|shape| (Just(shape.clone()), wild_trajectory(&shape)));
    SUITE.run("arbitrary trajectory", 1500, strategy, |(shape, wire)| {
        convert(wire, &shape)
    });
}

/// Bytes that open with a field key and a (possibly absurd) length prefix.
fn framed_bytes() -> impl Strategy<Value = Vec<u8>> {
    (
        any::<u8>(),
        any::<u64>(),
        prop::collection::vec(any::<u8>(), 0..32),
    )
        .prop_map(|(key, len, tail)| {
            let mut out = vec![key];
            prost::encoding::encode_varint(len, &mut out);
            out.extend(tail);
            out
        })
}

fn raw_bytes() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        3 => prop::collection::vec(any::<u8>(), 0..256),
        1 => framed_bytes(),
    ]
}

/// A small valid worker-state file (what an upload carries beside its batch).
fn worker_state() -> Vec<u8> {
    let mut f = TensorFile::default();
    f.insert(
        "worker/Walker-v0/obs_rms/mean",
        vec![2],
        ArrayData::F64(vec![0.5, -1.0]),
    );
    f.insert(
        "worker/Walker-v0/counters",
        vec![2],
        ArrayData::I64(vec![3, 4]),
    );
    f.metadata.insert("k".into(), "v".into());
    f.to_bytes().expect("worker state")
}

/// Decodes an upload the way the learner does and converts what it holds.
fn receive_upload(bytes: &[u8], shape: &BatchShape) -> Result<Verdict, TestCaseError> {
    let Ok(upload) = v1::BatchUpload::decode(bytes) else {
        return Ok(Verdict::Refused);
    };
    let Some(batch) = upload.batch else {
        return Ok(Verdict::Refused);
    };
    let converted = convert(batch, shape)?;
    let state = TensorFile::from_bytes(&upload.worker_state, Path::new("worker_state"));
    if let Err(e) = &state {
        prop_assert!(e.to_string().starts_with("worker_state: "), "{e}");
    }
    Ok(if converted == Verdict::Accepted && state.is_ok() {
        Verdict::Accepted
    } else {
        Verdict::Refused
    })
}

#[test]
fn random_and_edited_bytes_decode_safely() {
    // Arbitrary bytes, then encodings of valid uploads with byte edits.
    let edits = prop::collection::vec(edit_strategy(&[0, 1, 0x7f, 0x80, 0xff, 0x0a, 0x12]), 1..4);
    let strategy = (valid_batch(), raw_bytes(), edits, any::<bool>());
    SUITE.run(
        "decoded trajectory bytes",
        1500,
        strategy,
        |((shape, batch), raw, edits, edited)| {
            let bytes = if edited {
                let upload = v1::BatchUpload {
                    batch: Some(trajectory_to_wire(&batch)),
                    worker_state: worker_state(),
                };
                apply_edits(upload.encode_to_vec(), &edits)
            } else {
                raw
            };
            if let Ok(t) = v1::Trajectory::decode(bytes.as_slice()) {
                convert(t, &shape)?;
            }
            receive_upload(&bytes, &shape)
        },
    );
}

// ------------------------------------------------------ (b) slots, assignments

#[test]
fn slot_ids_are_checked() {
    let slot = (
        prop_oneof![1 => Just(String::new()), 4 => "[a-z0-9-]{1,6}", 1 => any::<String>()],
        wild_u32(),
        wild_u32(),
    )
        .prop_map(|(job_id, task_index, shard)| v1::Slot {
            job_id,
            task_index,
            shard,
        });
    let strategy = prop::option::weighted(0.95, slot);
    SUITE.run("slot ids", 3000, strategy, |slot| {
        let max = MAX_SLOT_INDEX as u32;
        let expected = match &slot {
            None => Some("slot"),
            Some(s) if s.job_id.is_empty() => Some("slot.job_id"),
            Some(s) if s.task_index > max => Some("slot.task_index"),
            Some(s) if s.shard > max => Some("slot.shard"),
            Some(_) => None,
        };
        match (SlotId::try_from(slot.clone()), expected) {
            (Ok(id), None) => {
                prop_assert_eq!(Some(id.to_wire()), slot);
                Ok(true)
            }
            (Err(e), Some(field)) => {
                prop_assert_eq!(e.field.as_str(), field, "{}", e);
                Ok(false)
            }
            (got, want) => Err(TestCaseError::fail(format!("{got:?}, expected {want:?}"))),
        }
    });
}

fn valid_assignment() -> impl Strategy<Value = SlotAssignment> {
    (
        prop::sample::select(TaskId::ALL.to_vec()),
        (1..5usize).prop_flat_map(|shards| (Just(shards), 0..shards)),
        (1..9usize, 1..65usize, any::<u64>()),
        (1..6usize, 1..6usize),
        prop_oneof![Just(0.0), Just(1.0), 0.0..=1.0f64],
        0..3usize,
        any::<bool>(),
        ("[a-z]{1,4}", 0..3usize, any::<bool>(), any::<bool>()),
        "[a-z0-9.:]{1,12}",
        prop::option::of(1..12usize),
    )
        .prop_flat_map(
            |(
                task,
                (shards, shard),
                (n_envs, horizon, seed),
                (w, h),
                gamma,
                pad,
                fixed,
                job,
                addr,
                nca,
            )| {
                let body = || prop::collection::vec(prop::collection::vec(0..=5i64, w), h);
                // CuCo's MDP designs: never with a fixed body.
                let nca = nca.filter(|_| !fixed);
                (
                    Just((task, shards, shard, n_envs, horizon, seed, w, h, gamma, pad)),
                    prop::option::of(body()).prop_map(move |b| b.filter(|_| fixed)),
                    Just(job),
                    Just(addr),
                    (
                        Just(nca),
                        prop::option::of(body()),
                        1..5usize,
                        prop::option::of((0.01f64..0.99, 1..1000usize)),
                    ),
                )
            },
        )
        .prop_map(
            |(
                head,
                body,
                (job_id, task_index, sep, repair),
                learner_address,
                (nca, canvas, lives, floor),
            )| {
                let (task, shards, shard, n_envs, horizon, seed, w, h, gamma, pad) = head;
                let other_dim = task.task_observation_len() + pad;
                let policy = match nca {
                    Some(_) => PolicyConfig::cuco(w * h, other_dim),
                    None => PolicyConfig {
                        variant: if sep {
                            preco_policy::Variant::Separate
                        } else {
                            preco_policy::Variant::Shared
                        },
                        ..PolicyConfig::reference_small(w * h, other_dim)
                    },
                };
                let mut codesign = preco_envs::CodesignConfig {
                    width: w,
                    height: h,
                    invalid_design: if repair {
                        preco_envs::InvalidDesign::KeepLargestPart
                    } else {
                        preco_envs::InvalidDesign::End
                    },
                    ..preco_envs::CodesignConfig::default()
                };
                // A fixed body designs nothing to hold (D55).
                if body.is_none() {
                    codesign.body_episodes = lives;
                }
                if let Some(steps) = nca {
                    codesign.design_steps = steps;
                    codesign.growth_gate = true;
                    codesign.design_encoding = preco_envs::DesignEncoding::Raw;
                }
                let designing = nca.is_none() && body.is_none();
                SlotAssignment {
                    slot: SlotId {
                        job_id,
                        task_index,
                        shard,
                    },
                    task,
                    shards,
                    n_envs,
                    horizon,
                    seed,
                    codesign,
                    gamma,
                    other_dim,
                    fixed_body: body.map(|rows| Body::from_codes(&rows).expect("valid codes")),
                    // Connections need a body that holds together; the robot
                    // file suite fuzzes them (replay/tests/fuzz_files.rs).
                    fixed_connections: None,
                    initial_design: canvas
                        .filter(|_| nca.is_some())
                        .map(|rows| Body::from_codes(&rows).expect("valid codes")),
                    policy,
                    // D60: a floor needs PreCo's design step.
                    empty_floor: floor
                        .filter(|_| designing)
                        .map(|(probability, iterations)| preco_policy::EmptyFloor {
                            probability,
                            iterations,
                        }),
                    learner_address,
                }
            },
        )
}

const ASSIGNMENT_FIELDS: [&str; 22] = [
    "body_episodes",
    "empty_floor",
    "empty_floor.iterations",
    "empty_floor.probability",
    "nca_design",
    "nca_design.design_steps",
    "nca_design.initial_design",
    "slot",
    "slot.job_id",
    "slot.task_index",
    "slot.shard",
    "task",
    "shards",
    "n_envs",
    "horizon",
    "width",
    "height",
    "gamma",
    "fixed_body",
    "fixed_connections",
    "policy_config_json",
    "other_dim",
];

/// Converts an assignment: no panic; an accepted one re-sends as itself; a
/// refusal names an assignment field.
fn convert_assignment(a: v1::Assignment) -> Result<Verdict, TestCaseError> {
    match SlotAssignment::try_from(a) {
        Ok(s) => {
            let again = SlotAssignment::try_from(s.to_wire());
            prop_assert_eq!(again.as_ref(), Ok(&s));
            prop_assert!(s.policy.validate().is_ok());
            prop_assert_eq!(s.policy.n_cells, s.codesign.width * s.codesign.height);
            Ok(Verdict::Accepted)
        }
        Err(e) => {
            let mut fields = ASSIGNMENT_FIELDS.to_vec();
            fields.push("learner_address");
            check_refusal(&e, &fields)?;
            Ok(Verdict::Refused)
        }
    }
}

#[test]
fn valid_assignments_round_trip() {
    SUITE.run("assignment round trip", 600, valid_assignment(), |s| {
        let wire = s.to_wire();
        let bytes = wire.encode_to_vec();
        let decoded = v1::Assignment::decode(bytes.as_slice())
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(SlotAssignment::try_from(decoded), Ok(s));
        Ok(true)
    });
}

/// One change to a valid assignment.
#[derive(Clone, Debug)]
enum AssignMutation {
    Slot(Option<(String, u32, u32)>),
    Task(String),
    Counts(usize, u32),
    Gamma(f64),
    Body(Vec<i32>),
    /// CuCo's MDP: design steps and a canvas, or none.
    Nca(Option<(u32, Vec<i32>)>),
    /// The empty-material floor (D60): a probability and iterations, or none.
    Floor(Option<(f64, u32)>),
    /// Replace the policy JSON with this text.
    PolicyText(String),
    /// Set one numeric field of the policy JSON.
    PolicyField(usize, i64),
    /// Cut the policy JSON.
    PolicyCut(usize),
    Address(String),
}

const POLICY_FIELDS: [&str; 8] = [
    "n_cells",
    "token_dim",
    "other_dim",
    "layers",
    "heads",
    "d_model",
    "d_ff",
    "decoder_hidden",
];

fn assign_mutation() -> impl Strategy<Value = AssignMutation> {
    prop_oneof![
        1 => prop::option::weighted(0.8, ("[a-z]{0,3}", wild_u32(), wild_u32()))
            .prop_map(AssignMutation::Slot),
        1 => task_name().prop_map(AssignMutation::Task),
        4 => (0..7usize, wild_u32()).prop_map(|(k, v)| AssignMutation::Counts(k, v)),
        1 => wild_f64().prop_map(AssignMutation::Gamma),
        2 => prop::collection::vec(prop_oneof![8 => 0..=5i32, 1 => any::<i32>()], 0..40)
            .prop_map(AssignMutation::Body),
        2 => prop::option::of((
            prop_oneof![4 => 0..20u32, 1 => any::<u32>()],
            prop::collection::vec(prop_oneof![8 => 0..=5i32, 1 => any::<i32>()], 0..40),
        ))
        .prop_map(AssignMutation::Nca),
        1 => prop_oneof!["\\PC{0,20}", Just("{}".to_string()), Just("null".to_string())]
            .prop_map(AssignMutation::PolicyText),
        3 => (0..POLICY_FIELDS.len(), prop_oneof![4 => -2..70i64, 1 => any::<i64>()])
            .prop_map(|(k, v)| AssignMutation::PolicyField(k, v)),
        1 => any::<usize>().prop_map(AssignMutation::PolicyCut),
        1 => prop::option::of((
            prop_oneof![3 => 0.0..1.0f64, 1 => any::<f64>()],
            prop_oneof![3 => 0..4u32, 1 => any::<u32>()],
        ))
        .prop_map(AssignMutation::Floor),
        1 => prop_oneof![Just(String::new()), "[a-z:0-9]{1,5}"].prop_map(AssignMutation::Address),
    ]
}

fn mutate_assignment(a: &mut v1::Assignment, m: &AssignMutation) {
    match m {
        AssignMutation::Slot(s) => {
            a.slot = s.clone().map(|(job_id, task_index, shard)| v1::Slot {
                job_id,
                task_index,
                shard,
            })
        }
        AssignMutation::Task(t) => a.task = t.clone(),
        AssignMutation::Counts(k, v) => match *k {
            0 => a.shards = *v,
            1 => a.n_envs = *v,
            2 => a.horizon = *v,
            3 => a.width = *v,
            4 => a.height = *v,
            5 => a.body_episodes = *v,
            _ => a.other_dim = *v,
        },
        AssignMutation::Gamma(g) => a.gamma = *g,
        AssignMutation::Body(b) => a.fixed_body = b.clone(),
        AssignMutation::Nca(n) => {
            a.nca_design = n
                .clone()
                .map(|(design_steps, initial_design)| v1::NcaDesign {
                    design_steps,
                    initial_design,
                })
        }
        AssignMutation::Floor(f) => {
            a.empty_floor = f.map(|(probability, iterations)| v1::EmptyFloor {
                probability,
                iterations,
            })
        }
        AssignMutation::PolicyText(t) => a.policy_config_json = t.clone(),
        AssignMutation::PolicyField(k, v) => {
            // (After an edit that left no JSON object, nothing to set.)
            if let Ok(mut json @ serde_json::Value::Object(_)) =
                serde_json::from_str::<serde_json::Value>(&a.policy_config_json)
            {
                json[POLICY_FIELDS[*k]] = serde_json::json!(v);
                a.policy_config_json = json.to_string();
            }
        }
        AssignMutation::PolicyCut(p) => {
            let text = &a.policy_config_json;
            let mut cut = p % (text.len() + 1);
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            a.policy_config_json = text[..cut].to_string();
        }
        AssignMutation::Address(s) => a.learner_address = s.clone(),
    }
}

#[test]
fn mutated_assignments_never_panic() {
    let strategy = (
        valid_assignment(),
        prop::collection::vec(assign_mutation(), 1..3),
    );
    SUITE.run("mutated assignment", 2000, strategy, |(s, ms)| {
        let mut wire = s.to_wire();
        for m in &ms {
            mutate_assignment(&mut wire, m);
        }
        convert_assignment(wire)
    });
}

#[test]
fn decoded_assignment_bytes_never_panic() {
    let edits = prop::collection::vec(
        edit_strategy(&[0, 1, 0x7f, 0x80, 0xff, b'{', b'"', b'0']),
        1..4,
    );
    let strategy = (valid_assignment(), raw_bytes(), edits, any::<bool>());
    SUITE.run(
        "decoded assignment bytes",
        1500,
        strategy,
        |(s, raw, edits, edited)| {
            let bytes = if edited {
                apply_edits(s.to_wire().encode_to_vec(), &edits)
            } else {
                raw
            };
            if let Ok(slot) = v1::Slot::decode(bytes.as_slice()) {
                let _ = SlotId::try_from(Some(slot));
            }
            match v1::Assignment::decode(bytes.as_slice()) {
                Ok(a) => convert_assignment(a),
                Err(_) => Ok(Verdict::Refused),
            }
        },
    );
}

// ------------------------------------------------------------- (c) chunks

#[test]
fn split_payloads_reassemble() {
    let size = prop_oneof![
        4 => 0..300usize,
        2 => (CHUNK_BYTES - 2)..(CHUNK_BYTES + 3),
        1 => (2 * CHUNK_BYTES - 1)..(2 * CHUNK_BYTES + 2),
        1 => 0..(3 * CHUNK_BYTES + 5),
    ];
    SUITE.run(
        "split and reassemble",
        60,
        (size, any::<u8>()),
        |(n, seed)| {
            let payload: Vec<u8> = (0..n).map(|i| (i as u8).wrapping_mul(31) ^ seed).collect();
            let pieces = split(&payload);
            prop_assert!(!pieces.is_empty());
            prop_assert_eq!(pieces.len(), n.div_ceil(CHUNK_BYTES).max(1));
            let mut at = 0u64;
            for (offset, data) in &pieces {
                prop_assert_eq!(*offset, at);
                prop_assert!(data.len() <= CHUNK_BYTES);
                at += data.len() as u64;
            }
            let mut r = Reassembly::new("total_size", n as u64, n)
                .map_err(|e| TestCaseError::fail(e.to_string()))?;
            for (offset, data) in &pieces {
                r.push(*offset, data)
                    .map_err(|e| TestCaseError::fail(e.to_string()))?;
            }
            prop_assert_eq!(r.finish().ok(), Some(payload));
            Ok(true)
        },
    );
}

/// What is done to a valid chunk sequence before it is received.
#[derive(Clone, Debug)]
enum ChunkFault {
    None,
    Swap(usize, usize),
    Duplicate(usize),
    Drop(usize),
    /// Cut a chunk short (truncated stream or short read).
    Shorten(usize, usize),
    /// Append bytes to a chunk.
    Lengthen(usize, usize),
    /// Give a chunk another offset.
    Offset(usize, u64),
}

fn chunk_fault() -> impl Strategy<Value = ChunkFault> {
    prop_oneof![
        2 => Just(ChunkFault::None),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| ChunkFault::Swap(a, b)),
        1 => any::<usize>().prop_map(ChunkFault::Duplicate),
        1 => any::<usize>().prop_map(ChunkFault::Drop),
        1 => (any::<usize>(), 1..8usize).prop_map(|(i, k)| ChunkFault::Shorten(i, k)),
        1 => (any::<usize>(), 1..8usize).prop_map(|(i, k)| ChunkFault::Lengthen(i, k)),
        1 => (any::<usize>(), prop_oneof![0..64u64, Just(u64::MAX), Just(1 << 40)])
            .prop_map(|(i, o)| ChunkFault::Offset(i, o)),
    ]
}

/// The reassembly rules, stated independently (in u128, so nothing wraps):
/// the result of receiving `chunks` of a payload announced as `total`.
fn model(total: u64, limit: usize, chunks: &[(u64, Vec<u8>)]) -> Result<Vec<u8>, &'static str> {
    if u128::from(total) > limit as u128 {
        return Err("total_size");
    }
    let mut buf = Vec::new();
    for (offset, data) in chunks {
        if u128::from(*offset) != buf.len() as u128 {
            return Err("offset");
        }
        if (buf.len() + data.len()) as u128 > u128::from(total) {
            return Err("data");
        }
        buf.extend_from_slice(data);
    }
    if buf.len() as u128 != u128::from(total) {
        return Err("total_size");
    }
    Ok(buf)
}

#[test]
fn faulty_chunk_streams_are_refused() {
    let strategy = (
        prop::collection::vec(any::<u8>(), 0..200),
        prop::collection::vec(1..40usize, 1..8),
        prop_oneof![
            4 => Just(0i64),
            1 => -3..4i64,
        ],
        prop_oneof![
            3 => Just(None),
            1 => Just(Some(u64::MAX)),
            1 => Just(Some(1u64 << 40)),
            1 => (0..300u64).prop_map(Some),
        ],
        prop_oneof![3 => 0..400usize, 1 => Just(usize::MAX), 1 => Just(1usize << 40)],
        prop::collection::vec(chunk_fault(), 0..3),
    );
    SUITE.run(
        "faulty chunk streams",
        3000,
        strategy,
        |(payload, cuts, delta, announced, limit, faults)| {
            // Cut the payload at random sizes, then damage the sequence.
            let mut chunks: Vec<(u64, Vec<u8>)> = Vec::new();
            let mut at = 0;
            for c in cuts.iter().cycle() {
                if at >= payload.len() {
                    break;
                }
                let end = (at + c).min(payload.len());
                chunks.push((at as u64, payload[at..end].to_vec()));
                at = end;
            }
            if chunks.is_empty() {
                chunks.push((0, Vec::new()));
            }
            for f in &faults {
                let n = chunks.len();
                match *f {
                    ChunkFault::None => {}
                    ChunkFault::Swap(a, b) if n > 0 => chunks.swap(a % n, b % n),
                    ChunkFault::Duplicate(i) if n > 0 => {
                        let c = chunks[i % n].clone();
                        chunks.insert(i % n, c);
                    }
                    ChunkFault::Drop(i) if n > 0 => {
                        chunks.remove(i % n);
                    }
                    ChunkFault::Shorten(i, k) if n > 0 => {
                        let d = &mut chunks[i % n].1;
                        d.truncate(d.len().saturating_sub(k));
                    }
                    ChunkFault::Lengthen(i, k) if n > 0 => chunks[i % n].1.extend(vec![7; k]),
                    ChunkFault::Offset(i, o) if n > 0 => chunks[i % n].0 = o,
                    _ => {}
                }
            }
            let total = announced.unwrap_or_else(|| (payload.len() as i64 + delta).max(0) as u64);
            let expected = model(total, limit, &chunks);
            let got = Reassembly::new("total_size", total, limit).and_then(|mut r| {
                for (offset, data) in &chunks {
                    r.push(*offset, data)?;
                }
                r.finish()
            });
            match (&got, &expected) {
                (Ok(a), Ok(b)) => prop_assert_eq!(a, b),
                (Err(e), Err(field)) => {
                    prop_assert_eq!(e.field.as_str(), *field, "{}", e);
                    prop_assert!(!e.message.is_empty());
                }
                _ => prop_assert!(false, "got {got:?}, the rules say {expected:?}"),
            }
            Ok(got.is_ok())
        },
    );
}

#[test]
fn chunk_message_bytes_never_panic() {
    let edits = prop::collection::vec(edit_strategy(&[0, 1, 0x7f, 0x80, 0xff]), 1..4);
    let strategy = (
        raw_bytes(),
        prop::collection::vec(any::<u8>(), 0..64),
        any::<u64>(),
        edits,
        any::<bool>(),
    );
    SUITE.run(
        "decoded chunk messages",
        1500,
        strategy,
        |(raw, data, version, edits, edited)| {
            let bytes = if edited {
                let chunk = v1::DataChunk {
                    total_size: data.len() as u64,
                    data,
                    offset: 0,
                    version,
                };
                apply_edits(chunk.encode_to_vec(), &edits)
            } else {
                raw
            };
            let mut accepted = false;
            if let Ok(c) = v1::DataChunk::decode(bytes.as_slice()) {
                if let Ok(mut r) = Reassembly::new("total_size", c.total_size, 1 << 20) {
                    accepted = r.push(c.offset, &c.data).is_ok() && r.finish().is_ok();
                }
            }
            if let Ok(c) = v1::BatchChunk::decode(bytes.as_slice()) {
                if let Some(h) = c.header {
                    let _ = SlotId::try_from(h.slot);
                    let _ = Reassembly::new("header.total_size", h.total_size, 1 << 20);
                }
            }
            let _ = v1::ArtifactChunk::decode(bytes.as_slice());
            Ok(accepted)
        },
    );
}
