//! The device registry: the one list of driver names. Every driver `rig.toml` can name is a
//! [`DriverInfo`] in [`DRIVERS`]: its typed [`DriverName`], the [`DriverKind`] (the
//! `[devices.<role>]` it fills), the [`Transport`] it is reached by, the USB/HID ids that
//! identify it, whether the service can drive it yet and a one-line description.
//!
//! Config validation ([`crate::parse_rig`]), the engine's rig assembly (one `match` over
//! [`DriverName`] in `engine::rig`), `allphotons devices` (which driver claims a USB id, and the
//! table itself) and `allphotons check-config` all read this table; nothing else holds a driver
//! name (`daemon/tests/architecture.rs` checks the source tree). Plain data: this crate
//! depends on no allphotons crate, and `drivers` does not depend on this one.

use std::fmt;

/// What a driver drives: the `[devices.<role>]` section it fills.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DriverKind {
    /// The SPAD camera, `[devices.spad]`.
    Camera,
    /// The pulsed laser, `[devices.laser]`.
    Laser,
    /// The AOTF, `[devices.aotf]`.
    Aotf,
    /// The translation stage, `[devices.stage]`.
    Stage,
}

impl DriverKind {
    /// Every kind, in `rig.toml` order.
    pub const ALL: [DriverKind; 4] = [Self::Camera, Self::Laser, Self::Aotf, Self::Stage];

    /// The `[devices.<role>]` key of this kind.
    pub fn role(self) -> &'static str {
        match self {
            Self::Camera => "spad",
            Self::Laser => "laser",
            Self::Aotf => "aotf",
            Self::Stage => "stage",
        }
    }

    /// The kind in words (`camera`, `laser`, `aotf`, `stage`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Camera => "camera",
            Self::Laser => "laser",
            Self::Aotf => "aotf",
            Self::Stage => "stage",
        }
    }

    /// The kind whose `[devices.<role>]` key is `role`.
    pub fn from_role(role: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.role() == role)
    }
}

/// How a driver is reached, and so which `rig.toml` connection keys it takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// Simulated: no connection key.
    Sim,
    /// A serial port: `port`.
    Serial,
    /// A USB device: `id = "VID:PID"` (with an optional `serial`) or `usb = "bus:address"`.
    Usb,
    /// A USB HID device: `id = "VID:PID"` (with an optional `serial`) or `usb = "bus:address"`.
    Hid,
    /// A serial port of its own (`port`) or the laser's Interbus link (`bus = "laser"`).
    SerialOrLaserBus,
    /// The vendor's C library, opened at run time, finds the device itself: `library` (a path
    /// or file name; optional, the vendor's name on the loader path by default) and,
    /// optionally, `usb = "bus:address"` for the conflict check.
    VendorLibrary,
    /// A file the driver reads, `path` (relative to the rig file's folder): the PTU replay
    /// camera.
    File,
}

impl Transport {
    /// The connection keys a `[devices.<role>]` of this transport accepts; the first is the one
    /// asked for when none is given.
    pub fn keys(self) -> &'static [&'static str] {
        match self {
            Self::Sim => &[],
            Self::Serial => &["port"],
            Self::Usb | Self::Hid => &["id", "usb", "serial"],
            Self::SerialOrLaserBus => &["port", "bus"],
            Self::VendorLibrary => &["library", "usb"],
            Self::File => &["path"],
        }
    }

    /// The transport in words (`sim`, `serial`, `usb`, `hid`, `serial or laser bus`, `vendor
    /// library`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Serial => "serial",
            Self::Usb => "usb",
            Self::Hid => "hid",
            Self::SerialOrLaserBus => "serial or laser bus",
            Self::VendorLibrary => "vendor library",
            Self::File => "file",
        }
    }
}

/// A USB/HID id that identifies a driver's device (or its USB-serial bridge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UsbId {
    /// Vendor id.
    pub vid: u16,
    /// Product id; `None` claims every product of the vendor (a weaker match).
    pub pid: Option<u16>,
    /// What the id means, as `allphotons devices` prints it after the driver names.
    pub note: &'static str,
}

/// A typed driver name: parsed once from `rig.toml` ([`DriverName::parse`]), matched on
/// everywhere else.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DriverName {
    /// A simulated device (any kind).
    Sim,
    /// The PF32 SPAD camera (Photon Force, Opal Kelly FrontPanel link).
    Pf32,
    /// A SPAD camera speaking the project's own USB bulk frame format.
    SpadUsb,
    /// The NKT SuperK EXTREME/FIANIUM laser.
    SuperK,
    /// The NKT SuperK SELECT AOTF (its RF driver).
    SuperKSelect,
    /// The LMM5 AOTF controller (HID).
    Lmm5,
    /// Thorlabs APT stage controllers (KDC101, BBD/BSC racks).
    Apt,
    /// Zaber ASCII stages.
    Zaber,
    /// A PicoQuant PTU file replayed as the SPAD camera, paced by its records' time tags.
    PtuReplay,
}

impl DriverName {
    /// Every driver name.
    pub const ALL: [DriverName; 9] = [
        Self::Sim,
        Self::Pf32,
        Self::SpadUsb,
        Self::SuperK,
        Self::SuperKSelect,
        Self::Lmm5,
        Self::Apt,
        Self::Zaber,
        Self::PtuReplay,
    ];

    /// The name as `rig.toml` writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Pf32 => "pf32",
            Self::SpadUsb => "spad-usb",
            Self::SuperK => "superk",
            Self::SuperKSelect => "superk-select",
            Self::Lmm5 => "lmm5",
            Self::Apt => "apt",
            Self::Zaber => "zaber",
            Self::PtuReplay => "ptu-replay",
        }
    }

    /// The driver `rig.toml` names `text`, if any (any kind).
    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|n| n.as_str() == text)
    }
}

impl fmt::Display for DriverName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One registered driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriverInfo {
    /// The name `rig.toml` gives it.
    pub name: DriverName,
    /// The `[devices.<role>]` it fills.
    pub kind: DriverKind,
    /// How it is reached.
    pub transport: Transport,
    /// USB/HID ids of its device, where known (sources: docs/protocols.md G).
    pub usb_ids: &'static [UsbId],
    /// Whether `allphotons serve` can open it from `rig.toml` today (see `engine::rig`).
    pub served: bool,
    /// One line on what it is.
    pub summary: &'static str,
}

/// FTDI USB-serial bridges carry both stage protocols; only the id alone tells them apart weakly.
const FTDI_ANY: UsbId = UsbId {
    vid: 0x0403,
    pid: None,
    note: "FTDI serial; check the port",
};

/// Every driver, by kind. Sources of the ids (docs/protocols.md G): FTDI 0x0403:0xFAF0 for
/// Thorlabs APT (B.7 [C, weak]); LMM5 ids (D [C]); Opal Kelly 0x151F for the PF32 (E.1, VID
/// unverified [?]).
pub const DRIVERS: &[DriverInfo] = &[
    DriverInfo {
        name: DriverName::Pf32,
        kind: DriverKind::Camera,
        transport: Transport::VendorLibrary,
        usb_ids: &[UsbId {
            vid: 0x151F,
            pid: None,
            note: "spad, Opal Kelly FrontPanel: needs the vendor library",
        }],
        served: true,
        summary: "Photon Force PF32 SPAD camera (through the vendor's PF32_API library)",
    },
    DriverInfo {
        name: DriverName::SpadUsb,
        kind: DriverKind::Camera,
        transport: Transport::Usb,
        usb_ids: &[],
        served: true,
        summary: "SPAD camera in the project's own USB bulk frame format (docs/protocols.md E), by id or address",
    },
    DriverInfo {
        name: DriverName::PtuReplay,
        kind: DriverKind::Camera,
        transport: Transport::File,
        usb_ids: &[],
        served: true,
        summary: "a PicoQuant PTU file (T2 or T3 records) replayed as the camera, paced by its own time tags (docs/ptu.md)",
    },
    DriverInfo {
        name: DriverName::Sim,
        kind: DriverKind::Camera,
        transport: Transport::Sim,
        usb_ids: &[],
        served: true,
        summary: "simulated TCSPC SPAD camera",
    },
    DriverInfo {
        name: DriverName::SuperK,
        kind: DriverKind::Laser,
        transport: Transport::Serial,
        usb_ids: &[],
        served: true,
        summary: "NKT SuperK EXTREME/FIANIUM supercontinuum laser (Interbus)",
    },
    DriverInfo {
        name: DriverName::Sim,
        kind: DriverKind::Laser,
        transport: Transport::Sim,
        usb_ids: &[],
        served: true,
        summary: "simulated pulsed laser",
    },
    DriverInfo {
        name: DriverName::SuperKSelect,
        kind: DriverKind::Aotf,
        transport: Transport::SerialOrLaserBus,
        usb_ids: &[],
        served: true,
        summary: "NKT SuperK SELECT AOTF through its RF driver (served on bus = \"laser\")",
    },
    DriverInfo {
        name: DriverName::Lmm5,
        kind: DriverKind::Aotf,
        transport: Transport::Hid,
        usb_ids: &[
            UsbId {
                vid: 0x1BDB,
                pid: Some(0x0300),
                note: "HID",
            },
            UsbId {
                vid: 0x1428,
                pid: Some(0x0300),
                note: "HID",
            },
        ],
        served: true,
        summary: "LMM5 AOTF laser combiner (USB HID), beside the SuperK",
    },
    DriverInfo {
        name: DriverName::Sim,
        kind: DriverKind::Aotf,
        transport: Transport::Sim,
        usb_ids: &[],
        served: true,
        summary: "simulated AOTF",
    },
    DriverInfo {
        name: DriverName::Apt,
        kind: DriverKind::Stage,
        transport: Transport::Serial,
        usb_ids: &[
            UsbId {
                vid: 0x0403,
                pid: Some(0xFAF0),
                note: "Thorlabs, FTDI serial",
            },
            FTDI_ANY,
        ],
        served: true,
        summary: "Thorlabs APT stage controller (KDC101, BBD/BSC rack), two axes",
    },
    DriverInfo {
        name: DriverName::Zaber,
        kind: DriverKind::Stage,
        transport: Transport::Serial,
        usb_ids: &[FTDI_ANY],
        served: true,
        summary: "Zaber ASCII stage, device 1 axes 1-2",
    },
    DriverInfo {
        name: DriverName::Sim,
        kind: DriverKind::Stage,
        transport: Transport::Sim,
        usb_ids: &[],
        served: true,
        summary: "simulated two-axis stage",
    },
];

/// The drivers of one kind, in table order.
pub fn drivers_of(kind: DriverKind) -> impl Iterator<Item = &'static DriverInfo> {
    DRIVERS.iter().filter(move |d| d.kind == kind)
}

/// The registered driver `name` of `kind`.
pub fn lookup(kind: DriverKind, name: DriverName) -> Option<&'static DriverInfo> {
    drivers_of(kind).find(|d| d.name == name)
}

/// The drivers that would claim a USB/HID device with this VID:PID, each with the id's note:
/// exact VID:PID matches if there are any, otherwise the vendor-wide ones.
pub fn claim_usb(vid: u16, pid: u16) -> Vec<(&'static DriverInfo, &'static UsbId)> {
    let matches = |exact: bool| -> Vec<_> {
        DRIVERS
            .iter()
            .flat_map(|d| d.usb_ids.iter().map(move |id| (d, id)))
            .filter(|(_, id)| id.vid == vid && (id.pid == Some(pid)) == exact)
            .filter(|(_, id)| exact || id.pid.is_none())
            .collect()
    };
    let exact = matches(true);
    if exact.is_empty() {
        matches(false)
    } else {
        exact
    }
}

/// What `allphotons devices` prints for the driver claiming a USB/HID id: the driver names
/// joined by "or", then the first id's note, e.g. `apt or zaber (FTDI serial; check the port)`.
pub fn describe_usb_claim(vid: u16, pid: u16) -> Option<String> {
    let claims = claim_usb(vid, pid);
    let (_, first) = claims.first()?;
    let mut names: Vec<&str> = Vec::new();
    for (d, _) in &claims {
        if !names.contains(&d.name.as_str()) {
            names.push(d.name.as_str());
        }
    }
    Some(format!("{} ({})", names.join(" or "), first.note))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_round_trips_and_every_kind_has_a_simulated_driver() {
        for n in DriverName::ALL {
            assert_eq!(DriverName::parse(n.as_str()), Some(n));
            assert!(DRIVERS.iter().any(|d| d.name == n), "{n} is not registered");
        }
        assert_eq!(DriverName::parse("pf33"), None);
        for k in DriverKind::ALL {
            assert_eq!(DriverKind::from_role(k.role()), Some(k));
            assert!(lookup(k, DriverName::Sim).is_some_and(|d| d.served));
        }
        // One entry per (kind, name).
        for (i, a) in DRIVERS.iter().enumerate() {
            for b in &DRIVERS[i + 1..] {
                assert!((a.kind, a.name) != (b.kind, b.name), "{a:?} twice");
            }
        }
    }

    #[test]
    fn usb_ids_claim_as_devices_printed_them() {
        let d = describe_usb_claim;
        assert_eq!(
            d(0x0403, 0xFAF0).as_deref(),
            Some("apt (Thorlabs, FTDI serial)")
        );
        assert_eq!(
            d(0x0403, 0x6001).as_deref(),
            Some("apt or zaber (FTDI serial; check the port)")
        );
        assert_eq!(d(0x1BDB, 0x0300).as_deref(), Some("lmm5 (HID)"));
        assert_eq!(d(0x1428, 0x0300).as_deref(), Some("lmm5 (HID)"));
        assert_eq!(
            d(0x151F, 0x0001).as_deref(),
            Some("pf32 (spad, Opal Kelly FrontPanel: needs the vendor library)")
        );
        assert_eq!(d(0x1BDB, 0x0301), None);
        assert_eq!(d(0x1234, 0x5678), None);
    }
}
