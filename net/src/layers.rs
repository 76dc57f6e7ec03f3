//! The tower layers every preco server wears, outermost first:
//! [`AuthLayer`] (who is calling) and [`RateLayer`] (how often they may
//! call the rpcs that start work). Both are a [`GateLayer`] over a
//! [`Check`]: a refusal is answered as a gRPC status without reaching the
//! service, and counted in `preco_rejected_messages_total{reason}`.

use crate::token::TokenSet;
use crate::Caller;
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};
use tonic::Status;
use tower::{Layer, Service};

type BoxFuture<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

fn reject<B: Default>(status: Status, reason: &'static str) -> http::Response<B> {
    metrics::counter!("preco_rejected_messages_total", "service" => "auth", "reason" => reason)
        .increment(1);
    status.into_http()
}

/// What [`AuthLayer`] asks of a request.
#[derive(Clone, Debug, Default)]
pub struct AuthPolicy {
    /// Accepted bearer tokens; empty asks for none.
    pub tokens: TokenSet,
    /// Whether the cluster services need a client certificate (the server
    /// has a CA: mutual TLS).
    pub mutual: bool,
    /// Path prefixes of the cluster services (`/preco.v1.Cluster/`).
    pub cluster_paths: Vec<String>,
}

/// Paths any caller may reach: the health service, which says only
/// SERVING or NOT_SERVING (orchestrators' probes carry no token).
const OPEN_PATHS: [&str; 1] = ["/grpc.health.v1.Health/"];

/// A request check: admits the request (and may note things on it, such
/// as the [`Caller`]) or refuses it with a status and a metric reason.
pub trait Check: Send + Sync + 'static {
    /// Admits or refuses `request`.
    fn check<B>(&self, request: &mut http::Request<B>) -> Result<(), (Status, &'static str)>;
}

/// A layer that runs a [`Check`] before the service.
#[derive(Debug)]
pub struct GateLayer<C> {
    check: Arc<C>,
}

impl<C> Clone for GateLayer<C> {
    fn clone(&self) -> Self {
        GateLayer {
            check: self.check.clone(),
        }
    }
}

impl<C: Check> GateLayer<C> {
    /// A layer running `check`.
    pub fn new(check: C) -> GateLayer<C> {
        GateLayer {
            check: Arc::new(check),
        }
    }
}

impl<S, C> Layer<S> for GateLayer<C> {
    type Service = Gate<S, C>;
    fn layer(&self, inner: S) -> Gate<S, C> {
        Gate {
            inner,
            check: self.check.clone(),
        }
    }
}

/// The service a [`GateLayer`] makes.
#[derive(Debug)]
pub struct Gate<S, C> {
    inner: S,
    check: Arc<C>,
}

impl<S: Clone, C> Clone for Gate<S, C> {
    fn clone(&self) -> Self {
        Gate {
            inner: self.inner.clone(),
            check: self.check.clone(),
        }
    }
}

impl<S, C, B, R> Service<http::Request<B>> for Gate<S, C>
where
    S: Service<http::Request<B>, Response = http::Response<R>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    C: Check,
    B: Send + 'static,
    R: Default + Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        match self.check.check(&mut request) {
            Ok(()) => {
                // The clone-and-swap keeps the service polled ready in use.
                let clone = self.inner.clone();
                let mut inner = std::mem::replace(&mut self.inner, clone);
                Box::pin(inner.call(request))
            }
            Err((status, reason)) => {
                tracing::warn!(path = %request.uri().path(), reason, "request refused");
                Box::pin(std::future::ready(Ok(reject(status, reason))))
            }
        }
    }
}

/// Checks the bearer token (and, on the cluster services, the client
/// certificate) of every request, and records the [`Caller`].
pub type AuthLayer = GateLayer<AuthPolicy>;

/// Limits some rpcs' calls per caller ([`RateLimit`]).
pub type RateLayer = GateLayer<RateLimit>;

impl AuthPolicy {
    /// The caller `request` proves to be, or why not.
    fn admit<B>(&self, request: &http::Request<B>) -> Result<Caller, (Status, &'static str)> {
        let path = request.uri().path();
        if OPEN_PATHS.iter().any(|p| path.starts_with(p)) {
            return Ok(Caller::default());
        }
        if self.mutual
            && self
                .cluster_paths
                .iter()
                .any(|p| path.starts_with(p.as_str()))
        {
            let has_cert = request
                .extensions()
                .get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(TlsConnectInfo::peer_certs)
                .is_some_and(|c| !c.is_empty());
            if !has_cert {
                return Err((
                    Status::unauthenticated(format!(
                        "{path}: the cluster services need a client certificate signed by the cluster's CA (--tls-cert, --tls-key)"
                    )),
                    "no_client_certificate",
                ));
            }
        }
        if self.tokens.is_empty() {
            return Ok(Caller::default());
        }
        let Some(header) = request.headers().get(http::header::AUTHORIZATION) else {
            return Err((
                Status::unauthenticated("no bearer token: pass --token-file or set PRECO_TOKEN"),
                "no_token",
            ));
        };
        let presented = header
            .to_str()
            .ok()
            .and_then(|h| h.strip_prefix("Bearer "))
            .unwrap_or("");
        match self.tokens.check(presented) {
            Some(name) => Ok(Caller(name)),
            None => Err((
                Status::unauthenticated("the bearer token is not accepted"),
                "bad_token",
            )),
        }
    }
}

impl Check for AuthPolicy {
    fn check<B>(&self, request: &mut http::Request<B>) -> Result<(), (Status, &'static str)> {
        let caller = self.admit(request)?;
        request.extensions_mut().insert(caller);
        Ok(())
    }
}

/// Limits calls of some rpcs to `per_minute` per caller (a token bucket
/// holding at most `per_minute` calls, refilled continuously).
#[derive(Debug)]
pub struct RateLimit {
    paths: Vec<String>,
    per_minute: u32,
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLimit {
    /// Limits `paths` (full rpc paths) to `per_minute` calls per caller;
    /// 0 means no limit.
    pub fn new(paths: Vec<String>, per_minute: u32) -> RateLimit {
        RateLimit {
            paths,
            per_minute,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one call from `caller`'s bucket; false when it is empty.
    fn take(&self, caller: &str, now: Instant) -> bool {
        let capacity = f64::from(self.per_minute);
        let mut buckets = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        let (level, last) = buckets.entry(caller.to_string()).or_insert((capacity, now));
        let refill = now.saturating_duration_since(*last).as_secs_f64() * capacity / 60.0;
        *level = (*level + refill).min(capacity);
        *last = now;
        if *level >= 1.0 {
            *level -= 1.0;
            true
        } else {
            false
        }
    }
}

impl Check for RateLimit {
    fn check<B>(&self, request: &mut http::Request<B>) -> Result<(), (Status, &'static str)> {
        let path = request.uri().path();
        if self.per_minute == 0 || !self.paths.iter().any(|p| p == path) {
            return Ok(());
        }
        let caller = request
            .extensions()
            .get::<Caller>()
            .map(|c| c.0.clone())
            .unwrap_or_default();
        if self.take(&caller, Instant::now()) {
            return Ok(());
        }
        Err((
            Status::resource_exhausted(format!(
                "{path}: more than {} calls per minute from {}",
                self.per_minute,
                if caller.is_empty() {
                    "this caller"
                } else {
                    &caller
                }
            )),
            "rate_limited",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_bucket_refuses_past_its_rate_and_refills_over_time() {
        let s = RateLimit::new(vec![], 3);
        let t0 = Instant::now();
        assert!(s.take("a", t0) && s.take("a", t0) && s.take("a", t0));
        assert!(!s.take("a", t0), "a fourth call in the same instant");
        assert!(s.take("b", t0), "callers have their own buckets");
        assert!(
            !s.take("a", t0 + Duration::from_secs(10)),
            "10 s refill 0.5 calls"
        );
        assert!(
            s.take("a", t0 + Duration::from_secs(25)),
            "25 s more refill one"
        );
    }
}
