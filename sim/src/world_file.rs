//! EvoGym world files (`evogym/envs/sim_files/*.json`): reading and writing.
//!
//! A world file is a JSON object
//!
//! ```json
//! {"grid_width": 5, "grid_height": 2,
//!  "objects": {"ground": {"indices": [0, 1], "types": [5, 5],
//!                         "neighbors": {"0": [1], "1": [0]}}}}
//! ```
//!
//! where a voxel index is `y * grid_width + x` with `y` counted from the **bottom**
//! row. Each object becomes a [`WorldObject`](crate::WorldObject) whose grid is the
//! bounding box of its voxels, placed at the box's minimum `(x, y)`, and the objects
//! are added in file order, exactly as EvoGym's `EvoWorld.from_json` does (the world
//! starts 1×1 and grows only as far as the objects need; `grid_width` and
//! `grid_height` only decode the indices).
//!
//! The reader keeps the order of JSON object keys (objects are added in the order
//! they are written) and is strict about duplicated keys: a key that appears twice
//! in the same JSON object (a top-level field, a field of an object record or a
//! `neighbors` key) is reported as a [`WorldError::Format`] instead of silently
//! keeping the last value as `serde_json` would; an object *name* that appears
//! twice is reported as [`WorldError::DuplicateName`] when the second copy is added.
//! Unknown extra fields are ignored.

use crate::body::Body;
use crate::material::Material;
use crate::world::{World, WorldError};
use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::{self, Write as _};
use std::path::Path;

/// A parsed JSON value that keeps the order (and duplicates) of object keys.
///
/// `serde_json::Value` stores objects in a `BTreeMap` (sorted, last duplicate wins)
/// unless the `preserve_order` feature is on, so world files are parsed into this
/// tree instead.
enum Json {
    Null,
    Bool(bool),
    /// A non-negative integer.
    UInt(u64),
    /// A negative integer.
    NegInt(i64),
    Float(f64),
    Str(String),
    Array(Vec<Json>),
    Object(Vec<(String, Json)>),
}

struct JsonVisitor;

impl<'de> Visitor<'de> for JsonVisitor {
    type Value = Json;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("any JSON value")
    }

    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Json, E> {
        Ok(Json::Bool(v))
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Json, E> {
        Ok(match u64::try_from(v) {
            Ok(u) => Json::UInt(u),
            Err(_) => Json::NegInt(v),
        })
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Json, E> {
        Ok(Json::UInt(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Json, E> {
        Ok(Json::Float(v))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Json, E> {
        Ok(Json::Str(v.to_string()))
    }

    fn visit_string<E: de::Error>(self, v: String) -> Result<Json, E> {
        Ok(Json::Str(v))
    }

    fn visit_unit<E: de::Error>(self) -> Result<Json, E> {
        Ok(Json::Null)
    }

    fn visit_none<E: de::Error>(self) -> Result<Json, E> {
        Ok(Json::Null)
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Json, D::Error> {
        Json::deserialize(d)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Json, A::Error> {
        let mut out = Vec::new();
        while let Some(v) = seq.next_element::<Json>()? {
            out.push(v);
        }
        Ok(Json::Array(out))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Json, A::Error> {
        let mut out = Vec::new();
        while let Some((k, v)) = map.next_entry::<String, Json>()? {
            out.push((k, v));
        }
        Ok(Json::Object(out))
    }
}

impl<'de> Deserialize<'de> for Json {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Json, D::Error> {
        d.deserialize_any(JsonVisitor)
    }
}

/// Short human-readable rendering of a value for error messages.
fn describe(v: &Json) -> String {
    match v {
        Json::Null => "null".to_string(),
        Json::Bool(b) => b.to_string(),
        Json::UInt(u) => u.to_string(),
        Json::NegInt(i) => i.to_string(),
        Json::Float(f) => format!("{f:?}"),
        Json::Str(s) => {
            let mut short: String = s.chars().take(40).collect();
            if short.len() < s.len() {
                short.push_str("...");
            }
            format!("the string {}", json_string(&short))
        }
        Json::Array(a) => format!("an array of {} elements", a.len()),
        Json::Object(o) => format!("an object with {} keys", o.len()),
    }
}

/// JSON string literal for `s` (quotes and escapes included).
fn json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if u32::from(c) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", u32::from(c));
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// `parent.key`, or `parent["key"]` when the key is not a plain word.
fn path_key(parent: &str, key: &str) -> String {
    let plain = !key.is_empty()
        && key
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    match (parent.is_empty(), plain) {
        (true, true) => key.to_string(),
        (true, false) => format!("[{}]", json_string(key)),
        (false, true) => format!("{parent}.{key}"),
        (false, false) => format!("{parent}[{}]", json_string(key)),
    }
}

/// Largest world (in cells, width × height) a file may describe. EvoGym's own task
/// worlds have at most a few thousand cells; the limit only stops a malformed file
/// from making the reader allocate an absurd grid (case files use it too).
pub const MAX_FILE_CELLS: u128 = 1 << 20;

/// Error-building context: the file name.
struct Ctx<'a> {
    source_name: &'a str,
}

impl Ctx<'_> {
    fn err(&self, field: impl Into<String>, message: impl Into<String>) -> WorldError {
        WorldError::Format {
            source_name: self.source_name.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }

    /// The entries of a JSON object in text order, duplicated keys included.
    fn entries<'j>(&self, v: &'j Json, path: &str) -> Result<&'j [(String, Json)], WorldError> {
        match v {
            Json::Object(entries) => Ok(entries),
            _ => Err(self.err(
                field_name(path),
                format!("expected a JSON object, found {}", describe(v)),
            )),
        }
    }

    /// The entries of a JSON object, rejecting duplicated keys.
    fn object<'j>(&self, v: &'j Json, path: &str) -> Result<&'j [(String, Json)], WorldError> {
        let entries = self.entries(v, path)?;
        let mut seen = BTreeSet::new();
        for (k, _) in entries {
            if !seen.insert(k.as_str()) {
                return Err(self.err(
                    path_key(path, k),
                    format!("key {} appears more than once", json_string(k)),
                ));
            }
        }
        Ok(entries)
    }

    /// A required field of a JSON object.
    fn field<'j>(
        &self,
        entries: &'j [(String, Json)],
        path: &str,
        key: &str,
    ) -> Result<&'j Json, WorldError> {
        entries
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .ok_or_else(|| self.err(path_key(path, key), "missing required field"))
    }

    fn array<'j>(&self, v: &'j Json, path: &str) -> Result<&'j [Json], WorldError> {
        match v {
            Json::Array(a) => Ok(a),
            _ => Err(self.err(path, format!("expected an array, found {}", describe(v)))),
        }
    }

    /// A non-negative integer; `what` names it in the message.
    fn uint(&self, v: &Json, path: &str, what: &str) -> Result<u64, WorldError> {
        match v {
            Json::UInt(u) => Ok(*u),
            Json::NegInt(i) => {
                Err(self.err(path, format!("{what} must not be negative, found {i}")))
            }
            _ => Err(self.err(
                path,
                format!(
                    "{what} must be a non-negative integer, found {}",
                    describe(v)
                ),
            )),
        }
    }
}

fn field_name(path: &str) -> String {
    if path.is_empty() {
        "(root)".to_string()
    } else {
        path.to_string()
    }
}

/// One validated object record.
struct ParsedObject {
    /// World cell (x, y) of each listed voxel, in file order.
    cells: Vec<(u64, u64)>,
    materials: Vec<Material>,
    /// Connected voxel pairs as positions into `cells`, each unordered pair once.
    pairs: BTreeSet<(usize, usize)>,
}

fn parse_object(
    ctx: &Ctx,
    rec: &Json,
    path: &str,
    grid_width: u64,
    grid_height: u64,
) -> Result<ParsedObject, WorldError> {
    let entries = ctx.object(rec, path)?;
    let indices_path = path_key(path, "indices");
    let types_path = path_key(path, "types");
    let neighbors_path = path_key(path, "neighbors");
    let indices = ctx.array(ctx.field(entries, path, "indices")?, &indices_path)?;
    let types = ctx.array(ctx.field(entries, path, "types")?, &types_path)?;
    let neighbors_value = ctx.field(entries, path, "neighbors")?;
    // Duplicated keys are checked in the neighbours loop, after the indices.
    let neighbors = ctx.entries(neighbors_value, &neighbors_path)?;
    if indices.len() != types.len() {
        return Err(ctx.err(
            types_path,
            format!(
                "has {} entries but indices has {}; they must have the same length",
                types.len(),
                indices.len()
            ),
        ));
    }
    if indices.is_empty() {
        return Err(ctx.err(
            indices_path,
            "is an empty array; an object needs at least one voxel",
        ));
    }
    let n_cells = u128::from(grid_width) * u128::from(grid_height);
    let mut position: HashMap<u64, usize> = HashMap::with_capacity(indices.len());
    let mut cells = Vec::with_capacity(indices.len());
    let mut materials = Vec::with_capacity(indices.len());
    for (k, (iv, tv)) in indices.iter().zip(types).enumerate() {
        let ipath = format!("{indices_path}[{k}]");
        let index = ctx.uint(iv, &ipath, "a voxel index")?;
        if u128::from(index) >= n_cells {
            return Err(ctx.err(
                ipath,
                format!(
                    "voxel index {index} is outside the {grid_width}x{grid_height} grid \
                     (valid: 0..{n_cells})"
                ),
            ));
        }
        if let Some(first) = position.insert(index, k) {
            return Err(ctx.err(
                ipath,
                format!("voxel index {index} is listed twice (also at {indices_path}[{first}])"),
            ));
        }
        cells.push((index % grid_width, index / grid_width));
        let tpath = format!("{types_path}[{k}]");
        let material =
            match tv {
                Json::UInt(code @ 1..=5) => Material::from_code(*code as i64),
                Json::UInt(0) => return Err(ctx.err(
                    tpath,
                    "material code 0 (empty) cannot be listed as a voxel; valid codes are 1..=5",
                )),
                Json::UInt(code) => {
                    return Err(ctx.err(
                        tpath,
                        format!("unknown material code {code}; valid codes are 1..=5"),
                    ))
                }
                Json::NegInt(code) => {
                    return Err(ctx.err(
                        tpath,
                        format!("unknown material code {code}; valid codes are 1..=5"),
                    ))
                }
                _ => None,
            };
        let Some(material) = material else {
            return Err(ctx.err(
                tpath,
                format!(
                    "material code must be an integer 1..=5, found {}",
                    describe(tv)
                ),
            ));
        };
        materials.push(material);
    }
    let mut pairs = BTreeSet::new();
    let mut seen_keys = BTreeSet::new();
    for (key, list) in neighbors {
        let kpath = path_key(&neighbors_path, key);
        if !seen_keys.insert(key.as_str()) {
            return Err(ctx.err(
                kpath,
                format!("key {} appears more than once", json_string(key)),
            ));
        }
        let a = match key.parse::<u64>() {
            Ok(a) if a.to_string() == *key => a,
            _ => {
                return Err(ctx.err(
                    kpath,
                    format!(
                        "key {} is not a voxel index written as a decimal integer",
                        json_string(key)
                    ),
                ))
            }
        };
        let Some(&ka) = position.get(&a) else {
            return Err(ctx.err(
                kpath,
                format!("key {a} is not one of this object's indices"),
            ));
        };
        let list = ctx.array(list, &kpath)?;
        for (m, bv) in list.iter().enumerate() {
            let bpath = format!("{kpath}[{m}]");
            let b = ctx.uint(bv, &bpath, "a neighbour index")?;
            let Some(&kb) = position.get(&b) else {
                return Err(ctx.err(
                    bpath,
                    format!("neighbour {b} of voxel {a} is not one of this object's indices"),
                ));
            };
            let (xa, ya) = cells[ka];
            let (xb, yb) = cells[kb];
            let adjacent = (ya == yb && xa.abs_diff(xb) == 1) || (xa == xb && ya.abs_diff(yb) == 1);
            if !adjacent {
                return Err(ctx.err(
                    bpath,
                    format!(
                        "neighbour {b} (x {xb}, y {yb}) is not 4-adjacent to voxel {a} \
                         (x {xa}, y {ya}) in the {grid_width}-wide grid"
                    ),
                ));
            }
            pairs.insert((ka.min(kb), ka.max(kb)));
        }
    }
    Ok(ParsedObject {
        cells,
        materials,
        pairs,
    })
}

impl World {
    /// Reads an EvoGym world file from its text; `source_name` labels errors and
    /// becomes the world's [`source_name`](World::source_name).
    ///
    /// Objects are added in file order, each placed at the minimum `(x, y)` of its
    /// voxels with its bounding box as its grid and its `neighbors` as its
    /// connections, exactly as EvoGym's `EvoWorld.from_json`. Every problem with the
    /// file is a [`WorldError::Format`] naming the JSON field (e.g.
    /// `objects.ground.types[3]`) and the offending value; problems with the
    /// resulting objects (overlap, a duplicated object name, an object that is not
    /// one connected piece) are the errors of [`World::add_object`].
    ///
    /// ```
    /// use preco_sim::World;
    /// let text = r#"{"grid_width": 3, "grid_height": 2, "objects": {"box": {
    ///     "indices": [4, 5], "types": [2, 1], "neighbors": {"4": [5], "5": [4]}}}}"#;
    /// let world = World::from_evogym_json(text, "box.json").unwrap();
    /// let obj = &world.objects()[0];
    /// assert_eq!((obj.x, obj.y, obj.body.width(), obj.body.height()), (1, 1, 2, 1));
    /// assert_eq!(obj.connections, vec![(0, 1)]);
    /// assert_eq!((world.width(), world.height()), (3, 2));
    /// ```
    pub fn from_evogym_json(text: &str, source_name: &str) -> Result<World, WorldError> {
        let ctx = Ctx { source_name };
        let doc: Json = serde_json::from_str(text)
            .map_err(|e| ctx.err("(document)", format!("invalid JSON: {e}")))?;
        let root = ctx.object(&doc, "")?;
        let grid_width = positive(&ctx, ctx.field(root, "", "grid_width")?, "grid_width")?;
        let grid_height = positive(&ctx, ctx.field(root, "", "grid_height")?, "grid_height")?;
        // Duplicated object names are left to `add_object` (DuplicateName).
        let objects = ctx.entries(ctx.field(root, "", "objects")?, "objects")?;

        let mut world = World::new(source_name);
        // World extent after the objects so far (EvoGym's world starts 1x1).
        let (mut need_w, mut need_h) = (1u64, 1u64);
        for (name, rec) in objects {
            let path = path_key("objects", name);
            let obj = parse_object(&ctx, rec, &path, grid_width, grid_height)?;
            let min_x = obj.cells.iter().map(|c| c.0).min().unwrap_or(0);
            let max_x = obj.cells.iter().map(|c| c.0).max().unwrap_or(0);
            let min_y = obj.cells.iter().map(|c| c.1).min().unwrap_or(0);
            let max_y = obj.cells.iter().map(|c| c.1).max().unwrap_or(0);
            need_w = need_w.max(max_x + 1);
            need_h = need_h.max(max_y + 1);
            let need = u128::from(need_w) * u128::from(need_h);
            let too_big = || {
                ctx.err(
                    path_key(&path, "indices"),
                    format!(
                        "the world would need {need_w}x{need_h} = {need} cells, more than the \
                         limit of {MAX_FILE_CELLS}"
                    ),
                )
            };
            if need > MAX_FILE_CELLS {
                return Err(too_big());
            }
            let to_usize = |v: u64| usize::try_from(v).map_err(|_| too_big());
            let (x0, y0, x1, y1) = (
                to_usize(min_x)?,
                to_usize(min_y)?,
                to_usize(max_x)?,
                to_usize(max_y)?,
            );
            let w = x1 - x0 + 1;
            let h = y1 - y0 + 1;
            // Top row first: local row 0 is the highest world row y1.
            let flat: Vec<usize> = obj
                .cells
                .iter()
                .map(|&(x, y)| (y1 - y as usize) * w + (x as usize - x0))
                .collect();
            let mut rows = vec![vec![Material::Empty; w]; h];
            for (&i, &m) in flat.iter().zip(&obj.materials) {
                rows[i / w][i % w] = m;
            }
            let body = Body::new(&rows).map_err(|error| WorldError::Body {
                source_name: source_name.to_string(),
                name: name.clone(),
                error,
            })?;
            let connections: BTreeSet<(usize, usize)> = obj
                .pairs
                .iter()
                .map(|&(a, b)| {
                    let (a, b) = (flat[a], flat[b]);
                    (a.min(b), a.max(b))
                })
                .collect();
            world.add_object(name, body, Some(connections.into_iter().collect()), x0, y0)?;
        }
        Ok(world)
    }

    /// Reads an EvoGym world file from disk (see [`World::from_evogym_json`]); the
    /// path labels errors.
    pub fn from_evogym_file(path: impl AsRef<Path>) -> Result<World, WorldError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| WorldError::Io {
            path: name.clone(),
            error,
        })?;
        World::from_evogym_json(&text, &name)
    }

    /// Writes this world in EvoGym's world-file format, objects in insertion order,
    /// with `grid_width = self.width()` and `grid_height = self.height()`, each
    /// object's non-empty voxels in ascending world index and every connection
    /// listed in both directions under `neighbors`.
    ///
    /// Reading the text back with [`World::from_evogym_json`] (and the same source
    /// name) gives an equal world whenever every object's grid is the bounding box
    /// of its voxels and its connections are sorted `(low, high)` pairs without
    /// repeats — true of every world read from a file, of the built-in terrains, and
    /// of any object added with full connectivity and no empty border rows or
    /// columns. Otherwise the file holds the same voxels and connections but an
    /// object's empty border is dropped (its position moves accordingly) and its
    /// connections come back in that canonical order.
    pub fn to_evogym_json(&self) -> String {
        let gw = self.width();
        let mut out = String::new();
        let _ = write!(
            out,
            "{{\"grid_width\":{},\"grid_height\":{},\"objects\":{{",
            gw,
            self.height()
        );
        for (n, obj) in self.objects().iter().enumerate() {
            if n > 0 {
                out.push(',');
            }
            let (w, h) = (obj.body.width(), obj.body.height());
            // World index of the cell at local flat index i (top row first).
            let world_index = |i: usize| (obj.y + h - 1 - i / w) * gw + obj.x + i % w;
            let mut voxels: BTreeMap<usize, (u8, BTreeSet<usize>)> = BTreeMap::new();
            for (i, m) in obj.body.cells().iter().enumerate() {
                if *m != Material::Empty {
                    voxels.insert(world_index(i), (m.code(), BTreeSet::new()));
                }
            }
            for &(a, b) in &obj.connections {
                let (wa, wb) = (world_index(a), world_index(b));
                if let Some(v) = voxels.get_mut(&wa) {
                    v.1.insert(wb);
                }
                if let Some(v) = voxels.get_mut(&wb) {
                    v.1.insert(wa);
                }
            }
            let join = |it: &mut dyn Iterator<Item = String>| it.collect::<Vec<_>>().join(",");
            let _ = write!(
                out,
                "\n{}:{{\"indices\":[{}],\"types\":[{}],\"neighbors\":{{{}}}}}",
                json_string(&obj.name),
                join(&mut voxels.keys().map(|i| i.to_string())),
                join(&mut voxels.values().map(|v| v.0.to_string())),
                join(&mut voxels.iter().map(|(i, v)| {
                    format!("\"{i}\":[{}]", join(&mut v.1.iter().map(|j| j.to_string())))
                })),
            );
        }
        out.push_str("}}\n");
        out
    }
}

/// A strictly positive integer top-level field.
fn positive(ctx: &Ctx, v: &Json, field: &str) -> Result<u64, WorldError> {
    match v {
        Json::UInt(u) if *u > 0 => Ok(*u),
        _ => Err(ctx.err(
            field,
            format!("must be a positive integer, found {}", describe(v)),
        )),
    }
}
