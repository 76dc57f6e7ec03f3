//! The random baseline of the zero-shot table: a uniformly random design
//! each episode and uniformly random actions in the actuation range
//! (decisions D32).

use crate::{ExperimentError, Result};
use preco_envs::{sample_robot, CodesignConfig, CodesignEnv, TaskId};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Stream ids of the random baseline: this bit plus the task's index in
/// [`TaskId::ALL`]; the episode number is the stream's iteration.
pub const RANDOM_BASELINE_STREAM: u64 = 5 << 32;

/// Uniform weights over the five buildable materials.
const UNIFORM: [f64; 5] = [1.0; 5];

/// One episode of the baseline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RandomEpisode {
    /// Its design (material codes, top row first).
    pub body: Vec<Vec<i64>>,
    /// Its return.
    #[serde(rename = "return")]
    pub total_return: f64,
    /// Its length in steps (the design step included).
    pub steps: usize,
}

/// The baseline on one task: what its step's `eval.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RandomBaseline {
    /// The task.
    pub task: String,
    /// The seed.
    pub seed: u64,
    /// The episodes.
    pub episodes: Vec<RandomEpisode>,
    /// Their mean return.
    pub mean_return: f64,
}

/// Runs `episodes` episodes of the random policy on `task` in the co-design
/// MDP (5×5, one design step, the task rules of training; decisions D11).
/// The design is drawn cell by cell uniformly from the five materials and
/// redrawn until valid (EvoGym's `sample_robot` with uniform weights), so
/// every episode is scored on a body; each control step draws every
/// actuator's target uniformly in [0.6, 1.6].
pub fn random_baseline(task: &str, seed: u64, episodes: usize) -> Result<RandomBaseline> {
    let env_err = |e: &dyn std::fmt::Display| ExperimentError::Env {
        task: task.into(),
        message: e.to_string(),
    };
    let id = TaskId::from_name(task).map_err(|e| env_err(&e))?;
    let index = TaskId::ALL.iter().position(|&t| t == id).unwrap_or(0) as u64;
    let config = CodesignConfig::default();
    let (h, w) = (config.height, config.width);
    let mut out = Vec::with_capacity(episodes);
    for ep in 0..episodes {
        let mut rng = preco_streams::stream(seed, ep, RANDOM_BASELINE_STREAM | index);
        let body = sample_robot(h, w, &UNIFORM, || rng.gen::<f64>());
        let mut env = CodesignEnv::new(id, config);
        env.reset();
        let codes: Vec<f64> = body
            .to_codes()
            .iter()
            .flatten()
            .map(|&c| c as f64)
            .collect();
        let mut s = env.step(&codes).map_err(|e| env_err(&e))?;
        let (mut total, mut steps) = (s.reward, 1);
        while !(s.terminated || s.truncated) {
            // The env adds 1 to each value (decisions D11).
            let a: Vec<f64> = (0..h * w).map(|_| rng.gen_range(0.6..1.6) - 1.0).collect();
            s = env.step(&a).map_err(|e| env_err(&e))?;
            total += s.reward;
            steps += 1;
        }
        out.push(RandomEpisode {
            body: body.to_codes(),
            total_return: total,
            steps,
        });
    }
    let mean_return = if out.is_empty() {
        0.0
    } else {
        out.iter().map(|e| e.total_return).sum::<f64>() / out.len() as f64
    };
    Ok(RandomBaseline {
        task: task.into(),
        seed,
        episodes: out,
        mean_return,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_random_baseline_is_the_same_twice_and_differs_by_seed() {
        let a = random_baseline("Walker-v0", 1, 2).unwrap();
        let b = random_baseline("Walker-v0", 1, 2).unwrap();
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap()
        );
        let c = random_baseline("Walker-v0", 2, 2).unwrap();
        assert_ne!(a.episodes[0].body, c.episodes[0].body);
        assert_ne!(a.episodes[0].body, a.episodes[1].body);
        // Every design is valid: the episodes ran to the time limit or a
        // task's end, never ended at the design step.
        for e in &a.episodes {
            assert!(e.steps > 1, "{e:?}");
        }
        assert_eq!(
            a.mean_return,
            (a.episodes[0].total_return + a.episodes[1].total_return) / 2.0
        );
        assert!(random_baseline("Nope-v0", 1, 1)
            .unwrap_err()
            .to_string()
            .contains("Nope-v0"));
    }
}
