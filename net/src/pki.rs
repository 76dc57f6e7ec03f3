//! A private PKI for one cluster (`preco pki`): a CA, one node certificate
//! for the given host names and addresses (server and client: mutual TLS),
//! and bearer tokens, written once into a folder and kept on later runs so
//! restarts never rotate them.
//!
//! Files: `ca.crt`, `ca.key`, `tls.crt`, `tls.key`, `token` (the cluster's
//! nodes send it), `user-token` (for `preco submit`), and `tokens` (both:
//! what servers accept).

use crate::NetError;
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
use std::path::{Path, PathBuf};

/// What [`ensure`] found or made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Every file was there and was kept.
    Kept,
    /// The files were made now.
    Made,
}

const FILES: [&str; 7] = [
    "ca.crt",
    "ca.key",
    "tls.crt",
    "tls.key",
    "token",
    "user-token",
    "tokens",
];

fn fail(path: &Path, message: impl std::fmt::Display) -> NetError {
    NetError::File {
        flag: "--out",
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// 32 random bytes from the OS, as hex (a token).
fn random_token(dir: &Path) -> Result<String, NetError> {
    use std::io::Read as _;
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| fail(dir, format!("reading /dev/urandom: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

fn write(dir: &Path, name: &str, text: &str, private: bool) -> Result<PathBuf, NetError> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| fail(&path, e))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = if private { 0o600 } else { 0o644 };
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode))
            .map_err(|e| fail(&path, e))?;
    }
    Ok(path)
}

/// Makes the PKI in `dir` for `hosts` (DNS names or IP addresses), unless
/// every file is already there. A folder holding only some of them is an
/// error (it would mix two PKIs).
pub fn ensure(dir: &Path, hosts: &[String]) -> Result<Outcome, NetError> {
    let present: Vec<&str> = FILES
        .iter()
        .copied()
        .filter(|f| dir.join(f).exists())
        .collect();
    if present.len() == FILES.len() {
        return Ok(Outcome::Kept);
    }
    if !present.is_empty() {
        return Err(fail(
            dir,
            format!(
                "holds {} but not {}: remove the folder to make a new PKI",
                present.join(", "),
                FILES
                    .iter()
                    .filter(|f| !present.contains(f))
                    .copied()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    if hosts.is_empty() {
        return Err(NetError::Setting(
            "--hosts: give at least one host name".into(),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| fail(dir, e))?;
    let rc = |e: rcgen::Error| fail(dir, format!("certificate: {e}"));
    let ca_key = KeyPair::generate().map_err(rc)?;
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).map_err(rc)?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "preco cluster CA");
    let ca_cert = ca_params.self_signed(&ca_key).map_err(rc)?;
    let ca_key_pem = ca_key.serialize_pem();
    let issuer = Issuer::new(ca_params, ca_key);
    let node_key = KeyPair::generate().map_err(rc)?;
    let mut node_params = CertificateParams::new(hosts.to_vec()).map_err(rc)?;
    node_params
        .distinguished_name
        .push(DnType::CommonName, "preco node");
    let node_cert = node_params.signed_by(&node_key, &issuer).map_err(rc)?;
    let cluster = random_token(dir)?;
    let user = random_token(dir)?;
    write(dir, "ca.crt", &ca_cert.pem(), false)?;
    write(dir, "ca.key", &ca_key_pem, true)?;
    write(dir, "tls.crt", &node_cert.pem(), false)?;
    write(dir, "tls.key", &node_key.serialize_pem(), true)?;
    write(dir, "token", &format!("{cluster}\n"), true)?;
    write(dir, "user-token", &format!("{user}\n"), true)?;
    write(
        dir,
        "tokens",
        &format!("# the cluster's nodes\n{cluster}\n# users\n{user}\n"),
        true,
    )?;
    Ok(Outcome::Made)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pki_is_made_once_and_kept_and_a_partial_one_is_refused() {
        let dir = std::env::temp_dir().join(format!("preco-net-pki-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
        assert_eq!(ensure(&dir, &hosts).unwrap(), Outcome::Made);
        let cert = std::fs::read(dir.join("tls.crt")).unwrap();
        assert_eq!(ensure(&dir, &hosts).unwrap(), Outcome::Kept);
        assert_eq!(std::fs::read(dir.join("tls.crt")).unwrap(), cert);
        let tokens = crate::token::TokenSet::read(&dir.join("tokens")).unwrap();
        let user = std::fs::read_to_string(dir.join("user-token")).unwrap();
        assert_eq!(tokens.check(user.trim()).as_deref(), Some("token-2"));
        let files = crate::tls::TlsFiles {
            cert: Some(dir.join("tls.crt")),
            key: Some(dir.join("tls.key")),
            ca: Some(dir.join("ca.crt")),
            domain: None,
        };
        assert!(files.server().unwrap().is_some() && files.client().unwrap().is_some());
        std::fs::remove_file(dir.join("token")).unwrap();
        let e = ensure(&dir, &hosts).unwrap_err().to_string();
        assert!(e.contains("not token"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
