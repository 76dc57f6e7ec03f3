//! Weights files: safetensors plus a JSON model card with the config.

use crate::store::{ArrayData, TensorFile};
use crate::{Policy, PolicyConfig, PolicyError};
use candle_core::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Format tag written into model cards and checked on load.
pub const WEIGHTS_FORMAT: &str = "preco-policy-v1";

/// The JSON file saved beside a weights file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    /// [`WEIGHTS_FORMAT`].
    pub format: String,
    /// The network configuration.
    pub config: PolicyConfig,
    /// Number of trainable values.
    pub n_params: usize,
    /// Free-form provenance (task list, iteration, ...).
    #[serde(default)]
    pub notes: serde_json::Value,
}

/// The model card path that belongs to a weights path (`x.safetensors` →
/// `x.json`).
pub fn card_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

impl Policy {
    /// The parameters as named arrays (`param/<name>`).
    pub fn to_tensor_file(&self) -> Result<TensorFile, PolicyError> {
        let mut f = TensorFile::default();
        for ((name, shape), values) in self.names().iter().zip(self.shapes()).zip(self.values()?) {
            f.insert(format!("param/{name}"), shape, ArrayData::F32(values));
        }
        let config = serde_json::to_string(self.config()).map_err(|e| PolicyError::Config {
            field: "config".into(),
            value: e.to_string(),
        })?;
        f.metadata.insert("config".into(), config);
        f.metadata.insert("format".into(), WEIGHTS_FORMAT.into());
        Ok(f)
    }

    /// Copies parameters from named arrays, checking every name and shape.
    pub fn load_tensor_file(&self, f: &TensorFile, path: &Path) -> Result<(), PolicyError> {
        let mut values = Vec::with_capacity(self.names().len());
        for (name, shape) in self.names().iter().zip(self.shapes()) {
            values.push(f.f32(&format!("param/{name}"), &shape, path)?.to_vec());
        }
        self.set_values(&values)
    }

    /// Saves weights (atomically) and the model card beside them.
    pub fn save(&self, path: &Path, notes: serde_json::Value) -> Result<(), PolicyError> {
        self.to_tensor_file()?.save(path)?;
        let card = ModelCard {
            format: WEIGHTS_FORMAT.into(),
            config: self.config().clone(),
            n_params: self.n_params(),
            notes,
        };
        let json = serde_json::to_vec_pretty(&card).map_err(|e| PolicyError::Config {
            field: "model card".into(),
            value: e.to_string(),
        })?;
        Ok(preco_fsio::write_atomic_creating_dirs(
            &card_path(path),
            &json,
        )?)
    }

    /// Loads a policy saved by [`Policy::save`] (or the weights part of a
    /// checkpoint): the config comes from the file's metadata.
    pub fn load(path: &Path, device: &Device) -> Result<Policy, PolicyError> {
        let f = TensorFile::load(path)?;
        let config = config_from_file(&f, path)?;
        let policy = Policy::new(config, 0, device)?;
        policy.load_tensor_file(&f, path)?;
        Ok(policy)
    }
}

/// The policy config stored in a weights or checkpoint file.
pub fn config_from_file(f: &TensorFile, path: &Path) -> Result<PolicyConfig, PolicyError> {
    let format = f.meta("format", path)?;
    if format != WEIGHTS_FORMAT {
        return Err(PolicyError::File {
            path: path.to_path_buf(),
            message: format!("metadata `format` is {format:?}, expected {WEIGHTS_FORMAT:?}"),
        });
    }
    let config: PolicyConfig =
        serde_json::from_str(f.meta("config", path)?).map_err(|e| PolicyError::File {
            path: path.to_path_buf(),
            message: format!("metadata `config`: {e}"),
        })?;
    config.validate().map_err(|e| PolicyError::File {
        path: path.to_path_buf(),
        message: format!("metadata `config`: {e}"),
    })?;
    Ok(config)
}
