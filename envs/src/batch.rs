//! Batched stepping of many co-design environments, of one or several tasks.

use crate::codesign::{CodesignEnv, CodesignObs, CodesignStep};
use crate::task::EnvError;
use rayon::prelude::*;

/// Many [`CodesignEnv`]s stepped together (in parallel across cores). A
/// finished environment is reset at once and its reset observation returned
/// as the step's observation, as vectorised RL environments do; the step's
/// reward and flags are those of the finished episode. The rollout worker
/// (`preco-actor`) steps its environments through it.
#[derive(Clone, Debug)]
pub struct BatchEnv {
    envs: Vec<CodesignEnv>,
}

impl BatchEnv {
    /// A batch of environments (any mix of tasks).
    pub fn new(envs: Vec<CodesignEnv>) -> BatchEnv {
        BatchEnv { envs }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True if the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[CodesignEnv] {
        &self.envs
    }

    /// The environments, to step one on its own (replaying a logged episode).
    pub fn envs_mut(&mut self) -> &mut [CodesignEnv] {
        &mut self.envs
    }

    /// Resets every environment.
    pub fn reset(&mut self) -> Vec<CodesignObs> {
        self.envs.iter_mut().map(CodesignEnv::reset).collect()
    }

    /// Steps environment i with `actions[i]`. Fails (and steps nothing) if the
    /// number of actions differs from the number of environments; a bad action
    /// of one environment fails the call with that environment's error.
    pub fn step(&mut self, actions: &[Vec<f64>]) -> Result<Vec<CodesignStep>, EnvError> {
        if actions.len() != self.envs.len() {
            return Err(EnvError::Action(preco_sim::SimError::ActionLength {
                robot: "batch".into(),
                expected: self.envs.len(),
                got: actions.len(),
            }));
        }
        self.envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(env, a)| {
                let mut s = env.step(a)?;
                if s.terminated || s.truncated {
                    s.obs = env.reset();
                }
                Ok(s)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codesign::{CodesignConfig, Stage};
    use crate::task::TaskId;

    #[test]
    fn batches_mix_tasks_and_auto_reset() {
        let tasks = [TaskId::Walker, TaskId::Pusher, TaskId::UpStepper];
        let envs = tasks
            .iter()
            .map(|&t| CodesignEnv::new(t, CodesignConfig::default()))
            .collect();
        let mut batch = BatchEnv::new(envs);
        batch.reset();
        let body: Vec<f64> = [
            [0, 0, 0, 0, 0],
            [2, 3, 3, 3, 1],
            [1, 3, 3, 3, 1],
            [3, 1, 0, 1, 3],
            [3, 0, 0, 0, 3],
        ]
        .iter()
        .flatten()
        .map(|&m: &i32| f64::from(m))
        .collect();
        let out = batch.step(&vec![body.clone(); 3]).unwrap();
        assert!(out.iter().all(|s| s.obs.stage == Stage::Control));
        // An invalid design ends the episode and the env is back in design.
        let out = batch
            .step(&[vec![0.0; 25], vec![0.0; 25], vec![0.0; 25]])
            .unwrap();
        assert!(
            out.iter().all(|s| s.obs.stage == Stage::Control),
            "control actions"
        );
        assert!(
            batch.step(&[vec![0.0; 25]]).is_err(),
            "one action for three envs"
        );
        // Same actions, same results: stepping is deterministic.
        let mut again = BatchEnv::new(
            tasks
                .iter()
                .map(|&t| CodesignEnv::new(t, CodesignConfig::default()))
                .collect(),
        );
        again.reset();
        again.step(&vec![body; 3]).unwrap();
        let a = again
            .step(&[vec![0.0; 25], vec![0.0; 25], vec![0.0; 25]])
            .unwrap();
        assert_eq!(a, out);
    }
}
