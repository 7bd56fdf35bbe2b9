//! `allphotons devices`: candidate serial ports, USB and HID devices with VID:PID and the driver
//! that would claim each (looked up in the device registry, `allphotons_config::registry`).
//! Lists only; opens nothing. A transport that cannot be listed (no USB access in a container,
//! say) is reported, not fatal. `--drivers` prints the registry itself: every driver rig.toml
//! can name, its kind, transport, USB/HID ids and whether the service drives it yet.

use allphotons_config::registry::{self, DriverInfo};
use allphotons_drivers::transport::{self, Candidate};
use clap::Args;
use serde_json::json;

/// Arguments of `devices`.
#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Print the device registry (every driver rig.toml can name) instead of scanning.
    #[arg(long)]
    pub drivers: bool,
}

/// The driver that would claim a candidate, from the registry.
fn claimed_by(c: &Candidate) -> Option<String> {
    c.usb_id
        .and_then(|(v, p)| registry::describe_usb_claim(v, p))
}

fn ids(d: &DriverInfo) -> Vec<String> {
    d.usb_ids
        .iter()
        .map(|id| match id.pid {
            Some(p) => format!("{:04x}:{p:04x}", id.vid),
            None => format!("{:04x}:*", id.vid),
        })
        .collect()
}

/// The registry as `devices --drivers` prints it.
fn print_drivers(json: bool) -> anyhow::Result<()> {
    if json {
        let drivers: Vec<_> = registry::DRIVERS
            .iter()
            .map(|d| {
                json!({
                    "name": d.name.as_str(),
                    "kind": d.kind.as_str(),
                    "role": d.kind.role(),
                    "transport": d.transport.as_str(),
                    "keys": d.transport.keys(),
                    "usb_ids": ids(d),
                    "served": d.served,
                    "summary": d.summary,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({ "drivers": drivers }))?
        );
        return Ok(());
    }
    for d in registry::DRIVERS {
        let ids = ids(d);
        let ids = if ids.is_empty() {
            String::new()
        } else {
            format!(" [{}]", ids.join(", "))
        };
        println!(
            "{:6} {:14} {:20}{} {}{}",
            d.kind.role(),
            d.name.as_str(),
            d.transport.as_str(),
            ids,
            d.summary,
            if d.served { "" } else { " (not served yet)" }
        );
    }
    Ok(())
}

fn listed(
    name: &str,
    r: allphotons_drivers::Result<Vec<Candidate>>,
    found: &mut Vec<Candidate>,
    problems: &mut Vec<String>,
) {
    match r {
        Ok(mut v) => found.append(&mut v),
        Err(e) => problems.push(format!("{name}: {e}")),
    }
}

/// Runs `devices`.
pub fn run(a: DevicesArgs) -> anyhow::Result<()> {
    if a.drivers {
        return print_drivers(a.json);
    }
    let (mut found, mut problems) = (Vec::new(), Vec::new());
    listed(
        "serial",
        transport::serial::list(),
        &mut found,
        &mut problems,
    );
    listed("usb", transport::usb::list(), &mut found, &mut problems);
    listed("hid", transport::hid::list(), &mut found, &mut problems);
    if a.json {
        let devices: Vec<_> = found
            .iter()
            .map(|c| {
                json!({
                    "transport": c.transport,
                    "location": c.location,
                    "usb_id": c.usb_id.map(|(v, p)| format!("{v:04x}:{p:04x}")),
                    "driver": claimed_by(c),
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"devices": devices, "problems": problems}))?
        );
        return Ok(());
    }
    if found.is_empty() {
        println!("no devices found");
    }
    for c in &found {
        let id = c
            .usb_id
            .map(|(v, p)| format!(" {v:04x}:{p:04x}"))
            .unwrap_or_default();
        println!(
            "{:6} {}{} -> {}",
            c.transport,
            c.location,
            id,
            claimed_by(c).as_deref().unwrap_or("no driver claims it")
        );
    }
    for p in &problems {
        println!("not listed: {p}");
    }
    Ok(())
}
