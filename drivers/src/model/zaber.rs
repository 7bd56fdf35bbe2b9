//! The Zaber ASCII controller (`docs/protocols.md` C), shared by the in-memory fake
//! `crate::testing::FakeZaber` (feature `testing`: positions in microsteps, a motion BUSY for a
//! set number of status polls) and the real-time emulator `allphotons_sim_devices::emu::zaber`
//! (on a pty, over the [`StageModel`] on the emulator's clock).
//!
//! [`ZaberMachine`] is everything a client can tell from the bus: which lines are read (a line
//! that does not parse is ignored), which device answers, the commands and their replies, the
//! rejections and what a fault does to a reply. The axes behind it are a [`ZaberAxes`]:
//! [`StageAxes`] (the stage model in mm at so many microsteps per mm) for the emulator, plain
//! microstep counts on a clock of status polls for the fake.
//!
//! Device `unit.device` (or the broadcast address 0) with axes 1..=n; axis 0 addresses the
//! whole device. Served: the empty command (a status poll), `home`, `move abs N`, `move rel N`,
//! `stop`, `estop`, `get pos` and `warnings`, in microsteps. Replies carry BUSY while an axis
//! moves and the `WR` warning (no reference position) until its homing has ended; unknown
//! commands are rejected `BADCOMMAND`, bad numbers and targets outside the axis's range
//! `BADDATA` (nothing moves), a missing axis `BADAXIS` (reason words per C [I]).

use std::time::Duration;

use crate::codec::zaber::{lrc, AxisStatus, Reply, ReplyFlag, Warning, ZCommand};
use crate::model::stage::StageModel;
use crate::model::Inbox;

/// The axes behind a [`ZaberMachine`], in microsteps; `axis` is 0-based and below
/// [`ZaberAxes::axes`].
pub trait ZaberAxes {
    /// Number of axes.
    fn axes(&self) -> usize;
    /// Where `axis` is at `now`, microsteps.
    fn position(&self, axis: usize, now: Duration) -> i64;
    /// Whether `axis` is moving (or homing) at `now`.
    fn busy(&self, axis: usize, now: Duration) -> bool;
    /// Whether `axis` has a reference position (its homing has ended).
    fn homed(&self, axis: usize) -> bool;
    /// Whether `target` lies in `axis`'s range (a target outside is refused `BADDATA`).
    fn in_range(&self, axis: usize, target: i64) -> bool;
    /// Settles motions that ended by `now` (a homing that ended sets the reference).
    fn settle(&mut self, now: Duration);
    /// Starts homing `axis`.
    fn home(&mut self, axis: usize, now: Duration);
    /// Starts a move of `axis` to `target` (in range).
    fn move_to(&mut self, axis: usize, target: i64, now: Duration);
    /// Stops `axis` where it is (a stopped homing sets no reference).
    fn stop(&mut self, axis: usize, now: Duration);
    /// `axis` answered a status poll (the empty command) at `now`: a clock of polls advances
    /// here; a clock of time has nothing to do.
    fn polled(&mut self, _axis: usize, _now: Duration) {}
}

/// How one command is handled ([`super::Handling`]); on Zaber, a damaged reply carries a
/// checksum that does not match it, and a refusal is `RJ BUSY -- AGAIN` ("cannot be processed
/// now" [I]).
pub use super::Handling;

/// The Zaber device on one bus.
#[derive(Debug)]
pub struct ZaberMachine {
    /// Device address (1-99).
    pub device: u8,
    /// Commands received (a line that does not parse is skipped).
    pub inbox: Inbox<ZCommand>,
}

impl ZaberMachine {
    /// Device `device`, nothing received.
    pub fn new(device: u8) -> Self {
        ZaberMachine {
            device,
            inbox: Inbox::new(),
        }
    }

    /// Whether this device answers `c` (its address or the broadcast address 0).
    pub fn addressed(&self, c: &ZCommand) -> bool {
        c.device == 0 || c.device == self.device
    }

    fn reply(&self, c: &ZCommand) -> Reply {
        Reply {
            device: self.device,
            axis: c.axis,
            flag: ReplyFlag::Ok,
            status: AxisStatus::Idle,
            warning: None,
            data: "0".into(),
        }
    }

    /// Carries out `c` on `axes` at `now` and builds the reply.
    fn execute<S: ZaberAxes>(&self, axes: &mut S, c: &ZCommand, now: Duration) -> Reply {
        let n = axes.axes();
        let mut reply = self.reply(c);
        let reject = |why: &str, reply: &mut Reply| {
            reply.flag = ReplyFlag::Rejected;
            reply.data = why.into();
        };
        let which: Vec<usize> = match c.axis {
            0 => (0..n).collect(),
            a if usize::from(a) <= n => vec![usize::from(a) - 1],
            _ => {
                reject("BADAXIS", &mut reply);
                return reply;
            }
        };
        let words: Vec<&str> = c.text.split_whitespace().collect();
        match words.as_slice() {
            [] | ["warnings"] => {}
            ["home"] => which.iter().for_each(|&a| axes.home(a, now)),
            ["stop"] | ["estop"] => which.iter().for_each(|&a| axes.stop(a, now)),
            ["get", "pos"] => {
                let pos: Vec<String> = which
                    .iter()
                    .map(|&a| axes.position(a, now).to_string())
                    .collect();
                reply.data = pos.join(" ");
            }
            ["move", how @ ("abs" | "rel"), v] if which.len() == 1 => match v.parse::<i64>() {
                Ok(v) => {
                    let a = which[0];
                    let target = if *how == "abs" {
                        Some(v)
                    } else {
                        axes.position(a, now).checked_add(v)
                    };
                    match target.filter(|&t| axes.in_range(a, t)) {
                        Some(t) => axes.move_to(a, t, now),
                        None => reject("BADDATA", &mut reply),
                    }
                }
                Err(_) => reject("BADDATA", &mut reply),
            },
            ["move", ..] if which.len() != 1 => reject("BADAXIS", &mut reply),
            _ => reject("BADCOMMAND", &mut reply),
        }
        if which.iter().any(|&a| axes.busy(a, now)) {
            reply.status = AxisStatus::Busy;
        }
        let unhomed = which.iter().any(|&a| !axes.homed(a));
        if unhomed {
            reply.warning = Some(Warning(*b"WR"));
        }
        if words == ["warnings"] {
            reply.data = if unhomed { "01 WR".into() } else { "00".into() };
        }
        if words.is_empty() {
            which.iter().for_each(|&a| axes.polled(a, now));
        }
        reply
    }

    /// Handles one command addressed to the device, received at `now`; returns the reply's
    /// bytes (none for a dropped reply).
    pub fn answer<S: ZaberAxes>(
        &mut self,
        axes: &mut S,
        c: &ZCommand,
        now: Duration,
        handling: Handling,
    ) -> Vec<u8> {
        // Motions that have ended settle first, so a poll after the end says homed.
        axes.settle(now);
        let reply = match handling {
            Handling::Refuse => Reply {
                flag: ReplyFlag::Rejected,
                status: AxisStatus::Busy,
                data: "AGAIN".into(),
                ..self.reply(c)
            },
            _ => self.execute(axes, c, now),
        };
        let b = reply.to_bytes();
        match handling {
            Handling::DropReply => Vec::new(),
            Handling::CorruptReply => {
                // A checksum that does not match the body (C: optional `:CC`, LRC).
                let body = &b[1..b.len() - 2];
                let bad = lrc(body) ^ 0x01;
                let mut v = b[..b.len() - 2].to_vec();
                v.extend(format!(":{bad:02X}\r\n").bytes());
                v
            }
            _ => b,
        }
    }
}

/// The [`StageModel`] as Zaber axes: mm at `microsteps_per_mm`, the range the stage's travel.
#[derive(Debug, Clone)]
pub struct StageAxes {
    /// The stage (shared: keep a clone to watch it).
    pub stage: StageModel,
    /// Microsteps per mm.
    pub microsteps_per_mm: f64,
}

impl StageAxes {
    fn steps(&self, mm: f64) -> i64 {
        (mm * self.microsteps_per_mm).round() as i64
    }
    fn mm(&self, steps: i64) -> f64 {
        steps as f64 / self.microsteps_per_mm
    }
}

impl ZaberAxes for StageAxes {
    fn axes(&self) -> usize {
        self.stage.axes()
    }
    fn position(&self, axis: usize, now: Duration) -> i64 {
        self.steps(self.stage.position_mm(axis, now).unwrap_or(0.0))
    }
    fn busy(&self, axis: usize, now: Duration) -> bool {
        self.stage.moving(axis, now).ok().flatten().is_some()
    }
    fn homed(&self, axis: usize) -> bool {
        self.stage.homed(axis).unwrap_or(false)
    }
    fn in_range(&self, _axis: usize, target: i64) -> bool {
        let (lo, hi) = self.stage.config().travel_mm;
        (lo..=hi).contains(&self.mm(target))
    }
    fn settle(&mut self, now: Duration) {
        self.stage.completions(now);
    }
    fn home(&mut self, axis: usize, now: Duration) {
        let _ = self.stage.home(axis, now);
    }
    fn move_to(&mut self, axis: usize, target: i64, now: Duration) {
        let _ = self.stage.move_to(axis, self.mm(target), now);
    }
    fn stop(&mut self, axis: usize, now: Duration) {
        let _ = self.stage.stop(axis, now);
    }
}
