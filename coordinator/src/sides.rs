//! The two sides of the training loop, as interfaces: the rollout side
//! collects each task's batches for given weights and evaluates; the update
//! side turns an iteration's batches into the next weights. The embedded
//! implementations below run both in this process; the learner node of the
//! service drives the same [`crate::Trainer`] with a rollout side that
//! receives its batches over gRPC.

use crate::train::TrainError;
use preco_actor::{evaluate, merge_shards, EvalResult, TaskWorker, WorkerConfig};
use preco_learner::{Learner, UpdateStats};
use preco_policy::store::TensorFile;
use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::Policy;
use preco_streams::{rollout_stream, stream};
use rand::rngs::StdRng;
use rayon::prelude::*;
use std::path::Path;

/// What the loop asks of the side that runs environments.
pub trait RolloutSide: Send {
    /// Iteration `iteration`'s batches, collected with `policy` (weights
    /// version `version`): one per task shard, in (task, shard) order.
    fn collect(
        &mut self,
        policy: &Policy,
        version: u64,
        iteration: usize,
    ) -> Result<Vec<TrajectoryBatch>, TrainError>;

    /// One deterministic episode per task with `policy` and each task's
    /// current (frozen) statistics.
    fn evaluate(&self, policy: &Policy) -> Result<Vec<EvalResult>, TrainError>;

    /// Writes the state needed to continue exactly into a checkpoint (the
    /// actor crate's own `worker/` keys).
    fn snapshot(&self, f: &mut TensorFile) -> Result<(), TrainError>;
}

/// What the loop asks of the side that learns.
pub trait UpdateSide: Send {
    /// One update on an iteration's batches at learning rate `lr`, with
    /// `rng` for the minibatch permutations; the version counts up by one.
    fn update(
        &mut self,
        batches: &[TrajectoryBatch],
        lr: f64,
        rng: &mut StdRng,
    ) -> Result<UpdateStats, TrainError>;

    /// The current weights.
    fn policy(&self) -> &Policy;

    /// Updates applied so far: the version of [`UpdateSide::policy`].
    fn version(&self) -> u64;

    /// Writes weights, optimiser state and version into a checkpoint (the
    /// learner crate's own keys).
    fn snapshot(&self, f: &mut TensorFile) -> Result<(), TrainError>;
}

impl UpdateSide for Learner {
    fn update(
        &mut self,
        batches: &[TrajectoryBatch],
        lr: f64,
        rng: &mut StdRng,
    ) -> Result<UpdateStats, TrainError> {
        Ok(Learner::update(self, batches, lr, rng)?)
    }

    fn policy(&self) -> &Policy {
        &self.policy
    }

    fn version(&self) -> u64 {
        self.version
    }

    fn snapshot(&self, f: &mut TensorFile) -> Result<(), TrainError> {
        Ok(self.write(f)?)
    }
}

/// Every task shard's worker in this process, collected in parallel.
#[derive(Debug)]
pub struct EmbeddedRollouts {
    /// Per task, its shards' workers in shard order.
    tasks: Vec<Vec<TaskWorker>>,
    seed: u64,
    horizon: usize,
}

impl EmbeddedRollouts {
    /// Fresh workers for these per-task shard configurations.
    pub fn new(
        configs: Vec<Vec<WorkerConfig>>,
        seed: u64,
        horizon: usize,
    ) -> Result<EmbeddedRollouts, TrainError> {
        let tasks = configs
            .into_iter()
            .map(|shards| {
                shards
                    .into_iter()
                    .map(TaskWorker::new)
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(EmbeddedRollouts {
            tasks,
            seed,
            horizon,
        })
    }

    /// Fresh workers whose observation statistics start from `stats` (one
    /// per task; a fine-tune run) and whose return statistics start fresh.
    pub fn with_stats(
        configs: Vec<Vec<WorkerConfig>>,
        seed: u64,
        horizon: usize,
        stats: &[preco_policy::RunningMeanStd],
    ) -> Result<EmbeddedRollouts, TrainError> {
        let mut side = EmbeddedRollouts::new(configs, seed, horizon)?;
        for (shards, s) in side.tasks.iter_mut().zip(stats) {
            for w in shards.iter_mut() {
                w.adopt_stats(s.clone(), preco_policy::RunningMeanStd::new(1))?;
            }
        }
        Ok(side)
    }

    /// Workers rebuilt from a checkpoint (exactly where they were).
    pub fn restore(
        configs: Vec<Vec<WorkerConfig>>,
        seed: u64,
        horizon: usize,
        f: &TensorFile,
        path: &Path,
    ) -> Result<EmbeddedRollouts, TrainError> {
        let tasks = configs
            .into_iter()
            .map(|shards| {
                shards
                    .into_iter()
                    .map(|c| TaskWorker::restore(c, f, path))
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(EmbeddedRollouts {
            tasks,
            seed,
            horizon,
        })
    }
}

impl RolloutSide for EmbeddedRollouts {
    fn collect(
        &mut self,
        policy: &Policy,
        version: u64,
        iteration: usize,
    ) -> Result<Vec<TrajectoryBatch>, TrainError> {
        let (seed, horizon) = (self.seed, self.horizon);
        let mut workers: Vec<(usize, &mut TaskWorker)> = self
            .tasks
            .iter_mut()
            .enumerate()
            .flat_map(|(k, shards)| shards.iter_mut().map(move |w| (k, w)))
            .collect();
        let batches = workers
            .par_iter_mut()
            .map(|(k, w)| {
                let mut rng = stream(seed, iteration, rollout_stream(*k, w.config().shard));
                w.collect(policy, version, horizon, &mut rng)
            })
            .collect::<Result<Vec<_>, _>>()?;
        for shards in self.tasks.iter_mut().filter(|s| s.len() > 1) {
            let stats: Vec<_> = shards.iter().map(TaskWorker::stats).collect();
            if let Some((obs, ret)) = merge_shards(&stats) {
                for w in shards.iter_mut() {
                    w.adopt_stats(obs.clone(), ret.clone())?;
                }
            }
        }
        Ok(batches)
    }

    fn evaluate(&self, policy: &Policy) -> Result<Vec<EvalResult>, TrainError> {
        Ok(self
            .tasks
            .par_iter()
            .filter_map(|shards| shards.first())
            .map(|w| evaluate(policy, w.config(), w.obs_stats()))
            .collect::<Result<Vec<_>, _>>()?)
    }

    fn snapshot(&self, f: &mut TensorFile) -> Result<(), TrainError> {
        for w in self.tasks.iter().flatten() {
            w.write(f);
        }
        Ok(())
    }
}
