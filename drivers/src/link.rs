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

/// Which USB (or USB HID) device to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum UsbSelector {
    /// The device at this bus number and address (as lsusb shows them); after an unplug it
    /// comes back at a new address, so a rig that must survive re-plugging names it by id.
    Address {
        /// Bus number.
        bus: u8,
        /// Device address on the bus.
        address: u8,
    },
    /// The first device with one of these vendor:product ids and, if given, this serial
    /// number string.
    Id {
        /// Acceptable (vendor id, product id) pairs, in order of preference.
        ids: Vec<(u16, u16)>,
        /// The serial number the device must report, if any.
        serial: Option<String>,
    },
}

impl std::fmt::Display for UsbSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Address { bus, address } => write!(f, "bus {bus} address {address}"),
            Self::Id { ids, serial } => {
                let ids: Vec<String> = ids
                    .iter()
                    .map(|(v, p)| format!("{v:04x}:{p:04x}"))
                    .collect();
                write!(f, "id {}", ids.join(" or "))?;
                if let Some(s) = serial {
                    write!(f, " serial {s}")?;
                }
                Ok(())
            }
        }
    }
}

impl UsbSelector {
    /// Whether a device with these ids (and serial, read only when asked for) matches.
    pub fn matches_id(&self, vid: u16, pid: u16, serial: impl FnOnce() -> Option<String>) -> bool {
        match self {
            Self::Address { .. } => false,
            Self::Id { ids, serial: want } => {
                ids.contains(&(vid, pid))
                    && want.as_ref().is_none_or(|w| serial().as_deref() == Some(w))
            }
        }
    }
}

/// Where USB bulk devices are found and opened: the system's USB stack
/// (`transport::usb::SystemUsb`), or an emulated bus whose devices tests plug and unplug.
/// Opening again after a disconnect is how a re-plugged device is picked up.
pub trait UsbBus: Send + Sync {
    /// Opens the device `selector` names and claims `interface`; `Unavailable` when none is
    /// present.
    fn open(&self, selector: &UsbSelector, interface: u8) -> Result<Box<dyn UsbLink>>;
}

/// Where USB HID devices are found and opened (`transport::hid::SystemHid`, or emulated).
pub trait HidBus: Send + Sync {
    /// Opens the device `selector` names; `Unavailable` when none is present.
    fn open(&self, selector: &UsbSelector) -> Result<Box<dyn HidLink>>;
}

impl<T: UsbLink + ?Sized> UsbLink for Box<T> {
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> Result<usize> {
        (**self).bulk_write(endpoint, data, timeout)
    }
    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        (**self).bulk_read(endpoint, buf, timeout)
    }
}

impl<T: HidLink + ?Sized> HidLink for Box<T> {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        (**self).write_report(report)
    }
    fn read_report(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        (**self).read_report(buf, timeout)
    }
}
