//! Design rows waiting for the end of their episodes (decisions D51).
//!
//! With `design_baseline = episode` a design row's advantage is the whole
//! return of the episode its body lived, taken against the other bodies
//! whose episodes ended in the same update. At the small preset's defaults
//! an episode of up to 500 steps spans two or three iterations of 256 steps
//! per environment, so the learner follows every environment column from
//! update to update: a design row opens its column's episode, each step adds
//! its (normalised, clipped) reward, and the step that ends the episode
//! closes it; the row trains in that update. Rows whose episodes are still
//! running live in the learner's checkpoint namespace
//! (`learner/open_episodes/...`), so a resumed run follows the same episodes
//! as one that never stopped.
//!
//! With `body_episodes = N` (D55) a body lives N episodes of its column: a
//! design row stays open through the first N − 1 ends, its earnings starting
//! again at each, and closes at the N-th with that last episode's return.
//! An invalid design ends its episode at the design step and is never held,
//! so its row closes there.

use crate::held::{HeldDesignRows, UpdateRows};
use crate::LearnerError;
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::{PolicyConfig, PolicyError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

const PREFIX: &str = "learner/open_episodes";

/// One environment's column of rollouts: a task's shard and the
/// environment's index in it.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Column {
    /// Task name.
    pub task: String,
    /// Shard of the task's environments.
    pub shard: usize,
    /// Environment within the shard.
    pub env: usize,
}

/// Design rows whose episodes have not ended, in column order.
#[derive(Clone, Debug, PartialEq)]
pub struct OpenEpisodes {
    /// The rows: observation, action, the acting policy's log-probability
    /// and value, and the return their own iteration's GAE gave (the value
    /// head's target).
    pub rows: HeldDesignRows,
    /// The column each row's episode runs in.
    pub columns: Vec<Column>,
    /// The reward each episode has earned so far (with `body_episodes`,
    /// the body's current episode).
    pub earned: Vec<f32>,
    /// Episodes of each row's body that have ended (D55; 0 without
    /// `body_episodes`).
    pub ended: Vec<u32>,
}

/// What following the episodes through one update found, per row of the
/// update (its batches' rows in order, then the carried open rows).
#[derive(Debug)]
pub(crate) struct Followed {
    /// The return of the episode of each design row whose episode ended.
    pub episode_returns: Vec<Option<f32>>,
    /// Whether the row trains in this update: control rows and design rows
    /// whose episode ended. A design row whose episode goes on waits; one
    /// whose column started another episode before this one ended (a cut
    /// episode) has no return and never trains.
    pub trains: Vec<bool>,
    /// The rows left open, with their columns, earnings and ended episodes,
    /// in column order.
    pub still_open: Vec<(usize, Column, f32, u32)>,
}

impl OpenEpisodes {
    /// No open episode.
    pub fn new(config: &PolicyConfig) -> OpenEpisodes {
        OpenEpisodes {
            rows: HeldDesignRows::new(config),
            columns: Vec::new(),
            earned: Vec::new(),
            ended: Vec::new(),
        }
    }

    /// Number of open episodes.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// True when no episode is open.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Follows each column of `batches`, whose rows are the update's rows
    /// from 0 in order; this set's rows were appended after them, from
    /// `carried_from`. A body lives `lives` episodes (1: the reference).
    pub(crate) fn follow(
        &self,
        batches: &[TrajectoryBatch],
        carried_from: usize,
        lives: usize,
    ) -> Followed {
        let total = carried_from + self.len();
        let mut episode_returns = vec![None; total];
        let mut trains = vec![true; total];
        let mut running: BTreeMap<Column, (usize, f32, u32)> = BTreeMap::new();
        for (j, column) in self.columns.iter().enumerate() {
            trains[carried_from + j] = false;
            let ended = self.ended.get(j).copied().unwrap_or(0);
            running.insert(column.clone(), (carried_from + j, self.earned[j], ended));
        }
        let mut offset = 0;
        for t in batches {
            let e = t.n_envs;
            for env in 0..e {
                let column = Column {
                    task: t.task.clone(),
                    shard: t.shard,
                    env,
                };
                for step in 0..t.horizon {
                    let i = step * e + env;
                    let row = offset + i;
                    if t.obs.design[i] {
                        trains[row] = false;
                        if let Some((cut, ..)) = running.insert(column.clone(), (row, 0.0, 0)) {
                            tracing::warn!(
                                task = %column.task,
                                shard = column.shard,
                                env = column.env,
                                row = cut,
                                "a design row's episode was cut before it ended; the row does not train"
                            );
                        }
                    }
                    if let Some(open) = running.get_mut(&column) {
                        open.1 += t.rewards[i];
                        if t.masks[i] == 0.0 {
                            // D55: a held body's earlier episodes end with
                            // its row still open; an invalid design (ended
                            // at its own step) is not held.
                            let last = open.2 as usize + 1 >= lives || open.0 == row;
                            if last {
                                episode_returns[open.0] = Some(open.1);
                                trains[open.0] = true;
                                running.remove(&column);
                            } else {
                                open.1 = 0.0;
                                open.2 += 1;
                            }
                        }
                    }
                }
            }
            offset += t.len();
        }
        let still_open = running
            .into_iter()
            .map(|(column, (row, earned, ended))| (row, column, earned, ended))
            .collect();
        Followed {
            episode_returns,
            trains,
            still_open,
        }
    }

    /// Opens row `row` of `rows` in `column`, with `earned` so far in the
    /// current episode and `ended` episodes of its body behind it.
    pub(crate) fn push(
        &mut self,
        rows: &UpdateRows,
        row: usize,
        column: Column,
        earned: f32,
        ended: u32,
    ) -> Result<(), PolicyError> {
        self.rows.push_row(rows, row)?;
        self.columns.push(column);
        self.earned.push(earned);
        self.ended.push(ended);
        Ok(())
    }

    /// Writes the open episodes into the learner's checkpoint namespace.
    pub fn write(&self, f: &mut TensorFile) -> Result<(), LearnerError> {
        self.rows.write_at(PREFIX, f);
        if self.is_empty() {
            return Ok(());
        }
        let columns = serde_json::to_string(&self.columns)
            .map_err(|e| LearnerError::Trajectory(e.to_string()))?;
        f.metadata.insert(format!("{PREFIX}/columns"), columns);
        f.insert(
            format!("{PREFIX}/earned"),
            vec![self.len()],
            ArrayData::F32(self.earned.clone()),
        );
        // Only held bodies (D55) have ended episodes: other runs' bytes
        // stay as they were.
        if self.ended.iter().any(|&n| n > 0) {
            f.insert(
                format!("{PREFIX}/ended"),
                vec![self.len()],
                ArrayData::I64(self.ended.iter().map(|&n| i64::from(n)).collect()),
            );
        }
        Ok(())
    }

    /// Reads what [`OpenEpisodes::write`] wrote; a checkpoint without it (of
    /// a run without the option, or written before D51) has none open.
    pub fn read(
        f: &TensorFile,
        config: &PolicyConfig,
        path: &Path,
    ) -> Result<OpenEpisodes, LearnerError> {
        let rows = HeldDesignRows::read_at(PREFIX, f, config, path)?;
        let n = rows.len();
        if n == 0 {
            return Ok(OpenEpisodes::new(config));
        }
        let key = format!("{PREFIX}/columns");
        let columns: Vec<Column> = serde_json::from_str(f.meta(&key, path)?).map_err(|e| {
            LearnerError::Policy(PolicyError::File {
                path: path.to_path_buf(),
                message: format!("metadata `{key}`: {e}"),
            })
        })?;
        if columns.len() != n {
            return Err(LearnerError::Policy(PolicyError::File {
                path: path.to_path_buf(),
                message: format!(
                    "metadata `{key}` names {} columns for {n} open rows",
                    columns.len()
                ),
            }));
        }
        let earned = f.f32(&format!("{PREFIX}/earned"), &[n], path)?.to_vec();
        let key = format!("{PREFIX}/ended");
        let ended = if f.arrays.contains_key(&key) {
            f.i64(&key, &[n], path)?
                .iter()
                .map(|&v| {
                    u32::try_from(v).map_err(|_| {
                        LearnerError::Policy(PolicyError::File {
                            path: path.to_path_buf(),
                            message: format!("tensor `{key}`: {v} is not a count of episodes"),
                        })
                    })
                })
                .collect::<Result<Vec<u32>, LearnerError>>()?
        } else {
            vec![0; n]
        };
        Ok(OpenEpisodes {
            rows,
            columns,
            earned,
            ended,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use preco_policy::ObsBatch;

    /// A batch of `n_envs` columns from per-step (design, reward, ends) rows,
    /// step-major as a rollout stores them.
    fn batch(shard: usize, n_envs: usize, steps: &[(bool, f32, bool)]) -> TrajectoryBatch {
        let rows = steps.len();
        TrajectoryBatch {
            task: "toy".into(),
            shard,
            policy_version: 0,
            n_envs,
            horizon: rows / n_envs,
            obs: ObsBatch {
                design: steps.iter().map(|s| s.0).collect(),
                ..ObsBatch::default()
            },
            actions: vec![],
            log_probs: vec![0.0; rows],
            values: vec![0.0; rows],
            rewards: steps.iter().map(|s| s.1).collect(),
            masks: steps.iter().map(|s| if s.2 { 0.0 } else { 1.0 }).collect(),
            timeouts: vec![1.0; rows],
            last_values: vec![0.0; n_envs],
            episodes: vec![],
            report: Default::default(),
        }
    }

    /// `n` held rows with nothing but their design flags.
    fn design_rows(n: usize) -> HeldDesignRows {
        HeldDesignRows {
            iterations: 0,
            obs: ObsBatch {
                design: vec![true; n],
                ..ObsBatch::default()
            },
            actions: vec![],
            log_probs: vec![],
            values: vec![],
            returns: vec![],
        }
    }

    fn no_open_episodes() -> OpenEpisodes {
        OpenEpisodes {
            rows: design_rows(0),
            columns: vec![],
            earned: vec![],
            ended: vec![],
        }
    }

    fn column(env: usize) -> Column {
        Column {
            task: "toy".into(),
            shard: 0,
            env,
        }
    }

    #[test]
    fn a_design_rows_episode_return_is_the_undiscounted_sum_of_its_columns_rewards_to_the_end() {
        // Two columns, three steps (rows step-major: step 0 env 0, step 0
        // env 1, ...). Column 0 designs and runs on; column 1's body ends at
        // step 1 and the column designs again at step 2.
        let t = batch(
            0,
            2,
            &[
                (true, 0.5, false),
                (true, 0.25, false),
                (false, 1.0, false),
                (false, 2.0, true),
                (false, 4.0, false),
                (true, 8.0, false),
            ],
        );
        let f = no_open_episodes().follow(std::slice::from_ref(&t), 6, 1);
        assert_eq!(
            f.episode_returns,
            [None, Some(2.25), None, None, None, None]
        );
        assert_eq!(f.trains, [false, true, true, true, true, false]);
        assert_eq!(
            f.still_open,
            [(0, column(0), 5.5, 0), (5, column(1), 8.0, 0)]
        );
    }

    #[test]
    fn a_carried_episode_closes_where_its_column_ends_and_a_cut_one_never_trains() {
        // Open rows of columns 0 and 1, carried in after the batch's four
        // rows (so at rows 4 and 5).
        let open = OpenEpisodes {
            rows: design_rows(2),
            columns: vec![column(0), column(1)],
            earned: vec![1.5, 3.0],
            ended: vec![0, 0],
        };
        // Column 0 ends at step 1; column 1 designs again at step 0 before
        // its carried episode ended: that episode was cut.
        let t = batch(
            0,
            2,
            &[
                (false, 1.0, false),
                (true, 0.0, false),
                (false, 2.0, true),
                (false, 5.0, false),
            ],
        );
        let f = open.follow(std::slice::from_ref(&t), 4, 1);
        assert_eq!(f.episode_returns, [None, None, None, None, Some(4.5), None]);
        assert_eq!(f.trains, [true, false, true, true, true, false]);
        assert_eq!(f.still_open, [(1, column(1), 5.0, 0)]);
    }

    #[test]
    fn a_held_bodys_row_closes_at_its_last_episode_with_that_episodes_return() {
        // One column, a body living 3 episodes: designed at step 0, ends at
        // steps 1, 3 and 5; a new design at step 6.
        let steps = [
            (true, 0.5, false),
            (false, 1.0, true),
            (false, 2.0, false),
            (false, 4.0, true),
            (false, 8.0, false),
            (false, 16.0, true),
            (true, 0.0, false),
        ];
        let t = batch(0, 1, &steps);
        let none = no_open_episodes();
        let f = none.follow(std::slice::from_ref(&t), 7, 3);
        assert_eq!(f.episode_returns[0], Some(24.0));
        assert!(f.trains[0] && !f.trains[6]);
        assert_eq!(f.still_open, [(6, column(0), 0.0, 0)]);
        // Cut after the first end, the row is carried with one episode
        // behind it and the second's earnings so far.
        let first = batch(0, 1, &steps[..3]);
        let f = none.follow(std::slice::from_ref(&first), 3, 3);
        assert!(!f.trains[0]);
        assert_eq!(f.still_open, [(0, column(0), 2.0, 1)]);
        let carried = OpenEpisodes {
            rows: design_rows(1),
            columns: vec![column(0)],
            earned: vec![2.0],
            ended: vec![1],
        };
        let rest = batch(0, 1, &steps[3..]);
        let f = carried.follow(std::slice::from_ref(&rest), 4, 3);
        assert_eq!(f.episode_returns[4], Some(24.0));
        assert!(f.trains[4]);
        // An invalid design ends at its own step and closes there.
        let invalid = batch(0, 1, &[(true, 0.0, true), (true, 0.0, false)]);
        let f = none.follow(std::slice::from_ref(&invalid), 2, 3);
        assert_eq!(f.episode_returns[0], Some(0.0));
        assert!(f.trains[0]);
    }
}
