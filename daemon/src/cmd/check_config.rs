//! `allphotons check-config rig.toml [--json]`: validates a rig file without touching hardware.
//!
//! Prints every error and warning (each naming the file and key) and exits non-zero if there
//! is any error. `--sim` checks the built-in simulated rig instead of a file.

use std::path::PathBuf;

use allphotons_config::registry::{self, DriverKind};
use allphotons_config::rig::{Connection, Device};
use allphotons_config::{parse_rig, ConfigErrors, RigConfig};
use anyhow::Context;
use clap::Args;
use serde_json::json;

/// Arguments of `check-config`.
#[derive(Debug, Clone, Args)]
pub struct CheckConfigArgs {
    /// The rig file to check.
    #[arg(required_unless_present = "sim", conflicts_with = "sim")]
    pub file: Option<PathBuf>,
    /// Check the built-in simulated rig.
    #[arg(long)]
    pub sim: bool,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

fn connection(d: &Device) -> String {
    match &d.connection {
        Connection::Sim => "simulated".to_owned(),
        Connection::Serial(port) => format!("serial {port}"),
        Connection::Usb { bus, address } => format!("usb {bus}:{address}"),
        Connection::UsbMatch { id, serial } => {
            let id = match id {
                Some((vid, pid)) => format!("usb id {vid:04x}:{pid:04x}"),
                None => "usb, any of the driver's registered ids".to_owned(),
            };
            let lines = if d.lines_nm.is_empty() {
                String::new()
            } else {
                let nm: Vec<String> = d.lines_nm.iter().map(|l| format!("{l} nm")).collect();
                format!(", lines {}", nm.join(", "))
            };
            match serial {
                Some(s) => format!("{id} serial {s}{lines}"),
                None => format!("{id}{lines}"),
            }
        }
        Connection::LaserBus => "on the laser's bus".to_owned(),
        Connection::VendorLibrary { library, usb } => {
            let lib = match library {
                Some(l) => format!("vendor library {l}"),
                None => format!(
                    "vendor library {} (the default, on the loader path)",
                    allphotons_drivers::device::pf32::default_library()
                ),
            };
            match usb {
                Some((bus, address)) => format!("{lib}, usb {bus}:{address}"),
                None => lib,
            }
        }
        Connection::File(path) => format!("file {}", path.display()),
        other => format!("{other:?}"),
    }
}

/// Runs `check-config`.
pub fn run(args: CheckConfigArgs) -> anyhow::Result<()> {
    let (name, result): (String, Result<RigConfig, ConfigErrors>) = match &args.file {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| {
                format!(
                    "cannot read the rig file {}; check the path",
                    path.display()
                )
            })?;
            (path.display().to_string(), parse_rig(&text, path))
        }
        None => ("<built-in sim rig>".to_owned(), Ok(RigConfig::sim())),
    };
    match result {
        Ok(rig) => {
            let warnings = rig.warnings();
            if args.json {
                let devices: Vec<_> = [
                    (DriverKind::Camera, Some(&rig.devices.spad)),
                    (DriverKind::Laser, Some(&rig.devices.laser)),
                    (DriverKind::Aotf, rig.devices.aotf.as_ref()),
                    (DriverKind::Stage, rig.devices.stage.as_ref()),
                ]
                .into_iter()
                .filter_map(|(kind, d)| {
                    d.map(|d| {
                        let info = registry::lookup(kind, d.driver);
                        json!({
                            "role": kind.role(),
                            "kind": kind.as_str(),
                            "driver": d.driver.as_str(),
                            "connection": connection(d),
                            "served": info.map(|i| i.served),
                            "summary": info.map(|i| i.summary),
                        })
                    })
                })
                .collect();
                let v = json!({
                    "file": name,
                    "ok": true,
                    "errors": [],
                    "warnings": warnings.iter().map(|w| json!({ "key": w.key, "message": w.message })).collect::<Vec<_>>(),
                    "devices": devices,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                for w in &warnings {
                    println!("warning: {name}: {w}");
                }
                println!("{name}: ok ({} warnings)", warnings.len());
            }
            Ok(())
        }
        Err(errors) => {
            let n = errors.errors().len();
            if args.json {
                let v = json!({
                    "file": name,
                    "ok": false,
                    "errors": errors.errors().iter().map(|e| json!({
                        "key": e.key,
                        "kind": format!("{:?}", e.kind),
                        "message": e.message,
                    })).collect::<Vec<_>>(),
                    "warnings": [],
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                for e in errors.errors() {
                    println!("error: {e}");
                }
            }
            anyhow::bail!("{name}: {n} problem(s); fix them and run check-config again")
        }
    }
}
