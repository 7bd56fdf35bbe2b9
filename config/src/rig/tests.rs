//! `rig.toml` validation: every bad key named, conflicts, the API token rule, the sim rig.

use std::path::{Path, PathBuf};

use super::*;

const LAB: &str = r#"
[devices.spad]
driver = "pf32"
usb = "1:4"
[devices.laser]
driver = "superk"
port = "/dev/ttyUSB0"
[devices.aotf]
driver = "superk-select"
bus = "laser"
[devices.stage]
driver = "apt"
port = "/dev/ttyUSB1"
[stage]
units = "um"
x_limits = [0.0, 50000.0]
z_limits = [-1000.0, 25000.0]
[laser]
max_power_percent = 60.0
wavelength_nm = [500.0, 800.0]
repetition_rate_hz = 78e6
[storage]
folder = "/data/runs"
flush_interval_ms = 100
[api]
listen = "0.0.0.0:7878"
token = "0123456789abcdef0123"
[recon]
kernel = "thesis"
refresh_hz = 10.0
"#;

fn parse(text: &str) -> Result<RigConfig, ConfigErrors> {
    parse_rig(text, Path::new("rig.toml"))
}

/// (key, message) of every error.
fn problems(text: &str) -> Vec<(String, String)> {
    parse(text)
        .unwrap_err()
        .0
        .into_iter()
        .map(|e| (e.key, e.message))
        .collect()
}

#[test]
fn a_lab_rig_parses_into_domain_types_with_units_converted() {
    let rig = parse(LAB).unwrap();
    assert_eq!(
        rig.devices.spad,
        Device::new(
            DriverName::Pf32,
            Connection::VendorLibrary {
                library: None,
                usb: Some((1, 4))
            }
        )
    );
    assert_eq!(
        rig.devices.laser.connection,
        Connection::Serial("/dev/ttyUSB0".into())
    );
    assert_eq!(
        rig.devices.aotf.clone().unwrap().connection,
        Connection::LaserBus
    );
    let stage = rig.stage.clone().unwrap();
    assert_eq!(stage.units, LengthUnit::Um);
    assert_eq!(stage.x_mm, [0.0, 50.0]);
    assert_eq!(stage.z_mm, [-1.0, 25.0]);
    assert!(stage.contains(10.0, -0.5) && !stage.contains(50.5, 0.0));
    assert_eq!(
        rig.laser,
        LaserLimits {
            max_power_percent: 60.0,
            wavelength_nm: [500.0, 800.0],
            repetition_rate_hz: Some(78e6),
        }
    );
    assert_eq!(
        rig.storage,
        Storage {
            folder: "/data/runs".into(),
            flush_interval_ms: 100,
            writer_capacity: 1024
        }
    );
    assert_eq!(rig.api.listen, "0.0.0.0:7878".parse().unwrap());
    assert_eq!(
        rig.recon,
        ReconSettings {
            kernel: KernelName::Thesis,
            model: ModelName::FullSlab,
            refresh_hz: 10.0
        }
    );
    assert!(rig.warnings().is_empty());
}

#[test]
fn the_sim_rig_is_valid_and_simulated() {
    let rig = RigConfig::sim();
    for d in [
        &rig.devices.spad,
        &rig.devices.laser,
        rig.devices.aotf.as_ref().unwrap(),
        rig.devices.stage.as_ref().unwrap(),
    ] {
        assert_eq!(d.connection, Connection::Sim);
        assert_eq!(d.driver, DriverName::Sim);
    }
    assert!(rig.api.listen.ip().is_loopback());
    assert_eq!(rig.api.token, None);
    assert_eq!(rig.storage.flush_interval_ms, 200);
    assert_eq!(rig.laser.max_power_percent, 100.0);
    assert_eq!(rig.stage.unwrap().x_mm, [-25.0, 25.0]);
}

#[test]
fn the_default_file_holds_only_known_optional_keys() {
    // Devices and stage limits are required, so the defaults alone (whose [stage] holds only
    // the units) report exactly those.
    assert_eq!(
        problems(DEFAULT_TOML)
            .into_iter()
            .map(|(k, _)| k)
            .collect::<Vec<_>>(),
        [
            "devices.spad",
            "devices.laser",
            "stage.x_limits",
            "stage.z_limits"
        ]
    );
}

#[test]
fn every_bad_key_is_named_at_once() {
    let text = r#"
[devices.spad]
driver = "pf33"
usb = "1:4"
[devices.laser]
driver = "superk"
prot = "/dev/ttyUSB0"
[devices.camera]
driver = "sim"
[devices.stage]
driver = "apt"
port = "/dev/ttyUSB1"
[stage]
units = "inch"
x_limits = [10.0, 5.0]
z_limit = [0.0, 1.0]
[laser]
max_power_percent = 140.0
wavelength_nm = "628"
repetition_rate_hz = -80e6
[storage]
flush_interval_ms = 0
writer_capacity = "many"
[api]
listen = "localhost"
[recon]
kernel = "gauss"
model = "two-slab"
refresh_hz = -1.0
[extra]
"#;
    let found = problems(text);
    let keys: Vec<&str> = found.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "devices.laser.prot",
            "devices.camera",
            "stage.z_limit",
            "extra",
            "devices.spad.driver",
            "devices.laser.port",
            "stage.units",
            "stage.z_limits",
            "stage.x_limits",
            "laser.max_power_percent",
            "laser.wavelength_nm",
            "laser.repetition_rate_hz",
            "storage.flush_interval_ms",
            "storage.writer_capacity",
            "api.listen",
            "recon.kernel",
            "recon.model",
            "recon.refresh_hz",
        ]
    );
    let message = |key: &str| {
        found
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, m)| m.clone())
            .unwrap()
    };
    assert_eq!(
        message("devices.spad.driver"),
        "unknown driver \"pf33\"; expected one of \"pf32\", \"spad-usb\", \"ptu-replay\", \"sim\""
    );
    assert_eq!(
        message("devices.laser.port"),
        "missing; driver \"superk\" needs port = \"/dev/ttyUSB0\""
    );
    assert_eq!(
        message("stage.x_limits"),
        "must be [min, max] with min < max, got [10, 5] "
    );
    assert_eq!(
        message("laser.max_power_percent"),
        "must be in (0, 100] %, got 140"
    );
    assert_eq!(
        message("laser.wavelength_nm"),
        "expected an array [min, max], got string \"628\""
    );
    assert_eq!(
        message("laser.repetition_rate_hz"),
        "must be in (0, 1e10] Hz (the pulse rate), got -80000000"
    );
    assert_eq!(
        message("api.listen"),
        "expected \"ip:port\" such as \"127.0.0.1:7878\", got \"localhost\""
    );
    let shown = parse(text).unwrap_err().to_string();
    assert!(
        shown.starts_with("rig.toml: devices.laser.prot: unknown key;"),
        "{shown}"
    );
    assert_eq!(shown.lines().count(), 18);
}

#[test]
fn two_devices_on_one_port_or_usb_address_conflict() {
    let text = r#"
[devices.spad]
driver = "pf32"
usb = "2:7"
[devices.laser]
driver = "superk"
port = "/dev/ttyUSB0"
[devices.aotf]
driver = "lmm5"
usb = "2:7"
lines_nm = [640.0]
[devices.stage]
driver = "zaber"
port = "/dev/ttyUSB0"
[stage]
x_limits = [0.0, 1.0]
z_limits = [0.0, 1.0]
"#;
    assert_eq!(
        problems(text),
        [
            (
                "devices.aotf.usb".to_owned(),
                "USB bus 2 address 7 is already used by devices.spad; each device needs its own"
                    .to_owned()
            ),
            (
                "devices.stage.port".to_owned(),
                "serial port /dev/ttyUSB0 is already used by devices.laser; each device needs \
                 its own"
                    .to_owned()
            ),
        ]
    );
}

#[test]
fn connections_must_fit_the_driver() {
    let text = r#"
[devices.spad]
driver = "sim"
usb = "1:4"
[devices.laser]
driver = "sim"
[devices.aotf]
driver = "superk-select"
bus = "laser"
[devices.stage]
driver = "apt"
"#;
    assert_eq!(
        problems(text),
        [
            (
                "devices.spad.usb".to_owned(),
                "not used with driver \"sim\"; a simulated device takes no connection".to_owned()
            ),
            (
                "devices.stage.port".to_owned(),
                "missing; driver \"apt\" needs port = \"/dev/ttyUSB0\"".to_owned()
            ),
            (
                "devices.aotf.bus".to_owned(),
                "bus = \"laser\" needs a SuperK laser (devices.laser.driver = \"superk\")"
                    .to_owned()
            ),
            (
                "stage".to_owned(),
                "missing; a stage device needs soft limits: [stage] x_limits = [min, max], \
                 z_limits = [min, max]"
                    .to_owned()
            ),
        ]
    );
    let bad_usb = "[devices.spad]\ndriver = \"pf32\"\nusb = \"1-4\"\n\
                   [devices.laser]\ndriver = \"sim\"\n";
    assert_eq!(
        problems(bad_usb),
        [(
            "devices.spad.usb".to_owned(),
            "expected \"bus:address\" with numbers 0-255 as lsusb shows them (e.g. \"1:4\"), \
             got \"1-4\""
                .to_owned()
        )]
    );
}

#[test]
fn a_non_loopback_api_needs_a_token() {
    let base = "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n";
    let open = format!("{base}[api]\nlisten = \"192.168.1.20:7878\"\n");
    assert_eq!(
        problems(&open),
        [(
            "api.token".to_owned(),
            "missing; api.listen = \"192.168.1.20:7878\" is not a loopback address, so a \
             bearer token is required (or listen on 127.0.0.1)"
                .to_owned()
        )]
    );
    let ipv6_loopback = format!("{base}[api]\nlisten = \"[::1]:7878\"\n");
    assert!(parse(&ipv6_loopback).is_ok());
    // A weak token cannot guard a non-loopback address (issue 13): an error, not a warning.
    let short = format!("{base}[api]\nlisten = \"10.0.0.2:80\"\ntoken = \"abc\"\n");
    let p = problems(&short);
    assert_eq!(p.len(), 1, "{p:?}");
    assert_eq!(p[0].0, "api.token");
    assert!(p[0].1.contains("3 characters"), "{p:?}");
    let repeated = format!(
        "{base}[api]\nlisten = \"10.0.0.2:80\"\ntoken = \"{}\"\n",
        "a".repeat(40)
    );
    assert!(problems(&repeated)[0].1.contains("bits of entropy"));
    let strong = format!(
        "{base}[api]\nlisten = \"10.0.0.2:80\"\ntoken = \"3f9a1c07e4b2d85b6a0e91c4f27d3b58\"\n\
         allowed_hosts = [\"Lab-PC.local\", \"rig2:8080\"]\n"
    );
    let rig = parse(&strong).unwrap();
    assert_eq!(rig.api.allowed_hosts, ["lab-pc.local", "rig2:8080"]);
    assert!(rig.warnings().is_empty());
    let bad_host = format!("{base}[api]\nallowed_hosts = [\"evil/x\"]\n");
    assert_eq!(problems(&bad_host)[0].0, "api.allowed_hosts");
    // On loopback a weak token is legal but said.
    let weak_loopback = format!("{base}[api]\nlisten = \"127.0.0.1:80\"\ntoken = \"abc\"\n");
    let rig = parse(&weak_loopback).unwrap();
    assert_eq!(rig.api.token.as_deref(), Some("abc"));
    let w: Vec<String> = rig.warnings().iter().map(ToString::to_string).collect();
    assert_eq!(w.len(), 1);
    assert!(
        w[0].starts_with("api.token: the token has 3 characters"),
        "{w:?}"
    );
}

#[test]
fn syntax_errors_give_line_and_column() {
    let shown = parse("[devices.spad\ndriver = 1").unwrap_err().to_string();
    assert!(
        shown.starts_with("rig.toml: line 1, column 14: not valid TOML:"),
        "{shown}"
    );
}

#[test]
fn the_example_file_is_valid() {
    let rig = parse_rig(
        include_str!("../../rig-example.toml"),
        Path::new("rig-example.toml"),
    )
    .unwrap();
    assert_eq!(rig.stage.unwrap().z_mm, [0.0, 25.0]);
    assert_eq!(rig.devices.aotf.unwrap().connection, Connection::LaserBus);
}

/// The registry walked against validation: every registered driver is accepted for its own
/// role with a connection of its transport, refused for every other role, and the error for an
/// unknown name lists exactly the role's registered names.
#[test]
fn every_registered_driver_is_accepted_for_its_role_and_only_there() {
    for info in registry::DRIVERS {
        for kind in DriverKind::ALL {
            let role = kind.role();
            let connection = match info.transport {
                Transport::Sim => String::new(),
                Transport::Serial | Transport::SerialOrLaserBus => {
                    "port = \"/dev/ttyTEST9\"\n".to_owned()
                }
                Transport::Usb | Transport::Hid => {
                    let lines = if info.name == DriverName::Lmm5 {
                        "lines_nm = [640.0]\n"
                    } else {
                        ""
                    };
                    format!("usb = \"1:9\"\n{lines}")
                }
                Transport::VendorLibrary => "library = \"libTEST9.so\"\n".to_owned(),
                Transport::File => "path = \"test9.ptu\"\n".to_owned(),
            };
            let mut text = String::new();
            for other in DriverKind::ALL {
                if other == kind {
                    text += &format!("[devices.{role}]\ndriver = \"{}\"\n{connection}", info.name);
                } else if other != DriverKind::Aotf {
                    text += &format!("[devices.{}]\ndriver = \"sim\"\n", other.role());
                }
            }
            text += "[stage]\nx_limits = [0.0, 1.0]\nz_limits = [0.0, 1.0]\n";
            let result = parse_rig(&text, Path::new("walk.toml"));
            if kind == info.kind {
                let rig = result.unwrap_or_else(|e| panic!("{info:?} refused: {e}"));
                let device = match kind {
                    DriverKind::Camera => Some(&rig.devices.spad),
                    DriverKind::Laser => Some(&rig.devices.laser),
                    DriverKind::Aotf => rig.devices.aotf.as_ref(),
                    DriverKind::Stage => rig.devices.stage.as_ref(),
                };
                assert_eq!(device.map(|d| d.driver), Some(info.name), "{text}");
            } else if registry::lookup(kind, info.name).is_none() {
                let e = result.expect_err(&text);
                let names = registry::drivers_of(kind)
                    .map(|d| format!("\"{}\"", d.name))
                    .collect::<Vec<_>>()
                    .join(", ");
                let key = format!("devices.{role}.driver");
                let found = e.errors().iter().find(|e| e.key == key);
                assert_eq!(
                    found.map(|e| e.message.clone()),
                    Some(format!(
                        "unknown driver \"{}\"; expected one of {names}",
                        info.name
                    )),
                    "{e}"
                );
            }
        }
    }
}

#[test]
fn the_pf32_takes_an_optional_shared_library_and_no_other_driver_does() {
    let rig = |spad: &str| format!("[devices.spad]\n{spad}[devices.laser]\ndriver = \"sim\"\n");
    let library = |text: &str| match parse(&rig(text)).unwrap().devices.spad.connection {
        Connection::VendorLibrary { library, usb } => (library, usb),
        other => panic!("{other:?}"),
    };
    assert_eq!(library("driver = \"pf32\"\n"), (None, None));
    assert_eq!(
        library("driver = \"pf32\"\nlibrary = \" /opt/pf/libPF32_API.so \"\n"),
        (Some("/opt/pf/libPF32_API.so".to_owned()), None)
    );
    assert_eq!(
        library("driver = \"pf32\"\nlibrary = 'C:\\PF32\\PF32_API.DLL'\nusb = \"3:2\"\n"),
        (Some("C:\\PF32\\PF32_API.DLL".to_owned()), Some((3, 2)))
    );
    assert_eq!(
        library("driver = \"pf32\"\nlibrary = \"libPF32_API.so.1\"\n"),
        (Some("libPF32_API.so.1".to_owned()), None)
    );
    assert_eq!(
        problems(&rig(
            "driver = \"pf32\"\nlibrary = \"/opt/pf/PF32_API.h\"\n"
        )),
        [(
            "devices.spad.library".to_owned(),
            "expected a shared library ending in .so or .dll (e.g. \
             \"/opt/photonforce/libPF32_API.so\" or \"PF32_API.dll\"), got \"/opt/pf/PF32_API.h\""
                .to_owned()
        )]
    );
    assert_eq!(
        problems(&rig("driver = \"pf32\"\nlibrary = \"  \"\n")),
        [(
            "devices.spad.library".to_owned(),
            "must not be empty; leave it out to use the vendor's library name".to_owned()
        )]
    );
    assert_eq!(
        problems(&rig("driver = \"pf32\"\nlibrary = 3\n")),
        [(
            "devices.spad.library".to_owned(),
            "expected a string such as \"/opt/photonforce/libPF32_API.so\", got integer 3"
                .to_owned()
        )]
    );
    assert_eq!(
        problems(&rig("driver = \"pf32\"\nport = \"/dev/ttyUSB0\"\n")),
        [(
            "devices.spad.port".to_owned(),
            "not used with driver \"pf32\"; driver \"pf32\" is reached by library or usb"
                .to_owned()
        )]
    );
    assert_eq!(
        problems(
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"superk\"\n\
             port = \"/dev/ttyUSB0\"\nlibrary = \"libPF32_API.so\"\n"
        ),
        [(
            "devices.laser.library".to_owned(),
            "not used with driver \"superk\"; driver \"superk\" is reached by port".to_owned()
        )]
    );
}

/// A USB camera and an HID combiner named by id (and serial), by address, or (the LMM5) by
/// the registry's ids alone; every wrong form names its key.
#[test]
fn usb_devices_are_named_by_id_serial_or_address_and_the_lmm5_by_its_lines() {
    let rig = |spad: &str, aotf: &str| {
        format!(
            "[devices.spad]\ndriver = \"spad-usb\"\n{spad}[devices.laser]\ndriver = \"superk\"\n\
             port = \"/dev/ttyUSB0\"\n[devices.aotf]\ndriver = \"lmm5\"\n{aotf}"
        )
    };
    let ok = parse(&rig(
        "id = \"1209:0Ab1\"\nserial = \" SPAD-0042 \"\n",
        "lines_nm = [640.0, 561.0]\n",
    ))
    .unwrap();
    assert_eq!(
        ok.devices.spad.connection,
        Connection::UsbMatch {
            id: Some((0x1209, 0x0AB1)),
            serial: Some("SPAD-0042".into())
        }
    );
    let aotf = ok.devices.aotf.unwrap();
    assert_eq!(
        aotf.connection,
        Connection::UsbMatch {
            id: None,
            serial: None
        }
    );
    assert_eq!(aotf.lines_nm, [640.0, 561.0]);
    assert!(ok.devices.spad.lines_nm.is_empty());
    let by_address = parse(&rig(
        "usb = \"3:17\"\n",
        "id = \"0x1bdb:0x0300\"\nlines_nm = [488.0]\n",
    ))
    .unwrap();
    assert_eq!(
        by_address.devices.spad.connection,
        Connection::Usb {
            bus: 3,
            address: 17
        }
    );
    let cases: [(&str, &str, &str, &str); 8] = [
        (
            "",
            "lines_nm = [640.0]\n",
            "devices.spad.id",
            "missing; driver \"spad-usb\" has no registered USB id, so it needs id = \"VID:PID\" \
             (hex, as lsusb shows it) or usb = \"bus:address\"",
        ),
        (
            "id = \"1209\"\n",
            "lines_nm = [640.0]\n",
            "devices.spad.id",
            "expected \"VID:PID\", two hexadecimal numbers up to FFFF as lsusb shows them (e.g. \
             \"1bdb:0300\"), got \"1209\"",
        ),
        (
            "id = \"12091:1\"\n",
            "lines_nm = [640.0]\n",
            "devices.spad.id",
            "expected \"VID:PID\", two hexadecimal numbers up to FFFF as lsusb shows them (e.g. \
             \"1bdb:0300\"), got \"12091:1\"",
        ),
        (
            "usb = \"1:4\"\nserial = \"X\"\n",
            "lines_nm = [640.0]\n",
            "devices.spad.serial",
            "give either usb = \"bus:address\" or id = \"VID:PID\" (with an optional serial), not both",
        ),
        (
            "id = \"1209:0001\"\nserial = \"\"\n",
            "lines_nm = [640.0]\n",
            "devices.spad.serial",
            "must be the device's serial number (not empty, no NUL); leave it out to take the \
             first device with the id",
        ),
        (
            "id = \"1209:0001\"\n",
            "",
            "devices.aotf.lines_nm",
            "missing; the LMM5 needs its fitted laser lines in line order, e.g. lines_nm = \
             [640.0, 561.0, 488.0] (channel 0, the first, is the line acquisitions use)",
        ),
        (
            "id = \"1209:0001\"\n",
            "lines_nm = [640.0, 1e9]\n",
            "devices.aotf.lines_nm",
            "1000000000 nm is not a laser line between 200 and 2500 nm",
        ),
        (
            "id = \"1209:0001\"\nlines_nm = [640.0]\n",
            "lines_nm = [640.0]\n",
            "devices.spad.lines_nm",
            "not used with driver \"spad-usb\"; only a laser combiner (\"lmm5\") has lines",
        ),
    ];
    for (spad, aotf, key, message) in cases {
        assert_eq!(
            problems(&rig(spad, aotf)),
            [(key.to_owned(), message.to_owned())],
            "{spad} / {aotf}"
        );
    }
    // The same id and serial twice is one device claimed by two roles.
    let twice = rig(
        "id = \"1bdb:0300\"\nserial = \"A\"\n",
        "id = \"1BDB:0300\"\nserial = \"A\"\nlines_nm = [640.0]\n",
    );
    assert_eq!(
        problems(&twice),
        [(
            "devices.aotf.id".to_owned(),
            "USB device 1bdb:0300 serial A is already used by devices.spad; each device needs \
             its own"
                .to_owned()
        )]
    );
}

#[test]
fn the_ptu_replay_takes_a_path_and_its_mapping_keys_and_no_other_driver_does() {
    let rig = |spad: &str| format!("[devices.spad]\n{spad}[devices.laser]\ndriver = \"sim\"\n");
    // Defaults: pixel = channel, the file's resolution, code 1023 at nanotime 0, real time;
    // a relative path is the rig file's neighbour.
    let r = parse_rig(
        &rig("driver = \"ptu-replay\"\npath = \"data/a.ptu\"\n"),
        Path::new("/lab/rigs/rig.toml"),
    )
    .unwrap();
    assert_eq!(r.devices.spad.driver, DriverName::PtuReplay);
    assert_eq!(
        r.devices.spad.connection,
        Connection::File(PathBuf::from("/lab/rigs/data/a.ptu"))
    );
    assert_eq!(
        r.devices.spad.replay,
        Some(ReplayMapping {
            channels: None,
            bin_ps: None,
            zero_code: 1023,
            speed: 1.0,
            sync_channel: None,
        })
    );
    let r = parse(&rig(
        "driver = \"ptu-replay\"\npath = \"/data/b.ptu\"\nchannels = [3, 0]\nbin_ps = 16.0\n\
         zero_code = 900\nspeed = 10.0\nsync_channel = 2\n",
    ))
    .unwrap();
    assert_eq!(
        r.devices.spad.connection,
        Connection::File("/data/b.ptu".into())
    );
    assert_eq!(
        r.devices.spad.replay,
        Some(ReplayMapping {
            channels: Some(vec![3, 0]),
            bin_ps: Some(16.0),
            zero_code: 900,
            speed: 10.0,
            sync_channel: Some(2),
        })
    );
    assert_eq!(
        problems(&rig("driver = \"ptu-replay\"\n")),
        [(
            "devices.spad.path".to_owned(),
            "missing; driver \"ptu-replay\" needs path = \"FILE.ptu\"".to_owned()
        )]
    );
    assert_eq!(
        problems(&rig(
            "driver = \"ptu-replay\"\npath = \"a.ptu\"\nchannels = [1, 64, 1]\nbin_ps = -1.0\n\
             zero_code = 1024\nspeed = 0.0\nsync_channel = 70\n"
        )),
        [
            (
                "devices.spad.channels".to_owned(),
                "channel 64 is not a record channel field (0 to 63)".to_owned()
            ),
            (
                "devices.spad.bin_ps".to_owned(),
                "must be a time > 0 ps, got -1".to_owned()
            ),
            (
                "devices.spad.zero_code".to_owned(),
                "must be a 10-bit TDC code 1 to 1023, got 1024".to_owned()
            ),
            (
                "devices.spad.speed".to_owned(),
                "must be > 0 and at most 1e9 (1 = real time), got 0".to_owned()
            ),
            (
                "devices.spad.sync_channel".to_owned(),
                "channel 70 is not a record channel field (0 to 63)".to_owned()
            ),
        ]
    );
    let twice = problems(&rig(
        "driver = \"ptu-replay\"\npath = \"a.ptu\"\nchannels = [1, 2, 1]\n",
    ));
    assert_eq!(
        twice[0].1,
        "channel 1 is named twice (pixels 0 and 2); each channel is one pixel"
    );
    // The mapping keys and path belong to the replay alone.
    let other = problems(&rig("driver = \"sim\"\npath = \"a.ptu\"\n"));
    assert_eq!(
        other,
        [(
            "devices.spad.path".to_owned(),
            "not used with driver \"sim\"; a simulated device takes no connection".to_owned()
        )]
    );
    assert_eq!(
        problems(&rig("driver = \"sim\"\nspeed = 2.0\nchannels = [0]\n")),
        [
            (
                "devices.spad.channels".to_owned(),
                "not used with driver \"sim\"; only the PTU replay camera (\"ptu-replay\") maps \
                 file records to pixels"
                    .to_owned()
            ),
            (
                "devices.spad.speed".to_owned(),
                "not used with driver \"sim\"; only the PTU replay camera (\"ptu-replay\") maps \
                 file records to pixels"
                    .to_owned()
            ),
        ]
    );
}
