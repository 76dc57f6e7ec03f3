//! TLS from PEM files (`--tls-cert`, `--tls-key`, `--tls-ca`).
//!
//! - A server with a certificate and key speaks TLS; with a CA as well it
//!   asks every client for a certificate signed by that CA. Asking is
//!   optional at the handshake, so users reach the job API with a token
//!   alone, and [`crate::layers::AuthLayer`] refuses the cluster services
//!   to a caller without one (mutual TLS between the cluster's nodes, D26).
//! - A client with a CA speaks TLS and checks the server against the CA;
//!   with a certificate and key it also presents them. One certificate may
//!   serve a node as server and as client.

use crate::NetError;
use std::path::{Path, PathBuf};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// The PEM files and names one node was given.
#[derive(Clone, Debug, Default)]
pub struct TlsFiles {
    /// Certificate chain (`--tls-cert`).
    pub cert: Option<PathBuf>,
    /// Private key (`--tls-key`).
    pub key: Option<PathBuf>,
    /// The CA that signs the cluster's certificates (`--tls-ca`).
    pub ca: Option<PathBuf>,
    /// Server name a client checks (`--tls-domain`; default: the host of
    /// the address it dials).
    pub domain: Option<String>,
}

fn read(flag: &'static str, path: &Path) -> Result<Vec<u8>, NetError> {
    let bytes = std::fs::read(path).map_err(|e| NetError::File {
        flag,
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if !String::from_utf8_lossy(&bytes).contains("-----BEGIN ") {
        return Err(NetError::File {
            flag,
            path: path.to_path_buf(),
            message: "not a PEM file (no -----BEGIN line)".into(),
        });
    }
    Ok(bytes)
}

impl TlsFiles {
    /// The certificate and key, read; both or neither.
    fn identity(&self) -> Result<Option<Identity>, NetError> {
        match (&self.cert, &self.key) {
            (Some(c), Some(k)) => Ok(Some(Identity::from_pem(
                read("--tls-cert", c)?,
                read("--tls-key", k)?,
            ))),
            (None, None) => Ok(None),
            (Some(_), None) => Err(NetError::Setting(
                "--tls-cert is given without --tls-key".into(),
            )),
            (None, Some(_)) => Err(NetError::Setting(
                "--tls-key is given without --tls-cert".into(),
            )),
        }
    }

    fn ca(&self) -> Result<Option<Certificate>, NetError> {
        self.ca
            .as_deref()
            .map(|p| read("--tls-ca", p).map(Certificate::from_pem))
            .transpose()
    }

    /// The server side: `None` without a certificate (plaintext).
    pub fn server(&self) -> Result<Option<ServerTlsConfig>, NetError> {
        let Some(identity) = self.identity()? else {
            if self.ca.is_some() {
                return Err(NetError::Setting(
                    "--tls-ca on a server needs --tls-cert and --tls-key".into(),
                ));
            }
            return Ok(None);
        };
        let mut config = ServerTlsConfig::new().identity(identity);
        if let Some(ca) = self.ca()? {
            config = config.client_ca_root(ca).client_auth_optional(true);
        }
        Ok(Some(config))
    }

    /// Whether a server built from these files asks clients for
    /// certificates.
    pub fn mutual(&self) -> bool {
        self.ca.is_some() && self.cert.is_some()
    }

    /// The client side: `None` without a CA (plaintext).
    pub fn client(&self) -> Result<Option<ClientTlsConfig>, NetError> {
        let identity = self.identity()?;
        let Some(ca) = self.ca()? else {
            return Ok(None);
        };
        let mut config = ClientTlsConfig::new().ca_certificate(ca);
        if let Some(identity) = identity {
            config = config.identity(identity);
        }
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        Ok(Some(config))
    }
}
