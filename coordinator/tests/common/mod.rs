//! Helpers shared by the coordinator's integration tests (each test crate
//! uses some of them).
#![allow(dead_code)]

use std::path::Path;

/// A metrics file without its timing columns (`*_seconds`, steps/s), as
/// rows of cells.
pub fn metrics_without_timings(path: &Path) -> Vec<Vec<String>> {
    let csv = std::fs::read_to_string(path).unwrap();
    let rows: Vec<Vec<String>> = csv
        .lines()
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    let keep: Vec<bool> = rows[0]
        .iter()
        .map(|h| !(h.ends_with("seconds") || h.ends_with("per_second")))
        .collect();
    rows.iter()
        .map(|r| {
            r.iter()
                .zip(&keep)
                .filter(|(_, &k)| k)
                .map(|(v, _)| v.clone())
                .collect()
        })
        .collect()
}

/// A 5×5 walker: two rows of horizontal actuators on three legs (the
/// reference's hand-made Walker-v0 body).
pub fn walker_body() -> Vec<Vec<i64>> {
    vec![
        vec![3, 3, 3, 3, 3],
        vec![3, 3, 3, 3, 3],
        vec![3, 3, 0, 3, 3],
        vec![3, 3, 0, 3, 3],
        vec![3, 3, 0, 3, 3],
    ]
}
