//! `allphotons laser` and `allphotons aotf`: manual control of an NKT SuperK (and its SELECT
//! AOTF) on any serial port, a real one or an emulator's pty, for operators and bench tests.
//!
//! Every command connects through the real driver, which arms the laser's watchdog first, and
//! leaves emission off: the driver switches emission (and RF) off when it lets go of the port.
//! `laser on --for S` holds emission only while it runs, at most S seconds, reading the status
//! every 250 ms (which also feeds the watchdog); SIGINT/SIGTERM or a lost link end it early
//! with emission off (a lost link: as far as the link allows, the armed watchdog does the
//! rest). Output is a line of text, or with `--json` one object.

use std::thread;
use std::time::{Duration, Instant};

use allphotons_drivers::device::superk::{SuperK, SuperKConfig};
use allphotons_drivers::device::{Aotf, Laser, LaserStatus};
use allphotons_drivers::transport::serial::SerialPortLink;
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use serde_json::{json, Value};

use super::stop_signal::StopSignal;

/// Port settings shared by `laser` and `aotf`.
#[derive(Debug, Args)]
pub struct PortArgs {
    /// Serial port of the laser's Interbus (e.g. /dev/ttyUSB0, or the path `allphotons emulate
    /// nkt` prints).
    #[arg(long, global = true, required = false, default_value = "")]
    pub port: String,
    /// Laser watchdog interval armed on connect, s (1-255): emission goes off after this long
    /// without traffic.
    #[arg(long, global = true, default_value_t = 3)]
    pub watchdog_s: u8,
    /// Print JSON.
    #[arg(long, global = true)]
    pub json: bool,
}

/// Arguments of `laser`.
#[derive(Debug, Args)]
pub struct LaserArgs {
    #[command(flatten)]
    pub port: PortArgs,
    #[command(subcommand)]
    pub action: LaserAction,
}

/// What `laser` does.
#[derive(Debug, Subcommand)]
pub enum LaserAction {
    /// Emission, interlock, power setpoint, watchdog and raw status bits.
    Status,
    /// Switch emission on for at most `--for` seconds, then off (Ctrl-C ends it early).
    On {
        /// How long to hold emission, s.
        #[arg(long = "for", value_name = "SECONDS")]
        seconds: f64,
    },
    /// Switch emission off.
    Off,
    /// Set the power setpoint, percent (0-100).
    Power {
        /// Percent of full power.
        percent: f64,
    },
}

/// Arguments of `aotf`.
#[derive(Debug, Args)]
pub struct AotfArgs {
    #[command(flatten)]
    pub port: PortArgs,
    #[command(subcommand)]
    pub action: AotfAction,
}

/// What `aotf` does.
#[derive(Debug, Subcommand)]
pub enum AotfAction {
    /// Set one channel's wavelength and amplitude (the registers keep them; RF stays off).
    Set {
        /// Channel, 0-7.
        #[arg(long)]
        channel: usize,
        /// Wavelength, nm (within the connected crystal's range).
        #[arg(long)]
        wavelength_nm: f64,
        /// Amplitude, percent (0 switches the channel off).
        #[arg(long)]
        amplitude: f64,
    },
}

/// Opens `port` and connects the SuperK driver (arming the watchdog).
fn connect(p: &PortArgs) -> anyhow::Result<SuperK> {
    if p.port.is_empty() {
        bail!("--port is required: the serial port of the laser (see `allphotons devices`)");
    }
    let link = SerialPortLink::open_nkt(&p.port)
        .with_context(|| format!("cannot open the laser's port {}", p.port))?;
    let cfg = SuperKConfig {
        watchdog_s: p.watchdog_s,
        ..SuperKConfig::default()
    };
    SuperK::connect(Box::new(link), cfg).map_err(|e| {
        anyhow::anyhow!(
            "{}",
            allphotons_engine::rig::superk_connect_failure(&p.port, &e)
        )
    })
}

fn status_json(port: &str, sk: &mut SuperK, st: &LaserStatus) -> anyhow::Result<Value> {
    let power = sk
        .power()
        .with_context(|| format!("SuperK on {port}: reading the power"))?;
    let watchdog = sk
        .watchdog()
        .with_context(|| format!("SuperK on {port}: reading the watchdog"))?;
    Ok(json!({
        "port": port,
        "device": allphotons_drivers::device::Instrument::describe(sk),
        "emission": st.emission,
        "interlock": st.interlock.describe(),
        "error": st.error,
        "status_bits": st.raw,
        "power_percent": power,
        "watchdog_s": watchdog.as_secs(),
        "crystal_nm": sk.crystal_range_nm().map(|(lo, hi)| [lo, hi]),
    }))
}

fn print(json_out: bool, v: &Value, text: String) -> anyhow::Result<()> {
    if json_out {
        println!("{}", serde_json::to_string(v)?);
    } else {
        println!("{text}");
    }
    Ok(())
}

/// How often `laser on` reads the status (>= 4 polls/s, docs/protocols.md F.6).
const POLL: Duration = Duration::from_millis(250);

/// Runs `laser`.
pub fn run_laser(a: LaserArgs) -> anyhow::Result<()> {
    let p = &a.port;
    let port = p.port.as_str();
    if let LaserAction::On { seconds } = a.action {
        if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
            bail!("laser on --for {seconds}: must be 0 < s <= 86400 seconds");
        }
    }
    // Installed before connecting, so Ctrl-C at any point leaves through the emission-off path.
    let stop = StopSignal::install()?;
    let mut sk = connect(p)?;
    let ctx = |what: &str| format!("SuperK on {port}: {what}");
    match a.action {
        LaserAction::Status => {
            let st = sk.status().with_context(|| ctx("reading the status"))?;
            let v = status_json(port, &mut sk, &st)?;
            let text = format!(
                "{port}: emission {}, interlock {}, power {} %, watchdog {} s",
                if st.emission { "ON" } else { "off" },
                v["interlock"].as_str().unwrap_or("?"),
                v["power_percent"],
                v["watchdog_s"]
            );
            print(p.json, &v, text)
        }
        LaserAction::Off => {
            sk.set_emission(false)
                .with_context(|| ctx("switching emission off"))?;
            let st = sk.status().with_context(|| ctx("reading the status"))?;
            let v = json!({"port": port, "emission": st.emission});
            print(p.json, &v, format!("{port}: emission off"))
        }
        LaserAction::Power { percent } => {
            sk.set_power(percent)
                .with_context(|| ctx("setting the power"))?;
            let back = sk.power().with_context(|| ctx("reading the power back"))?;
            let v = json!({"port": port, "power_percent": back});
            print(p.json, &v, format!("{port}: power setpoint {back} %"))
        }
        LaserAction::On { seconds } => {
            sk.set_emission(true)
                .with_context(|| ctx("switching emission on"))?;
            let started = Instant::now();
            let limit = Duration::from_secs_f64(seconds);
            let mut fault = None;
            let mut interrupted = None;
            while started.elapsed() < limit {
                if let Some(sig) = stop.received() {
                    interrupted = Some(sig);
                    break;
                }
                thread::sleep(POLL.min(limit.saturating_sub(started.elapsed())));
                match sk.status() {
                    // The laser itself switched off (interlock, its watchdog): stop holding.
                    Ok(st) if !st.emission => {
                        fault = Some(anyhow::anyhow!(
                            "the laser on {port} switched emission off by itself after {:.2} s (interlock {})",
                            started.elapsed().as_secs_f64(),
                            st.interlock.describe()
                        ));
                        break;
                    }
                    Ok(_) => {}
                    Err(e) => {
                        // The driver has already sent emission off as far as the link allows.
                        fault = Some(anyhow::Error::new(e).context(format!(
                            "lost the laser on {port} after {:.2} s with emission on; emission off was sent and the {} s watchdog switches it off",
                            started.elapsed().as_secs_f64(),
                            p.watchdog_s
                        )));
                        break;
                    }
                }
            }
            let held = started.elapsed().as_secs_f64();
            if let Some(e) = fault {
                return Err(e);
            }
            sk.set_emission(false)
                .with_context(|| ctx("switching emission off"))?;
            let st = sk.status().with_context(|| ctx("reading the status"))?;
            let v = json!({
                "port": port,
                "requested_s": seconds,
                "held_s": held,
                "interrupted": interrupted,
                "emission": st.emission,
            });
            let text = format!(
                "{port}: emission was on for {held:.2} s{}; now {}",
                interrupted
                    .map(|s| format!(" (ended early by {s})"))
                    .unwrap_or_default(),
                if st.emission { "ON" } else { "off" }
            );
            print(p.json, &v, text)
        }
    }
}

/// Runs `aotf`.
pub fn run_aotf(a: AotfArgs) -> anyhow::Result<()> {
    let p = &a.port;
    let port = p.port.as_str();
    let mut sk = connect(p)?;
    match a.action {
        AotfAction::Set {
            channel,
            wavelength_nm,
            amplitude,
        } => {
            let ctx = |what: &str| format!("SELECT AOTF on {port}, channel {channel}: {what}");
            sk.set_wavelength(channel, wavelength_nm)
                .with_context(|| ctx("setting the wavelength"))?;
            sk.set_amplitude(channel, amplitude)
                .with_context(|| ctx("setting the amplitude"))?;
            let v = json!({
                "port": port,
                "channel": channel,
                "wavelength_nm": wavelength_nm,
                "amplitude_percent": amplitude,
                "crystal_nm": sk.crystal_range_nm().map(|(lo, hi)| [lo, hi]),
            });
            print(
                p.json,
                &v,
                format!(
                    "{port}: AOTF channel {channel} at {wavelength_nm} nm, amplitude {amplitude} %"
                ),
            )
        }
    }
}
