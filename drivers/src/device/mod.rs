//! Object-safe device traits and the drivers implementing them over the links.
//!
//! Every call is blocking and bounded by an explicit timeout (a [`RetryPolicy`] or a
//! `Duration` argument); the daemon runs each device on its own thread.
//!
//! [`RetryPolicy`]: crate::codec::RetryPolicy

pub mod apt;
pub mod lmm5;
#[cfg(feature = "pf32")]
pub mod pf32;
pub mod source;
pub mod spad;
pub mod superk;
pub mod zaber;

use std::fmt::Debug;
use std::time::Duration;

use crate::codec::spad::{Frame, FrameBatch, FrameFormat, Mode, RowMask};
use crate::error::{Error, Result};

/// Any connected device; capabilities are reached through the accessors, which return `None`
/// for what the device cannot do.
pub trait Instrument: Send + Debug {
    /// A one-line description (model, address) for logs.
    fn describe(&self) -> String;
    /// The laser, if this device is one.
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        None
    }
    /// The AOTF, if this device has one.
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        None
    }
    /// The stage, if this device is one.
    fn as_stage(&mut self) -> Option<&mut dyn Stage> {
        None
    }
    /// The SPAD camera, if this device is one.
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        None
    }
}

/// Interlock state in device-neutral terms.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Interlock {
    /// Closed and reset: emission may be switched on.
    Ok,
    /// Closed but waiting for an operator reset.
    NeedsReset,
    /// Open; the text says where.
    Open {
        /// The laser's reason.
        reason: String,
    },
}

impl Interlock {
    /// The interlock in words: `ok`, `needs reset`, or `open: <reason>` (the SuperK driver's
    /// reason already starts with `open`, and is not prefixed twice).
    pub fn describe(&self) -> String {
        match self {
            Self::Ok => "ok".to_owned(),
            Self::NeedsReset => "needs reset".to_owned(),
            Self::Open { reason } if reason.starts_with("open") => reason.clone(),
            Self::Open { reason } => format!("open: {reason}"),
        }
    }
}

/// A laser status snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserStatus {
    /// Emission as the laser reports it (the ground truth, not the last command; F [I]).
    pub emission: bool,
    /// Interlock state.
    pub interlock: Interlock,
    /// The device's error flag.
    pub error: bool,
    /// Raw status bits for logs.
    pub raw: u32,
}

/// A pulsed laser with emission control, interlock and watchdog.
pub trait Laser: Send {
    /// Switches emission on (refused with `Error::Interlock` unless the interlock is OK) or off.
    fn set_emission(&mut self, on: bool) -> Result<()>;
    /// Sets the power setpoint in percent (0-100); out-of-range requests change nothing.
    fn set_power(&mut self, percent: f64) -> Result<()>;
    /// The power setpoint in percent.
    fn power(&mut self) -> Result<f64>;
    /// The interlock state.
    fn interlock(&mut self) -> Result<Interlock>;
    /// Resets a closed interlock: an explicit operator action, never automatic (F [I]).
    fn reset_interlock(&mut self) -> Result<()>;
    /// Arms the laser's communication watchdog; traffic must arrive within `interval`.
    fn set_watchdog(&mut self, interval: Duration) -> Result<()>;
    /// The watchdog interval (zero = disabled).
    fn watchdog(&mut self) -> Result<Duration>;
    /// Reads the status; calling it regularly also keeps the watchdog fed.
    fn status(&mut self) -> Result<LaserStatus>;
}

/// An acousto-optic tunable filter: wavelength and amplitude per channel, RF on/off.
pub trait Aotf: Send {
    /// Number of channels.
    fn channels(&self) -> usize;
    /// Sets a channel's wavelength in nm.
    fn set_wavelength(&mut self, channel: usize, nm: f64) -> Result<()>;
    /// Sets a channel's amplitude in percent (0 switches the channel off).
    fn set_amplitude(&mut self, channel: usize, percent: f64) -> Result<()>;
    /// Switches RF (or the combiner's shutter) on or off.
    fn set_rf(&mut self, on: bool) -> Result<()>;
    /// Whether its link is up (`Disconnected` when it is gone): an AOTF on a link of its own
    /// asks the device something harmless; one on the laser's link reports that link. No
    /// default, so a wrapper cannot forget to pass the question on.
    fn check_link(&mut self) -> Result<()>;
}

/// Soft travel limits of one axis, in mm, checked before any move is sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoftLimits {
    /// Lowest allowed position.
    pub min_mm: f64,
    /// Highest allowed position.
    pub max_mm: f64,
}

impl SoftLimits {
    /// `Ok` if `mm` lies within the limits, else `OutOfRange` naming the axis.
    pub fn check(&self, axis: usize, mm: f64) -> Result<()> {
        if mm.is_finite() && mm >= self.min_mm && mm <= self.max_mm {
            Ok(())
        } else {
            Err(Error::out_of_range(
                format!("stage axis {axis} target (mm)"),
                mm,
                self.min_mm,
                self.max_mm,
            ))
        }
    }
}

/// The least position tolerance of a completed move, mm (5 um).
///
/// A DC servo (KDC101 + Z8) reports move-complete once the axis is inside its settle window,
/// not on the exact count, and reads back with servo dither at rest; a few micrometres are far
/// below anything a scan resolves (its points are millimetres apart) and far above that
/// settling [I]. A stage that stopped at a limit switch, an obstruction or the wrong end of a
/// wrong scale misses by much more.
pub const MIN_POSITION_TOLERANCE_MM: f64 = 0.005;

/// How far from its target a completed move may end, mm, for a stage with `counts_per_mm`:
/// two counts (half a count from rounding the target to a whole count, one count of encoder
/// quantisation or microstep read-back, half a count of margin), never less than
/// [`MIN_POSITION_TOLERANCE_MM`].
pub fn position_tolerance_mm(counts_per_mm: f64) -> f64 {
    (2.0 / counts_per_mm).max(MIN_POSITION_TOLERANCE_MM)
}

/// `Ok(reached_mm)` if the position read back after move-complete lies within `tolerance_mm`
/// of the target, else [`Error::MissedTarget`] (a NaN position is always a miss).
pub fn check_reached(
    axis: usize,
    reached_mm: f64,
    target_mm: f64,
    tolerance_mm: f64,
) -> Result<f64> {
    if reached_mm.is_finite() && (reached_mm - target_mm).abs() <= tolerance_mm {
        Ok(reached_mm)
    } else {
        Err(Error::MissedTarget {
            axis,
            reached_mm,
            target_mm,
            tolerance_mm,
        })
    }
}

/// A multi-axis translation stage; positions in mm.
pub trait Stage: Send {
    /// Number of axes.
    fn axes(&self) -> usize;
    /// The soft limits of `axis`.
    fn limits(&self, axis: usize) -> Result<SoftLimits>;
    /// Homes `axis` and waits until it reports homed.
    fn home(&mut self, axis: usize, timeout: Duration) -> Result<()>;
    /// Starts a move to `mm` after checking the soft limits.
    fn move_absolute(&mut self, axis: usize, mm: f64) -> Result<()>;
    /// Starts a move by `mm` after checking the target against the soft limits.
    fn move_relative(&mut self, axis: usize, mm: f64) -> Result<()>;
    /// Waits until the last move of `axis` completes; returns the position reached. Drivers
    /// compare it with the last commanded target ([`check_reached`]) and return
    /// [`Error::MissedTarget`] when the axis stopped elsewhere.
    fn wait_move_complete(&mut self, axis: usize, timeout: Duration) -> Result<f64>;
    /// The current position of `axis`.
    fn position(&mut self, axis: usize) -> Result<f64>;
    /// Stops `axis` at once.
    fn stop(&mut self, axis: usize) -> Result<()>;
}

/// Why a set of stage targets was refused before anything moved ([`check_targets`]).
#[derive(Debug, thiserror::Error)]
pub enum TargetRefused {
    /// A point has a coordinate for an axis the stage does not have.
    #[error("{} has {} coordinate(s) but the stage has {axes} axis/axes", point_name(*point, coords), coords.len())]
    NoSuchAxis {
        /// Index of the point.
        point: usize,
        /// The point's coordinates, mm.
        coords: Vec<f64>,
        /// Axes the stage has.
        axes: usize,
    },
    /// A coordinate lies outside its axis's soft limits (or is not finite).
    #[error("{}: axis {axis} target {} mm is outside the stage's soft limits [{}, {}] mm", point_name(*point, coords), coords[*axis], limits.min_mm, limits.max_mm)]
    Outside {
        /// Index of the point.
        point: usize,
        /// The point's coordinates, mm.
        coords: Vec<f64>,
        /// The axis whose limit it breaks.
        axis: usize,
        /// That axis's limits.
        limits: SoftLimits,
    },
    /// The stage could not say what its limits are.
    #[error("stage axis {axis}: reading the soft limits: {source}")]
    Unreadable {
        /// The axis.
        axis: usize,
        /// What the driver said.
        source: Error,
    },
}

fn point_name(point: usize, coords: &[f64]) -> String {
    let c: Vec<String> = coords.iter().map(|c| c.to_string()).collect();
    format!("scan point {point} ({}) mm", c.join(", "))
}

/// The one soft-limit check, per axis and for any number of axes, that every caller (the
/// `stage` command, scans, the service) runs before it sends a move: each point's coordinate
/// `k` is a target for axis `k`, which must exist and hold it within its soft limits
/// ([`SoftLimits::check`]; NaN and infinities are outside). The first refusal is returned.
pub fn check_targets<'a, S: Stage + ?Sized>(
    stage: &S,
    points: impl IntoIterator<Item = &'a [f64]>,
) -> std::result::Result<(), TargetRefused> {
    let axes = stage.axes();
    let mut limits: Vec<Option<SoftLimits>> = vec![None; axes];
    for (point, coords) in points.into_iter().enumerate() {
        if coords.len() > axes {
            return Err(TargetRefused::NoSuchAxis {
                point,
                coords: coords.to_vec(),
                axes,
            });
        }
        for (axis, &mm) in coords.iter().enumerate() {
            let l = match limits[axis] {
                Some(l) => l,
                None => {
                    let l = stage
                        .limits(axis)
                        .map_err(|source| TargetRefused::Unreadable { axis, source })?;
                    limits[axis] = Some(l);
                    l
                }
            };
            if l.check(axis, mm).is_err() {
                return Err(TargetRefused::Outside {
                    point,
                    coords: coords.to_vec(),
                    axis,
                    limits: l,
                });
            }
        }
    }
    Ok(())
}

/// A 32 x 32 SPAD camera streaming frames.
pub trait SpadCamera: Send {
    /// Timing (TCSPC) or counting mode; only while not streaming.
    fn set_mode(&mut self, mode: Mode) -> Result<()>;
    /// Frame period; only while not streaming.
    fn set_exposure(&mut self, exposure: Duration) -> Result<()>;
    /// Enabled rows; only while not streaming.
    fn set_roi(&mut self, rows: RowMask) -> Result<()>;
    /// The layout frames arrive in.
    fn format(&self) -> FrameFormat;
    /// Starts streaming.
    fn start(&mut self) -> Result<()>;
    /// Stops streaming.
    fn stop(&mut self) -> Result<()>;
    /// Empties `batch` and fills it with up to `max` frames, waiting at most `timeout` for
    /// each; returns how many it holds (at least one, or the error). The batch's storage is
    /// reused, so a reader that keeps its batches allocates nothing per frame.
    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        timeout: Duration,
    ) -> Result<usize>;
    /// As [`SpadCamera::read_frames`], into owned frames (allocates per frame: for tests and
    /// tools, not the ingest path).
    fn next_frames(&mut self, max: usize, timeout: Duration) -> Result<Vec<Frame>> {
        let mut batch = FrameBatch::with_capacity(max.max(1));
        self.read_frames(&mut batch, max, timeout)?;
        Ok(batch.to_frames())
    }
    /// Frames lost so far, from gaps in the frame counter.
    fn dropped_frames(&self) -> u64;
}

/// Checks `0 <= v <= max` (and finite) for a named quantity.
pub(crate) fn check_range(what: &str, v: f64, min: f64, max: f64) -> Result<()> {
    if v.is_finite() && v >= min && v <= max {
        Ok(())
    } else {
        Err(Error::out_of_range(what, v, min, max))
    }
}
