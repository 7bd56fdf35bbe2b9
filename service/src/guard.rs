//! What every request passes before a handler sees it (issue 13): the `Host` check (DNS
//! rebinding), the cross-origin check on state-changing requests (a web page the operator
//! opens must not be able to switch the laser on), the bounded body read, and the headers that
//! keep the page out of frames.
//!
//! The rules, in order:
//! 1. `Host` must be an IP literal, `localhost` (or a name under `.localhost`), or a name in
//!    rig.toml's `[api] allowed_hosts`. A rebinding attack reaches the daemon under the
//!    attacker's name, so that name is refused before anything else happens (403).
//! 2. A `POST` (every state-changing endpoint is one) must carry
//!    `Content-Type: application/json` (415): a cross-origin page can send `text/plain`,
//!    form and multipart bodies without a CORS preflight, never JSON. If the browser says where
//!    the request comes from (`Sec-Fetch-Site`, `Origin`), it must be this daemon's own page
//!    (403); the CLI and scripts send neither header and are unaffected.
//! 3. The body is read whole, at most [`limits::MAX_REQUEST_BODY_BYTES`] (413) within
//!    [`limits::BODY_TIMEOUT_S`] (408), before any handler parses it; the `Content-Length` is
//!    checked before a byte is read.
//!
//! Every response carries `X-Frame-Options: DENY`, a `Content-Security-Policy` with
//! `frame-ancestors 'none'`, `X-Content-Type-Options: nosniff` and `Referrer-Policy:
//! no-referrer` (the page's address may carry the token once).

use std::sync::Arc;
use std::time::Duration;

use allphotons_config::limits;
use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;

/// The names the service answers to besides IP literals and `localhost`.
#[derive(Debug, Clone, Default)]
pub struct AllowedHosts {
    /// Lower-case `name` (any port) or `name:port` entries.
    names: Arc<[String]>,
}

impl AllowedHosts {
    /// From rig.toml's `[api] allowed_hosts` (already lower-case and checked as names).
    pub fn new(names: impl IntoIterator<Item = String>) -> Self {
        Self {
            names: names.into_iter().map(|n| n.to_ascii_lowercase()).collect(),
        }
    }

    /// Whether a `Host` header value names this daemon.
    pub fn allows(&self, host: &str) -> bool {
        let host = host.trim().to_ascii_lowercase();
        let (name, port) = split_host(&host);
        if name.is_empty() {
            return false;
        }
        // An IP literal cannot be rebound: the browser's origin is then the address itself.
        let bare = name.trim_start_matches('[').trim_end_matches(']');
        if bare.parse::<std::net::IpAddr>().is_ok() {
            return true;
        }
        if name == "localhost" || name.ends_with(".localhost") {
            return true;
        }
        self.names.iter().any(|allowed| match split_host(allowed) {
            (n, None) => n == name,
            (n, Some(p)) => n == name && port == Some(p),
        })
    }
}

/// `name[:port]` and `[v6][:port]` split into name and port.
fn split_host(host: &str) -> (&str, Option<&str>) {
    if let Some(rest) = host.strip_prefix('[') {
        return match rest.split_once(']') {
            Some((addr, tail)) => (
                &host[..addr.len() + 2],
                tail.strip_prefix(':').filter(|p| !p.is_empty()),
            ),
            None => ("", None),
        };
    }
    match host.rsplit_once(':') {
        // More than one colon without brackets: not a host (an unbracketed v6 literal).
        Some((name, _)) if name.contains(':') => (host, None),
        Some((name, port)) => (name, Some(port)),
        None => (host, None),
    }
}

/// The `Host` check, the cross-origin check and the bounded body read.
pub async fn check_request(
    State(allowed): State<AllowedHosts>,
    request: Request,
    next: Next,
) -> Response {
    let (parts, body) = request.into_parts();
    if let Err(e) = check_host(&allowed, &parts.headers) {
        return with_security_headers(e.into_response());
    }
    if parts.method == Method::POST {
        if let Err(e) = check_origin(&parts.headers) {
            tracing::warn!(
                message = "Cross-origin or non-JSON request refused.",
                path = %parts.uri.path(),
                error = %e.message
            );
            return with_security_headers(e.into_response());
        }
    }
    let body = match read_body(&parts.headers, body).await {
        Ok(b) => b,
        Err(e) => return with_security_headers(e.into_response()),
    };
    let response = next.run(Request::from_parts(parts, body)).await;
    with_security_headers(response)
}

fn check_host(allowed: &AllowedHosts, headers: &HeaderMap) -> Result<(), ApiError> {
    let host = headers
        .get(header::HOST)
        .map(|h| h.to_str().unwrap_or("<not text>"));
    match host {
        Some(h) if allowed.allows(h) => Ok(()),
        Some(h) => Err(ApiError::new(
            StatusCode::FORBIDDEN,
            format!(
                "Host `{}` is not this daemon's address; it answers to IP addresses, localhost \
                 and the names in rig.toml's [api] allowed_hosts (a page reaching it under \
                 another name may be a DNS-rebinding attack); nothing was changed",
                h.chars().take(100).collect::<String>()
            ),
        )
        .field("Host")),
        None => Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "the request has no Host header (HTTP/1.1 requires one); nothing was changed",
        )
        .field("Host")),
    }
}

/// The cross-origin rules for a state-changing request.
fn check_origin(headers: &HeaderMap) -> Result<(), ApiError> {
    let text = |name: header::HeaderName| {
        headers
            .get(name)
            .map(|v| v.to_str().unwrap_or("<not text>").trim().to_owned())
    };
    let content_type = text(header::CONTENT_TYPE).unwrap_or_default();
    let media = content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if media != "application/json" {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            format!(
                "a POST must be sent with `Content-Type: application/json` (got {}); other \
                 types are what a web page on another origin can send, so they are refused; \
                 nothing was changed",
                if content_type.is_empty() {
                    "none".to_owned()
                } else {
                    format!("`{}`", content_type.chars().take(100).collect::<String>())
                }
            ),
        )
        .field("Content-Type"));
    }
    if let Some(site) = text(header::HeaderName::from_static("sec-fetch-site")) {
        if site != "same-origin" && site != "none" {
            return Err(cross_origin(format!("Sec-Fetch-Site: {site}")));
        }
    }
    if let Some(origin) = text(header::ORIGIN) {
        let host = text(header::HOST).unwrap_or_default().to_ascii_lowercase();
        let origin_host = origin
            .to_ascii_lowercase()
            .strip_prefix("http://")
            .or_else(|| origin.strip_prefix("https://"))
            .map(str::to_owned);
        if origin_host.as_deref() != Some(host.as_str()) {
            return Err(cross_origin(format!("Origin: {origin}")));
        }
    }
    Ok(())
}

fn cross_origin(what: String) -> ApiError {
    ApiError::new(
        StatusCode::FORBIDDEN,
        format!(
            "refused a state-changing request from another web origin ({}); only this \
             daemon's own page, the CLI and scripts may change the rig; nothing was changed",
            what.chars().take(120).collect::<String>()
        ),
    )
    .field("Origin")
}

async fn read_body(headers: &HeaderMap, body: Body) -> Result<Body, ApiError> {
    let max = limits::MAX_REQUEST_BODY_BYTES;
    let too_large = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("the request body is larger than {max} bytes; nothing was changed"),
        )
    };
    if let Some(length) = headers.get(header::CONTENT_LENGTH) {
        let n = length
            .to_str()
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok());
        match n {
            Some(0) => return Ok(Body::empty()),
            Some(n) if n > max as u64 => return Err(too_large()),
            Some(_) => {}
            None => {
                return Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "the Content-Length header is not a number; nothing was changed",
                )
                .field("Content-Length"))
            }
        }
    }
    let timeout = Duration::from_secs_f64(limits::BODY_TIMEOUT_S);
    match tokio::time::timeout(timeout, axum::body::to_bytes(body, max)).await {
        Ok(Ok(bytes)) => Ok(Body::from(bytes)),
        Ok(Err(e)) => {
            // axum wraps http-body's `LengthLimitError` ("length limit exceeded").
            let mut source: Option<&dyn std::error::Error> = Some(&e);
            let mut length_limit = false;
            while let Some(s) = source {
                length_limit |= s.to_string().contains("length limit");
                source = s.source();
            }
            if length_limit {
                Err(too_large())
            } else {
                Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("the request body could not be read: {e}; nothing was changed"),
                ))
            }
        }
        Err(_) => Err(ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            format!(
                "the request body did not arrive within {} s; nothing was changed",
                limits::BODY_TIMEOUT_S
            ),
        )),
    }
}

/// The page's content policy: its own script and style only, no frames around it.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' data: blob:; \
     object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// Adds the anti-framing and no-sniffing headers.
pub fn with_security_headers(mut response: Response) -> Response {
    let h = response.headers_mut();
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_are_ip_literals_localhost_or_allowed_names() {
        let a = AllowedHosts::new(["lab-pc.local".to_owned(), "rig2:8080".to_owned()]);
        for ok in [
            "127.0.0.1:7878",
            "127.0.0.1",
            "[::1]:7878",
            "192.0.2.7:80",
            "localhost:7878",
            "LOCALHOST",
            "app.localhost:1",
            "lab-pc.local:7878",
            "Lab-PC.local",
            "rig2:8080",
        ] {
            assert!(a.allows(ok), "{ok}");
        }
        for bad in [
            "attacker.example",
            "attacker.example:7878",
            "localhost.attacker.example",
            "rig2:8081",
            "rig2",
            "",
            ":7878",
            "[::1",
        ] {
            assert!(!a.allows(bad), "{bad}");
        }
    }

    fn headers(pairs: &[(&str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(
                header::HeaderName::from_bytes(k.as_bytes()).unwrap(),
                HeaderValue::from_str(v).unwrap(),
            );
        }
        h
    }

    #[test]
    fn a_post_needs_json_and_its_own_origin() {
        let json = ("content-type", "application/json; charset=utf-8");
        let host = ("host", "127.0.0.1:7878");
        assert!(check_origin(&headers(&[json, host])).is_ok());
        assert!(check_origin(&headers(&[
            json,
            host,
            ("origin", "http://127.0.0.1:7878"),
            ("sec-fetch-site", "same-origin")
        ]))
        .is_ok());
        for (pairs, status) in [
            (vec![host], StatusCode::UNSUPPORTED_MEDIA_TYPE),
            (
                vec![host, ("content-type", "text/plain")],
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ),
            (
                vec![host, ("content-type", "application/x-www-form-urlencoded")],
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ),
            (
                vec![json, host, ("sec-fetch-site", "cross-site")],
                StatusCode::FORBIDDEN,
            ),
            (
                vec![json, host, ("sec-fetch-site", "same-site")],
                StatusCode::FORBIDDEN,
            ),
            (
                vec![json, host, ("origin", "http://attacker.example")],
                StatusCode::FORBIDDEN,
            ),
            (vec![json, host, ("origin", "null")], StatusCode::FORBIDDEN),
            (
                vec![json, host, ("origin", "http://127.0.0.1:7879")],
                StatusCode::FORBIDDEN,
            ),
        ] {
            let e = check_origin(&headers(&pairs)).unwrap_err();
            assert_eq!(e.status, status, "{pairs:?}: {}", e.message);
            assert!(e.message.contains("nothing was changed"), "{}", e.message);
        }
    }
}
