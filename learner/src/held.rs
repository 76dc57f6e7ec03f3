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

/// One update's rows, column-aligned: observations, actions, the acting
/// policy's log-probabilities and values, returns, and whether an older
/// policy than the learner's acted (D20's stale rows).
#[derive(Debug)]
pub(crate) struct UpdateRows {
    pub obs: ObsBatch,
    pub actions: Vec<f32>,
    pub old_lp: Vec<f32>,
    pub old_v: Vec<f32>,
    pub returns: Vec<f32>,
    pub stale: Vec<bool>,
}

impl UpdateRows {
    /// No rows.
    pub fn new(config: &PolicyConfig) -> UpdateRows {
        UpdateRows::starting(ObsBatch::new(config))
    }

    /// No rows, starting from the empty observation batch `obs`.
    fn starting(obs: ObsBatch) -> UpdateRows {
        UpdateRows {
            obs,
            actions: Vec::new(),
            old_lp: Vec::new(),
            old_v: Vec::new(),
            returns: Vec::new(),
            stale: Vec::new(),
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    /// Appends held rows: they acted under older weights, so they are stale.
    pub fn extend_held(&mut self, held: &HeldDesignRows) -> Result<(), PolicyError> {
        self.obs.extend(&held.obs)?;
        self.stale.extend(std::iter::repeat_n(true, held.len()));
        self.actions.extend_from_slice(&held.actions);
        self.old_lp.extend_from_slice(&held.log_probs);
        self.old_v.extend_from_slice(&held.values);
        self.returns.extend_from_slice(&held.returns);
        Ok(())
    }

    /// The rows where `keep` is true, in order.
    pub fn retain(&self, keep: &[bool]) -> Result<UpdateRows, PolicyError> {
        let n = self.obs.n_cells;
        let mut out = UpdateRows::starting(ObsBatch {
            n_cells: n,
            token_dim: self.obs.token_dim,
            other_dim: self.obs.other_dim,
            ..ObsBatch::default()
        });
        for i in (0..self.len()).filter(|&i| keep[i]) {
            out.obs.push(self.obs.row(i))?;
            out.actions
                .extend_from_slice(&self.actions[i * n..(i + 1) * n]);
            out.old_lp.push(self.old_lp[i]);
            out.old_v.push(self.old_v[i]);
            out.returns.push(self.returns[i]);
            out.stale.push(self.stale[i]);
        }
        Ok(out)
    }
}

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

    /// Holds the design rows among `rows` and counts one more update.
    pub(crate) fn hold(&mut self, rows: &UpdateRows) -> Result<(), PolicyError> {
        for i in (0..rows.obs.len()).filter(|&i| rows.obs.design[i]) {
            self.push_row(rows, i)?;
        }
        self.iterations += 1;
        Ok(())
    }

    /// Holds row `i` of `rows`.
    pub(crate) fn push_row(&mut self, rows: &UpdateRows, i: usize) -> Result<(), PolicyError> {
        let n = rows.obs.n_cells;
        self.obs.push(rows.obs.row(i))?;
        self.actions
            .extend_from_slice(&rows.actions[i * n..(i + 1) * n]);
        self.log_probs.push(rows.old_lp[i]);
        self.values.push(rows.old_v[i]);
        self.returns.push(rows.returns[i]);
        Ok(())
    }

    /// Writes the held rows into the learner's checkpoint namespace.
    pub fn write(&self, f: &mut TensorFile) {
        self.write_at(PREFIX, f);
    }

    /// Writes the rows under `prefix` (`{prefix}/iterations`, `/rows`, and
    /// one array per field).
    pub(crate) fn write_at(&self, prefix: &str, f: &mut TensorFile) {
        f.metadata
            .insert(format!("{prefix}/iterations"), self.iterations.to_string());
        let rows = self.len();
        f.metadata
            .insert(format!("{prefix}/rows"), rows.to_string());
        if rows == 0 {
            return;
        }
        let o = &self.obs;
        let (n, fd, k) = (o.n_cells, o.token_dim, o.other_dim);
        let f32s = |f: &mut TensorFile, name: &str, shape: Vec<usize>, v: &[f32]| {
            f.insert(
                format!("{prefix}/{name}"),
                shape,
                ArrayData::F32(v.to_vec()),
            );
        };
        let flags = |v: &[u8]| ArrayData::I64(v.iter().map(|&x| i64::from(x)).collect());
        f32s(f, "tokens", vec![rows, n, fd], &o.tokens);
        f32s(f, "other", vec![rows, k], &o.other);
        f.insert(format!("{prefix}/pad"), vec![rows, n], flags(&o.pad));
        f.insert(
            format!("{prefix}/act_mask"),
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
        HeldDesignRows::read_at(PREFIX, f, config, path)
    }

    /// Reads rows written by `write_at(prefix, ..)`.
    pub(crate) fn read_at(
        prefix: &str,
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
            let key = format!("{prefix}/{key}");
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
        let name = |s: &str| format!("{prefix}/{s}");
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
