//! Acting (sampling or deterministic) and re-evaluating stored actions.

use crate::config::N_MATERIALS;
use crate::dist;
use crate::input::{ObsBatch, PolicyInput};
use crate::model::Policy;
use crate::PolicyError;
use candle_core::{Tensor, D};
use rand::Rng;

/// How [`Policy::act`] picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// Sample materials and Gaussian control actions (training).
    Sample,
    /// Argmax materials and mean control actions (evaluation).
    Deterministic,
}

/// Actions for a batch of observations, in the batch's row order.
#[derive(Clone, Debug, PartialEq)]
pub struct Acted {
    /// Per row N values: material codes (design rows) or the unclipped
    /// control samples (control rows).
    pub actions: Vec<Vec<f32>>,
    /// Per row the log-probability of its action.
    pub log_probs: Vec<f32>,
    /// Per row the critic's state value.
    pub values: Vec<f32>,
}

/// Log-probabilities, entropies and values of stored actions, with the graph
/// recorded for the PPO loss; rows in [`PolicyInput`] order.
#[derive(Debug)]
pub struct Evaluation {
    /// `[B]` log-probabilities.
    pub log_probs: Tensor,
    /// `[B]` entropies (categorical summed over cells for design rows;
    /// Gaussian summed over actuators, a constant, for control rows).
    pub entropy: Tensor,
    /// `[B]` state values.
    pub values: Tensor,
    /// `[n_design, N]` per-cell log-probabilities of the design rows (their
    /// sums are the design rows of `log_probs`); `None` without design rows.
    pub design_cell_log_probs: Option<Tensor>,
    /// `[n_control, N]` per-cell log-probabilities of the control rows, 0 at
    /// non-actuator cells (their sums are the control rows of `log_probs`);
    /// `None` without control rows.
    pub control_cell_log_probs: Option<Tensor>,
}

impl Policy {
    /// The control Gaussian's σ at each position: the config's constant, or
    /// the learned log standard deviation's exponential (D49).
    fn action_stds(&self, out: &crate::model::PolicyOutput) -> Result<Vec<f64>, PolicyError> {
        let n = self.config().n_cells;
        Ok(match &out.control_log_std {
            None => vec![f64::from(self.config().action_std); n],
            Some(t) => t
                .to_vec1::<f32>()?
                .into_iter()
                .map(|l| f64::from(l).exp())
                .collect(),
        })
    }

    /// Chooses actions for every row of `batch`.
    pub fn act<R: Rng + ?Sized>(
        &self,
        batch: &ObsBatch,
        mode: ActMode,
        rng: &mut R,
    ) -> Result<Acted, PolicyError> {
        self.act_floored(batch, mode, 0.0, rng)
    }

    /// [`Policy::act`] with design rows drawn from the distribution whose
    /// empty material has the floor `empty_floor` (decisions D60; 0: the
    /// policy's own distribution, byte for byte).
    pub fn act_floored<R: Rng + ?Sized>(
        &self,
        batch: &ObsBatch,
        mode: ActMode,
        empty_floor: f64,
        rng: &mut R,
    ) -> Result<Acted, PolicyError> {
        let n = self.config().n_cells;
        let input = PolicyInput::new(batch, None, self.device())?;
        let out = self.forward_detached(&input)?;
        let stds = self.action_stds(&out)?;
        let logits = out.design_logits.flatten_all()?.to_vec1::<f32>()?;
        let means = out.control_mean.flatten_all()?.to_vec1::<f32>()?;
        let values = out.values.to_vec1::<f32>()?;
        let rows = batch.len();
        let mut acted = Acted {
            actions: vec![Vec::new(); rows],
            log_probs: vec![0.0; rows],
            values: vec![0.0; rows],
        };
        for (j, &row) in input.order.iter().enumerate() {
            acted.values[row] = values[j];
            let mut action = Vec::with_capacity(n);
            let mut logp = 0.0f64;
            if j < input.n_design {
                for cell in 0..n {
                    let l = &logits[(j * n + cell) * N_MATERIALS..][..N_MATERIALS];
                    let m = if empty_floor == 0.0 {
                        let m = match mode {
                            ActMode::Sample => dist::sample_categorical(l, rng),
                            ActMode::Deterministic => dist::argmax(l),
                        };
                        logp += dist::log_softmax(l)[m];
                        m
                    } else {
                        let lp = dist::floored_log_probs(l, empty_floor);
                        let m = match mode {
                            ActMode::Sample => dist::sample_log_probs(&lp, rng),
                            ActMode::Deterministic => dist::argmax(&lp),
                        };
                        logp += lp[m];
                        m
                    };
                    action.push(m as f32);
                }
            } else {
                let jc = j - input.n_design;
                let act_mask = batch.row(row).act_mask;
                for (cell, &std) in stds.iter().enumerate() {
                    let mu = f64::from(means[jc * n + cell]);
                    let a = match mode {
                        ActMode::Sample => mu + std * dist::standard_normal(rng),
                        ActMode::Deterministic => mu,
                    };
                    let a = a as f32;
                    if act_mask[cell] == 0 {
                        logp += dist::gaussian_log_prob(f64::from(a), mu, std);
                    }
                    action.push(a);
                }
            }
            acted.actions[row] = action;
            acted.log_probs[row] = logp as f32;
        }
        Ok(acted)
    }

    /// Log-probabilities, entropies and values of `actions` (N per row, rows
    /// in `input` order) with the graph recorded.
    pub fn evaluate(
        &self,
        input: &PolicyInput,
        actions: &[f32],
    ) -> Result<Evaluation, PolicyError> {
        self.evaluate_floored(input, actions, 0.0)
    }

    /// [`Policy::evaluate`] under the design distribution whose empty
    /// material has the floor `empty_floor` (decisions D60; 0: the policy's
    /// own): log-probabilities and entropies of design rows are those of the
    /// floored distribution, with the graph through the logits.
    pub fn evaluate_floored(
        &self,
        input: &PolicyInput,
        actions: &[f32],
        empty_floor: f64,
    ) -> Result<Evaluation, PolicyError> {
        let n = self.config().n_cells;
        let (nd, nc) = (input.n_design, input.n_control());
        if actions.len() != input.len() * n {
            return Err(PolicyError::Input {
                field: "actions",
                expected: input.len() * n,
                got: actions.len(),
            });
        }
        let dev = self.device();
        let out = self.forward(input)?;
        let mut parts_lp = Vec::new();
        let mut parts_ent = Vec::new();
        let mut design_cell_log_probs = None;
        let mut control_cell_log_probs = None;
        if nd > 0 {
            let mut onehot = vec![0.0f32; nd * n * N_MATERIALS];
            for (i, &a) in actions[..nd * n].iter().enumerate() {
                let m = a as usize;
                if a < 0.0 || m >= N_MATERIALS || a.fract() != 0.0 {
                    return Err(PolicyError::Input {
                        field: "design action (material code 0..=4)",
                        expected: N_MATERIALS,
                        got: m,
                    });
                }
                onehot[i * N_MATERIALS + m] = 1.0;
            }
            let onehot = Tensor::from_vec(onehot, (nd, n, N_MATERIALS), dev)?;
            let mut ls = candle_nn::ops::log_softmax(&out.design_logits, D::Minus1)?;
            if empty_floor != 0.0 {
                let mut lift = vec![0.0f32; N_MATERIALS];
                lift[dist::EMPTY_MATERIAL] = empty_floor as f32;
                let lift = Tensor::from_vec(lift, N_MATERIALS, dev)?;
                ls = (ls.exp()? * (1.0 - empty_floor))?
                    .broadcast_add(&lift)?
                    .log()?;
            }
            let chosen = (&ls * &onehot)?;
            parts_lp.push(chosen.sum((1, 2))?);
            design_cell_log_probs = Some(chosen.sum(2)?);
            parts_ent.push((ls.exp()? * &ls)?.sum((1, 2))?.neg()?);
        }
        if nc > 0 {
            let a = Tensor::from_slice(&actions[nd * n..], (nc, n), dev)?;
            let (per_cell, entropy) = match &out.control_log_std {
                None => {
                    let std = f64::from(self.config().action_std);
                    let z = ((a - &out.control_mean)? / std)?;
                    let per_cell = ((z.sqr()? * -0.5)? - (std.ln() + dist::HALF_LN_2PI))?;
                    let h = dist::gaussian_entropy(std);
                    let ent: Vec<f32> = input
                        .n_actuators
                        .iter()
                        .map(|&k| (h * k as f64) as f32)
                        .collect();
                    (per_cell, Tensor::from_vec(ent, nc, dev)?)
                }
                Some(log_std) => {
                    // A learned σ per position (D49): the log-probability
                    // and the entropy both carry its gradient.
                    let log_std = log_std.unsqueeze(0)?;
                    let z = (a - &out.control_mean)?.broadcast_div(&log_std.exp()?)?;
                    let per_cell =
                        ((z.sqr()? * -0.5)?.broadcast_sub(&log_std)? - dist::HALF_LN_2PI)?;
                    let h =
                        ((log_std + (0.5 + dist::HALF_LN_2PI))?.broadcast_mul(&input.actuators))?;
                    (per_cell, h.sum(1)?)
                }
            };
            let chosen = (per_cell * &input.actuators)?;
            parts_lp.push(chosen.sum(1)?);
            control_cell_log_probs = Some(chosen);
            parts_ent.push(entropy);
        }
        Ok(Evaluation {
            log_probs: Tensor::cat(&parts_lp, 0)?,
            entropy: Tensor::cat(&parts_ent, 0)?,
            values: out.values,
            design_cell_log_probs,
            control_cell_log_probs,
        })
    }
}
