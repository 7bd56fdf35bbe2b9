//! The service's accept loop (issue 13): no client, however many sockets it opens or however
//! slowly it sends, can take the API (and with it abort) away from the operator.
//!
//! - At most [`limits::MAX_CONNECTIONS`] connections are served at once. The last
//!   [`limits::RESERVED_CONNECTIONS`] of them serve only the requests that stop emission or
//!   say what the rig is doing ([`is_reserved`]): abort, stop and status; anything else on such
//!   a connection gets 503 and the connection is closed. Beyond that a new connection is closed
//!   at once, so its file descriptor is free again.
//! - A connection must deliver a complete request head within [`limits::HEADER_TIMEOUT_S`] of
//!   opening or of its previous response, so idle and half-sent connections are closed (the
//!   body has its own limit in [`super::guard`]).
//! - An accept error (the process is out of file descriptors) is logged once per second and
//!   the loop goes on: the next accept may succeed.
//!
//! Each request carries the peer's address as a [`Peer`] extension (the token check rate-limits
//! per address). On shutdown the loop stops accepting and every connection finishes its
//! in-flight request and closes.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use allphotons_config::limits;
use axum::body::Body;
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;

use super::error::ApiError;

/// Who sent a request.
#[derive(Debug, Clone, Copy)]
pub struct Peer {
    /// The client's address.
    pub addr: SocketAddr,
}

/// Whether a request may use a reserved connection: it stops emission or reads the state.
pub fn is_reserved(method: &Method, path: &str) -> bool {
    matches!(
        (method.as_str(), path),
        (
            "POST",
            "/api/stop" | "/api/acquisitions/current/abort" | "/api/scans/current/abort"
        ) | ("GET", "/api/status")
    )
}

fn connections_exhausted() -> Response {
    let mut r = ApiError::unavailable(format!(
        "all {} connections are taken; this one is reserved for stopping emission (POST \
         /api/stop, the abort endpoints) and GET /api/status; try again shortly",
        limits::MAX_CONNECTIONS
    ))
    .into_response();
    r.headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    *r.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
    super::guard::with_security_headers(r)
}

/// Serves `app` on `listener` until `stop` becomes true; then waits for open connections to
/// finish their requests.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let general = Arc::new(Semaphore::new(
        limits::MAX_CONNECTIONS - limits::RESERVED_CONNECTIONS,
    ));
    let reserved = Arc::new(Semaphore::new(limits::RESERVED_CONNECTIONS));
    let mut connections = JoinSet::new();
    let mut last_accept_error: Option<Instant> = None;
    let mut refused_since_log = 0u64;
    let mut last_refused_log: Option<Instant> = None;
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            _ = stop.wait_for(|s| *s) => break,
        };
        // Reap finished connection tasks so the set stays as small as the live connections.
        while connections.try_join_next().is_some() {}
        let (stream, addr) = match accepted {
            Ok(a) => a,
            Err(error) => {
                if last_accept_error.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    last_accept_error = Some(Instant::now());
                    tracing::warn!(message = "Accepting a connection failed; going on.", %error);
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
                continue;
            }
        };
        let (permit, reserved_only) = match general.clone().try_acquire_owned() {
            Ok(p) => (p, false),
            Err(_) => match reserved.clone().try_acquire_owned() {
                Ok(p) => (p, true),
                Err(_) => {
                    drop(stream);
                    refused_since_log += 1;
                    if last_refused_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
                        last_refused_log = Some(Instant::now());
                        tracing::warn!(
                            message = "Connection limit reached; closing new connections.",
                            limit = limits::MAX_CONNECTIONS,
                            closed = refused_since_log,
                            last_peer = %addr
                        );
                        refused_since_log = 0;
                    }
                    continue;
                }
            },
        };
        let _ = stream.set_nodelay(true);
        let app = app.clone();
        let mut stop = stop.clone();
        connections.spawn(async move {
            let _permit = permit;
            let service = hyper::service::service_fn(move |mut request: hyper::Request<_>| {
                let mut app = app.clone();
                async move {
                    if reserved_only && !is_reserved(request.method(), request.uri().path()) {
                        return Ok::<_, std::convert::Infallible>(connections_exhausted());
                    }
                    request.extensions_mut().insert(Peer { addr });
                    let request = request.map(Body::new);
                    tower_service::Service::call(&mut app, request).await
                }
            });
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(Duration::from_secs_f64(limits::HEADER_TIMEOUT_S))
                .max_buf_size(64 * 1024);
            let connection = builder.serve_connection(TokioIo::new(stream), service);
            tokio::pin!(connection);
            let stopping = async {
                // The guard `wait_for` returns must not live across the await below.
                let _ = stop.wait_for(|s| *s).await.map(|_| ());
            };
            tokio::select! {
                _ = connection.as_mut() => {}
                _ = stopping => {
                    connection.as_mut().graceful_shutdown();
                    let _ = connection.await;
                }
            }
        });
    }
    drop(listener);
    while connections.join_next().await.is_some() {}
    Ok(())
}
