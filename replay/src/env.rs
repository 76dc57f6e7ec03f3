//! Replaying EvoGym `env` reference cases (whole task episodes) on our tasks,
//! writing the same schema (`shared/reference/evogym/README.md`, kind `env`).

use crate::sim::{case_actions, case_header, case_robot, round10, ReplayError};
use preco_envs::{EnvError, TaskEnv, TaskId};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use thiserror::Error;

/// Why an env case could not be replayed.
#[derive(Debug, Error)]
pub enum EnvReplayError {
    /// A field of the case is missing or wrong.
    #[error(transparent)]
    Case(#[from] ReplayError),
    /// The task could not be built or stepped.
    #[error("{source_name}: {error}")]
    Env {
        /// The case file.
        source_name: String,
        /// What went wrong.
        error: Box<EnvError>,
    },
    /// The case places the robot elsewhere than the task does.
    #[error("{source_name}: field robot.placement_voxels: ({x}, {y}) differs from {task}'s robot placement ({tx}, {ty})")]
    Placement {
        /// The case file.
        source_name: String,
        /// The task.
        task: String,
        /// Placement in the case.
        x: usize,
        /// Placement in the case.
        y: usize,
        /// The task's placement.
        tx: usize,
        /// The task's placement.
        ty: usize,
    },
}

fn sha_hex(h: Sha256) -> String {
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Recomputes an `env` case: reset, then the case's actions (or its schedule)
/// until the episode terminates or is truncated.
pub fn replay_env(case: &Value, source: &str) -> Result<Value, EnvReplayError> {
    let env_err = |error: EnvError| EnvReplayError::Env {
        source_name: source.to_string(),
        error: Box::new(error),
    };
    let env_id = case.get("env_id").and_then(Value::as_str).ok_or_else(|| {
        EnvReplayError::Case(ReplayError::Field {
            source_name: source.into(),
            field: "env_id".into(),
            message: "missing or not a string".into(),
        })
    })?;
    let task = TaskId::from_name(env_id).map_err(env_err)?;
    let robot = case_robot(case, source)?;
    let (tx, ty) =
        preco_sim::builtin_robot_placement(task.name()).expect("every task has a placement");
    if (robot.x, robot.y) != (tx, ty) {
        return Err(EnvReplayError::Placement {
            source_name: source.into(),
            task: task.name().into(),
            x: robot.x,
            y: robot.y,
            tx,
            ty,
        });
    }
    let mut env = TaskEnv::new(task, robot.body, robot.connections).map_err(env_err)?;
    let n_act = env.n_actuators();
    let mut out = case_header(case);
    out.insert("max_episode_steps".into(), json!(task.max_episode_steps()));
    out.insert("n_actuators".into(), json!(n_act));
    out.insert("obs_dim".into(), json!(env.observation_len()));
    let initial = env.reset();
    let mut h = Sha256::new();
    initial.iter().for_each(|v| h.update(v.to_le_bytes()));
    out.insert(
        "initial_obs".into(),
        Value::Array(initial.iter().map(|&v| round10(v)).collect()),
    );
    let (mut actions, mut obs, mut rewards, mut term, mut trunc, mut com) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut full_obs: Vec<Vec<f64>> = Vec::new();
    let mut total = 0.0;
    let robot_index = env.sim().object_index("robot").expect("robot exists");
    for t in 0.. {
        let a = case_actions(case, source, t, n_act)?;
        let s = env.step(&a).map_err(env_err)?;
        s.obs.iter().for_each(|v| h.update(v.to_le_bytes()));
        total += s.reward;
        let c = env
            .sim()
            .object_com(robot_index, env.sim().time())
            .expect("robot exists");
        com.push(json!([round10(c.x), round10(c.y)]));
        obs.push(Value::Array(s.obs.iter().map(|&v| round10(v)).collect()));
        full_obs.push(s.obs);
        rewards.push(round10(s.reward));
        term.push(json!(s.terminated));
        trunc.push(json!(s.truncated));
        actions.push(a);
        if s.terminated || s.truncated {
            break;
        }
    }
    // EvoGym's check: reset and 10 replayed steps reproduce the first observations.
    let mut identical = env.reset() == initial;
    for (t, expected) in full_obs.iter().take(10).enumerate() {
        identical &= env.step(&actions[t]).map_err(env_err)?.obs == *expected;
    }
    out.insert("n_steps".into(), json!(actions.len()));
    out.insert("actions".into(), json!(actions));
    out.insert("obs".into(), Value::Array(obs));
    out.insert("reward".into(), Value::Array(rewards));
    out.insert("terminated".into(), Value::Array(term));
    out.insert("truncated".into(), Value::Array(trunc));
    out.insert("total_return".into(), round10(total));
    out.insert("robot_com".into(), Value::Array(com));
    out.insert("reset_replay_identical".into(), json!(identical));
    out.insert("obs_sha256".into(), json!(sha_hex(h)));
    Ok(Value::Object(out))
}
