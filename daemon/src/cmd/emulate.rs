//! `allphotons emulate nkt|apt|zaber [--faults SPEC]`: serves an emulated device on a new
//! pseudo-terminal until SIGTERM or SIGINT, so a test rig (or any other program) can drive it
//! through a serial port.
//!
//! The first line on stdout is the pty's path (flushed at once). Further lines report the
//! device state as it changes: for `nkt`, `emission on` / `emission off` (with `(watchdog)`
//! when the watchdog switched it off); for the stages, `x = .. mm, y = .. mm` when a motion
//! ends; and `disconnected` after an injected disconnect (the device state runs on without a
//! link until the signal). A reader may close stdout after the first line: the emulator goes
//! on serving. On the signal the pty is closed and the exit code is 0.

use std::io::Write;
use std::time::Duration;

use allphotons_drivers::device::Interlock;
use allphotons_sim_devices::emu::apt::{AptConfig, AptEmulator};
use allphotons_sim_devices::emu::nkt::{NktConfig, SuperKEmulator};
use allphotons_sim_devices::emu::stage::{StageModel, StageModelConfig};
use allphotons_sim_devices::emu::zaber::{ZaberConfig, ZaberEmulator};
use allphotons_sim_devices::emu::{Emulator, Faults};
use allphotons_sim_devices::rig::{SimOptics, SourceConfig};
use anyhow::{bail, Context};
use clap::{Args, ValueEnum};

use super::stop_signal::StopSignal;

/// Which device to emulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Device {
    /// NKT SuperK EXTREME + SELECT RF driver (Interbus).
    Nkt,
    /// Thorlabs APT stage controller: one axis is a KDC101 at 0x50; more are a BBD rack at
    /// 0x11 (channel idents 1..) with bays 0x21.., and 0x50 answers as the first axis.
    Apt,
    /// Zaber ASCII stage.
    Zaber,
}

/// The interlock the emulated laser starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InterlockArg {
    /// Closed and reset.
    Ok,
    /// Closed, waiting for a reset.
    NeedsReset,
    /// Open (door switch).
    Open,
}

/// Arguments of `emulate`.
#[derive(Debug, Args)]
pub struct EmulateArgs {
    /// The device.
    #[arg(value_enum)]
    pub device: Device,
    /// Faults aimed at requests by number: KIND@N[,KIND@N...], KIND one of drop, corrupt,
    /// busy, nack, stall[:SECONDS] (default 2 s), disconnect; e.g. `drop@3,stall:1.5@7`.
    #[arg(long, default_value = "")]
    pub faults: String,
    /// Stage axes (apt, zaber).
    #[arg(long, default_value_t = 2)]
    pub axes: usize,
    /// Stage speed, mm/s (apt, zaber).
    #[arg(long, default_value_t = 10.0)]
    pub velocity_mm_s: f64,
    /// The laser's interlock at start (nkt).
    #[arg(long, value_enum, default_value_t = InterlockArg::Ok)]
    pub interlock: InterlockArg,
}

fn line(s: &str) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{s}")?;
    out.flush()
}

/// State lines are a courtesy: a reader that took the path and closed its end of stdout must
/// not end the emulator, so after the first failed write they are no longer printed.
#[derive(Debug)]
struct Report(bool);

impl Report {
    fn line(&mut self, s: &str) {
        if self.0 && line(s).is_err() {
            self.0 = false;
        }
    }
}

/// How often the state is looked at for changes to report.
const WATCH: Duration = Duration::from_millis(20);

/// Runs `emulate`.
pub fn run(a: EmulateArgs) -> anyhow::Result<()> {
    let faults =
        Faults::parse(&a.faults).map_err(|e| anyhow::anyhow!("--faults {:?}: {e}", a.faults))?;
    if !(1..=9).contains(&a.axes) {
        bail!("--axes {}: 1 to 9 axes", a.axes);
    }
    if !(a.velocity_mm_s.is_finite() && a.velocity_mm_s > 0.0) {
        bail!("--velocity-mm-s {}: must be > 0", a.velocity_mm_s);
    }
    let stop = StopSignal::install()?;
    let stage = StageModel::new(StageModelConfig {
        axes: a.axes,
        velocity_mm_s: a.velocity_mm_s,
        ..StageModelConfig::default()
    });
    let optics = SimOptics::new(SourceConfig::default());
    optics.set_interlock(match a.interlock {
        InterlockArg::Ok => Interlock::Ok,
        InterlockArg::NeedsReset => Interlock::NeedsReset,
        InterlockArg::Open => Interlock::Open {
            reason: "door switch open".into(),
        },
    });
    let emu = match a.device {
        Device::Nkt => Emulator::spawn(SuperKEmulator::new(
            NktConfig::default(),
            optics.clone(),
            faults.clone(),
        )),
        Device::Apt => Emulator::spawn(AptEmulator::new(
            AptConfig::default(),
            stage.clone(),
            faults.clone(),
        )),
        Device::Zaber => Emulator::spawn(ZaberEmulator::new(
            ZaberConfig::default(),
            stage.clone(),
            faults.clone(),
        )),
    }
    .context("cannot start the emulator on a new pseudo-terminal")?;
    line(emu.path()).context("cannot print the pty path on stdout")?;
    let mut report = Report(true);
    let mut emission = false;
    let mut trips = 0;
    let mut moving = false;
    let mut reported_disconnect = false;
    while stop.received().is_none() {
        std::thread::sleep(WATCH);
        match a.device {
            Device::Nkt => {
                let s = optics.snapshot();
                if s.emission != emission {
                    let why = if s.watchdog_trips > trips {
                        " (watchdog)"
                    } else {
                        ""
                    };
                    report.line(&format!(
                        "emission {}{why}",
                        if s.emission { "on" } else { "off" }
                    ));
                    emission = s.emission;
                }
                trips = s.watchdog_trips;
            }
            Device::Apt | Device::Zaber => {
                let now = emu.now();
                let any = (0..a.axes).any(|i| stage.moving(i, now).ok().flatten().is_some());
                if moving && !any {
                    let pos: Vec<String> = (0..a.axes)
                        .map(|i| {
                            let p = stage.position_mm(i, now).unwrap_or(f64::NAN);
                            format!(
                                "{} = {p:.4} mm",
                                ["x", "y"].get(i).copied().unwrap_or("axis")
                            )
                        })
                        .collect();
                    report.line(&pos.join(", "));
                }
                moving = any;
            }
        }
        if emu.disconnected() && !reported_disconnect {
            report.line("disconnected");
            reported_disconnect = true;
        }
    }
    emu.stop();
    Ok(())
}
