//! Thorlabs APT stage over a serial link (FTDI virtual COM port, `docs/protocols.md` B).
//!
//! Moves have no reply; completion arrives later as an unsolicited MOT_MOVE_COMPLETED /
//! MOT_MOVE_HOMED. Such messages that arrive while the driver waits for something else are
//! remembered per channel, so none is lost.

use std::collections::HashSet;
use std::fmt;
use std::time::Duration;

use super::{check_reached, position_tolerance_mm, Instrument, SoftLimits, Stage};
use crate::codec::apt::{self, id, AptFramer, Body, DcStatus, HwInfo, Message, Request, Scale};
use crate::codec::{receive, transact, RetryPolicy, RxBuffer};
use crate::error::{Error, Result};
use crate::link::SerialLink;

/// One axis: where it is addressed and how it scales.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AptAxis {
    /// Destination byte (0x50 standalone unit, 0x21.. bays, B.3 [C2]).
    pub dest: u8,
    /// Channel ident (1 for standalone units, B.3 [C]).
    pub channel: u8,
    /// Counts per mm and velocity scaling (configuration per axis, B.8 [I]).
    pub scale: Scale,
    /// Soft limits checked before any move is sent.
    pub limits: SoftLimits,
}

/// The APT stage driver.
pub struct AptStage {
    link: Box<dyn SerialLink>,
    rx: RxBuffer,
    axes: Vec<AptAxis>,
    policy: RetryPolicy,
    /// (dest, channel, message id) of completion messages seen and not yet consumed.
    seen: HashSet<(u8, u8, u16)>,
    info: Option<HwInfo>,
    /// Per axis, the counts of the last move not yet confirmed by move-complete.
    targets: Vec<Option<i32>>,
}

impl fmt::Debug for AptStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("AptStage")
            .field("axes", &self.axes)
            .field("info", &self.info)
            .finish_non_exhaustive()
    }
}

fn completion_key(m: &Message) -> Option<(u8, u8, u16)> {
    let channel = match &m.body {
        Body::Short(p1, _) => *p1,
        Body::Long(p) => DcStatus::from_payload(p).ok()?.channel as u8,
    };
    matches!(
        m.id,
        id::MOT_MOVE_COMPLETED | id::MOT_MOVE_HOMED | id::MOT_MOVE_STOPPED
    )
    .then_some((m.src, channel, m.id))
}

impl AptStage {
    /// Opens the stage: checks every axis's scale ([`Scale::check`]; nothing is sent for an
    /// implausible one), then asks the first axis's controller for its hardware info.
    pub fn connect(
        link: Box<dyn SerialLink>,
        axes: Vec<AptAxis>,
        policy: RetryPolicy,
    ) -> Result<Self> {
        if axes.is_empty() {
            return Err(Error::Unsupported {
                what: "APT stage with no axes".into(),
            });
        }
        for ax in &axes {
            ax.scale.check()?;
        }
        let targets = vec![None; axes.len()];
        let mut me = AptStage {
            link,
            rx: RxBuffer::new(),
            axes,
            policy,
            seen: HashSet::new(),
            info: None,
            targets,
        };
        let mut req = apt::req_info();
        req.dest = me.axes[0].dest;
        let reply = me.request(req, id::HW_GET_INFO)?;
        let Body::Long(p) = &reply.body else {
            return Err(Error::protocol(
                "APT HW_GET_INFO is not a long message",
                &reply.to_bytes(),
            ));
        };
        me.info = Some(HwInfo::from_payload(p)?);
        Ok(me)
    }

    /// The controller's hardware info read on connect.
    pub fn info(&self) -> Option<&HwInfo> {
        self.info.as_ref()
    }

    fn axis(&self, axis: usize) -> Result<AptAxis> {
        self.axes.get(axis).copied().ok_or_else(|| {
            Error::out_of_range("stage axis", axis as f64, 0.0, (self.axes.len() - 1) as f64)
        })
    }

    fn request(&mut self, message: Message, reply_id: u16) -> Result<Message> {
        let seen = &mut self.seen;
        transact(
            &mut *self.link,
            &mut self.rx,
            &Request { message, reply_id },
            self.policy,
            &mut |frame| {
                if let Some(k) = Message::decode(frame)
                    .ok()
                    .as_ref()
                    .and_then(completion_key)
                {
                    seen.insert(k);
                }
            },
        )
    }

    fn send(&mut self, mut m: Message, ax: &AptAxis) -> Result<()> {
        m.dest = ax.dest;
        let mut out = Vec::new();
        m.encode(&mut out)?;
        self.link.write_all(&out)?;
        self.link.flush()?;
        Ok(())
    }

    fn wait_for(
        &mut self,
        ax: &AptAxis,
        ids: &[u16],
        timeout: Duration,
    ) -> Result<Option<Message>> {
        for &i in ids {
            if self.seen.remove(&(ax.dest, ax.channel, i)) {
                return Ok(None);
            }
        }
        let seen = &mut self.seen;
        let got = receive::<AptFramer, Message>(&mut *self.link, &mut self.rx, timeout, |frame| {
            let m = Message::decode(frame).ok()?;
            let k = completion_key(&m)?;
            if k.0 == ax.dest && k.1 == ax.channel && ids.contains(&k.2) {
                Some(m)
            } else {
                seen.insert(k);
                None
            }
        })?;
        match got {
            Some(m) => Ok(Some(m)),
            None => Err(Error::Timeout {
                waited_ms: timeout.as_millis() as u64,
                attempts: 1,
            }),
        }
    }

    fn status(&mut self, ax: &AptAxis) -> Result<DcStatus> {
        let mut m = apt::req_status(ax.channel);
        m.dest = ax.dest;
        let reply = self.request(m, id::MOT_GET_DCSTATUSUPDATE)?;
        match &reply.body {
            Body::Long(p) => DcStatus::from_payload(p),
            Body::Short(..) => Err(Error::protocol(
                "APT DC status is not a long message",
                &reply.to_bytes(),
            )),
        }
    }

    fn target_counts(ax: &AptAxis, axis: usize, mm: f64) -> Result<i32> {
        ax.limits.check(axis, mm)?;
        ax.scale.to_counts(mm).ok_or_else(|| {
            Error::out_of_range(
                "APT target (counts)",
                mm,
                f64::from(i32::MIN),
                f64::from(i32::MAX),
            )
        })
    }
}

impl Stage for AptStage {
    fn axes(&self) -> usize {
        self.axes.len()
    }

    fn limits(&self, axis: usize) -> Result<SoftLimits> {
        Ok(self.axis(axis)?.limits)
    }

    fn home(&mut self, axis: usize, timeout: Duration) -> Result<()> {
        let ax = self.axis(axis)?;
        self.seen.remove(&(ax.dest, ax.channel, id::MOT_MOVE_HOMED));
        self.targets[axis] = None;
        self.send(apt::home(ax.channel), &ax)?;
        self.wait_for(&ax, &[id::MOT_MOVE_HOMED], timeout)?;
        Ok(())
    }

    fn move_absolute(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        let counts = Self::target_counts(&ax, axis, mm)?;
        self.seen
            .remove(&(ax.dest, ax.channel, id::MOT_MOVE_COMPLETED));
        self.targets[axis] = Some(counts);
        self.send(apt::move_absolute(u16::from(ax.channel), counts), &ax)
    }

    fn move_relative(&mut self, axis: usize, mm: f64) -> Result<()> {
        let ax = self.axis(axis)?;
        let here_counts = self.status(&ax)?.position;
        let here = ax.scale.to_mm(here_counts);
        Self::target_counts(&ax, axis, here + mm)?;
        let step = ax.scale.to_counts(mm).ok_or_else(|| {
            Error::out_of_range(
                "APT relative move (mm)",
                mm,
                ax.limits.min_mm,
                ax.limits.max_mm,
            )
        })?;
        self.seen
            .remove(&(ax.dest, ax.channel, id::MOT_MOVE_COMPLETED));
        self.targets[axis] = here_counts.checked_add(step);
        self.send(apt::move_relative(u16::from(ax.channel), step), &ax)
    }

    fn wait_move_complete(&mut self, axis: usize, timeout: Duration) -> Result<f64> {
        let ax = self.axis(axis)?;
        let done = self.wait_for(
            &ax,
            &[id::MOT_MOVE_COMPLETED, id::MOT_MOVE_STOPPED],
            timeout,
        )?;
        // The long form carries the position; otherwise ask.
        let st = match done.map(|m| m.body) {
            Some(Body::Long(p)) => DcStatus::from_payload(&p)?,
            _ => self.status(&ax)?,
        };
        if st.status & apt::STATUS_MOTION_ERROR != 0 {
            return Err(Error::Rejected {
                reason: format!(
                    "APT axis {axis} reports a motion error (status 0x{:08X})",
                    st.status
                ),
            });
        }
        let reached = ax.scale.to_mm(st.position);
        match self.targets[axis].take() {
            Some(t) => check_reached(
                axis,
                reached,
                ax.scale.to_mm(t),
                position_tolerance_mm(ax.scale.counts_per_mm),
            ),
            None => Ok(reached),
        }
    }

    fn position(&mut self, axis: usize) -> Result<f64> {
        let ax = self.axis(axis)?;
        Ok(ax.scale.to_mm(self.status(&ax)?.position))
    }

    fn stop(&mut self, axis: usize) -> Result<()> {
        let ax = self.axis(axis)?;
        self.send(apt::stop(ax.channel, true), &ax)
    }
}

impl Instrument for AptStage {
    fn describe(&self) -> String {
        match &self.info {
            Some(i) => format!(
                "Thorlabs {} s/n {} ({} axes)",
                i.model,
                i.serial,
                self.axes.len()
            ),
            None => format!("Thorlabs APT stage ({} axes)", self.axes.len()),
        }
    }
    fn as_stage(&mut self) -> Option<&mut dyn Stage> {
        Some(self)
    }
}
