//! Zaber ASCII emulator over the simulated stage ([`super::stage::StageModel`])
//! (`docs/protocols.md` C): the drivers' Zaber machine (`allphotons_drivers::model::zaber`),
//! the one the drivers' `FakeZaber` runs, here on the emulator's clock and fault plan.
//!
//! Device 1 (or the broadcast address 0) with axes 1..=n; axis 0 addresses the whole device.
//! Served: the empty command (a status poll), `home`, `move abs N`, `move rel N`, `stop`,
//! `estop`, `get pos` and `warnings`, in microsteps. Replies carry BUSY while an axis moves
//! and the `WR` warning (no reference position) until it is homed; unknown commands are
//! rejected `BADCOMMAND`, bad numbers and targets beyond the travel `BADDATA`, a missing axis
//! `BADAXIS` (reason words per docs/protocols.md C [I]).

use std::time::Duration;

use allphotons_drivers::model::zaber::{Handling, StageAxes, ZaberMachine};

use super::stage::StageModel;
use super::{Fault, Faults, Output, Protocol};

#[cfg(test)]
use allphotons_drivers::codec::zaber::Reply;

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

/// The Zaber ASCII emulator: the drivers' [`ZaberMachine`] over the stage on the emulator's
/// clock, with the emulator's fault plan.
#[derive(Debug)]
pub struct ZaberEmulator {
    machine: ZaberMachine,
    axes: StageAxes,
    faults: Faults,
}

impl ZaberEmulator {
    /// An emulator driving `stage` (keep a clone to watch it), with `faults`.
    pub fn new(cfg: ZaberConfig, stage: StageModel, faults: Faults) -> Self {
        ZaberEmulator {
            machine: ZaberMachine::new(cfg.device),
            axes: StageAxes {
                stage,
                microsteps_per_mm: cfg.microsteps_per_mm,
            },
            faults,
        }
    }
}

impl Protocol for ZaberEmulator {
    fn name(&self) -> &'static str {
        "zaber"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.machine.inbox.push(bytes);
        while let Some(c) = self.machine.inbox.next_request() {
            if !self.machine.addressed(&c) {
                continue;
            }
            let fault = self.faults.take();
            if !out.apply(fault) {
                self.machine.inbox.clear();
                break;
            }
            let handling = match fault {
                Some(Fault::Busy | Fault::Nack) => Handling::Refuse,
                Some(Fault::DropReply) => Handling::DropReply,
                Some(Fault::CorruptReply) => Handling::CorruptReply,
                _ => Handling::Answer,
            };
            out.bytes
                .extend(self.machine.answer(&mut self.axes, &c, now, handling));
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        // Completion is polled in ASCII; ended motions only update the homed state.
        self.axes.stage.completions(now);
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

    /// The fake the drivers are tested against and this emulator are one machine: the same
    /// commands, with faults, rejections, the range, homing and stops, get the same bytes
    /// back, the emulator polled at times within and after each motion, the fake on its clock
    /// of one BUSY poll per motion.
    #[test]
    fn the_drivers_fake_and_the_emulator_answer_every_command_alike() {
        use allphotons_drivers::testing::{FakeZaber, Fault as FakeFault, SerialDevice};
        let (mut e, stage, faults) = emu();
        let mut fake = FakeZaber::new(2);
        fake.busy_polls_per_move = 1;
        // The emulator's stage: 0-50 mm, both axes powered up at 5 mm.
        fake.range = Some((0, 1_049_868));
        for a in &mut fake.axes {
            a.position = 104_987;
        }
        type Step = (&'static str, f64, Option<(Fault, FakeFault)>);
        let script: Vec<Step> = vec![
            ("/1 1\n", 0.0, None),
            ("/1 1 home\n", 0.0, None),
            ("/1 1\n", 0.1, None),
            ("/1 1\n", 0.6, None),
            ("/1 1 get pos\n", 0.6, None),
            // 10 mm at 10 mm/s: BUSY at 1.0 s, IDLE at 1.7 s.
            ("/1 1 move abs 209974\r\n", 0.6, None),
            ("/1 1\n", 1.0, None),
            ("/1 1\n", 1.7, None),
            ("/1 1 get pos\n", 1.7, None),
            ("/1 1 move rel 20997\n", 1.7, None),
            ("/1 1\n", 1.75, None),
            ("/1 1\n", 1.9, None),
            ("/1 1 get pos\n", 1.9, None),
            // The range: beyond it is refused and nothing moves; its end is a target (39 mm: 3.9 s).
            ("/1 1 move abs 1049869\n", 2.0, None),
            ("/1 1 move abs 1049868\n", 2.0, None),
            ("/1 1\n", 2.5, None),
            ("/1 1 move rel -99999999\n", 6.0, None),
            ("/1 1 move abs x\n", 6.0, None),
            ("/1 1 fly\n", 6.0, None),
            ("/1 3 home\n", 6.0, None),
            ("/1 0 move abs 5\n", 6.0, None),
            ("/1 0 get pos\n", 6.0, None),
            ("/1 2 warnings\n", 6.0, None),
            ("/1 1 warnings\n", 6.0, None),
            ("/2 1\n", 6.0, None),
            ("garbage\n", 6.0, None),
            ("/0 1\n", 6.0, None),
            // A homing stopped halfway leaves no reference.
            ("/1 2 home\n", 6.0, None),
            ("/1 2 stop\n", 6.1, None),
            ("/1 2\n", 6.2, None),
            ("/1 2 home\n", 6.2, None),
            ("/1 0 estop\n", 6.3, None),
            ("/1 0\n", 6.4, None),
            // Faults: refused and not carried out; a lost reply; a damaged checksum.
            ("/1 2 home\n", 7.0, Some((Fault::Busy, FakeFault::Busy))),
            ("/1 2\n", 7.0, None),
            (
                "/1 1 get pos\n",
                7.0,
                Some((Fault::DropReply, FakeFault::DropReply)),
            ),
            (
                "/1 1\n",
                7.0,
                Some((Fault::CorruptReply, FakeFault::CorruptReply)),
            ),
            ("/1 1 get pos\n", 7.0, Some((Fault::Nack, FakeFault::Nack))),
            ("/1 1 get pos\n", 7.0, None),
        ];
        let mut replies = Vec::new();
        for (i, (line, t, fault)) in script.iter().enumerate() {
            if let Some((emu_fault, fake_fault)) = fault {
                faults.next(*emu_fault);
                fake.faults.push_back(*fake_fault);
            }
            let emulated = send(&mut e, line, *t);
            let faked = String::from_utf8(fake.receive(line.as_bytes())).unwrap();
            assert_eq!(faked, emulated, "command {i}: {line:?} at {t} s");
            replies.push(faked);
        }
        // The script's replies are the ones the protocol gives (C), not two alike mistakes.
        assert_eq!(replies[2], "@01 1 OK BUSY WR 0\r\n");
        assert_eq!(replies[3], "@01 1 OK IDLE -- 0\r\n");
        assert_eq!(replies[12], "@01 1 OK IDLE -- 230971\r\n");
        assert_eq!(replies[13], "@01 1 RJ IDLE -- BADDATA\r\n");
        assert_eq!(replies[14], "@01 1 OK BUSY -- 0\r\n");
        assert_eq!(replies[21], "@01 0 OK IDLE WR 1049868 104987\r\n");
        assert_eq!(replies[24], "");
        assert_eq!(replies[29], "@01 2 OK IDLE WR 0\r\n");
        assert_eq!(replies[33], "@01 2 RJ BUSY -- AGAIN\r\n");
        assert_eq!(replies[34], "@01 2 OK IDLE WR 0\r\n");
        assert!(Reply::decode(replies[36].as_bytes()).is_err());
        assert_eq!(replies[38], "@01 1 OK IDLE -- 1049868\r\n");
        assert!(!stage.homed(1).unwrap() && !fake.axes[1].homed);
        assert!(stage.homed(0).unwrap() && fake.axes[0].homed);
    }
}
