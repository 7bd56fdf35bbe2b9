//! Real transports behind the link traits, and device discovery.
//!
//! Each is a cargo feature (all on by default) and builds without system libraries:
//! `serial` (serialport without libudev), `usb` (rusb with a vendored libusb), `hid` (hidapi's
//! pure-Rust Linux backend). Nothing above this crate names those crates.

#[cfg(feature = "hid")]
pub mod hid;
#[cfg(feature = "serial")]
pub mod serial;
#[cfg(feature = "usb")]
pub mod usb;

/// Which driver would claim a USB device, by VID:PID.
///
/// Sources: FTDI 0x0403:0xFAF0 for Thorlabs APT (hardware.md B.7 [C, weak]); LMM5 IDs (D [C]);
/// Opal Kelly 0x151F for the PF32 (E.1, VID unverified [?]).
pub fn driver_for_usb(vid: u16, pid: u16) -> Option<&'static str> {
    match (vid, pid) {
        (0x0403, 0xFAF0) => Some("apt (Thorlabs, FTDI serial)"),
        (0x0403, _) => Some("apt or zaber (FTDI serial; check the port)"),
        (0x1BDB, 0x0300) | (0x1428, 0x0300) => Some("lmm5 (HID)"),
        (0x151F, _) => Some("spad (Opal Kelly FrontPanel: needs the vendor library)"),
        _ => None,
    }
}

/// A device found by discovery.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// `serial`, `usb` or `hid`.
    pub transport: &'static str,
    /// Port path or bus/address.
    pub location: String,
    /// USB VID:PID, when known.
    pub usb_id: Option<(u16, u16)>,
    /// The driver that would claim it, when known.
    pub driver: Option<&'static str>,
}
