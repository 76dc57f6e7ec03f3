//! `preco dashboard`: serves the web page over a directory of runs
//! (`preco_dashboard`, decisions D54).

use crate::serve::SecurityArgs;
use anyhow::{bail, Context, Result};
use clap::Args;
use preco_dashboard::jobs::CoordinatorAddress;
use preco_dashboard::{router, serve, DashboardConfig};
use std::path::PathBuf;
use std::process::ExitCode;

/// `preco dashboard` options.
#[derive(Args, Debug)]
pub struct DashboardArgs {
    /// The directory whose runs to show (searched 6 levels deep for
    /// metrics.csv).
    #[arg(long, default_value = "runs")]
    runs: PathBuf,
    /// Where to listen. Loopback only: the page is plain HTTP without
    /// tokens (reach it from elsewhere through an SSH tunnel).
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: String,
    /// Seconds between a page's reloads.
    #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(1..))]
    refresh: u32,
    /// Episode requests that may wait while one is drawn; beyond them a
    /// request is answered 503 busy.
    #[arg(long, default_value_t = DashboardConfig::new(PathBuf::new()).max_waiting)]
    max_waiting: usize,
    /// A coordinator whose jobs `/jobs` lists (TLS and token from the
    /// flags below, as for `preco jobs`).
    #[arg(long)]
    coordinator: Option<String>,
    #[command(flatten)]
    security: SecurityArgs,
}

pub fn dashboard(a: DashboardArgs) -> Result<ExitCode> {
    let mut config = DashboardConfig::new(a.runs.clone());
    config.refresh_s = a.refresh;
    config.max_waiting = a.max_waiting;
    if let Some(address) = &a.coordinator {
        config.coordinator = Some(CoordinatorAddress {
            address: address.clone(),
            security: a.security.client()?,
        });
    }
    let app = router(config).with_context(|| format!("--runs {}", a.runs.display()))?;
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let shutdown = crate::serve::shutdown_signal();
        let listener = tokio::net::TcpListener::bind(&a.listen)
            .await
            .with_context(|| format!("--listen {}: cannot bind", a.listen))?;
        let local = listener.local_addr()?;
        // D54: no TLS or tokens here, so nothing beyond loopback (D26).
        if !local.ip().is_loopback() {
            bail!(
                "--listen {}: the dashboard serves plain HTTP without tokens, so it listens on loopback only (use an SSH tunnel to reach it)",
                a.listen
            );
        }
        println!("dashboard listening on http://{local}/ (runs in {})", a.runs.display());
        tracing::info!(%local, runs = %a.runs.display(), "dashboard listening");
        serve(listener, app, shutdown).await?;
        tracing::info!("dashboard stopped");
        Ok(ExitCode::SUCCESS)
    })
}
