//! `allphotons stage --port P --dialect apt|zaber home|move X [Y]|where`: manual control of a
//! 2-axis stage (a Thorlabs APT controller or a Zaber ASCII device) on any serial port, a real
//! one or an emulator's pty.
//!
//! Axes are x (first) and y (second): APT bays 0x21, 0x22 of a rack controller, channel 1
//! each, or one standalone unit at 0x50 with `--axes 1` (docs/protocols.md B.3); Zaber device 1,
//! axes 1 and 2. Soft limits (`--min-mm`, `--max-mm`) are checked before any move is sent;
//! `home` and `move` wait for the controller's move-complete (APT: MOT_MOVE_HOMED /
//! MOT_MOVE_COMPLETED; Zaber: polling until IDLE) for at most `--timeout-s`.

use std::time::Duration;

use allphotons_drivers::codec::apt::{self, Scale};
use allphotons_drivers::codec::RetryPolicy;
use allphotons_drivers::device::apt::{AptAxis, AptStage};
use allphotons_drivers::device::zaber::{ZaberAxis, ZaberStage};
use allphotons_drivers::device::{check_targets, SoftLimits, Stage, TargetRefused};
use allphotons_drivers::transport::serial::SerialPortLink;
use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;

/// The stage's protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Dialect {
    /// Thorlabs APT binary protocol (FTDI serial).
    Apt,
    /// Zaber ASCII.
    Zaber,
}

/// Arguments of `stage`.
#[derive(Debug, Args)]
pub struct StageArgs {
    /// Serial port of the stage controller.
    #[arg(long, global = true, default_value = "")]
    pub port: String,
    /// The controller's protocol (required: nothing is sent before it is known).
    #[arg(long, global = true, value_enum)]
    pub dialect: Option<Dialect>,
    /// Axes on the port (1 or 2).
    #[arg(long, global = true, default_value_t = 2)]
    pub axes: usize,
    /// Encoder counts (APT) or microsteps (Zaber) per mm [default: 34554.96 for APT (KDC101 +
    /// Z8), 20997.375 for Zaber].
    #[arg(long, global = true)]
    pub counts_per_mm: Option<f64>,
    /// Soft limit, lower end, mm (every axis).
    #[arg(
        long,
        global = true,
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub min_mm: f64,
    /// Soft limit, upper end, mm (every axis).
    #[arg(
        long,
        global = true,
        default_value_t = 50.0,
        allow_negative_numbers = true
    )]
    pub max_mm: f64,
    /// Longest wait for homing or a move to complete, s.
    #[arg(long, global = true, default_value_t = 30.0)]
    pub timeout_s: f64,
    /// Print JSON.
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub action: StageAction,
}

/// What `stage` does.
#[derive(Debug, Subcommand)]
pub enum StageAction {
    /// Home every axis and wait until each reports homed.
    Home,
    /// Move x (and y) to absolute positions in mm and wait for move-complete.
    Move {
        /// Target of the first axis, mm.
        #[arg(allow_negative_numbers = true)]
        x_mm: f64,
        /// Target of the second axis, mm.
        #[arg(allow_negative_numbers = true)]
        y_mm: Option<f64>,
    },
    /// Print the position of every axis, mm.
    Where,
}

fn open(a: &StageArgs, dialect: Dialect) -> anyhow::Result<Box<dyn Stage>> {
    if a.port.is_empty() {
        bail!("--port is required: the serial port of the stage (see `allphotons devices`)");
    }
    if !(1..=2).contains(&a.axes) {
        bail!("--axes {}: a stage here has 1 or 2 axes", a.axes);
    }
    if !(a.min_mm.is_finite() && a.max_mm.is_finite() && a.min_mm < a.max_mm) {
        bail!(
            "--min-mm {} --max-mm {}: the soft limits must be finite with min < max",
            a.min_mm,
            a.max_mm
        );
    }
    let limits = SoftLimits {
        min_mm: a.min_mm,
        max_mm: a.max_mm,
    };
    let policy = RetryPolicy {
        timeout: Duration::from_millis(300),
        attempts: 3,
    };
    let port = a.port.as_str();
    Ok(match dialect {
        Dialect::Apt => {
            let cpm = a.counts_per_mm.unwrap_or(34_554.96);
            // Checked before the port is opened (AptStage::connect checks it again).
            Scale::kdc101(cpm)
                .check()
                .with_context(|| format!("--counts-per-mm {cpm}: not a plausible scale"))?;
            let link = SerialPortLink::open_apt(port)
                .with_context(|| format!("cannot open the APT stage's port {port}"))?;
            let axes = (0..a.axes)
                .map(|i| AptAxis {
                    // B.3 [C2]: standalone unit 0x50; rack bays 0x20 + bay number.
                    dest: if a.axes == 1 {
                        apt::USB_UNIT
                    } else {
                        0x21 + i as u8
                    },
                    channel: 1,
                    scale: Scale::kdc101(cpm),
                    limits,
                })
                .collect();
            Box::new(
                AptStage::connect(Box::new(link), axes, policy)
                    .with_context(|| format!("no APT controller answering on {port}"))?,
            )
        }
        Dialect::Zaber => {
            let cpm = a.counts_per_mm.unwrap_or(20_997.375);
            let axes: Vec<ZaberAxis> = (1..=a.axes as u8)
                .map(|axis| ZaberAxis {
                    device: 1,
                    axis,
                    counts_per_mm: cpm,
                    limits,
                })
                .collect();
            // Checked before the port is opened (ZaberStage::connect checks it again).
            for ax in &axes {
                ax.check()
                    .with_context(|| format!("--counts-per-mm {cpm}: not a plausible scale"))?;
            }
            let link = SerialPortLink::open_zaber(port)
                .with_context(|| format!("cannot open the Zaber stage's port {port}"))?;
            Box::new(
                ZaberStage::connect(Box::new(link), axes, policy)
                    .with_context(|| format!("no Zaber device answering on {port}"))?,
            )
        }
    })
}

const NAMES: [&str; 2] = ["x", "y"];

/// Runs `stage`.
pub fn run(a: StageArgs) -> anyhow::Result<()> {
    if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
        bail!(
            "--timeout-s {}: must be a positive number of seconds",
            a.timeout_s
        );
    }
    let timeout = Duration::from_secs_f64(a.timeout_s);
    let Some(d) = a.dialect else {
        bail!("--dialect is required: apt (Thorlabs) or zaber (Zaber ASCII)");
    };
    let mut st = open(&a, d)?;
    let port = a.port.as_str();
    let dialect = format!("{d:?}").to_lowercase();
    let ctx = |axis: usize, what: &str| {
        format!("{dialect} stage on {port}, axis {}: {what}", NAMES[axis])
    };
    let action = match a.action {
        StageAction::Home => {
            for axis in 0..st.axes() {
                st.home(axis, timeout)
                    .with_context(|| ctx(axis, "homing"))?;
            }
            "homed"
        }
        StageAction::Move { x_mm, y_mm } => {
            let targets: Vec<(usize, f64)> = [Some(x_mm), y_mm]
                .into_iter()
                .enumerate()
                .filter_map(|(i, t)| t.map(|t| (i, t)))
                .collect();
            // Every target is checked before anything is sent (the one soft-limit check).
            let point: Vec<f64> = targets.iter().map(|&(_, t)| t).collect();
            check_targets(&*st, [&point[..]]).map_err(|e| match e {
                TargetRefused::NoSuchAxis { axes, .. } => anyhow::anyhow!(
                    "stage on {port} has {axes} axis/axes: no y target; refused before sending"
                ),
                TargetRefused::Outside {
                    coords,
                    axis,
                    limits,
                    ..
                } => anyhow::Error::new(
                    limits
                        .check(axis, coords[axis])
                        .expect_err("a refused target fails its axis's check"),
                )
                .context(ctx(axis, "refused before sending")),
                TargetRefused::Unreadable { axis, .. } => {
                    anyhow::anyhow!("{e}").context(ctx(axis, "reading the soft limits"))
                }
            })?;
            for &(axis, t) in &targets {
                st.move_absolute(axis, t)
                    .with_context(|| ctx(axis, "starting the move"))?;
            }
            // The drivers compare the position read back with the target (MissedTarget).
            for &(axis, _) in &targets {
                st.wait_move_complete(axis, timeout)
                    .with_context(|| ctx(axis, "waiting for move-complete"))?;
            }
            "moved"
        }
        StageAction::Where => "at",
    };
    let mut pos = Vec::new();
    for axis in 0..st.axes() {
        let p = st
            .position(axis)
            .with_context(|| ctx(axis, "reading the position"))?;
        if !p.is_finite() {
            bail!(
                "{}",
                ctx(
                    axis,
                    &format!("the position reads {p} mm; check --counts-per-mm")
                )
            );
        }
        pos.push(p);
    }
    if a.json {
        let v = json!({
            "port": port,
            "dialect": dialect,
            "action": action,
            "position_mm": pos,
        });
        println!("{}", serde_json::to_string(&v)?);
    } else {
        let p: Vec<String> = pos
            .iter()
            .zip(NAMES)
            .map(|(p, n)| format!("{n} = {p:.4} mm"))
            .collect();
        println!("{port}: {action} {}", p.join(", "));
    }
    Ok(())
}
