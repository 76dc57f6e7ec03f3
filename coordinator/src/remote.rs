//! The rollout side of a learner node: the weights go out through the
//! learner's [`Inbox`] and the batches come back from actors over gRPC. The
//! loop above it is the same [`crate::Trainer`] as `preco train`; this side
//! only moves bytes and keeps the latest worker state of every task shard,
//! so a replacement actor (or a restarted learner) continues exactly.

use crate::sides::RolloutSide;
use crate::train::{TrainConfig, TrainError};
use preco_actor::{
    evaluate, extract_state, merge_shards, read_stats, write_stats, EvalResult, TaskWorker,
    WorkerConfig,
};
use preco_learner::{Inbox, SlotPlan};
use preco_policy::store::TensorFile;
use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::{Policy, RunningMeanStd};
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

/// Asked while waiting for batches: a reason to stop (a cancelled job).
pub type StopCheck = Arc<dyn Fn() -> Option<String> + Send + Sync>;

/// Where a run's worker states start.
pub enum InitialStates<'a> {
    /// Fresh workers.
    Fresh,
    /// Fresh workers with these observation statistics per task (a
    /// fine-tune run, decisions D17).
    WithStats(&'a [RunningMeanStd]),
    /// The workers saved in a checkpoint.
    Checkpoint(&'a TensorFile, &'a Path),
}

/// The slots of a run in (task, shard) order, with their workers' configs.
pub fn plan(config: &TrainConfig) -> Result<(Vec<SlotPlan>, Vec<WorkerConfig>), TrainError> {
    let mut slots = Vec::new();
    let mut configs = Vec::new();
    for (k, shards) in config.worker_configs()?.into_iter().enumerate() {
        for w in shards {
            slots.push(SlotPlan {
                task: w.task.name().to_string(),
                task_index: k,
                shard: w.shard,
                n_envs: w.n_envs,
                horizon: config.horizon(),
            });
            configs.push(w);
        }
    }
    Ok((slots, configs))
}

/// The worker state bytes of every slot at the start.
pub fn initial_states(
    configs: &[WorkerConfig],
    start: InitialStates<'_>,
) -> Result<Vec<Vec<u8>>, TrainError> {
    let bytes = |f: TensorFile| f.to_bytes().map_err(TrainError::Rollouts);
    let mut tasks: Vec<preco_envs::TaskId> = Vec::new();
    configs
        .iter()
        .map(|c| match &start {
            InitialStates::Checkpoint(f, _) => bytes(extract_state(c, f)),
            InitialStates::Fresh | InitialStates::WithStats(_) => {
                let mut w = TaskWorker::new(c.clone())?;
                if let InitialStates::WithStats(stats) = &start {
                    if !tasks.contains(&c.task) {
                        tasks.push(c.task);
                    }
                    let k = tasks.iter().position(|t| *t == c.task).unwrap_or(0);
                    if let Some(s) = stats.get(k) {
                        w.adopt_stats(s.clone(), RunningMeanStd::new(1))?;
                    }
                }
                Ok(w.state_bytes()?)
            }
        })
        .collect()
}

/// Batches from remote actors, through the learner's inbox.
pub struct RemoteRollouts {
    inbox: Arc<Inbox>,
    configs: Vec<WorkerConfig>,
    eval_configs: Vec<WorkerConfig>,
    stop: StopCheck,
    /// The worker states after the last completed collection (what
    /// evaluation and checkpoints see, whatever actors do meanwhile).
    frozen: Vec<Arc<Vec<u8>>>,
    /// Lagged runs (D25): the iterations planned, the iteration already
    /// opened ahead, and the weights the next iteration collects with.
    lagged: bool,
    iterations: usize,
    opened: Option<usize>,
    acting: Option<(u64, Vec<u8>)>,
}

fn weights_bytes(policy: &Policy) -> Result<Vec<u8>, TrainError> {
    policy
        .to_tensor_file()?
        .to_bytes()
        .map_err(TrainError::Rollouts)
}

fn parse(bytes: &[u8]) -> Result<TensorFile, TrainError> {
    Ok(TensorFile::from_bytes(bytes, Path::new("worker_state"))?)
}

impl RemoteRollouts {
    /// The rollout side of `config`'s run over `inbox` (built from
    /// [`plan`]).
    /// `acting` are the weights a resumed lagged run's next iteration
    /// collects with (from its checkpoint).
    pub fn new(
        config: &TrainConfig,
        inbox: Arc<Inbox>,
        stop: StopCheck,
        acting: Option<(u64, Policy)>,
    ) -> Result<RemoteRollouts, TrainError> {
        let (_, configs) = plan(config)?;
        let eval_configs = config
            .task_ids()?
            .into_iter()
            .map(|t| config.worker_config(t))
            .collect();
        let acting = match acting {
            Some((v, p)) => Some((v, weights_bytes(&p)?)),
            None => None,
        };
        Ok(RemoteRollouts {
            frozen: inbox.states(),
            inbox,
            configs,
            eval_configs,
            stop,
            lagged: config.max_policy_lag > 0,
            iterations: config.iterations,
            opened: None,
            acting,
        })
    }

    /// The merged statistics each slot adopts before collecting (split
    /// tasks only; their stored states already hold them).
    fn merged_stats(&self) -> Result<Vec<Option<Vec<u8>>>, TrainError> {
        let states = self.inbox.states();
        self.configs
            .iter()
            .zip(states)
            .map(|(c, state)| {
                if c.shards <= 1 {
                    return Ok(None);
                }
                let f = parse(&state)?;
                let s = read_stats(c, &f, Path::new("worker_state"))?;
                let mut out = TensorFile::default();
                write_stats(c, &mut out, &s.obs, &s.ret);
                Ok(Some(out.to_bytes().map_err(TrainError::Rollouts)?))
            })
            .collect()
    }

    /// After a collection: every split task's shards get the statistics
    /// merged in shard order, as the embedded side does.
    fn merge_split_tasks(&self) -> Result<(), TrainError> {
        let states = self.inbox.states();
        let mut i = 0;
        while i < self.configs.len() {
            let shards = self.configs[i].shards.max(1);
            if shards > 1 {
                let range = i..i + shards;
                let files = range
                    .clone()
                    .map(|j| parse(&states[j]))
                    .collect::<Result<Vec<_>, _>>()?;
                let stats = range
                    .clone()
                    .zip(&files)
                    .map(|(j, f)| Ok(read_stats(&self.configs[j], f, Path::new("worker_state"))?))
                    .collect::<Result<Vec<_>, TrainError>>()?;
                if let Some((obs, ret)) = merge_shards(&stats) {
                    for (j, mut f) in range.zip(files) {
                        write_stats(&self.configs[j], &mut f, &obs, &ret);
                        self.inbox
                            .set_state(j, f.to_bytes().map_err(TrainError::Rollouts)?);
                    }
                }
            }
            i += shards;
        }
        Ok(())
    }
}

impl RolloutSide for RemoteRollouts {
    fn collect(
        &mut self,
        policy: &Policy,
        version: u64,
        iteration: usize,
    ) -> Result<Vec<TrajectoryBatch>, TrainError> {
        if self.opened != Some(iteration) {
            let (v, weights) = match (&self.acting, self.lagged) {
                (Some((v, w)), true) => (*v, w.clone()),
                _ => (version, weights_bytes(policy)?),
            };
            let merged = self.merged_stats()?;
            self.inbox.publish(v, iteration, weights, merged);
        }
        self.opened = None;
        let batches = self
            .inbox
            .wait_batches(&*self.stop)
            .map_err(|e| TrainError::Rollouts(e.to_string()))?;
        self.merge_split_tasks()?;
        self.frozen = self.inbox.states();
        if self.lagged {
            // Actors collect the next iteration with these weights while
            // the learner updates.
            let weights = weights_bytes(policy)?;
            if iteration + 1 < self.iterations {
                let merged = self.merged_stats()?;
                self.inbox
                    .publish(version, iteration + 1, weights.clone(), merged);
                self.opened = Some(iteration + 1);
            }
            self.acting = Some((version, weights));
        }
        Ok(batches)
    }

    fn evaluate(&self, policy: &Policy) -> Result<Vec<EvalResult>, TrainError> {
        let states = &self.frozen;
        self.eval_configs
            .par_iter()
            .map(|ec| {
                // Shard 0 of the task holds its (merged) statistics.
                let j = self
                    .configs
                    .iter()
                    .position(|c| c.task == ec.task && c.shard == 0)
                    .ok_or_else(|| {
                        TrainError::Rollouts(format!("no slot for {}", ec.task.name()))
                    })?;
                let f = parse(&states[j])?;
                let stats = read_stats(&self.configs[j], &f, Path::new("worker_state"))?;
                Ok(evaluate(policy, ec, &stats.obs)?)
            })
            .collect()
    }

    fn snapshot(&self, f: &mut TensorFile) -> Result<(), TrainError> {
        for state in &self.frozen {
            let s = parse(state)?;
            f.arrays.extend(s.arrays);
        }
        if let (true, Some((v, w))) = (self.lagged, &self.acting) {
            crate::sides::write_acting(f, *v, parse(w)?)?;
        }
        Ok(())
    }
}
