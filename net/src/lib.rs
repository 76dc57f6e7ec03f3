//! Who may talk to a preco endpoint, and over what (D26).
//!
//! - [`tls`]: PEM files into tonic's server and client TLS configs (rustls
//!   through `tls-ring`); a CA on a server turns on mutual TLS;
//! - [`token`]: bearer tokens, read from a file or `PRECO_TOKEN`, compared
//!   in constant time and never printed;
//! - [`layers`]: the tower layers every server wears: [`layers::AuthLayer`]
//!   (token, and a client certificate on the cluster services) and
//!   [`layers::RateLayer`] (calls per minute per caller on chosen rpcs);
//! - [`client`]: one way to open a channel that speaks TLS and sends the
//!   token, used by actors, learners and the CLI;
//! - [`exposure`]: the rule that a server leaving loopback needs TLS and a
//!   token, or an explicit `--insecure`.

pub mod client;
pub mod exposure;
pub mod layers;
pub mod pki;
pub mod tls;
pub mod token;

use std::path::PathBuf;

/// Why a security setting cannot be used; every variant names its source.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A file could not be read.
    #[error("{flag} {path}: {message}")]
    File {
        flag: &'static str,
        path: PathBuf,
        message: String,
    },
    /// A setting is missing its partner or contradicts another.
    #[error("{0}")]
    Setting(String),
    /// An address is not usable.
    #[error("{address}: {message}")]
    Address { address: String, message: String },
}

/// Who made a request: the name [`layers::AuthLayer`] gives the token it
/// accepted (`token-1`, ...), never the token; empty where no tokens are
/// configured.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Caller(pub String);

impl Caller {
    /// The caller a layer recorded on `request`, or empty.
    pub fn of<T>(request: &tonic::Request<T>) -> String {
        request
            .extensions()
            .get::<Caller>()
            .map(|c| c.0.clone())
            .unwrap_or_default()
    }
}
