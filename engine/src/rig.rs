//! The devices a `rig.toml` names, opened through the real drivers: the NKT SuperK (with its
//! SELECT RF driver when `[devices.aotf]` is `superk-select` on `bus = "laser"`) on its serial
//! port, and the stage (Thorlabs APT or Zaber ASCII) on its serial port with the rig's soft
//! limits. `driver = "sim"` devices are built by the callers (`cmd::serve`).
//!
//! A mixed rig, a real-protocol laser (a lab SuperK, or the NKT emulator's pty) beside the
//! simulated camera, is a [`MirroredSource`]: every laser and AOTF command goes to the real
//! driver first and, once the laser has acknowledged it, to a simulated source whose optical
//! state the simulated camera sees; every status read copies the laser's own emission bit into
//! it (so a watchdog trip or an interlock on the real laser darkens the simulated camera too).
//! The emulator (`allphotons emulate nkt`) runs in its own process, so the camera cannot share
//! its state directly; the mirror is the laser's state as the laser reports it over the wire.
//!
//! The PF32 camera (`driver = "pf32"`) is opened through the vendor's C library at run time
//! ([`open_pf32`], `allphotons_drivers::device::pf32`): rig.toml's `library`, or the vendor's
//! library name on the loader path. The simulated library `allphotons-pf32-sim` has the same C
//! ABI, so the daemon's PF32 path runs in CI through the real loader.
//!
//! The PTU replay camera (`driver = "ptu-replay"`, [`open_ptu_replay`]) streams a PicoQuant
//! file's records as the camera's frames ([`crate::ptu_replay`]).

use std::sync::Arc;
use std::time::Duration;

use allphotons_config::registry::{self, DriverKind, DriverName};
use allphotons_config::rig::{Connection, Device, StageLimits};
use allphotons_config::RigConfig;
use allphotons_drivers::codec::apt::Scale;
use allphotons_drivers::codec::interbus::rf;
use allphotons_drivers::codec::spad::FrameFormat;
use allphotons_drivers::codec::RetryPolicy;
use allphotons_drivers::device::apt::{AptAxis, AptStage};
use allphotons_drivers::device::lmm5::Lmm5;
use allphotons_drivers::device::pf32::{default_library, Pf32};
use allphotons_drivers::device::source::LaserWithAotf;
use allphotons_drivers::device::spad::SpadUsb;
use allphotons_drivers::device::superk::{SuperK, SuperKConfig};
use allphotons_drivers::device::zaber::{ZaberAxis, ZaberStage};
use allphotons_drivers::device::{Aotf, Instrument, Interlock, Laser, LaserStatus, SoftLimits};
use allphotons_drivers::link::{HidBus, UsbBus, UsbSelector};
use allphotons_drivers::transport::hid::SystemHid;
use allphotons_drivers::transport::serial::SerialPortLink;
use allphotons_drivers::transport::usb::SystemUsb;
use allphotons_drivers::Result as DeviceResult;
use allphotons_sim_devices::rig::{SimOptics, SimSource};

use crate::ptu_replay::PtuReplay;

/// Why a device of `rig.toml` could not be opened. Each message names the `[devices.<role>]`
/// table, the port, library or USB device at fault and what to check; a driver's own error is
/// part of the message (it is not a separate `source`, so `{e}` and `{e:#}` read the same).
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// The device's connection is not of the kind its driver needs.
    #[error("devices.{role}: expected {expected}, got {got}")]
    Connection {
        /// The `[devices.<role>]` table.
        role: String,
        /// What the driver needs: "a serial port", "a USB device", "the vendor library".
        expected: &'static str,
        /// The connection rig.toml gave, as written in the message.
        got: String,
    },
    /// The driver of `[devices.<role>]` is not the kind of device the role needs.
    #[error("devices.{role}: driver \"{driver}\" is not {what}")]
    WrongKind {
        /// The `[devices.<role>]` table.
        role: &'static str,
        /// The driver rig.toml names.
        driver: DriverName,
        /// What the role needs: "a camera", "a serial stage".
        what: &'static str,
    },
    /// A USB device named by driver without an id, and the registry lists none for it.
    #[error("devices.{role}: driver \"{driver}\" has no registered USB id; give id = \"VID:PID\"")]
    NoUsbId {
        /// The `[devices.<role>]` table.
        role: &'static str,
        /// The driver rig.toml names.
        driver: DriverName,
    },
    /// The device's link (USB, HID, the vendor library) could not be opened.
    #[error("devices.{role}: {error}")]
    Open {
        /// The `[devices.<role>]` table.
        role: &'static str,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
    /// The USB camera did not take the SPAD frame format.
    #[error(
        "devices.spad: the USB device with {selector} did not take the SPAD frame format: {error}"
    )]
    SpadFormat {
        /// The device, as its selector prints.
        selector: String,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
    /// The HID device does not answer as an LMM5.
    #[error("devices.aotf: the HID device with {selector} does not answer as an LMM5: {error}")]
    NotLmm5 {
        /// The device, as its selector prints.
        selector: String,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
    /// The SuperK's serial port could not be opened.
    #[error("devices.laser: cannot open the SuperK's port {path}; check rig.toml's port: {error}")]
    SuperKPort {
        /// The port.
        path: String,
        /// The transport's error.
        error: allphotons_drivers::Error,
    },
    /// The SuperK did not connect (see [`superk_connect_failure`]).
    #[error("devices.laser: {}", superk_connect_failure(path, error))]
    SuperKConnect {
        /// The port.
        path: String,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
    /// The stage's serial port could not be opened.
    #[error("devices.stage: cannot open the {dialect} port {path}: {error}")]
    StagePort {
        /// "APT" or "Zaber".
        dialect: &'static str,
        /// The port.
        path: String,
        /// The transport's error.
        error: allphotons_drivers::Error,
    },
    /// Nothing on the stage's port answers as its controller.
    #[error("devices.stage: no {controller} on {path}: {error}")]
    NoStage {
        /// "APT controller" or "Zaber device".
        controller: &'static str,
        /// The port.
        path: String,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
}

/// What the functions of this module return.
pub type RigResult<T> = Result<T, RigError>;

/// Encoder counts per mm of a KDC101 with a Z8 motor (docs/protocols.md B.8, S-THM).
pub const APT_COUNTS_PER_MM: f64 = 34_554.96;
/// Microsteps per mm of the Zaber default (as `allphotons stage`).
pub const ZABER_COUNTS_PER_MM: f64 = 20_997.375;

/// The devices `serve` cannot drive, each with the reason, before anything is opened. One
/// `match` per role over the registry's typed [`DriverName`]; a driver the registry marks as
/// not served (`DriverInfo::served`) is refused here (`registry_and_service_agree`).
pub fn unsupported(rig: &RigConfig) -> Vec<String> {
    let d = &rig.devices;
    let mut out = Vec::new();
    match d.spad.driver {
        DriverName::Sim | DriverName::Pf32 | DriverName::SpadUsb | DriverName::PtuReplay => {}
        other => out.push(not_served("spad", other)),
    }
    match d.laser.driver {
        DriverName::Sim | DriverName::SuperK => {}
        other => out.push(not_served("laser", other)),
    }
    if let Some(aotf) = &d.aotf {
        match (aotf.driver, &aotf.connection) {
            (DriverName::SuperKSelect, Connection::LaserBus)
            | (DriverName::Lmm5, _)
            | (DriverName::Sim, _) => {}
            (DriverName::SuperKSelect, _) => out.push(
                "devices.aotf (driver \"superk-select\"): a SELECT on a port of its own is not \
                 supported; address it through the laser with bus = \"laser\""
                    .to_owned(),
            ),
            (other, _) => out.push(format!(
                "devices.aotf (driver \"{other}\"): not wired into the service yet; use \
                 \"superk-select\" with bus = \"laser\", \"lmm5\" or \"sim\""
            )),
        }
        if aotf.driver != DriverName::Sim && d.laser.driver == DriverName::Sim {
            out.push(
                "devices.aotf: a real AOTF beside a simulated laser; make both sim or both \
                 SuperK"
                    .to_owned(),
            );
        }
    }
    if let Some(stage) = &d.stage {
        match stage.driver {
            DriverName::Sim | DriverName::Apt | DriverName::Zaber => {}
            other => out.push(not_served("stage", other)),
        }
    }
    out
}

/// A driver the registry accepts for `role` but the service has no constructor for.
fn not_served(role: &str, driver: DriverName) -> String {
    format!("devices.{role} (driver \"{driver}\"): not wired into the service yet")
}

fn port(device: &Device, role: &str) -> RigResult<String> {
    match &device.connection {
        Connection::Serial(p) => Ok(p.clone()),
        other => Err(RigError::Connection {
            role: role.to_owned(),
            expected: "a serial port",
            got: format!("{other:?}"),
        }),
    }
}

/// Where the rig's USB and HID devices are found: the system's USB stack and hidapi
/// ([`Buses::system`]), or emulated buses whose devices a test unplugs and plugs back in
/// (`allphotons_sim_devices::emu::plug`). Every open enumerates afresh, so reopening after a
/// disconnect is how a re-plugged device is picked up.
#[derive(Clone)]
pub struct Buses {
    /// USB bulk devices.
    pub usb: Arc<dyn UsbBus>,
    /// USB HID devices.
    pub hid: Arc<dyn HidBus>,
}

impl std::fmt::Debug for Buses {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Buses").finish_non_exhaustive()
    }
}

impl Buses {
    /// The machine's own USB and HID devices.
    pub fn system() -> Self {
        Self {
            usb: Arc::new(SystemUsb),
            hid: Arc::new(SystemHid),
        }
    }
}

/// Reopens a device after its link went down; the attempt number counts from 1.
pub type Reopen = Box<dyn FnMut(u64) -> Result<Box<dyn Instrument>, String> + Send>;

/// The USB interface the SPAD camera's bulk endpoints sit on (docs/protocols.md E).
pub const SPAD_USB_INTERFACE: u8 = 0;

/// Which USB device `[devices.<role>]` names: its bus address, or its id (rig.toml's, else
/// the ids the registry lists for the driver) and serial.
pub fn usb_selector(device: &Device, kind: DriverKind) -> RigResult<UsbSelector> {
    let role = kind.role();
    match &device.connection {
        Connection::Usb { bus, address } => Ok(UsbSelector::Address {
            bus: *bus,
            address: *address,
        }),
        Connection::UsbMatch { id, serial } => {
            let ids = match id {
                Some(id) => vec![*id],
                None => registry::lookup(kind, device.driver)
                    .map(|info| {
                        info.usb_ids
                            .iter()
                            .filter_map(|u| Some((u.vid, u.pid?)))
                            .collect()
                    })
                    .unwrap_or_default(),
            };
            if ids.is_empty() {
                return Err(RigError::NoUsbId {
                    role,
                    driver: device.driver,
                });
            }
            Ok(UsbSelector::Id {
                ids,
                serial: serial.clone(),
            })
        }
        other => Err(RigError::Connection {
            role: role.to_owned(),
            expected: "a USB device",
            got: format!("{other:?}"),
        }),
    }
}

/// Opens the `spad-usb` camera of `[devices.spad]` on `usb` and sends it the full 16-bit
/// format with footer (the frame counter that counts dropped frames).
pub fn open_spad_usb(device: &Device, usb: &dyn UsbBus) -> RigResult<SpadUsb> {
    let selector = usb_selector(device, DriverKind::Camera)?;
    let link = usb
        .open(&selector, SPAD_USB_INTERFACE)
        .map_err(|error| RigError::Open {
            role: "spad",
            error,
        })?;
    SpadUsb::connect(link, FrameFormat::FULL16).map_err(|error| RigError::SpadFormat {
        selector: selector.to_string(),
        error,
    })
}

/// Opens the LMM5 combiner of `[devices.aotf]` on `hid` (its lines from rig.toml's
/// `lines_nm`); reads its firmware version, so a device that does not answer is refused here.
pub fn open_lmm5(device: &Device, hid: &dyn HidBus) -> RigResult<Lmm5> {
    let selector = usb_selector(device, DriverKind::Aotf)?;
    let link = hid.open(&selector).map_err(|error| RigError::Open {
        role: "aotf",
        error,
    })?;
    Lmm5::connect(link, device.lines_nm.clone()).map_err(|error| RigError::NotLmm5 {
        selector: selector.to_string(),
        error,
    })
}

/// The camera `[devices.spad]` names, opened: `None` for the simulated camera (the caller
/// builds that one).
pub fn open_camera(device: &Device, buses: &Buses) -> RigResult<Option<Box<dyn Instrument>>> {
    Ok(match device.driver {
        DriverName::Sim => None,
        DriverName::Pf32 => Some(Box::new(open_pf32(device)?)),
        DriverName::SpadUsb => Some(Box::new(open_spad_usb(device, buses.usb.as_ref())?)),
        DriverName::PtuReplay => Some(Box::new(open_ptu_replay(device)?)),
        other => {
            return Err(RigError::WrongKind {
                role: "spad",
                driver: other,
                what: "a camera",
            })
        }
    })
}

/// Opens the PTU replay camera of `[devices.spad]` (`path` and the mapping keys): the file's
/// header is read and checked against the mapping here, so a damaged file is named before the
/// service starts (`crate::ptu_replay`).
pub fn open_ptu_replay(device: &Device) -> RigResult<PtuReplay> {
    let (Connection::File(path), Some(mapping)) = (&device.connection, &device.replay) else {
        return Err(RigError::Connection {
            role: "spad".to_owned(),
            expected: "a file (path = \"FILE.ptu\")",
            got: format!("{:?}", device.connection),
        });
    };
    PtuReplay::open(path, mapping).map_err(|error| RigError::Open {
        role: "spad",
        error,
    })
}

/// The real light source of a rig whose laser is not simulated: the SuperK (with its SELECT
/// when the AOTF is on its bus), or the SuperK beside an LMM5 on HID ([`LaserWithAotf`]).
pub fn open_real_source(rig: &RigConfig, buses: &Buses) -> RigResult<Box<dyn Instrument>> {
    let superk = Box::new(open_superk(rig)?);
    match &rig.devices.aotf {
        Some(aotf) if aotf.driver == DriverName::Lmm5 => {
            let lmm5 = open_lmm5(aotf, buses.hid.as_ref())?;
            let joined = LaserWithAotf::new(superk, Box::new(lmm5))
                .expect("a SuperK is a laser and an LMM5 an AOTF");
            Ok(Box::new(joined))
        }
        _ => Ok(superk),
    }
}

/// The rig's hardware, opened the way `allphotons serve` opens it: each device `rig.toml`
/// names with a real driver, and how to reopen the camera and the source after their link
/// went down. Simulated devices are left to the caller (`None`).
pub struct RigDevices {
    /// The real camera, if the rig has one.
    pub camera: Option<Box<dyn Instrument>>,
    /// Reopens it (a re-plugged camera, found again by id or by its library).
    pub reopen_camera: Option<Reopen>,
    /// The real laser (and AOTF), mirrored into `optics` for a simulated camera.
    pub source: Option<Box<dyn Instrument>>,
    /// Reopens it.
    pub reopen_source: Option<Reopen>,
    /// The real stage with the rig's soft limits.
    pub stage: Option<Box<dyn Instrument>>,
}

impl std::fmt::Debug for RigDevices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RigDevices")
            .field("camera", &self.camera)
            .field("source", &self.source)
            .field("stage", &self.stage)
            .finish_non_exhaustive()
    }
}

/// Opens the hardware of `rig` on `buses`: the camera first (a camera that is not there is
/// named before any port is opened), then the laser (its acknowledged state mirrored into
/// `optics`, which a simulated camera sees), then the stage. Call [`unsupported`] first.
pub fn open_devices(rig: &RigConfig, buses: &Buses, optics: &SimOptics) -> RigResult<RigDevices> {
    let camera = open_camera(&rig.devices.spad, buses)?;
    let reopen_camera = camera.is_some().then(|| {
        let (device, buses) = (rig.devices.spad.clone(), buses.clone());
        Box::new(move |_attempt: u64| match open_camera(&device, &buses) {
            Ok(Some(camera)) => Ok(camera),
            Ok(None) => Err("the camera is simulated".to_owned()),
            Err(e) => Err(format!("{e:#}")),
        }) as Reopen
    });
    let (source, reopen_source) = if rig.devices.laser.driver == DriverName::Sim {
        (None, None)
    } else {
        let open = {
            let (rig, buses, optics) = (rig.clone(), buses.clone(), optics.clone());
            move || -> RigResult<Box<dyn Instrument>> {
                let real = open_real_source(&rig, &buses)?;
                Ok(Box::new(MirroredSource::new(
                    real,
                    SimSource::new(optics.clone()),
                )))
            }
        };
        let source = open()?;
        let reopen = Box::new(move |_attempt: u64| open().map_err(|e| format!("{e:#}"))) as Reopen;
        (Some(source), Some(reopen))
    };
    let stage = match (&rig.devices.stage, &rig.stage) {
        (Some(dev), Some(limits)) if dev.driver != DriverName::Sim => {
            Some(open_stage(dev, limits)?)
        }
        _ => None,
    };
    Ok(RigDevices {
        camera,
        reopen_camera,
        source,
        reopen_source,
        stage,
    })
}

/// Opens the PF32 camera of `[devices.spad]` through the vendor's library (rig.toml's
/// `library`, else [`default_library`] on the loader path). The error names the library, the
/// symbol or the camera status at fault and what to install.
pub fn open_pf32(device: &Device) -> RigResult<Pf32> {
    let library = match &device.connection {
        Connection::VendorLibrary { library, .. } => {
            library.clone().unwrap_or_else(default_library)
        }
        other => {
            return Err(RigError::Connection {
                role: "spad".to_owned(),
                expected: "the vendor library",
                got: format!("{other:?}"),
            })
        }
    };
    Pf32::open(&library).map_err(|error| RigError::Open {
        role: "spad",
        error,
    })
}

/// Opens the SuperK on its port (arming its watchdog; the RF driver too when the rig's AOTF is
/// the SELECT on the laser's bus).
pub fn open_superk(rig: &RigConfig) -> RigResult<SuperK> {
    let path = port(&rig.devices.laser, "laser")?;
    let select = rig
        .devices
        .aotf
        .as_ref()
        .is_some_and(|a| a.driver == DriverName::SuperKSelect);
    let link = SerialPortLink::open_nkt(&path).map_err(|error| RigError::SuperKPort {
        path: path.clone(),
        error,
    })?;
    let cfg = SuperKConfig {
        rf: select.then_some(rf::ADDRESS),
        ..SuperKConfig::default()
    };
    SuperK::connect(Box::new(link), cfg).map_err(|error| RigError::SuperKConnect { path, error })
}

/// What a failed SuperK connect means, by the kind of failure: silence is "nobody answering",
/// but a NACK or a foreign reply means something did answer, and saying otherwise sends the
/// operator to check cables that are fine.
pub fn superk_connect_failure(path: &str, e: &allphotons_drivers::Error) -> String {
    use allphotons_drivers::Error as E;
    match e {
        E::Timeout { .. } | E::Disconnected { .. } => {
            format!("no NKT SuperK answering on {path}; is it powered and connected? ({e})")
        }
        E::Rejected { reason } => format!(
            "a device on {path} answered but refused the SuperK's requests ({reason}); is the \
             laser at module address 0x0F, or is another NKT module on this port?"
        ),
        E::Protocol { .. } => format!(
            "something answers on {path}, but not as a SuperK EXTREME/FIANIUM: {e}; check that \
             rig.toml's port is the laser's"
        ),
        other => format!("the SuperK on {path} could not be set up: {other}"),
    }
}

/// Opens the stage on its port with the rig's soft limits (axis 0 = x, axis 1 = z).
pub fn open_stage(device: &Device, limits: &StageLimits) -> RigResult<Box<dyn Instrument>> {
    let path = port(device, "stage")?;
    let lim = |r: [f64; 2]| SoftLimits {
        min_mm: r[0],
        max_mm: r[1],
    };
    let limits = [lim(limits.x_mm), lim(limits.z_mm)];
    let policy = RetryPolicy {
        timeout: Duration::from_millis(300),
        attempts: 3,
    };
    Ok(match device.driver {
        DriverName::Apt => {
            let link = SerialPortLink::open_apt(&path).map_err(|error| RigError::StagePort {
                dialect: "APT",
                path: path.clone(),
                error,
            })?;
            // Two bays of a rack controller (docs/protocols.md B.3), channel 1 each.
            let axes = (0..2)
                .map(|i| AptAxis {
                    dest: 0x21 + i as u8,
                    channel: 1,
                    scale: Scale::kdc101(APT_COUNTS_PER_MM),
                    limits: limits[i],
                })
                .collect();
            Box::new(
                AptStage::connect(Box::new(link), axes, policy).map_err(|error| {
                    RigError::NoStage {
                        controller: "APT controller",
                        path: path.clone(),
                        error,
                    }
                })?,
            )
        }
        DriverName::Zaber => {
            let link = SerialPortLink::open_zaber(&path).map_err(|error| RigError::StagePort {
                dialect: "Zaber",
                path: path.clone(),
                error,
            })?;
            let axes = (0..2)
                .map(|i| ZaberAxis {
                    device: 1,
                    axis: i as u8 + 1,
                    counts_per_mm: ZABER_COUNTS_PER_MM,
                    limits: limits[i],
                })
                .collect();
            Box::new(
                ZaberStage::connect(Box::new(link), axes, policy).map_err(|error| {
                    RigError::NoStage {
                        controller: "Zaber device",
                        path: path.clone(),
                        error,
                    }
                })?,
            )
        }
        other => {
            return Err(RigError::WrongKind {
                role: "stage",
                driver: other,
                what: "a serial stage",
            })
        }
    })
}

/// A real laser (and AOTF) whose acknowledged state is mirrored into a simulated source, so a
/// simulated camera sees the real laser's light (see the module doc).
#[derive(Debug)]
pub struct MirroredSource {
    real: Box<dyn Instrument>,
    mirror: SimSource,
    channels: usize,
}

impl MirroredSource {
    /// Mirrors `real` into `mirror`. Without an AOTF on the real source the mirror's AOTF is
    /// left fully open at 700 nm (a laser line straight onto the scene).
    pub fn new(mut real: Box<dyn Instrument>, mut mirror: SimSource) -> Self {
        let channels = real.as_aotf().map_or(0, |a| a.channels());
        if channels == 0 {
            let a = mirror.as_aotf().expect("the simulated source has an AOTF");
            let _ = a.set_wavelength(0, 700.0);
            let _ = a.set_amplitude(0, 100.0);
            let _ = a.set_rf(true);
        }
        Self {
            real,
            mirror,
            channels,
        }
    }

    fn real_laser(&mut self) -> &mut dyn Laser {
        self.real.as_laser().expect("checked when built")
    }

    fn mirror_laser(&mut self) -> &mut dyn Laser {
        self.mirror
            .as_laser()
            .expect("the simulated source is a laser")
    }
}

impl Instrument for MirroredSource {
    fn describe(&self) -> String {
        format!(
            "{} (mirrored into the simulated camera's optics)",
            self.real.describe()
        )
    }
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        self.real.as_laser()?;
        Some(self)
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        self.real.as_aotf()?;
        Some(self)
    }
}

impl Laser for MirroredSource {
    fn set_emission(&mut self, on: bool) -> DeviceResult<()> {
        let result = self.real_laser().set_emission(on);
        // Off is mirrored even when the command failed: the camera must never see light the
        // laser may not be giving.
        if result.is_ok() || !on {
            let _ = self.mirror_laser().set_emission(on && result.is_ok());
        }
        result
    }
    fn set_power(&mut self, percent: f64) -> DeviceResult<()> {
        self.real_laser().set_power(percent)?;
        self.mirror_laser().set_power(percent)
    }
    fn power(&mut self) -> DeviceResult<f64> {
        self.real_laser().power()
    }
    fn interlock(&mut self) -> DeviceResult<Interlock> {
        self.real_laser().interlock()
    }
    fn reset_interlock(&mut self) -> DeviceResult<()> {
        self.real_laser().reset_interlock()
    }
    fn set_watchdog(&mut self, interval: Duration) -> DeviceResult<()> {
        self.real_laser().set_watchdog(interval)
    }
    fn watchdog(&mut self) -> DeviceResult<Duration> {
        self.real_laser().watchdog()
    }
    fn status(&mut self) -> DeviceResult<LaserStatus> {
        let s = self.real_laser().status();
        match &s {
            Ok(st) if !st.emission => {
                let _ = self.mirror_laser().set_emission(false);
            }
            Ok(_) => {}
            Err(_) => {
                let _ = self.mirror_laser().set_emission(false);
            }
        }
        s
    }
}

impl Aotf for MirroredSource {
    fn channels(&self) -> usize {
        self.channels
    }
    fn set_wavelength(&mut self, channel: usize, nm: f64) -> DeviceResult<()> {
        self.real
            .as_aotf()
            .expect("checked in as_aotf")
            .set_wavelength(channel, nm)?;
        if channel == 0 {
            let _ = self.mirror.as_aotf().map(|a| a.set_wavelength(0, nm));
        }
        Ok(())
    }
    fn set_amplitude(&mut self, channel: usize, percent: f64) -> DeviceResult<()> {
        self.real
            .as_aotf()
            .expect("checked in as_aotf")
            .set_amplitude(channel, percent)?;
        if channel == 0 {
            let _ = self.mirror.as_aotf().map(|a| a.set_amplitude(0, percent));
        }
        Ok(())
    }
    fn check_link(&mut self) -> DeviceResult<()> {
        self.real
            .as_aotf()
            .expect("checked in as_aotf")
            .check_link()
    }
    fn set_rf(&mut self, on: bool) -> DeviceResult<()> {
        let result = self.real.as_aotf().expect("checked in as_aotf").set_rf(on);
        if result.is_ok() || !on {
            let _ = self
                .mirror
                .as_aotf()
                .map(|a| a.set_rf(on && result.is_ok()));
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use allphotons_sim_devices::rig::{SimOptics, SourceConfig};

    use allphotons_config::registry::{DriverKind, Transport, DRIVERS};

    use super::*;

    /// The registry walked against the service: a driver it marks served is accepted by
    /// [`unsupported`] (a real AOTF beside the SuperK it needs), every other one refused with
    /// its role and name.
    #[test]
    fn registry_and_service_agree() {
        for info in DRIVERS {
            let mut rig = RigConfig::sim();
            let connection = match info.transport {
                Transport::Sim => Connection::Sim,
                Transport::Serial => Connection::Serial("/dev/ttyTEST9".into()),
                Transport::SerialOrLaserBus => Connection::LaserBus,
                Transport::Usb | Transport::Hid => Connection::UsbMatch {
                    id: Some((0x1209, 0x0001)),
                    serial: None,
                },
                Transport::VendorLibrary => Connection::VendorLibrary {
                    library: Some("/opt/test/libPF32_API.so".into()),
                    usb: None,
                },
                Transport::File => Connection::File("/data/test.ptu".into()),
            };
            let device = Device::new(info.name, connection);
            match info.kind {
                DriverKind::Camera => rig.devices.spad = device,
                DriverKind::Laser => rig.devices.laser = device,
                DriverKind::Aotf => {
                    if info.name != DriverName::Sim {
                        rig.devices.laser = Device::new(
                            DriverName::SuperK,
                            Connection::Serial("/dev/ttyTEST8".into()),
                        );
                    }
                    rig.devices.aotf = Some(device);
                }
                DriverKind::Stage => rig.devices.stage = Some(device),
            }
            let refused = unsupported(&rig);
            if info.served {
                assert!(refused.is_empty(), "{info:?}: {refused:?}");
            } else {
                let prefix = format!("devices.{} (driver \"{}\")", info.kind.role(), info.name);
                assert!(
                    refused.len() == 1 && refused[0].starts_with(&prefix),
                    "{info:?}: {refused:?}"
                );
            }
        }
    }

    /// A simulated source standing in for the real laser (its optics are the "laser's" state),
    /// mirrored into a second set of optics (the camera's).
    fn pair() -> (MirroredSource, SimOptics, SimOptics) {
        let real = SimOptics::new(SourceConfig::default());
        let seen = SimOptics::new(SourceConfig::default());
        let m = MirroredSource::new(
            Box::new(SimSource::new(real.clone())),
            SimSource::new(seen.clone()),
        );
        (m, real, seen)
    }

    #[test]
    fn acknowledged_commands_reach_the_camera_and_a_laser_that_went_off_darkens_it() {
        let (mut m, real, seen) = pair();
        m.as_laser().unwrap().set_power(40.0).unwrap();
        let a = m.as_aotf().unwrap();
        a.set_wavelength(0, 628.0).unwrap();
        a.set_amplitude(0, 80.0).unwrap();
        a.set_rf(true).unwrap();
        m.as_laser().unwrap().set_emission(true).unwrap();
        let (r, s) = (real.snapshot(), seen.snapshot());
        assert!(r.emission && s.emission);
        assert_eq!(
            (s.power_percent, s.wavelength_nm, s.amplitude_percent, s.rf),
            (40.0, 628.0, 80.0, true)
        );
        // The laser switches itself off (its watchdog, say): the next status read darkens the
        // camera's optics too.
        real.set_interlock(Interlock::NeedsReset);
        let st = m.as_laser().unwrap().status().unwrap();
        assert!(!st.emission);
        assert!(!seen.emission());
        // A refused "on" (interlock) leaves the camera dark; a refused wavelength changes
        // neither side.
        let e = m.as_laser().unwrap().set_emission(true).unwrap_err();
        assert!(e.to_string().contains("interlock"), "{e}");
        assert!(!seen.emission());
        assert!(m.as_aotf().unwrap().set_wavelength(0, 100.0).is_err());
        assert_eq!(seen.snapshot().wavelength_nm, 628.0);
    }
}
