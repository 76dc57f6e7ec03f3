//! Errors of the policy crate.

use std::path::PathBuf;

/// Everything that can go wrong building, running, saving or loading a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A tensor operation failed (a shape bug or an allocation failure).
    #[error("tensor operation: {0}")]
    Tensor(#[from] candle_core::Error),
    /// An unusable network configuration ([`crate::PolicyConfig::validate`]).
    #[error("policy config: {0}")]
    InvalidConfig(#[from] crate::config::ConfigError),
    /// An unusable value of another setting (device, serialisation).
    #[error("policy config: field `{field}` has unusable value {value}")]
    Config {
        /// Config field.
        field: String,
        /// Its value.
        value: String,
    },
    /// Input arrays of the wrong size.
    #[error("policy input: `{field}` has {got} values, expected {expected}")]
    Input {
        /// Which array.
        field: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A weights or checkpoint file that is not what it should be.
    #[error("{path}: {message}")]
    File {
        /// File.
        path: PathBuf,
        /// What is wrong (names the tensor or field).
        message: String,
    },
    /// Writing a file failed.
    #[error(transparent)]
    Write(#[from] preco_fsio::WriteError),
}
