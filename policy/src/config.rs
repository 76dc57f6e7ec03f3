//! Network sizes and variants (PreCo paper Table 2; `modular-codesign.md` §2).

use serde::{Deserialize, Serialize};

/// Materials a design head chooses from (EMPTY, RIGID, SOFT, H_ACT, V_ACT).
pub const N_MATERIALS: usize = 5;
/// Width of the per-voxel control token (4 corner x, 4 corner y, material).
pub const MODULAR_DIM: usize = 9;
/// Width of a one-hot 3×3 design neighbourhood (9 neighbours × 5 materials).
pub const DESIGN_DIM: usize = 45;
/// Width of a raw 3×3 design neighbourhood (9 material codes): the input of
/// CuCo's NCA designer.
pub const RAW_DESIGN_DIM: usize = 9;
/// Hidden width of CuCo's NCA (`MorphFCNet`: 9 → 64 → 64 → 5).
pub const NCA_HIDDEN: usize = 64;

/// How design and control share parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// PreCo: one encoder shared by the design and the control head.
    #[default]
    Shared,
    /// PreCo-Sep: separate design and control networks (one critic).
    Separate,
    /// CuCo: the NCA designer (`MorphFCNet`, one shared local rule on each
    /// cell's raw 3×3 window) and a transformer controller; the critic also
    /// values design steps, on the windows / 3 with a zero task vector
    /// (`modular-codesign.md` §2.3, decisions D30). Tokens are
    /// `[raw window (9), control token (9)]`.
    Cuco,
}

/// Everything that fixes the shapes and behaviour of a policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Shared or separate design/control networks.
    pub variant: Variant,
    /// Design-space cells N (sequence length), 25 for 5×5.
    pub n_cells: usize,
    /// Token width: design neighbourhood (45) plus control token (9).
    pub token_dim: usize,
    /// Task-observation width after zero padding (the largest task's).
    pub other_dim: usize,
    /// Transformer encoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Embedding width d.
    pub d_model: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Hidden width of the per-token decoders.
    pub decoder_hidden: usize,
    /// Constant standard deviation of the control Gaussian.
    pub action_std: f32,
    /// Keep ModularEvoGym's ReLU after the critic's output (values ≥ 0).
    /// Off by default: normalised returns can be negative (decisions D13).
    pub critic_output_relu: bool,
    /// A learned, state-independent log standard deviation per sequence
    /// position (initialised to 0, σ = 1) in place of `action_std`, as CuCo
    /// has it for Jumper-v0, which preco does not ship (`modular-codesign.md`
    /// §1.7; decisions D49): a config-file option. Off, the default, stays
    /// out of configs and files.
    #[serde(default, skip_serializing_if = "is_false")]
    pub learned_action_std: bool,
    /// The task vector passes through an MLP `k → 32 → k` (ReLU after both
    /// layers), one for the actor and one for the critic, before the
    /// decoders read it: ModularEvoGym's `use_other_obs_encoder`, which CuCo
    /// sets for Thrower-v0 (and Jumper-v0; §1.6; D49). Off by default.
    #[serde(default, skip_serializing_if = "is_false")]
    pub other_encoder: bool,
}

/// Hidden width of the task-vector encoder (`use_other_obs_encoder`).
pub const OTHER_ENCODER_HIDDEN: usize = 32;

fn is_false(b: &bool) -> bool {
    !*b
}

impl PolicyConfig {
    /// The PreCo paper's sizes (3 layers, 1 head, d = 128, feed-forward 256).
    pub fn paper(n_cells: usize, other_dim: usize) -> PolicyConfig {
        PolicyConfig {
            variant: Variant::Shared,
            n_cells,
            token_dim: DESIGN_DIM + MODULAR_DIM,
            other_dim,
            layers: 3,
            heads: 1,
            d_model: 128,
            d_ff: 256,
            decoder_hidden: 64,
            action_std: 0.2,
            critic_output_relu: false,
            learned_action_std: false,
            other_encoder: false,
        }
    }

    /// ModularEvoGym's default controller size (1 layer, d = 64, ff 128).
    pub fn reference_small(n_cells: usize, other_dim: usize) -> PolicyConfig {
        PolicyConfig {
            layers: 1,
            d_model: 64,
            d_ff: 128,
            ..PolicyConfig::paper(n_cells, other_dim)
        }
    }

    /// CuCo's networks (`modular-codesign.md` §5.2): the reference-small
    /// controller and critic (1 layer, d = 64, feed-forward 128, σ 0.2) and
    /// the NCA designer, on raw design windows.
    pub fn cuco(n_cells: usize, other_dim: usize) -> PolicyConfig {
        PolicyConfig {
            variant: Variant::Cuco,
            token_dim: RAW_DESIGN_DIM + MODULAR_DIM,
            ..PolicyConfig::reference_small(n_cells, other_dim)
        }
    }

    /// Width of the tokens the transformers read: the whole token, or for
    /// CuCo its control part (its design part goes to the NCA, and to the
    /// critic in the control part's place).
    pub fn encoder_token_dim(&self) -> usize {
        match self.variant {
            Variant::Cuco => MODULAR_DIM,
            Variant::Shared | Variant::Separate => self.token_dim,
        }
    }

    /// Checks the sizes are usable; every path that builds a network
    /// ([`crate::Policy::new`], weights and checkpoint files, training
    /// configs and job specs) goes through here, so a 0 width, head or layer
    /// count is this error (field and value named) instead of a panic in the
    /// weight initialisation.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let at_least = |field: &'static str, value: usize, min: usize| {
            if value < min {
                Err(ConfigError {
                    field,
                    value: value.to_string(),
                    requirement: format!("must be ≥ {min}"),
                })
            } else {
                Ok(())
            }
        };
        at_least("n_cells", self.n_cells, 1)?;
        at_least("token_dim", self.token_dim, MODULAR_DIM)?;
        if self.variant == Variant::Cuco && self.token_dim != RAW_DESIGN_DIM + MODULAR_DIM {
            return Err(ConfigError {
                field: "token_dim",
                value: self.token_dim.to_string(),
                requirement: format!(
                    "must be {} for the cuco variant (raw 3×3 window, control token)",
                    RAW_DESIGN_DIM + MODULAR_DIM
                ),
            });
        }
        at_least("layers", self.layers, 1)?;
        at_least("heads", self.heads, 1)?;
        at_least("d_model", self.d_model, 1)?;
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(ConfigError {
                field: "d_model",
                value: self.d_model.to_string(),
                requirement: format!("must be a multiple of heads = {}", self.heads),
            });
        }
        at_least("d_ff", self.d_ff, 1)?;
        at_least("decoder_hidden", self.decoder_hidden, 1)?;
        if self.other_encoder {
            at_least("other_dim (with other_encoder)", self.other_dim, 1)?;
        }
        if !(self.action_std.is_finite() && self.action_std > 0.0) {
            return Err(ConfigError {
                field: "action_std",
                value: self.action_std.to_string(),
                requirement: "must be a positive number".into(),
            });
        }
        // A crafted file or job spec must not make the learner allocate
        // without bound: the encoder's weights (4 d² + 2 d d_ff per layer)
        // stay within MAX_ENCODER_WEIGHTS (the paper's network has 0.2 M).
        let per_layer = self
            .d_model
            .saturating_mul(self.d_model)
            .saturating_mul(4)
            .saturating_add(self.d_model.saturating_mul(self.d_ff).saturating_mul(2));
        let encoder = per_layer.saturating_mul(self.layers);
        if encoder > MAX_ENCODER_WEIGHTS {
            return Err(ConfigError {
                field: "layers, d_model, d_ff",
                value: format!(
                    "{} × ({} d_model, {} d_ff)",
                    self.layers, self.d_model, self.d_ff
                ),
                requirement: format!("{encoder} encoder weights; must be ≤ {MAX_ENCODER_WEIGHTS}"),
            });
        }
        at_most("n_cells", self.n_cells, 1 << 16)?;
        at_most("token_dim", self.token_dim, 1 << 16)?;
        at_most("decoder_hidden", self.decoder_hidden, 1 << 16)?;
        Ok(())
    }
}

/// Most encoder weights a network may have (1 G: 4 GiB of f32).
pub const MAX_ENCODER_WEIGHTS: usize = 1 << 30;

fn at_most(field: &'static str, value: usize, max: usize) -> Result<(), ConfigError> {
    if value > max {
        return Err(ConfigError {
            field,
            value: value.to_string(),
            requirement: format!("must be ≤ {max}"),
        });
    }
    Ok(())
}

/// An unusable [`PolicyConfig`] value: `d_model: 0 (must be ≥ 1)`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {value} ({requirement})")]
pub struct ConfigError {
    /// The [`PolicyConfig`] field.
    pub field: &'static str,
    /// Its value.
    pub value: String,
    /// What it must be.
    pub requirement: String,
}
