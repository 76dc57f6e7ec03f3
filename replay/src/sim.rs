//! Reference cases: read EvoGym golden-data cases (`construction`, `passive`,
//! `active`; schema in `shared/reference/evogym/README.md`), recompute them on
//! this simulator, and compare two files field by field.
//!
//! The output of [`replay`] has the same schema as the input, with every field
//! this simulator can produce, so `compare(reference, replay(reference))`
//! measures fidelity and the same code serves cases nobody has seen yet.

use preco_sim::{Body, Robot, RobotFileError, SimError, Simulator, StepOutcome, TreeNode};
use preco_sim::{World, WorldError};
use serde_json::{json, Map, Value};
use sha2::{Digest, Sha256};
use thiserror::Error;

/// Why a case could not be replayed.
#[derive(Debug, Error)]
pub enum ReplayError {
    /// A field is missing or has the wrong type or value.
    #[error("{source_name}: field {field}: {message}")]
    Field {
        /// The case file.
        source_name: String,
        /// JSON path of the field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The world or the robot could not be built.
    #[error(transparent)]
    World(#[from] WorldError),
    /// A simulator call failed.
    #[error("{0}")]
    Sim(#[from] SimError),
}

/// Kind of a reference case.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CaseKind {
    /// Robot construction, no stepping.
    Construction,
    /// Constant actions.
    Passive,
    /// Open-loop sine actions.
    Active,
    /// A whole task episode (replayed by [`crate::env`], compared here).
    Env,
}

/// Where the world of a case comes from.
#[derive(Clone, Debug)]
pub enum WorldSource {
    /// The built-in terrain named by the case's `env_id`.
    Builtin,
    /// An EvoGym world file, already loaded.
    Given(World),
}

struct Fields<'a> {
    v: &'a Value,
    source: &'a str,
}

impl<'a> Fields<'a> {
    fn err(&self, field: &str, message: impl Into<String>) -> ReplayError {
        ReplayError::Field {
            source_name: self.source.to_string(),
            field: field.to_string(),
            message: message.into(),
        }
    }
    fn get(&self, path: &str) -> Result<&'a Value, ReplayError> {
        let mut cur = self.v;
        for part in path.split('.') {
            cur = cur.get(part).ok_or_else(|| self.err(path, "missing"))?;
        }
        Ok(cur)
    }
    fn str(&self, path: &str) -> Result<&'a str, ReplayError> {
        let v = self.get(path)?;
        v.as_str()
            .ok_or_else(|| self.err(path, format!("expected a string, found {v}")))
    }
    fn uint(&self, path: &str) -> Result<usize, ReplayError> {
        let v = self.get(path)?;
        v.as_u64()
            .and_then(|u| usize::try_from(u).ok())
            .ok_or_else(|| self.err(path, format!("expected a non-negative integer, found {v}")))
    }
    fn f64(&self, path: &str) -> Result<f64, ReplayError> {
        let v = self.get(path)?;
        v.as_f64()
            .ok_or_else(|| self.err(path, format!("expected a number, found {v}")))
    }
}

/// The kind named by a case's `kind` field.
pub fn case_kind(case: &Value, source: &str) -> Result<CaseKind, ReplayError> {
    let f = Fields { v: case, source };
    match f.str("kind")? {
        "construction" => Ok(CaseKind::Construction),
        "passive" => Ok(CaseKind::Passive),
        "active" => Ok(CaseKind::Active),
        "env" => Ok(CaseKind::Env),
        other => Err(f.err(
            "kind",
            format!("{other:?} is not a reference case kind (construction, passive, active, env)"),
        )),
    }
}

/// The robot of a case.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CaseRobot {
    /// The body, top row first.
    pub body: Body,
    /// Explicit connections, `None` for EvoGym's full connectivity.
    pub connections: Option<Vec<(usize, usize)>>,
    /// World voxel x of the body's bottom-left cell.
    pub x: usize,
    /// World voxel y of the body's bottom-left cell.
    pub y: usize,
}

/// The robot of a case: body, connections and placement.
pub fn case_robot(case: &Value, source: &str) -> Result<CaseRobot, ReplayError> {
    let f = Fields { v: case, source };
    let Robot { body, connections } = Robot::from_json_at(f.get("robot")?, source, "robot.")
        .map_err(|e| match e {
            RobotFileError::Field { field, message, .. } => f.err(&field, message),
            other => f.err("robot", other.to_string()),
        })?;
    let x = f.uint("robot.placement_voxels.x")?;
    let y = f.uint("robot.placement_voxels.y")?;
    Ok(CaseRobot {
        body,
        connections,
        x,
        y,
    })
}

/// Builds the simulator of a case: the world plus the robot named `robot`.
pub fn case_simulator(
    case: &Value,
    source: &str,
    world: &WorldSource,
) -> Result<Simulator, ReplayError> {
    let f = Fields { v: case, source };
    let mut w = match world {
        WorldSource::Builtin => {
            World::builtin(f.str("env_id")?).map_err(|e| f.err("env_id", e.to_string()))?
        }
        WorldSource::Given(w) => w.clone(),
    };
    let r = case_robot(case, source)?;
    // The world grows to hold the robot: a placement far outside it would
    // allocate an absurd grid (or overflow), so it has the world files' limit.
    let need = (w.width() as u128).max(r.x as u128 + r.body.width() as u128)
        * (w.height() as u128).max(r.y as u128 + r.body.height() as u128);
    if need > preco_sim::MAX_FILE_CELLS {
        return Err(f.err(
            "robot.placement_voxels",
            format!(
                "({}, {}) would grow the world to {need} cells, more than the limit of {}",
                r.x,
                r.y,
                preco_sim::MAX_FILE_CELLS
            ),
        ));
    }
    // The world names only itself: say which case and field.
    w.add_object("robot", r.body, r.connections, r.x, r.y)
        .map_err(|e| f.err("robot", e.to_string()))?;
    Ok(Simulator::new(&w)?)
}

/// Actions of step `t`: the case's stored `actions` when present, else the schedule.
pub fn case_actions(
    case: &Value,
    source: &str,
    t: usize,
    n_act: usize,
) -> Result<Vec<f64>, ReplayError> {
    actions_for(&Fields { v: case, source }, t, n_act)
}

fn actions_for(f: &Fields<'_>, t: usize, n_act: usize) -> Result<Vec<f64>, ReplayError> {
    if let Some(list) = f.v.get("actions").and_then(Value::as_array) {
        if let Some(row) = list.get(t) {
            let field = format!("actions[{t}]");
            let row = row
                .as_array()
                .ok_or_else(|| f.err(&field, "expected a list of numbers"))?;
            let vals = row
                .iter()
                .map(|v| {
                    v.as_f64()
                        .ok_or_else(|| f.err(&field, format!("expected a number, found {v}")))
                })
                .collect::<Result<Vec<f64>, _>>()?;
            return Ok(vals);
        }
    }
    match f.str("action_schedule.type")? {
        "constant" => Ok(vec![f.f64("action_schedule.value")?; n_act]),
        "sin" => {
            let offset = f.f64("action_schedule.offset")?;
            let amplitude = f.f64("action_schedule.amplitude")?;
            let period = f.f64("action_schedule.period")?;
            let ppa = f.f64("action_schedule.phase_per_actuator")?;
            let phase0 = f.f64("action_schedule.phase0")?;
            Ok((0..n_act)
                .map(|i| {
                    let x =
                        (2.0 * std::f64::consts::PI * t as f64) / period + ppa * i as f64 + phase0;
                    (offset + amplitude * x.sin()).clamp(0.6, 1.6)
                })
                .collect())
        }
        other => Err(f.err(
            "action_schedule.type",
            format!("unknown schedule {other:?} (constant, sin)"),
        )),
    }
}

fn xy(x: &[f64], y: &[f64]) -> Value {
    json!([x, y])
}

/// A number rounded to 10 significant digits, as the reference writes "10d" fields.
pub fn round10(v: f64) -> Value {
    // 10 significant digits, as the reference writes "10d" fields.
    if v == 0.0 || !v.is_finite() {
        return json!(v);
    }
    let s = format!("{:.9e}", v);
    json!(s.parse::<f64>().unwrap_or(v))
}

/// The descriptive fields every replayed case copies from its input (ids,
/// robot, schedule, units), plus our substep count and length.
pub fn case_header(case: &Value) -> Map<String, Value> {
    let mut out = Map::new();
    for key in METADATA {
        if let Some(v) = case.get(key) {
            out.insert(key.to_string(), v.clone());
        }
    }
    out.insert(
        "substeps_per_step".into(),
        json!(preco_sim::physics::SUBSTEPS_PER_STEP),
    );
    out.insert("substep_dt".into(), json!(preco_sim::physics::DT));
    out
}

/// SHA-256 of the robot's positions at every step, `[2][n]` row-major little-endian f64.
pub fn positions_sha256(
    sim: &Simulator,
    robot: usize,
    steps: usize,
) -> Result<String, ReplayError> {
    let mut h = Sha256::new();
    for t in 0..=steps {
        let (x, y) = sim.object_positions(robot, t)?;
        for v in x.iter().chain(y) {
            h.update(v.to_le_bytes());
        }
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Recomputes a `construction`, `passive` or `active` case.
pub fn replay(case: &Value, source: &str, world: &WorldSource) -> Result<Value, ReplayError> {
    let kind = case_kind(case, source)?;
    let f = Fields { v: case, source };
    if kind == CaseKind::Env {
        return Err(f.err(
            "kind",
            "an env case is a task episode: replay it with `preco env replay`",
        ));
    }
    let mut sim = case_simulator(case, source, world)?;
    let robot = sim.object_index("robot").expect("the robot was just added");
    let mut out = case_header(case);
    let model = sim.shared_model();
    let robot_obj = &model.objects[robot];
    out.insert(
        "actuator_indices".into(),
        json!(robot_obj.actuator_grid_indices()),
    );
    out.insert(
        "object_load_order".into(),
        json!(model
            .objects
            .iter()
            .map(|o| o.name.clone())
            .collect::<Vec<_>>()),
    );
    out.insert("n_points_total".into(), json!(model.n_points()));
    match kind {
        CaseKind::Construction => construction_fields(&sim, robot, &mut out)?,
        CaseKind::Env => unreachable!("env cases returned above"),
        CaseKind::Passive | CaseKind::Active => {
            let steps = f.uint("steps")?;
            let n_act = robot_obj.actuators.len();
            let mut per_object = Map::new();
            for o in &model.objects {
                per_object.insert(o.name.clone(), json!(o.points.len()));
            }
            out.insert("n_points_per_object".into(), Value::Object(per_object));
            out.insert("steps".into(), json!(steps));
            let mut actions = Vec::new();
            let mut unstable = Vec::new();
            for t in 0..steps {
                let a = actions_for(&f, t, n_act)?;
                sim.set_action(robot, &a)
                    .map_err(|e| f.err(&format!("actions[{t}]"), e.to_string()))?;
                actions.push(a);
                if let StepOutcome::Unstable { .. } = sim.step() {
                    unstable.push(t + 1);
                    break;
                }
            }
            let done = sim.time();
            out.insert("steps_completed".into(), json!(done));
            out.insert("actions".into(), json!(actions));
            out.insert("unstable_steps".into(), json!(unstable));
            let mut com = Vec::new();
            let mut vel = Vec::new();
            let mut ort = Vec::new();
            for t in 0..=done {
                let c = sim.object_com(robot, t)?;
                let v = sim.object_com_velocity(robot, t)?;
                com.push(json!([round10(c.x), round10(c.y)]));
                vel.push(json!([round10(v.x), round10(v.y)]));
                ort.push(round10(sim.object_orientation(robot, t)?));
            }
            out.insert("robot_com".into(), Value::Array(com));
            out.insert("robot_com_vel".into(), Value::Array(vel));
            out.insert("robot_orientation".into(), Value::Array(ort));
            let wanted: Vec<usize> = match case.get("snapshot_steps").and_then(Value::as_array) {
                Some(list) => list
                    .iter()
                    .filter_map(Value::as_u64)
                    .map(|u| u as usize)
                    .collect(),
                None => (0..=done).collect(),
            };
            let wanted: Vec<usize> = wanted.into_iter().filter(|&t| t <= done).collect();
            let mut snaps = Map::new();
            for &t in &wanted {
                let s = sim.snapshot(t)?;
                snaps.insert(
                    t.to_string(),
                    json!({"positions": xy(s.x, s.y), "velocities": xy(s.vx, s.vy)}),
                );
            }
            out.insert("snapshot_steps".into(), json!(wanted));
            out.insert("snapshots".into(), Value::Object(snaps));
            out.insert(
                "robot_positions_sha256".into(),
                json!(positions_sha256(&sim, robot, done)?),
            );
        }
    }
    Ok(Value::Object(out))
}

fn construction_fields(
    sim: &Simulator,
    robot: usize,
    out: &mut Map<String, Value>,
) -> Result<(), ReplayError> {
    let m = sim.model();
    let r = &m.objects[robot];
    out.insert(
        "actuator_types".into(),
        json!(r
            .actuators
            .iter()
            .map(|&v| r.voxels[v].material.code())
            .collect::<Vec<_>>()),
    );
    out.insert("n_edges_total".into(), json!(m.n_edges()));
    out.insert("n_robot_points".into(), json!(r.points.len()));
    out.insert("n_robot_edges".into(), json!(r.edges.len()));
    let mut objects = Vec::new();
    for o in &m.objects {
        let voxels: Vec<Value> = o
            .voxels
            .iter()
            .map(|v| {
                json!({
                    "grid_index": v.grid_index,
                    "type": v.material.code(),
                    "points_tl_tr_br_bl": v.points,
                    "edges_top_right_bot_left": v.edges,
                    "neighbors_t_b_l_r_tl_tr_bl_br": v.neighbors.map(u8::from),
                })
            })
            .collect();
        let nodes: Vec<Value> = o
            .tree_nodes()
            .iter()
            .map(|n| match *n {
                TreeNode::Leaf(v) => json!([1, o.voxels[v].grid_index, -1, -1]),
                TreeNode::Inner(a, b) => json!([0, -1, a, b]),
            })
            .collect();
        objects.push(json!({
            "name": o.name,
            "is_robot": o.is_robot,
            "point_index_range": [o.points.start, o.points.end - 1],
            "edge_index_range": [o.edges.start, o.edges.end - 1],
            "grid_width": o.grid_width,
            "grid_height": o.grid_height,
            "placement_voxels": {"x": o.placement.0, "y": o.placement.1},
            "voxels": voxels,
            "surface_voxel_order": o.surface.iter().map(|&v| o.voxels[v].grid_index).collect::<Vec<_>>(),
            "bbtree_nodes": nodes,
            "bbtree_root": o.tree_root(),
        }));
    }
    out.insert("objects".into(), Value::Array(objects));
    out.insert("initial_positions".into(), xy(&m.initial_x, &m.initial_y));
    out.insert("point_mass".into(), json!(m.mass));
    out.insert("point_fixed".into(), json!(m.fixed));
    let edges: Vec<Value> = (0..m.n_edges())
        .map(|e| {
            json!([
                m.spring_a[e],
                m.spring_b[e],
                m.rest_length[e],
                m.stiffness[e]
            ])
        })
        .collect();
    out.insert("edges".into(), Value::Array(edges));
    out.insert(
        "edge_columns".into(),
        json!(["a_point", "b_point", "rest_length_m", "spring_const"]),
    );
    let c = sim.object_com(robot, 0)?;
    out.insert("initial_robot_com".into(), json!([c.x, c.y]));
    out.insert(
        "initial_robot_orientation".into(),
        json!(sim.object_orientation(robot, 0)?),
    );
    Ok(())
}

/// One line of a comparison: a field (and step window) and its largest error.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldReport {
    /// Field name, e.g. `snapshots.positions`.
    pub field: String,
    /// Step window `first..=last` for per-step fields, else `None`.
    pub window: Option<(usize, usize)>,
    /// Largest absolute difference over numbers (0 for exact matches).
    pub max_abs_error: f64,
    /// Number of values compared.
    pub values: usize,
    /// Number of non-numeric values (ints, bools, strings, lengths) that differ.
    pub mismatches: usize,
    /// Largest absolute error allowed.
    pub tolerance: f64,
}

impl FieldReport {
    /// True if within tolerance and without discrete mismatches.
    pub fn passed(&self) -> bool {
        self.mismatches == 0 && self.max_abs_error <= self.tolerance
    }
}

/// Allowed absolute error per field. Construction is exact. Per-step quantities
/// are stored by the reference rounded to 10 significant digits ("10d"), so a
/// bit-exact replay still differs by up to half a unit in the 10th digit: for
/// |values| below 10 that is at most 5e-10, and 1e-9 leaves room for the
/// rounding of our own output. Full-precision snapshots are compared with the
/// same 1e-9, far below anything physical (positions are ~0.1–10 m), so a
/// genuine modelling difference — which grows chaotically through contact —
/// cannot hide under it.
pub fn tolerance(kind: CaseKind, field: &str) -> f64 {
    match kind {
        CaseKind::Construction => 0.0,
        // Env cases store observations, rewards and COMs as 10d too; their
        // magnitudes stay below 10, where one unit in the 10th digit is 1e-9.
        CaseKind::Passive | CaseKind::Active | CaseKind::Env => match field {
            "actions" => 0.0,
            _ => 1e-9,
        },
    }
}

/// Fields that describe the case rather than results: copied by
/// [`case_header`], skipped by [`compare`].
const METADATA: [&str; 9] = [
    "schema_version",
    "kind",
    "case_id",
    "env_id",
    "evogym_commit",
    "material_types",
    "units",
    "robot",
    "action_schedule",
];

#[derive(Default)]
struct Acc {
    max: f64,
    values: usize,
    mismatches: usize,
}

impl Acc {
    fn walk(&mut self, a: &Value, b: &Value, wrap: Option<f64>) {
        match (a, b) {
            (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
                let (x, y) = (
                    x.as_f64().unwrap_or(f64::NAN),
                    y.as_f64().unwrap_or(f64::NAN),
                );
                let mut d = (x - y).abs();
                if let Some(p) = wrap {
                    d = d.min((p - d).abs());
                }
                self.values += 1;
                if d.is_nan() {
                    self.mismatches += 1;
                } else {
                    self.max = self.max.max(d);
                }
            }
            (Value::Array(x), Value::Array(y)) => {
                if x.len() != y.len() {
                    self.mismatches += 1;
                }
                for (u, v) in x.iter().zip(y) {
                    self.walk(u, v, wrap);
                }
            }
            (Value::Object(x), Value::Object(y)) => {
                for (k, u) in x {
                    match y.get(k) {
                        Some(v) => self.walk(u, v, wrap),
                        None => self.mismatches += 1,
                    }
                }
            }
            _ => {
                self.values += 1;
                if a != b {
                    self.mismatches += 1;
                }
            }
        }
    }
}

/// Step windows used to report per-step errors.
const WINDOWS: [(usize, usize); 6] = [
    (0, 0),
    (1, 10),
    (11, 50),
    (51, 100),
    (101, 200),
    (201, usize::MAX),
];

/// Compares `ours` against `reference` field by field (construction, passive and
/// active kinds): per-step fields are reported per step window.
pub fn compare(
    reference: &Value,
    ours: &Value,
    source: &str,
) -> Result<Vec<FieldReport>, ReplayError> {
    let kind = case_kind(reference, source)?;
    let (Some(rf), Some(of)) = (reference.as_object(), ours.as_object()) else {
        return Err(ReplayError::Field {
            source_name: source.into(),
            field: "(top level)".into(),
            message: "expected a JSON object".into(),
        });
    };
    let mut out = Vec::new();
    // Orientation wraps at 2 · 3.1415926, EvoGym's π.
    let wrap_of = |k: &str| (k == "robot_orientation").then_some(2.0 * preco_sim::query::EVOGYM_PI);
    let per_step = [
        "robot_com",
        "robot_com_vel",
        "robot_orientation",
        "obs",
        "reward",
        "terminated",
        "truncated",
    ];
    for (key, rv) in rf {
        if METADATA.contains(&key.as_str()) {
            continue;
        }
        let tol = tolerance(kind, key);
        let Some(ov) = of.get(key) else {
            out.push(FieldReport {
                field: key.clone(),
                window: None,
                max_abs_error: 0.0,
                values: 0,
                mismatches: 1,
                tolerance: tol,
            });
            continue;
        };
        if per_step.contains(&key.as_str()) || key == "snapshots" {
            for &(lo, hi) in &WINDOWS {
                let mut acc = Acc::default();
                let mut any = false;
                if key == "snapshots" {
                    if let (Some(rs), Some(os)) = (rv.as_object(), ov.as_object()) {
                        for (t, snap) in rs {
                            let Ok(step) = t.parse::<usize>() else {
                                continue;
                            };
                            if step < lo || step > hi {
                                continue;
                            }
                            any = true;
                            match os.get(t) {
                                Some(o) => acc.walk(snap, o, None),
                                None => acc.mismatches += 1,
                            }
                        }
                    }
                } else if let (Some(ra), Some(oa)) = (rv.as_array(), ov.as_array()) {
                    for t in lo..=hi.min(ra.len().saturating_sub(1)) {
                        if t >= ra.len() {
                            break;
                        }
                        any = true;
                        match oa.get(t) {
                            Some(o) => acc.walk(&ra[t], o, wrap_of(key)),
                            None => acc.mismatches += 1,
                        }
                    }
                }
                if any {
                    out.push(FieldReport {
                        field: key.clone(),
                        window: Some((lo, hi)),
                        max_abs_error: acc.max,
                        values: acc.values,
                        mismatches: acc.mismatches,
                        tolerance: tol,
                    });
                }
            }
            continue;
        }
        let mut acc = Acc::default();
        acc.walk(rv, ov, wrap_of(key));
        out.push(FieldReport {
            field: key.clone(),
            window: None,
            max_abs_error: acc.max,
            values: acc.values,
            mismatches: acc.mismatches,
            tolerance: tol,
        });
    }
    Ok(out)
}
