//! The lab daemon's service (`allphotons serve`): the HTTP JSON API and the live view on the
//! acquisition engine and the run store.
//!
//! ```text
//! axum handlers (current-thread tokio runtime)
//!   | reads: watch channels (newest status, newest snapshot)
//!   | commands: bounded queue -> rig-controller thread (owns the devices between acquisitions)
//!   |                              -> acquisition thread + live-recon thread (allphotons_engine::acquire)
//!   | run-store reads: spawn_blocking
//! ```
//!
//! - [`controller`]: the thread that owns the rig and the running acquisition;
//! - [`api`]: routes under `/api` plus `/metrics`, the bearer-token check, the event stream;
//! - [`metrics`]: Prometheus text;
//! - [`error`]: refusals as JSON `{"error", "field"}` with a 4xx/5xx status;
//! - [`guard`] and [`listener`]: what every request and connection passes (Host, origin,
//!   body and connection bounds);
//! - [`signal`]: SIGINT/SIGTERM as a future.
//!
//! **Architecture invariant:** the service never touches a device from an async task (the
//! controller thread owns them), never imports the command line, and every state-changing
//! request passes [`guard::check_request`].
//!
//! Security: the service listens on loopback unless told otherwise, and
//! [`check_listen`] refuses to start on any other address without a token. With a token every
//! request (including `/metrics` and the event stream) needs `Authorization: Bearer <token>`.
//!
//! Shutdown order on SIGINT/SIGTERM, within [`Options::deadline`]: the controller aborts the
//! acquisition (emission off first, inside the engine), waits for the run to be finalized,
//! switches emission off once more on the idle rig and reads it back, and stops; then the HTTP
//! server stops accepting, event streams end and open connections get what remains of the
//! deadline. If the acquisition thread has not ended by the deadline the process exits with an
//! error naming it, and the laser's armed watchdog switches emission off.

pub mod api;
pub mod controller;
pub mod documents;
pub mod error;
pub mod guard;
pub mod listener;
pub mod live;
pub mod metrics;
pub mod reports;
pub mod scans;
pub mod signal;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use crate::signal::Signals;
use allphotons_runstore::RunStore;

/// What `serve` needs beyond the rig.
#[derive(Debug)]
pub struct Options {
    /// Where to listen.
    pub listen: SocketAddr,
    /// Bearer token, if any.
    pub token: Option<String>,
    /// Host names the service answers to besides IP literals and `localhost`.
    pub allowed_hosts: Vec<String>,
    /// Longest graceful shutdown.
    pub deadline: Duration,
    /// The run store the API lists.
    pub store: RunStore,
}

/// Why [`check_listen`] refuses an address and token.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ListenError {
    /// `--token` (or `api.token`) is empty or blank.
    #[error("--token is empty; give a token of at least 16 random characters")]
    EmptyToken,
    /// A non-loopback address without a token.
    #[error(
        "refusing to listen on {listen} without a token: a non-loopback address exposes \
         laser control to the network; pass --token T (or set api.token in rig.toml), or \
         listen on a loopback address such as 127.0.0.1:7878"
    )]
    NoToken {
        /// The address asked for.
        listen: SocketAddr,
    },
    /// A non-loopback address with a token that is easy to guess.
    #[error(
        "refusing to listen on {listen} with a weak token: {why}; anyone on the \
         network could guess it and switch the laser on"
    )]
    WeakToken {
        /// The address asked for.
        listen: SocketAddr,
        /// What is weak about the token (`allphotons_config::limits::token_weakness`).
        why: String,
    },
}

/// Refuses a non-loopback address without a strong token, and an empty token.
pub fn check_listen(listen: SocketAddr, token: Option<&str>) -> Result<(), ListenError> {
    if token.is_some_and(|t| t.trim().is_empty()) {
        return Err(ListenError::EmptyToken);
    }
    if listen.ip().is_loopback() {
        return Ok(());
    }
    match token {
        None => Err(ListenError::NoToken { listen }),
        Some(t) => match allphotons_config::limits::token_weakness(t) {
            Some(why) => Err(ListenError::WeakToken { listen, why }),
            None => Ok(()),
        },
    }
}

/// Why the service did not start, or did not stop cleanly. The I/O error of a step that
/// failed is part of the message (not a separate `source`), so `{e}` and `{e:#}` read the same.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The address and token were refused.
    #[error(transparent)]
    Listen(#[from] ListenError),
    /// The async runtime did not start.
    #[error("cannot start the async runtime: {0}")]
    Runtime(std::io::Error),
    /// The signal handlers could not be installed.
    #[error("cannot install the SIGINT/SIGTERM handlers: {0}")]
    Signals(std::io::Error),
    /// The address could not be bound.
    #[error(
        "cannot listen on {listen}; is another daemon running there? (choose --listen): {error}"
    )]
    Bind {
        /// The address asked for.
        listen: SocketAddr,
        /// The bind error.
        error: std::io::Error,
    },
    /// The bound address could not be read back.
    #[error("reading the bound address: {0}")]
    BoundAddress(std::io::Error),
    /// The rig controller's thread did not start.
    #[error("cannot start the rig controller thread: {0}")]
    Controller(std::io::Error),
    /// The `listening on` line could not be written to stdout.
    #[error("{0}")]
    Stdout(std::io::Error),
    /// The HTTP server's task panicked or was cancelled.
    #[error("the HTTP server task: {0}")]
    ServerTask(tokio::task::JoinError),
    /// The HTTP server failed.
    #[error("the HTTP server: {0}")]
    Server(std::io::Error),
    /// The HTTP server ended without being asked to.
    #[error("the HTTP server stopped by itself")]
    ServerStopped,
    /// The acquisition thread did not end within the shutdown deadline.
    #[error(
        "shutdown: the acquisition thread ({stuck}) did not end within {deadline_s} s; exiting \
         without it (the laser's armed watchdog switches emission off; `allphotons runs \
         recover` rebuilds the run)"
    )]
    ShutdownStuck {
        /// The run and its state, or `-`.
        stuck: String,
        /// The deadline, s.
        deadline_s: f64,
    },
    /// The laser still reports emission after the shutdown switched it off.
    #[error("shutdown: the laser still reports emission after switching it off; check it now")]
    LaserStillEmitting,
}

/// Runs the service until SIGINT/SIGTERM; `parts` become the controller.
pub fn run(options: Options, parts: controller::Parts) -> Result<(), ServiceError> {
    check_listen(options.listen, options.token.as_deref())?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(ServiceError::Runtime)?;
    runtime.block_on(serve(options, parts))
}

async fn serve(options: Options, parts: controller::Parts) -> Result<(), ServiceError> {
    let mut signals = Signals::install().map_err(ServiceError::Signals)?;
    let listener = tokio::net::TcpListener::bind(options.listen)
        .await
        .map_err(|error| ServiceError::Bind {
            listen: options.listen,
            error,
        })?;
    let bound = listener.local_addr().map_err(ServiceError::BoundAddress)?;
    let (commands, queue) = std::sync::mpsc::sync_channel(controller::QUEUE);
    let (published, controller_thread) =
        controller::spawn(parts, queue).map_err(ServiceError::Controller)?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let state = api::AppState::new(
        commands.clone(),
        published,
        options.store.clone(),
        options.token.clone(),
        stop_rx.clone(),
        guard::AllowedHosts::new(options.allowed_hosts.clone()),
    );
    let app = api::router(state);
    let mut server = tokio::spawn(listener::serve(listener, app, stop_rx));
    {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        writeln!(out, "listening on http://{bound}").map_err(ServiceError::Stdout)?;
        out.flush().map_err(ServiceError::Stdout)?;
    }
    tracing::info!(
        message = "Listening.",
        address = %bound,
        token_required = options.token.is_some(),
        store = %options.store.root().display()
    );
    let signal = tokio::select! {
        s = signals.recv() => s,
        ended = &mut server => {
            let _ = stop_tx.send(true);
            ended
                .map_err(ServiceError::ServerTask)?
                .map_err(ServiceError::Server)?;
            return Err(ServiceError::ServerStopped);
        }
    };
    let deadline = Instant::now() + options.deadline;
    tracing::info!(
        message = "Shutting down.",
        signal,
        deadline_s = options.deadline.as_secs_f64()
    );
    let (reply, answer) = oneshot::channel();
    // Behind whatever commands are already queued (a blocking send, off the runtime).
    let _sending = tokio::task::spawn_blocking(move || {
        commands.send(controller::Command::Shutdown { deadline, reply })
    });
    let report = tokio::select! {
        r = tokio::time::timeout_at(deadline.into(), answer) => r.ok().and_then(Result::ok),
        s = signals.recv() => {
            tracing::error!(message = "Second signal during shutdown; exiting now.", signal = s);
            std::process::exit(130);
        }
    };
    let _ = stop_tx.send(true);
    match &report {
        Some(r) if r.finalized => tracing::info!(
            message = "Rig stopped.",
            run_id = r
                .acquisition
                .as_ref()
                .and_then(|a| a.run_id.as_deref())
                .unwrap_or("-"),
            run_state = r.acquisition.as_ref().map_or("-", |a| a.state),
            laser_after = controller::emission_word(r.laser_emitting_after)
        ),
        other => {
            let stuck =
                other
                    .as_ref()
                    .and_then(|r| r.acquisition.as_ref())
                    .map_or("-".to_owned(), |a| {
                        format!(
                            "run {} in state {}",
                            a.run_id.as_deref().unwrap_or("-"),
                            a.state
                        )
                    });
            tracing::error!(
                message = "Shutdown deadline passed with the acquisition thread still running; \
                           the laser watchdog switches emission off.",
                stuck = %stuck,
                deadline_s = options.deadline.as_secs_f64()
            );
            return Err(ServiceError::ShutdownStuck {
                stuck,
                deadline_s: options.deadline.as_secs_f64(),
            });
        }
    }
    if report.as_ref().and_then(|r| r.laser_emitting_after) == Some(true) {
        return Err(ServiceError::LaserStillEmitting);
    }
    match tokio::time::timeout_at(deadline.into(), &mut server).await {
        Ok(ended) => ended
            .map_err(ServiceError::ServerTask)?
            .map_err(ServiceError::Server)?,
        Err(_) => tracing::warn!(
            message = "Connections still open at the shutdown deadline; closing them."
        ),
    }
    let _ = tokio::task::spawn_blocking(move || controller_thread.join()).await;
    tracing::info!(message = "Stopped.");
    Ok(())
}

#[cfg(test)]
mod tests;
