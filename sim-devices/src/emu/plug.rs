//! Emulated USB and HID buses with one device each that a test plugs in and pulls out:
//! [`EmulatedUsbBus`] and [`EmulatedHidBus`] implement the drivers' `UsbBus` / `HidBus`, the
//! seams the engine opens `spad-usb` and `lmm5` devices through, so the daemon's own rig
//! assembly and reconnect loop run against them exactly as against the system's USB stack.
//!
//! [`Plug::unplug`] fails every transfer on the links already open with `Disconnected` (as a
//! pulled cable does) and makes `open` find nothing; [`Plug::plug_in`] puts the device back at
//! a new bus address (as Linux does), so a rig that named it by `usb = "bus:address"` no longer
//! finds it while one that named it by `id` does. Links opened before an unplug stay dead after
//! the re-plug: a new open is needed, as with real hardware.

use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use allphotons_drivers::link::{HidBus, HidLink, UsbBus, UsbLink, UsbSelector};
use allphotons_drivers::{Error, Result};

/// The bus number the emulated devices sit on.
pub const BUS: u8 = 1;
/// The address of the first plugging; each re-plug takes the next.
pub const FIRST_ADDRESS: u8 = 5;

#[derive(Debug)]
struct PlugState {
    plugged: AtomicBool,
    /// Pluggings so far (starts at 0, the first plug-in); a link belongs to one.
    generation: AtomicU64,
    opens: AtomicU64,
}

/// Whether the emulated device is plugged in; clones share the plug.
#[derive(Debug, Clone)]
pub struct Plug(Arc<PlugState>);

impl Default for Plug {
    fn default() -> Self {
        Self(Arc::new(PlugState {
            plugged: AtomicBool::new(true),
            generation: AtomicU64::new(0),
            opens: AtomicU64::new(0),
        }))
    }
}

impl Plug {
    /// Pulls the cable: open links fail, `open` finds nothing.
    pub fn unplug(&self) {
        self.0.plugged.store(false, Ordering::SeqCst);
        self.0.generation.fetch_add(1, Ordering::SeqCst);
    }

    /// Plugs the device back in, at the next address.
    pub fn plug_in(&self) {
        self.0.plugged.store(true, Ordering::SeqCst);
    }

    /// Whether the device is plugged in.
    pub fn is_plugged(&self) -> bool {
        self.0.plugged.load(Ordering::SeqCst)
    }

    /// Successful opens so far.
    pub fn opens(&self) -> u64 {
        self.0.opens.load(Ordering::SeqCst)
    }

    /// The device's address now (bus [`BUS`]).
    pub fn address(&self) -> u8 {
        FIRST_ADDRESS.wrapping_add(self.generation() as u8)
    }

    fn generation(&self) -> u64 {
        self.0.generation.load(Ordering::SeqCst)
    }

    /// `Ok` while the link opened in `generation` is still connected.
    fn alive(&self, generation: u64, what: &str) -> Result<()> {
        if self.is_plugged() && self.generation() == generation {
            Ok(())
        } else {
            Err(Error::Disconnected {
                reason: format!("emulated {what} unplugged"),
            })
        }
    }
}

/// The id and serial the emulated device reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// Vendor id.
    pub vid: u16,
    /// Product id.
    pub pid: u16,
    /// Serial number string.
    pub serial: String,
    /// What the device is, for messages.
    pub what: &'static str,
}

impl Identity {
    fn check(&self, plug: &Plug, selector: &UsbSelector) -> Result<u64> {
        let found = plug.is_plugged()
            && match selector {
                UsbSelector::Address { bus, address } => *bus == BUS && *address == plug.address(),
                UsbSelector::Id { .. } => {
                    selector.matches_id(self.vid, self.pid, || Some(self.serial.clone()))
                }
            };
        if !found {
            return Err(Error::Unavailable {
                what: format!("no USB device with {selector} found (emulated bus)"),
            });
        }
        plug.0.opens.fetch_add(1, Ordering::SeqCst);
        Ok(plug.generation())
    }
}

/// A link that dies when its plugging ends.
struct Plugged<L> {
    inner: L,
    plug: Plug,
    generation: u64,
    what: &'static str,
}

impl<L> fmt::Debug for Plugged<L> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Plugged")
            .field("what", &self.what)
            .field("generation", &self.generation)
            .finish_non_exhaustive()
    }
}

impl<L: UsbLink> UsbLink for Plugged<L> {
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> Result<usize> {
        self.plug.alive(self.generation, self.what)?;
        self.inner.bulk_write(endpoint, data, timeout)
    }
    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        self.plug.alive(self.generation, self.what)?;
        let n = self.inner.bulk_read(endpoint, buf, timeout)?;
        // Pulled while the transfer was in flight: the data never arrived.
        self.plug.alive(self.generation, self.what)?;
        Ok(n)
    }
}

impl<L: HidLink> HidLink for Plugged<L> {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        self.plug.alive(self.generation, self.what)?;
        self.inner.write_report(report)
    }
    fn read_report(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize> {
        self.plug.alive(self.generation, self.what)?;
        self.inner.read_report(buf, timeout)
    }
}

/// Makes the device side of a new link.
pub type MakeUsb = Box<dyn Fn() -> Result<Box<dyn UsbLink>> + Send + Sync>;
/// Makes the device side of a new HID handle.
pub type MakeHid = Box<dyn Fn() -> Result<Box<dyn HidLink>> + Send + Sync>;

/// A bus with one emulated device on it: a USB bulk device ([`EmulatedUsbBus`], `make` a
/// [`MakeUsb`]) or a HID device ([`EmulatedHidBus`], a [`MakeHid`]).
pub struct EmulatedBus<M> {
    identity: Identity,
    plug: Plug,
    make: M,
}

/// A USB bus with one bulk device on it.
pub type EmulatedUsbBus = EmulatedBus<MakeUsb>;
/// A HID bus with one device on it.
pub type EmulatedHidBus = EmulatedBus<MakeHid>;

impl<M> fmt::Debug for EmulatedBus<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EmulatedBus")
            .field("identity", &self.identity)
            .field("plug", &self.plug)
            .finish_non_exhaustive()
    }
}

impl<M> EmulatedBus<M> {
    /// The device `identity`, plugged in; each open gets a fresh device side from `make`.
    pub fn new(identity: Identity, make: M) -> Self {
        Self {
            identity,
            plug: Plug::default(),
            make,
        }
    }

    /// The device's plug.
    pub fn plug(&self) -> Plug {
        self.plug.clone()
    }

    /// A link to the device named by `selector`: the device side from `make`, dying with this
    /// plugging.
    fn connect<L>(
        &self,
        selector: &UsbSelector,
        make: impl Fn() -> Result<L>,
    ) -> Result<Box<Plugged<L>>> {
        let generation = self.identity.check(&self.plug, selector)?;
        Ok(Box::new(Plugged {
            inner: make()?,
            plug: self.plug.clone(),
            generation,
            what: self.identity.what,
        }))
    }
}

impl UsbBus for EmulatedUsbBus {
    fn open(&self, selector: &UsbSelector, _interface: u8) -> Result<Box<dyn UsbLink>> {
        Ok(self.connect(selector, &self.make)?)
    }
}

impl HidBus for EmulatedHidBus {
    fn open(&self, selector: &UsbSelector) -> Result<Box<dyn HidLink>> {
        Ok(self.connect(selector, &self.make)?)
    }
}

/// A bus with nothing on it (the rig's other bus, where a test plugs in only one device).
#[derive(Debug, Clone, Copy, Default)]
pub struct EmptyBus;

impl UsbBus for EmptyBus {
    fn open(&self, selector: &UsbSelector, _interface: u8) -> Result<Box<dyn UsbLink>> {
        Err(Error::Unavailable {
            what: format!("no USB device with {selector} found (empty emulated bus)"),
        })
    }
}

impl HidBus for EmptyBus {
    fn open(&self, selector: &UsbSelector) -> Result<Box<dyn HidLink>> {
        Err(Error::Unavailable {
            what: format!("no HID device with {selector} found (empty emulated bus)"),
        })
    }
}
