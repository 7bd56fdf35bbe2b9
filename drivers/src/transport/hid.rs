//! USB HID devices via hidapi (pure-Rust Linux backend, no libudev).

use std::time::Duration;

use hidapi::{HidApi, HidDevice, HidError};

use super::Candidate;
use crate::error::{Error, Result};
use crate::link::HidLink;

fn hid_error(e: HidError) -> Error {
    Error::Io {
        kind: std::io::ErrorKind::Other,
        message: format!("HID: {e}"),
    }
}

fn api() -> Result<HidApi> {
    HidApi::new().map_err(|e| Error::Unavailable {
        what: format!("no HID devices available ({e})"),
    })
}

/// An open HID device as a [`HidLink`].
#[derive(Debug)]
pub struct HidapiLink {
    device: HidDevice,
}

impl HidapiLink {
    /// Opens the first device with `vid:pid`.
    pub fn open(vid: u16, pid: u16) -> Result<Self> {
        let device = api()?.open(vid, pid).map_err(|e| Error::Unavailable {
            what: format!("no HID device {vid:04X}:{pid:04X} ({e}); check cable and udev rules"),
        })?;
        Ok(HidapiLink { device })
    }
}

impl HidLink for HidapiLink {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        self.device.write(report).map_err(hid_error)
    }

    fn read_report(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        let ms = i32::try_from(timeout.as_millis()).unwrap_or(i32::MAX);
        self.device.read_timeout(buf, ms).map_err(hid_error)
    }
}

/// HID devices present with VID:PID and the driver that would claim them.
pub fn list() -> Result<Vec<Candidate>> {
    let api = api()?;
    Ok(api
        .device_list()
        .map(|d| Candidate {
            transport: "hid",
            location: d.path().to_string_lossy().into_owned(),
            usb_id: Some((d.vendor_id(), d.product_id())),
        })
        .collect())
}
