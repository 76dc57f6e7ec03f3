//! Observations as the network sees them, one row per environment step.
//!
//! A row is the unified PreCo observation (`modular-codesign.md` §2.4): per
//! cell a token `[design neighbourhood (45), control token (9)]`, the task
//! vector zero-padded to the policy's width, the padding mask (empty cells at
//! control steps; none at design steps) and the actuator mask. Rows are stored
//! flat in an [`ObsBatch`]; [`PolicyInput`] turns a selection of rows into
//! tensors, design rows first, so each head runs only on its own rows.

use crate::{PolicyConfig, PolicyError};
use candle_core::{Device, Tensor};

/// Additive attention bias for a padding key: `exp` of it underflows to an
/// exact 0, so a masked token contributes nothing to any other token.
const MASKED_KEY: f32 = -1.0e9;

/// Many observation rows, stored flat.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObsBatch {
    /// Cells per row (N).
    pub n_cells: usize,
    /// Token width per cell (F).
    pub token_dim: usize,
    /// Task-vector width (K).
    pub other_dim: usize,
    /// Per row: a design step (true) or a control step.
    pub design: Vec<bool>,
    /// Per row N·F token values.
    pub tokens: Vec<f32>,
    /// Per row K task values.
    pub other: Vec<f32>,
    /// Per row N flags: 1 = padding (an empty cell at a control step).
    pub pad: Vec<u8>,
    /// Per row N flags: 0 = actuator cell, 1 = anything else.
    pub act_mask: Vec<u8>,
}

/// One observation row, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct ObsRow<'a> {
    /// A design step (true) or a control step.
    pub design: bool,
    /// N·F token values.
    pub tokens: &'a [f32],
    /// K task values.
    pub other: &'a [f32],
    /// N padding flags (1 = padding).
    pub pad: &'a [u8],
    /// N actuator flags (0 = actuator).
    pub act_mask: &'a [u8],
}

impl ObsBatch {
    /// An empty batch for a policy of this shape.
    pub fn new(config: &PolicyConfig) -> ObsBatch {
        ObsBatch {
            n_cells: config.n_cells,
            token_dim: config.token_dim,
            other_dim: config.other_dim,
            ..ObsBatch::default()
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.design.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.design.is_empty()
    }

    /// Appends a row, checking every length.
    pub fn push(&mut self, row: ObsRow<'_>) -> Result<(), PolicyError> {
        let n = self.n_cells;
        check("tokens", n * self.token_dim, row.tokens.len())?;
        check("other", self.other_dim, row.other.len())?;
        check("pad", n, row.pad.len())?;
        check("act_mask", n, row.act_mask.len())?;
        self.design.push(row.design);
        self.tokens.extend_from_slice(row.tokens);
        self.other.extend_from_slice(row.other);
        self.pad.extend_from_slice(row.pad);
        self.act_mask.extend_from_slice(row.act_mask);
        Ok(())
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> ObsRow<'_> {
        let (n, f, k) = (self.n_cells, self.token_dim, self.other_dim);
        ObsRow {
            design: self.design[i],
            tokens: &self.tokens[i * n * f..(i + 1) * n * f],
            other: &self.other[i * k..(i + 1) * k],
            pad: &self.pad[i * n..(i + 1) * n],
            act_mask: &self.act_mask[i * n..(i + 1) * n],
        }
    }

    /// Appends all rows of `other` (same shape).
    pub fn extend(&mut self, other: &ObsBatch) -> Result<(), PolicyError> {
        for i in 0..other.len() {
            self.push(other.row(i))?;
        }
        Ok(())
    }
}

fn check(field: &'static str, expected: usize, got: usize) -> Result<(), PolicyError> {
    if expected == got {
        Ok(())
    } else {
        Err(PolicyError::Input {
            field,
            expected,
            got,
        })
    }
}

/// A selection of rows as tensors, design rows first.
#[derive(Debug)]
pub struct PolicyInput {
    /// `order[j]` is the batch row that tensor row j holds.
    pub order: Vec<usize>,
    /// Rows `0..n_design` are design steps, the rest control steps.
    pub n_design: usize,
    /// Tokens `[B, N, F]`.
    pub tokens: Tensor,
    /// Task vectors `[B, K]`.
    pub other: Tensor,
    /// Attention bias on keys `[B, 1, 1, N]`: 0, or a large negative number
    /// at padding cells.
    pub key_bias: Tensor,
    /// `[B, N]`: 1 at cells that count in the value mean, 0 at padding.
    pub keep: Tensor,
    /// `[n_control, N]`: 1 at actuator cells of the control rows.
    pub actuators: Tensor,
    /// Number of actuators of each control row (for the Gaussian entropy).
    pub n_actuators: Vec<usize>,
}

impl PolicyInput {
    /// Tensors for rows `rows` of `batch` (all rows if `None`).
    pub fn new(
        batch: &ObsBatch,
        rows: Option<&[usize]>,
        device: &Device,
    ) -> Result<PolicyInput, PolicyError> {
        let all: Vec<usize>;
        let rows = match rows {
            Some(r) => r,
            None => {
                all = (0..batch.len()).collect();
                &all
            }
        };
        let mut order: Vec<usize> = rows.iter().copied().filter(|&i| batch.design[i]).collect();
        let n_design = order.len();
        order.extend(rows.iter().copied().filter(|&i| !batch.design[i]));
        let (b, n, f, k) = (order.len(), batch.n_cells, batch.token_dim, batch.other_dim);
        let mut tokens = Vec::with_capacity(b * n * f);
        let mut other = Vec::with_capacity(b * k);
        let mut bias = Vec::with_capacity(b * n);
        let mut keep = Vec::with_capacity(b * n);
        let mut actuators = Vec::with_capacity((b - n_design) * n);
        let mut n_actuators = Vec::with_capacity(b - n_design);
        for (j, &i) in order.iter().enumerate() {
            let row = batch.row(i);
            tokens.extend_from_slice(row.tokens);
            other.extend_from_slice(row.other);
            for &p in row.pad {
                let padded = p != 0 && !row.design;
                bias.push(if padded { MASKED_KEY } else { 0.0 });
                keep.push(if padded { 0.0f32 } else { 1.0 });
            }
            if j >= n_design {
                let mut count = 0;
                for &m in row.act_mask {
                    let is_act = m == 0;
                    count += usize::from(is_act);
                    actuators.push(if is_act { 1.0f32 } else { 0.0 });
                }
                n_actuators.push(count);
            }
        }
        Ok(PolicyInput {
            n_design,
            tokens: Tensor::from_vec(tokens, (b, n, f), device)?,
            other: Tensor::from_vec(other, (b, k), device)?,
            key_bias: Tensor::from_vec(bias, (b, 1, 1, n), device)?,
            keep: Tensor::from_vec(keep, (b, n), device)?,
            actuators: Tensor::from_vec(actuators, (b - n_design, n), device)?,
            n_actuators,
            order,
        })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// Number of control rows.
    pub fn n_control(&self) -> usize {
        self.order.len() - self.n_design
    }
}
