//! What a rollout hands to the learner: fixed-horizon trajectories of one
//! task's environments, tagged with the policy version that produced them.
//! This is the unit the actor/learner split will send over gRPC.

use crate::input::ObsBatch;

/// One finished episode, for logging.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeStats {
    /// Raw (unnormalised) return, design steps included.
    pub total_return: f64,
    /// Steps, design steps included.
    pub length: usize,
    /// False if the episode ended on an invalid design.
    pub design_success: bool,
}

/// Where the rollout side stood after collecting a batch: cumulative
/// counters and the recent training score of the task shard that produced it.
#[derive(Clone, Copy, Debug, Default)]
pub struct ActorReport {
    /// Environment steps so far (design steps included).
    pub steps: u64,
    /// Finished episodes so far.
    pub episodes: u64,
    /// Mean raw return of the last finished episodes (NaN before any).
    pub recent_score: f64,
}

/// Equal when every field has the same bits (a NaN score before the first
/// episode equals itself: reports compare as the bytes they are).
impl PartialEq for ActorReport {
    fn eq(&self, other: &ActorReport) -> bool {
        self.steps == other.steps
            && self.episodes == other.episodes
            && self.recent_score.to_bits() == other.recent_score.to_bits()
    }
}

/// `horizon` steps of `n_envs` environments, time-major: row `t·n_envs + e`.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectoryBatch {
    /// Task name.
    pub task: String,
    /// Shard of the task's environments (0 when a task is not split).
    pub shard: usize,
    /// Version of the policy weights that acted.
    pub policy_version: u64,
    /// Environments stepped in parallel.
    pub n_envs: usize,
    /// Steps per environment.
    pub horizon: usize,
    /// Observations before each step.
    pub obs: ObsBatch,
    /// N action values per row, as stored by [`crate::Acted`].
    pub actions: Vec<f32>,
    /// Log-probability of each row's action under the acting policy.
    pub log_probs: Vec<f32>,
    /// Value estimate of each row's observation.
    pub values: Vec<f32>,
    /// Normalised, clipped reward of each step.
    pub rewards: Vec<f32>,
    /// 0 where the episode ended at this step, else 1.
    pub masks: Vec<f32>,
    /// 0 where it ended on the time limit, else 1.
    pub timeouts: Vec<f32>,
    /// Value of each environment's observation after the last step.
    pub last_values: Vec<f32>,
    /// Episodes that finished during the rollout.
    pub episodes: Vec<EpisodeStats>,
    /// The shard's counters after the rollout.
    pub report: ActorReport,
}

impl TrajectoryBatch {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Checks that every array has the length the shape implies.
    pub fn validate(&self) -> Result<(), String> {
        let rows = self.n_envs * self.horizon;
        let n = self.obs.n_cells;
        let checks = [
            ("obs rows", self.obs.len(), rows),
            ("actions", self.actions.len(), rows * n),
            ("log_probs", self.log_probs.len(), rows),
            ("values", self.values.len(), rows),
            ("rewards", self.rewards.len(), rows),
            ("masks", self.masks.len(), rows),
            ("timeouts", self.timeouts.len(), rows),
            ("last_values", self.last_values.len(), self.n_envs),
        ];
        for (field, got, expected) in checks {
            if got != expected {
                return Err(format!(
                    "trajectory of task {}: `{field}` has {got} entries, expected {expected}",
                    self.task
                ));
            }
        }
        Ok(())
    }
}
