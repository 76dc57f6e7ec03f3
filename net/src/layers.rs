//! The tower layers every preco server wears, outermost first:
//! [`AuthLayer`] (who is calling) and [`RateLayer`] (how often they may
//! call the rpcs that start work). Both answer a refusal as a gRPC status
//! without reaching the service, and count it in
//! `preco_rejected_messages_total{reason}`.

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

/// Checks the bearer token (and, on the cluster services, the client
/// certificate) of every request, and records the [`Caller`].
#[derive(Clone, Debug)]
pub struct AuthLayer {
    policy: Arc<AuthPolicy>,
}

impl AuthLayer {
    /// A layer enforcing `policy`.
    pub fn new(policy: AuthPolicy) -> AuthLayer {
        AuthLayer {
            policy: Arc::new(policy),
        }
    }
}

impl<S> Layer<S> for AuthLayer {
    type Service = Auth<S>;
    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            policy: self.policy.clone(),
        }
    }
}

/// The service [`AuthLayer`] makes.
#[derive(Clone, Debug)]
pub struct Auth<S> {
    inner: S,
    policy: Arc<AuthPolicy>,
}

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

impl<S, B, R> Service<http::Request<B>> for Auth<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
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
        match self.policy.admit(&request) {
            Ok(caller) => {
                request.extensions_mut().insert(caller);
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

/// Limits calls of some rpcs to `per_minute` per caller (a token bucket
/// holding at most `per_minute` calls, refilled continuously).
#[derive(Clone, Debug)]
pub struct RateLayer {
    state: Arc<RateState>,
}

#[derive(Debug)]
struct RateState {
    paths: Vec<String>,
    per_minute: u32,
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLayer {
    /// Limits `paths` (full rpc paths) to `per_minute` calls per caller;
    /// 0 means no limit.
    pub fn new(paths: Vec<String>, per_minute: u32) -> RateLayer {
        RateLayer {
            state: Arc::new(RateState {
                paths,
                per_minute,
                buckets: Mutex::new(HashMap::new()),
            }),
        }
    }
}

impl RateState {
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

impl<S> Layer<S> for RateLayer {
    type Service = Rate<S>;
    fn layer(&self, inner: S) -> Rate<S> {
        Rate {
            inner,
            state: self.state.clone(),
        }
    }
}

/// The service [`RateLayer`] makes.
#[derive(Clone, Debug)]
pub struct Rate<S> {
    inner: S,
    state: Arc<RateState>,
}

impl<S, B, R> Service<http::Request<B>> for Rate<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    B: Send + 'static,
    R: Default + Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let path = request.uri().path();
        let limited = self.state.per_minute > 0 && self.state.paths.iter().any(|p| p == path);
        if limited {
            let caller = request
                .extensions()
                .get::<Caller>()
                .map(|c| c.0.clone())
                .unwrap_or_default();
            if !self.state.take(&caller, Instant::now()) {
                let status = Status::resource_exhausted(format!(
                    "{path}: more than {} calls per minute from {}",
                    self.state.per_minute,
                    if caller.is_empty() {
                        "this caller"
                    } else {
                        &caller
                    }
                ));
                return Box::pin(std::future::ready(Ok(reject(status, "rate_limited"))));
            }
        }
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        Box::pin(inner.call(request))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_bucket_refuses_past_its_rate_and_refills_over_time() {
        let s = RateState {
            paths: vec![],
            per_minute: 3,
            buckets: Mutex::new(HashMap::new()),
        };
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
