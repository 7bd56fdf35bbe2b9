//! SIGINT and SIGTERM as flags for the blocking device commands (`laser on`, `emulate`): the
//! handler only sets a flag (signal-hook, no unsafe code here), and the command's loop looks
//! at it, so it can switch emission off or close its pty before it exits.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use signal_hook::consts::{SIGINT, SIGTERM};

/// The stop signals, installed; from then on SIGINT and SIGTERM no longer kill the process.
#[derive(Debug)]
pub struct StopSignal {
    interrupt: Arc<AtomicBool>,
    terminate: Arc<AtomicBool>,
}

impl StopSignal {
    /// Installs the handlers.
    pub fn install() -> anyhow::Result<Self> {
        let me = StopSignal {
            interrupt: Arc::new(AtomicBool::new(false)),
            terminate: Arc::new(AtomicBool::new(false)),
        };
        signal_hook::flag::register(SIGINT, me.interrupt.clone())
            .context("cannot install the SIGINT handler")?;
        signal_hook::flag::register(SIGTERM, me.terminate.clone())
            .context("cannot install the SIGTERM handler")?;
        Ok(me)
    }

    /// The signal that arrived, if one did.
    pub fn received(&self) -> Option<&'static str> {
        if self.interrupt.load(Ordering::Relaxed) {
            Some("SIGINT")
        } else if self.terminate.load(Ordering::Relaxed) {
            Some("SIGTERM")
        } else {
            None
        }
    }
}
