//! Robot files: a body and its connections as JSON,
//! `{"body": [[...]], "connections": null | [[a, b], ...]}` — the body's rows
//! of material codes top row first, the connections flat top-row-first index
//! pairs, absent or `null` for EvoGym's full connectivity. The one reader of
//! the format: `preco env run --robot`, `preco train --robot` and the robots
//! of reference cases.
//!
//! ```
//! use preco_sim::Robot;
//! let v = serde_json::json!({"body": [[3, 3], [0, 1]], "connections": [[0, 1], [1, 3]]});
//! let robot = Robot::from_json(&v, "robot.json").unwrap();
//! assert_eq!(robot.connections, Some(vec![(0, 1), (1, 3)]));
//! let bad = serde_json::json!({"body": [[3, 3]], "connections": [[0, 5]]});
//! let e = Robot::from_json(&bad, "robot.json").unwrap_err().to_string();
//! assert!(e.starts_with("robot.json: field connections:"), "{e}");
//! ```

use crate::body::Body;
use serde_json::Value;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a robot could not be read.
#[derive(Debug, Error)]
pub enum RobotFileError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{source_name} is not valid JSON: {message}")]
    Json {
        /// The file.
        source_name: String,
        /// The parser's message.
        message: String,
    },
    /// A field is missing or wrong.
    #[error("{source_name}: field {field}: {message}")]
    Field {
        /// The file.
        source_name: String,
        /// JSON path of the field (`body`, `connections[2]`, `robot.body[0][1]`).
        field: String,
        /// What is wrong.
        message: String,
    },
}

/// A robot: its body and its connections.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Robot {
    /// The body, top row first.
    pub body: Body,
    /// Connections checked against the body (flat top-row-first index
    /// pairs), `None` for full connectivity.
    pub connections: Option<Vec<(usize, usize)>>,
}

impl Robot {
    /// Reads a robot file; errors name the file and the field.
    pub fn read(path: &Path) -> Result<Robot, RobotFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let source = path.display().to_string();
        let v: Value = serde_json::from_str(&text).map_err(|e| RobotFileError::Json {
            source_name: source.clone(),
            message: e.to_string(),
        })?;
        Robot::from_json(&v, &source)
    }

    /// The robot of a parsed robot file named `source` (for errors).
    pub fn from_json(v: &Value, source: &str) -> Result<Robot, RobotFileError> {
        Robot::from_json_at(v, source, "")
    }

    /// The robot in the object `v`, whose fields are called `{prefix}body` and
    /// `{prefix}connections` in errors (e.g. prefix `robot.` for the robot of
    /// a reference case).
    pub fn from_json_at(v: &Value, source: &str, prefix: &str) -> Result<Robot, RobotFileError> {
        let err = |field: String, message: String| RobotFileError::Field {
            source_name: source.to_string(),
            field: format!("{prefix}{field}"),
            message,
        };
        let rows = v
            .get("body")
            .ok_or_else(|| err("body".into(), "missing".into()))?
            .as_array()
            .ok_or_else(|| err("body".into(), "expected a list of rows".into()))?
            .iter()
            .enumerate()
            .map(|(r, row)| {
                row.as_array()
                    .ok_or_else(|| {
                        err(
                            format!("body[{r}]"),
                            "expected a list of material codes".into(),
                        )
                    })?
                    .iter()
                    .enumerate()
                    .map(|(c, x)| {
                        material_code(x).ok_or_else(|| {
                            err(
                                format!("body[{r}][{c}]"),
                                format!("expected a material code, found {x}"),
                            )
                        })
                    })
                    .collect::<Result<Vec<i64>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let body = Body::from_codes(&rows).map_err(|e| err("body".into(), e.to_string()))?;
        let connections = match v.get("connections") {
            None | Some(Value::Null) => None,
            Some(Value::Array(pairs)) => {
                let signed = pairs
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        p.as_array()
                            .filter(|a| a.len() == 2)
                            .and_then(|a| Some((a[0].as_i64()?, a[1].as_i64()?)))
                            .ok_or_else(|| {
                                err(
                                    format!("connections[{i}]"),
                                    format!("expected a pair of grid indices, found {p}"),
                                )
                            })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                Some(
                    body.validate_connections(&signed)
                        .map_err(|e| err("connections".into(), e.to_string()))?,
                )
            }
            Some(other) => {
                return Err(err(
                    "connections".into(),
                    format!("expected null or a list of pairs, found {other}"),
                ))
            }
        };
        Ok(Robot { body, connections })
    }
}

/// A material code written as an integer or as an integral float (numpy
/// writes bodies as floats).
fn material_code(x: &Value) -> Option<i64> {
    x.as_i64().or_else(|| {
        x.as_f64()
            .filter(|f| f.fract() == 0.0 && f.abs() < 1e9)
            .map(|f| f as i64)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn field_error(v: Value) -> (String, String) {
        match Robot::from_json_at(&v, "r.json", "robot.").unwrap_err() {
            RobotFileError::Field {
                source_name,
                field,
                message,
            } => {
                assert_eq!(source_name, "r.json");
                (field, message)
            }
            e => panic!("not a field error: {e}"),
        }
    }

    #[test]
    fn reads_bodies_and_connections() {
        let r = Robot::from_json(&json!({"body": [[3.0, 1], [0, 3]]}), "r").unwrap();
        assert_eq!(r.body.to_codes(), vec![vec![3, 1], vec![0, 3]]);
        assert_eq!(r.connections, None);
        let r = Robot::from_json(&json!({"body": [[3, 1]], "connections": null}), "r").unwrap();
        assert_eq!(r.connections, None);
        let r = Robot::from_json(&json!({"body": [[3, 1]], "connections": [[1, 0]]}), "r").unwrap();
        assert_eq!(r.connections, Some(vec![(1, 0)]));
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (json!({}), "robot.body", "missing"),
            (json!({"body": 3}), "robot.body", "list of rows"),
            (json!({"body": [3]}), "robot.body[0]", "material codes"),
            (json!({"body": [[3, "a"]]}), "robot.body[0][1]", "\"a\""),
            (json!({"body": [[3, 9]]}), "robot.body", "9"),
            (
                json!({"body": [[3]], "connections": 1}),
                "robot.connections",
                "found 1",
            ),
            (
                json!({"body": [[3, 3]], "connections": [[0]]}),
                "robot.connections[0]",
                "pair",
            ),
            (
                json!({"body": [[3, 3]], "connections": [[0, 2]]}),
                "robot.connections",
                "outside",
            ),
        ];
        for (v, field, part) in cases {
            let (f, m) = field_error(v.clone());
            assert_eq!(f, field, "{v}");
            assert!(m.contains(part), "{v}: {m}");
        }
    }
}
