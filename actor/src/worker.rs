//! One task's rollout worker and the deterministic evaluation.

use preco_envs::{
    BatchEnv, CodesignConfig, CodesignEnv, CodesignObs, EnvError, Stage, TaskEnv, TaskId,
    CONTROL_TOKEN_DIM,
};
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::trajectory::{ActorReport, EpisodeStats, TrajectoryBatch};
use preco_policy::{ActMode, EmptyFloor, ObsBatch, ObsRow, Policy, PolicyError, RunningMeanStd};
use preco_sim::Body;
use rand::Rng;
use std::collections::VecDeque;
use std::path::Path;

/// Finished episodes kept for the training score (the reference's last 10).
const RECENT_EPISODES: usize = 10;

/// Errors of rollout collection.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// An environment rejected an action or a body.
    #[error("task {task}: {source}")]
    Env {
        /// Task name.
        task: &'static str,
        /// Cause.
        source: EnvError,
    },
    /// The policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// Policy and environment shapes disagree.
    #[error("task {task}: the policy expects {what} {expected}, the environment gives {got}")]
    Shape {
        /// Task name.
        task: &'static str,
        /// Which size.
        what: &'static str,
        /// Policy's size.
        expected: usize,
        /// Environment's size.
        got: usize,
    },
}

/// How a worker runs its task.
#[derive(Clone, Debug, PartialEq)]
pub struct WorkerConfig {
    /// The task.
    pub task: TaskId,
    /// Environments stepped in parallel (this shard's share).
    pub n_envs: usize,
    /// Which shard of the task's environments this worker runs.
    pub shard: usize,
    /// Shards the task's environments are split into (1: not split).
    pub shards: usize,
    /// The policy's task-vector width (this task's vector is zero-padded).
    pub other_dim: usize,
    /// The co-design MDP.
    pub codesign: CodesignConfig,
    /// Fixed robot (control-only mode) instead of designing one.
    pub fixed_body: Option<Body>,
    /// The fixed robot's connections (`None`: full connectivity).
    pub fixed_connections: Option<Vec<(usize, usize)>>,
    /// Designing: the canvas every episode starts from instead of the MDP's
    /// default (CuCo's later curriculum stages; decisions D30).
    pub initial_design: Option<Body>,
    /// Discount of the return used for reward normalisation.
    pub gamma: f64,
    /// Clip of normalised observations.
    pub clip_obs: f64,
    /// Clip of normalised rewards.
    pub clip_reward: f64,
    /// The floor on the empty material that training designs are sampled
    /// under, by iteration (decisions D60; `None`: the policy's own
    /// distribution). Evaluations take the policy's own argmax.
    pub empty_floor: Option<EmptyFloor>,
}

impl WorkerConfig {
    /// Defaults of the reference code (γ 0.99, clips ±10, PreCo's MDP).
    pub fn new(task: TaskId, n_envs: usize, other_dim: usize) -> WorkerConfig {
        WorkerConfig {
            task,
            n_envs,
            shard: 0,
            shards: 1,
            other_dim,
            codesign: CodesignConfig::default(),
            fixed_body: None,
            fixed_connections: None,
            initial_design: None,
            gamma: 0.99,
            clip_obs: 10.0,
            clip_reward: 10.0,
            empty_floor: None,
        }
    }

    fn make_env(&self) -> Result<CodesignEnv, WorkerError> {
        match &self.fixed_body {
            None => match &self.initial_design {
                None => Ok(CodesignEnv::new(self.task, self.codesign)),
                Some(initial) => {
                    CodesignEnv::with_initial_design(self.task, self.codesign, initial.clone())
                        .map_err(|source| WorkerError::Env {
                            task: self.task.name(),
                            source,
                        })
                }
            },
            Some(body) => CodesignEnv::control_only_connected(
                self.task,
                self.codesign,
                body.clone(),
                self.fixed_connections.clone(),
            )
            .map_err(|source| WorkerError::Env {
                task: self.task.name(),
                source,
            }),
        }
    }

    fn n_cells(&self) -> usize {
        self.codesign.n_cells()
    }

    fn stats_len(&self) -> usize {
        self.codesign.control_obs_len(self.task)
    }

    /// The checkpoint namespace of this worker: `worker/<task>` for shard 0,
    /// `worker/<task>/shard<s>` for the others.
    pub fn prefix(&self) -> String {
        match self.shard {
            0 => format!("worker/{}", self.task.name()),
            s => format!("worker/{}/shard{s}", self.task.name()),
        }
    }
}

/// Appends the policy's view of `obs` to `batch`: design neighbourhoods as
/// they are; control tokens and task vector normalised with `rms` (control
/// steps only; at design steps they stay zero, PreCo's "s^c = 0"), the task
/// vector zero-padded.
fn encode(
    obs: &CodesignObs,
    rms: &RunningMeanStd,
    cfg: &WorkerConfig,
    batch: &mut ObsBatch,
) -> Result<(), PolicyError> {
    let n = cfg.n_cells();
    let dd = cfg.codesign.design_dim();
    let f = cfg.codesign.token_dim();
    let design = obs.stage == Stage::Design;
    let mut tokens = vec![0.0f32; n * f];
    let mut other = vec![0.0f32; cfg.other_dim];
    if !design {
        let mut raw = Vec::with_capacity(obs.modular.len() + obs.other.len());
        raw.extend_from_slice(&obs.modular);
        raw.extend_from_slice(&obs.other);
        let mut norm = Vec::with_capacity(raw.len());
        rms.normalize(&raw, cfg.clip_obs, &mut norm);
        for cell in 0..n {
            tokens[cell * f + dd..(cell + 1) * f]
                .copy_from_slice(&norm[cell * CONTROL_TOKEN_DIM..(cell + 1) * CONTROL_TOKEN_DIM]);
        }
        other[..obs.other.len()].copy_from_slice(&norm[n * CONTROL_TOKEN_DIM..]);
    }
    for cell in 0..n {
        tokens[cell * f..cell * f + dd].copy_from_slice(&obs.design[cell * dd..(cell + 1) * dd]);
    }
    batch.push(ObsRow {
        design,
        tokens: &tokens,
        other: &other,
        pad: &obs.obs_mask,
        act_mask: &obs.act_mask,
    })
}

/// The raw vector the observation statistics cover: control tokens then the
/// task vector (control steps only).
fn stats_row(obs: &CodesignObs) -> Option<Vec<f64>> {
    (obs.stage == Stage::Control).then(|| {
        let mut v = obs.modular.clone();
        v.extend_from_slice(&obs.other);
        v
    })
}

/// The first of `checks` (what, expected, got) that differs, as an error.
fn check_shapes(
    task: &'static str,
    checks: &[(&'static str, usize, usize)],
) -> Result<(), WorkerError> {
    match checks.iter().find(|(_, expected, got)| expected != got) {
        Some(&(what, expected, got)) => Err(WorkerError::Shape {
            task,
            what,
            expected,
            got,
        }),
        None => Ok(()),
    }
}

/// Rollouts of one task.
#[derive(Clone, Debug)]
pub struct TaskWorker {
    config: WorkerConfig,
    envs: BatchEnv,
    current: Vec<CodesignObs>,
    obs_rms: RunningMeanStd,
    ret_rms: RunningMeanStd,
    /// What this shard added to each statistic in its last collection, for
    /// the merge of a split task's shards (count 0 when not split).
    obs_delta: RunningMeanStd,
    ret_delta: RunningMeanStd,
    discounted: Vec<f64>,
    episode_return: Vec<f64>,
    episode_len: Vec<usize>,
    /// Actions of each environment's current episode, to rebuild it exactly
    /// on resume by replaying them (the simulator is deterministic).
    episode_actions: Vec<Vec<Vec<f64>>>,
    recent: VecDeque<f64>,
    episodes: u64,
    steps: u64,
}

impl TaskWorker {
    /// Fresh environments, reset, with empty statistics.
    pub fn new(config: WorkerConfig) -> Result<TaskWorker, WorkerError> {
        let task = config.task;
        let k = task.task_observation_len();
        if k > config.other_dim {
            return Err(WorkerError::Shape {
                task: task.name(),
                what: "task-vector width",
                expected: config.other_dim,
                got: k,
            });
        }
        let envs = BatchEnv::new(
            (0..config.n_envs)
                .map(|_| config.make_env())
                .collect::<Result<Vec<_>, _>>()?,
        );
        let current: Vec<CodesignObs> = envs.envs().iter().map(CodesignEnv::observation).collect();
        let e = config.n_envs;
        let len = config.stats_len();
        let mut w = TaskWorker {
            obs_rms: RunningMeanStd::new(len),
            ret_rms: RunningMeanStd::new(1),
            obs_delta: RunningMeanStd::zero(len),
            ret_delta: RunningMeanStd::zero(1),
            discounted: vec![0.0; e],
            episode_return: vec![0.0; e],
            episode_len: vec![0; e],
            episode_actions: vec![Vec::new(); e],
            recent: VecDeque::new(),
            episodes: 0,
            steps: 0,
            config,
            envs,
            current,
        };
        w.update_obs_stats();
        Ok(w)
    }

    /// The configuration.
    pub fn config(&self) -> &WorkerConfig {
        &self.config
    }

    /// The task.
    pub fn task(&self) -> TaskId {
        self.config.task
    }

    /// Observation statistics (frozen copies are used for evaluation).
    pub fn obs_stats(&self) -> &RunningMeanStd {
        &self.obs_rms
    }

    /// Mean raw return of the last 10 finished episodes (NaN before any).
    pub fn train_score(&self) -> f64 {
        if self.recent.is_empty() {
            return f64::NAN;
        }
        self.recent.iter().sum::<f64>() / self.recent.len() as f64
    }

    /// Episodes finished so far.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Environment steps taken so far (design steps included).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Counters and training score, as a batch reports them.
    pub fn report(&self) -> ActorReport {
        ActorReport {
            steps: self.steps,
            episodes: self.episodes,
            recent_score: self.train_score(),
        }
    }

    /// Observation and return statistics, and what the last collection
    /// added to them.
    pub fn stats(&self) -> ShardStats {
        ShardStats {
            obs: self.obs_rms.clone(),
            ret: self.ret_rms.clone(),
            obs_delta: self.obs_delta.clone(),
            ret_delta: self.ret_delta.clone(),
        }
    }

    /// Takes merged statistics (a split task's shards all continue from the
    /// same ones; see [`merge_shards`]).
    pub fn adopt_stats(
        &mut self,
        obs: RunningMeanStd,
        ret: RunningMeanStd,
    ) -> Result<(), WorkerError> {
        let task = self.config.task.name();
        check_shapes(
            task,
            &[
                (
                    "observation statistics width",
                    self.obs_rms.len(),
                    obs.len(),
                ),
                ("return statistics width", 1, ret.len()),
            ],
        )?;
        self.obs_rms = obs;
        self.ret_rms = ret;
        Ok(())
    }

    /// Takes the merged statistics of a snapshot written by [`write_stats`].
    pub fn adopt_stats_snapshot(&mut self, f: &TensorFile, path: &Path) -> Result<(), WorkerError> {
        let p = self.config.prefix();
        let obs = RunningMeanStd::read(f, &format!("{p}/obs_rms"), self.config.stats_len(), path)?;
        let ret = RunningMeanStd::read(f, &format!("{p}/ret_rms"), 1, path)?;
        self.adopt_stats(obs, ret)
    }

    /// This worker's snapshot alone, as bytes (what an actor sends with a
    /// batch).
    pub fn state_bytes(&self) -> Result<Vec<u8>, WorkerError> {
        let mut f = TensorFile::default();
        self.write(&mut f);
        f.to_bytes().map_err(|message| {
            WorkerError::Policy(PolicyError::File {
                path: "worker_state".into(),
                message,
            })
        })
    }

    fn update_obs_stats(&mut self) {
        let rows: Vec<Vec<f64>> = self.current.iter().filter_map(stats_row).collect();
        let refs: Vec<&[f64]> = rows.iter().map(|r| r.as_slice()).collect();
        self.obs_rms.update(&refs);
        if self.config.shards > 1 {
            self.obs_delta.update(&refs);
        }
    }

    fn check_policy(&self, policy: &Policy) -> Result<(), WorkerError> {
        let pc = policy.config();
        let task = self.config.task.name();
        check_shapes(
            task,
            &[
                ("cell count", pc.n_cells, self.config.n_cells()),
                (
                    "token width",
                    pc.token_dim,
                    self.config.codesign.token_dim(),
                ),
                ("task-vector width", pc.other_dim, self.config.other_dim),
            ],
        )
    }

    fn observation_batch(&self, policy: &Policy) -> Result<ObsBatch, WorkerError> {
        let mut batch = ObsBatch::new(policy.config());
        for obs in &self.current {
            encode(obs, &self.obs_rms, &self.config, &mut batch)?;
        }
        Ok(batch)
    }

    /// Runs `horizon` steps of every environment with `policy` (sampling),
    /// continuing episodes across calls, and returns the trajectories tagged
    /// with `version`; `iteration` is the run's iteration they belong to,
    /// which sets the floor on the empty material (D60).
    pub fn collect<R: Rng>(
        &mut self,
        policy: &Policy,
        version: u64,
        iteration: usize,
        horizon: usize,
        rng: &mut R,
    ) -> Result<TrajectoryBatch, WorkerError> {
        let floor = EmptyFloor::of(self.config.empty_floor.as_ref(), iteration);
        self.check_policy(policy)?;
        let e = self.envs.len();
        let n = self.config.n_cells();
        let task = self.config.task.name();
        let rows = e * horizon;
        self.obs_delta = RunningMeanStd::zero(self.obs_rms.len());
        self.ret_delta = RunningMeanStd::zero(1);
        let mut t = TrajectoryBatch {
            task: task.to_string(),
            shard: self.config.shard,
            report: ActorReport::default(),
            policy_version: version,
            n_envs: e,
            horizon,
            obs: ObsBatch::new(policy.config()),
            actions: Vec::with_capacity(rows * n),
            log_probs: Vec::with_capacity(rows),
            values: Vec::with_capacity(rows),
            rewards: Vec::with_capacity(rows),
            masks: Vec::with_capacity(rows),
            timeouts: Vec::with_capacity(rows),
            last_values: Vec::new(),
            episodes: Vec::new(),
        };
        for _ in 0..horizon {
            let batch = self.observation_batch(policy)?;
            let acted = policy.act_floored(&batch, ActMode::Sample, floor, rng)?;
            t.obs.extend(&batch)?;
            let actions: Vec<Vec<f64>> = acted
                .actions
                .iter()
                .map(|a| a.iter().map(|&x| f64::from(x)).collect())
                .collect();
            // A finished environment comes back reset, its step's
            // observation the new episode's first.
            let results = self
                .envs
                .step(&actions)
                .map_err(|source| WorkerError::Env { task, source })?;
            let mut raw_rewards = Vec::with_capacity(e);
            for (i, s) in results.into_iter().enumerate() {
                let done = s.terminated || s.truncated;
                self.discounted[i] = self.discounted[i] * self.config.gamma + s.reward;
                self.episode_return[i] += s.reward;
                self.episode_len[i] += 1;
                raw_rewards.push(s.reward);
                t.masks.push(if done { 0.0 } else { 1.0 });
                // A time-limit end (not a task end) bootstraps from V(s).
                t.timeouts.push(if s.truncated && !s.terminated {
                    0.0
                } else {
                    1.0
                });
                if done {
                    t.episodes.push(EpisodeStats {
                        total_return: self.episode_return[i],
                        length: self.episode_len[i],
                        design_success: s.design_success,
                    });
                    self.recent.push_back(self.episode_return[i]);
                    if self.recent.len() > RECENT_EPISODES {
                        self.recent.pop_front();
                    }
                    self.episodes += 1;
                    self.episode_return[i] = 0.0;
                    self.episode_len[i] = 0;
                    self.episode_actions[i].clear();
                } else {
                    self.episode_actions[i].push(actions[i].clone());
                }
                self.current[i] = s.obs;
            }
            self.steps += e as u64;
            self.update_obs_stats();
            let rets: Vec<[f64; 1]> = self.discounted.iter().map(|&r| [r]).collect();
            let refs: Vec<&[f64]> = rets.iter().map(|r| r.as_slice()).collect();
            self.ret_rms.update(&refs);
            if self.config.shards > 1 {
                self.ret_delta.update(&refs);
            }
            let scale = (self.ret_rms.var[0] + 1e-8).sqrt();
            for (i, r) in raw_rewards.iter().enumerate() {
                let clip = self.config.clip_reward;
                t.rewards.push((r / scale).clamp(-clip, clip) as f32);
                if t.masks[t.masks.len() - e + i] == 0.0 {
                    self.discounted[i] = 0.0;
                }
            }
            for a in &acted.actions {
                t.actions.extend_from_slice(a);
            }
            t.log_probs.extend_from_slice(&acted.log_probs);
            t.values.extend_from_slice(&acted.values);
        }
        let batch = self.observation_batch(policy)?;
        t.last_values = policy.act(&batch, ActMode::Deterministic, rng)?.values;
        t.report = self.report();
        Ok(t)
    }

    /// Stores everything needed to continue exactly: statistics, counters and
    /// each environment's current-episode actions, under
    /// [`WorkerConfig::prefix`] (and, for a split task, what the last
    /// collection added to the statistics).
    pub fn write(&self, f: &mut TensorFile) {
        let p = self.config.prefix();
        let e = self.envs.len();
        self.obs_rms.write(f, &format!("{p}/obs_rms"));
        self.ret_rms.write(f, &format!("{p}/ret_rms"));
        if self.config.shards > 1 {
            self.obs_delta.write(f, &format!("{p}/obs_delta"));
            self.ret_delta.write(f, &format!("{p}/ret_delta"));
        }
        f.insert(
            format!("{p}/discounted"),
            vec![e],
            ArrayData::F64(self.discounted.clone()),
        );
        f.insert(
            format!("{p}/episode_return"),
            vec![e],
            ArrayData::F64(self.episode_return.clone()),
        );
        f.insert(
            format!("{p}/episode_len"),
            vec![e],
            ArrayData::I64(self.episode_len.iter().map(|&x| x as i64).collect()),
        );
        let recent: Vec<f64> = self.recent.iter().copied().collect();
        f.insert(
            format!("{p}/recent"),
            vec![recent.len()],
            ArrayData::F64(recent),
        );
        f.insert(
            format!("{p}/counters"),
            vec![2],
            ArrayData::I64(vec![self.episodes as i64, self.steps as i64]),
        );
        let n = self.config.n_cells();
        for (i, log) in self.episode_actions.iter().enumerate() {
            let flat: Vec<f64> = log.iter().flatten().copied().collect();
            f.insert(
                format!("{p}/env{i}/actions"),
                vec![log.len(), n],
                ArrayData::F64(flat),
            );
        }
        if self.config.codesign.body_episodes > 1 {
            for (i, env) in self.envs.envs().iter().enumerate() {
                write_hold(f, &format!("{p}/env{i}"), env);
            }
        }
    }

    /// Rebuilds a worker saved by [`TaskWorker::write`]: statistics and
    /// counters are read back and every environment replays its logged
    /// actions, which puts its simulator exactly where it was.
    pub fn restore(
        config: WorkerConfig,
        f: &TensorFile,
        path: &Path,
    ) -> Result<TaskWorker, WorkerError> {
        let task = config.task.name();
        let p = config.prefix();
        let e = config.n_envs;
        let n = config.n_cells();
        let envs = BatchEnv::new(
            (0..e)
                .map(|_| config.make_env())
                .collect::<Result<Vec<_>, _>>()?,
        );
        let stats = read_stats(&config, f, path)?;
        let recent_len = f
            .array(&format!("{p}/recent"), path)?
            .shape
            .first()
            .copied()
            .unwrap_or(0);
        let counters = f.i64(&format!("{p}/counters"), &[2], path)?;
        let mut w = TaskWorker {
            current: Vec::new(),
            obs_rms: stats.obs,
            ret_rms: stats.ret,
            obs_delta: stats.obs_delta,
            ret_delta: stats.ret_delta,
            discounted: f.f64(&format!("{p}/discounted"), &[e], path)?.to_vec(),
            episode_return: f.f64(&format!("{p}/episode_return"), &[e], path)?.to_vec(),
            episode_len: f
                .i64(&format!("{p}/episode_len"), &[e], path)?
                .iter()
                .map(|&x| x.max(0) as usize)
                .collect(),
            episode_actions: Vec::with_capacity(e),
            recent: f
                .f64(&format!("{p}/recent"), &[recent_len], path)?
                .iter()
                .copied()
                .collect(),
            episodes: counters[0].max(0) as u64,
            steps: counters[1].max(0) as u64,
            config,
            envs,
        };
        let holds = w.config.codesign.body_episodes > 1;
        for i in 0..e {
            let name = format!("{p}/env{i}/actions");
            let len = f.array(&name, path)?.shape.first().copied().unwrap_or(0);
            let flat = f.f64(&name, &[len, n], path)?;
            let log: Vec<Vec<f64>> = flat.chunks(n.max(1)).map(<[f64]>::to_vec).collect();
            let env = &mut w.envs.envs_mut()[i];
            let hold = if holds {
                let hold = read_hold(f, &format!("{p}/env{i}"), &w.config, path)?;
                if let Some((body, left, true)) = &hold {
                    env.resume_held(body.clone(), *left).map_err(|e| {
                        WorkerError::Policy(PolicyError::File {
                            path: path.to_path_buf(),
                            message: format!("{p}/env{i}/held_body: task {task}: {e}"),
                        })
                    })?;
                }
                Some(hold)
            } else {
                None
            };
            for (step, a) in log.iter().enumerate() {
                // A logged action the task refuses is the file's fault.
                let s = env.step(a).map_err(|e| {
                    WorkerError::Policy(PolicyError::File {
                        path: path.to_path_buf(),
                        message: format!("{name}: replayed step {step}: task {task}: {e}"),
                    })
                })?;
                if s.terminated || s.truncated {
                    return Err(WorkerError::Policy(PolicyError::File {
                        path: path.to_path_buf(),
                        message: format!(
                            "{name}: the episode ends at replayed step {step}, before the log does"
                        ),
                    }));
                }
            }
            if let Some(hold) = hold {
                // Replaying a designed episode holds its body again: it
                // must be the body and count the file holds.
                let rebuilt = env.held_body().map(|(b, left)| (b.clone(), left));
                let saved = hold.map(|(b, left, _)| (b, left));
                if rebuilt != saved {
                    return Err(WorkerError::Policy(PolicyError::File {
                        path: path.to_path_buf(),
                        message: format!(
                            "{p}/env{i}/held: the replayed episode holds {:?}, the file {:?}",
                            rebuilt.map(|(b, left)| (b.to_codes(), left)),
                            saved.map(|(b, left)| (b.to_codes(), left)),
                        ),
                    }));
                }
            }
            w.episode_actions.push(log);
            w.current.push(env.observation());
        }
        Ok(w)
    }
}

/// Writes an environment's held body (D55) under `prefix`: `held` is
/// `[episodes left after this one (−1: none held), 1 if this episode
/// started from the hold]`, and `held_body` the body's material codes.
fn write_hold(f: &mut TensorFile, prefix: &str, env: &CodesignEnv) {
    let (left, codes) = match env.held_body() {
        Some((body, left)) => (left as i64, Some(body.to_codes())),
        None => (-1, None),
    };
    f.insert(
        format!("{prefix}/held"),
        vec![2],
        ArrayData::I64(vec![left, i64::from(env.episode_held())]),
    );
    if let Some(rows) = codes {
        let (h, w) = (rows.len(), rows.first().map_or(0, Vec::len));
        f.insert(
            format!("{prefix}/held_body"),
            vec![h, w],
            ArrayData::I64(rows.into_iter().flatten().collect()),
        );
    }
}

/// What [`write_hold`] wrote: the held body, the episodes it has left, and
/// whether the current episode started from it (`None`: no body held).
fn read_hold(
    f: &TensorFile,
    prefix: &str,
    config: &WorkerConfig,
    path: &Path,
) -> Result<Option<(Body, usize, bool)>, WorkerError> {
    let bad = |message: String| {
        WorkerError::Policy(PolicyError::File {
            path: path.to_path_buf(),
            message,
        })
    };
    let key = format!("{prefix}/held");
    let held = f.i64(&key, &[2], path)?;
    let (left, started) = (held[0], held[1]);
    if !(0..=1).contains(&started) {
        return Err(bad(format!("{key}: {started} is not a flag (0 or 1)")));
    }
    if left < 0 {
        if started == 1 {
            return Err(bad(format!("{key}: a held episode without a held body")));
        }
        return Ok(None);
    }
    let max = config.codesign.body_episodes as i64 - 1;
    if left > max {
        return Err(bad(format!(
            "{key}: {left} episodes left, more than a body living {} has",
            max + 1
        )));
    }
    let (w, h) = (config.codesign.width, config.codesign.height);
    let key = format!("{prefix}/held_body");
    let codes = f.i64(&key, &[h, w], path)?;
    let rows: Vec<Vec<i64>> = codes.chunks(w.max(1)).map(<[i64]>::to_vec).collect();
    let body = Body::from_codes(&rows).map_err(|e| bad(format!("{key}: {e}")))?;
    Ok(Some((body, left as usize, started == 1)))
}

/// A shard's statistics: the running ones and what its last collection
/// added (count 0 for a task that is not split).
#[derive(Clone, Debug, PartialEq)]
pub struct ShardStats {
    /// Observation statistics.
    pub obs: RunningMeanStd,
    /// Discounted-return statistics (reward scale).
    pub ret: RunningMeanStd,
    /// Observation samples of the last collection.
    pub obs_delta: RunningMeanStd,
    /// Return samples of the last collection.
    pub ret_delta: RunningMeanStd,
}

/// The statistics of the worker `config` names, from a snapshot written by
/// [`TaskWorker::write`] (a checkpoint or a shard state).
pub fn read_stats(
    config: &WorkerConfig,
    f: &TensorFile,
    path: &Path,
) -> Result<ShardStats, WorkerError> {
    let p = config.prefix();
    let len = config.stats_len();
    let split = config.shards > 1;
    let delta = |name: &str, len: usize| -> Result<RunningMeanStd, WorkerError> {
        Ok(if split {
            RunningMeanStd::read(f, &format!("{p}/{name}"), len, path)?
        } else {
            RunningMeanStd::zero(len)
        })
    };
    Ok(ShardStats {
        obs: RunningMeanStd::read(f, &format!("{p}/obs_rms"), len, path)?,
        ret: RunningMeanStd::read(f, &format!("{p}/ret_rms"), 1, path)?,
        obs_delta: delta("obs_delta", len)?,
        ret_delta: delta("ret_delta", 1)?,
    })
}

/// The arrays of the worker `config` names in a checkpoint (its shard's
/// keys only), as a snapshot of their own.
pub fn extract_state(config: &WorkerConfig, f: &TensorFile) -> TensorFile {
    let p = format!("{}/", config.prefix());
    let mut out = TensorFile::default();
    for (name, a) in &f.arrays {
        if let Some(rest) = name.strip_prefix(&p) {
            if !rest.starts_with("shard") {
                out.arrays.insert(name.clone(), a.clone());
            }
        }
    }
    out
}

/// Replaces the running statistics in a snapshot of the worker `config`
/// names (the merged statistics of a split task).
pub fn write_stats(
    config: &WorkerConfig,
    f: &mut TensorFile,
    obs: &RunningMeanStd,
    ret: &RunningMeanStd,
) {
    let p = config.prefix();
    obs.write(f, &format!("{p}/obs_rms"));
    ret.write(f, &format!("{p}/ret_rms"));
}

/// The statistics every shard of a split task continues from: shard 0's
/// own, then what each further shard added, in shard order. With one shard
/// they are that shard's, untouched, so an unsplit task runs exactly as a
/// single worker.
pub fn merge_shards(stats: &[ShardStats]) -> Option<(RunningMeanStd, RunningMeanStd)> {
    let (first, rest) = stats.split_first()?;
    let mut obs = first.obs.clone();
    let mut ret = first.ret.clone();
    for s in rest {
        obs.merge(&s.obs_delta);
        ret.merge(&s.ret_delta);
    }
    Some((obs, ret))
}

/// One deterministic episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    /// Task name.
    pub task: &'static str,
    /// Raw return.
    pub total_return: f64,
    /// Steps (design steps included).
    pub steps: usize,
    /// The designed (or fixed) body.
    pub design: Body,
    /// False if the design was invalid (the return is then 0).
    pub design_success: bool,
}

/// Runs one episode with argmax designs and mean actions, normalising
/// observations with the frozen statistics `obs_stats`.
pub fn evaluate(
    policy: &Policy,
    config: &WorkerConfig,
    obs_stats: &RunningMeanStd,
) -> Result<EvalResult, WorkerError> {
    evaluate_watched(policy, config, obs_stats, |_| {})
}

/// Where a watched evaluation episode is when [`evaluate_watched`] shows it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeProgress {
    /// Control steps taken since the body was built (0 at its first state).
    pub control_steps: usize,
    /// Raw return so far, design steps included.
    pub total_return: f64,
}

/// What [`evaluate_watched`] shows its watcher.
#[derive(Clone, Copy, Debug)]
pub enum EpisodeFrame<'a> {
    /// The canvas before the body exists: at the episode's start and after
    /// every design step but the last (which builds the body).
    Design {
        /// The body as designed so far.
        canvas: &'a Body,
        /// Design steps taken.
        step: usize,
        /// Design steps in all.
        steps: usize,
    },
    /// The task environment once the body is built, and after every
    /// control step.
    Control {
        /// The environment, its simulator holding the robot.
        env: &'a TaskEnv,
        /// Where the episode is.
        progress: EpisodeProgress,
    },
}

/// [`evaluate`], calling `watch` with each design canvas, then with the
/// task environment and the episode's progress once the body is built (its
/// first state) and after every control step: to render the episode, which
/// it cannot change.
pub fn evaluate_watched(
    policy: &Policy,
    config: &WorkerConfig,
    obs_stats: &RunningMeanStd,
    mut watch: impl FnMut(EpisodeFrame<'_>),
) -> Result<EvalResult, WorkerError> {
    let task = config.task.name();
    let mut env = config.make_env()?;
    let mut obs = env.observation();
    let mut rng = rand::rngs::mock::StepRng::new(0, 0);
    let (mut total, mut steps) = (0.0, 0);
    let mut watched = 0;
    let design_steps = config.codesign.design_steps;
    let mut show = |env: &CodesignEnv, total_return: f64| match env.task_env() {
        Some(task_env) => {
            watch(EpisodeFrame::Control {
                env: task_env,
                progress: EpisodeProgress {
                    control_steps: watched,
                    total_return,
                },
            });
            watched += 1;
        }
        None => watch(EpisodeFrame::Design {
            canvas: env.design(),
            step: env.design_steps_done(),
            steps: design_steps,
        }),
    };
    show(&env, total); // a fixed body starts in the control stage
    loop {
        let mut batch = ObsBatch::new(policy.config());
        encode(&obs, obs_stats, config, &mut batch)?;
        let acted = policy.act(&batch, ActMode::Deterministic, &mut rng)?;
        let a: Vec<f64> = acted.actions[0].iter().map(|&x| f64::from(x)).collect();
        let s = env
            .step(&a)
            .map_err(|source| WorkerError::Env { task, source })?;
        total += s.reward;
        steps += 1;
        show(&env, total);
        if s.terminated || s.truncated {
            return Ok(EvalResult {
                task,
                total_return: total,
                steps,
                design: env.design().clone(),
                design_success: s.design_success,
            });
        }
        obs = s.obs;
    }
}
