//! Design rows held back for a design batch of their own (decisions D46).
//!
//! With `design_batch_iterations = K`, the learner keeps the design rows of
//! K − 1 updates (their observations, actions, the acting policy's
//! log-probabilities and values, and the returns their own iteration
//! computed) and trains the design head on all of them, with the K-th
//! iteration's, in the K-th update. They live in the learner's checkpoint
//! namespace (`learner/held_design/...`), so a resumed run holds the same
//! rows as one that never stopped.

use crate::LearnerError;
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::{ObsBatch, PolicyConfig, PolicyError};
use std::path::Path;

/// Design rows of earlier updates, waiting for their batch.
#[derive(Clone, Debug, PartialEq)]
pub struct HeldDesignRows {
    /// Updates whose design rows are held (0 after a design update).
    pub iterations: usize,
    /// Their observations (design rows only).
    pub obs: ObsBatch,
    /// N action values per row.
    pub actions: Vec<f32>,
    /// The acting policy's joint log-probability of each row's action.
    pub log_probs: Vec<f32>,
    /// The acting policy's value of each row.
    pub values: Vec<f32>,
    /// Each row's return, from its own iteration's GAE.
    pub returns: Vec<f32>,
}

const PREFIX: &str = "learner/held_design";

impl HeldDesignRows {
    /// Nothing held.
    pub fn new(config: &PolicyConfig) -> HeldDesignRows {
        HeldDesignRows {
            iterations: 0,
            obs: ObsBatch::new(config),
            actions: Vec::new(),
            log_probs: Vec::new(),
            values: Vec::new(),
            returns: Vec::new(),
        }
    }

    /// Number of rows held.
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    /// True when no row is held.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// Holds the design rows among `obs` (with their actions, log-probs,
    /// values and returns, row-aligned with `obs`) and counts one more
    /// update.
    pub fn hold(
        &mut self,
        obs: &ObsBatch,
        actions: &[f32],
        log_probs: &[f32],
        values: &[f32],
        returns: &[f32],
    ) -> Result<(), PolicyError> {
        let n = obs.n_cells;
        for i in (0..obs.len()).filter(|&i| obs.design[i]) {
            self.obs.push(obs.row(i))?;
            self.actions.extend_from_slice(&actions[i * n..(i + 1) * n]);
            self.log_probs.push(log_probs[i]);
            self.values.push(values[i]);
            self.returns.push(returns[i]);
        }
        self.iterations += 1;
        Ok(())
    }

    /// Writes the held rows into the learner's checkpoint namespace.
    pub fn write(&self, f: &mut TensorFile) {
        f.metadata
            .insert(format!("{PREFIX}/iterations"), self.iterations.to_string());
        let rows = self.len();
        f.metadata
            .insert(format!("{PREFIX}/rows"), rows.to_string());
        if rows == 0 {
            return;
        }
        let o = &self.obs;
        let (n, fd, k) = (o.n_cells, o.token_dim, o.other_dim);
        let f32s = |f: &mut TensorFile, name: &str, shape: Vec<usize>, v: &[f32]| {
            f.insert(
                format!("{PREFIX}/{name}"),
                shape,
                ArrayData::F32(v.to_vec()),
            );
        };
        let flags = |v: &[u8]| ArrayData::I64(v.iter().map(|&x| i64::from(x)).collect());
        f32s(f, "tokens", vec![rows, n, fd], &o.tokens);
        f32s(f, "other", vec![rows, k], &o.other);
        f.insert(format!("{PREFIX}/pad"), vec![rows, n], flags(&o.pad));
        f.insert(
            format!("{PREFIX}/act_mask"),
            vec![rows, n],
            flags(&o.act_mask),
        );
        f32s(f, "actions", vec![rows, n], &self.actions);
        f32s(f, "log_probs", vec![rows], &self.log_probs);
        f32s(f, "values", vec![rows], &self.values);
        f32s(f, "returns", vec![rows], &self.returns);
    }

    /// Reads rows written by [`HeldDesignRows::write`]; a checkpoint
    /// without them (every one written before D46, or of a run without the
    /// option) holds nothing. Shapes are checked against the policy's.
    pub fn read(
        f: &TensorFile,
        config: &PolicyConfig,
        path: &Path,
    ) -> Result<HeldDesignRows, LearnerError> {
        let mut held = HeldDesignRows::new(config);
        let bad = |message: String| {
            LearnerError::Policy(PolicyError::File {
                path: path.to_path_buf(),
                message,
            })
        };
        let count = |key: &str| -> Result<Option<usize>, LearnerError> {
            let key = format!("{PREFIX}/{key}");
            match f.metadata.get(&key) {
                None => Ok(None),
                Some(v) => v
                    .parse()
                    .map(Some)
                    .map_err(|_| bad(format!("metadata `{key}` is {v:?}, not a count"))),
            }
        };
        let (Some(iterations), rows) = (count("iterations")?, count("rows")?.unwrap_or(0)) else {
            return Ok(held);
        };
        held.iterations = iterations;
        if rows == 0 {
            return Ok(held);
        }
        let (n, fd, k) = (held.obs.n_cells, held.obs.token_dim, held.obs.other_dim);
        let name = |s: &str| format!("{PREFIX}/{s}");
        let flags = |s: &str| -> Result<Vec<u8>, LearnerError> {
            f.i64(&name(s), &[rows, n], path)?
                .iter()
                .map(|&x| {
                    u8::try_from(x).ok().filter(|&b| b <= 1).ok_or_else(|| {
                        bad(format!("array `{}` holds {x}, not a 0/1 flag", name(s)))
                    })
                })
                .collect()
        };
        held.obs = ObsBatch {
            design: vec![true; rows],
            tokens: f.f32(&name("tokens"), &[rows, n, fd], path)?.to_vec(),
            other: f.f32(&name("other"), &[rows, k], path)?.to_vec(),
            pad: flags("pad")?,
            act_mask: flags("act_mask")?,
            ..held.obs
        };
        held.actions = f.f32(&name("actions"), &[rows, n], path)?.to_vec();
        held.log_probs = f.f32(&name("log_probs"), &[rows], path)?.to_vec();
        held.values = f.f32(&name("values"), &[rows], path)?.to_vec();
        held.returns = f.f32(&name("returns"), &[rows], path)?.to_vec();
        Ok(held)
    }
}
