//! Named arrays in a safetensors file, written atomically.
//!
//! Weights, optimiser moments, normaliser statistics and episode logs all go
//! through [`TensorFile`], so every file preco writes has one format and one
//! set of checks on load (names, dtypes, shapes, with the file and tensor in
//! every error).

use crate::PolicyError;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The values of one stored array.
#[derive(Clone, Debug, PartialEq)]
pub enum ArrayData {
    /// 32-bit floats (network weights, optimiser state).
    F32(Vec<f32>),
    /// 64-bit floats (normaliser statistics, episode logs).
    F64(Vec<f64>),
    /// 64-bit integers (counters).
    I64(Vec<i64>),
}

impl ArrayData {
    fn len(&self) -> usize {
        match self {
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
            ArrayData::I64(v) => v.len(),
        }
    }

    fn dtype(&self) -> Dtype {
        match self {
            ArrayData::F32(_) => Dtype::F32,
            ArrayData::F64(_) => Dtype::F64,
            ArrayData::I64(_) => Dtype::I64,
        }
    }

    fn bytes(&self) -> Vec<u8> {
        match self {
            ArrayData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// One named array: shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Shape (row-major).
    pub shape: Vec<usize>,
    /// Values.
    pub data: ArrayData,
}

/// A set of named arrays plus string metadata, stored as one safetensors file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TensorFile {
    /// Arrays by name.
    pub arrays: BTreeMap<String, Array>,
    /// String metadata (the safetensors header's `__metadata__`).
    pub metadata: BTreeMap<String, String>,
}

impl TensorFile {
    /// Adds an array (replacing one of the same name).
    pub fn insert(&mut self, name: impl Into<String>, shape: Vec<usize>, data: ArrayData) {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        self.arrays.insert(name.into(), Array { shape, data });
    }

    /// Serialises to bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let bytes: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = self
            .arrays
            .iter()
            .map(|(k, a)| (k.clone(), a.shape.clone(), a.data.dtype(), a.data.bytes()))
            .collect();
        let views = bytes
            .iter()
            .map(|(k, shape, dtype, b)| {
                TensorView::new(*dtype, shape.clone(), b)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| format!("tensor `{k}`: {e}"))
            })
            .collect::<Result<Vec<_>, String>>()?;
        if views.is_empty() {
            // The library writes a broken header for a file without
            // tensors; such a file is only its header.
            let mut header = serde_json::Map::new();
            if !self.metadata.is_empty() {
                let meta = self
                    .metadata
                    .iter()
                    .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
                    .collect();
                header.insert("__metadata__".into(), serde_json::Value::Object(meta));
            }
            let text = serde_json::Value::Object(header).to_string();
            let mut bytes = (text.len() as u64).to_le_bytes().to_vec();
            bytes.extend_from_slice(text.as_bytes());
            return canonical_header(bytes);
        }
        let meta: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())?;
        canonical_header(bytes)
    }

    /// Parses bytes (`path` only names the source in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<TensorFile, PolicyError> {
        let err = |message: String| PolicyError::File {
            path: path.to_path_buf(),
            message,
        };
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let mut out = TensorFile::default();
        if let Some(m) = meta.metadata() {
            out.metadata = m.clone().into_iter().collect();
        }
        for (name, view) in st.tensors() {
            let raw = view.data();
            let data = match view.dtype() {
                Dtype::F32 => ArrayData::F32(
                    raw.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                ),
                Dtype::F64 => ArrayData::F64(
                    raw.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                        .collect(),
                ),
                Dtype::I64 => ArrayData::I64(
                    raw.chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                        .collect(),
                ),
                other => {
                    return Err(err(format!(
                        "tensor `{name}` has unsupported dtype {other:?}"
                    )))
                }
            };
            out.arrays.insert(
                name,
                Array {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(out)
    }

    /// Writes the file atomically: a temporary file in the same folder, then
    /// a rename, so a crash never leaves a half-written file under `path`.
    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        let bytes = self.to_bytes().map_err(|message| PolicyError::File {
            path: path.to_path_buf(),
            message,
        })?;
        Ok(preco_fsio::write_atomic_creating_dirs(path, &bytes)?)
    }

    /// Reads a file written by [`TensorFile::save`].
    pub fn load(path: &Path) -> Result<TensorFile, PolicyError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        TensorFile::from_bytes(&bytes, path)
    }

    /// The array `name` as f32 values with exactly `shape`.
    pub fn f32(&self, name: &str, shape: &[usize], path: &Path) -> Result<&[f32], PolicyError> {
        match self.get(name, shape, path)? {
            ArrayData::F32(v) => Ok(v),
            _ => Err(file_err(path, format!("tensor `{name}` is not f32"))),
        }
    }

    /// The array `name` as f64 values with exactly `shape`.
    pub fn f64(&self, name: &str, shape: &[usize], path: &Path) -> Result<&[f64], PolicyError> {
        match self.get(name, shape, path)? {
            ArrayData::F64(v) => Ok(v),
            _ => Err(file_err(path, format!("tensor `{name}` is not f64"))),
        }
    }

    /// The array `name` as i64 values with exactly `shape`.
    pub fn i64(&self, name: &str, shape: &[usize], path: &Path) -> Result<&[i64], PolicyError> {
        match self.get(name, shape, path)? {
            ArrayData::I64(v) => Ok(v),
            _ => Err(file_err(path, format!("tensor `{name}` is not i64"))),
        }
    }

    /// The array `name` (any shape).
    pub fn array(&self, name: &str, path: &Path) -> Result<&Array, PolicyError> {
        self.arrays
            .get(name)
            .ok_or_else(|| file_err(path, format!("tensor `{name}` is missing")))
    }

    /// The metadata entry `key`.
    pub fn meta(&self, key: &str, path: &Path) -> Result<&str, PolicyError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| file_err(path, format!("metadata `{key}` is missing")))
    }

    fn get(&self, name: &str, shape: &[usize], path: &Path) -> Result<&ArrayData, PolicyError> {
        let a = self.array(name, path)?;
        if a.shape != shape {
            return Err(file_err(
                path,
                format!(
                    "tensor `{name}` has shape {:?}, the config needs {:?}",
                    a.shape, shape
                ),
            ));
        }
        Ok(&a.data)
    }
}

/// The same safetensors bytes with the JSON header's keys sorted: the
/// library writes metadata from a `HashMap`, whose order changes from process
/// to process, and equal files must be equal bytes. Offsets in the header are
/// relative to the data, so only the header is rewritten (padded with spaces
/// to a multiple of 8, as the format asks).
fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>, String> {
    let short = || "serialised safetensors file is truncated".to_string();
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .ok_or_else(short)?
        .try_into()
        .map_err(|_| short())?;
    let n = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|_| short())?;
    let header = bytes.get(8..8 + n).ok_or_else(short)?;
    let value: serde_json::Value = serde_json::from_slice(header).map_err(|e| e.to_string())?;
    let mut text = String::with_capacity(n);
    write_sorted(&value, &mut text);
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(bytes.len() + text.len().saturating_sub(n));
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

/// Compact JSON with every object's keys in sorted order.
fn write_sorted(v: &serde_json::Value, out: &mut String) {
    match v {
        serde_json::Value::Object(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&serde_json::Value::String(k.clone()).to_string());
                out.push(':');
                write_sorted(&map[k], out);
            }
            out.push('}');
        }
        serde_json::Value::Array(items) => {
            out.push('[');
            for (i, x) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_sorted(x, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

fn file_err(path: &Path, message: String) -> PolicyError {
    PolicyError::File {
        path: path.to_path_buf(),
        message,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_without_tensors_round_trips() {
        let mut f = TensorFile::default();
        for meta in [false, true] {
            if meta {
                f.metadata.insert("k".into(), "v".into());
            }
            let bytes = f.to_bytes().unwrap();
            let back = TensorFile::from_bytes(&bytes, Path::new("empty")).unwrap();
            assert_eq!(back, f);
        }
    }

    #[test]
    fn round_trips_and_names_bad_shapes() {
        let dir = std::env::temp_dir().join(format!("preco-store-{}", std::process::id()));
        let path = dir.join("t.safetensors");
        let mut f = TensorFile::default();
        f.insert("a", vec![2, 2], ArrayData::F32(vec![1.0, 2.0, 3.0, 4.0]));
        f.insert("b", vec![1], ArrayData::F64(vec![0.1]));
        f.insert("c", vec![2], ArrayData::I64(vec![-3, 7]));
        f.metadata.insert("k".into(), "v".into());
        f.save(&path).unwrap();
        let g = TensorFile::load(&path).unwrap();
        assert_eq!(f, g);
        let e = g.f32("a", &[4], &path).unwrap_err().to_string();
        assert!(e.contains("`a`") && e.contains("[2, 2]"), "{e}");
        let e = g.f32("zz", &[1], &path).unwrap_err().to_string();
        assert!(e.contains("missing"), "{e}");
        // Equal contents, equal bytes, whatever the metadata map's order.
        let mut h = f.clone();
        for i in 0..20 {
            h.metadata.insert(format!("key{i}"), i.to_string());
        }
        assert_eq!(h.to_bytes().unwrap(), h.clone().to_bytes().unwrap());
        let again = TensorFile::from_bytes(&h.to_bytes().unwrap(), &path).unwrap();
        assert_eq!(again, h);
        std::fs::write(&path, b"garbage").unwrap();
        assert!(TensorFile::load(&path).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
