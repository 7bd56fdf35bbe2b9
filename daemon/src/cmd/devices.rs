//! `allphotons devices`: candidate serial ports, USB and HID devices with VID:PID and the driver
//! that would claim each. Lists only; opens nothing. A transport that cannot be listed (no USB
//! access in a container, say) is reported, not fatal.

use allphotons_drivers::transport::{self, Candidate};
use clap::Args;
use serde_json::json;

/// Arguments of `devices`.
#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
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
                    "driver": c.driver,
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
            c.driver.unwrap_or("no driver claims it")
        );
    }
    for p in &problems {
        println!("not listed: {p}");
    }
    Ok(())
}
