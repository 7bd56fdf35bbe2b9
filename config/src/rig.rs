//! The rig: `rig.toml` (docs/design.md sections 2 and 6): which driver and connection each device
//! uses, stage soft limits, laser limits, storage, the control API and live-recon settings.
//!
//! [`parse_rig`] turns the file's text into a validated [`RigConfig`] or into [`ConfigErrors`]
//! listing every problem, each naming its key; [`RigConfig::warnings`] lists legal but unusual
//! settings. Checks beyond single values: two devices on one serial port or one USB address
//! are a conflict, and an API bound to a non-loopback address needs a token. Optional keys
//! take their defaults from the checked-in `config/rig-default.toml`. [`RigConfig::sim`] is
//! the built-in all-simulated rig of `--sim`.
//!
//! ```toml
//! [devices.spad]
//! driver = "pf32"          # "pf32" (the vendor's library) | "spad-usb" (USB) | "ptu-replay" | "sim"
//! library = "/opt/photonforce/libPF32_API.so"  # optional: default PF32_API.dll / libPF32_API.so
//! usb = "1:4"              # optional, bus:address, for the conflict check only
//!                          # spad-usb and lmm5: id = "VID:PID" (hex) and optional
//!                          # serial = "...", or usb = "bus:address"; lmm5 also
//!                          # lines_nm = [640.0, 561.0] (its lines, channel 0 first)
//!                          # or, a PicoQuant file replayed as the camera (docs/ptu.md):
//!                          # driver = "ptu-replay"
//!                          # path = "run.ptu"     # relative to this file's folder
//!                          # channels = [0, 1]    # optional: channel field of pixel 0, 1, ...
//!                          #                      # (row-major); default pixel = channel
//!                          # bin_ps = 4.0         # optional: ps per TDC code, a whole
//!                          #                      # multiple of the file's resolution
//!                          # zero_code = 1023     # optional: code of nanotime 0 (counts down)
//!                          # speed = 1.0          # optional: 1 = paced by the records' time
//!                          # sync_channel = 0     # optional, T2 files: the sync's channel
//! [devices.laser]
//! driver = "superk"        # "superk" (port) | "sim"
//! port = "/dev/ttyUSB0"
//! [devices.aotf]           # optional
//! driver = "superk-select" # "superk-select" (port, or bus = "laser") | "lmm5" (HID) | "sim"
//! bus = "laser"            # addressed through the laser's own Interbus link
//! [devices.stage]          # optional
//! driver = "apt"           # "apt" | "zaber" (port) | "sim"
//! port = "/dev/ttyUSB1"
//! [stage]                  # required with a stage device
//! units = "mm"             # "mm" | "um": the unit of the limits below
//! x_limits = [0.0, 50.0]
//! z_limits = [0.0, 25.0]
//! [laser]
//! max_power_percent = 60.0
//! wavelength_nm = [500.0, 800.0]
//! repetition_rate_hz = 78e6  # optional: the pulse rate, recorded in each run's manifest
//! [storage]
//! folder = "runs"
//! flush_interval_ms = 200
//! writer_capacity = 1024
//! [api]
//! listen = "127.0.0.1:7878"
//! token = "..."            # required when listen is not a loopback address (>= 64 bits)
//! allowed_hosts = ["lab-pc.local"]   # Host names besides IP literals and localhost
//! [recon]
//! kernel = "extrapolated"  # "extrapolated" | "thesis"
//! model = "full-slab"      # "full-slab" | "thesis" | "perforated-sheet"
//! refresh_hz = 5.0
//! ```

mod file;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::error::{ConfigError, ConfigErrorKind, ConfigErrors, ConfigWarning};
use crate::registry::{self, DriverKind, DriverName, Transport};
use crate::scene::describe;
use crate::scene::file::Field;
use file::{
    ApiFile, DeviceFile, DevicesFile, LaserFile, ReconFile, RigFile, StageFile, StorageFile,
};

/// Pixels of the 32 x 32 SPAD sensor: the most channels a replay maps.
const SENSOR_PIXELS: usize = 32 * 32;

/// Defaults for optional keys, compiled in from the checked-in file.
const DEFAULT_TOML: &str = include_str!("../rig-default.toml");

/// A validated `rig.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct RigConfig {
    /// The devices and how to reach them.
    pub devices: Devices,
    /// Stage soft limits, in mm; present whenever a stage device is.
    pub stage: Option<StageLimits>,
    /// Laser limits.
    pub laser: LaserLimits,
    /// Where runs are stored and how often the writer flushes.
    pub storage: Storage,
    /// The control API.
    pub api: Api,
    /// Live reconstruction settings.
    pub recon: ReconSettings,
}

/// The rig's devices.
#[derive(Debug, Clone, PartialEq)]
pub struct Devices {
    /// The SPAD camera.
    pub spad: Device,
    /// The pulsed laser.
    pub laser: Device,
    /// The AOTF, if separate from the laser's own configuration.
    pub aotf: Option<Device>,
    /// The translation stage.
    pub stage: Option<Device>,
}

/// One device: which driver and how it is reached.
#[derive(Debug, Clone, PartialEq)]
pub struct Device {
    /// The driver, as registered in [`crate::registry`].
    pub driver: DriverName,
    /// The connection.
    pub connection: Connection,
    /// The laser lines fitted to a laser combiner (`lines_nm`, LMM5 only; empty otherwise),
    /// in the combiner's line order: channel 0 is the first, the line acquisitions use.
    pub lines_nm: Vec<f64>,
    /// How a replayed PTU file becomes camera frames (`ptu-replay` only; `None` otherwise).
    pub replay: Option<ReplayMapping>,
}

impl Device {
    /// A device with no laser lines and no replay mapping (every driver but the LMM5 and the
    /// PTU replay camera).
    pub fn new(driver: DriverName, connection: Connection) -> Self {
        Self {
            driver,
            connection,
            lines_nm: Vec::new(),
            replay: None,
        }
    }
}

/// How the `ptu-replay` camera turns a PTU file's records into frames (`docs/ptu.md`,
/// "Replay"): the keys of its `[devices.spad]` beside `path`.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayMapping {
    /// `channels`: the record channel field of each pixel, pixel 0 first (row-major on the
    /// 32 x 32 sensor); `None`: pixel = channel field.
    pub channels: Option<Vec<u8>>,
    /// `bin_ps`: the time of one TDC code step, ps; a whole multiple of the file's
    /// resolution, checked when the file is opened. `None`: the file's resolution.
    pub bin_ps: Option<f64>,
    /// `zero_code`: the TDC code of a photon at nanotime 0 (codes count down: code =
    /// zero_code - nanotime / bin_ps). Default 1023, the served time window's.
    pub zero_code: u16,
    /// `speed`: replay speed, records' time per wall-clock time (1 = real time).
    pub speed: f64,
    /// `sync_channel`: T2 files, the channel whose records are syncs (default: PicoHarp T2
    /// channel 0; the HydraHarp family marks syncs with special records).
    pub sync_channel: Option<u8>,
}

/// How a device is reached.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Connection {
    /// A simulated device; no hardware.
    Sim,
    /// A serial port, e.g. `/dev/ttyUSB0`.
    Serial(String),
    /// A USB device by bus number and address (`usb = "bus:address"`).
    Usb {
        /// Bus number.
        bus: u8,
        /// Device address on the bus.
        address: u8,
    },
    /// The first USB device with a vendor:product id and, if given, a serial number
    /// (`id = "VID:PID"`, `serial = "..."`); without `id`, any of the ids the registry lists
    /// for the driver. Found again by id after an unplug, whatever address it comes back at.
    UsbMatch {
        /// Vendor and product id; `None`: the driver's registered ids.
        id: Option<(u16, u16)>,
        /// The device's serial number string, if it must match.
        serial: Option<String>,
    },
    /// Through the laser's own link (NKT Interbus), no port of its own.
    LaserBus,
    /// A file the driver reads (the PTU replay camera), resolved against the rig file's
    /// folder when relative.
    File(PathBuf),
    /// Through the vendor's C library, opened at run time, which finds the device itself.
    VendorLibrary {
        /// The library's path or file name (`.so` or `.dll` alike); `None`: the vendor's own
        /// name, searched on the loader path.
        library: Option<String>,
        /// Where the device sits on USB (bus, address), if given: for the conflict check only.
        usb: Option<(u8, u8)>,
    },
}

/// Whether `name` names a shared library: a file name ending in `.so` (or a versioned
/// `.so.N`), `.dll` or `.dylib`.
fn is_shared_library(name: &str) -> bool {
    let file = name.rsplit(['/', '\\']).next().unwrap_or(name);
    let lower = file.to_ascii_lowercase();
    lower.ends_with(".so")
        || lower.contains(".so.")
        || lower.ends_with(".dll")
        || lower.ends_with(".dylib")
}

/// The unit stage limits are written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum LengthUnit {
    /// Millimetres.
    Mm,
    /// Micrometres.
    Um,
}

/// Stage soft limits, enforced before any move is sent.
#[derive(Debug, Clone, PartialEq)]
pub struct StageLimits {
    /// The unit the file used (limits here are always mm).
    pub units: LengthUnit,
    /// `[min, max]` of x, mm.
    pub x_mm: [f64; 2],
    /// `[min, max]` of z, mm.
    pub z_mm: [f64; 2],
}

impl StageLimits {
    /// Whether `(x, z)` in mm lies inside the limits.
    pub fn contains(&self, x_mm: f64, z_mm: f64) -> bool {
        (self.x_mm[0]..=self.x_mm[1]).contains(&x_mm)
            && (self.z_mm[0]..=self.z_mm[1]).contains(&z_mm)
    }
}

/// The highest pulse repetition rate a rig file may state, Hz (well above any TCSPC laser's).
const MAX_REPETITION_RATE_HZ: f64 = 1e10;

/// Laser limits, enforced on every request.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserLimits {
    /// Highest power setting allowed, percent (0, 100].
    pub max_power_percent: f64,
    /// `[min, max]` wavelength allowed, nm.
    pub wavelength_nm: [f64; 2],
    /// The laser's pulse repetition rate, Hz, when the rig file states it (`[laser]
    /// repetition_rate_hz`); every run records it (a Photon-HDF5 export needs it).
    pub repetition_rate_hz: Option<f64>,
}

/// Run storage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Storage {
    /// The run store folder.
    pub folder: PathBuf,
    /// Longest time a record waits before it is fsynced, ms (1..=10000).
    pub flush_interval_ms: u64,
    /// Records queued before a run fails as "writer fell behind" (>= 1).
    pub writer_capacity: usize,
}

/// The control API.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Api {
    /// Listen address.
    pub listen: SocketAddr,
    /// Bearer token; required unless `listen` is loopback.
    pub token: Option<String>,
    /// Host names (optionally `name:port`) the service answers to besides IP literals and
    /// `localhost`; any other `Host` header is refused (DNS rebinding).
    pub allowed_hosts: Vec<String>,
}

/// The forward kernel of the live reconstruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum KernelName {
    /// Extrapolated boundary (Contini 1997).
    Extrapolated,
    /// The thesis kernel (eq. 2.7, corrected).
    Thesis,
}

/// The forward model of the live reconstruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ModelName {
    /// Full-slab model (T = 1 is the full slab).
    FullSlab,
    /// The thesis's two-slab model.
    Thesis,
    /// The perforated sheet: a thin absorbing sheet with holes inside the full slab, every
    /// re-crossing of the sheet plane counted.
    PerforatedSheet,
}

/// Live reconstruction settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ReconSettings {
    /// Kernel.
    pub kernel: KernelName,
    /// Model.
    pub model: ModelName,
    /// Snapshots per second, (0, 100].
    pub refresh_hz: f64,
}

impl RigConfig {
    /// The built-in rig of `--sim`: every device simulated, loopback API, defaults elsewhere.
    pub fn sim() -> Self {
        let text = "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n\
                    [devices.aotf]\ndriver = \"sim\"\n[devices.stage]\ndriver = \"sim\"\n\
                    [stage]\nx_limits = [-25.0, 25.0]\nz_limits = [0.0, 50.0]\n";
        // Tested in `the_sim_rig_is_valid_and_simulated`.
        parse_rig(text, Path::new("<built-in sim rig>")).expect("the built-in sim rig is valid")
    }

    /// Legal but unusual settings, one entry per finding.
    pub fn warnings(&self) -> Vec<ConfigWarning> {
        let mut warnings = Vec::new();
        if self.devices.stage.is_none() && self.stage.is_some() {
            warnings.push(ConfigWarning {
                key: "stage".to_owned(),
                message: "soft limits given but there is no [devices.stage]; they are unused"
                    .to_owned(),
            });
        }
        if let Some(token) = &self.api.token {
            // A non-loopback address with a weak token is an error (above); on loopback a
            // weak token is legal but worth saying.
            if let Some(why) = crate::limits::token_weakness(token) {
                warnings.push(ConfigWarning {
                    key: "api.token".to_owned(),
                    message: why,
                });
            }
        }
        warnings
    }
}

/// Parses and validates the text of a `rig.toml`; `source` names the file in messages.
///
/// Every problem is reported at once: TOML syntax (which stops everything else), unknown
/// keys, missing keys, wrong types, bad values, connection conflicts and an unprotected
/// non-loopback API.
pub fn parse_rig(text: &str, source: &Path) -> Result<RigConfig, ConfigErrors> {
    let mut check = Check {
        file: source,
        errors: Vec::new(),
    };
    let table = match crate::scene::parse_table(text, source) {
        Ok(table) => table,
        Err(error) => return Err(ConfigErrors(vec![error])),
    };
    let file = check.rig_file(table);
    let defaults: RigFile = {
        let mut d = Check {
            file: Path::new("config/rig-default.toml"),
            errors: Vec::new(),
        };
        let table = DEFAULT_TOML
            .parse()
            .expect("config/rig-default.toml is TOML");
        let f = d.rig_file(table);
        assert!(
            d.errors.is_empty(),
            "config/rig-default.toml: {:?}",
            d.errors
        );
        f
    };
    match check.rig(file, defaults) {
        Some(rig) if check.errors.is_empty() => Ok(rig),
        _ => Err(ConfigErrors(check.errors)),
    }
}

/// The replay camera's keys as read, before checking.
struct ReplayKeys {
    channels: Option<Vec<i64>>,
    bin_ps: Option<f64>,
    zero_code: Option<i64>,
    speed: Option<f64>,
    sync_channel: Option<i64>,
}

struct Check<'a> {
    file: &'a Path,
    errors: Vec<ConfigError>,
}

impl Check<'_> {
    fn push(&mut self, key: &str, kind: ConfigErrorKind, message: impl Into<String>) {
        self.errors
            .push(ConfigError::new(self.file, key, kind, message));
    }

    fn table(&mut self, key: &str, value: toml::Value) -> Option<toml::Table> {
        match value {
            toml::Value::Table(t) => Some(t),
            other => {
                self.push(
                    key,
                    ConfigErrorKind::WrongType,
                    format!("expected a table [{key}], got {}", describe(&other)),
                );
                None
            }
        }
    }

    fn rig_file(&mut self, mut table: toml::Table) -> RigFile {
        let mut file = RigFile::default();
        for name in file::SECTIONS {
            let Some(value) = table.remove(name) else {
                continue;
            };
            let Some(section) = self.table(name, value) else {
                continue;
            };
            match name {
                "devices" => file.devices = Some(self.devices_file(section)),
                "stage" => file.stage = self.section(section, name),
                "laser" => file.laser = self.section(section, name),
                "storage" => file.storage = self.section(section, name),
                "api" => file.api = self.section(section, name),
                _ => file.recon = self.section(section, name),
            }
        }
        for key in table.keys() {
            self.push(
                key,
                ConfigErrorKind::UnknownKey,
                "unknown section; expected only [devices.*], [stage], [laser], [storage], \
                 [api] and [recon] (check the spelling)",
            );
        }
        file
    }

    fn devices_file(&mut self, mut table: toml::Table) -> DevicesFile {
        let mut devices = DevicesFile::default();
        for role in DriverKind::ALL.map(DriverKind::role) {
            let key = format!("devices.{role}");
            let Some(value) = table.remove(role) else {
                continue;
            };
            let Some(section) = self.table(&key, value) else {
                continue;
            };
            let device: Option<DeviceFile> = self.section(section, &key);
            devices.0.insert(role, device);
        }
        for key in table.keys() {
            self.push(
                &format!("devices.{key}"),
                ConfigErrorKind::UnknownKey,
                "unknown device; expected spad, laser, aotf or stage (check the spelling)",
            );
        }
        devices
    }

    /// Deserialises one section, removing and reporting unknown keys one at a time.
    fn section<T: DeserializeOwned>(&mut self, table: toml::Table, name: &str) -> Option<T> {
        crate::scene::deserialize_section(table, name, self.file, &mut self.errors)
    }

    fn value<T: Clone>(&mut self, key: &str, field: Option<Field<T>>, what: &str) -> Option<T> {
        match field {
            None => None,
            Some(Field::Value(v)) => Some(v),
            Some(Field::WrongType(raw)) => {
                self.push(
                    key,
                    ConfigErrorKind::WrongType,
                    format!("expected {what}, got {}", describe(&raw)),
                );
                None
            }
        }
    }

    fn required<T: Clone>(
        &mut self,
        key: &str,
        field: Option<Field<T>>,
        what: &str,
        hint: &str,
    ) -> Option<T> {
        if field.is_none() {
            self.push(key, ConfigErrorKind::MissingKey, format!("missing; {hint}"));
            return None;
        }
        self.value(key, field, what)
    }

    fn invalid(&mut self, key: &str, message: impl Into<String>) {
        self.push(key, ConfigErrorKind::InvalidValue, message);
    }

    fn range(&mut self, key: &str, r: [f64; 2], unit: &str) -> Option<[f64; 2]> {
        if !(r[0].is_finite() && r[1].is_finite()) {
            self.invalid(
                key,
                format!("must be finite, got [{}, {}] {unit}", r[0], r[1]),
            );
            None
        } else if r[0] >= r[1] {
            self.invalid(
                key,
                format!(
                    "must be [min, max] with min < max, got [{}, {}] {unit}",
                    r[0], r[1]
                ),
            );
            None
        } else {
            Some(r)
        }
    }

    fn rig(&mut self, file: RigFile, defaults: RigFile) -> Option<RigConfig> {
        let mut devices = file.devices.unwrap_or_default().0;
        let mut device =
            |check: &mut Self, role: &'static str, required: bool| match devices.remove(role) {
                None if required => {
                    check.push(
                        &format!("devices.{role}"),
                        ConfigErrorKind::MissingKey,
                        format!(
                            "missing; add [devices.{role}] with a driver (driver = \"sim\" for a \
                             simulated one)"
                        ),
                    );
                    Err(())
                }
                None => Ok(None),
                Some(None) => Err(()),
                Some(Some(d)) => check.device(role, d).map(Some).ok_or(()),
            };
        let spad = device(self, "spad", true);
        let laser = device(self, "laser", true);
        let aotf = device(self, "aotf", false);
        let stage_device = device(self, "stage", false);
        if let (Ok(Some(aotf)), Ok(Some(laser))) = (&aotf, &laser) {
            if aotf.connection == Connection::LaserBus && laser.driver != DriverName::SuperK {
                self.push(
                    "devices.aotf.bus",
                    ConfigErrorKind::Conflict,
                    "bus = \"laser\" needs a SuperK laser (devices.laser.driver = \"superk\")",
                );
            }
        }
        let all = [
            ("spad", &spad),
            ("laser", &laser),
            ("aotf", &aotf),
            ("stage", &stage_device),
        ];
        self.conflicts(&all);

        let d_stage = defaults.stage.unwrap_or_default();
        let stage = match (&stage_device, file.stage) {
            (_, Some(s)) => self.stage(s, d_stage).map(Some),
            // A broken [devices.stage] still declares a stage, so its limits are missing too.
            (Ok(Some(_)) | Err(()), None) => {
                self.push(
                    "stage",
                    ConfigErrorKind::MissingKey,
                    "missing; a stage device needs soft limits: [stage] x_limits = [min, max], \
                     z_limits = [min, max]",
                );
                None
            }
            _ => Some(None),
        };
        let laser_limits = self.laser(
            file.laser.unwrap_or_default(),
            defaults.laser.unwrap_or_default(),
        );
        let storage = self.storage(
            file.storage.unwrap_or_default(),
            defaults.storage.unwrap_or_default(),
        );
        let api = self.api(
            file.api.unwrap_or_default(),
            defaults.api.unwrap_or_default(),
        );
        let recon = self.recon(
            file.recon.unwrap_or_default(),
            defaults.recon.unwrap_or_default(),
        );
        Some(RigConfig {
            devices: Devices {
                spad: spad.ok()??,
                laser: laser.ok()??,
                aotf: aotf.ok()?,
                stage: stage_device.ok()?,
            },
            stage: stage?,
            laser: laser_limits?,
            storage: storage?,
            api: api?,
            recon: recon?,
        })
    }

    fn device(&mut self, role: &'static str, d: DeviceFile) -> Option<Device> {
        let prefix = format!("devices.{role}");
        let kind = DriverKind::from_role(role).expect("every role is a driver kind");
        let names = registry::drivers_of(kind)
            .map(|d| format!("\"{}\"", d.name))
            .collect::<Vec<_>>()
            .join(", ");
        let name = self.required(
            &format!("{prefix}.driver"),
            d.driver,
            "a string",
            &format!("name the driver: one of {names}"),
        );
        let port = self.value(
            &format!("{prefix}.port"),
            d.port,
            "a string such as \"/dev/ttyUSB0\"",
        );
        let usb = self.value(&format!("{prefix}.usb"), d.usb, "a string \"bus:address\"");
        let bus = self.value(&format!("{prefix}.bus"), d.bus, "the string \"laser\"");
        let library = self.value(
            &format!("{prefix}.library"),
            d.library,
            "a string such as \"/opt/photonforce/libPF32_API.so\"",
        );
        let id = self.value(
            &format!("{prefix}.id"),
            d.id,
            "a string \"VID:PID\" in hex, as lsusb shows it",
        );
        let serial = self.value(
            &format!("{prefix}.serial"),
            d.serial,
            "a string, the device's USB serial number",
        );
        let lines = self.value(
            &format!("{prefix}.lines_nm"),
            d.lines_nm,
            "an array of wavelengths in nm, e.g. [488.0, 561.0, 640.0]",
        );
        let path = self.value(
            &format!("{prefix}.path"),
            d.path,
            "a string, the file's path",
        );
        let replay_keys = ReplayKeys {
            channels: self.value(
                &format!("{prefix}.channels"),
                d.channels,
                "an array of channel numbers, e.g. [0, 1, 2]",
            ),
            bin_ps: self.value(&format!("{prefix}.bin_ps"), d.bin_ps, "a number of ps"),
            zero_code: self.value(&format!("{prefix}.zero_code"), d.zero_code, "an integer"),
            speed: self.value(&format!("{prefix}.speed"), d.speed, "a number"),
            sync_channel: self.value(
                &format!("{prefix}.sync_channel"),
                d.sync_channel,
                "an integer",
            ),
        };
        let name = name?;
        let found = DriverName::parse(&name).and_then(|n| registry::lookup(kind, n));
        let Some(info) = found else {
            self.invalid(
                &format!("{prefix}.driver"),
                format!("unknown driver \"{name}\"; expected one of {names}"),
            );
            return None;
        };
        let transport = info.transport;
        let given: Vec<&str> = [
            ("port", port.is_some()),
            ("usb", usb.is_some()),
            ("bus", bus.is_some()),
            ("library", library.is_some()),
            ("id", id.is_some()),
            ("serial", serial.is_some()),
            ("path", path.is_some()),
        ]
        .iter()
        .filter(|(_, g)| *g)
        .map(|(k, _)| *k)
        .collect();
        let allowed = transport.keys();
        let mut ok = true;
        for key in &given {
            if !allowed.contains(key) {
                ok = false;
                let expected = match transport {
                    Transport::Sim => "a simulated device takes no connection".to_owned(),
                    _ => format!("driver \"{name}\" is reached by {}", allowed.join(" or ")),
                };
                self.push(
                    &format!("{prefix}.{key}"),
                    ConfigErrorKind::Conflict,
                    format!("not used with driver \"{name}\"; {expected}"),
                );
            }
        }
        if !ok {
            return None;
        }
        let lines_nm = self.lines_nm(&prefix, info.name, lines)?;
        let replay = self.replay(&prefix, info.name, replay_keys)?;
        if transport == Transport::File {
            let Some(text) = path.map(|p| p.trim().to_owned()).filter(|p| !p.is_empty()) else {
                self.push(
                    &format!("{prefix}.path"),
                    ConfigErrorKind::MissingKey,
                    format!("missing; driver \"{name}\" needs path = \"FILE.ptu\""),
                );
                return None;
            };
            let file = Path::new(&text);
            let path = if file.is_absolute() {
                file.to_owned()
            } else {
                self.file.parent().unwrap_or(Path::new("")).join(file)
            };
            return Some(Device {
                driver: info.name,
                connection: Connection::File(path),
                lines_nm,
                replay,
            });
        }
        if matches!(transport, Transport::Usb | Transport::Hid) {
            let connection = self.usb_connection(&prefix, info, usb, id, serial)?;
            return Some(Device {
                driver: info.name,
                connection,
                lines_nm,
                replay,
            });
        }
        if transport == Transport::VendorLibrary {
            let usb = match usb {
                Some(text) => Some(self.usb_address(&prefix, &text)?),
                None => None,
            };
            let library = match library {
                Some(text) => Some(self.library(&prefix, &text)?),
                None => None,
            };
            return Some(Device::new(
                info.name,
                Connection::VendorLibrary { library, usb },
            ));
        }
        if given.len() > 1 {
            self.push(
                &format!("{prefix}.{}", given[1]),
                ConfigErrorKind::Conflict,
                format!("give either {} or {}, not both", given[0], given[1]),
            );
            return None;
        }
        let connection = match transport {
            Transport::Sim => Connection::Sim,
            _ if given.is_empty() => {
                self.push(
                    &format!("{prefix}.{}", allowed[0]),
                    ConfigErrorKind::MissingKey,
                    format!("missing; driver \"{name}\" needs port = \"/dev/ttyUSB0\""),
                );
                return None;
            }
            _ => match given[0] {
                "port" => {
                    let port = port.expect("given").trim().to_owned();
                    if port.is_empty() {
                        self.invalid(&format!("{prefix}.port"), "must not be empty");
                        return None;
                    }
                    Connection::Serial(port)
                }
                _ => {
                    let text = bus.expect("given");
                    if text != "laser" {
                        self.invalid(
                            &format!("{prefix}.bus"),
                            format!("expected \"laser\", got \"{text}\""),
                        );
                        return None;
                    }
                    Connection::LaserBus
                }
            },
        };
        Some(Device::new(info.name, connection))
    }

    /// The connection of a USB or HID device: `usb = "bus:address"`, or `id = "VID:PID"` with
    /// an optional `serial`, or neither where the registry lists the driver's ids.
    fn usb_connection(
        &mut self,
        prefix: &str,
        info: &registry::DriverInfo,
        usb: Option<String>,
        id: Option<String>,
        serial: Option<String>,
    ) -> Option<Connection> {
        let name = info.name;
        if usb.is_some() && (id.is_some() || serial.is_some()) {
            let other = if id.is_some() { "id" } else { "serial" };
            self.push(
                &format!("{prefix}.{other}"),
                ConfigErrorKind::Conflict,
                "give either usb = \"bus:address\" or id = \"VID:PID\" (with an optional \
                 serial), not both",
            );
            return None;
        }
        if let Some(text) = usb {
            let (bus, address) = self.usb_address(prefix, &text)?;
            return Some(Connection::Usb { bus, address });
        }
        let serial = match serial.map(|s| s.trim().to_owned()) {
            Some(s) if s.is_empty() || s.contains('\0') => {
                self.invalid(
                    &format!("{prefix}.serial"),
                    "must be the device's serial number (not empty, no NUL); leave it out to \
                     take the first device with the id",
                );
                return None;
            }
            other => other,
        };
        let id = match id {
            Some(text) => Some(self.usb_id(prefix, &text)?),
            None if info.usb_ids.iter().any(|i| i.pid.is_some()) => None,
            None => {
                self.push(
                    &format!("{prefix}.id"),
                    ConfigErrorKind::MissingKey,
                    format!(
                        "missing; driver \"{name}\" has no registered USB id, so it needs \
                         id = \"VID:PID\" (hex, as lsusb shows it) or usb = \"bus:address\""
                    ),
                );
                return None;
            }
        };
        Some(Connection::UsbMatch { id, serial })
    }

    /// `id = "VID:PID"`: two hexadecimal 16-bit numbers, as lsusb prints them.
    fn usb_id(&mut self, prefix: &str, text: &str) -> Option<(u16, u16)> {
        let hex = |t: &str| {
            let t = t.trim();
            let t = t
                .strip_prefix("0x")
                .or_else(|| t.strip_prefix("0X"))
                .unwrap_or(t);
            (!t.is_empty() && t.len() <= 4)
                .then(|| u16::from_str_radix(t, 16).ok())
                .flatten()
        };
        let parsed = text
            .split_once(':')
            .and_then(|(v, p)| Some((hex(v)?, hex(p)?)));
        if parsed.is_none() {
            self.invalid(
                &format!("{prefix}.id"),
                format!(
                    "expected \"VID:PID\", two hexadecimal numbers up to FFFF as lsusb shows \
                     them (e.g. \"1bdb:0300\"), got \"{text}\""
                ),
            );
        }
        parsed
    }

    /// The replay mapping keys: checked for the PTU replay camera (defaults filled in),
    /// refused by every other driver.
    fn replay(
        &mut self,
        prefix: &str,
        driver: DriverName,
        keys: ReplayKeys,
    ) -> Option<Option<ReplayMapping>> {
        if driver != DriverName::PtuReplay {
            let given = [
                ("channels", keys.channels.is_some()),
                ("bin_ps", keys.bin_ps.is_some()),
                ("zero_code", keys.zero_code.is_some()),
                ("speed", keys.speed.is_some()),
                ("sync_channel", keys.sync_channel.is_some()),
            ];
            let mut ok = true;
            for (key, _) in given.iter().filter(|(_, g)| *g) {
                ok = false;
                self.push(
                    &format!("{prefix}.{key}"),
                    ConfigErrorKind::Conflict,
                    format!(
                        "not used with driver \"{driver}\"; only the PTU replay camera \
                         (\"{}\") maps file records to pixels",
                        DriverName::PtuReplay
                    ),
                );
            }
            return ok.then_some(None);
        }
        let mut ok = true;
        let channels = match keys.channels {
            None => None,
            Some(list) => {
                let problem = if list.is_empty() || list.len() > SENSOR_PIXELS {
                    Some(format!(
                        "expected 1 to {} channels (one per pixel), got {}",
                        SENSOR_PIXELS,
                        list.len()
                    ))
                } else if let Some(c) = list.iter().find(|c| !(0..64).contains(*c)) {
                    Some(format!(
                        "channel {c} is not a record channel field (0 to 63)"
                    ))
                } else {
                    list.iter()
                        .enumerate()
                        .find(|(i, c)| list[..*i].contains(c))
                        .map(|(i, c)| format!("channel {c} is named twice (pixels {} and {i}); each channel is one pixel", list.iter().position(|x| x == c).unwrap_or(0)))
                };
                match problem {
                    Some(p) => {
                        self.invalid(&format!("{prefix}.channels"), p);
                        ok = false;
                        None
                    }
                    None => Some(list.iter().map(|&c| c as u8).collect()),
                }
            }
        };
        if let Some(b) = keys.bin_ps {
            if !(b.is_finite() && b > 0.0) {
                self.invalid(
                    &format!("{prefix}.bin_ps"),
                    format!("must be a time > 0 ps, got {b}"),
                );
                ok = false;
            }
        }
        let zero_code = match keys.zero_code {
            None => 1023,
            Some(z) if (1..=1023).contains(&z) => z as u16,
            Some(z) => {
                self.invalid(
                    &format!("{prefix}.zero_code"),
                    format!("must be a 10-bit TDC code 1 to 1023, got {z}"),
                );
                ok = false;
                1023
            }
        };
        let speed = match keys.speed {
            None => 1.0,
            Some(s) if s.is_finite() && s > 0.0 && s <= 1e9 => s,
            Some(s) => {
                self.invalid(
                    &format!("{prefix}.speed"),
                    format!("must be > 0 and at most 1e9 (1 = real time), got {s}"),
                );
                ok = false;
                1.0
            }
        };
        let sync_channel = match keys.sync_channel {
            None => None,
            Some(c) if (0..64).contains(&c) => Some(c as u8),
            Some(c) => {
                self.invalid(
                    &format!("{prefix}.sync_channel"),
                    format!("channel {c} is not a record channel field (0 to 63)"),
                );
                ok = false;
                None
            }
        };
        ok.then_some(Some(ReplayMapping {
            channels,
            bin_ps: keys.bin_ps,
            zero_code,
            speed,
            sync_channel,
        }))
    }

    /// `lines_nm`: required by a laser combiner (the LMM5), refused by every other driver.
    fn lines_nm(
        &mut self,
        prefix: &str,
        driver: DriverName,
        lines: Option<Vec<f64>>,
    ) -> Option<Vec<f64>> {
        let key = format!("{prefix}.lines_nm");
        match (driver, lines) {
            (DriverName::Lmm5, None) => {
                self.push(
                    &key,
                    ConfigErrorKind::MissingKey,
                    "missing; the LMM5 needs its fitted laser lines in line order, e.g. \
                     lines_nm = [640.0, 561.0, 488.0] (channel 0, the first, is the line \
                     acquisitions use)",
                );
                None
            }
            (DriverName::Lmm5, Some(lines)) => {
                let bad = lines
                    .iter()
                    .find(|&&nm| !(nm.is_finite() && (200.0..=2500.0).contains(&nm)));
                let problem = if lines.is_empty() || lines.len() > 8 {
                    Some(format!("expected 1 to 8 lines, got {}", lines.len()))
                } else {
                    bad.map(|nm| format!("{nm} nm is not a laser line between 200 and 2500 nm"))
                };
                match problem {
                    Some(p) => {
                        self.invalid(&key, p);
                        None
                    }
                    None => Some(lines),
                }
            }
            (_, None) => Some(Vec::new()),
            (other, Some(_)) => {
                self.push(
                    &key,
                    ConfigErrorKind::Conflict,
                    format!("not used with driver \"{other}\"; only a laser combiner (\"lmm5\") has lines"),
                );
                None
            }
        }
    }

    /// `usb = "bus:address"` of `[devices.<role>]` (`prefix`).
    fn usb_address(&mut self, prefix: &str, text: &str) -> Option<(u8, u8)> {
        let parsed = text
            .split_once(':')
            .and_then(|(b, a)| Some((b.trim().parse::<u8>().ok()?, a.trim().parse::<u8>().ok()?)));
        if parsed.is_none() {
            self.invalid(
                &format!("{prefix}.usb"),
                format!(
                    "expected \"bus:address\" with numbers 0-255 as lsusb shows them (e.g. \
                     \"1:4\"), got \"{text}\""
                ),
            );
        }
        parsed
    }

    /// `library = "..."`: a shared library's path or file name.
    fn library(&mut self, prefix: &str, text: &str) -> Option<String> {
        let name = text.trim();
        let problem = if name.is_empty() {
            Some("must not be empty; leave it out to use the vendor's library name".to_owned())
        } else if name.contains('\0') {
            Some("must not contain a NUL character".to_owned())
        } else if !is_shared_library(name) {
            Some(format!(
                "expected a shared library ending in .so or .dll (e.g. \
                 \"/opt/photonforce/libPF32_API.so\" or \"PF32_API.dll\"), got \"{name}\""
            ))
        } else {
            None
        };
        match problem {
            Some(p) => {
                self.invalid(&format!("{prefix}.library"), p);
                None
            }
            None => Some(name.to_owned()),
        }
    }

    /// Two devices on one serial port or one USB address.
    fn conflicts(&mut self, all: &[(&str, &Result<Option<Device>, ()>)]) {
        let mut seen: BTreeMap<String, &str> = BTreeMap::new();
        for (role, device) in all {
            let Ok(Some(device)) = device else { continue };
            let (resource, key) = match &device.connection {
                Connection::Serial(port) => (format!("serial port {port}"), "port"),
                Connection::Usb { bus, address }
                | Connection::VendorLibrary {
                    usb: Some((bus, address)),
                    ..
                } => (format!("USB bus {bus} address {address}"), "usb"),
                Connection::UsbMatch {
                    id: Some((vid, pid)),
                    serial,
                } => (
                    format!(
                        "USB device {vid:04x}:{pid:04x}{}",
                        serial
                            .as_ref()
                            .map_or(String::new(), |s| format!(" serial {s}"))
                    ),
                    "id",
                ),
                _ => continue,
            };
            match seen.get(&resource) {
                Some(first) => self.push(
                    &format!("devices.{role}.{key}"),
                    ConfigErrorKind::Conflict,
                    format!(
                        "{resource} is already used by devices.{first}; each device needs its own"
                    ),
                ),
                None => {
                    seen.insert(resource, role);
                }
            }
        }
    }

    fn stage(&mut self, s: StageFile, d: StageFile) -> Option<StageLimits> {
        let units = self.value("stage.units", s.units.or(d.units), "a string");
        let units = match units.as_deref() {
            Some("mm") => Some(LengthUnit::Mm),
            Some("um") => Some(LengthUnit::Um),
            Some(other) => {
                self.invalid(
                    "stage.units",
                    format!("expected \"mm\" or \"um\", got \"{other}\""),
                );
                None
            }
            None => None,
        };
        let hint = "soft limits [min, max] in stage.units, e.g. [0.0, 50.0]";
        let x = self.required("stage.x_limits", s.x_limits, "an array [min, max]", hint);
        let z = self.required("stage.z_limits", s.z_limits, "an array [min, max]", hint);
        let unit = units.map_or("", |u| if u == LengthUnit::Mm { "mm" } else { "um" });
        let x = x.and_then(|x| self.range("stage.x_limits", x, unit));
        let z = z.and_then(|z| self.range("stage.z_limits", z, unit));
        let units = units?;
        let scale = if units == LengthUnit::Mm { 1.0 } else { 1e-3 };
        Some(StageLimits {
            units,
            x_mm: x?.map(|v| v * scale),
            z_mm: z?.map(|v| v * scale),
        })
    }

    fn laser(&mut self, l: LaserFile, d: LaserFile) -> Option<LaserLimits> {
        let power = self.value(
            "laser.max_power_percent",
            l.max_power_percent.or(d.max_power_percent),
            "a number",
        );
        let power = power.filter(|&p| {
            let ok = p > 0.0 && p <= 100.0;
            if !ok {
                self.invalid(
                    "laser.max_power_percent",
                    format!("must be in (0, 100] %, got {p}"),
                );
            }
            ok
        });
        let wl = self.value(
            "laser.wavelength_nm",
            l.wavelength_nm.or(d.wavelength_nm),
            "an array [min, max]",
        );
        let wl = wl.and_then(|w| self.range("laser.wavelength_nm", w, "nm"));
        let wl = wl.filter(|w| {
            let (lo, hi) = (
                crate::limits::MIN_WAVELENGTH_NM,
                crate::limits::MAX_WAVELENGTH_NM,
            );
            let ok = w[0] >= lo && w[1] <= hi;
            if !ok {
                self.invalid(
                    "laser.wavelength_nm",
                    format!(
                        "must lie within [{lo}, {hi}] nm (a supercontinuum's range), got [{}, {}]",
                        w[0], w[1]
                    ),
                );
            }
            ok
        });
        let rate = self.value(
            "laser.repetition_rate_hz",
            l.repetition_rate_hz.or(d.repetition_rate_hz),
            "a number",
        );
        let rate_ok = match rate {
            Some(r) if !(r.is_finite() && r > 0.0 && r <= MAX_REPETITION_RATE_HZ) => {
                self.invalid(
                    "laser.repetition_rate_hz",
                    format!(
                        "must be in (0, {MAX_REPETITION_RATE_HZ:e}] Hz (the pulse rate), got {r}"
                    ),
                );
                false
            }
            _ => true,
        };
        if !rate_ok {
            return None;
        }
        Some(LaserLimits {
            max_power_percent: power?,
            wavelength_nm: wl?,
            repetition_rate_hz: rate,
        })
    }

    fn storage(&mut self, s: StorageFile, d: StorageFile) -> Option<Storage> {
        let folder = self.value("storage.folder", s.folder.or(d.folder), "a string");
        let folder = folder.filter(|f| {
            let ok = !f.trim().is_empty();
            if !ok {
                self.invalid(
                    "storage.folder",
                    "must not be empty; e.g. folder = \"runs\"",
                );
            }
            ok
        });
        let flush = self.value(
            "storage.flush_interval_ms",
            s.flush_interval_ms.or(d.flush_interval_ms),
            "an integer",
        );
        let flush = flush.filter(|&f| {
            let ok = (1..=10_000).contains(&f);
            if !ok {
                self.invalid(
                    "storage.flush_interval_ms",
                    format!(
                        "must be in 1..=10000 ms (it bounds the data a crash can lose), got {f}"
                    ),
                );
            }
            ok
        });
        let capacity = self.value(
            "storage.writer_capacity",
            s.writer_capacity.or(d.writer_capacity),
            "an integer",
        );
        let capacity = capacity.filter(|&c| {
            let ok = (1..=1_000_000).contains(&c);
            if !ok {
                self.invalid(
                    "storage.writer_capacity",
                    format!("must be in 1..=1000000 records, got {c}"),
                );
            }
            ok
        });
        Some(Storage {
            folder: PathBuf::from(folder?),
            flush_interval_ms: flush? as u64,
            writer_capacity: capacity? as usize,
        })
    }

    fn api(&mut self, a: ApiFile, d: ApiFile) -> Option<Api> {
        let listen = self.value("api.listen", a.listen.or(d.listen), "a string");
        let token = self.value("api.token", a.token, "a string");
        let token = token.filter(|t| {
            let ok = !t.is_empty();
            if !ok {
                self.invalid(
                    "api.token",
                    "must not be empty; remove the key or set a token",
                );
            }
            ok
        });
        let listen = listen.and_then(|l| match l.parse::<SocketAddr>() {
            Ok(addr) => Some(addr),
            Err(_) => {
                self.invalid(
                    "api.listen",
                    format!("expected \"ip:port\" such as \"127.0.0.1:7878\", got \"{l}\""),
                );
                None
            }
        });
        let allowed_hosts = self
            .value("api.allowed_hosts", a.allowed_hosts, "a list of host names")
            .unwrap_or_default();
        for h in &allowed_hosts {
            let name = h.rsplit_once(':').map_or(h.as_str(), |(n, _)| n);
            let ok = !name.is_empty()
                && name.len() <= 253
                && name
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.');
            if !ok {
                self.invalid(
                    "api.allowed_hosts",
                    format!(
                        "\"{h}\" is not a host name (letters, digits, '-', '.', optionally \
                         :port)"
                    ),
                );
            }
        }
        if let (Some(addr), Some(t)) = (listen, &token) {
            if !addr.ip().is_loopback() {
                if let Some(why) = crate::limits::token_weakness(t) {
                    self.invalid("api.token", why);
                }
            }
        }
        if let Some(addr) = listen {
            if !addr.ip().is_loopback() && token.is_none() {
                self.push(
                    "api.token",
                    ConfigErrorKind::MissingKey,
                    format!(
                        "missing; api.listen = \"{addr}\" is not a loopback address, so a \
                         bearer token is required (or listen on 127.0.0.1)"
                    ),
                );
                return None;
            }
        }
        Some(Api {
            listen: listen?,
            token,
            allowed_hosts: allowed_hosts
                .into_iter()
                .map(|h| h.to_ascii_lowercase())
                .collect(),
        })
    }

    fn recon(&mut self, r: ReconFile, d: ReconFile) -> Option<ReconSettings> {
        let kernel = self.value("recon.kernel", r.kernel.or(d.kernel), "a string");
        let kernel = kernel.and_then(|k| match k.as_str() {
            "extrapolated" => Some(KernelName::Extrapolated),
            "thesis" => Some(KernelName::Thesis),
            _ => {
                self.invalid(
                    "recon.kernel",
                    format!("expected \"extrapolated\" or \"thesis\", got \"{k}\""),
                );
                None
            }
        });
        let model = self.value("recon.model", r.model.or(d.model), "a string");
        let model = model.and_then(|m| match m.as_str() {
            "full-slab" => Some(ModelName::FullSlab),
            "thesis" => Some(ModelName::Thesis),
            "perforated-sheet" => Some(ModelName::PerforatedSheet),
            _ => {
                self.invalid(
                    "recon.model",
                    format!(
                        "expected \"full-slab\", \"thesis\" or \"perforated-sheet\", got \"{m}\""
                    ),
                );
                None
            }
        });
        let hz = self.value(
            "recon.refresh_hz",
            r.refresh_hz.or(d.refresh_hz),
            "a number",
        );
        let hz = hz.filter(|&h| {
            let ok = h > 0.0 && h <= 100.0;
            if !ok {
                self.invalid(
                    "recon.refresh_hz",
                    format!("must be in (0, 100] Hz, got {h}"),
                );
            }
            ok
        });
        Some(ReconSettings {
            kernel: kernel?,
            model: model?,
            refresh_hz: hz?,
        })
    }
}

#[cfg(test)]
mod tests;
