//! NKT Interbus emulator: a SuperK EXTREME main module and a SuperK SELECT RF driver on one
//! bus (`docs/protocols.md` A, F), over the simulated source's state
//! ([`crate::rig::SimOptics`]).
//!
//! The protocol is the drivers' state machine, [`allphotons_drivers::model::superk`], the same
//! one the drivers' `FakeSuperK` runs: every register, refusal and fault reply is its. What this
//! module adds is the state it runs over ([`OpticsLaser`]: emission, interlock, watchdog, power,
//! RF and channel 0 are the [`SimOptics`] the simulated camera sees, through [`SimSource`]'s
//! `Laser`/`Aotf`), the real-time clock of [`super::Emulator`] (the watchdog trips on
//! [`Protocol::tick`]) and the emulator's fault plan ([`Faults`]: a stall or a disconnect
//! halts the bytes received, the others become the machine's [`Handling`]). Channel 0 is the
//! one the simulated camera sees; channels 1-7 are register contents of the machine.

use std::time::Duration;

use allphotons_drivers::codec::interbus::{rf, superk, InterlockState, MsgType};
use allphotons_drivers::device::{Aotf, Interlock, Laser};
use allphotons_drivers::model::superk::{Handling, SuperKMachine, SuperKState, SuperKUnit};

use super::{Fault, Faults, Output, Protocol};
use crate::rig::{SimOptics, SimSource};

/// Addresses and the crystal fitted to the SELECT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NktConfig {
    /// Main module address (A.6 [C2]: 0x0F).
    pub laser: u8,
    /// RF driver address (A.6 [C]: 0x10 + rotary switch).
    pub rf: u8,
    /// The connected crystal's wavelength range, nm.
    pub crystal_nm: (f64, f64),
}

impl Default for NktConfig {
    /// The default addresses and a 500-900 nm crystal.
    fn default() -> Self {
        NktConfig {
            laser: superk::ADDRESS,
            rf: rf::ADDRESS,
            crystal_nm: (500.0, 900.0),
        }
    }
}

impl NktConfig {
    /// The bus unit the machine serves.
    fn unit(&self) -> SuperKUnit {
        let (lo, hi) = self.crystal_nm;
        SuperKUnit {
            laser: self.laser,
            rf: self.rf,
            crystal_pm: ((lo * 1e3).round() as u32, (hi * 1e3).round() as u32),
            ..SuperKUnit::default()
        }
    }
}

/// The interlock read-back code for an open interlock's reason text (A.9 MSB codes).
fn open_code(reason: &str) -> u8 {
    let r = reason.to_ascii_lowercase();
    if r.contains("key") {
        1
    } else if r.contains("door") {
        2
    } else if r.contains("power") {
        6
    } else {
        4
    }
}

fn interlock_state(i: &Interlock) -> InterlockState {
    match i {
        Interlock::Ok => InterlockState::Ok,
        Interlock::NeedsReset => InterlockState::WaitingForReset,
        Interlock::Open { reason } => InterlockState::Open {
            reason: open_code(reason),
        },
    }
}

/// The SuperK machine's state as the simulated rig holds it: [`SimOptics`], changed through
/// the simulated source's `Laser` and `Aotf` (so their range checks and the emission count
/// apply) and read from its snapshot.
#[derive(Debug)]
pub struct OpticsLaser {
    optics: SimOptics,
    source: SimSource,
}

impl SuperKState for OpticsLaser {
    fn emission(&self) -> bool {
        self.optics.emission()
    }
    fn set_emission(&mut self, on: bool) -> bool {
        self.source.set_emission(on).is_ok()
    }
    fn interlock(&self) -> InterlockState {
        interlock_state(&self.optics.snapshot().interlock)
    }
    fn relays_off(&mut self) {
        self.optics.interlock_relays_off();
    }
    fn reset_interlock(&mut self) {
        // The simulated source's reset only clears "waiting for reset" and never fails.
        let _ = self.source.reset_interlock();
    }
    fn watchdog(&self) -> Duration {
        self.optics.snapshot().watchdog
    }
    fn set_watchdog(&mut self, interval: Duration) {
        // Setting the simulated watchdog never fails.
        let _ = self.source.set_watchdog(interval);
    }
    fn feed_watchdog(&mut self, now: Duration) {
        self.optics.feed_watchdog(now);
    }
    fn power_permille(&self) -> u16 {
        (self.optics.snapshot().power_percent * 10.0).round() as u16
    }
    fn set_power_permille(&mut self, permille: u16) -> bool {
        self.source.set_power(f64::from(permille) / 10.0).is_ok()
    }
    fn rf(&self) -> bool {
        self.optics.snapshot().rf
    }
    fn set_rf(&mut self, on: bool) -> bool {
        self.source.set_rf(on).is_ok()
    }
    fn set_wavelength_0(&mut self, pm: u32) -> bool {
        self.source.set_wavelength(0, f64::from(pm) / 1e3).is_ok()
    }
    fn set_amplitude_0(&mut self, permille: u16) -> bool {
        self.source
            .set_amplitude(0, f64::from(permille) / 10.0)
            .is_ok()
    }
}

/// The SuperK + SELECT emulator.
#[derive(Debug)]
pub struct SuperKEmulator {
    machine: SuperKMachine<OpticsLaser>,
    faults: Faults,
}

impl SuperKEmulator {
    /// An emulator driving `optics` (keep a clone to watch the laser), with `faults`.
    pub fn new(cfg: NktConfig, optics: SimOptics, faults: Faults) -> Self {
        let state = OpticsLaser {
            source: SimSource::new(optics.clone()),
            optics,
        };
        SuperKEmulator {
            machine: SuperKMachine::new(cfg.unit(), state),
            faults,
        }
    }
}

impl Protocol for SuperKEmulator {
    fn name(&self) -> &'static str {
        "nkt"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.machine.inbox.push(bytes);
        while let Some(t) = self.machine.inbox.next_request() {
            if !self.machine.addressed(&t) {
                continue; // nobody at that address
            }
            let fault = self.faults.take();
            if !out.apply(fault) {
                // A stall or a disconnect: this request and the rest of the bytes are lost
                // (and feed no watchdog).
                self.machine.inbox.clear();
                break;
            }
            let handling = match fault {
                Some(Fault::Busy) => Handling::Refuse(MsgType::Busy),
                Some(Fault::Nack) => Handling::Refuse(MsgType::Nack),
                Some(Fault::DropReply) => Handling::DropReply,
                Some(Fault::CorruptReply) => Handling::CorruptReply,
                _ => Handling::Answer,
            };
            out.bytes.extend(self.machine.answer(&t, now, handling));
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        self.machine.state.optics.tick(now);
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::SourceConfig;
    use allphotons_drivers::codec::interbus::{generic, Telegram, HOST};

    fn emu() -> (SuperKEmulator, SimOptics, Faults) {
        let optics = SimOptics::new(SourceConfig::default());
        let faults = Faults::none();
        let e = SuperKEmulator::new(NktConfig::default(), optics.clone(), faults.clone());
        (e, optics, faults)
    }

    fn tg(dest: u8, kind: MsgType, register: u8, data: &[u8]) -> Vec<u8> {
        Telegram {
            dest,
            src: HOST,
            kind,
            register,
            data: data.to_vec(),
        }
        .to_bytes()
    }

    fn reply(out: &Output) -> Telegram {
        Telegram::decode(&out.bytes).unwrap()
    }

    const S: fn(u64) -> Duration = Duration::from_secs;

    #[test]
    fn the_worked_telegrams_of_protocols_md_a11_are_answered_byte_exactly() {
        let (mut e, optics, _) = emu();
        // emission on: 0D 0F A2 05 30 03 BC E1 0A; reply ACK from 0x0F to 0xA2.
        let on = [0x0D, 0x0F, 0xA2, 0x05, 0x30, 0x03, 0xBC, 0xE1, 0x0A];
        let out = e.receive(&on, S(0));
        let ack = Telegram {
            dest: 0xA2,
            src: 0x0F,
            kind: MsgType::Ack,
            register: 0x30,
            data: vec![],
        };
        assert_eq!(out.bytes, ack.to_bytes());
        assert!(optics.emission());
        // read status: 0D 0F A2 04 66 C7 B6 0A -> DATAGRAM, 2 bytes, emission bit set.
        let out = e.receive(&[0x0D, 0x0F, 0xA2, 0x04, 0x66, 0xC7, 0xB6, 0x0A], S(0));
        let r = reply(&out);
        assert_eq!(
            (r.kind, r.register, r.data),
            (MsgType::Datagram, 0x66, vec![1, 0])
        );
        // ch0 wavelength = 628.000 nm: 0D 10 A2 05 90 20 95 09 00 E3 CC 0A.
        let wl = [
            0x0D, 0x10, 0xA2, 0x05, 0x90, 0x20, 0x95, 0x09, 0x00, 0xE3, 0xCC, 0x0A,
        ];
        assert_eq!(reply(&e.receive(&wl, S(0))).kind, MsgType::Ack);
        assert_eq!(optics.snapshot().wavelength_nm, 628.0);
        // emission off: 0D 0F A2 05 30 00 8C 82 0A.
        let off = [0x0D, 0x0F, 0xA2, 0x05, 0x30, 0x00, 0x8C, 0x82, 0x0A];
        assert_eq!(reply(&e.receive(&off, S(0))).kind, MsgType::Ack);
        assert!(!optics.emission());
    }

    #[test]
    fn registers_map_onto_the_simulated_source() {
        let (mut e, optics, _) = emu();
        let w = |e: &mut SuperKEmulator, m, r, d: &[u8]| {
            reply(&e.receive(&tg(m, MsgType::Write, r, d), S(0))).kind
        };
        assert_eq!(w(&mut e, 0x0F, superk::POWER, &[0x90, 0x01]), MsgType::Ack); // 400 = 40 %
        assert_eq!(
            w(&mut e, 0x10, rf::AMPLITUDE_0, &[0xF4, 0x01]),
            MsgType::Ack
        ); // 50 %
        assert_eq!(w(&mut e, 0x10, rf::RF_POWER, &[1]), MsgType::Ack);
        assert_eq!(
            w(
                &mut e,
                0x10,
                rf::WAVELENGTH_0 + 3,
                &700_000u32.to_le_bytes()
            ),
            MsgType::Ack
        );
        let s = optics.snapshot();
        assert_eq!(
            (s.power_percent, s.amplitude_percent, s.rf),
            (40.0, 50.0, true)
        );
        assert_eq!(s.wavelength_nm, 700.0, "channel 3 does not move channel 0");
        let r = reply(&e.receive(&tg(0x10, MsgType::Read, rf::WAVELENGTH_0 + 3, &[]), S(0)));
        assert_eq!(r.data, 700_000u32.to_le_bytes());
        let r = reply(&e.receive(&tg(0x10, MsgType::Read, rf::MIN_WAVELENGTH, &[]), S(0)));
        assert_eq!(r.data, 500_000u32.to_le_bytes());
        // Out of the crystal's range, power over 100 %, unknown and read-only registers: NACK.
        assert_eq!(
            w(&mut e, 0x10, rf::WAVELENGTH_0, &950_000u32.to_le_bytes()),
            MsgType::Nack
        );
        assert_eq!(
            w(&mut e, 0x0F, superk::POWER, &1001u16.to_le_bytes()),
            MsgType::Nack
        );
        assert_eq!(w(&mut e, 0x0F, 0x99, &[1]), MsgType::Nack);
        assert_eq!(w(&mut e, 0x0F, generic::MODULE_TYPE, &[1]), MsgType::Nack);
        // Nobody at 0x20: no answer at all.
        assert!(e
            .receive(&tg(0x20, MsgType::Read, 0x61, &[]), S(0))
            .bytes
            .is_empty());
    }

    #[test]
    fn interlock_open_nacks_emission_and_relays_off_waits_for_a_reset() {
        let (mut e, optics, _) = emu();
        optics.set_interlock(Interlock::Open {
            reason: "door switch".into(),
        });
        let on = tg(0x0F, MsgType::Write, superk::EMISSION, &[3]);
        assert_eq!(reply(&e.receive(&on, S(0))).kind, MsgType::Nack);
        assert!(!optics.emission());
        let r = reply(&e.receive(&tg(0x0F, MsgType::Read, superk::INTERLOCK, &[]), S(0)));
        assert_eq!(r.data, vec![0, 2], "LSB 0 open, MSB 2 door (A.9)");
        optics.set_interlock(Interlock::Ok);
        assert_eq!(reply(&e.receive(&on, S(0))).kind, MsgType::Ack);
        let relays_off = tg(0x0F, MsgType::Write, superk::INTERLOCK, &[0, 0]);
        assert_eq!(reply(&e.receive(&relays_off, S(0))).kind, MsgType::Ack);
        assert!(!optics.emission());
        let st = reply(&e.receive(&tg(0x0F, MsgType::Read, generic::STATUS, &[]), S(0)));
        assert_eq!(st.data, superk::STATUS_INTERLOCK_OFF.to_le_bytes());
        let reset = tg(0x0F, MsgType::Write, superk::INTERLOCK, &[1, 0]);
        assert_eq!(reply(&e.receive(&reset, S(0))).kind, MsgType::Ack);
        assert_eq!(optics.snapshot().interlock, Interlock::Ok);
    }

    #[test]
    fn the_watchdog_switches_emission_off_when_the_main_module_hears_nothing() {
        let (mut e, optics, _) = emu();
        e.receive(&tg(0x0F, MsgType::Write, superk::WATCHDOG, &[2]), S(10));
        e.receive(&tg(0x0F, MsgType::Write, superk::EMISSION, &[3]), S(10));
        e.tick(S(12));
        assert!(optics.emission(), "2 s is within the interval");
        // Traffic to the RF driver does not count (F.1 [I]).
        e.receive(&tg(0x10, MsgType::Read, rf::RF_POWER, &[]), S(12));
        e.receive(&tg(0x0F, MsgType::Read, generic::STATUS, &[]), S(12));
        e.tick(S(14));
        assert!(optics.emission());
        e.tick(S(15));
        assert!(!optics.emission());
        assert_eq!(optics.snapshot().watchdog_trips, 1);
    }

    #[test]
    fn faults_busy_nack_drop_corrupt_stall_and_disconnect() {
        let (mut e, optics, faults) = emu();
        let on = tg(0x0F, MsgType::Write, superk::EMISSION, &[3]);
        faults.next(Fault::Busy).next(Fault::Nack);
        assert_eq!(reply(&e.receive(&on, S(0))).kind, MsgType::Busy);
        assert_eq!(reply(&e.receive(&on, S(0))).kind, MsgType::Nack);
        assert!(!optics.emission(), "BUSY and NACK carry nothing out");
        faults.next(Fault::DropReply);
        assert!(e.receive(&on, S(0)).bytes.is_empty());
        assert!(
            optics.emission(),
            "a dropped reply still carried the request out"
        );
        faults.next(Fault::CorruptReply);
        let out = e.receive(&tg(0x0F, MsgType::Write, superk::EMISSION, &[0]), S(0));
        let err = Telegram::decode(&out.bytes).unwrap_err();
        assert!(err.to_string().contains("CRC mismatch"), "{err}");
        assert!(!optics.emission());
        // A stall swallows its request and the rest of the bytes.
        faults.next(Fault::Stall(Duration::from_millis(300)));
        let two = [on.clone(), on.clone()].concat();
        let out = e.receive(&two, S(0));
        assert_eq!(out.stall, Some(Duration::from_millis(300)));
        assert!(out.bytes.is_empty());
        assert!(!optics.emission());
        faults.next(Fault::Disconnect);
        let out = e.receive(&on, S(0));
        assert!(out.disconnect && out.bytes.is_empty());
        assert_eq!(faults.requests(), 6);
    }

    /// The fake the drivers are tested against and this emulator are one machine: the same
    /// telegrams, faults and interlock states get the same bytes back.
    #[test]
    fn the_drivers_fake_and_the_emulator_answer_every_telegram_alike() {
        use allphotons_drivers::testing::{FakeSuperK, Fault as FakeFault, SerialDevice};
        let (mut e, optics, faults) = emu();
        let mut fake = FakeSuperK::new();
        let (l, r) = (superk::ADDRESS, rf::ADDRESS);
        // Each request, with the fault aimed at it (the emulator's and the fake's name for it).
        type Step = (Vec<u8>, Option<(Fault, FakeFault)>);
        let script: Vec<Step> = vec![
            (tg(l, MsgType::Read, generic::MODULE_TYPE, &[]), None),
            (tg(r, MsgType::Read, generic::SERIAL_NUMBER, &[]), None),
            (tg(l, MsgType::Write, superk::WATCHDOG, &[2]), None),
            (tg(l, MsgType::Read, superk::WATCHDOG, &[]), None),
            (tg(l, MsgType::Write, superk::EMISSION, &[3]), None),
            (tg(l, MsgType::Write, superk::EMISSION, &[1]), None),
            (tg(l, MsgType::Read, generic::STATUS, &[]), None),
            (
                tg(l, MsgType::Write, superk::POWER, &400u16.to_le_bytes()),
                None,
            ),
            (
                tg(l, MsgType::Write, superk::POWER, &1001u16.to_le_bytes()),
                None,
            ),
            (tg(l, MsgType::Read, superk::POWER, &[]), None),
            (tg(l, MsgType::Write, generic::MODULE_TYPE, &[1]), None),
            (tg(l, MsgType::Read, 0x99, &[]), None),
            (tg(r, MsgType::Write, rf::RF_POWER, &[1]), None),
            (
                tg(
                    r,
                    MsgType::Write,
                    rf::WAVELENGTH_0 + 3,
                    &700_000u32.to_le_bytes(),
                ),
                None,
            ),
            (
                tg(
                    r,
                    MsgType::Write,
                    rf::WAVELENGTH_0,
                    &950_000u32.to_le_bytes(),
                ),
                None,
            ),
            (tg(r, MsgType::Read, rf::WAVELENGTH_0 + 3, &[]), None),
            (
                tg(r, MsgType::Write, rf::AMPLITUDE_0, &500u16.to_le_bytes()),
                None,
            ),
            (tg(r, MsgType::Read, rf::MAX_WAVELENGTH, &[]), None),
            (tg(0x20, MsgType::Read, generic::STATUS, &[]), None),
            (
                tg(l, MsgType::Write, superk::POWER, &100u16.to_le_bytes()),
                Some((Fault::Busy, FakeFault::Busy)),
            ),
            (
                tg(l, MsgType::Read, superk::POWER, &[]),
                Some((Fault::Nack, FakeFault::Nack)),
            ),
            (
                tg(l, MsgType::Write, superk::POWER, &200u16.to_le_bytes()),
                Some((Fault::DropReply, FakeFault::DropReply)),
            ),
            (
                tg(l, MsgType::Read, superk::POWER, &[]),
                Some((Fault::CorruptReply, FakeFault::CorruptReply)),
            ),
            (tg(l, MsgType::Write, superk::INTERLOCK, &[0, 0]), None),
            (tg(l, MsgType::Read, generic::STATUS, &[]), None),
            (tg(l, MsgType::Read, superk::INTERLOCK, &[]), None),
            (tg(l, MsgType::Write, superk::EMISSION, &[3]), None),
            (tg(l, MsgType::Write, superk::INTERLOCK, &[1, 0]), None),
            (tg(l, MsgType::Write, superk::EMISSION, &[3]), None),
        ];
        for (i, (request, fault)) in script.iter().enumerate() {
            if let Some((emu_fault, fake_fault)) = fault {
                faults.next(*emu_fault);
                fake.faults.push_back(*fake_fault);
            }
            let emulated = e.receive(request, S(0)).bytes;
            assert_eq!(fake.receive(request), emulated, "request {i}");
            assert_eq!(fake.emission(), optics.emission(), "request {i}");
        }
        // An open circuit reads alike (A.9: low byte 0, high byte 2 for the door; status
        // "interlock off" and "loop open"), and NACKs emission on alike.
        optics.set_interlock(Interlock::Open {
            reason: "door switch".into(),
        });
        fake.set_interlock(InterlockState::Open { reason: 2 });
        for request in [
            tg(l, MsgType::Read, superk::INTERLOCK, &[]),
            tg(l, MsgType::Read, generic::STATUS, &[]),
            tg(l, MsgType::Write, superk::INTERLOCK, &[1, 0]),
            tg(l, MsgType::Write, superk::EMISSION, &[3]),
        ] {
            assert_eq!(fake.receive(&request), e.receive(&request, S(0)).bytes);
        }
        assert!(!fake.emission() && !optics.emission());
        // The watchdog (2 s, last fed at 0) trips on both clocks alike.
        optics.set_interlock(Interlock::Ok);
        fake.set_interlock(InterlockState::Ok);
        let on = tg(l, MsgType::Write, superk::EMISSION, &[3]);
        assert_eq!(fake.receive(&on), e.receive(&on, S(0)).bytes);
        assert!(fake.emission() && optics.emission());
        fake.advance(S(2));
        e.tick(S(2));
        assert!(
            fake.emission() && optics.emission(),
            "2 s is within the interval"
        );
        fake.advance(S(1));
        e.tick(S(3));
        assert!(!fake.emission() && !optics.emission());
    }
}
