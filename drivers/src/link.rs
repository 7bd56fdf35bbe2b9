//! Transport seams: the byte pipes drivers talk through.
//!
//! Real implementations wrap serialport, rusb or hidapi; fakes in [`crate::testing`] implement
//! the same traits in memory. Nothing above this crate names those transport crates.

use std::io::{Read, Write};
use std::time::Duration;

use crate::error::Result;

/// A serial port (or pseudo-terminal): a byte stream with a read timeout.
///
/// `read` returns `io::ErrorKind::TimedOut` when nothing arrives within the timeout set by
/// [`SerialLink::set_timeout`]; a closed port reports `BrokenPipe`/`UnexpectedEof`.
pub trait SerialLink: Read + Write + Send {
    /// Sets how long one `read` may wait for the first byte.
    fn set_timeout(&mut self, timeout: Duration) -> Result<()>;
    /// Discards bytes received but not yet read (stale replies before a resend).
    fn clear_input(&mut self) -> Result<()> {
        Ok(())
    }
}

/// A USB device with bulk endpoints.
pub trait UsbLink: Send {
    /// Writes `data` to the bulk OUT `endpoint`; returns the bytes written.
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> Result<usize>;
    /// Reads one transfer from the bulk IN `endpoint` into `buf`; returns the bytes read.
    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], timeout: Duration) -> Result<usize>;
}

/// A USB HID device exchanging reports.
pub trait HidLink: Send {
    /// Writes one output report; `report[0]` is the report ID (0 for unnumbered reports).
    fn write_report(&mut self, report: &[u8]) -> Result<usize>;
    /// Reads one input report into `buf`, waiting at most `timeout`; returns its length.
    fn read_report(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize>;
}
