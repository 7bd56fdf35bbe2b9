//! SIGINT and SIGTERM for the service: installed before the service announces its address, so
//! a signal that arrives at any point after that starts the graceful shutdown instead of
//! killing the process.

use tokio::signal::unix::{signal, Signal, SignalKind};

/// The shutdown signals, installed.
#[derive(Debug)]
pub struct Signals {
    interrupt: Signal,
    terminate: Signal,
}

impl Signals {
    /// Installs the handlers (needs a running tokio runtime with signals enabled).
    pub fn install() -> std::io::Result<Self> {
        Ok(Self {
            interrupt: signal(SignalKind::interrupt())?,
            terminate: signal(SignalKind::terminate())?,
        })
    }

    /// Waits for the next SIGINT or SIGTERM and names it.
    pub async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.interrupt.recv() => "SIGINT",
            _ = self.terminate.recv() => "SIGTERM",
        }
    }
}
