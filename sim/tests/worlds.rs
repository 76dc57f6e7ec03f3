//! World files and built-in terrains: every built-in terrain against EvoGym's own
//! world file, the reader's validation errors, and writing worlds back out.

use preco_sim::{Body, Material, World, WorldError};
use std::collections::BTreeSet;
use std::path::PathBuf;

/// `shared/reference/evogym/worlds` next to the workspace.
fn reference_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/reference/evogym")
        .join("worlds");
    assert!(
        dir.is_dir(),
        "EvoGym reference world files not found at {} (expected shared/reference/evogym/worlds \
         beside the workspace); these tests compare the built-in terrains against them",
        dir.display()
    );
    dir
}

fn reference_text(env_id: &str) -> String {
    let path = reference_dir().join(format!("{env_id}.json"));
    std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read reference world file {}: {e}", path.display()))
}

fn pair_set(pairs: &[(usize, usize)]) -> BTreeSet<(usize, usize)> {
    pairs.iter().map(|&(a, b)| (a.min(b), a.max(b))).collect()
}

const IDS: [&str; 13] = [
    "Walker-v0",
    "BridgeWalker-v0",
    "UpStepper-v0",
    "DownStepper-v0",
    "ObstacleTraverser-v0",
    "ObstacleTraverser-v1",
    "Hurdler-v0",
    "GapJumper-v0",
    "PlatformJumper-v0",
    "Climber-v0",
    "Pusher-v0",
    "Carrier-v0",
    "Thrower-v0",
];

#[test]
fn builtin_names_are_the_13_tasks() {
    assert_eq!(World::builtin_names(), IDS);
    let files: BTreeSet<String> = std::fs::read_dir(reference_dir())
        .expect("reference dir readable")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    let expected: BTreeSet<String> = IDS.iter().map(|id| format!("{id}.json")).collect();
    assert_eq!(files, expected);
}

#[test]
fn every_builtin_equals_its_reference_file() {
    for id in World::builtin_names() {
        let builtin = World::builtin(id).unwrap_or_else(|e| panic!("builtin {id}: {e}"));
        let path = reference_dir().join(format!("{id}.json"));
        let parsed = World::from_evogym_file(&path).unwrap_or_else(|e| panic!("{id}: {e}"));
        assert_eq!(parsed.source_name(), path.display().to_string());

        // World size: grown exactly as far as EvoGym's from_json grows it, which for
        // the shipped files is the declared design grid.
        assert_eq!(
            (builtin.width(), builtin.height()),
            (parsed.width(), parsed.height()),
            "{id}: world size"
        );
        let raw: serde_json::Value = serde_json::from_str(&reference_text(id)).unwrap();
        assert_eq!(
            (builtin.width() as u64, builtin.height() as u64),
            (
                raw["grid_width"].as_u64().unwrap(),
                raw["grid_height"].as_u64().unwrap()
            ),
            "{id}: declared grid size"
        );

        // Every world cell.
        for y in 0..builtin.height() {
            for x in 0..builtin.width() {
                assert_eq!(
                    builtin.cell(x, y),
                    parsed.cell(x, y),
                    "{id}: cell ({x}, {y})"
                );
            }
        }

        // Objects: order, names, placement, grids, connections.
        let names = |w: &World| {
            w.objects()
                .iter()
                .map(|o| o.name.clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(names(&builtin), names(&parsed), "{id}: object order");
        for (b, p) in builtin.objects().iter().zip(parsed.objects()) {
            assert_eq!((b.x, b.y), (p.x, p.y), "{id}/{}: position", b.name);
            assert_eq!(
                (b.body.width(), b.body.height()),
                (p.body.width(), p.body.height()),
                "{id}/{}: grid size",
                b.name
            );
            for r in 0..b.body.height() {
                for c in 0..b.body.width() {
                    assert_eq!(
                        b.body.get(r, c),
                        p.body.get(r, c),
                        "{id}/{}: row {r} (from the top), column {c}",
                        b.name
                    );
                }
            }
            assert_eq!(b.body, p.body, "{id}/{}: body", b.name);
            assert_eq!(
                pair_set(&b.connections),
                pair_set(&p.connections),
                "{id}/{}: connections",
                b.name
            );
            // Every shipped file uses full connectivity.
            assert_eq!(
                pair_set(&p.connections),
                pair_set(&p.body.full_connectivity()),
                "{id}/{}: full connectivity",
                p.name
            );
            assert!(!b.is_robot(), "{id}/{}: terrain is no robot", b.name);
        }

        // And as whole values, with the same label.
        let relabelled = World::from_evogym_json(&reference_text(id), id).unwrap();
        assert_eq!(builtin, relabelled, "{id}: whole world");
        assert_eq!(builtin.source_name(), *id);
    }
}

#[test]
fn voxel_counts_match_the_spec() {
    let count = |id: &str, name: &str, m: Material| -> usize {
        let w = World::builtin(id).unwrap();
        let o = w.objects().iter().find(|o| o.name == name).unwrap();
        o.body.cells().iter().filter(|c| **c == m).count()
    };
    assert_eq!(
        count("BridgeWalker-v0", "new_object_2", Material::Fixed),
        92
    );
    assert_eq!(
        count("BridgeWalker-v0", "new_object_2", Material::Soft),
        104
    );
    assert_eq!(count("Climber-v0", "pipe", Material::Fixed), 190);
    assert_eq!(count("Pusher-v0", "package", Material::Soft), 6);
}

#[test]
fn robot_placements() {
    let table = [
        ("Walker-v0", (1, 1)),
        ("BridgeWalker-v0", (2, 5)),
        ("UpStepper-v0", (1, 1)),
        ("DownStepper-v0", (1, 11)),
        ("ObstacleTraverser-v0", (2, 1)),
        ("ObstacleTraverser-v1", (2, 4)),
        ("Hurdler-v0", (2, 4)),
        ("GapJumper-v0", (1, 6)),
        ("PlatformJumper-v0", (1, 6)),
        ("Climber-v0", (1, 1)),
        ("Pusher-v0", (1, 1)),
        ("Carrier-v0", (1, 1)),
        ("Thrower-v0", (1, 1)),
    ];
    assert_eq!(table.len(), World::builtin_names().len());
    let robot = Body::from_codes(&vec![vec![3; 5]; 5]).unwrap();
    for (id, xy) in table {
        assert_eq!(World::builtin_robot_placement(id), Some(xy), "{id}");
        // A full 5x5 robot fits there without overlapping the terrain.
        let mut world = World::builtin(id).unwrap();
        world
            .add_object("robot", robot.clone(), None, xy.0, xy.1)
            .unwrap_or_else(|e| panic!("{id}: {e}"));
    }
    assert_eq!(World::builtin_robot_placement("Walker-v1"), None);
}

#[test]
fn unknown_terrain_lists_valid_names() {
    match World::builtin("Swimmer-v0") {
        Err(WorldError::UnknownTerrain { name, valid }) => {
            assert_eq!(name, "Swimmer-v0");
            for id in IDS {
                assert!(valid.contains(id), "{valid}");
            }
        }
        other => panic!("expected UnknownTerrain, got {other:?}"),
    }
}

// ---------------------------------------------------------------- round trips

fn assert_round_trip(world: &World) {
    let text = world.to_evogym_json();
    let back = World::from_evogym_json(&text, world.source_name())
        .unwrap_or_else(|e| panic!("re-reading {}: {e}\n{text}", world.source_name()));
    assert_eq!(&back, world);
    assert_eq!(back.to_evogym_json(), text);
}

#[test]
fn round_trip_builtins() {
    for id in World::builtin_names() {
        assert_round_trip(&World::builtin(id).unwrap());
    }
}

#[test]
fn round_trip_with_robot_and_custom_connections() {
    let mut world = World::builtin("Carrier-v0").unwrap();
    // A tight robot (no empty border) with one connection removed; sorted pairs.
    let body = Body::from_codes(&[vec![3, 3, 4], vec![1, 0, 2], vec![3, 3, 3]]).unwrap();
    let mut conns = body.full_connectivity();
    conns.retain(|&p| p != (0, 1));
    world
        .add_object("robot", body, Some(conns.clone()), 1, 1)
        .unwrap();
    assert_round_trip(&world);
    let back = World::from_evogym_json(&world.to_evogym_json(), "x").unwrap();
    assert_eq!(back.objects()[2].connections, conns);
}

#[test]
fn written_file_lists_neighbors_both_ways() {
    let world = World::builtin("Pusher-v0").unwrap();
    let v: serde_json::Value = serde_json::from_str(&world.to_evogym_json()).unwrap();
    assert_eq!(v["grid_width"], 100);
    assert_eq!(v["grid_height"], 3);
    let package = &v["objects"]["package"];
    // Package at x 8-10, rows 1-2: world index y*100 + x.
    assert_eq!(
        package["indices"],
        serde_json::json!([108, 109, 110, 208, 209, 210])
    );
    assert_eq!(package["types"], serde_json::json!([2, 2, 2, 2, 2, 2]));
    assert_eq!(
        package["neighbors"]["109"],
        serde_json::json!([108, 110, 209])
    );
    assert_eq!(package["neighbors"]["208"], serde_json::json!([108, 209]));
}

#[test]
fn object_with_empty_border_is_trimmed_on_write() {
    let mut world = World::new("w");
    let body = Body::from_codes(&[vec![0, 0], vec![2, 0]]).unwrap();
    world.add_object("blob", body, None, 3, 1).unwrap();
    let back = World::from_evogym_json(&world.to_evogym_json(), "w").unwrap();
    let o = &back.objects()[0];
    assert_eq!((o.x, o.y, o.body.width(), o.body.height()), (3, 1, 1, 1));
    assert_eq!(back.cell(3, 1), Material::Soft);
}

// ---------------------------------------------------------------- parsing details

#[test]
fn parse_places_object_at_bounding_box_and_flips_rows() {
    // 4-wide grid; voxels (1,0) rigid, (1,1) soft, (2,1) fixed.
    let text = r#"{"grid_width": 4, "grid_height": 3, "objects": {"thing": {
        "indices": [5, 1, 6], "types": [2, 1, 5],
        "neighbors": {"1": [5], "5": [1, 6], "6": [5]}}}}"#;
    let w = World::from_evogym_json(text, "t").unwrap();
    assert_eq!((w.width(), w.height()), (3, 2));
    let o = &w.objects()[0];
    assert_eq!((o.x, o.y), (1, 0));
    assert_eq!(o.body.to_codes(), vec![vec![2, 5], vec![1, 0]]);
    assert_eq!(o.connections, vec![(0, 1), (0, 2)]);
    assert_eq!(w.cell(1, 0), Material::Rigid);
    assert_eq!(w.cell(2, 1), Material::Fixed);
}

#[test]
fn asymmetric_neighbors_still_connect() {
    let text = r#"{"grid_width": 3, "grid_height": 1, "objects": {"a": {
        "indices": [0, 1], "types": [1, 1], "neighbors": {"1": [0]}}}}"#;
    let w = World::from_evogym_json(text, "t").unwrap();
    assert_eq!(w.objects()[0].connections, vec![(0, 1)]);
}

#[test]
fn objects_keep_file_order() {
    let text = r#"{"grid_width": 3, "grid_height": 1, "objects": {
        "zeta": {"indices": [0], "types": [5], "neighbors": {"0": []}},
        "alpha": {"indices": [2], "types": [5], "neighbors": {}}}}"#;
    let w = World::from_evogym_json(text, "t").unwrap();
    let names: Vec<_> = w.objects().iter().map(|o| o.name.as_str()).collect();
    assert_eq!(names, ["zeta", "alpha"]);
    assert_eq!((w.width(), w.height()), (3, 1));
}

// ---------------------------------------------------------------- errors

/// Parses `text`, expecting a `Format` error; returns (field, message).
fn format_err(text: &str) -> (String, String) {
    match World::from_evogym_json(text, "test.json") {
        Err(WorldError::Format {
            source_name,
            field,
            message,
        }) => {
            assert_eq!(source_name, "test.json");
            (field, message)
        }
        other => panic!("expected a Format error for {text}, got {other:?}"),
    }
}

/// Asserts the error names `field` and its message contains every `parts`.
fn expect_format(text: &str, field: &str, parts: &[&str]) {
    let (f, m) = format_err(text);
    assert_eq!(f, field, "field for {text} (message: {m})");
    for p in parts {
        assert!(m.contains(p), "message {m:?} lacks {p:?} for {text}");
    }
    let shown = World::from_evogym_json(text, "test.json")
        .unwrap_err()
        .to_string();
    assert!(
        shown.contains("test.json") && shown.contains(field),
        "{shown}"
    );
}

/// A one-object world around `record` (the JSON of the object record).
fn one(record: &str) -> String {
    format!(r#"{{"grid_width": 4, "grid_height": 3, "objects": {{"ground": {record}}}}}"#)
}

#[test]
fn malformed_json() {
    expect_format("{", "(document)", &["invalid JSON"]);
    expect_format("", "(document)", &["invalid JSON"]);
    expect_format(
        r#"{"grid_width": 1} trailing"#,
        "(document)",
        &["invalid JSON"],
    );
    expect_format(&"[".repeat(10_000), "(document)", &["invalid JSON"]);
}

#[test]
fn root_must_be_an_object() {
    expect_format(
        "[1, 2]",
        "(root)",
        &["expected a JSON object", "array of 2"],
    );
    expect_format("42", "(root)", &["42"]);
    expect_format("null", "(root)", &["null"]);
}

#[test]
fn grid_size_fields() {
    let objs = r#""objects": {}"#;
    expect_format(
        &format!(r#"{{"grid_height": 1, {objs}}}"#),
        "grid_width",
        &["missing"],
    );
    expect_format(
        &format!(r#"{{"grid_width": 1, {objs}}}"#),
        "grid_height",
        &["missing"],
    );
    for (bad, shown) in [
        ("0", "0"),
        ("-3", "-3"),
        ("2.5", "2.5"),
        (r#""5""#, "\"5\""),
        ("null", "null"),
    ] {
        expect_format(
            &format!(r#"{{"grid_width": {bad}, "grid_height": 1, {objs}}}"#),
            "grid_width",
            &["positive integer", shown],
        );
        expect_format(
            &format!(r#"{{"grid_width": 1, "grid_height": {bad}, {objs}}}"#),
            "grid_height",
            &["positive integer", shown],
        );
    }
    // An empty objects map is a valid (empty, 1x1) world.
    let w = World::from_evogym_json(r#"{"grid_width": 1, "grid_height": 1, "objects": {}}"#, "e")
        .unwrap();
    assert_eq!((w.width(), w.height(), w.objects().len()), (1, 1, 0));
}

#[test]
fn objects_field() {
    expect_format(
        r#"{"grid_width": 1, "grid_height": 1}"#,
        "objects",
        &["missing"],
    );
    expect_format(
        r#"{"grid_width": 1, "grid_height": 1, "objects": [1]}"#,
        "objects",
        &["expected a JSON object", "array of 1"],
    );
    expect_format(
        &one("7"),
        "objects.ground",
        &["expected a JSON object", "7"],
    );
}

#[test]
fn record_fields() {
    expect_format(
        &one(r#"{"types": [5], "neighbors": {}}"#),
        "objects.ground.indices",
        &["missing"],
    );
    expect_format(
        &one(r#"{"indices": [0], "neighbors": {}}"#),
        "objects.ground.types",
        &["missing"],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5]}"#),
        "objects.ground.neighbors",
        &["missing"],
    );
    expect_format(
        &one(r#"{"indices": 0, "types": [5], "neighbors": {}}"#),
        "objects.ground.indices",
        &["expected an array", "0"],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": []}"#),
        "objects.ground.neighbors",
        &["expected a JSON object"],
    );
}

#[test]
fn lengths_differ() {
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5], "neighbors": {}}"#),
        "objects.ground.types",
        &["1 entries", "indices has 2"],
    );
}

#[test]
fn empty_object() {
    expect_format(
        &one(r#"{"indices": [], "types": [], "neighbors": {}}"#),
        "objects.ground.indices",
        &["empty", "at least one voxel"],
    );
}

#[test]
fn bad_indices() {
    expect_format(
        &one(r#"{"indices": [0, -2], "types": [5, 5], "neighbors": {}}"#),
        "objects.ground.indices[1]",
        &["negative", "-2"],
    );
    expect_format(
        &one(r#"{"indices": [12], "types": [5], "neighbors": {}}"#),
        "objects.ground.indices[0]",
        &["12", "outside the 4x3 grid"],
    );
    expect_format(
        &one(r#"{"indices": [1.5], "types": [5], "neighbors": {}}"#),
        "objects.ground.indices[0]",
        &["integer", "1.5"],
    );
    expect_format(
        &one(r#"{"indices": [3, 2, 3], "types": [5, 5, 5], "neighbors": {}}"#),
        "objects.ground.indices[2]",
        &["3", "listed twice", "indices[0]"],
    );
}

#[test]
fn bad_material_codes() {
    for (code, parts) in [
        ("7", vec!["unknown material code 7", "1..=5"]),
        ("0", vec!["code 0", "empty"]),
        ("-1", vec!["-1"]),
        ("2.0", vec!["integer", "2.0"]),
        (r#""soft""#, vec!["integer", "\"soft\""]),
    ] {
        expect_format(
            &one(&format!(
                r#"{{"indices": [0, 1], "types": [5, {code}], "neighbors": {{}}}}"#
            )),
            "objects.ground.types[1]",
            &parts,
        );
    }
}

#[test]
fn bad_neighbor_keys() {
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"0": [1], "2": [1]}}"#),
        "objects.ground.neighbors.2",
        &["key 2", "not one of this object's indices"],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": {"zero": []}}"#),
        "objects.ground.neighbors.zero",
        &["\"zero\"", "decimal"],
    );
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"01": [0]}}"#),
        "objects.ground.neighbors.01",
        &["\"01\"", "decimal"],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": {"-0": []}}"#),
        "objects.ground.neighbors.-0",
        &["\"-0\""],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": {"0 x": []}}"#),
        r#"objects.ground.neighbors["0 x"]"#,
        &["\"0 x\""],
    );
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": {"0": 1}}"#),
        "objects.ground.neighbors.0",
        &["expected an array", "1"],
    );
}

#[test]
fn bad_neighbor_values() {
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"0": [1, 4]}}"#),
        "objects.ground.neighbors.0[1]",
        &["neighbour 4", "voxel 0", "not one of this object's indices"],
    );
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"0": [-1]}}"#),
        "objects.ground.neighbors.0[0]",
        &["negative", "-1"],
    );
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"0": ["1"]}}"#),
        "objects.ground.neighbors.0[0]",
        &["integer", "\"1\""],
    );
    // 3 is the end of row 0 and 4 the start of row 1 in a 4-wide grid: not adjacent.
    expect_format(
        &one(r#"{"indices": [3, 4], "types": [5, 5], "neighbors": {"3": [4]}}"#),
        "objects.ground.neighbors.3[0]",
        &["neighbour 4", "not 4-adjacent", "voxel 3"],
    );
    // Diagonal.
    expect_format(
        &one(r#"{"indices": [0, 5], "types": [5, 5], "neighbors": {"5": [0]}}"#),
        "objects.ground.neighbors.5[0]",
        &["not 4-adjacent"],
    );
    // Itself.
    expect_format(
        &one(r#"{"indices": [0], "types": [5], "neighbors": {"0": [0]}}"#),
        "objects.ground.neighbors.0[0]",
        &["not 4-adjacent"],
    );
    // Vertical neighbours are fine.
    let w = World::from_evogym_json(
        &one(r#"{"indices": [1, 5], "types": [5, 2], "neighbors": {"1": [5]}}"#),
        "t",
    )
    .unwrap();
    assert_eq!(w.objects()[0].body.to_codes(), vec![vec![2], vec![5]]);
}

#[test]
fn duplicate_keys() {
    expect_format(
        r#"{"grid_width": 1, "grid_width": 2, "grid_height": 1, "objects": {}}"#,
        "grid_width",
        &["more than once"],
    );
    expect_format(
        &one(r#"{"indices": [0], "indices": [0], "types": [5], "neighbors": {}}"#),
        "objects.ground.indices",
        &["more than once"],
    );
    expect_format(
        &one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {"0": [1], "0": []}}"#),
        "objects.ground.neighbors.0",
        &["more than once"],
    );
    let text = r#"{"grid_width": 4, "grid_height": 1, "objects": {
        "a": {"indices": [0], "types": [5], "neighbors": {}},
        "a": {"indices": [2], "types": [5], "neighbors": {}}}}"#;
    assert!(matches!(
        World::from_evogym_json(text, "t"),
        Err(WorldError::DuplicateName { name, .. }) if name == "a"
    ));
}

#[test]
fn odd_object_names_are_quoted_in_paths() {
    let text = r#"{"grid_width": 4, "grid_height": 1, "objects": {"my box": {
        "indices": [0], "types": [9], "neighbors": {}}}}"#;
    expect_format(text, r#"objects["my box"].types[0]"#, &["9"]);
}

#[test]
fn overlapping_objects() {
    let text = r#"{"grid_width": 4, "grid_height": 2, "objects": {
        "ground": {"indices": [0, 1, 2, 3], "types": [5, 5, 5, 5],
                   "neighbors": {"0": [1], "1": [0, 2], "2": [1, 3], "3": [2]}},
        "box": {"indices": [2, 6], "types": [2, 2], "neighbors": {"2": [6], "6": [2]}}}}"#;
    match World::from_evogym_json(text, "t") {
        Err(WorldError::Overlap {
            name,
            other,
            cell_x,
            cell_y,
            ..
        }) => {
            assert_eq!((name.as_str(), other.as_str()), ("box", "ground"));
            assert_eq!((cell_x, cell_y), (2, 0));
        }
        other => panic!("expected Overlap, got {other:?}"),
    }
}

#[test]
fn disconnected_object() {
    let text = one(r#"{"indices": [0, 1], "types": [5, 5], "neighbors": {}}"#);
    assert!(matches!(
        World::from_evogym_json(&text, "t"),
        Err(WorldError::NotConnected { name, .. }) if name == "ground"
    ));
}

#[test]
fn absurd_world_size_is_refused() {
    let text = r#"{"grid_width": 100000, "grid_height": 100000, "objects": {"far": {
        "indices": [0, 9999999999], "types": [5, 5], "neighbors": {}}}}"#;
    expect_format(text, "objects.far.indices", &["100000x100000", "limit"]);
    // Two objects that are each small but together span a huge world.
    let text = r#"{"grid_width": 100000, "grid_height": 100000, "objects": {
        "a": {"indices": [99999], "types": [5], "neighbors": {}},
        "b": {"indices": [9999900000], "types": [5], "neighbors": {}}}}"#;
    expect_format(text, "objects.b.indices", &["limit"]);
}

#[test]
fn missing_file_is_an_io_error() {
    let path = reference_dir().join("No-Such-World-v9.json");
    match World::from_evogym_file(&path) {
        Err(WorldError::Io { path: p, .. }) => assert!(p.contains("No-Such-World-v9.json")),
        other => panic!("expected Io, got {other:?}"),
    }
}
