//! The learner's side of the wire, as plain synchronous state: the weights
//! published for the version being collected, the batches received for it,
//! and the latest accepted worker state of every task shard. The gRPC
//! service ([`crate::service`]) fills it from actors; the training loop
//! (through the coordinator crate's remote rollout side) drains it.

use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::PolicyConfig;
use preco_proto::conversions::{BatchShape, SlotId};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

/// One task shard of the job, as the learner plans it.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotPlan {
    /// Task name.
    pub task: String,
    /// The task's index in the job.
    pub task_index: usize,
    /// Shard.
    pub shard: usize,
    /// Environments of the shard.
    pub n_envs: usize,
    /// Steps per environment per iteration.
    pub horizon: usize,
}

/// Why a batch or request was not taken.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum InboxError {
    /// The request names another job.
    #[error("job_id: unknown job {got:?} (this learner runs {running:?})")]
    UnknownJob {
        /// Named.
        got: String,
        /// Running.
        running: String,
    },
    /// No such task shard in the job.
    #[error("slot: task {task_index} shard {shard} is not part of job {job_id}")]
    UnknownSlot {
        /// Job.
        job_id: String,
        /// Task index.
        task_index: usize,
        /// Shard.
        shard: usize,
    },
    /// A version or iteration outside the window.
    #[error("{field}: {value} is not the one being collected ({expected})")]
    Stale {
        /// Field.
        field: &'static str,
        /// Sent.
        value: u64,
        /// Expected.
        expected: u64,
    },
    /// The run was stopped.
    #[error("the run stopped: {0}")]
    Stopped(String),
}

/// Where a batch went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Accepted {
    /// Taken.
    New,
    /// One is already held for this (version, task, shard): dropped.
    Duplicate,
}

/// What an actor should do next.
#[derive(Clone, Debug, PartialEq)]
pub enum Work {
    /// Collect `iteration` with weights `version`.
    Collect {
        /// Iteration.
        iteration: usize,
        /// Weights version.
        version: u64,
        /// The actor's state is not the learner's: restore it first.
        restore: bool,
        /// A split task's merged statistics to adopt first.
        merged_stats: Option<Arc<Vec<u8>>>,
    },
    /// Nothing to do now.
    Wait,
    /// The job is over.
    Done,
}

#[derive(Debug)]
struct State {
    version: u64,
    iteration: usize,
    collecting: bool,
    weights: Arc<Vec<u8>>,
    batches: Vec<Option<TrajectoryBatch>>,
    /// Per slot: iterations collected, and the state bytes.
    states: Vec<(u64, Arc<Vec<u8>>)>,
    merged: Vec<Option<Arc<Vec<u8>>>>,
    finished: bool,
    stopped: Option<String>,
    duplicates: u64,
}

/// The shared state between the gRPC service and the training loop.
#[derive(Debug)]
pub struct Inbox {
    job_id: String,
    policy: PolicyConfig,
    slots: Vec<SlotPlan>,
    state: Mutex<State>,
    changed: Condvar,
    notify: tokio::sync::Notify,
}

impl Inbox {
    /// An inbox for `slots` (in task, shard order) whose worker states have
    /// collected `collected` iterations.
    pub fn new(
        job_id: String,
        policy: PolicyConfig,
        slots: Vec<SlotPlan>,
        states: Vec<Vec<u8>>,
        collected: u64,
    ) -> Arc<Inbox> {
        let n = slots.len();
        Arc::new(Inbox {
            job_id,
            policy,
            slots,
            state: Mutex::new(State {
                version: 0,
                iteration: collected as usize,
                collecting: false,
                weights: Arc::new(Vec::new()),
                batches: vec![None; n],
                states: states
                    .into_iter()
                    .map(|s| (collected, Arc::new(s)))
                    .collect(),
                merged: vec![None; n],
                finished: false,
                stopped: None,
                duplicates: 0,
            }),
            changed: Condvar::new(),
            notify: tokio::sync::Notify::new(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock leaves plain data behind; go on.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn wake(&self) {
        self.changed.notify_all();
        self.notify.notify_waiters();
    }

    /// The job this inbox serves.
    pub fn job_id(&self) -> &str {
        &self.job_id
    }

    /// The job's slots.
    pub fn slots(&self) -> &[SlotPlan] {
        &self.slots
    }

    /// The network's shapes.
    pub fn policy(&self) -> &PolicyConfig {
        &self.policy
    }

    /// Counts a late batch (an older version) dropped unread.
    pub fn note_duplicate(&self) {
        self.lock().duplicates += 1;
    }

    /// Duplicates dropped so far.
    pub fn duplicates(&self) -> u64 {
        self.lock().duplicates
    }

    /// The slot index of `slot`, checking the job.
    pub fn slot_index(&self, slot: &SlotId) -> Result<usize, InboxError> {
        if slot.job_id != self.job_id {
            return Err(InboxError::UnknownJob {
                got: slot.job_id.clone(),
                running: self.job_id.clone(),
            });
        }
        self.slots
            .iter()
            .position(|s| s.task_index == slot.task_index && s.shard == slot.shard)
            .ok_or_else(|| InboxError::UnknownSlot {
                job_id: self.job_id.clone(),
                task_index: slot.task_index,
                shard: slot.shard,
            })
    }

    /// Opens collection of `iteration` with these weights (version
    /// `version`) and, per slot, the merged statistics to adopt.
    pub fn publish(
        &self,
        version: u64,
        iteration: usize,
        weights: Vec<u8>,
        merged: Vec<Option<Vec<u8>>>,
    ) {
        let mut s = self.lock();
        s.version = version;
        s.iteration = iteration;
        s.weights = Arc::new(weights);
        s.batches = vec![None; self.slots.len()];
        s.merged = merged.into_iter().map(|m| m.map(Arc::new)).collect();
        s.merged.resize(self.slots.len(), None);
        s.collecting = true;
        drop(s);
        self.wake();
    }

    /// Blocks until every slot's batch of the open iteration has arrived,
    /// then closes it and returns them in slot order. `stop` is asked every
    /// half second and ends the wait with its reason.
    pub fn wait_batches(
        &self,
        stop: &dyn Fn() -> Option<String>,
    ) -> Result<Vec<TrajectoryBatch>, InboxError> {
        let mut s = self.lock();
        loop {
            if let Some(reason) = s.stopped.clone().or_else(stop) {
                return Err(InboxError::Stopped(reason));
            }
            if s.collecting && s.batches.iter().all(Option::is_some) {
                s.collecting = false;
                let batches = s.batches.iter_mut().filter_map(Option::take).collect();
                return Ok(batches);
            }
            s = self
                .changed
                .wait_timeout(s, Duration::from_millis(500))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Replaces slot `index`'s state (merged statistics written in).
    pub fn set_state(&self, index: usize, state: Vec<u8>) {
        let mut s = self.lock();
        let collected = s.states[index].0;
        s.states[index] = (collected, Arc::new(state));
    }

    /// Every slot's latest accepted state, in slot order.
    pub fn states(&self) -> Vec<Arc<Vec<u8>>> {
        self.lock().states.iter().map(|(_, b)| b.clone()).collect()
    }

    /// Slot `index`'s latest state and how many iterations it has collected.
    pub fn state(&self, index: usize) -> (u64, Arc<Vec<u8>>) {
        self.lock().states[index].clone()
    }

    /// The weights of `version`, if they are the ones published.
    pub fn weights(&self, version: u64) -> Result<Arc<Vec<u8>>, InboxError> {
        let s = self.lock();
        if s.version != version || s.weights.is_empty() {
            return Err(InboxError::Stale {
                field: "version",
                value: version,
                expected: s.version,
            });
        }
        Ok(s.weights.clone())
    }

    /// Marks the job finished (actors get [`Work::Done`]).
    pub fn finish(&self) {
        self.lock().finished = true;
        self.wake();
    }

    /// Stops the run (a cancelled job, a shutdown).
    pub fn stop(&self, reason: &str) {
        self.lock().stopped = Some(reason.to_string());
        self.wake();
    }

    /// What the actor of slot `index`, whose state has collected `collected`
    /// iterations (-1: none), should do now.
    pub fn work(&self, index: usize, collected: i64) -> Work {
        let s = self.lock();
        if s.finished || s.stopped.is_some() {
            return Work::Done;
        }
        if !s.collecting || s.batches[index].is_some() {
            return Work::Wait;
        }
        Work::Collect {
            iteration: s.iteration,
            version: s.version,
            restore: collected != s.states[index].0 as i64,
            merged_stats: s.merged[index].clone(),
        }
    }

    /// Waits (at most `timeout`) for anything to change.
    pub async fn changed(&self, timeout: Duration) {
        let _ = tokio::time::timeout(timeout, self.notify.notified()).await;
    }

    /// What a batch for slot `index` at `version` must look like.
    pub fn shape(&self, index: usize, version: u64) -> BatchShape {
        let p = &self.slots[index];
        BatchShape {
            task: p.task.clone(),
            shard: p.shard,
            version,
            n_envs: p.n_envs,
            horizon: p.horizon,
            policy: self.policy.clone(),
        }
    }

    /// The version being collected, if collection is open.
    pub fn open_version(&self) -> Option<(u64, usize)> {
        let s = self.lock();
        s.collecting.then_some((s.version, s.iteration))
    }

    /// Takes slot `index`'s batch for `version` with the worker state after
    /// it; a second batch for the same (version, slot) is a duplicate.
    pub fn accept(
        &self,
        index: usize,
        version: u64,
        batch: TrajectoryBatch,
        state: Vec<u8>,
    ) -> Result<Accepted, InboxError> {
        let mut s = self.lock();
        let duplicate = version < s.version
            || (version == s.version && (!s.collecting || s.batches[index].is_some()));
        if duplicate {
            s.duplicates += 1;
            return Ok(Accepted::Duplicate);
        }
        if version != s.version {
            return Err(InboxError::Stale {
                field: "version",
                value: version,
                expected: s.version,
            });
        }
        let collected = s.iteration as u64 + 1;
        s.batches[index] = Some(batch);
        s.states[index] = (collected, Arc::new(state));
        drop(s);
        self.wake();
        Ok(Accepted::New)
    }
}
