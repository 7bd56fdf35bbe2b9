//! NKT Interbus emulator: a SuperK EXTREME main module and a SuperK SELECT RF driver on one
//! bus (`docs/protocols.md` A, F), over the simulated source's state
//! ([`crate::rig::SimOptics`]).
//!
//! Registers served (A.8-A.10): module type, serial number, status bits and error code on both
//! modules; emission (0 = off, 3 = on), interlock (read-back per A.9, write > 0 resets a
//! closed interlock, write 0 switches the relays off), watchdog interval and power setpoint on
//! the main module; RF power, the crystal's wavelength range and wavelength / amplitude of
//! channels 0-7 on the RF driver. Channel 0 is the one the simulated camera sees (its
//! wavelength and amplitude go to `SimOptics`); channels 1-7 are kept as register contents.
//!
//! Behaviour that docs/protocols.md marks as inferred [I]: emission on with the interlock not OK is
//! answered NACK; writes to read-only or unknown registers and values out of range are NACKed;
//! only telegrams addressed to the main module feed the watchdog (F.1); the emulator accepts
//! any source address (A.6).

use std::collections::BTreeMap;
use std::time::Duration;

use allphotons_drivers::codec::interbus::{
    generic, le_u16, le_u32, rf, superk, InterbusFramer, InterlockState, MsgType, Telegram,
};
use allphotons_drivers::codec::RxBuffer;
use allphotons_drivers::device::{Aotf, Interlock, Laser};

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

/// The SuperK + SELECT emulator.
#[derive(Debug)]
pub struct SuperKEmulator {
    cfg: NktConfig,
    optics: SimOptics,
    source: SimSource,
    faults: Faults,
    /// RF-driver channel registers (wavelength pm, amplitude 0.1 %), as written.
    channels: BTreeMap<u8, (u32, u16)>,
    rx: RxBuffer,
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

impl SuperKEmulator {
    /// An emulator driving `optics` (keep a clone to watch the laser), with `faults`.
    pub fn new(cfg: NktConfig, optics: SimOptics, faults: Faults) -> Self {
        SuperKEmulator {
            cfg,
            source: SimSource::new(optics.clone()),
            optics,
            faults,
            channels: (0..rf::CHANNELS as u8).map(|c| (c, (0, 0))).collect(),
            rx: RxBuffer::new(),
        }
    }

    fn crystal_pm(&self) -> (u32, u32) {
        let (lo, hi) = self.cfg.crystal_nm;
        ((lo * 1e3).round() as u32, (hi * 1e3).round() as u32)
    }

    fn status_bits(&self, module: u8) -> u16 {
        let s = self.optics.snapshot();
        if module == self.cfg.laser {
            let mut bits = u16::from(s.emission) * superk::STATUS_EMISSION;
            match s.interlock {
                Interlock::Ok => {}
                Interlock::NeedsReset => bits |= superk::STATUS_INTERLOCK_OFF,
                Interlock::Open { .. } => {
                    bits |= superk::STATUS_INTERLOCK_OFF | superk::STATUS_INTERLOCK_LOOP
                }
            }
            bits
        } else {
            u16::from(s.rf)
        }
    }

    /// The register's content, or `None` if there is no such readable register.
    fn read(&self, module: u8, register: u8) -> Option<Vec<u8>> {
        let s = self.optics.snapshot();
        let laser = module == self.cfg.laser;
        Some(match register {
            generic::MODULE_TYPE => vec![if laser { 0x60 } else { 0x66 }],
            generic::SERIAL_NUMBER => if laser { "EMU-SK-0001" } else { "EMU-RF-0001" }
                .as_bytes()
                .to_vec(),
            generic::STATUS => self.status_bits(module).to_le_bytes().to_vec(),
            generic::ERROR_CODE => vec![0],
            superk::EMISSION if laser => {
                vec![if s.emission { superk::EMISSION_ON } else { 0 }]
            }
            superk::INTERLOCK if laser => interlock_state(&s.interlock)
                .to_register()
                .to_le_bytes()
                .to_vec(),
            superk::WATCHDOG if laser => vec![s.watchdog.as_secs().min(255) as u8],
            superk::POWER if laser => ((s.power_percent * 10.0).round() as u16)
                .to_le_bytes()
                .to_vec(),
            rf::RF_POWER if !laser => vec![u8::from(s.rf)],
            rf::MIN_WAVELENGTH if !laser => self.crystal_pm().0.to_le_bytes().to_vec(),
            rf::MAX_WAVELENGTH if !laser => self.crystal_pm().1.to_le_bytes().to_vec(),
            r if !laser && (rf::WAVELENGTH_0..rf::WAVELENGTH_0 + 8).contains(&r) => self.channels
                [&(r - rf::WAVELENGTH_0)]
                .0
                .to_le_bytes()
                .to_vec(),
            r if !laser && (rf::AMPLITUDE_0..rf::AMPLITUDE_0 + 8).contains(&r) => self.channels
                [&(r - rf::AMPLITUDE_0)]
                .1
                .to_le_bytes()
                .to_vec(),
            _ => return None,
        })
    }

    /// Carries out a WRITE; `false` means NACK.
    fn write(&mut self, module: u8, register: u8, data: &[u8]) -> bool {
        let laser = module == self.cfg.laser;
        match register {
            superk::EMISSION if laser => match data {
                [superk::EMISSION_ON] => self.source.set_emission(true).is_ok(),
                [0] => self.source.set_emission(false).is_ok(),
                _ => false,
            },
            superk::INTERLOCK if laser => match le_u16(data) {
                Some(0) => {
                    self.optics.interlock_relays_off();
                    true
                }
                // A reset only clears "waiting for reset"; an open chain stays open (A.9 [C]).
                Some(_) => self.source.reset_interlock().is_ok(),
                None => false,
            },
            superk::WATCHDOG if laser => match data {
                [s] => self
                    .source
                    .set_watchdog(Duration::from_secs(u64::from(*s)))
                    .is_ok(),
                _ => false,
            },
            superk::POWER if laser => match le_u16(data) {
                Some(p) if p <= 1000 => self.source.set_power(f64::from(p) / 10.0).is_ok(),
                _ => false,
            },
            rf::RF_POWER if !laser => match data {
                [v @ (0 | 1)] => self.source.set_rf(*v == 1).is_ok(),
                _ => false,
            },
            r if !laser && (rf::WAVELENGTH_0..rf::WAVELENGTH_0 + 8).contains(&r) => {
                let ch = r - rf::WAVELENGTH_0;
                let (lo, hi) = self.crystal_pm();
                match le_u32(data) {
                    Some(pm) if (lo..=hi).contains(&pm) => {
                        if ch == 0 && self.source.set_wavelength(0, f64::from(pm) / 1e3).is_err() {
                            return false;
                        }
                        if let Some(c) = self.channels.get_mut(&ch) {
                            c.0 = pm;
                        }
                        true
                    }
                    _ => false,
                }
            }
            r if !laser && (rf::AMPLITUDE_0..rf::AMPLITUDE_0 + 8).contains(&r) => {
                let ch = r - rf::AMPLITUDE_0;
                match le_u16(data) {
                    Some(a) if a <= 1000 => {
                        if ch == 0 && self.source.set_amplitude(0, f64::from(a) / 10.0).is_err() {
                            return false;
                        }
                        if let Some(c) = self.channels.get_mut(&ch) {
                            c.1 = a;
                        }
                        true
                    }
                    _ => false,
                }
            }
            _ => false,
        }
    }

    fn execute(&mut self, t: &Telegram) -> (MsgType, Vec<u8>) {
        match t.kind {
            MsgType::Read => match self.read(t.dest, t.register) {
                Some(d) => (MsgType::Datagram, d),
                None => (MsgType::Nack, vec![]),
            },
            MsgType::Write if self.write(t.dest, t.register, &t.data) => (MsgType::Ack, vec![]),
            _ => (MsgType::Nack, vec![]),
        }
    }

    /// Handles one telegram; returns its reply bytes (empty for none).
    fn handle(&mut self, t: &Telegram, now: Duration, out: &mut Output) -> Vec<u8> {
        let fault = self.faults.take();
        if !out.apply(fault) {
            return Vec::new();
        }
        if t.dest == self.cfg.laser {
            self.optics.feed_watchdog(now);
        }
        let (kind, data) = match fault {
            Some(Fault::Busy) => (MsgType::Busy, vec![]),
            Some(Fault::Nack) => (MsgType::Nack, vec![]),
            _ => self.execute(t),
        };
        let reply = Telegram {
            dest: t.src,
            src: t.dest,
            kind,
            register: t.register,
            data,
        };
        let mut wire = reply.to_bytes();
        match fault {
            Some(Fault::DropReply) => Vec::new(),
            Some(Fault::CorruptReply) => {
                // Flip the CRC's low byte (just before EOT), keeping it clear of the framing
                // bytes so the damage shows as a CRC mismatch and not as a framing error.
                let i = wire.len() - 2;
                wire[i] ^= 0x01;
                if matches!(wire[i], 0x0A | 0x0D | 0x5E) {
                    wire[i] ^= 0x03;
                }
                wire
            }
            _ => wire,
        }
    }
}

impl Protocol for SuperKEmulator {
    fn name(&self) -> &'static str {
        "nkt"
    }

    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.rx.push(bytes);
        while let Some(frame) = self.rx.pop_frame::<InterbusFramer>() {
            // A damaged request is ignored, as a module that cannot read it does (A.7).
            let Ok(t) = Telegram::decode(&frame) else {
                continue;
            };
            if t.dest != self.cfg.laser && t.dest != self.cfg.rf {
                continue; // nobody at that address
            }
            let reply = self.handle(&t, now, &mut out);
            out.bytes.extend(reply);
            if out.halted() {
                self.rx.clear();
                break;
            }
        }
        out
    }

    fn tick(&mut self, now: Duration) -> Vec<u8> {
        self.optics.tick(now);
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::SourceConfig;
    use allphotons_drivers::codec::interbus::HOST;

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
}
