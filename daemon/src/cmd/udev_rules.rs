//! `allphotons udev-rules`: udev rules for every USB, HID and USB-serial device in the device
//! registry (`allphotons_config::registry`), so the daemon runs without root: each rule gives
//! the device node to a group (`--group`, default `plugdev`) with mode 0660 and a stable name,
//! `/dev/allphotons-<driver>-<serial>` (the device's USB serial number, so two cameras or two
//! stages keep their names whichever port they are plugged into; an id two drivers share is
//! named by its vendor id instead of a driver). Prints to stdout; opens nothing.
//!
//! Which subsystem a rule matches follows the transport: a USB device's node is in `usb`
//! (libusb opens `/dev/bus/usb/...`), a HID device's in `hidraw`, a USB-serial bridge's in
//! `tty` (`/dev/ttyUSB*`). A driver the registry knows no USB id for (a serial device behind an
//! unknown bridge) gets a comment saying how to write its rule by hand. Install with the
//! README's three commands (copy into `/etc/udev/rules.d/`, reload, trigger).

use allphotons_config::registry::{self, DriverInfo, Transport, UsbId};
use clap::Args;

/// Arguments of `udev-rules`.
#[derive(Debug, Args)]
pub struct UdevRulesArgs {
    /// The group given the device nodes (the operator's account must be in it).
    #[arg(long, default_value = "plugdev")]
    pub group: String,
}

/// The udev subsystem a driver's device node appears in.
fn subsystem(transport: Transport) -> Option<&'static str> {
    match transport {
        // A vendor library (Opal Kelly FrontPanel for the PF32) opens the USB device itself.
        Transport::Usb | Transport::VendorLibrary => Some("usb"),
        Transport::Hid => Some("hidraw"),
        Transport::Serial | Transport::SerialOrLaserBus => Some("tty"),
        // A replayed file is no device node.
        Transport::Sim | Transport::File => None,
    }
}

/// One rule line for `id` of `driver`.
fn rule(driver: &DriverInfo, id: &UsbId, subsystem: &str, group: &str) -> String {
    let mut matches = vec![
        format!("SUBSYSTEM==\"{subsystem}\""),
        format!("ATTRS{{idVendor}}==\"{:04x}\"", id.vid),
    ];
    if let Some(pid) = id.pid {
        matches.push(format!("ATTRS{{idProduct}}==\"{pid:04x}\""));
    }
    // A usb_device node is the device itself; its interfaces (which have no idVendor) are not.
    if subsystem == "usb" {
        matches.push("ENV{DEVTYPE}==\"usb_device\"".to_owned());
    }
    // An id two drivers share (FTDI's vendor-wide one, for both stage protocols) is named by
    // its vendor id: the rule cannot tell which driver's device it is.
    let shared = registry::DRIVERS
        .iter()
        .filter(|d| d.usb_ids.iter().any(|i| (i.vid, i.pid) == (id.vid, id.pid)))
        .count()
        > 1;
    let name = if shared {
        format!("{:04x}", id.vid)
    } else {
        driver.name.as_str().to_owned()
    };
    format!(
        "{}, GROUP=\"{group}\", MODE=\"0660\", SYMLINK+=\"allphotons-{name}-%s{{serial}}\"",
        matches.join(", ")
    )
}

/// The whole rules file.
pub fn rules(group: &str) -> anyhow::Result<String> {
    anyhow::ensure!(
        !group.is_empty()
            && group
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
        "--group {group:?}: a group name is letters, digits, - and _ only"
    );
    let mut out = String::from(
        "# udev rules for allphotons devices, from `allphotons udev-rules` (the device registry).\n\
         # Install: copy to /etc/udev/rules.d/70-allphotons.rules, then\n\
         #   udevadm control --reload && udevadm trigger\n\
         # and put the operator's account in the group named below.\n",
    );
    let mut written: Vec<(String, &str)> = Vec::new();
    for d in registry::DRIVERS {
        let Some(subsystem) = subsystem(d.transport) else {
            continue;
        };
        out.push_str(&format!(
            "\n# {} {} ({}): {}\n",
            d.kind.as_str(),
            d.name,
            d.transport.as_str(),
            d.summary
        ));
        if d.usb_ids.is_empty() {
            out.push_str(&format!(
                "# no USB id is registered for it: find its bridge's with `udevadm info -a -n \
                 /dev/ttyUSB0` and add a {subsystem} rule matching ATTRS{{idVendor}}, \
                 ATTRS{{idProduct}} and ATTRS{{serial}}\n"
            ));
        }
        for id in d.usb_ids {
            let line = rule(d, id, subsystem, group);
            // Two drivers sharing an id (FTDI's vendor-wide one) share one rule.
            let key = format!("{subsystem} {:04x}:{:?}", id.vid, id.pid);
            if let Some((_, by)) = written.iter().find(|(k, _)| *k == key) {
                out.push_str(&format!(
                    "# {} ({}): the rule above, for {by}\n",
                    line_id(id),
                    id.note
                ));
                continue;
            }
            out.push_str(&format!("# {} ({})\n{line}\n", line_id(id), id.note));
            written.push((key, d.name.as_str()));
        }
    }
    Ok(out)
}

fn line_id(id: &UsbId) -> String {
    match id.pid {
        Some(p) => format!("{:04x}:{p:04x}", id.vid),
        None => format!("{:04x}:any product", id.vid),
    }
}

/// Runs `udev-rules`.
pub fn run(a: UdevRulesArgs) -> anyhow::Result<()> {
    print!("{}", rules(&a.group)?);
    Ok(())
}
