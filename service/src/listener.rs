//! The service's accept loop (issue 13): no client, however many sockets it opens or however
//! slowly it sends, can take the API (and with it abort) away from the operator.
//!
//! - At most [`limits::MAX_CONNECTIONS`] connections are served at once. A new connection
//!   beyond that closes the oldest *idle* one (no handler running for it: kept alive between
//!   requests, still sending its request head, or streaming events), so sockets left open by a
//!   client cannot keep a new one out. Only when every connection has a handler running does a
//!   new one get one of [`limits::RESERVED_CONNECTIONS`] reserved slots, which serve only the
//!   requests that stop emission or say what the rig is doing ([`is_reserved`]: abort, stop,
//!   status) and must send their head within a second; anything else there gets 503. Beyond
//!   that a new connection is closed at once, so its file descriptor is free again.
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
use tokio::sync::watch;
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

/// One served connection, as the accept loop sees it.
struct Slot {
    opened: Instant,
    /// Handlers running for it (0: idle, may be closed to make room).
    busy: Arc<std::sync::atomic::AtomicUsize>,
    /// Closes it.
    close: Arc<tokio::sync::Notify>,
    reserved: bool,
}

/// The live connections.
#[derive(Default)]
struct Slots {
    next_id: u64,
    open: std::collections::BTreeMap<u64, Slot>,
}

impl Slots {
    fn count(&self, reserved: bool) -> usize {
        self.open
            .values()
            .filter(|s| s.reserved == reserved)
            .count()
    }

    /// Closes the oldest idle general connection; whether there was one.
    fn evict_idle(&mut self) -> bool {
        let oldest = self
            .open
            .iter()
            .filter(|(_, s)| !s.reserved && s.busy.load(std::sync::atomic::Ordering::SeqCst) == 0)
            .min_by_key(|(_, s)| s.opened)
            .map(|(id, _)| *id);
        match oldest.and_then(|id| self.open.remove(&id)) {
            Some(slot) => {
                slot.close.notify_one();
                true
            }
            None => false,
        }
    }
}

/// Counts a running handler while alive.
struct Busy(Arc<std::sync::atomic::AtomicUsize>);

impl Busy {
    fn new(counter: &Arc<std::sync::atomic::AtomicUsize>) -> Self {
        counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Self(Arc::clone(counter))
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}

/// Serves `app` on `listener` until `stop` becomes true; then waits for open connections to
/// finish their requests.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let slots = Arc::new(std::sync::Mutex::new(Slots::default()));
    let mut connections = JoinSet::new();
    let mut last_accept_error: Option<Instant> = None;
    let mut refused_since_log = 0u64;
    let mut evicted_since_log = 0u64;
    let mut last_limit_log: Option<Instant> = None;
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
        let busy = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let close = Arc::new(tokio::sync::Notify::new());
        let admitted = {
            let mut s = slots.lock().unwrap_or_else(|p| p.into_inner());
            let reserved = if s.count(false) < limits::MAX_CONNECTIONS {
                Some(false)
            } else if s.evict_idle() {
                evicted_since_log += 1;
                Some(false)
            } else if s.count(true) < limits::RESERVED_CONNECTIONS {
                Some(true)
            } else {
                None
            };
            reserved.map(|reserved| {
                let id = s.next_id;
                s.next_id += 1;
                s.open.insert(
                    id,
                    Slot {
                        opened: Instant::now(),
                        busy: Arc::clone(&busy),
                        close: Arc::clone(&close),
                        reserved,
                    },
                );
                (id, reserved)
            })
        };
        if (admitted.is_none() || evicted_since_log > 0)
            && last_limit_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(10))
        {
            last_limit_log = Some(Instant::now());
            tracing::warn!(
                message = "Connection limit reached (summary of the last 10 s).",
                limit = limits::MAX_CONNECTIONS,
                idle_closed = evicted_since_log,
                refused = refused_since_log + u64::from(admitted.is_none()),
                last_peer = %addr
            );
            refused_since_log = 0;
            evicted_since_log = 0;
        }
        let Some((id, reserved_only)) = admitted else {
            refused_since_log += 1;
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let app = app.clone();
        let mut stop = stop.clone();
        let slots = Arc::clone(&slots);
        connections.spawn(async move {
            let service = hyper::service::service_fn(move |mut request: hyper::Request<_>| {
                let mut app = app.clone();
                let busy = Busy::new(&busy);
                async move {
                    let _busy = busy;
                    if reserved_only && !is_reserved(request.method(), request.uri().path()) {
                        return Ok::<_, std::convert::Infallible>(connections_exhausted());
                    }
                    request.extensions_mut().insert(Peer { addr });
                    let request = request.map(Body::new);
                    tower_service::Service::call(&mut app, request).await
                }
            });
            let header_timeout = if reserved_only {
                Duration::from_secs(1)
            } else {
                Duration::from_secs_f64(limits::HEADER_TIMEOUT_S)
            };
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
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
                _ = close.notified() => {
                    // Closed to make room: an idle connection ends at once; one whose head is
                    // half-sent gets no more time than a second.
                    connection.as_mut().graceful_shutdown();
                    let _ = tokio::time::timeout(Duration::from_secs(1), connection).await;
                }
            }
            slots
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .open
                .remove(&id);
        });
    }
    drop(listener);
    while connections.join_next().await.is_some() {}
    Ok(())
}
