//! The driver error type: one enum whose variants are the kinds the daemon acts on.
//!
//! `Timeout` and `Busy` are worth a retry later; `Disconnected` means reopen the port;
//! `Protocol` carries the offending bytes for the log; `Interlock` and `OutOfRange` are refusals
//! that changed nothing on the device.

use std::io;

/// Everything a link, codec or driver can report.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// No (valid) reply arrived in time, after every allowed attempt.
    #[error("no reply within {waited_ms} ms per attempt after {attempts} attempt(s); check that the device is powered, the cable and the port")]
    Timeout {
        /// Per-attempt wait in milliseconds.
        waited_ms: u64,
        /// Attempts made.
        attempts: u32,
    },
    /// The link is gone (cable unplugged, port closed, device reset).
    #[error("device disconnected: {reason}; reconnect the cable and reopen the port")]
    Disconnected {
        /// What the transport said.
        reason: String,
    },
    /// The device answered that it is busy, on every allowed attempt.
    #[error("device busy after {attempts} attempt(s); try again later")]
    Busy {
        /// Attempts made.
        attempts: u32,
    },
    /// Bytes that do not follow the protocol (bad CRC, bad framing, unexpected reply).
    #[error("protocol error: {reason} (bytes: {})", hex(bytes))]
    Protocol {
        /// What is wrong with the bytes.
        reason: String,
        /// The offending bytes as received.
        bytes: Vec<u8>,
    },
    /// The device understood the request and refused it (NKT NACK, Zaber `RJ`).
    #[error("device rejected the request: {reason}")]
    Rejected {
        /// The device's reason, or the request that was refused.
        reason: String,
    },
    /// The laser's safety interlock is open or waiting for a reset; nothing was switched on.
    #[error("interlock not OK ({state}); close the door/key switch and reset the interlock on the laser")]
    Interlock {
        /// The interlock state as read from the laser.
        state: String,
    },
    /// A requested value lies outside what the device or its configured limits allow; nothing
    /// was sent.
    #[error("{what} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The quantity, with its unit.
        what: String,
        /// The requested value.
        value: f64,
        /// Lowest allowed value.
        min: f64,
        /// Highest allowed value.
        max: f64,
    },
    /// A move completed, but the position read back after move-complete is not the target
    /// (an obstruction, a hardware limit switch, a wrong counts-per-mm scale); a NaN position
    /// is reported here too, never as a success.
    #[error("stage axis {axis} reached {reached_mm:.4} mm, commanded {target_mm:.4} mm (tolerance {tolerance_mm} mm)")]
    MissedTarget {
        /// The axis, from 0.
        axis: usize,
        /// The position read back, mm.
        reached_mm: f64,
        /// The commanded target (as rounded to whole counts), mm.
        target_mm: f64,
        /// How far from the target the axis may end, mm.
        tolerance_mm: f64,
    },
    /// The device or driver does not offer this operation.
    #[error("not supported by this device: {what}")]
    Unsupported {
        /// The operation.
        what: String,
    },
    /// No device of the kind could be found or the transport cannot start here.
    #[error("{what}")]
    Unavailable {
        /// What is missing and what to check.
        what: String,
    },
    /// A recorded stream (a replayed file) has no more frames: the end of the data, not a
    /// fault. The engine ends a run on it as finished (`stopped_by` `end_of_data`).
    #[error("end of data: {what}")]
    EndOfData {
        /// What ended, e.g. the file and how many records it held.
        what: String,
    },
    /// Any other transport failure.
    #[error("I/O error: {message}")]
    Io {
        /// The I/O error's kind.
        kind: io::ErrorKind,
        /// Its message.
        message: String,
    },
}

impl Error {
    /// A protocol error for `bytes`.
    pub fn protocol(reason: impl Into<String>, bytes: &[u8]) -> Self {
        Error::Protocol {
            reason: reason.into(),
            bytes: bytes.to_vec(),
        }
    }

    /// An out-of-range refusal.
    pub fn out_of_range(what: impl Into<String>, value: f64, min: f64, max: f64) -> Self {
        Error::OutOfRange {
            what: what.into(),
            value,
            min,
            max,
        }
    }

    /// Whether the link should be considered lost.
    pub fn is_disconnect(&self) -> bool {
        matches!(self, Error::Disconnected { .. })
    }
}

/// Maps transport errors onto the kinds above: timeouts stay timeouts, a closed or vanished
/// port is `Disconnected`.
impl From<io::Error> for Error {
    fn from(e: io::Error) -> Self {
        match e.kind() {
            io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock => Error::Timeout {
                waited_ms: 0,
                attempts: 1,
            },
            io::ErrorKind::BrokenPipe
            | io::ErrorKind::NotConnected
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::UnexpectedEof
            | io::ErrorKind::NotFound => Error::Disconnected {
                reason: e.to_string(),
            },
            kind => Error::Io {
                kind,
                message: e.to_string(),
            },
        }
    }
}

/// Bytes as space-separated upper-case hex, the way docs/protocols.md writes telegrams.
pub fn hex(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len() * 3);
    for (i, b) in bytes.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        s.push_str(&format!("{b:02X}"));
    }
    s
}

/// Result with the driver error.
pub type Result<T, E = Error> = std::result::Result<T, E>;
