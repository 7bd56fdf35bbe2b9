//! USB bulk devices via rusb (vendored libusb).
//!
//! Only `rusb::Context::new()` is used: rusb's global-context helpers panic where libusb cannot
//! initialise (containers, CI); a failing `Context::new()` becomes "no USB devices available".

use std::time::Duration;

use rusb::{Context, DeviceHandle, UsbContext};

use super::Candidate;
use crate::error::{Error, Result};
use crate::link::UsbLink;

fn usb_error(e: rusb::Error) -> Error {
    match e {
        rusb::Error::Timeout => Error::Timeout {
            waited_ms: 0,
            attempts: 1,
        },
        rusb::Error::NoDevice | rusb::Error::NotFound | rusb::Error::Pipe => Error::Disconnected {
            reason: format!("USB: {e}"),
        },
        rusb::Error::Busy => Error::Busy { attempts: 1 },
        e => Error::Io {
            kind: std::io::ErrorKind::Other,
            message: format!("USB: {e}"),
        },
    }
}

fn context() -> Result<Context> {
    Context::new().map_err(|e| Error::Unavailable {
        what: format!("no USB devices available (libusb could not initialise: {e})"),
    })
}

/// A claimed USB device as a [`UsbLink`].
#[derive(Debug)]
pub struct RusbLink {
    handle: DeviceHandle<Context>,
}

impl RusbLink {
    /// Opens the first device with `vid:pid` and claims `interface`.
    pub fn open(vid: u16, pid: u16, interface: u8) -> Result<Self> {
        let ctx = context()?;
        let handle = ctx
            .open_device_with_vid_pid(vid, pid)
            .ok_or_else(|| Error::Unavailable {
                what: format!(
                    "no USB device {vid:04X}:{pid:04X} found (check cable and permissions)"
                ),
            })?;
        handle.claim_interface(interface).map_err(usb_error)?;
        Ok(RusbLink { handle })
    }
}

impl UsbLink for RusbLink {
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> Result<usize> {
        self.handle
            .write_bulk(endpoint, data, timeout)
            .map_err(usb_error)
    }

    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        self.handle
            .read_bulk(endpoint, buf, timeout)
            .map_err(usb_error)
    }
}

/// USB devices present with VID:PID and the driver that would claim them.
pub fn list() -> Result<Vec<Candidate>> {
    let ctx = context()?;
    let devices = ctx.devices().map_err(usb_error)?;
    Ok(devices
        .iter()
        .filter_map(|d| {
            let desc = d.device_descriptor().ok()?;
            let (vid, pid) = (desc.vendor_id(), desc.product_id());
            Some(Candidate {
                transport: "usb",
                location: format!("bus {} address {}", d.bus_number(), d.address()),
                usb_id: Some((vid, pid)),
            })
        })
        .collect())
}
