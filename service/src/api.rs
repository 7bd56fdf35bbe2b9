//! The HTTP JSON API under `/api` (and `/metrics`): routes, the bearer-token check, request
//! parsing, the event stream.
//!
//! Handlers never touch a device: reads come from the controller's watch channels (newest
//! value only), commands go to the controller thread over its bounded queue and are answered
//! on a oneshot channel, and run-store reads run on `spawn_blocking`. The browser live view
//! (issue 7) will be mounted beside `/api` on the same router.

use std::convert::Infallible;
use std::net::IpAddr;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use allphotons_config::limits;

use allphotons_drivers::codec::spad::Mode;
use axum::body::Bytes;
use axum::extract::{Path, Request as HttpRequest, State};
use axum::http::{header, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::Stream;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{oneshot, watch};

use super::controller::{Command, Published, SnapshotView, Status};
use super::documents::DocumentHub;
use super::error::ApiError;
use super::guard::{self, AllowedHosts};
use super::listener::Peer;
use super::metrics;
use super::scans::{self, ScanView};
use allphotons_engine::acquire::until::Precision;
use allphotons_engine::acquire::Request;
use allphotons_runstore::RunStore;

/// What every handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The controller's queue.
    pub commands: SyncSender<Command>,
    /// The status, newest only.
    pub status: watch::Receiver<Arc<Status>>,
    /// The latest live snapshot, newest only.
    pub snapshot: watch::Receiver<Option<Arc<SnapshotView>>>,
    /// The current (or last) scan, newest only.
    pub scan: watch::Receiver<Option<Arc<ScanView>>>,
    /// The run store.
    pub store: RunStore,
    /// Bearer token every request must carry, if set.
    pub token: Option<Arc<str>>,
    /// Becomes true when the service shuts down (ends event streams).
    pub stopping: watch::Receiver<bool>,
    /// The names besides IP literals and `localhost` that `Host` may carry.
    pub allowed_hosts: AllowedHosts,
    /// Wrong-token attempts per client address (rate limit).
    pub token_failures: Arc<Mutex<TokenFailures>>,
    /// The event-model documents, live (`/api/documents`).
    pub documents: DocumentHub,
}

/// Wrong-token attempts per client address in the current one-minute window: at most
/// [`limits::MAX_BAD_TOKENS_PER_MINUTE`] are answered 401, the rest (and every other request
/// from that address, right token or not, so the answers are no oracle) 429 until the window
/// ends. One log line per address and window, and one summary of the rest.
#[derive(Debug, Default)]
pub struct TokenFailures {
    by_peer: std::collections::HashMap<IpAddr, Failures>,
}

#[derive(Debug, Clone, Copy)]
struct Failures {
    since: Instant,
    /// Wrong tokens: guesses, which lock the address out past the limit.
    count: u32,
    /// Requests with no token at all: no guess, so never a lockout, but logged once too.
    missing: u32,
}

/// One minute.
const FAILURE_WINDOW: Duration = Duration::from_secs(60);

impl TokenFailures {
    /// Seconds until `peer` may try again, if it is locked out now.
    fn locked_out(&mut self, peer: IpAddr, now: Instant) -> Option<u64> {
        self.expire(now);
        let f = self.by_peer.get(&peer)?;
        (f.count >= limits::MAX_BAD_TOKENS_PER_MINUTE)
            .then(|| (FAILURE_WINDOW.saturating_sub(now - f.since)).as_secs() + 1)
    }

    /// Counts a refused request from `peer`, a wrong token (`guess`) or none; returns the
    /// refusals in this window, so the first one is logged and the rest summarised.
    fn fail(&mut self, peer: IpAddr, guess: bool, now: Instant) -> u32 {
        self.expire(now);
        let f = self.by_peer.entry(peer).or_insert(Failures {
            since: now,
            count: 0,
            missing: 0,
        });
        if guess {
            f.count = f.count.saturating_add(1);
        } else {
            f.missing = f.missing.saturating_add(1);
        }
        f.count.saturating_add(f.missing)
    }

    /// Ends windows older than a minute, with one summary line for each that saw more than
    /// one attempt; the map never holds more than the addresses of the last minute (and at
    /// most 4096 of them: the oldest go first).
    fn expire(&mut self, now: Instant) {
        let before = self.by_peer.len();
        self.by_peer.retain(|peer, f| {
            let keep = now - f.since < FAILURE_WINDOW;
            if !keep && f.count + f.missing > 1 {
                tracing::warn!(
                    message = "Wrong bearer tokens in the last minute (summary).",
                    peer = %peer,
                    attempts = f.count,
                    without_token = f.missing,
                    refused_with_429 = f.count.saturating_sub(limits::MAX_BAD_TOKENS_PER_MINUTE)
                );
            }
            keep
        });
        if self.by_peer.len() > 4096 {
            let mut oldest: Vec<(IpAddr, Instant)> =
                self.by_peer.iter().map(|(p, f)| (*p, f.since)).collect();
            oldest.sort_by_key(|(_, t)| *t);
            for (p, _) in oldest.into_iter().take(self.by_peer.len() - 4096) {
                self.by_peer.remove(&p);
            }
        }
        let _ = before;
    }
}

impl AppState {
    /// State over the controller's channels.
    pub fn new(
        commands: SyncSender<Command>,
        published: Published,
        store: RunStore,
        token: Option<String>,
        stopping: watch::Receiver<bool>,
        allowed_hosts: AllowedHosts,
    ) -> Self {
        Self {
            commands,
            status: published.status,
            snapshot: published.snapshot,
            scan: published.scan,
            documents: published.documents,
            store,
            token: token.map(Into::into),
            stopping,
            allowed_hosts,
            token_failures: Arc::default(),
        }
    }
}

/// The router: `/api/...`, `/metrics`, a JSON 404 for everything else, all behind the token
/// check when a token is set.
pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/api/status", get(status))
        .route("/api/devices", get(devices))
        .route("/api/acquisitions", post(start))
        .route("/api/acquisitions/current", get(current))
        .route("/api/acquisitions/current/abort", post(abort))
        .route("/api/stop", post(stop_emission))
        .route("/api/runs", get(runs))
        .route("/api/runs/{id}", get(run))
        .route("/api/scans", post(start_scan).get(list_scans))
        .route("/api/scans/current/abort", post(abort_scan))
        .route("/api/scans/{id}", get(scan_detail))
        .route("/api/snapshot", get(snapshot))
        .route("/api/events", get(events))
        .route("/api/documents", get(documents))
        .route("/metrics", get(metrics_text))
        .merge(super::live::routes())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            require_token,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.allowed_hosts.clone(),
            guard::check_request,
        ))
        .with_state(state)
}

/// Compares in time independent of where the first difference is.
pub(crate) fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn require_token(
    State(state): State<AppState>,
    request: HttpRequest,
    next: Next,
) -> Response {
    let Some(token) = &state.token else {
        return next.run(request).await;
    };
    let peer = request
        .extensions()
        .get::<Peer>()
        .map_or(IpAddr::from([0, 0, 0, 0]), |p| p.addr.ip());
    let locked = state
        .token_failures
        .lock()
        .map_or(None, |mut f| f.locked_out(peer, Instant::now()));
    if let Some(retry_s) = locked {
        let mut response = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            format!(
                "more than {} wrong tokens from {peer} in a minute; every request from there is \
                 refused for {retry_s} s",
                limits::MAX_BAD_TOKENS_PER_MINUTE
            ),
        )
        .into_response();
        if let Ok(v) = HeaderValue::from_str(&retry_s.to_string()) {
            response.headers_mut().insert(header::RETRY_AFTER, v);
        }
        return response;
    }
    let header_token = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, t)| t.trim().to_owned());
    // A browser cannot put a header on a link, an asset or an EventSource, so the token may
    // also come as `?token=` or as the cookie the live page's address sets (below).
    let from_query = query_token(request.uri());
    let given = header_token
        .or_else(|| from_query.clone())
        .or_else(|| cookie_token(request.headers()));
    match given.as_deref() {
        Some(t) if same_secret(t.as_bytes(), token.as_bytes()) => {
            // `/?token=T` (the address an operator opens): set the cookie and drop the token
            // from the address bar, so the page, its assets and its event stream carry it.
            if request.uri().path() == "/" && from_query.is_some() && cookie_safe(token) {
                return (
                    StatusCode::SEE_OTHER,
                    [
                        (header::LOCATION, "/".to_owned()),
                        (
                            header::SET_COOKIE,
                            format!("{TOKEN_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict"),
                        ),
                    ],
                )
                    .into_response();
            }
            next.run(request).await
        }
        _ => {
            let count = state
                .token_failures
                .lock()
                .map_or(1, |mut f| f.fail(peer, given.is_some(), Instant::now()));
            if count == 1 {
                tracing::warn!(
                    message = "Request refused: missing or wrong bearer token (further \
                               attempts from this address in the next minute are summarised).",
                    peer = %peer,
                    method = %request.method(),
                    path = %request.uri().path()
                );
            }
            let mut response = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "missing or wrong bearer token; send the header `Authorization: Bearer <token>` \
                 (from a browser: open `/?token=<token>` once, or add `?token=<token>` to the \
                 address) with the token the daemon was started with",
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            response
        }
    }
}

/// The cookie that carries the token for a browser (set by opening `/?token=T`).
pub const TOKEN_COOKIE: &str = "allphotons_token";

/// Whether `token` can be a cookie value as it is (RFC 6265 cookie-octets).
fn cookie_safe(token: &str) -> bool {
    token
        .bytes()
        .all(|b| (0x21..=0x7e).contains(&b) && !matches!(b, b'"' | b',' | b';' | b'\\'))
}

/// The token cookie's value, if the request has one.
pub(crate) fn cookie_token(headers: &axum::http::HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(k, _)| *k == TOKEN_COOKIE)
        .map(|(_, v)| v.to_owned())
}

/// The `token` query parameter, percent-decoded.
pub(crate) fn query_token(uri: &Uri) -> Option<String> {
    uri.query()?
        .split('&')
        .filter_map(|pair| pair.split_once('='))
        .find(|(k, _)| *k == "token")
        .map(|(_, v)| percent_decode(v))
}

/// Decodes `%XX` escapes and `+` (a space); a malformed escape is kept as it is.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        match b[i] {
            b'%' if i + 2 < b.len() => match (hex(b[i + 1]), hex(b[i + 2])) {
                (Some(h), Some(l)) => {
                    out.push((h * 16 + l) as u8);
                    i += 3;
                    continue;
                }
                _ => out.push(b'%'),
            },
            b'+' => out.push(b' '),
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

async fn not_found(method: Method, uri: Uri) -> ApiError {
    ApiError::not_found(format!(
        "no such endpoint: {method} {}; the endpoints are listed in the README (API section)",
        uri.path()
    ))
}

async fn method_not_allowed(method: Method, uri: Uri) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!(
            "{method} is not allowed on {}; the endpoints and their methods are listed in the \
             README (API section)",
            uri.path()
        ),
    )
}

/// Parses a JSON body strictly (unknown fields refused), naming the field at fault.
fn parse_body<T: DeserializeOwned>(bytes: &Bytes) -> Result<T, ApiError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let inner = e.inner().to_string();
        let quoted = |prefix: &str| {
            inner
                .strip_prefix(prefix)
                .and_then(|rest| rest.split('`').next())
                .map(str::to_owned)
        };
        let path = e.path().to_string();
        let field = quoted("unknown field `")
            .or_else(|| quoted("missing field `"))
            // Syntax errors have no field ("?" or the root ".").
            .or_else(|| {
                (e.inner().is_data() && path != "." && !path.contains('?')).then_some(path)
            });
        let what = match &field {
            Some(f) => format!("field `{f}`: {inner}"),
            None => inner.clone(),
        };
        let error = ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("bad JSON body: {what}; nothing was changed"),
        );
        match field {
            Some(f) => error.field(f),
            None => error,
        }
    })
}

/// Sends a command to the controller without waiting for queue space; awaits its answer.
async fn ask<T>(
    state: &AppState,
    make: impl FnOnce(oneshot::Sender<T>) -> Command,
) -> Result<T, ApiError> {
    let (tx, rx) = oneshot::channel();
    match state.commands.try_send(make(tx)) {
        Ok(()) => {}
        Err(TrySendError::Full(_)) => {
            return Err(ApiError::unavailable(
                "the device thread is busy with earlier requests; try again shortly",
            ))
        }
        Err(TrySendError::Disconnected(_)) => {
            return Err(ApiError::unavailable("the service is shutting down"))
        }
    }
    rx.await
        .map_err(|_| ApiError::unavailable("the service is shutting down"))
}

async fn status(State(state): State<AppState>) -> Json<Status> {
    Json(Status::clone(&state.status.borrow()))
}

async fn devices(State(state): State<AppState>) -> Json<serde_json::Value> {
    let s = state.status.borrow().clone();
    Json(json!({ "devices": s.devices, "laser": s.laser }))
}

/// `POST /api/acquisitions`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct StartBody {
    /// Longest acquisition time (emission on), s.
    duration_s: f64,
    /// Stop early at this many photons in the time window.
    #[serde(default)]
    photon_target: Option<f64>,
    /// Stop early once the live estimate is this precise, e.g. `mu-s-prime:2%`.
    #[serde(default)]
    until: Option<String>,
    /// AOTF wavelength, nm.
    wavelength_nm: f64,
    /// Laser power, percent.
    power_percent: f64,
    /// Camera frame period, us.
    #[serde(default = "default_exposure_us")]
    exposure_us: f64,
    /// `tcspc` (timing) or `counting` (photon counting).
    #[serde(default)]
    mode: ModeName,
    /// Keep every detection beside the histogram (`runs export ID --format photon-hdf5`);
    /// timing mode only.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    photon_mode: bool,
}

fn default_exposure_us() -> f64 {
    allphotons_engine::acquire::sim::DEFAULT_EXPOSURE_S * 1e6
}

#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
enum ModeName {
    #[default]
    Tcspc,
    Counting,
}

fn bad(field: &str, message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, message).field(field)
}

impl StartBody {
    fn request(&self) -> Result<Request, ApiError> {
        let d = self.duration_s;
        if !(d.is_finite() && d > 0.0 && d <= limits::MAX_ACQUISITION_S) {
            return Err(bad(
                "duration_s",
                format!(
                    "duration_s = {d} must be in (0, {}] s; nothing was changed",
                    limits::MAX_ACQUISITION_S
                ),
            ));
        }
        let e = self.exposure_us;
        if !(limits::MIN_EXPOSURE_US..=limits::MAX_EXPOSURE_US).contains(&e) {
            return Err(bad(
                "exposure_us",
                format!(
                    "exposure_us = {e} must be in [{}, {}] us; nothing was changed",
                    limits::MIN_EXPOSURE_US,
                    limits::MAX_EXPOSURE_US
                ),
            ));
        }
        let photon_target = match self.photon_target {
            None => None,
            Some(p) if (1.0..=1e18).contains(&p) && p.fract() == 0.0 => Some(p as u64),
            Some(p) => {
                return Err(bad(
                    "photon_target",
                    format!(
                        "photon_target = {p} must be a whole number of photons >= 1; nothing was \
                         changed"
                    ),
                ))
            }
        };
        if self.photon_mode && matches!(self.mode, ModeName::Counting) {
            return Err(bad(
                "photon_mode",
                "photon_mode = true needs mode \"tcspc\": photon mode keeps each detection's TDC \
                 code, and a counting-mode pixel value is a count; nothing was changed"
                    .to_owned(),
            ));
        }
        let until = match &self.until {
            None => None,
            Some(text) => Some(
                text.parse::<Precision>()
                    .map_err(|e| bad("until", format!("until = {e}; nothing was changed")))?,
            ),
        };
        Ok(Request {
            duration: Duration::from_secs_f64(d),
            photon_target,
            until,
            wavelength_nm: self.wavelength_nm,
            power_percent: self.power_percent,
            exposure: Duration::from_secs_f64(e * 1e-6),
            mode: match self.mode {
                ModeName::Tcspc => Mode::Timing,
                ModeName::Counting => Mode::Counting,
            },
            photon_mode: self.photon_mode,
        })
    }
}

async fn start(State(state): State<AppState>, body: Bytes) -> Result<Response, ApiError> {
    let body: StartBody = parse_body(&body)?;
    let request = body.request()?;
    let echo = serde_json::to_value(&body).expect("the request serialises");
    let started = ask(&state, |reply| Command::Start {
        request: Box::new(request),
        echo,
        reply,
    })
    .await??;
    Ok((StatusCode::CREATED, Json(started)).into_response())
}

async fn current(State(state): State<AppState>) -> Result<Response, ApiError> {
    let s = state.status.borrow().clone();
    match &s.acquisition {
        Some(a) => Ok(Json(a.clone()).into_response()),
        None => Err(ApiError::not_found(
            "no acquisition since the service started; start one with POST /api/acquisitions",
        )),
    }
}

async fn abort(State(state): State<AppState>) -> Result<Response, ApiError> {
    let ended = ask(&state, |reply| Command::Abort { reply }).await??;
    Ok(Json(ended).into_response())
}

/// `POST /api/stop`: whatever emits stops: the running acquisition is aborted, the running
/// scan cancelled, and emission is switched off on the idle rig and read back. Answers what
/// was stopped and the laser's state after.
async fn stop_emission(State(state): State<AppState>) -> Result<Response, ApiError> {
    let stopped = ask(&state, |reply| Command::Stop { reply }).await?;
    Ok(Json(stopped).into_response())
}

async fn runs(State(state): State<AppState>) -> Result<Response, ApiError> {
    let store = state.store.clone();
    let allphotons_runstore::RunList { runs, problems } =
        tokio::task::spawn_blocking(move || store.list())
            .await
            .map_err(|e| ApiError::internal(format!("listing runs: {e}")))?
            .map_err(|e| ApiError::from_store(&e))?;
    let problems: Vec<String> = problems.iter().map(ToString::to_string).collect();
    Ok(Json(json!({ "runs": runs, "problems": problems })).into_response())
}

async fn run(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let store = state.store.clone();
    let manifest = tokio::task::spawn_blocking(move || store.show(&id))
        .await
        .map_err(|e| ApiError::internal(format!("reading the run: {e}")))?
        .map_err(|e| ApiError::from_store(&e))?;
    Ok(Json(manifest).into_response())
}

/// `POST /api/scans`: the body has the fields of scan.toml's `[scan]` (unknown ones refused).
async fn start_scan(State(state): State<AppState>, body: Bytes) -> Result<Response, ApiError> {
    let file: allphotons_config::scan::ScanFile = parse_body(&body)?;
    let plan = allphotons_config::ScanPlan::validate(file, std::path::Path::new("request body"))
        .map_err(|errors| {
            let field = errors
                .0
                .first()
                .map(|e| e.key.trim_start_matches("scan.").to_owned());
            let text = errors
                .0
                .iter()
                .map(|e| format!("{}: {}", e.key.trim_start_matches("scan."), e.message))
                .collect::<Vec<_>>()
                .join("; ");
            let e = ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("bad scan plan: {text}; nothing was changed"),
            );
            match field {
                Some(f) => e.field(f),
                None => e,
            }
        })?;
    let started = ask(&state, |reply| Command::StartScan { plan, reply }).await??;
    Ok((StatusCode::CREATED, Json(started)).into_response())
}

fn running_scan(state: &AppState) -> Option<ScanView> {
    state
        .scan
        .borrow()
        .as_deref()
        .filter(|v| v.state == "running")
        .cloned()
}

async fn list_scans(State(state): State<AppState>) -> Result<Response, ApiError> {
    let (store, running) = (state.store.root().to_owned(), running_scan(&state));
    let list = tokio::task::spawn_blocking(move || scans::list(&store, running))
        .await
        .map_err(|e| ApiError::internal(format!("listing scans: {e}")))??;
    Ok(Json(json!({ "scans": list })).into_response())
}

async fn scan_detail(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (store, running) = (state.store.root().to_owned(), running_scan(&state));
    let v = tokio::task::spawn_blocking(move || scans::detail(&store, &id, running))
        .await
        .map_err(|e| ApiError::internal(format!("reading the scan: {e}")))??;
    Ok(Json(v).into_response())
}

async fn abort_scan(State(state): State<AppState>) -> Result<Response, ApiError> {
    let ended = ask(&state, |reply| Command::AbortScan { reply }).await??;
    Ok(Json(ended).into_response())
}

async fn snapshot(State(state): State<AppState>) -> Result<Response, ApiError> {
    let snap = state.snapshot.borrow().clone();
    match snap {
        Some(s) => Ok(Json(SnapshotView::clone(&s)).into_response()),
        None => Err(ApiError::not_found(
            "no live snapshot yet; it appears a few hundred ms into a TCSPC acquisition",
        )),
    }
}

async fn metrics_text(State(state): State<AppState>) -> Response {
    let s = state.status.borrow().clone();
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
        )],
        metrics::render(&s),
    )
        .into_response()
}

struct EventStream {
    status: watch::Receiver<Arc<Status>>,
    snapshot: watch::Receiver<Option<Arc<SnapshotView>>>,
    scan: watch::Receiver<Option<Arc<ScanView>>>,
    stopping: watch::Receiver<bool>,
    first: bool,
}

fn status_event(s: &Status) -> Event {
    Event::default()
        .event("status")
        .json_data(s)
        .expect("the status serialises")
}

fn snapshot_event(s: &SnapshotView) -> Event {
    Event::default()
        .event("snapshot")
        .json_data(s)
        .expect("the snapshot serialises")
}

/// `GET /api/events`: server-sent events `status` (the status JSON, whenever it changes) and
/// `snapshot` (each new live snapshot); the current values first. A slow client skips to the
/// newest values; the stream ends when the service shuts down.
async fn events(
    State(state): State<AppState>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let stream = EventStream {
        status: state.status.clone(),
        snapshot: state.snapshot.clone(),
        scan: state.scan.clone(),
        stopping: state.stopping.clone(),
        first: true,
    };
    let stream = futures_util::stream::unfold(stream, |mut s| async move {
        if s.first {
            s.first = false;
            let status = s.status.borrow_and_update().clone();
            // The current snapshot counts as unseen, so it follows the status at once.
            if s.snapshot.borrow().is_some() {
                s.snapshot.mark_changed();
            }
            if s.scan.borrow().is_some() {
                s.scan.mark_changed();
            }
            return Some((Ok(status_event(&status)), s));
        }
        enum Next {
            Status,
            Snapshot,
            Scan,
            Stop,
        }
        loop {
            let next = tokio::select! {
                changed = s.status.changed() => if changed.is_ok() { Next::Status } else { Next::Stop },
                changed = s.snapshot.changed() => if changed.is_ok() { Next::Snapshot } else { Next::Stop },
                changed = s.scan.changed() => if changed.is_ok() { Next::Scan } else { Next::Stop },
                _ = s.stopping.wait_for(|stop| *stop) => Next::Stop,
            };
            match next {
                Next::Status => {
                    let status = s.status.borrow_and_update().clone();
                    return Some((Ok(status_event(&status)), s));
                }
                Next::Snapshot => {
                    let snap = s.snapshot.borrow_and_update().clone();
                    if let Some(snap) = snap {
                        return Some((Ok(snapshot_event(&snap)), s));
                    }
                }
                Next::Scan => {
                    let scan = s.scan.borrow_and_update().clone();
                    if let Some(scan) = scan {
                        let event = Event::default()
                            .event("scan")
                            .json_data(&*scan)
                            .expect("the scan view serialises");
                        return Some((Ok(event), s));
                    }
                }
                Next::Stop => return None,
            }
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10)))
}

fn document_event(d: &allphotons_runstore::documents::Document) -> Event {
    Event::default()
        .event(d.name)
        .json_data(&d.doc)
        .expect("a document serialises")
}

/// `GET /api/documents`: the Bluesky event-model documents of acquisitions and scans as they
/// are written (`event: start|descriptor|event|stream_resource|stream_datum|stop`, `data:` the
/// document), the running run's opening documents first; `event: lagged` (`{"missed": n}`)
/// when this client fell behind. Ends when the service shuts down.
async fn documents(
    State(state): State<AppState>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let (opening, rx) = state.documents.subscribe();
    struct DocStream {
        opening: std::collections::VecDeque<Arc<allphotons_runstore::documents::Document>>,
        rx: tokio::sync::broadcast::Receiver<Arc<allphotons_runstore::documents::Document>>,
        stopping: watch::Receiver<bool>,
    }
    let s = DocStream {
        opening: opening.into(),
        rx,
        stopping: state.stopping.clone(),
    };
    let stream = futures_util::stream::unfold(s, |mut s| async move {
        use tokio::sync::broadcast::error::RecvError;
        if let Some(d) = s.opening.pop_front() {
            return Some((Ok(document_event(&d)), s));
        }
        if *s.stopping.borrow() {
            return None;
        }
        let received = tokio::select! {
            r = s.rx.recv() => r,
            _ = s.stopping.wait_for(|stop| *stop) => return None,
        };
        match received {
            Ok(d) => Some((Ok(document_event(&d)), s)),
            Err(RecvError::Lagged(missed)) => {
                let e = Event::default()
                    .event("lagged")
                    .json_data(json!({"missed": missed}))
                    .expect("a count serialises");
                Some((Ok(e), s))
            }
            Err(RecvError::Closed) => None,
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10)))
}

/// The parsing and token comparison, for the unit tests.
#[cfg(test)]
pub mod tests_support {
    use super::{parse_body, ApiError, Request, StartBody};

    pub(crate) use super::{cookie_token, query_token, same_secret};

    /// Parses a `POST /api/acquisitions` body into the engine's request.
    pub fn parse_start(body: &[u8]) -> Result<Request, ApiError> {
        parse_body::<StartBody>(&axum::body::Bytes::copy_from_slice(body))?.request()
    }
}
