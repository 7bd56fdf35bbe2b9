//! The browser live view (issue 7): one page at `/` and its two assets, compiled into the
//! binary with `include_str!` so the daemon needs no files and no network at run time.
//!
//! The page is plain HTML, CSS and hand-written canvas JavaScript (no library): it reads the
//! event stream `/api/events` (`status`, `snapshot`, and `scan` where the daemon runs scans),
//! starts and aborts acquisitions through the JSON API, and lists the runs. With a token the
//! page is opened as `/?token=T`; it sends `Authorization: Bearer T` on its requests and
//! `?token=T` on the event stream (a browser's `EventSource` cannot set headers), which the
//! token layer in [`super::api`] accepts. The routes sit behind the same token layer as `/api`.

use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::api::AppState;

/// The page.
pub const INDEX_HTML: &str = include_str!("live/index.html");
/// Its script.
pub const APP_JS: &str = include_str!("live/app.js");
/// Its style sheet.
pub const STYLE_CSS: &str = include_str!("live/style.css");

/// `/`, `/live/app.js`, `/live/style.css`, and the run reports the page links to.
pub fn routes() -> Router<AppState> {
    Router::new()
        .merge(super::reports::routes())
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/live/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }),
        )
        .route(
            "/live/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }),
        )
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
            // The assets change only with the binary; a restart may bring a new one.
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        body,
    )
        .into_response()
}
