//! Zaber ASCII emulator over the simulated stage ([`super::stage::StageModel`])
//! (`docs/protocols.md` C).
//!
//! Device 1 (or the broadcast address 0) with axes 1..=n; axis 0 addresses the whole device.
//! Served: the empty command (a status poll), `home`, `move abs N`, `move rel N`, `stop`,
//! `estop`, `get pos` and `warnings`, in microsteps. Replies carry BUSY while an axis moves
//! and the `WR` warning (no reference position) until it is homed; unknown commands are
//! rejected `BADCOMMAND`, bad numbers and targets beyond the travel `BADDATA`, a missing axis
//! `BADAXIS` (reason words per docs/protocols.md C [I]).

use std::time::Duration;

use allphotons_drivers::codec::zaber::{
    lrc, AxisStatus, Reply, ReplyFlag, Warning, ZCommand, ZaberFramer,
};
use allphotons_drivers::codec::RxBuffer;

use super::stage::StageModel;
use super::{Fault, Faults, Output, Protocol};

/// Device parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ZaberConfig {
    /// Device address (1-99).
    pub device: u8,
    /// Microsteps per mm (an X-LSM's 0.047625 um microstep is 20 997.375 per mm [I]).
    pub microsteps_per_mm: f64,
}

impl Default for ZaberConfig {
    fn default() -> Self {
        ZaberConfig {
            device: 1,
            microsteps_per_mm: 20_997.375,
        }
    }
}

fn reject(why: &str, reply: &mut Reply) {
    reply.flag = ReplyFlag::Rejected;
    reply.data = why.into();
}

/// The Zaber ASCII emulator.
#[derive(Debug)]
pub struct ZaberEmulator {
    cfg: ZaberConfig,
    stage: StageModel,
    faults: Faults,
    rx: RxBuffer,
}

impl ZaberEmulator {
    /// An emulator driving `stage` (keep a clone to watch it), with `faults`.
    pub fn new(cfg: ZaberConfig, stage: StageModel, faults: Faults) -> Self {
        ZaberEmulator {
            cfg,
            stage,
            faults,
            rx: RxBuffer::new(),
        }
    }

    fn steps(&self, mm: f64) -> i64 {
        (mm * self.cfg.microsteps_per_mm).round() as i64
    }

    fn handle(&mut self, c: &ZCommand, now: Duration) -> Reply {
        let n = self.stage.axes();
        let mut reply = Reply {
            device: self.cfg.device,
            axis: c.axis,
            flag: ReplyFlag::Ok,
            status: AxisStatus::Idle,
            warning: None,
            data: "0".into(),
        };
        let axes: Vec<usize> = match c.axis {
            0 => (0..n).collect(),
            a if usize::from(a) <= n => vec![usize::from(a) - 1],
            _ => {
                reply.flag = ReplyFlag::Rejected;
                reply.data = "BADAXIS".into();
                return reply;
            }
        };
        let words: Vec<&str> = c.text.split_whitespace().collect();
        let (lo, hi) = self.stage.config().travel_mm;
        match words.as_slice() {
            [] | ["warnings"] => {}
            ["home"] => axes.iter().for_each(|&a| {
                let _ = self.stage.home(a, now);
            }),
            ["stop"] | ["estop"] => axes.iter().for_each(|&a| {
                let _ = self.stage.stop(a, now);
            }),
            ["get", "pos"] => {
                let pos: Vec<String> = axes
                    .iter()
                    .map(|&a| {
                        self.steps(self.stage.position_mm(a, now).unwrap_or(0.0))
                            .to_string()
                    })
                    .collect();
                reply.data = pos.join(" ");
            }
            ["move", how @ ("abs" | "rel"), v] if axes.len() == 1 => match v.parse::<i64>() {
                Ok(v) => {
                    let a = axes[0];
                    let mm = v as f64 / self.cfg.microsteps_per_mm;
                    let here = self.stage.position_mm(a, now).unwrap_or(0.0);
                    let target = if *how == "abs" { mm } else { here + mm };
                    if target < lo || target > hi {
                        reject("BADDATA", &mut reply);
                    } else {
                        let _ = self.stage.move_to(a, target, now);
                    }
                }
                Err(_) => reject("BADDATA", &mut reply),
            },
            ["move", ..] if axes.len() != 1 => reject("BADAXIS", &mut reply),
            _ => reject("BADCOMMAND", &mut reply),
        }
        let busy = axes
            .iter()
            .any(|&a| self.stage.moving(a, now).ok().flatten().is_some());
        if busy {
            reply.status = AxisStatus::Busy;
        }
        let unhomed = axes.iter().any(|&a| !self.stage.homed(a).unwrap_or(false));
        if unhomed {
            reply.warning = Some(Warning(*b"WR"));
        }
        if words == ["warnings"] {
            reply.data = if unhomed { "01 WR".into() } else { "00".into() };
        }
        reply
    }

    fn wire(reply: &Reply, fault: Option<Fault>) -> Vec<u8> {
        let b = reply.to_bytes();
        match fault {
            Some(Fault::DropReply) => Vec::new(),
            Some(Fault::CorruptReply) => {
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

impl Protocol for ZaberEmulator {
    fn name(&self) -> &'static str {
        "zaber"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        // Settle motions that have ended, so a poll after the end says homed.
        self.stage.completions(now);
        self.rx.push(bytes);
        while let Some(line) = self.rx.pop_frame::<ZaberFramer>() {
            let Ok(c) = ZCommand::parse(&line) else {
                continue;
            };
            if c.device != 0 && c.device != self.cfg.device {
                continue;
            }
            let fault = self.faults.take();
            if !out.apply(fault) {
                self.rx.clear();
                break;
            }
            let reply = if matches!(fault, Some(Fault::Busy | Fault::Nack)) {
                // Not carried out: "the command cannot be processed right now" [I].
                Reply {
                    device: self.cfg.device,
                    axis: c.axis,
                    flag: ReplyFlag::Rejected,
                    status: AxisStatus::Busy,
                    warning: None,
                    data: "AGAIN".into(),
                }
            } else {
                self.handle(&c, now)
            };
            out.bytes.extend(Self::wire(&reply, fault));
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        // Completion is polled in ASCII; ended motions only update the homed state.
        self.stage.completions(now);
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emu::stage::StageModelConfig;

    const S: fn(f64) -> Duration = Duration::from_secs_f64;

    fn emu() -> (ZaberEmulator, StageModel, Faults) {
        let stage = StageModel::new(StageModelConfig::default());
        let faults = Faults::none();
        (
            ZaberEmulator::new(ZaberConfig::default(), stage.clone(), faults.clone()),
            stage,
            faults,
        )
    }

    fn send(e: &mut ZaberEmulator, line: &str, t: f64) -> String {
        String::from_utf8(e.receive(line.as_bytes(), S(t)).bytes).unwrap()
    }

    #[test]
    fn home_move_poll_and_position_in_microsteps() {
        let (mut e, stage, _) = emu();
        assert_eq!(send(&mut e, "/1 1\n", 0.0), "@01 1 OK IDLE WR 0\r\n");
        assert_eq!(send(&mut e, "/1 1 home\n", 0.0), "@01 1 OK BUSY WR 0\r\n");
        assert_eq!(send(&mut e, "/1 1\n", 0.4), "@01 1 OK BUSY WR 0\r\n");
        assert_eq!(send(&mut e, "/1 1\n", 0.5), "@01 1 OK IDLE -- 0\r\n");
        // 10 mm = 209 973.75 -> 209 974 microsteps; takes 1 s.
        assert_eq!(
            send(&mut e, "/1 1 move abs 209974\r\n", 1.0),
            "@01 1 OK BUSY -- 0\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 1 get pos\n", 1.5),
            "@01 1 OK BUSY -- 104987\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 1 get pos\n", 2.5),
            "@01 1 OK IDLE -- 209974\r\n"
        );
        assert!((stage.position_mm(0, S(3.0)).unwrap() - 209_974.0 / 20_997.375).abs() < 1e-12);
        // Axis 0 = both: axis 2 still at 5 mm and not homed.
        assert_eq!(
            send(&mut e, "/1 0 get pos\n", 3.0),
            "@01 0 OK IDLE WR 209974 104987\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 2 warnings\n", 3.0),
            "@01 2 OK IDLE WR 01 WR\r\n"
        );
    }

    #[test]
    fn rejections_name_the_reason() {
        let (mut e, _, _) = emu();
        assert_eq!(
            send(&mut e, "/1 1 fly\n", 0.0),
            "@01 1 RJ IDLE WR BADCOMMAND\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 3 home\n", 0.0),
            "@01 3 RJ IDLE -- BADAXIS\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 1 move abs 99999999\n", 0.0),
            "@01 1 RJ IDLE WR BADDATA\r\n"
        );
        assert_eq!(
            send(&mut e, "/1 1 move rel x\n", 0.0),
            "@01 1 RJ IDLE WR BADDATA\r\n"
        );
        assert_eq!(send(&mut e, "/2 1\n", 0.0), "", "device 2 is not here");
    }

    #[test]
    fn faults_drop_corrupt_busy_stall_disconnect() {
        let (mut e, stage, faults) = emu();
        faults.next(Fault::DropReply);
        assert_eq!(send(&mut e, "/1 1 home\n", 0.0), "");
        assert!(stage.moving(0, S(0.1)).unwrap().is_some(), "carried out");
        faults.next(Fault::CorruptReply);
        let bad = send(&mut e, "/1 1\n", 1.0);
        let err = Reply::decode(bad.as_bytes()).unwrap_err();
        assert!(
            err.to_string().contains("checksum mismatch"),
            "{err} in {bad:?}"
        );
        faults.next(Fault::Busy);
        assert_eq!(
            send(&mut e, "/1 2 home\n", 1.0),
            "@01 2 RJ BUSY -- AGAIN\r\n"
        );
        assert!(
            stage.moving(1, S(1.1)).unwrap().is_none(),
            "not carried out"
        );
        faults.next(Fault::Stall(S(1.0)));
        let out = e.receive(b"/1 1\n/1 1\n", S(1.0));
        assert_eq!((out.stall, out.bytes.len()), (Some(S(1.0)), 0));
        faults.next(Fault::Disconnect);
        assert!(e.receive(b"/1 1\n", S(3.0)).disconnect);
    }
}
