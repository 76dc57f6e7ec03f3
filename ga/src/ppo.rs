//! The GA's inner PPO: one robot's controller trained from scratch as
//! Evolution Gym's `examples/ppo` (ikostrikov's `a2c_ppo_acktr`) does it,
//! on the flat observation of [`TaskEnv::observation`].

use crate::mlp::{standard_normal, Mlp};
use crate::GaError;
use candle_core::Tensor;
use preco_envs::{TaskEnv, TaskId};
pub use preco_policy::RunningMeanStd;
use preco_sim::Body;
use preco_streams::stream;
use rand::seq::SliceRandom;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Observations are clipped to ±10 after normalising (baselines' `VecNormalize`).
const OBS_CLIP: f64 = 10.0;

/// Stream ids of the GA (D29); chosen above the learner's
/// [`preco_streams::UPDATE_STREAM`] and every rollout id.
pub const INIT_STREAM: u64 = (3 << 32) | 1;
/// Action sampling of one robot's rollouts.
pub const ACTION_STREAM: u64 = (3 << 32) | 2;
/// Minibatch permutations of one robot's updates.
pub const SHUFFLE_STREAM: u64 = (3 << 32) | 3;

/// Inner PPO settings (`examples/ppo/arguments.py` with the documented
/// command line of `examples/ga/run.py`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Parallel environments (`--num-processes 4`).
    pub envs: usize,
    /// Steps per environment per iteration (`--num-steps 128`).
    pub steps: usize,
    /// Epochs per iteration (`--ppo-epoch 4`).
    pub epochs: usize,
    /// Minibatches per epoch (`--num-mini-batch 4`).
    pub minibatches: usize,
    /// Clip parameter of the ratio and of the value (`--clip-param 0.1`).
    pub clip: f64,
    /// Initial learning rate (`--lr 2.5e-4`).
    pub lr: f64,
    /// Updates over which the learning rate decays linearly to 0: the
    /// reference's `num_env_steps / num_steps / num_processes` = 1e7/128/4.
    pub lr_horizon: usize,
    /// Entropy coefficient (`--entropy-coef 0.01`).
    pub entropy_coef: f64,
    /// Value-loss coefficient (`--value-loss-coef 0.5`).
    pub value_coef: f64,
    /// Global gradient-norm clip (`--max-grad-norm 0.5`).
    pub max_grad_norm: f64,
    /// Discount (`--gamma 0.99`).
    pub gamma: f64,
    /// GAE λ (`--gae-lambda 0.95`).
    pub gae_lambda: f64,
    /// Adam ε (`--eps 1e-5`).
    pub adam_eps: f64,
    /// Hidden width of both towers.
    pub hidden: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            envs: 4,
            steps: 128,
            epochs: 4,
            minibatches: 4,
            clip: 0.1,
            lr: 2.5e-4,
            lr_horizon: 10_000_000 / 128 / 4,
            entropy_coef: 0.01,
            value_coef: 0.5,
            max_grad_norm: 0.5,
            gamma: 0.99,
            gae_lambda: 0.95,
            adam_eps: 1e-5,
            hidden: 64,
        }
    }
}

/// One robot's training budget.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InnerConfig {
    /// The task.
    pub task: String,
    /// PPO iterations (updates) per robot.
    pub iterations: usize,
    /// Evaluate after every `eval_interval`-th update (j % interval == 0)
    /// and after the last one.
    pub eval_interval: usize,
    /// Episode length limit; `None` = the task's own (Walker-v0: 500).
    pub episode_steps: Option<usize>,
    /// PPO settings.
    pub ppo: PpoConfig,
}

impl InnerConfig {
    /// Environment steps of one robot's training (evaluations excluded).
    pub fn steps_per_robot(&self) -> u64 {
        (self.iterations * self.ppo.envs * self.ppo.steps) as u64
    }

    /// Checks the settings, naming the bad one.
    pub fn validate(&self) -> Result<TaskId, GaError> {
        let task = TaskId::from_name(&self.task)?;
        let bad = |field: &'static str, value: String, why: &'static str| {
            Err(GaError::Config { field, value, why })
        };
        let p = &self.ppo;
        if self.iterations == 0 {
            return bad("inner_iterations", "0".into(), "must be at least 1");
        }
        if self.eval_interval == 0 {
            return bad("eval_interval", "0".into(), "must be at least 1");
        }
        if self.episode_steps == Some(0) {
            return bad("episode_steps", "0".into(), "must be at least 1");
        }
        if p.envs == 0 || p.steps == 0 {
            return bad(
                "ppo.envs",
                format!("{}x{}", p.envs, p.steps),
                "need ≥ 1 each",
            );
        }
        if p.minibatches == 0 || p.minibatches > p.envs * p.steps {
            return bad(
                "ppo.minibatches",
                p.minibatches.to_string(),
                "must be between 1 and envs·steps",
            );
        }
        Ok(task)
    }
}

/// An environment with the run's episode limit and auto-reset.
struct Env {
    env: TaskEnv,
    steps: usize,
    limit: usize,
}

impl Env {
    fn new(task: TaskId, body: &Body, limit: Option<usize>) -> Result<Env, GaError> {
        let env = TaskEnv::new(task, body.clone(), None)?;
        let limit = limit.unwrap_or(task.max_episode_steps());
        Ok(Env {
            env,
            steps: 0,
            limit,
        })
    }

    /// One step; the returned observation is the reset one after an end
    /// (the vectorised envs' auto-reset).
    fn step(&mut self, action: &[f64]) -> Result<(Vec<f64>, f64, bool), GaError> {
        let s = self.env.step(action)?;
        self.steps += 1;
        let done = s.terminated || s.truncated || self.steps >= self.limit;
        if done {
            self.steps = 0;
            Ok((self.env.reset(), s.reward, true))
        } else {
            Ok((s.obs, s.reward, false))
        }
    }
}

/// What training one robot gave.
#[derive(Clone, Debug)]
pub struct RobotTraining {
    /// Best deterministic evaluation return seen (`max_determ_avg_reward`).
    pub fitness: f64,
    /// Length of the evaluation episode that gave it.
    pub fitness_steps: usize,
    /// Update index after which it was seen.
    pub fitness_iteration: usize,
    /// Every evaluation: (update index, return).
    pub evaluations: Vec<(usize, f64)>,
    /// The controller at the best evaluation.
    pub params: Vec<Vec<f32>>,
    /// The observation statistics at the best evaluation.
    pub obs_rms: RunningMeanStd,
    /// Parameter shapes.
    pub shapes: Vec<Vec<usize>>,
}

/// One deterministic episode (mean actions, frozen statistics): its raw
/// return and length.
pub fn evaluate(
    net: &Mlp,
    obs_rms: &RunningMeanStd,
    task: TaskId,
    body: &Body,
    limit: Option<usize>,
) -> Result<(f64, usize), GaError> {
    evaluate_watched(net, obs_rms, task, body, limit, |_, _, _| {})
}

/// [`evaluate`], calling `watch` with the environment, the steps taken and
/// the return so far at the first state and after every step: to render
/// the episode, which it cannot change.
pub fn evaluate_watched(
    net: &Mlp,
    obs_rms: &RunningMeanStd,
    task: TaskId,
    body: &Body,
    limit: Option<usize>,
    mut watch: impl FnMut(&TaskEnv, usize, f64),
) -> Result<(f64, usize), GaError> {
    let mut env = TaskEnv::new(task, body.clone(), None)?;
    let limit = limit.unwrap_or(task.max_episode_steps());
    let mut obs = env.reset();
    let (mut total, mut steps) = (0.0, 0);
    watch(&env, steps, total);
    loop {
        let mut x = Vec::with_capacity(obs.len());
        obs_rms.normalize(&obs, OBS_CLIP, &mut x);
        let t = Mlp::tensor(x, 1, obs.len())?;
        let mean = net.forward(&t)?.mean.flatten_all()?.to_vec1::<f32>()?;
        let action: Vec<f64> = mean.iter().map(|&m| m as f64).collect();
        let s = env.step(&action)?;
        total += s.reward;
        steps += 1;
        watch(&env, steps, total);
        // [`Env::step`]'s end, without its reset.
        if s.terminated || s.truncated || steps >= limit {
            return Ok((total, steps));
        }
        obs = s.obs;
    }
}

/// Trains robot `robot` (its index in the run, which names its random
/// streams) on `body` from scratch and returns its fitness.
pub fn train_robot(
    cfg: &InnerConfig,
    body: &Body,
    seed: u64,
    robot: usize,
) -> Result<RobotTraining, GaError> {
    let task = cfg.validate()?;
    let p = &cfg.ppo;
    let span = tracing::info_span!("robot", task = %cfg.task, robot);
    let _enter = span.enter();
    let mut envs = (0..p.envs)
        .map(|_| Env::new(task, body, cfg.episode_steps))
        .collect::<Result<Vec<_>, _>>()?;
    let obs_dim = envs[0].env.observation_len();
    let act_dim = envs[0].env.n_actuators();
    let net = Mlp::new(
        obs_dim,
        act_dim,
        p.hidden,
        &mut stream(seed, robot, INIT_STREAM),
    );
    let shapes = net.shapes();
    let sizes: Vec<usize> = shapes.iter().map(|s| s.iter().product()).collect();
    let mut adam = preco_learner::Adam::new(&sizes, p.adam_eps);
    let mut params = net.params()?;
    let mut act_rng = stream(seed, robot, ACTION_STREAM);
    let mut shuffle_rng = stream(seed, robot, SHUFFLE_STREAM);

    let (e, t_len) = (p.envs, p.steps);
    let mut obs_rms = RunningMeanStd::new(obs_dim);
    let mut ret_rms = RunningMeanStd::new(1);
    let mut ret = vec![0.0f64; e];
    let raw: Vec<Vec<f64>> = envs.iter_mut().map(|v| v.env.reset()).collect();
    obs_rms.update(&raw.iter().map(Vec::as_slice).collect::<Vec<_>>());
    let mut cur = Vec::with_capacity(e * obs_dim);
    for o in &raw {
        obs_rms.normalize(o, OBS_CLIP, &mut cur);
    }
    let mut cur_mask = vec![1.0f32; e];

    let mut best: Option<RobotTraining> = None;
    let mut evaluations = Vec::new();
    for j in 0..cfg.iterations {
        let lr = p.lr * (1.0 - j as f64 / p.lr_horizon as f64).max(0.0);
        // Rollout: rows t·E + e.
        let n = t_len * e;
        let mut obs_buf = Vec::with_capacity((n + e) * obs_dim);
        let mut act_buf = Vec::with_capacity(n * act_dim);
        let mut logp_buf = Vec::with_capacity(n);
        let mut value_buf = Vec::with_capacity(n + e);
        let mut reward_buf = Vec::with_capacity(n);
        let mut mask_buf = Vec::with_capacity(n + e);
        mask_buf.extend_from_slice(&cur_mask);
        for _ in 0..t_len {
            let x = Mlp::tensor(cur.clone(), e, obs_dim)?;
            let out = net.forward(&x)?;
            let mean = out.mean.flatten_all()?.to_vec1::<f32>()?;
            let std: Vec<f32> = net.logstd().exp()?.to_vec1::<f32>()?;
            let actions: Vec<f32> = mean
                .iter()
                .enumerate()
                .map(|(i, &m)| m + std[i % act_dim] * standard_normal(&mut act_rng) as f32)
                .collect();
            let a = Mlp::tensor(actions.clone(), e, act_dim)?;
            let logp = net.log_prob(&a, &out.mean)?.to_vec1::<f32>()?;
            obs_buf.extend_from_slice(&cur);
            act_buf.extend_from_slice(&actions);
            logp_buf.extend_from_slice(&logp);
            value_buf.extend(out.value.to_vec1::<f32>()?);
            // The raw samples go to the task, which clips them to
            // [0.6, 1.6] (D7, D11), as the reference's PPO does.
            let results = envs
                .par_iter_mut()
                .enumerate()
                .map(|(k, env)| {
                    let act: Vec<f64> = actions[k * act_dim..(k + 1) * act_dim]
                        .iter()
                        .map(|&x| x as f64)
                        .collect();
                    env.step(&act)
                })
                .collect::<Result<Vec<_>, _>>()?;
            // VecNormalize.step_wait: returns, observation statistics,
            // return statistics, scaled rewards, then zero finished returns.
            for (k, (_, r, _)) in results.iter().enumerate() {
                ret[k] = ret[k] * p.gamma + r;
            }
            obs_rms.update(&results.iter().map(|r| r.0.as_slice()).collect::<Vec<_>>());
            let rets: Vec<[f64; 1]> = ret.iter().map(|&r| [r]).collect();
            ret_rms.update(&rets.iter().map(|r| r.as_slice()).collect::<Vec<_>>());
            cur.clear();
            for (k, (o, r, done)) in results.iter().enumerate() {
                obs_rms.normalize(o, OBS_CLIP, &mut cur);
                let scaled = (r / (ret_rms.var[0] + 1e-8).sqrt()).clamp(-10.0, 10.0);
                reward_buf.push(scaled as f32);
                cur_mask[k] = if *done { 0.0 } else { 1.0 };
                if *done {
                    ret[k] = 0.0;
                }
            }
            mask_buf.extend_from_slice(&cur_mask);
        }
        let last = net.forward(&Mlp::tensor(cur.clone(), e, obs_dim)?)?;
        value_buf.extend(last.value.to_vec1::<f32>()?);
        obs_buf.extend_from_slice(&cur);

        // GAE (use_proper_time_limits = False: a time limit is a terminal).
        let (g, lam) = (p.gamma as f32, p.gae_lambda as f32);
        let mut returns = vec![0f32; n];
        let mut gae = vec![0f32; e];
        for t in (0..t_len).rev() {
            for (k, gae) in gae.iter_mut().enumerate() {
                let i = t * e + k;
                let m1 = mask_buf[i + e];
                let delta = reward_buf[i] + g * value_buf[i + e] * m1 - value_buf[i];
                *gae = delta + g * lam * m1 * *gae;
                returns[i] = *gae + value_buf[i];
            }
        }
        let mut adv: Vec<f32> = (0..n).map(|i| returns[i] - value_buf[i]).collect();
        let mean = adv.iter().sum::<f32>() / n as f32;
        let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (n as f32 - 1.0).max(1.0);
        let sd = var.sqrt();
        for a in &mut adv {
            *a = (*a - mean) / (sd + 1e-5);
        }

        // Update.
        let mb = n / p.minibatches;
        let mut order: Vec<usize> = (0..n).collect();
        for _ in 0..p.epochs {
            order.shuffle(&mut shuffle_rng);
            for b in 0..p.minibatches {
                let idx = &order[b * mb..(b + 1) * mb];
                let gather = |src: &[f32], w: usize| -> Vec<f32> {
                    idx.iter()
                        .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                        .collect()
                };
                let o = Mlp::tensor(gather(&obs_buf, obs_dim), mb, obs_dim)?;
                let a = Mlp::tensor(gather(&act_buf, act_dim), mb, act_dim)?;
                let old_logp = Tensor::from_vec(gather(&logp_buf, 1), mb, o.device())?;
                let old_v = Tensor::from_vec(gather(&value_buf, 1), mb, o.device())?;
                let r = Tensor::from_vec(gather(&returns, 1), mb, o.device())?;
                let ad = Tensor::from_vec(gather(&adv, 1), mb, o.device())?;
                let out = net.forward(&o)?;
                let logp = net.log_prob(&a, &out.mean)?;
                let ratio = (logp - old_logp)?.exp()?;
                let surr1 = (&ratio * &ad)?;
                let surr2 = (ratio.clamp(1.0 - p.clip, 1.0 + p.clip)? * &ad)?;
                let action_loss = surr1.minimum(&surr2)?.mean_all()?.neg()?;
                let v_clip = (&old_v + (&out.value - &old_v)?.clamp(-p.clip, p.clip)?)?;
                let vl = (&out.value - &r)?.sqr()?;
                let vlc = (v_clip - &r)?.sqr()?;
                let value_loss = (vl.maximum(&vlc)?.mean_all()? * 0.5)?;
                let entropy = net.entropy()?;
                let loss = ((value_loss * p.value_coef)? + action_loss)?
                    .sub(&(entropy * p.entropy_coef)?)?;
                let grads = loss.backward()?;
                let mut flat = Vec::with_capacity(net.vars().len());
                for (v, &size) in net.vars().iter().zip(&sizes) {
                    flat.push(match grads.get(v.as_tensor()) {
                        Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                        None => vec![0.0; size],
                    });
                }
                // clip_grad_norm_: one norm over all parameters.
                let norm = flat
                    .iter()
                    .flatten()
                    .map(|&x| (x as f64).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let coef = p.max_grad_norm / (norm + 1e-6);
                if coef < 1.0 {
                    for x in flat.iter_mut().flatten() {
                        *x = (*x as f64 * coef) as f32;
                    }
                }
                adam.update(&mut params, &flat, lr);
                net.set_params(&params)?;
            }
        }

        if j % cfg.eval_interval == 0 || j + 1 == cfg.iterations {
            let (r, steps) = evaluate(&net, &obs_rms, task, body, cfg.episode_steps)?;
            evaluations.push((j, r));
            tracing::debug!(iteration = j, eval = r, steps, "robot evaluation");
            if best.as_ref().is_none_or(|b| r > b.fitness) {
                best = Some(RobotTraining {
                    fitness: r,
                    fitness_steps: steps,
                    fitness_iteration: j,
                    evaluations: Vec::new(),
                    params: params.clone(),
                    obs_rms: obs_rms.clone(),
                    shapes: shapes.clone(),
                });
            }
        }
    }
    let mut best = best.expect("the last iteration always evaluates");
    best.evaluations = evaluations;
    Ok(best)
}

/// A uniform index in `0..n` (the GA's `random.sample(range(n), 1)`).
pub fn pick(rng: &mut impl Rng, n: usize) -> usize {
    rng.gen_range(0..n)
}
