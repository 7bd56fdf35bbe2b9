//! Zaber ASCII stage over a serial link (`reference/hardware.md` C).
//!
//! Completion is polled: `/d a` until the reply says IDLE (C [C] zproto `poll_until`).

use std::fmt;
use std::thread;
use std::time::{Duration, Instant};

use super::{Instrument, SoftLimits, Stage};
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

/// The Zaber stage driver.
pub struct ZaberStage {
    link: Box<dyn SerialLink>,
    rx: RxBuffer,
    axes: Vec<ZaberAxis>,
    policy: RetryPolicy,
    /// Pause between completion polls.
    pub poll_interval: Duration,
}

impl fmt::Debug for ZaberStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ZaberStage")
            .field("axes", &self.axes)
            .finish_non_exhaustive()
    }
}

impl ZaberStage {
    /// Opens the stage: polls each axis once.
    pub fn connect(
        link: Box<dyn SerialLink>,
        axes: Vec<ZaberAxis>,
        policy: RetryPolicy,
    ) -> Result<Self> {
        let mut me = ZaberStage {
            link,
            rx: RxBuffer::new(),
            axes,
            policy,
            poll_interval: Duration::from_millis(10),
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
        self.command(axis, "home")?;
        self.wait_idle(axis, timeout)
    }

    fn move_absolute(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        ax.limits.check(axis, mm)?;
        self.command(axis, &format!("move abs {}", Self::counts(&ax, mm)))?;
        Ok(())
    }

    /// Sent as `move abs` to the target computed from the current position: a resend after a
    /// lost reply must not move the axis twice.
    fn move_relative(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        let here = self.position_counts(axis)?;
        let target = here + Self::counts(&ax, mm);
        ax.limits.check(axis, target as f64 / ax.counts_per_mm)?;
        self.command(axis, &format!("move abs {target}"))?;
        Ok(())
    }

    fn wait_move_complete(&mut self, axis: usize, timeout: Duration) -> Result<f64> {
        self.wait_idle(axis, timeout)?;
        self.position(axis)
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
