//! Client channels: TLS when the node has a CA, and the bearer token on
//! every call. Actors, learners and the CLI all open their channels here.

use crate::token::Secret;
use crate::NetError;
use std::time::Duration;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

/// How a client proves itself and checks its server.
#[derive(Clone, Debug, Default)]
pub struct ClientSecurity {
    /// TLS (with the client's certificate where it has one).
    pub tls: Option<ClientTlsConfig>,
    /// The bearer token sent on every call.
    pub token: Option<Secret>,
}

/// Adds `authorization: Bearer …` to every request.
#[derive(Clone, Debug)]
pub struct TokenInterceptor(Option<Secret>);

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(token) = &self.0 {
            let value = format!("Bearer {}", token.expose())
                .parse()
                .map_err(|_| tonic::Status::internal("the token is not a valid header value"))?;
            request.metadata_mut().insert("authorization", value);
        }
        Ok(request)
    }
}

/// The channel type every preco client uses.
pub type AuthChannel = InterceptedService<Channel, TokenInterceptor>;

/// `addr` as a URL: `host:port` gets `https://` with TLS and `http://`
/// without; a URL is kept.
pub fn url(addr: &str, tls: bool) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else if tls {
        format!("https://{addr}")
    } else {
        format!("http://{addr}")
    }
}

fn endpoint(address: &str, security: &ClientSecurity) -> Result<Endpoint, NetError> {
    let bad = |message: String| NetError::Address {
        address: address.to_string(),
        message,
    };
    let mut endpoint = Endpoint::from_shared(url(address, security.tls.is_some()))
        .map_err(|e| bad(e.to_string()))?
        .connect_timeout(Duration::from_secs(3))
        .tcp_nodelay(true);
    if let Some(tls) = &security.tls {
        endpoint = endpoint
            .tls_config(tls.clone())
            .map_err(|e| bad(format!("TLS: {e}")))?;
    }
    Ok(endpoint)
}

/// A channel to `address` that connects on first use (and again after a
/// failure).
pub fn channel(address: &str, security: &ClientSecurity) -> Result<AuthChannel, NetError> {
    let channel = endpoint(address, security)?.connect_lazy();
    Ok(InterceptedService::new(
        channel,
        TokenInterceptor(security.token.clone()),
    ))
}

/// A channel to `address`, connected now.
pub async fn connect(address: &str, security: &ClientSecurity) -> Result<AuthChannel, NetError> {
    let channel = endpoint(address, security)?
        .connect()
        .await
        .map_err(|e| NetError::Address {
            address: address.to_string(),
            message: format!("cannot connect: {}", error_chain(&e)),
        })?;
    Ok(InterceptedService::new(
        channel,
        TokenInterceptor(security.token.clone()),
    ))
}

/// An error with its sources, `a: b: c` (tonic's transport errors say
/// little at the top).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut source = e.source();
    while let Some(inner) = source {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        source = inner.source();
    }
    s
}
