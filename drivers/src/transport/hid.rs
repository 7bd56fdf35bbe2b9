//! USB HID devices via hidapi (pure-Rust Linux backend, no libudev).

use std::time::Duration;

use hidapi::{HidApi, HidDevice, HidError};

use super::Candidate;
use crate::error::{Error, Result};
use crate::link::{HidBus, HidLink, UsbSelector};

/// A HID failure as a driver error; an unplugged device (the poll's hang-up, or the kernel's
/// `ENODEV` / `EIO` / `ENXIO` on the hidraw node) is `Disconnected`, so the service treats it
/// as a lost link and reopens it.
fn hid_error(e: HidError) -> Error {
    const EIO: i32 = 5;
    const ENXIO: i32 = 6;
    const ENODEV: i32 = 19;
    let gone = match &e {
        HidError::IoError { error } => {
            matches!(error.raw_os_error(), Some(EIO | ENXIO | ENODEV))
                || error.kind() == std::io::ErrorKind::BrokenPipe
        }
        // hidapi 2.6's linux-native backend reports a hang-up on the hidraw node as
        // "unexpected poll error (device disconnected)" (src/linux_native.rs, read_timeout).
        HidError::HidApiError { message } => message.contains("disconnected"),
        _ => false,
    };
    if gone {
        Error::Disconnected {
            reason: format!("HID: {e}"),
        }
    } else {
        Error::Io {
            kind: std::io::ErrorKind::Other,
            message: format!("HID: {e}"),
        }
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

impl HidLink for HidapiLink {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        self.device.write(report).map_err(hid_error)
    }

    fn read_report(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        let ms = i32::try_from(timeout.as_millis()).unwrap_or(i32::MAX);
        self.device.read_timeout(buf, ms).map_err(hid_error)
    }
}

/// The system's HID devices as a [`HidBus`]: every `open` enumerates afresh, so a device
/// plugged back in is found again. A device named by USB address is identified through the
/// USB stack first (hidapi opens by id and serial, not by address).
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemHid;

impl HidBus for SystemHid {
    fn open(&self, selector: &UsbSelector) -> Result<Box<dyn HidLink>> {
        let by_id = match selector {
            UsbSelector::Id { .. } => selector.clone(),
            #[cfg(feature = "usb")]
            UsbSelector::Address { bus, address } => match super::usb::identify(*bus, *address)? {
                Some((vid, pid, serial)) => UsbSelector::Id {
                    ids: vec![(vid, pid)],
                    serial,
                },
                None => {
                    return Err(Error::Unavailable {
                        what: format!("no USB device at {selector} (check cable and udev rules)"),
                    })
                }
            },
            #[cfg(not(feature = "usb"))]
            UsbSelector::Address { .. } => {
                return Err(Error::Unsupported {
                    what: format!(
                    "a HID device by USB address ({selector}) needs the usb feature; name it by id"
                ),
                })
            }
        };
        let api = api()?;
        let info = api
            .device_list()
            .find(|d| {
                by_id.matches_id(d.vendor_id(), d.product_id(), || {
                    d.serial_number().map(str::to_owned)
                })
            })
            .ok_or_else(|| Error::Unavailable {
                what: format!("no HID device with {selector} found; check cable and udev rules"),
            })?;
        let device = info.open_device(&api).map_err(|e| Error::Unavailable {
            what: format!(
                "HID device with {selector} found but not opened ({e}); check udev rules"
            ),
        })?;
        Ok(Box::new(HidapiLink { device }))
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
