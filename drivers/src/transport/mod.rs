//! Real transports behind the link traits, and device discovery (locations and USB ids only:
//! no driver names, which live in the device registry, `allphotons_config::registry`).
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

/// A device found by discovery.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// `serial`, `usb` or `hid`.
    pub transport: &'static str,
    /// Port path or bus/address.
    pub location: String,
    /// USB VID:PID, when known (which driver claims it is the device registry's word,
    /// `allphotons_config::registry::claim_usb`, looked up by the daemon).
    pub usb_id: Option<(u16, u16)>,
}
