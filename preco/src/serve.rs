//! What every preco server shares: a listener (port 0 picks a free one; the
//! bound address is printed as the first line on stdout), grpc.health.v1 and
//! server reflection beside the service, Prometheus metrics on their own
//! port, and a graceful shutdown on SIGTERM or Ctrl-C.

use anyhow::{Context, Result};
use std::net::SocketAddr;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

/// Resolves when the process gets SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
    tracing::info!("shutdown signal received");
}

/// Binds `addr` and announces the bound address on stdout.
pub async fn bind(addr: &str, role: &str) -> Result<(TcpListenerStream, SocketAddr)> {
    let listener = TcpListener::bind(addr)
        .await
        .with_context(|| format!("--listen {addr}: cannot bind"))?;
    let local = listener.local_addr()?;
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

/// A client channel to `addr` (`host:port` or a URL).
pub fn endpoint(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}
