//! A server that listens beyond loopback must be private: TLS and a token,
//! or the operator's explicit `--insecure` (D26). Health-only listeners are
//! exempt: they answer nothing but SERVING or NOT_SERVING.

use crate::NetError;
use std::net::{IpAddr, SocketAddr};

/// What protects a listener.
#[derive(Clone, Copy, Debug)]
pub struct Protection {
    /// It speaks TLS.
    pub tls: bool,
    /// It asks for a token.
    pub token: bool,
    /// The operator accepted the risk (`--insecure`).
    pub insecure: bool,
}

/// Whether `ip` is loopback (127.0.0.0/8, ::1, or ::ffff:127.x).
pub fn is_loopback(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => v4.is_loopback(),
        IpAddr::V6(v6) => {
            v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback())
        }
    }
}

/// Refuses to expose an unprotected listener at `addr` (`flag` names the
/// setting in the message).
pub fn check(flag: &str, addr: SocketAddr, p: Protection) -> Result<(), NetError> {
    if is_loopback(addr.ip()) || (p.tls && p.token) {
        return Ok(());
    }
    if p.insecure {
        tracing::warn!(%addr, tls = p.tls, token = p.token, "listening beyond loopback without TLS and a token (--insecure)");
        return Ok(());
    }
    let missing = match (p.tls, p.token) {
        (false, false) => "TLS (--tls-cert, --tls-key) and a token (--token-file)",
        (false, true) => "TLS (--tls-cert, --tls-key)",
        _ => "a token (--token-file or PRECO_TOKEN)",
    };
    Err(NetError::Address {
        address: format!("{flag} {addr}"),
        message: format!(
            "not a loopback address, and the server has no {missing}; add them, or pass --insecure to serve it unprotected"
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const NONE: Protection = Protection {
        tls: false,
        token: false,
        insecure: false,
    };

    #[test]
    fn loopback_needs_nothing_and_other_addresses_need_tls_and_a_token() {
        let lo: SocketAddr = "127.0.0.1:1".parse().unwrap();
        let lo6: SocketAddr = "[::1]:1".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:1".parse().unwrap();
        assert!(check("--listen", lo, NONE).is_ok());
        assert!(check("--listen", lo6, NONE).is_ok());
        let e = check("--listen", any, NONE).unwrap_err().to_string();
        assert!(
            e.contains("--listen 0.0.0.0:1") && e.contains("--insecure"),
            "{e}"
        );
        let tls_only = Protection { tls: true, ..NONE };
        assert!(check("--listen", any, tls_only)
            .unwrap_err()
            .to_string()
            .contains("token"));
        let both = Protection {
            tls: true,
            token: true,
            insecure: false,
        };
        assert!(check("--listen", any, both).is_ok());
        let insecure = Protection {
            insecure: true,
            ..NONE
        };
        assert!(check("--listen", any, insecure).is_ok());
    }
}
