//! The LMM5 laser combiner behind the drivers' `HidLink`: [`Lmm5Emulator`] answers the command
//! set the drivers' codec speaks (shutter, per-line transmission, firmware version) with the
//! replies a device sends (`codec::lmm5::reply_bytes`), so the real `Lmm5` driver, or any
//! other HID client of the same commands, drives it. Its state (shutter, transmissions) is
//! shared through [`Lmm5State`], so a test can see what the combiner was told; a command it
//! does not know gets no reply (the driver's read times out), as an unknown HID report would.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use allphotons_drivers::codec::lmm5::{reply_bytes, Lmm5Command, Lmm5Reply};
use allphotons_drivers::link::HidLink;
use allphotons_drivers::{Error, Result};

/// The combiner's state as commanded.
#[derive(Debug, Clone, PartialEq)]
pub struct Lmm5Snapshot {
    /// Shutter open.
    pub shutter_open: bool,
    /// Transmission of each line, 0.1 %.
    pub permille: Vec<i16>,
    /// Commands received.
    pub commands: u64,
}

/// Shared handle on an emulated combiner's state (clones see the same combiner).
#[derive(Debug, Clone)]
pub struct Lmm5State(Arc<Mutex<Lmm5Snapshot>>);

impl Lmm5State {
    /// A combiner with `lines` lines, shutter closed, every line at 0 %.
    pub fn new(lines: usize) -> Self {
        Self(Arc::new(Mutex::new(Lmm5Snapshot {
            shutter_open: false,
            permille: vec![0; lines],
            commands: 0,
        })))
    }

    /// The state now.
    pub fn snapshot(&self) -> Lmm5Snapshot {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// Firmware version the emulator reports.
pub const FIRMWARE: (u8, u8) = (2, 7);

/// One open HID handle on the emulated combiner.
#[derive(Debug)]
pub struct Lmm5Emulator {
    state: Lmm5State,
    replies: VecDeque<Vec<u8>>,
}

impl Lmm5Emulator {
    /// A handle on `state`.
    pub fn new(state: Lmm5State) -> Self {
        Self {
            state,
            replies: VecDeque::new(),
        }
    }

    fn answer(&mut self, cmd: Lmm5Command) -> Option<Lmm5Reply> {
        let mut s = self.state.0.lock().unwrap_or_else(|p| p.into_inner());
        s.commands += 1;
        let lines = s.permille.len();
        Some(match cmd {
            Lmm5Command::SetShutter(open) => {
                s.shutter_open = open;
                Lmm5Reply::Done
            }
            Lmm5Command::GetShutter => Lmm5Reply::Shutter(s.shutter_open),
            Lmm5Command::SetTransmission { line, permille } => {
                let slot = s
                    .permille
                    .get_mut(usize::from(line))
                    .filter(|_| (0..=1000).contains(&permille) && usize::from(line) < lines)?;
                *slot = permille;
                Lmm5Reply::Done
            }
            Lmm5Command::GetTransmission { line } => {
                Lmm5Reply::Transmission(*s.permille.get(usize::from(line))?)
            }
            Lmm5Command::FirmwareVersion => Lmm5Reply::Firmware(FIRMWARE.0, FIRMWARE.1),
        })
    }
}

impl HidLink for Lmm5Emulator {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        let Some((&0, bytes)) = report.split_first() else {
            return Err(Error::protocol(
                "emulated LMM5: output reports carry report ID 0",
                report,
            ));
        };
        // A command it does not know (or a line it does not have) gets no answer.
        if let Ok(cmd) = Lmm5Command::parse(bytes) {
            if let Some(reply) = self.answer(cmd) {
                self.replies.push_back(reply_bytes(&cmd, &reply));
            }
        }
        Ok(report.len())
    }

    fn read_report(&mut self, buf: &mut [u8], _timeout: Duration) -> Result<usize> {
        // No reply pending reads as a timeout at once (the driver reports it), without sleeping.
        let Some(reply) = self.replies.pop_front() else {
            return Ok(0);
        };
        let n = reply.len().min(buf.len());
        buf[..n].copy_from_slice(&reply[..n]);
        Ok(n)
    }
}
