//! PPO exactly as the reference co-design code does it
//! (`modular-codesign.md` §3.3–3.5): GAE with time-limit masks, advantages
//! normalised over the whole iteration, 8 epochs × 8 minibatches, the clipped
//! surrogate and clipped value loss, entropy bonus, global-norm clipping, Adam.
//! One named, non-default deviation: per-cell PPO ratios for design and/or
//! control steps ([`ActionRatio`], decisions D20).

use crate::adam::{clip_grad_norm, Adam};
use crate::episodes::OpenEpisodes;
use crate::held::{HeldDesignRows, UpdateRows};
use crate::LearnerError;
use candle_core::{Tensor, Var};
use preco_policy::store::TensorFile;
use preco_policy::trajectory::TrajectoryBatch;
use preco_policy::{EmptyFloor, ObsBatch, Policy, PolicyInput};
use rand::seq::SliceRandom;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// PPO hyperparameters (defaults: the reference code and PreCo Table 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Surrogate clip ε (also the value clip, unless `value_clip` says
    /// otherwise).
    pub clip: f64,
    /// Value-loss coefficient (multiplies a loss that already has ½).
    pub value_coef: f64,
    /// Entropy coefficient.
    pub entropy_coef: f64,
    /// Initial learning rate.
    pub lr: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// Global gradient-norm bound.
    pub max_grad_norm: f64,
    /// Passes over each iteration's data.
    pub epochs: usize,
    /// Minibatches per epoch (a count, not a size; the remainder is dropped).
    pub minibatches: usize,
    /// Rows per chunk of a minibatch: chunks run forward/backward in
    /// parallel and small chunks stay in cache (decisions D18). A fixed size,
    /// so results do not depend on the thread count.
    #[serde(default = "default_chunk_rows")]
    pub chunk_rows: usize,
    /// How a design step's PPO ratio is formed: the reference's joint
    /// probability of the whole body ([`ActionRatio::Joint`], the default),
    /// or one ratio per cell (our named option, decisions D20).
    #[serde(default)]
    pub design_ratio: ActionRatio,
    /// How a control step's PPO ratio is formed: the joint density of all
    /// actuators (the reference, default) or one ratio per actuator (D20).
    #[serde(default)]
    pub control_ratio: ActionRatio,
    /// Weight of a design row's surrogate and entropy terms against a
    /// control row's (1, the reference: every row counts the same). An
    /// iteration holds one design row per episode against hundreds of
    /// control rows, so the body distribution barely moves at 1 (D33).
    #[serde(default = "default_design_weight")]
    pub design_weight: f64,
    /// The iterations `design_weight` holds for; from this iteration on a
    /// design row counts as much as a control row again (None: for the
    /// whole run, the default, as D33 has it). A named option: on Walker-v0
    /// holding 32 for 60 iterations did no better than holding it
    /// throughout (D36).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_weight_iterations: Option<usize>,
    /// The entropy coefficient of design rows (None: `entropy_coef`, as the
    /// reference has it). A named option (D38): on Walker-v0, 3–5× the shared
    /// coefficient raised the design entropy's late floor, not its early
    /// fall, and did not learn faster.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_entropy_coef: Option<f64>,
    /// How far a value may move from the rollout's before its loss is
    /// clipped ([`ValueClip::Surrogate`], the reference: the surrogate's ε).
    /// A named option (D39).
    #[serde(default, skip_serializing_if = "ValueClip::is_surrogate")]
    pub value_clip: ValueClip,
    /// A factor on the learning rate of the parameters only design rows
    /// train: the design head, and PreCo-Sep's design encoder (None: 1, the
    /// reference's one parameter group). A named option (D43): Adam's step
    /// hardly depends on a gradient's scale, so this, not `design_weight`,
    /// sets how fast the design head moves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_lr_scale: Option<f64>,
    /// Iterations whose design rows make one design update (None: every
    /// iteration's design rows train with its control rows, the reference).
    /// With K, the learner holds the design rows of K − 1 updates, which
    /// train only the value (design weight 0) in their own update, and the
    /// K-th update trains the design on all of them at its design weight: a
    /// body-distribution step on K times as many bodies, while control still
    /// updates every iteration. A named option (D46).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_batch_iterations: Option<usize>,
    /// What a design row's advantage is measured against
    /// ([`DesignBaseline::Critic`], the reference: the critic's value of the
    /// design state, normalised with every other row). A named option (D47).
    #[serde(default, skip_serializing_if = "DesignBaseline::is_critic")]
    pub design_baseline: DesignBaseline,
    /// Episodes each sampled body lives (None: 1, the reference). With N,
    /// the actors start the N − 1 episodes after a valid design with the same
    /// body (`CodesignConfig::body_episodes`), and its design row, following
    /// its column as `design_baseline = episode` does, trains when the last
    /// of them ends, judged by that episode's return: the body is scored by
    /// what the controller made of it after N − 1 episodes on it. Needs
    /// `design_baseline = episode`. A named option (D55).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body_episodes: Option<usize>,
    /// A floor on each cell's probability of the empty material, falling
    /// to 0 over the run's first iterations (None: no floor, the
    /// reference). The actors sample designs from the floored distribution
    /// (`WorkerConfig::empty_floor`) and the update's ratios and entropy
    /// read the floor of the iteration it trains. A named option (D60).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub empty_floor: Option<EmptyFloor>,
}

/// The baseline of design rows' advantages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DesignBaseline {
    /// The reference: `R − V(design state)`, normalised over the whole
    /// iteration with the control rows.
    #[default]
    Critic,
    /// The update's bodies are a population: each design row's `R − V` is
    /// taken against their mean and scaled by their std, so the design step
    /// favours a body only for doing better than the others sampled with
    /// it. The critic's error at the design state, common to every body of
    /// an iteration, no longer pushes the body distribution (D47).
    Population,
    /// A body is judged by its whole episode: a design row's advantage is
    /// the undiscounted sum of the rewards its episode earned (the
    /// evaluation's measure, where GAE's γλ weighs the first few dozen
    /// steps), normalised among the design rows whose episodes ended in the
    /// same update. A design row waits, untrained, for the update in which
    /// its episode ends (D51).
    Episode,
}

impl DesignBaseline {
    /// True for the reference's setting (serde skips it, so configs written
    /// before D47 read and write the same bytes).
    pub fn is_critic(&self) -> bool {
        *self == DesignBaseline::Critic
    }

    /// The setting's name in configs, job specs and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            DesignBaseline::Critic => "critic",
            DesignBaseline::Population => "population",
            DesignBaseline::Episode => "episode",
        }
    }
}

impl std::fmt::Display for DesignBaseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DesignBaseline {
    type Err = String;

    /// `critic`, `population` or `episode`; the CLI and the wire read the
    /// same words.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "critic" => Ok(DesignBaseline::Critic),
            "population" => Ok(DesignBaseline::Population),
            "episode" => Ok(DesignBaseline::Episode),
            _ => Err(format!(
                "{s:?} is not a design baseline (critic, population, episode)"
            )),
        }
    }
}

/// The clipped value loss's range (PPO2's
/// `½·max((V − R)², (V_old + clamp(V − V_old, ±c) − R)²)`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ValueClip {
    /// c = the surrogate's clip ε (the reference: one clip parameter).
    #[default]
    Surrogate,
    /// A range of its own.
    Range(f64),
    /// No clip: `½·(V − R)²`.
    Off,
}

impl ValueClip {
    /// True for the reference's setting (serde skips it, so configs written
    /// before D39 read and write the same bytes).
    pub fn is_surrogate(&self) -> bool {
        *self == ValueClip::Surrogate
    }

    /// The range values are clipped to, given the surrogate's clip ε
    /// (`None`: not clipped).
    pub fn range(self, surrogate_clip: f64) -> Option<f64> {
        match self {
            ValueClip::Surrogate => Some(surrogate_clip),
            ValueClip::Range(c) => Some(c),
            ValueClip::Off => None,
        }
    }

    /// Whether `c` may be a range: finite and above 0.
    fn valid_range(c: f64) -> bool {
        c.is_finite() && c > 0.0
    }
}

impl std::fmt::Display for ValueClip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ValueClip::Surrogate => f.write_str("surrogate"),
            ValueClip::Range(c) => write!(f, "{c}"),
            ValueClip::Off => f.write_str("off"),
        }
    }
}

impl std::str::FromStr for ValueClip {
    type Err = String;

    /// `surrogate`, `off`, or a positive number; the CLI and the wire read
    /// the same words.
    fn from_str(s: &str) -> Result<Self, String> {
        let why = || format!("{s:?} is not a value clip (surrogate, off, or a number > 0)");
        match s {
            "surrogate" => Ok(ValueClip::Surrogate),
            "off" => Ok(ValueClip::Off),
            _ => match s.parse::<f64>() {
                Ok(c) if ValueClip::valid_range(c) => Ok(ValueClip::Range(c)),
                _ => Err(why()),
            },
        }
    }
}

/// The PPO ratio of a step whose action has one component per cell (a
/// material at a design step, an actuation at a control step).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionRatio {
    /// One ratio of the joint probability over all cells, clipped once
    /// (the reference code).
    #[default]
    Joint,
    /// One ratio per cell, each clipped, the surrogates summed: the same
    /// gradient at ratio 1, but the trust region bounds each cell's change
    /// rather than the whole body's (each voxel an agent with shared
    /// weights, as in multi-agent PPO), about 1.1^N times looser.
    PerCell,
}

fn default_chunk_rows() -> usize {
    64
}

fn default_design_weight() -> f64 {
    1.0
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.1,
            value_coef: 0.5,
            entropy_coef: 0.01,
            lr: 2.5e-4,
            adam_eps: 1e-5,
            max_grad_norm: 0.5,
            epochs: 8,
            minibatches: 8,
            chunk_rows: default_chunk_rows(),
            design_ratio: ActionRatio::Joint,
            control_ratio: ActionRatio::Joint,
            design_weight: default_design_weight(),
            design_weight_iterations: None,
            design_entropy_coef: None,
            value_clip: ValueClip::Surrogate,
            design_lr_scale: None,
            design_batch_iterations: None,
            design_baseline: DesignBaseline::Critic,
            body_episodes: None,
            empty_floor: None,
        }
    }
}

impl PpoConfig {
    /// The weight of a design row at iteration `j` (decisions D33, D36):
    /// `design_weight` for the first `design_weight_iterations`, then 1.
    pub fn design_weight_at(&self, j: usize) -> f64 {
        match self.design_weight_iterations {
            Some(n) if j >= n => 1.0,
            _ => self.design_weight,
        }
    }

    /// Checks every setting: counts at least 1, rates, clips and
    /// coefficients finite and in range; the error names the field and the
    /// value. (0 epochs or minibatches would do no update while the version
    /// still counts up; a NaN rate would poison the weights.)
    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |field: &str, value: String, why: &str| {
            Err(LearnerError::Config(format!(
                "ppo.{field} = {value}: {why}"
            )))
        };
        for (field, v) in [
            ("epochs", self.epochs),
            ("minibatches", self.minibatches),
            ("chunk_rows", self.chunk_rows),
            (
                "design_batch_iterations",
                self.design_batch_iterations.unwrap_or(1),
            ),
            ("body_episodes", self.body_episodes.unwrap_or(1)),
        ] {
            if v == 0 {
                return bad(field, v.to_string(), "must be at least 1");
            }
        }
        for (field, v) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return bad(field, v.to_string(), "must be in [0, 1]");
            }
        }
        for (field, v) in [
            ("lr", self.lr),
            ("clip", self.clip),
            ("adam_eps", self.adam_eps),
            ("max_grad_norm", self.max_grad_norm),
            ("design_lr_scale", self.design_lr_scale.unwrap_or(1.0)),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, v.to_string(), "must be a positive number");
            }
        }
        for (field, v) in [
            ("value_coef", self.value_coef),
            ("entropy_coef", self.entropy_coef),
            ("design_weight", self.design_weight),
            (
                "design_entropy_coef",
                self.design_entropy_coef.unwrap_or(0.0),
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, v.to_string(), "must be a number ≥ 0");
            }
        }
        if let (DesignBaseline::Episode, Some(k)) =
            (self.design_baseline, self.design_batch_iterations)
        {
            // A design row trains in the update its episode ends in (D51),
            // not in a batch of K updates (D46).
            return bad(
                "design_batch_iterations",
                k.to_string(),
                "does not combine with design_baseline = episode",
            );
        }
        if let Some(n) = self.body_episodes {
            // Only a followed episode knows when the body's last one ended.
            if n > 1 && self.design_baseline != DesignBaseline::Episode {
                return bad(
                    "body_episodes",
                    n.to_string(),
                    "needs design_baseline = episode",
                );
            }
        }
        if let Some(floor) = &self.empty_floor {
            floor.validate().map_err(|e| {
                LearnerError::Config(format!("ppo.{} = {}: {}", e.field, e.value, e.requirement))
            })?;
        }
        if let ValueClip::Range(c) = self.value_clip {
            if !ValueClip::valid_range(c) {
                return bad(
                    "value_clip",
                    c.to_string(),
                    "must be a positive number (or surrogate, off)",
                );
            }
        }
        Ok(())
    }
}

/// Count, mean and unbiased std of `values` (std 0 for fewer than two).
fn mean_and_std(values: impl Iterator<Item = f64> + Clone) -> (usize, f64, f64) {
    let n = values.clone().count();
    if n == 0 {
        return (0, 0.0, 0.0);
    }
    let mean = values.clone().sum::<f64>() / n as f64;
    let var = values.map(|a| (a - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64;
    (n, mean, var.sqrt())
}

/// The values of the design rows among `values`.
fn design_values<'a>(
    values: &'a [f64],
    design: &'a [bool],
) -> impl Iterator<Item = f64> + Clone + 'a {
    values
        .iter()
        .zip(design)
        .filter(|(_, &d)| d)
        .map(|(&a, _)| a)
}

/// D47's population baseline: the design rows' advantages (`raw`, `R − V`)
/// normalised among themselves, written into `adv` over their jointly
/// normalised values; control rows keep theirs. Fewer than two design rows
/// have no population to compare with: their advantage is 0.
pub fn population_design_advantages(raw: &[f64], design: &[bool], adv: &mut [f32]) {
    let (n, mean, std) = mean_and_std(design_values(raw, design));
    for ((a, &r), &d) in adv.iter_mut().zip(raw).zip(design) {
        if d {
            *a = if n < 2 {
                0.0
            } else {
                ((r - mean) / (std + 1e-5)) as f32
            };
        }
    }
}

/// Returns `R_t` of one trajectory batch (per environment column, backwards):
/// `δ = (r + γ·V' ·mask − V)·timeout`, `gae = δ + γλ·mask·gae`, `R = gae + V`.
pub fn compute_returns(t: &TrajectoryBatch, gamma: f64, lambda: f64) -> Vec<f32> {
    let e = t.n_envs;
    let mut returns = vec![0.0f32; t.len()];
    for env in 0..e {
        let mut gae = 0.0f64;
        let mut next_value = f64::from(t.last_values[env]);
        for step in (0..t.horizon).rev() {
            let i = step * e + env;
            let (r, v) = (f64::from(t.rewards[i]), f64::from(t.values[i]));
            let (mask, timeout) = (f64::from(t.masks[i]), f64::from(t.timeouts[i]));
            let delta = (r + gamma * next_value * mask - v) * timeout;
            gae = delta + gamma * lambda * mask * gae;
            returns[i] = (gae + v) as f32;
            next_value = v;
        }
    }
    returns
}

/// Loss terms of one minibatch (means over its rows).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LossStats {
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Clipped value loss (with its ½).
    pub value_loss: f64,
    /// Mean entropy.
    pub entropy: f64,
    /// Total loss.
    pub loss: f64,
    /// Mean of (ratio − 1) − ln ratio, an estimate of KL(old‖new).
    pub approx_kl: f64,
    /// Share of rows whose joint ratio is outside the clip range.
    pub clip_fraction: f64,
    /// With a per-cell ratio: share of the live cells' ratios outside the
    /// clip range (NaN with joint ratios only).
    pub cell_clip_fraction: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Live cells under a per-cell ratio, and how many of their ratios were
    /// clipped: the counts behind `cell_clip_fraction`, summed (not
    /// averaged) over chunks and minibatches, so rows without per-cell
    /// steps (a chunk of control rows when only design is per cell) weigh
    /// nothing instead of making the mean NaN.
    #[serde(skip)]
    pub cells_live: f64,
    /// See `cells_live`.
    #[serde(skip)]
    pub cells_clipped: f64,
}

impl LossStats {
    /// Adds `w` × `other`'s averaged terms (every loss term, `approx_kl`,
    /// `clip_fraction`, `grad_norm`) to these, and `other`'s cell counts as
    /// they are: how chunks make a minibatch (`w` the chunk's share of its
    /// rows) and minibatches an update (`w` = 1) before [`LossStats::mean_of`].
    pub fn add_weighted(&mut self, other: &LossStats, w: f64) {
        self.for_each_averaged(other, |sum, x| *sum += w * x);
        self.cells_live += other.cells_live;
        self.cells_clipped += other.cells_clipped;
    }

    /// Divides the averaged terms summed over `n` minibatches by `n`, and
    /// sets `cell_clip_fraction` from the summed counts (NaN without live
    /// cells).
    pub fn mean_of(&mut self, n: f64) {
        let copy = *self;
        self.for_each_averaged(&copy, |sum, _| *sum /= n);
        self.cell_clip_fraction = if self.cells_live > 0.0 {
            self.cells_clipped / self.cells_live
        } else {
            f64::NAN
        };
    }

    /// `f(self.term, other.term)` for each averaged term: the one list of them.
    fn for_each_averaged(&mut self, other: &LossStats, mut f: impl FnMut(&mut f64, f64)) {
        f(&mut self.policy_loss, other.policy_loss);
        f(&mut self.value_loss, other.value_loss);
        f(&mut self.entropy, other.entropy);
        f(&mut self.loss, other.loss);
        f(&mut self.approx_kl, other.approx_kl);
        f(&mut self.clip_fraction, other.clip_fraction);
        f(&mut self.grad_norm, other.grad_norm);
    }
}

/// The per-row targets of one minibatch, in [`PolicyInput`] order.
#[derive(Clone, Debug)]
pub struct Targets {
    /// Stored actions, N per row.
    pub actions: Vec<f32>,
    /// Log-probabilities under the acting policy.
    pub old_log_probs: Vec<f32>,
    /// Values under the acting policy.
    pub old_values: Vec<f32>,
    /// GAE returns.
    pub returns: Vec<f32>,
    /// Normalised advantages.
    pub advantages: Vec<f32>,
    /// Per-cell log-probabilities of the design rows under the acting policy
    /// (`n_design × N`, row-major); needed by a per-cell design ratio only.
    pub old_design_cell_log_probs: Option<Vec<f32>>,
    /// The same for the control rows (`n_control × N`, 0 at non-actuators);
    /// needed by a per-cell control ratio only.
    pub old_control_cell_log_probs: Option<Vec<f32>>,
}

/// Σ_k min(r_k·A, clip(r_k)·A) − (N − 1)·A per row, with `r_k` the cell
/// ratios: equal to the joint surrogate at ratio 1. Cells whose log-probs
/// are 0 in both (non-actuators) have ratio 1 and cancel. Also returns how
/// many of the live cells' ratios are outside the clip range, and how many
/// live cells there are.
fn per_cell_surrogate(
    cells: &Tensor,
    old: Option<&Vec<f32>>,
    adv: &Tensor,
    clip: f64,
) -> Result<(Tensor, usize, usize), LearnerError> {
    let (m, n) = cells.dims2()?;
    let old = old.ok_or_else(|| {
        LearnerError::Trajectory(
            "per-cell ratio without the acting policy's per-cell log-probabilities".into(),
        )
    })?;
    if old.len() < m * n {
        return Err(LearnerError::Trajectory(format!(
            "{} per-cell log-probabilities for {m} rows of {n} cells",
            old.len()
        )));
    }
    let old_t = Tensor::from_slice(&old[..m * n], (m, n), cells.device())?;
    let ratio = (cells - old_t)?.exp()?;
    let a = adv.unsqueeze(1)?;
    let s1 = ratio.broadcast_mul(&a)?;
    let s2 = ratio.clamp(1.0 - clip, 1.0 + clip)?.broadcast_mul(&a)?;
    let surrogate = (s1.minimum(&s2)?.sum(1)? - (adv * (n as f64 - 1.0))?)?;
    // Live cells: those with a probability (non-actuators are 0 in both).
    let new: Vec<f32> = cells.flatten_all()?.to_vec1()?;
    let (mut clipped, mut live) = (0usize, 0usize);
    for (&x, &o) in new.iter().zip(&old[..m * n]) {
        if x != 0.0 || o != 0.0 {
            live += 1;
            clipped += usize::from((f64::from(x - o).exp() - 1.0).abs() > clip);
        }
    }
    Ok((surrogate, clipped, live))
}

/// The PPO loss of one minibatch as a scalar tensor (graph recorded) and its
/// statistics.
pub fn ppo_loss(
    policy: &Policy,
    cfg: &PpoConfig,
    input: &PolicyInput,
    t: &Targets,
) -> Result<(Tensor, LossStats), LearnerError> {
    ppo_loss_floored(policy, cfg, input, t, 0.0)
}

/// [`ppo_loss`] with the design distribution under the empty-material
/// floor `empty_floor` (decisions D60; 0: none).
pub fn ppo_loss_floored(
    policy: &Policy,
    cfg: &PpoConfig,
    input: &PolicyInput,
    t: &Targets,
    empty_floor: f64,
) -> Result<(Tensor, LossStats), LearnerError> {
    let dev = policy.device();
    let b = input.len();
    let ev = policy.evaluate_floored(input, &t.actions, empty_floor)?;
    let old_lp = Tensor::from_slice(&t.old_log_probs, b, dev)?;
    let old_v = Tensor::from_slice(&t.old_values, b, dev)?;
    let ret = Tensor::from_slice(&t.returns, b, dev)?;
    let adv = Tensor::from_slice(&t.advantages, b, dev)?;
    let log_ratio = (&ev.log_probs - &old_lp)?;
    let ratio = log_ratio.exp()?;
    let surr1 = (&ratio * &adv)?;
    let surr2 = (ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)? * &adv)?;
    let surrogate = surr1.minimum(&surr2)?;
    // Rows 0..nd are design steps, the rest control steps.
    let nd = input.n_design;
    let mut parts = Vec::new();
    let (mut cells_clipped, mut cells_live) = (0usize, 0usize);
    let mut per_cell = |cells: &Tensor, old: Option<&Vec<f32>>, adv: &Tensor| {
        let (s, c, l) = per_cell_surrogate(cells, old, adv, cfg.clip)?;
        cells_clipped += c;
        cells_live += l;
        Ok::<Tensor, LearnerError>(s)
    };
    if nd > 0 {
        parts.push(match (cfg.design_ratio, &ev.design_cell_log_probs) {
            (ActionRatio::PerCell, Some(cells)) => per_cell(
                cells,
                t.old_design_cell_log_probs.as_ref(),
                &adv.narrow(0, 0, nd)?,
            )?,
            _ => surrogate.narrow(0, 0, nd)?,
        });
    }
    if b > nd {
        parts.push(match (cfg.control_ratio, &ev.control_cell_log_probs) {
            (ActionRatio::PerCell, Some(cells)) => per_cell(
                cells,
                t.old_control_cell_log_probs.as_ref(),
                &adv.narrow(0, nd, b - nd)?,
            )?,
            _ => surrogate.narrow(0, nd, b - nd)?,
        });
    }
    let surrogate = match (cfg.design_ratio, cfg.control_ratio) {
        (ActionRatio::Joint, ActionRatio::Joint) => surrogate,
        _ => Tensor::cat(&parts, 0)?,
    };
    // Design rows weighted against control rows (D33); at weight 1 the
    // reference's plain means, untouched.
    let row_weights = (cfg.design_weight != 1.0 && nd > 0)
        .then(|| {
            let w: Vec<f32> = (0..b)
                .map(|i| {
                    if i < nd {
                        cfg.design_weight as f32
                    } else {
                        1.0
                    }
                })
                .collect();
            Tensor::from_slice(&w, b, dev)
        })
        .transpose()?;
    let weighted_mean = |x: &Tensor| match &row_weights {
        Some(w) => (x * w)?.mean_all(),
        None => x.mean_all(),
    };
    let policy_loss = weighted_mean(&surrogate)?.neg()?;
    let v = &ev.values;
    let value_loss = match cfg.value_clip.range(cfg.clip) {
        Some(c) => {
            let v_clip = (&old_v + (v - &old_v)?.clamp(-c, c)?)?;
            let l1 = (v - &ret)?.sqr()?;
            let l2 = (v_clip - &ret)?.sqr()?;
            (l1.maximum(&l2)?.mean_all()? * 0.5)?
        }
        // D39: the plain squared error.
        None => ((v - &ret)?.sqr()?.mean_all()? * 0.5)?,
    };
    let entropy = ev.entropy.mean_all()?;
    let entropy_bonus = match cfg.design_entropy_coef.filter(|_| nd > 0) {
        // The reference's one coefficient: the bonus as the surrogate weighs
        // rows, times the coefficient (bit for bit the code before D38).
        None => {
            (match &row_weights {
                Some(_) => weighted_mean(&ev.entropy)?,
                None => entropy.clone(),
            } * cfg.entropy_coef)?
        }
        // D38: each row's coefficient in the mean, a design row's times its
        // weight.
        Some(design_coef) => {
            let coef: Vec<f32> = (0..b)
                .map(|i| {
                    if i < nd {
                        (design_coef * cfg.design_weight) as f32
                    } else {
                        cfg.entropy_coef as f32
                    }
                })
                .collect();
            (&ev.entropy * Tensor::from_slice(&coef, b, dev)?)?.mean_all()?
        }
    };
    let loss = (((&value_loss * cfg.value_coef)? + &policy_loss)? - &entropy_bonus)?;
    let lr: Vec<f32> = log_ratio.to_vec1()?;
    let approx_kl = lr
        .iter()
        .map(|&x| f64::from(x).exp_m1() - f64::from(x))
        .sum::<f64>()
        / b as f64;
    let clipped = lr
        .iter()
        .filter(|&&x| (f64::from(x).exp() - 1.0).abs() > cfg.clip)
        .count();
    let stats = LossStats {
        policy_loss: f64::from(policy_loss.to_scalar::<f32>()?),
        value_loss: f64::from(value_loss.to_scalar::<f32>()?),
        entropy: f64::from(entropy.to_scalar::<f32>()?),
        loss: f64::from(loss.to_scalar::<f32>()?),
        approx_kl,
        clip_fraction: clipped as f64 / b as f64,
        cell_clip_fraction: if cells_live == 0 {
            f64::NAN
        } else {
            cells_clipped as f64 / cells_live as f64
        },
        grad_norm: 0.0,
        cells_live: cells_live as f64,
        cells_clipped: cells_clipped as f64,
    };
    Ok((loss, stats))
}

/// Gradients of `loss` for every parameter (zeros where it does not depend
/// on one), as flat vectors in the policy's parameter order.
pub fn gradients(loss: &Tensor, vars: &[Var]) -> Result<Vec<Vec<f32>>, LearnerError> {
    let grads = loss.backward()?;
    vars.iter()
        .map(|v| match grads.get(v.as_tensor()) {
            Some(g) => Ok(g.flatten_all()?.to_vec1::<f32>()?),
            None => Ok(vec![0.0; v.elem_count()]),
        })
        .collect()
}

/// What one PPO update did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Transitions used.
    pub samples: usize,
    /// Design transitions among them.
    pub design_samples: usize,
    /// Gradient steps taken.
    pub gradient_steps: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Mean of each loss term over all minibatches.
    pub mean: LossStats,
    /// Loss of the first minibatch of the first epoch (before any step).
    pub first_loss: f64,
    /// Loss of the last minibatch of the last epoch.
    pub last_loss: f64,
    /// Loss of that first minibatch again, after all gradient steps: below
    /// `first_loss` when the update fitted its data.
    pub first_loss_after: f64,
    /// Mean value estimate and return, for explained-variance style checks.
    pub mean_return: f64,
    /// Mean entropy of the design distribution (summed over cells) at the
    /// design rows, before the update; NaN without design rows. It shows how
    /// far the body distribution has narrowed.
    pub design_entropy: f64,
}

/// The PPO learner: a policy, its optimiser and the version counter.
#[derive(Debug)]
pub struct Learner {
    /// The policy being trained.
    pub policy: Policy,
    /// Its optimiser.
    pub adam: Adam,
    /// Hyperparameters.
    pub config: PpoConfig,
    /// Number of updates applied; trajectories carry the version that acted.
    pub version: u64,
    /// Design rows waiting for their design batch (D46; empty without
    /// `design_batch_iterations`).
    pub held_design: HeldDesignRows,
    /// Design rows whose episodes have not ended (D51; empty unless
    /// `design_baseline` is `episode`).
    pub open_episodes: OpenEpisodes,
}

impl Learner {
    /// A learner with fresh optimiser state.
    pub fn new(policy: Policy, config: PpoConfig) -> Learner {
        let sizes: Vec<usize> = policy.vars().iter().map(|v| v.elem_count()).collect();
        let adam = Adam::new(&sizes, config.adam_eps);
        let held_design = HeldDesignRows::new(policy.config());
        let open_episodes = OpenEpisodes::new(policy.config());
        Learner {
            policy,
            adam,
            config,
            version: 0,
            held_design,
            open_episodes,
        }
    }

    /// One PPO update on the trajectories of one iteration (any number of
    /// tasks), at learning rate `lr`; `rng` draws the minibatch permutations.
    /// Design rows count the config's `design_weight`.
    pub fn update<R: Rng>(
        &mut self,
        batches: &[TrajectoryBatch],
        lr: f64,
        rng: &mut R,
    ) -> Result<UpdateStats, LearnerError> {
        let w = self.config.design_weight;
        // A run from scratch is at iteration `version`.
        let floor = EmptyFloor::of(self.config.empty_floor.as_ref(), self.version as usize);
        self.update_weighted(batches, lr, w, floor, rng)
    }

    /// [`Learner::update`] with design rows weighted `design_weight` (this
    /// iteration's value of the config's schedule,
    /// [`PpoConfig::design_weight_at`]; decisions D36). With
    /// `design_batch_iterations` (D46) the design rows are held until their
    /// batch is full, and weigh 0 in the updates that hold them. With
    /// `design_baseline = episode` (D51) a design row waits, untrained, for
    /// the update in which its episode ends. `empty_floor` is this
    /// iteration's floor on the empty material (D60,
    /// [`EmptyFloor::at`]; 0: none), under which its designs were sampled.
    pub fn update_weighted<R: Rng>(
        &mut self,
        batches: &[TrajectoryBatch],
        lr: f64,
        design_weight: f64,
        empty_floor: f64,
        rng: &mut R,
    ) -> Result<UpdateStats, LearnerError> {
        // D46: this update either holds its design rows (they weigh 0 here)
        // or trains the design on them and every held one.
        let design_update = self
            .config
            .design_batch_iterations
            .is_none_or(|k| self.held_design.iterations + 1 >= k);
        let cfg = PpoConfig {
            design_weight: if design_update { design_weight } else { 0.0 },
            ..self.config.clone()
        };
        cfg.validate()?;
        let mut rows = UpdateRows::new(self.policy.config());
        for t in batches {
            t.validate().map_err(LearnerError::Trajectory)?;
            if t.policy_version != self.version {
                tracing::debug!(
                    task = %t.task,
                    acted = t.policy_version,
                    current = self.version,
                    "off-policy trajectory (stale version)"
                );
            }
            rows.obs.extend(&t.obs)?;
            rows.stale.extend(std::iter::repeat_n(
                t.policy_version != self.version,
                t.len(),
            ));
            rows.actions.extend_from_slice(&t.actions);
            rows.old_lp.extend_from_slice(&t.log_probs);
            rows.old_v.extend_from_slice(&t.values);
            rows.returns
                .extend(compute_returns(t, cfg.gamma, cfg.gae_lambda));
        }
        if cfg.design_batch_iterations.is_some() {
            if design_update {
                // Held rows acted under older weights: stale, so a per-cell
                // ratio keeps their joint ratio true (D20).
                let held = std::mem::replace(
                    &mut self.held_design,
                    HeldDesignRows::new(self.policy.config()),
                );
                rows.extend_held(&held)?;
            } else {
                self.held_design.hold(&rows)?;
            }
        }
        // D51: design rows train in the update their episode ends in.
        let mut episode_returns = None;
        if cfg.design_baseline == DesignBaseline::Episode {
            let open = std::mem::replace(
                &mut self.open_episodes,
                OpenEpisodes::new(self.policy.config()),
            );
            let carried_from = rows.len();
            rows.extend_held(&open.rows)?;
            let lives = cfg.body_episodes.unwrap_or(1);
            let followed = open.follow(batches, carried_from, lives);
            for (row, column, earned, ended) in followed.still_open {
                self.open_episodes.push(&rows, row, column, earned, ended)?;
            }
            tracing::debug!(
                carried = open.len(),
                open = self.open_episodes.len(),
                "design rows waiting for their episodes"
            );
            rows = rows.retain(&followed.trains)?;
            episode_returns = Some(
                followed
                    .episode_returns
                    .into_iter()
                    .zip(&followed.trains)
                    .filter(|(_, &t)| t)
                    .map(|(r, _)| r)
                    .collect::<Vec<Option<f32>>>(),
            );
        }
        let UpdateRows {
            obs,
            actions,
            old_lp,
            old_v,
            returns,
            stale,
        } = rows;
        let rows = obs.len();
        let mb_size = rows / cfg.minibatches.max(1);
        if mb_size == 0 {
            return Err(LearnerError::Trajectory(format!(
                "{rows} transitions cannot fill {} minibatches",
                cfg.minibatches
            )));
        }
        // Advantages normalised over the whole iteration (unbiased std).
        let raw_adv: Vec<f64> = returns
            .iter()
            .zip(&old_v)
            .map(|(&r, &v)| f64::from(r) - f64::from(v))
            .collect();
        let (_, mean, std) = mean_and_std(raw_adv.iter().copied());
        if tracing::enabled!(tracing::Level::DEBUG) {
            let (design_rows, design_mean, _) = mean_and_std(design_values(&raw_adv, &obs.design));
            tracing::debug!(
                design_rows,
                design_mean,
                mean,
                std,
                "advantages before normalisation"
            );
        }
        let mut adv: Vec<f32> = raw_adv
            .iter()
            .map(|a| ((a - mean) / (std + 1e-5)) as f32)
            .collect();
        match (cfg.design_baseline, &episode_returns) {
            (DesignBaseline::Population, _) => {
                population_design_advantages(&raw_adv, &obs.design, &mut adv);
            }
            (DesignBaseline::Episode, Some(episode_returns)) => {
                // Every design row left here has its episode's return.
                let fitness: Vec<f64> = raw_adv
                    .iter()
                    .zip(episode_returns)
                    .map(|(&a, r)| r.map_or(a, f64::from))
                    .collect();
                population_design_advantages(&fitness, &obs.design, &mut adv);
            }
            _ => {}
        }

        let mut stats = UpdateStats {
            samples: rows,
            design_samples: obs.design.iter().filter(|&&d| d).count(),
            lr,
            mean_return: returns.iter().map(|&r| f64::from(r)).sum::<f64>() / rows as f64,
            ..UpdateStats::default()
        };
        let (old_cells, design_entropy) =
            self.cell_pass(&obs, &actions, &old_lp, &stale, empty_floor)?;
        stats.design_entropy = design_entropy;
        let old_cells = (cfg.design_ratio == ActionRatio::PerCell
            || cfg.control_ratio == ActionRatio::PerCell)
            .then_some(old_cells);
        let mut params = self.policy.values()?;
        let lr_scales = design_lr_scales(self.policy.names(), cfg.design_lr_scale);
        let mut index: Vec<usize> = (0..rows).collect();
        let mut first: Option<Vec<usize>> = None;
        for epoch in 0..cfg.epochs {
            index.shuffle(rng);
            for mb in 0..cfg.minibatches {
                let sel = &index[mb * mb_size..(mb + 1) * mb_size];
                // The minibatch in a fixed number of row chunks, forward and
                // backward in parallel, gradients summed in chunk order
                // (weighted by chunk size: the loss is a mean over rows), so
                // results do not depend on the number of threads.
                let chunks: Vec<&[usize]> = sel.chunks(cfg.chunk_rows.max(1)).collect();
                let parts = chunks
                    .par_iter()
                    .map(|chunk| {
                        let (input, targets) = self.minibatch(
                            &obs, chunk, &actions, &old_lp, &old_v, &returns, &adv, &old_cells,
                        )?;
                        let (loss, s) =
                            ppo_loss_floored(&self.policy, &cfg, &input, &targets, empty_floor)?;
                        let grads = gradients(&loss, self.policy.vars())?;
                        Ok((chunk.len(), s, grads))
                    })
                    .collect::<Result<Vec<_>, LearnerError>>()?;
                let mut grads: Vec<Vec<f32>> = Vec::new();
                let mut s = LossStats::default();
                for (len, ps, g) in parts {
                    let w = len as f64 / sel.len() as f64;
                    if grads.is_empty() {
                        grads = g
                            .iter()
                            .map(|v| v.iter().map(|x| x * w as f32).collect())
                            .collect();
                    } else {
                        for (acc, v) in grads.iter_mut().zip(&g) {
                            for (a, x) in acc.iter_mut().zip(v) {
                                *a += x * w as f32;
                            }
                        }
                    }
                    // A chunk's grad_norm is 0: the norm is the summed gradients'.
                    s.add_weighted(&ps, w);
                }
                s.grad_norm = clip_grad_norm(&mut grads, cfg.max_grad_norm);
                self.adam.update_scaled(&mut params, &grads, lr, &lr_scales);
                self.policy.set_values(&params)?;
                if epoch == 0 && mb == 0 {
                    stats.first_loss = s.loss;
                    first = Some(sel.to_vec());
                }
                stats.last_loss = s.loss;
                stats.gradient_steps += 1;
                stats.mean.add_weighted(&s, 1.0);
            }
        }
        if let Some(sel) = first {
            let (input, targets) = self.minibatch(
                &obs, &sel, &actions, &old_lp, &old_v, &returns, &adv, &old_cells,
            )?;
            stats.first_loss_after =
                ppo_loss_floored(&self.policy, &cfg, &input, &targets, empty_floor)?
                    .1
                    .loss;
        }
        stats.mean.mean_of(stats.gradient_steps.max(1) as f64);
        self.version += 1;
        Ok(stats)
    }

    /// Tensors and targets of the rows `sel`.
    #[allow(clippy::too_many_arguments)]
    fn minibatch(
        &self,
        obs: &ObsBatch,
        sel: &[usize],
        actions: &[f32],
        old_lp: &[f32],
        old_v: &[f32],
        returns: &[f32],
        adv: &[f32],
        old_cells: &Option<Vec<f32>>,
    ) -> Result<(PolicyInput, Targets), LearnerError> {
        let n = obs.n_cells;
        let input = PolicyInput::new(obs, Some(sel), self.policy.device())?;
        let (design, control) = input.order.split_at(input.n_design);
        let old_design_cell_log_probs = old_cells.as_ref().map(|c| cell_rows(c, design, n));
        let old_control_cell_log_probs = old_cells.as_ref().map(|c| cell_rows(c, control, n));
        let gather = |src: &[f32]| input.order.iter().map(|&i| src[i]).collect::<Vec<f32>>();
        let targets = Targets {
            actions: cell_rows(actions, &input.order, n),
            old_log_probs: gather(old_lp),
            old_values: gather(old_v),
            returns: gather(returns),
            advantages: gather(adv),
            old_design_cell_log_probs,
            old_control_cell_log_probs,
        };
        Ok((input, targets))
    }

    /// Per-cell log-probabilities of every row's action, `rows × N` (0 at
    /// non-actuator cells of control rows), and the mean design entropy (NaN
    /// without design rows). Design rows are always evaluated (for the
    /// entropy, about 10 rows per task); control rows only when the control
    /// ratio is per cell. The values come from the current weights, which
    /// acted unless the row is `stale`; a stale row's cells are shifted
    /// evenly so that they sum to its stored joint log-probability, so the
    /// product of its cell ratios is still its true joint ratio (D20).
    fn cell_pass(
        &self,
        obs: &ObsBatch,
        actions: &[f32],
        old_lp: &[f32],
        stale: &[bool],
        empty_floor: f64,
    ) -> Result<(Vec<f32>, f64), LearnerError> {
        let n = obs.n_cells;
        let control = self.config.control_ratio == ActionRatio::PerCell;
        let rows: Vec<usize> = (0..obs.len())
            .filter(|&i| obs.design[i] || control)
            .collect();
        let parts = rows
            .par_chunks(self.config.chunk_rows.max(1))
            .map(|chunk| {
                let input = PolicyInput::new(obs, Some(chunk), self.policy.device())?;
                let ev = self.policy.evaluate_floored(
                    &input,
                    &cell_rows(actions, &input.order, n),
                    empty_floor,
                )?;
                let nd = input.n_design;
                let entropy = if nd > 0 {
                    f64::from(ev.entropy.narrow(0, 0, nd)?.sum_all()?.to_scalar::<f32>()?)
                } else {
                    0.0
                };
                let mut lp = Vec::with_capacity(input.len());
                for cells in [ev.design_cell_log_probs, ev.control_cell_log_probs]
                    .into_iter()
                    .flatten()
                {
                    lp.extend(cells.to_vec2::<f32>()?);
                }
                Ok((input.order, nd, entropy, lp))
            })
            .collect::<Result<Vec<_>, LearnerError>>()?;
        let mut cells = vec![0.0f32; obs.len() * n];
        let (mut entropy, mut n_design) = (0.0f64, 0usize);
        for (order, nd, e, lp) in parts {
            entropy += e;
            n_design += nd;
            for (&row, lp) in order.iter().zip(lp) {
                let dst = &mut cells[row * n..(row + 1) * n];
                dst.copy_from_slice(&lp);
                if stale[row] {
                    // Spread the difference over the cells that have a
                    // probability: all at a design step, the actuators at a
                    // control step.
                    let live: Vec<usize> = if obs.design[row] {
                        (0..n).collect()
                    } else {
                        (0..n).filter(|&k| obs.act_mask[row * n + k] == 0).collect()
                    };
                    if !live.is_empty() {
                        let sum: f64 = lp.iter().map(|&x| f64::from(x)).sum();
                        let shift = (f64::from(old_lp[row]) - sum) / live.len() as f64;
                        for k in live {
                            dst[k] = (f64::from(dst[k]) + shift) as f32;
                        }
                    }
                }
            }
        }
        let mean = if n_design == 0 {
            f64::NAN
        } else {
            entropy / n_design as f64
        };
        Ok((cells, mean))
    }

    /// Writes weights, optimiser state and version into a checkpoint file.
    pub fn write(&self, f: &mut TensorFile) -> Result<(), LearnerError> {
        let w = self.policy.to_tensor_file()?;
        f.arrays.extend(w.arrays);
        f.metadata.extend(w.metadata);
        self.adam
            .write(self.policy.names(), &self.policy.shapes(), f);
        f.metadata
            .insert("learner/version".into(), self.version.to_string());
        let ppo = serde_json::to_string(&self.config)
            .map_err(|e| LearnerError::Trajectory(e.to_string()))?;
        f.metadata.insert("learner/ppo".into(), ppo);
        // Only a run with the option has held rows: every other checkpoint
        // keeps its bytes.
        if self.config.design_batch_iterations.is_some() {
            self.held_design.write(f);
        }
        if self.config.design_baseline == DesignBaseline::Episode {
            self.open_episodes.write(f)?;
        }
        Ok(())
    }

    /// Restores a learner from a checkpoint file written by [`Learner::write`].
    pub fn read(
        f: &TensorFile,
        path: &Path,
        device: &candle_core::Device,
    ) -> Result<Learner, LearnerError> {
        let config = preco_policy::weights::config_from_file(f, path)?;
        let policy = Policy::new(config, 0, device)?;
        policy.load_tensor_file(f, path)?;
        let ppo_err = |e: &dyn std::fmt::Display| {
            LearnerError::Policy(preco_policy::PolicyError::File {
                path: path.to_path_buf(),
                message: format!("metadata `learner/ppo`: {e}"),
            })
        };
        let ppo: PpoConfig =
            serde_json::from_str(f.meta("learner/ppo", path)?).map_err(|e| ppo_err(&e))?;
        ppo.validate().map_err(|e| ppo_err(&e))?;
        let mut learner = Learner::new(policy, ppo);
        learner
            .adam
            .read(learner.policy.names(), &learner.policy.shapes(), f, path)?;
        learner.held_design = HeldDesignRows::read(f, learner.policy.config(), path)?;
        learner.open_episodes = OpenEpisodes::read(f, learner.policy.config(), path)?;
        let version = f.meta("learner/version", path)?;
        learner.version = version.parse().map_err(|_| {
            LearnerError::Policy(preco_policy::PolicyError::File {
                path: path.to_path_buf(),
                message: format!("metadata `learner/version` is {version:?}, not a number"),
            })
        })?;
        Ok(learner)
    }
}

/// The N-wide rows `rows` of a row-major `src`, in that order.
/// Each parameter's learning-rate factor under `design_lr_scale` (D43):
/// the scale for the parameters only design rows train (`design_head.*`,
/// and PreCo-Sep's design encoder `design.*`), 1 for the rest; empty (every
/// factor 1, the reference) when unset.
pub fn design_lr_scales(names: &[String], design_lr_scale: Option<f64>) -> Vec<f64> {
    let Some(s) = design_lr_scale else {
        return Vec::new();
    };
    names
        .iter()
        .map(|n| {
            let design_only = n.starts_with("design_head.") || n.starts_with("design.");
            if design_only {
                s
            } else {
                1.0
            }
        })
        .collect()
}

fn cell_rows(src: &[f32], rows: &[usize], n: usize) -> Vec<f32> {
    rows.iter()
        .flat_map(|&i| src[i * n..(i + 1) * n].iter().copied())
        .collect()
}

/// Linear learning-rate decay `lr0·max(0, 1 − j/horizon)` (decisions D15).
pub fn linear_lr(lr0: f64, iteration: usize, horizon: usize) -> f64 {
    if horizon == 0 {
        return lr0;
    }
    lr0 * (1.0 - iteration as f64 / horizon as f64).max(0.0)
}
