//! The universal co-design policy of PreCo: one transformer actor whose
//! weights emit both the body (a material per cell) and its controller (an
//! action per cell), and a critic of the same shape
//! (`shared/docs/modular-codesign.md` §2, PreCo paper Table 2).
//!
//! - [`Policy`]: parameters and the forward pass (candle), PreCo (shared
//!   encoder) or PreCo-Sep (separate design and control encoders);
//! - [`ObsBatch`] / [`PolicyInput`]: observation rows and their tensors;
//! - [`Policy::act`] (sampling or deterministic) and [`Policy::evaluate`]
//!   (log-probabilities, entropies, values for PPO);
//! - [`RunningMeanStd`]: observation/return statistics;
//! - [`TensorFile`] and [`Policy::save`]/[`Policy::load`]: safetensors files
//!   with a JSON model card;
//! - [`trajectory::TrajectoryBatch`]: what rollouts hand to the learner.
//!
//! ```
//! use preco_policy::{ActMode, ObsBatch, ObsRow, Policy, PolicyConfig};
//! use rand::SeedableRng;
//!
//! let config = PolicyConfig { layers: 1, d_model: 16, d_ff: 32, ..PolicyConfig::paper(25, 2) };
//! let policy = Policy::new(config.clone(), 0, &candle_core::Device::Cpu).unwrap();
//! // One design-step row: an all-empty canvas (neighbourhoods all "empty").
//! let mut tokens = vec![0.0f32; 25 * config.token_dim];
//! for cell in 0..25 {
//!     for k in 0..9 {
//!         tokens[cell * config.token_dim + 5 * k] = 1.0;
//!     }
//! }
//! let mut batch = ObsBatch::new(&config);
//! batch
//!     .push(ObsRow { design: true, tokens: &tokens, other: &[0.0; 2], pad: &[0; 25], act_mask: &[1; 25] })
//!     .unwrap();
//! let mut rng = rand::rngs::StdRng::seed_from_u64(1);
//! let acted = policy.act(&batch, ActMode::Sample, &mut rng).unwrap();
//! assert_eq!(acted.actions[0].len(), 25);
//! assert!(acted.actions[0].iter().all(|&m| (0.0..5.0).contains(&m)));
//! ```

mod actions;
pub mod config;
mod decoder_head;
pub mod dist;
mod encoder_layer;
mod error;
pub mod input;
mod kernels;
mod matmul;
mod model;
pub mod normalize;
pub mod store;
pub mod trajectory;
pub mod weights;

pub use actions::{ActMode, Acted, Evaluation};
pub use config::{ConfigError, PolicyConfig, Variant};
pub use dist::EmptyFloor;
pub use error::PolicyError;
pub use input::{ObsBatch, ObsRow, PolicyInput};
pub use model::{Policy, PolicyOutput};
pub use normalize::RunningMeanStd;
pub use store::TensorFile;

/// The device named `name`: `cpu`, or `cuda` / `cuda:N` (needs the `cuda`
/// feature; without it candle reports that CUDA support is not compiled in).
pub fn device(name: &str) -> Result<candle_core::Device, PolicyError> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        "cuda" => Ok(candle_core::Device::new_cuda(0)?),
        other => match other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse::<usize>().ok())
        {
            Some(n) => Ok(candle_core::Device::new_cuda(n)?),
            None => Err(PolicyError::Config {
                field: "device".into(),
                value: format!("{other:?} (expected cpu, cuda or cuda:N)"),
            }),
        },
    }
}
