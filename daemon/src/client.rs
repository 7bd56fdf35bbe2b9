//! The command line's client for a running daemon (`allphotons serve`): blocking HTTP/1.1 with
//! JSON bodies through `ureq`, plain `http://` only (the daemon serves plain HTTP on loopback,
//! or behind a token; TLS belongs to a reverse proxy in front of it).
//!
//! Every error says which URL was tried and what to do; a refusal by the daemon (4xx/5xx)
//! carries the daemon's own JSON `error` message and the HTTP status.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use serde_json::Value;

/// Which daemon a client command talks to: the one flag group of `acquire`, `status`, `scan`
/// and `runs`.
#[derive(Debug, Clone, Default, Args)]
pub struct DaemonTarget {
    /// The daemon's URL (`allphotons serve`), e.g. http://127.0.0.1:7878 (default: the rig
    /// file's `[api] listen` with --config, else http://127.0.0.1:7878).
    #[arg(long, global = true, value_name = "URL")]
    pub server: Option<String>,
    /// Take the daemon's address and token from this rig file's `[api]` section.
    #[arg(
        long,
        global = true,
        value_name = "rig.toml",
        conflicts_with = "server"
    )]
    pub config: Option<PathBuf>,
    /// Bearer token, if the daemon requires one (overrides the rig file's).
    #[arg(
        long,
        global = true,
        value_name = "T",
        env = "ALLPHOTONS_TOKEN",
        hide_env_values = true
    )]
    pub token: Option<String>,
}

impl DaemonTarget {
    /// Whether a daemon was named (`--server` or `--config`), rather than in-process work.
    pub fn named(&self) -> bool {
        self.server.is_some() || self.config.is_some()
    }

    /// The client for the named daemon (or the default address).
    pub fn client(&self) -> anyhow::Result<Client> {
        Client::resolve(
            self.server.as_deref(),
            self.config.as_deref(),
            self.token.clone(),
        )
    }
}

/// How long one request may take, connect to last byte.
const TIMEOUT: Duration = Duration::from_secs(30);

/// A daemon at one base URL.
#[derive(Debug)]
pub struct Client {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

/// The daemon's URL when none is given: the rig's default API address.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:7878";

impl Client {
    /// A client for `--server URL`, else the `[api]` address and token of `--config rig.toml`,
    /// else [`DEFAULT_SERVER`]; `--token` overrides the rig file's token.
    pub fn resolve(
        server: Option<&str>,
        config: Option<&Path>,
        token: Option<String>,
    ) -> anyhow::Result<Self> {
        match (server, config) {
            (Some(server), _) => Self::new(server, token),
            (None, Some(path)) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("cannot read the rig file {}", path.display()))?;
                let rig = allphotons_config::parse_rig(&text, path)
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                let mut addr = rig.api.listen;
                // A daemon listening on every interface is reached on loopback from here.
                if addr.ip().is_unspecified() {
                    let loopback: std::net::IpAddr = if addr.is_ipv4() {
                        std::net::Ipv4Addr::LOCALHOST.into()
                    } else {
                        std::net::Ipv6Addr::LOCALHOST.into()
                    };
                    addr.set_ip(loopback);
                }
                Self::new(&format!("http://{addr}"), token.or(rig.api.token))
            }
            (None, None) => Self::new(DEFAULT_SERVER, token),
        }
    }

    /// A client for `server` (`http://HOST:PORT`), sending `token` as a bearer token if given.
    pub fn new(server: &str, token: Option<String>) -> anyhow::Result<Self> {
        let base = server.trim_end_matches('/').to_owned();
        if base.starts_with("https://") {
            anyhow::bail!(
                "--server {server}: https is not supported by this client; the daemon serves plain \
                 http (use http://HOST:PORT, or a TLS proxy of your own)"
            );
        }
        if !base.starts_with("http://") {
            anyhow::bail!("--server {server}: expected a URL like http://127.0.0.1:7878");
        }
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(TIMEOUT))
            .build()
            .into();
        Ok(Self { base, token, agent })
    }

    /// The daemon's base URL.
    pub fn base(&self) -> &str {
        &self.base
    }

    /// `GET path`, the JSON answer of a 2xx response.
    pub fn get(&self, path: &str) -> anyhow::Result<Value> {
        let url = format!("{}{path}", self.base);
        let mut request = self.agent.get(&url);
        if let Some(t) = &self.token {
            request = request.header("Authorization", format!("Bearer {t}"));
        }
        Self::answer(&url, request.call())
    }

    /// `POST path` with a JSON body, the JSON answer of a 2xx response.
    pub fn post(&self, path: &str, body: &Value) -> anyhow::Result<Value> {
        let url = format!("{}{path}", self.base);
        let mut request = self.agent.post(&url);
        if let Some(t) = &self.token {
            request = request.header("Authorization", format!("Bearer {t}"));
        }
        Self::answer(&url, request.send_json(body))
    }

    fn answer(
        url: &str,
        response: Result<ureq::http::Response<ureq::Body>, ureq::Error>,
    ) -> anyhow::Result<Value> {
        let mut response = response.map_err(|e| {
            anyhow::anyhow!(
                "cannot reach the daemon at {url}: {e}; is `allphotons serve` running there \
                 (check --server)?"
            )
        })?;
        let status = response.status();
        let text = response
            .body_mut()
            .read_to_string()
            .with_context(|| format!("{url}: reading the answer"))?;
        let value: Value = serde_json::from_str(&text).unwrap_or(Value::String(text));
        if !status.is_success() {
            let message = value
                .get("error")
                .and_then(Value::as_str)
                .map_or_else(|| value.to_string(), str::to_owned);
            anyhow::bail!(
                "the daemon refused ({url}, HTTP {}): {message}",
                status.as_u16()
            );
        }
        Ok(value)
    }
}
