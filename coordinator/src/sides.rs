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
use preco_policy::{Policy, PolicyError};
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
    /// One update on an iteration's batches at learning rate `lr`, design
    /// rows weighted `design_weight` (D33, D36) and sampled under the
    /// empty-material floor `empty_floor` (D60), with `rng` for the
    /// minibatch permutations; the version counts up by one.
    fn update(
        &mut self,
        batches: &[TrajectoryBatch],
        lr: f64,
        design_weight: f64,
        empty_floor: f64,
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
        design_weight: f64,
        empty_floor: f64,
        rng: &mut StdRng,
    ) -> Result<UpdateStats, TrainError> {
        Ok(Learner::update_weighted(
            self,
            batches,
            lr,
            design_weight,
            empty_floor,
            rng,
        )?)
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

/// Checkpoint prefix of the weights a lagged run collects its next
/// iteration with (the rollout side's own namespace).
const ACTING: &str = "rollouts/acting/";

/// Writes the weights (`version`) that collect the next iteration of a
/// lagged run into a checkpoint.
pub fn write_acting(
    f: &mut TensorFile,
    version: u64,
    weights: TensorFile,
) -> Result<(), TrainError> {
    for (name, a) in weights.arrays {
        f.arrays.insert(format!("{ACTING}{name}"), a);
    }
    f.metadata
        .insert(format!("{ACTING}version"), version.to_string());
    Ok(())
}

/// The weights a lagged run's next iteration collects with, from a
/// checkpoint, loaded into a copy of `like`'s network.
pub fn read_acting(
    f: &TensorFile,
    path: &Path,
    like: &Policy,
) -> Result<Option<(u64, Policy)>, TrainError> {
    let Some(version) = f.metadata.get(&format!("{ACTING}version")) else {
        return Ok(None);
    };
    let version: u64 = version.parse().map_err(|_| {
        TrainError::Policy(preco_policy::PolicyError::File {
            path: path.to_path_buf(),
            message: format!("metadata `{ACTING}version` is {version:?}, not a number"),
        })
    })?;
    let mut weights = TensorFile::default();
    for (name, a) in &f.arrays {
        if let Some(rest) = name.strip_prefix(ACTING) {
            weights.arrays.insert(rest.to_string(), a.clone());
        }
    }
    let policy = Policy::new(like.config().clone(), 0, like.device())?;
    // Errors name the tensors as the checkpoint stores them (under ACTING).
    policy
        .load_tensor_file(&weights, path)
        .map_err(|e| match e {
            PolicyError::File { path, message } => PolicyError::File {
                path,
                message: message.replace("tensor `", &format!("tensor `{ACTING}")),
            },
            other => other,
        })?;
    Ok(Some((version, policy)))
}

/// Every task shard's worker in this process, collected in parallel.
#[derive(Debug)]
pub struct EmbeddedRollouts {
    /// Per task, its shards' workers in shard order.
    tasks: Vec<Vec<TaskWorker>>,
    seed: u64,
    horizon: usize,
    /// Lagged runs: collect with the weights of the iteration before.
    lagged: bool,
    /// The weights (and version) the next iteration collects with.
    acting: Option<(u64, Policy)>,
}

impl EmbeddedRollouts {
    /// Fresh workers for these per-task shard configurations.
    pub fn new(
        configs: Vec<Vec<WorkerConfig>>,
        seed: u64,
        horizon: usize,
    ) -> Result<EmbeddedRollouts, TrainError> {
        EmbeddedRollouts::build(configs, seed, horizon, TaskWorker::new)
    }

    /// Collects every iteration after the first with the weights of the
    /// iteration before (a lagged run, decisions D25); `acting` are the
    /// weights a resumed run's next iteration collects with.
    pub fn lagged(mut self, acting: Option<(u64, Policy)>) -> EmbeddedRollouts {
        self.lagged = true;
        self.acting = acting;
        self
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
        EmbeddedRollouts::build(configs, seed, horizon, |c| TaskWorker::restore(c, f, path))
    }
}

impl EmbeddedRollouts {
    /// Every task's shards' workers, made by `make`.
    fn build(
        configs: Vec<Vec<WorkerConfig>>,
        seed: u64,
        horizon: usize,
        make: impl Fn(WorkerConfig) -> Result<TaskWorker, preco_actor::WorkerError>,
    ) -> Result<EmbeddedRollouts, TrainError> {
        let tasks = configs
            .into_iter()
            .map(|shards| shards.into_iter().map(&make).collect::<Result<Vec<_>, _>>())
            .collect::<Result<Vec<_>, _>>()?;
        Ok(EmbeddedRollouts {
            tasks,
            seed,
            horizon,
            lagged: false,
            acting: None,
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
        let (acting, acting_version) = match (&self.acting, self.lagged) {
            (Some((v, p)), true) => (p, *v),
            _ => (policy, version),
        };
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
                w.collect(acting, acting_version, iteration, horizon, &mut rng)
            })
            .collect::<Result<Vec<_>, _>>()?;
        if self.lagged {
            // The next iteration collects with the weights of this one.
            let next = match self.acting.take() {
                Some((_, p)) => p,
                None => Policy::new(policy.config().clone(), 0, policy.device())?,
            };
            next.set_values(&policy.values()?)?;
            self.acting = Some((version, next));
        }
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
        if let (true, Some((v, p))) = (self.lagged, &self.acting) {
            write_acting(f, *v, p.to_tensor_file()?)?;
        }
        Ok(())
    }
}
