//! Property tests ("fuzzing") of the input parsers: the EvoGym world-file reader,
//! `Body::from_codes` and `Body::validate_connections`. None of them may panic on
//! any input; bad input must come back as a typed error.
//!
//! Each property runs a fixed number of cases (scaled by `PRECO_FUZZ_SCALE`);
//! every test writes how many inputs it tried to stderr, and the last one to
//! finish writes the total (`fuzz/suite.rs`).

#[path = "../../fuzz/suite.rs"]
mod suite;

use preco_sim::{Body, BodyError, Material, World, WorldError};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::OnceLock;
use suite::Suite;

static SUITE: Suite = Suite::new("fuzz_parsers", 6);

/// The 13 EvoGym reference world files (read once).
fn reference_texts() -> &'static [String] {
    static TEXTS: OnceLock<Vec<String>> = OnceLock::new();
    TEXTS.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/reference/evogym")
            .join("worlds");
        assert!(
            dir.is_dir(),
            "EvoGym reference world files not found at {}",
            dir.display()
        );
        World::builtin_names()
            .iter()
            .map(|id| {
                let p = dir.join(format!("{id}.json"));
                std::fs::read_to_string(&p)
                    .unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
            })
            .collect()
    })
}

/// An error the world reader may return for a file (never `Io`, `UnknownTerrain`,
/// `Body` or `EmptyObject`: those are caught as `Format` first or cannot happen).
fn check_reader_error(e: &WorldError) -> Result<(), TestCaseError> {
    match e {
        WorldError::Format { field, message, .. } => {
            prop_assert!(!field.is_empty() && !message.is_empty(), "{e}");
        }
        WorldError::Overlap { .. }
        | WorldError::DuplicateName { .. }
        | WorldError::NotConnected { .. } => {}
        other => prop_assert!(false, "unexpected error variant: {other:?}"),
    }
    prop_assert!(!e.to_string().is_empty());
    Ok(())
}

/// A parsed world must write and re-read to an equal world.
fn check_round_trip(world: &World) -> Result<(), TestCaseError> {
    let text = world.to_evogym_json();
    match World::from_evogym_json(&text, world.source_name()) {
        Ok(back) => {
            prop_assert_eq!(&back, world);
            prop_assert_eq!(back.to_evogym_json(), text);
        }
        Err(e) => prop_assert!(false, "re-reading the written world failed: {e}\n{text}"),
    }
    Ok(())
}

/// Parses arbitrary text: must not panic; any success must round-trip.
fn parse_anything(text: &str) -> Result<bool, TestCaseError> {
    match World::from_evogym_json(text, "fuzz") {
        Ok(world) => check_round_trip(&world).map(|()| true),
        Err(e) => check_reader_error(&e).map(|()| false),
    }
}

// ------------------------------------------------------------------ (a) raw text

#[test]
fn arbitrary_strings_never_panic() {
    // Half fully arbitrary Unicode, half drawn from JSON's own alphabet so that
    // more inputs get past the tokenizer.
    let strategy = prop_oneof![
        any::<String>(),
        "[{}\\[\\],:\"0-9a-z_ .eE+-]{0,120}",
        "\\{\"grid_width\": ?[0-9-]{1,3}, ?\"grid_height\": ?[0-9.]{1,3}, ?\"objects\": ?\\{[{}\\[\\],:\"0-9a-z_ ]{0,80}",
    ];
    SUITE.run("arbitrary strings", 4000, strategy, |s| parse_anything(&s));
}

/// One byte-level edit of a file.
#[derive(Clone, Debug)]
enum Edit {
    Set(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    /// Replace the byte by a digit (keeps most files valid JSON).
    Digit(usize, u8),
}

fn edit_strategy() -> impl Strategy<Value = Edit> {
    let interesting = prop::sample::select(b"0123456789-.,:[]{}\" e".to_vec());
    prop_oneof![
        1 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Set(p, b)),
        1 => (any::<usize>(), interesting.clone()).prop_map(|(p, b)| Edit::Set(p, b)),
        1 => (any::<usize>(), interesting).prop_map(|(p, b)| Edit::Insert(p, b)),
        1 => any::<usize>().prop_map(Edit::Delete),
        3 => (any::<usize>(), b'0'..=b'9').prop_map(|(p, d)| Edit::Digit(p, d)),
    ]
}

#[test]
fn mutated_world_files_never_panic() {
    let texts = reference_texts();
    let strategy = (0..texts.len(), prop::collection::vec(edit_strategy(), 1..4));
    SUITE.run("mutated world files", 1500, strategy, |(file, edits)| {
        let mut bytes = texts[file].as_bytes().to_vec();
        for e in edits {
            let n = bytes.len().max(1);
            match e {
                Edit::Set(p, b) | Edit::Digit(p, b) if !bytes.is_empty() => bytes[p % n] = b,
                Edit::Insert(p, b) => bytes.insert(p % (bytes.len() + 1), b),
                Edit::Delete(p) if !bytes.is_empty() => {
                    bytes.remove(p % n);
                }
                _ => {}
            }
        }
        parse_anything(&String::from_utf8_lossy(&bytes))
    });
}

// ------------------------------------------------------------- (b) world JSON

/// A generated object record: cells as (x, y, type) and how neighbours are listed.
#[derive(Clone, Debug)]
struct GenObject {
    name: usize,
    cells: Vec<(u64, u64, i64)>,
    /// 0: full both ways, 1: full one way, 2: none, 3: random lists.
    neighbor_mode: u8,
    random_neighbors: Vec<(usize, Vec<i64>)>,
    /// An extra neighbours key (a random index) when set.
    extra_key: Option<i64>,
}

const NAMES: [&str; 5] = ["ground", "package", "platform_1", "robot", "box"];

fn gen_object(w: u64, h: u64) -> impl Strategy<Value = GenObject> {
    let ty = prop_oneof![12 => 1..=5i64, 1 => -1..=7i64];
    // x may reach the width (the index then wraps onto the next row) and the last
    // row's wrap may leave the grid; most cells are inside.
    let cell = prop_oneof![
        8 => (0..w, 0..h),
        1 => (0..w + 1, 0..h + 1),
    ];
    (
        0..NAMES.len(),
        prop::collection::vec((cell, ty), 1..10),
        prop::bool::weighted(0.85),
        0..4u8,
        prop::collection::vec((0..10usize, prop::collection::vec(-1..40i64, 0..4)), 0..4),
        prop::option::weighted(0.1, -1..50i64),
    )
        .prop_map(
            |(name, cells, dedup, neighbor_mode, random_neighbors, extra_key)| {
                let mut cells: Vec<(u64, u64, i64)> =
                    cells.into_iter().map(|((x, y), t)| (x, y, t)).collect();
                if dedup {
                    let mut seen = BTreeSet::new();
                    cells.retain(|&(x, y, _)| seen.insert((x, y)));
                }
                GenObject {
                    name,
                    cells,
                    neighbor_mode,
                    random_neighbors,
                    extra_key,
                }
            },
        )
}

/// Writes the generated world as JSON (objects in the given order).
fn write_world(w: u64, h: u64, objects: &[GenObject]) -> String {
    let mut out = format!("{{\"grid_width\": {w}, \"grid_height\": {h}, \"objects\": {{");
    for (k, o) in objects.iter().enumerate() {
        if k > 0 {
            out.push_str(", ");
        }
        // x may exceed the width: the index then wraps onto another row, which the
        // reader must treat like any other index.
        let idx: Vec<i64> = o
            .cells
            .iter()
            .map(|&(x, y, _)| (y * w + x) as i64)
            .collect();
        let types: Vec<String> = o.cells.iter().map(|c| c.2.to_string()).collect();
        let adjacent = |a: i64, b: i64| {
            let (a, b) = (a as u64, b as u64);
            let (xa, ya, xb, yb) = (a % w, a / w, b % w, b / w);
            (ya == yb && xa.abs_diff(xb) == 1) || (xa == xb && ya.abs_diff(yb) == 1)
        };
        let mut lists: Vec<(String, Vec<i64>)> = Vec::new();
        match o.neighbor_mode {
            0 | 1 => {
                for &a in &idx {
                    let nb: Vec<i64> = idx
                        .iter()
                        .copied()
                        .filter(|&b| adjacent(a, b) && (o.neighbor_mode == 0 || b > a))
                        .collect();
                    lists.push((a.to_string(), nb));
                }
            }
            2 => {}
            _ => {
                for (i, nb) in &o.random_neighbors {
                    lists.push((idx[i % idx.len()].to_string(), nb.clone()));
                }
            }
        }
        if let Some(k) = o.extra_key {
            lists.push((k.to_string(), vec![]));
        }
        let neighbors: Vec<String> = lists
            .iter()
            .map(|(k, v)| {
                let v: Vec<String> = v.iter().map(|b| b.to_string()).collect();
                format!("\"{k}\": [{}]", v.join(", "))
            })
            .collect();
        let idx: Vec<String> = idx.iter().map(|i| i.to_string()).collect();
        out.push_str(&format!(
            "\"{}\": {{\"indices\": [{}], \"types\": [{}], \"neighbors\": {{{}}}}}",
            NAMES[o.name],
            idx.join(", "),
            types.join(", "),
            neighbors.join(", ")
        ));
    }
    out.push_str("}}");
    out
}

#[test]
fn random_world_json_parses_or_errors() {
    let strategy = (1..7u64, 1..7u64).prop_flat_map(|(w, h)| {
        (
            Just(w),
            Just(h),
            prop::collection::vec(gen_object(w, h), 0..4),
        )
    });
    SUITE.run("random world JSON", 3000, strategy, |(w, h, objects)| {
        let text = write_world(w, h, &objects);
        match World::from_evogym_json(&text, "gen") {
            Ok(world) => {
                // Every listed voxel is in the world with its material, and the
                // world only grew as far as the objects reach.
                let mut max = (1, 1);
                for o in &objects {
                    for &(x, y, t) in &o.cells {
                        let (x, y) = ((y * w + x) % w, (y * w + x) / w);
                        let (x, y) = (x as usize, y as usize);
                        prop_assert_eq!(Some(world.cell(x, y)), Material::from_code(t));
                        max = (max.0.max(x + 1), max.1.max(y + 1));
                    }
                }
                prop_assert_eq!((world.width(), world.height()), max);
                prop_assert_eq!(world.objects().len(), objects.len());
                check_round_trip(&world).map(|()| true)
            }
            Err(e) => check_reader_error(&e).map(|()| false),
        }
    });
}

/// An object added through the API: (codes, x, y, connection mode, keep mask).
type ApiObject = (Vec<Vec<i64>>, usize, usize, u8, Vec<bool>);

fn api_object() -> impl Strategy<Value = ApiObject> {
    (1..4usize, 1..4usize).prop_flat_map(|(w, h)| {
        (
            prop::collection::vec(prop::collection::vec(0..=5i64, w), h),
            0..8usize,
            0..8usize,
            0..3u8,
            prop::collection::vec(prop::bool::weighted(0.85), 24),
        )
    })
}

/// Cells and world-coordinate connections of each object, for comparing worlds
/// whose objects may have been trimmed to their bounding boxes.
type Footprint = (
    String,
    BTreeSet<(usize, usize, u8)>,
    BTreeSet<((usize, usize), (usize, usize))>,
);

fn footprint(world: &World) -> Vec<Footprint> {
    world
        .objects()
        .iter()
        .map(|o| {
            let (w, h) = (o.body.width(), o.body.height());
            let at = |i: usize| (o.x + i % w, o.y + h - 1 - i / w);
            let cells = o
                .body
                .cells()
                .iter()
                .enumerate()
                .filter(|(_, m)| **m != Material::Empty)
                .map(|(i, m)| (at(i).0, at(i).1, m.code()))
                .collect();
            let conns = o
                .connections
                .iter()
                .map(|&(a, b)| (at(a).min(at(b)), at(a).max(at(b))))
                .collect();
            (o.name.clone(), cells, conns)
        })
        .collect()
}

fn is_tight(body: &Body) -> bool {
    let (w, h) = (body.width(), body.height());
    let row_used = |r: usize| (0..w).any(|c| body.get(r, c) != Material::Empty);
    let col_used = |c: usize| (0..h).any(|r| body.get(r, c) != Material::Empty);
    row_used(0) && row_used(h - 1) && col_used(0) && col_used(w - 1)
}

#[test]
fn random_api_worlds_round_trip() {
    let strategy = prop::collection::vec(api_object(), 1..5);
    SUITE.run("random API worlds", 1500, strategy, |objects| {
        let mut world = World::new("api");
        for (k, (codes, x, y, mode, keep)) in objects.iter().enumerate() {
            let body = Body::from_codes(codes).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let connections = match mode {
                0 => None,
                1 => Some(body.full_connectivity()),
                _ => {
                    let full = body.full_connectivity();
                    Some(
                        full.iter()
                            .zip(keep.iter().cycle())
                            .filter(|(_, k)| **k)
                            .map(|(p, _)| *p)
                            .collect(),
                    )
                }
            };
            // Empty, disconnected or overlapping objects are refused; keep going.
            let _ = world.add_object(&format!("obj{k}"), body, connections, *x, *y);
        }
        let text = world.to_evogym_json();
        let back = match World::from_evogym_json(&text, "api") {
            Ok(b) => b,
            Err(e) => return Err(TestCaseError::fail(format!("{e}\n{text}"))),
        };
        prop_assert_eq!(footprint(&back), footprint(&world));
        prop_assert!(back.width() <= world.width() && back.height() <= world.height());
        for y in 0..world.height() {
            for x in 0..world.width() {
                prop_assert_eq!(back.cell(x, y), world.cell(x, y));
            }
        }
        // A refused object may still have grown the world (as in EvoGym), so exact
        // equality needs tight objects that also span the whole world.
        let extent = world.objects().iter().fold((1, 1), |(w, h), o| {
            (w.max(o.x + o.body.width()), h.max(o.y + o.body.height()))
        });
        let spans = extent == (world.width(), world.height());
        if spans && world.objects().iter().all(|o| is_tight(&o.body)) {
            prop_assert_eq!(&back, &world);
        }
        check_round_trip(&back)?;
        Ok(!world.objects().is_empty())
    });
}

// ------------------------------------------------------------- (c) Body inputs

#[test]
fn body_from_codes_ragged_rows() {
    let code = prop_oneof![8 => 0..=5i64, 1 => any::<i64>(), 1 => -2..9i64];
    let strategy = prop::collection::vec(prop::collection::vec(code, 0..5), 0..5);
    SUITE.run("Body::from_codes", 4000, strategy, |rows| {
        let result = Body::from_codes(&rows);
        let width = rows.first().map_or(0, Vec::len);
        let bad_code = rows
            .iter()
            .enumerate()
            .flat_map(|(r, row)| row.iter().enumerate().map(move |(c, &v)| (r, c, v)))
            .find(|&(_, _, v)| !(0..=5).contains(&v));
        // Codes are checked row by row before the shape, so an early bad code wins.
        let accepted = match result {
            Ok(body) => {
                prop_assert!(width > 0 && rows.iter().all(|r| r.len() == width));
                prop_assert!(bad_code.is_none());
                prop_assert_eq!(body.to_codes(), rows);
                true
            }
            Err(BodyError::UnknownMaterial { row, col, code }) => {
                prop_assert_eq!(Some((row, col, code)), bad_code);
                false
            }
            Err(BodyError::EmptyGrid { .. }) => {
                prop_assert!(bad_code.is_none());
                prop_assert!(rows.is_empty() || width == 0);
                false
            }
            Err(BodyError::NotRectangular { row, len, expected }) => {
                prop_assert!(bad_code.is_none());
                prop_assert_eq!(expected, width);
                prop_assert_eq!(rows[row].len(), len);
                prop_assert_ne!(len, width);
                false
            }
            Err(other) => return Err(TestCaseError::fail(format!("unexpected error {other:?}"))),
        };
        Ok(accepted)
    });
}

#[test]
fn body_validate_connections_random_pairs() {
    let strategy = (1..5usize, 1..5usize).prop_flat_map(|(w, h)| {
        let n = (w * h) as i64;
        let index = prop_oneof![6 => 0..n, 1 => -3..n + 3, 1 => any::<i64>()];
        (
            prop::collection::vec(prop::collection::vec(0..=5i64, w), h),
            prop::collection::vec((index.clone(), index), 0..8),
        )
    });
    SUITE.run(
        "Body::validate_connections",
        4000,
        strategy,
        |(codes, pairs)| {
            let body = Body::from_codes(&codes).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let (w, h) = (body.width(), body.height());
            let n = (w * h) as i64;
            // The first pair that is out of range, not adjacent, or touches an empty cell.
            let first_bad = pairs.iter().position(|&(a, b)| {
                if a < 0 || b < 0 || a >= n || b >= n {
                    return true;
                }
                let (a, b) = (a as usize, b as usize);
                let (ra, ca, rb, cb) = (a / w, a % w, b / w, b % w);
                let adjacent =
                    (ra == rb && ca.abs_diff(cb) == 1) || (ca == cb && ra.abs_diff(rb) == 1);
                !adjacent
                    || body.cells()[a] == Material::Empty
                    || body.cells()[b] == Material::Empty
            });
            let accepted = match body.validate_connections(&pairs) {
                Ok(out) => {
                    prop_assert_eq!(first_bad, None);
                    let expected: Vec<(usize, usize)> = pairs
                        .iter()
                        .map(|&(a, b)| (a as usize, b as usize))
                        .collect();
                    prop_assert_eq!(&out, &expected);
                    // Any valid list can be asked about connectivity.
                    let _ = body.is_connected_through(&out);
                    true
                }
                Err(
                    BodyError::ConnectionOutOfRange { index, .. }
                    | BodyError::ConnectionNotAdjacent { index, .. }
                    | BodyError::ConnectionToEmpty { index, .. },
                ) => {
                    prop_assert_eq!(Some(index), first_bad);
                    false
                }
                Err(other) => {
                    return Err(TestCaseError::fail(format!("unexpected error {other:?}")))
                }
            };
            Ok(accepted)
        },
    );
}
