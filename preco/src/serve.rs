//! What every preco server shares: a listener (port 0 picks a free one; the
//! bound address is printed as the first line on stdout), grpc.health.v1 and
//! server reflection beside the service, a health-only plaintext listener
//! for orchestrators' probes, Prometheus metrics on their own port, the
//! security settings (TLS, tokens, limits; D26) and a graceful shutdown on
//! SIGTERM or Ctrl-C.

use anyhow::{Context, Result};
use clap::Args;
use preco_net::client::ClientSecurity;
use preco_net::exposure::Protection;
use preco_net::layers::{AuthLayer, AuthPolicy, RateLayer};
use preco_net::tls::TlsFiles;
use preco_net::token::{Secret, TokenSet};
use std::net::SocketAddr;
use std::path::PathBuf;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::Server;
use tower::layer::util::{Identity, Stack};

/// TLS and token settings, the same on every role and client.
#[derive(Args, Debug, Clone, Default)]
pub struct SecurityArgs {
    /// PEM certificate chain: the server's, and the client's for mutual TLS.
    #[arg(long, env = "PRECO_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "PRECO_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate: clients check servers against it (TLS on), and
    /// servers ask the cluster's nodes for certificates it signed.
    #[arg(long, env = "PRECO_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Server name clients check (default: the host they dial).
    #[arg(long, env = "PRECO_TLS_DOMAIN")]
    pub tls_domain: Option<String>,
    /// Bearer tokens, one per line: a server accepts all of them, a client
    /// sends the first (PRECO_TOKEN, when set, is used instead).
    #[arg(long, env = "PRECO_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
}

/// Settings of a listening role beside [`SecurityArgs`].
#[derive(Args, Debug, Clone, Default)]
pub struct ListenArgs {
    /// Serve beyond loopback without TLS and a token.
    #[arg(long, env = "PRECO_INSECURE")]
    pub insecure: bool,
    /// Plaintext address serving only grpc.health.v1, for probes that
    /// cannot speak TLS (Kubernetes' native gRPC probes, compose checks).
    #[arg(long, env = "PRECO_HEALTH_LISTEN")]
    pub health_listen: Option<String>,
}

/// `PRECO_TOKEN`, when set (tokens stay out of argument lists, which any
/// local user can read).
fn env_token() -> Result<Option<Secret>> {
    match std::env::var("PRECO_TOKEN") {
        Ok(v) if !v.trim().is_empty() => Ok(Some(Secret::new(&v, "PRECO_TOKEN")?)),
        _ => Ok(None),
    }
}

impl SecurityArgs {
    /// The TLS files.
    pub fn tls(&self) -> TlsFiles {
        TlsFiles {
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
            ca: self.tls_ca.clone(),
            domain: self.tls_domain.clone(),
        }
    }

    /// The tokens a server accepts: its token file, else `PRECO_TOKEN`.
    pub fn accepted_tokens(&self) -> Result<TokenSet> {
        if let Some(path) = &self.token_file {
            return Ok(TokenSet::read(path)?);
        }
        Ok(TokenSet::of(env_token()?.into_iter().collect()))
    }

    /// What a client presents and checks.
    pub fn client(&self) -> Result<ClientSecurity> {
        let token = match env_token()? {
            Some(t) => Some(t),
            None => match &self.token_file {
                Some(path) => TokenSet::read(path)?.first().cloned(),
                None => None,
            },
        };
        Ok(ClientSecurity {
            tls: self.tls().client()?,
            token,
        })
    }
}

/// A tonic server wearing the auth and rate layers.
pub type GuardedServer = Server<Stack<RateLayer, Stack<AuthLayer, Identity>>>;

/// How one server is protected, ready to bind and build.
pub struct Guard {
    tls: Option<tonic::transport::ServerTlsConfig>,
    auth: AuthPolicy,
    insecure: bool,
}

impl Guard {
    /// The guard of a server with `security`; `cluster_paths` are the
    /// service prefixes that need a client certificate under mutual TLS.
    pub fn new(
        security: &SecurityArgs,
        listen: &ListenArgs,
        cluster_paths: &[&str],
    ) -> Result<Guard> {
        let files = security.tls();
        Ok(Guard {
            tls: files.server()?,
            auth: AuthPolicy {
                tokens: security.accepted_tokens()?,
                mutual: files.mutual(),
                cluster_paths: cluster_paths.iter().map(|p| p.to_string()).collect(),
            },
            insecure: listen.insecure,
        })
    }

    /// Whether the server speaks TLS.
    pub fn tls(&self) -> bool {
        self.tls.is_some()
    }

    fn protection(&self) -> Protection {
        Protection {
            tls: self.tls.is_some(),
            token: !self.auth.tokens.is_empty(),
            insecure: self.insecure,
        }
    }

    /// The server builder: TLS, a trace span per rpc, then the auth layer
    /// and `rate`.
    pub fn server(
        &self,
        trace: fn(&tonic::codegen::http::Request<()>) -> tracing::Span,
        rate: RateLayer,
    ) -> Result<GuardedServer> {
        let mut builder = Server::builder();
        if let Some(tls) = &self.tls {
            builder = builder.tls_config(tls.clone()).context("TLS settings")?;
        }
        Ok(builder
            .trace_fn(trace)
            .layer(AuthLayer::new(self.auth.clone()))
            .layer(rate))
    }
}

/// Resolves when the process gets SIGTERM or SIGINT. The handler is
/// installed when this is called, not when the future is first polled, so
/// a signal that arrives while the server is still starting is not lost.
/// Call it inside the runtime.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    let interrupt = tokio::signal::ctrl_c();
    async move {
        #[cfg(unix)]
        if let Some(mut term) = term {
            tokio::select! {
                _ = term.recv() => {}
                _ = interrupt => {}
            }
            tracing::info!("shutdown signal received");
            return;
        }
        let _ = interrupt.await;
        tracing::info!("shutdown signal received");
    }
}

/// Binds `addr`, refuses it if it leaves loopback unprotected, and
/// announces the bound address on stdout.
pub async fn bind(
    addr: &str,
    role: &str,
    guard: &Guard,
) -> Result<(TcpListenerStream, SocketAddr)> {
    let listener = TcpListener::bind(addr)
        .await
        .with_context(|| format!("--listen {addr}: cannot bind"))?;
    let local = listener.local_addr()?;
    preco_net::exposure::check("--listen", local, guard.protection())?;
    println!("{role} listening on {local}");
    tracing::info!(%local, role, "listening");
    Ok((TcpListenerStream::new(listener), local))
}

/// Starts the Prometheus exporter on `addr` (`/metrics`), if given.
pub fn metrics(addr: Option<&str>) -> Result<()> {
    if let Some(addr) = addr {
        let socket: SocketAddr = addr
            .parse()
            .with_context(|| format!("--metrics {addr}: not a socket address"))?;
        metrics_exporter_prometheus::PrometheusBuilder::new()
            .with_http_listener(socket)
            .install()
            .with_context(|| format!("--metrics {addr}: cannot start the exporter"))?;
        tracing::info!(%socket, "metrics on /metrics");
    }
    Ok(())
}

/// The health and reflection services; `serving` are the service names
/// health reports as SERVING.
pub async fn standard_services(
    serving: &[&str],
) -> Result<(
    tonic_health::server::HealthReporter,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
)> {
    let (reporter, health) = tonic_health::server::health_reporter();
    for name in serving {
        reporter
            .set_service_status(*name, tonic_health::ServingStatus::Serving)
            .await;
    }
    reporter
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(preco_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("reflection service")?;
    Ok((reporter, health, reflection))
}

/// Serves only `health`, in plaintext, on `addr` until `stop` changes
/// (`--health-listen`).
pub async fn serve_health(
    addr: &str,
    health: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> Result<tokio::task::JoinHandle<()>> {
    let listener = TcpListener::bind(addr)
        .await
        .with_context(|| format!("--health-listen {addr}: cannot bind"))?;
    tracing::info!(local = %listener.local_addr()?, "health on");
    let incoming = TcpListenerStream::new(listener);
    Ok(tokio::spawn(async move {
        let served = Server::builder()
            .add_service(health)
            .serve_with_incoming_shutdown(incoming, async move {
                let _ = stop.changed().await;
            })
            .await;
        if let Err(e) = served {
            tracing::warn!(error = %e, "health listener stopped");
        }
    }))
}
