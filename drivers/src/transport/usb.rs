//! USB bulk devices via rusb (vendored libusb).
//!
//! Only `rusb::Context::new()` is used: rusb's global-context helpers panic where libusb cannot
//! initialise (containers, CI); a failing `Context::new()` becomes "no USB devices available".

use std::time::Duration;

use rusb::{Context, DeviceHandle, UsbContext};

use super::Candidate;
use crate::error::{Error, Result};
use crate::link::{UsbBus, UsbLink, UsbSelector};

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

/// The system's USB stack as a [`UsbBus`]: every `open` enumerates the devices afresh, so a
/// device unplugged and plugged back in (at a new address) is found again by its id.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemUsb;

impl UsbBus for SystemUsb {
    fn open(&self, selector: &UsbSelector, interface: u8) -> Result<Box<dyn UsbLink>> {
        let ctx = context()?;
        let device = find(&ctx, selector)?.ok_or_else(|| Error::Unavailable {
            what: format!("no USB device with {selector} found (check cable and permissions)"),
        })?;
        let handle = device.open().map_err(|e| Error::Unavailable {
            what: format!("USB device with {selector} found but not opened ({e}); check permissions (allphotons udev-rules)"),
        })?;
        // A kernel driver bound to the interface would refuse the claim; libusb detaches it
        // where the platform can (Linux).
        let _ = handle.set_auto_detach_kernel_driver(true);
        handle.claim_interface(interface).map_err(usb_error)?;
        Ok(Box::new(RusbLink { handle }))
    }
}

/// The device `selector` names among those present now.
pub(crate) fn find(ctx: &Context, selector: &UsbSelector) -> Result<Option<rusb::Device<Context>>> {
    let devices = ctx.devices().map_err(usb_error)?;
    for d in devices.iter() {
        let hit = match selector {
            UsbSelector::Address { bus, address } => {
                d.bus_number() == *bus && d.address() == *address
            }
            UsbSelector::Id { .. } => {
                let Ok(desc) = d.device_descriptor() else {
                    continue;
                };
                selector.matches_id(desc.vendor_id(), desc.product_id(), || {
                    let h = d.open().ok()?;
                    h.read_serial_number_string_ascii(&desc).ok()
                })
            }
        };
        if hit {
            return Ok(Some(d));
        }
    }
    Ok(None)
}

/// The vendor id, product id and serial number of the device at `bus`:`address` (for a HID
/// device named by address, which hidapi cannot open by address).
pub fn identify(bus: u8, address: u8) -> Result<Option<(u16, u16, Option<String>)>> {
    let ctx = context()?;
    let Some(d) = find(&ctx, &UsbSelector::Address { bus, address })? else {
        return Ok(None);
    };
    let desc = d.device_descriptor().map_err(usb_error)?;
    let serial = d
        .open()
        .ok()
        .and_then(|h| h.read_serial_number_string_ascii(&desc).ok());
    Ok(Some((desc.vendor_id(), desc.product_id(), serial)))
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
