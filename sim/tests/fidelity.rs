//! Fidelity against EvoGym's golden data (`../shared/reference/evogym`):
//! every construction and physics case is replayed and compared field by field
//! with the tolerances of `preco_replay::sim::tolerance` (construction exact;
//! trajectories within 1e-9, see there for why), and the SHA-256 of the full
//! precision robot trajectory must match: the replay is bit-exact.

use preco_replay::sim::{compare, replay, WorldSource};
use serde_json::Value;
use std::path::PathBuf;

fn reference_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/evogym");
    assert!(
        dir.is_dir(),
        "golden data not found at {} (CI needs ../shared beside the clone)",
        dir.display()
    );
    dir
}

fn cases(sub: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(reference_dir().join(sub))
        .expect("reference folder readable")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no cases in {sub}");
    v
}

fn check(path: &PathBuf) -> bool {
    let text = std::fs::read_to_string(path).expect("case readable");
    let reference: Value = serde_json::from_str(&text).expect("case is JSON");
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    let ours = replay(&reference, &name, &WorldSource::Builtin).expect("replay");
    let reports = compare(&reference, &ours, &name).expect("compare");
    let mut ok = true;
    for r in &reports {
        if !r.passed() {
            ok = false;
            eprintln!(
                "{name}: {} {:?}: max error {:e} (tolerance {:e}), {} mismatches",
                r.field, r.window, r.max_abs_error, r.tolerance, r.mismatches
            );
        }
    }
    if let Some(sha) = reference.get("robot_positions_sha256") {
        let exact = Some(sha) == ours.get("robot_positions_sha256");
        eprintln!("{name}: bit-exact trajectory: {exact}");
        ok &= exact;
    }
    ok
}

#[test]
fn construction_matches_exactly() {
    let bad: Vec<_> = cases("construction")
        .iter()
        .filter(|p| !check(p))
        .cloned()
        .collect();
    assert!(bad.is_empty(), "construction mismatches: {bad:?}");
}

#[test]
fn physics_trajectories_match() {
    let bad: Vec<_> = cases("physics")
        .iter()
        .filter(|p| !check(p))
        .cloned()
        .collect();
    assert!(bad.is_empty(), "physics mismatches: {bad:?}");
}
