//! Every task against EvoGym's recorded episodes (`../shared/reference/evogym/env`):
//! observations must be bit-identical (SHA-256 over every observation at full
//! precision), `terminated`/`truncated` and the episode length exact, and each
//! reward and the total return within 1e-9 relative: the reference stores them
//! rounded to 10 significant digits, so a bit-exact reward differs from the
//! stored one by at most 5e-10 relative.

use preco_envs::{TaskEnv, TaskId};
use preco_sim::Body;
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::path::PathBuf;

fn close(ours: f64, reference: f64) -> bool {
    (ours - reference).abs() <= 1e-9 * reference.abs().max(1e-3)
}

fn check(path: &PathBuf) -> Result<(), String> {
    let c: Value = serde_json::from_str(&std::fs::read_to_string(path).map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    let task = TaskId::from_name(c["env_id"].as_str().unwrap()).map_err(|e| e.to_string())?;
    assert_eq!(
        task.max_episode_steps() as u64,
        c["max_episode_steps"].as_u64().unwrap(),
        "{name}"
    );
    let rows: Vec<Vec<i64>> = serde_json::from_value(c["robot"]["body"].clone()).unwrap();
    let connections: Option<Vec<(usize, usize)>> =
        serde_json::from_value(c["robot"]["connections"].clone()).unwrap();
    let mut env = TaskEnv::new(task, Body::from_codes(&rows).unwrap(), connections)
        .map_err(|e| e.to_string())?;
    let mut h = Sha256::new();
    let obs = env.reset();
    if obs.len() as u64 != c["obs_dim"].as_u64().unwrap() {
        return Err(format!("{name}: obs_dim {} != {}", obs.len(), c["obs_dim"]));
    }
    obs.iter().for_each(|v| h.update(v.to_le_bytes()));
    let actions: Vec<Vec<f64>> = serde_json::from_value(c["actions"].clone()).unwrap();
    let rewards: Vec<f64> = serde_json::from_value(c["reward"].clone()).unwrap();
    let term: Vec<bool> = serde_json::from_value(c["terminated"].clone()).unwrap();
    let trunc: Vec<bool> = serde_json::from_value(c["truncated"].clone()).unwrap();
    let mut total = 0.0;
    for (k, a) in actions.iter().enumerate() {
        let s = env.step(a).map_err(|e| e.to_string())?;
        s.obs.iter().for_each(|v| h.update(v.to_le_bytes()));
        total += s.reward;
        if !close(s.reward, rewards[k]) {
            return Err(format!(
                "{name}: step {k}: reward {} vs {}",
                s.reward, rewards[k]
            ));
        }
        if s.terminated != term[k] || s.truncated != trunc[k] {
            return Err(format!(
                "{name}: step {k}: terminated/truncated {}/{} vs {}/{}",
                s.terminated, s.truncated, term[k], trunc[k]
            ));
        }
    }
    let reference_total = c["total_return"].as_f64().unwrap();
    if !close(total, reference_total) {
        return Err(format!("{name}: total return {total} vs {reference_total}"));
    }
    let sha: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    if sha != c["obs_sha256"].as_str().unwrap() {
        return Err(format!("{name}: observations differ from EvoGym's"));
    }
    eprintln!(
        "{name}: {} steps, return {total:.6} (reference {reference_total}), observations bit-exact",
        actions.len()
    );
    Ok(())
}

#[test]
fn every_task_matches_evogym_episodes() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/evogym/env");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (CI needs ../shared beside the clone)",
                dir.display()
            )
        })
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 21);
    let failures: Vec<String> = files.iter().filter_map(|f| check(f).err()).collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn bad_input_is_a_typed_error() {
    let e = TaskId::from_name("Walker-v9").unwrap_err().to_string();
    assert!(e.contains("Walker-v0") && e.contains("Thrower-v0"), "{e}");
    let body = Body::from_codes(&[vec![3, 3], vec![3, 3]]).unwrap();
    let mut env = TaskEnv::new(TaskId::Walker, body, None).unwrap();
    assert!(env.step(&[1.0; 3]).is_err());
    assert!(env.step(&[1.0, f64::NAN, 1.0, 1.0]).is_err());
    assert!(env.step(&[1.0, 1.0, f64::INFINITY, 1.0]).is_err());
    // Nothing reached the physics.
    assert_eq!(env.sim().time(), 0);
    let passive = Body::from_codes(&[vec![1, 2]]).unwrap();
    assert!(TaskEnv::new(TaskId::Walker, passive, None).is_err());
}
