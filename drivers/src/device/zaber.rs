//! Zaber ASCII stage over a serial link (`docs/protocols.md` C).
//!
//! Completion is polled: `/d a` until the reply says IDLE (C [C] zproto `poll_until`).

use std::fmt;
use std::thread;
use std::time::{Duration, Instant};

use super::{check_reached, position_tolerance_mm, Instrument, SoftLimits, Stage};
use crate::codec::zaber::{AxisStatus, Reply, ZCommand};
use crate::codec::{transact, RetryPolicy, RxBuffer};
use crate::error::{Error, Result};
use crate::link::SerialLink;

/// One Zaber axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZaberAxis {
    /// Device address (1-99).
    pub device: u8,
    /// Axis number on the device (1-9).
    pub axis: u8,
    /// Microsteps (or encoder counts) per mm; a configuration value.
    pub counts_per_mm: f64,
    /// Soft limits checked before any move is sent.
    pub limits: SoftLimits,
}

impl ZaberAxis {
    /// Plausible microsteps (or encoder counts) per mm, `[min, max]`: Zaber's linear stages
    /// have microsteps of 0.047625 um (20 997.375 per mm: our rig, docs/protocols.md C [?]) to tens
    /// of nm or a few um; 100 .. 1e7 per mm (10 um .. 0.1 nm) refuses 0, negative and
    /// non-finite scales and unit slips of 1000x [I].
    pub const COUNTS_PER_MM_RANGE: [f64; 2] = [1e2, 1e7];

    /// `Ok` if `counts_per_mm` is finite and within [`ZaberAxis::COUNTS_PER_MM_RANGE`].
    pub fn check(&self) -> Result<()> {
        let [min, max] = Self::COUNTS_PER_MM_RANGE;
        let c = self.counts_per_mm;
        if c.is_finite() && c >= min && c <= max {
            Ok(())
        } else {
            Err(Error::out_of_range(
                format!(
                    "Zaber device {} axis {} scale (microsteps/mm)",
                    self.device, self.axis
                ),
                c,
                min,
                max,
            ))
        }
    }
}

/// The Zaber stage driver.
pub struct ZaberStage {
    link: Box<dyn SerialLink>,
    rx: RxBuffer,
    axes: Vec<ZaberAxis>,
    policy: RetryPolicy,
    /// Pause between completion polls.
    pub poll_interval: Duration,
    /// Per axis, the microsteps of the last move not yet confirmed by move-complete.
    targets: Vec<Option<i64>>,
}

impl fmt::Debug for ZaberStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ZaberStage")
            .field("axes", &self.axes)
            .finish_non_exhaustive()
    }
}

impl ZaberStage {
    /// Opens the stage: checks every axis's scale ([`ZaberAxis::check`]; nothing is sent for
    /// an implausible one), then polls each axis once.
    pub fn connect(
        link: Box<dyn SerialLink>,
        axes: Vec<ZaberAxis>,
        policy: RetryPolicy,
    ) -> Result<Self> {
        for ax in &axes {
            ax.check()?;
        }
        let targets = vec![None; axes.len()];
        let mut me = ZaberStage {
            link,
            rx: RxBuffer::new(),
            axes,
            policy,
            poll_interval: Duration::from_millis(10),
            targets,
        };
        for i in 0..me.axes.len() {
            me.command(i, "")?;
        }
        Ok(me)
    }

    fn axis(&self, axis: usize) -> Result<ZaberAxis> {
        self.axes.get(axis).copied().ok_or_else(|| {
            Error::out_of_range(
                "stage axis",
                axis as f64,
                0.0,
                self.axes.len().saturating_sub(1) as f64,
            )
        })
    }

    /// Sends `text` to `axis` and returns the reply; a fault flag (`F?`) is an error.
    pub fn command(&mut self, axis: usize, text: &str) -> Result<Reply> {
        let ax = self.axis(axis)?;
        let cmd = ZCommand::new(ax.device, ax.axis, text);
        let r = transact(
            &mut *self.link,
            &mut self.rx,
            &cmd,
            self.policy,
            &mut |_| {},
        )?;
        if let Some(w) = r.warning.filter(|w| w.is_fault()) {
            return Err(Error::Rejected {
                reason: format!("Zaber axis {axis} reports fault flag {}", w.as_str()),
            });
        }
        Ok(r)
    }

    /// The position of `axis` in device units (`get pos`).
    pub fn position_counts(&mut self, axis: usize) -> Result<i64> {
        let r = self.command(axis, "get pos")?;
        r.data
            .trim()
            .parse()
            .map_err(|_| Error::protocol("Zaber position is not a number", r.data.as_bytes()))
    }

    fn counts(ax: &ZaberAxis, mm: f64) -> i64 {
        (mm * ax.counts_per_mm).round() as i64
    }

    fn wait_idle(&mut self, axis: usize, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.command(axis, "")?.status == AxisStatus::Idle {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(Error::Timeout {
                    waited_ms: timeout.as_millis() as u64,
                    attempts: 1,
                });
            }
            thread::sleep(self.poll_interval);
        }
    }
}

impl Stage for ZaberStage {
    fn axes(&self) -> usize {
        self.axes.len()
    }

    fn limits(&self, axis: usize) -> Result<SoftLimits> {
        Ok(self.axis(axis)?.limits)
    }

    fn home(&mut self, axis: usize, timeout: Duration) -> Result<()> {
        self.axis(axis)?;
        self.targets[axis] = None;
        self.command(axis, "home")?;
        self.wait_idle(axis, timeout)
    }

    fn move_absolute(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        ax.limits.check(axis, mm)?;
        let target = Self::counts(&ax, mm);
        self.targets[axis] = Some(target);
        self.command(axis, &format!("move abs {target}"))?;
        Ok(())
    }

    /// Sent as `move abs` to the target computed from the current position: a resend after a
    /// lost reply must not move the axis twice.
    fn move_relative(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        let here = self.position_counts(axis)?;
        let target = here + Self::counts(&ax, mm);
        ax.limits.check(axis, target as f64 / ax.counts_per_mm)?;
        self.targets[axis] = Some(target);
        self.command(axis, &format!("move abs {target}"))?;
        Ok(())
    }

    fn wait_move_complete(&mut self, axis: usize, timeout: Duration) -> Result<f64> {
        self.wait_idle(axis, timeout)?;
        let reached = self.position(axis)?;
        let ax = self.axis(axis)?;
        match self.targets[axis].take() {
            Some(t) => check_reached(
                axis,
                reached,
                t as f64 / ax.counts_per_mm,
                position_tolerance_mm(ax.counts_per_mm),
            ),
            None => Ok(reached),
        }
    }

    fn position(&mut self, axis: usize) -> Result<f64> {
        let ax = self.axis(axis)?;
        Ok(self.position_counts(axis)? as f64 / ax.counts_per_mm)
    }

    fn stop(&mut self, axis: usize) -> Result<()> {
        self.command(axis, "stop")?;
        Ok(())
    }
}

impl Instrument for ZaberStage {
    fn describe(&self) -> String {
        format!("Zaber ASCII stage ({} axes)", self.axes.len())
    }
    fn as_stage(&mut self) -> Option<&mut dyn Stage> {
        Some(self)
    }
}
