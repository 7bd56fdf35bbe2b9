//! The SuperK EXTREME + SELECT RF driver state machine (NKT Interbus, `docs/protocols.md` A,
//! F), shared by the in-memory fake `crate::testing::FakeSuperK` (feature `testing`, on a clock
//! advanced by hand) and the real-time emulator `allphotons_sim_devices::emu::nkt` (on a pty,
//! over the simulated optics).
//!
//! [`SuperKMachine`] is everything a client can tell from the bus: which telegrams are read
//! (damaged ones are ignored), which modules answer, the registers and their replies, which
//! writes are refused and what a fault does to a reply. The device state behind it (emission,
//! interlock, watchdog, power, the RF and channel 0 of the SELECT, the light the rig sees) is a
//! [`SuperKState`]: [`BenchLaser`] (plain values on a hand-advanced clock) for the fake, the
//! simulated source for the emulator. Both wrappers
//! keep their own fault plan and hand each request's [`Handling`] to
//! [`SuperKMachine::answer`].
//!
//! Registers served (A.8-A.10): module type, serial number, status bits and error code on both
//! modules; emission (0 = off, 3 = on), interlock (read-back per A.9, a write > 0 resets a
//! circuit waiting for a reset, a write of 0 switches the relays off), watchdog interval and
//! power setpoint on the main module; RF power, the crystal's range and the wavelength and
//! amplitude of channels 0-7 on the RF driver. Status bits (A.9): emission, interlock off
//! (relays off, waiting for a reset or open) and interlock loop open.
//!
//! Inferred [I] (docs/protocols.md marks them so): emission on with the interlock not OK is
//! answered NACK; writes to read-only or unknown registers and values out of range are NACKed;
//! only telegrams addressed to the main module feed the watchdog (F.1); any source address is
//! answered (A.6).

use std::time::Duration;

use crate::codec::interbus::{
    generic, le_u16, le_u32, rf, superk, InterlockState, MsgType, Telegram,
};
use crate::model::Inbox;

/// The device state behind a [`SuperKMachine`]: what the laser and the SELECT do, as the
/// light and the safety chain see it. Setters return `false` when the device refuses.
pub trait SuperKState {
    /// Whether the laser emits.
    fn emission(&self) -> bool;
    /// Switches emission; `false` (nothing changed) for on while the interlock is not OK.
    fn set_emission(&mut self, on: bool) -> bool;
    /// The interlock as register `0x32` reads it back.
    fn interlock(&self) -> InterlockState;
    /// A write of 0 to the interlock register: the relays off, emission off, waiting for a
    /// reset.
    fn relays_off(&mut self);
    /// A write > 0: a circuit waiting for a reset is OK again; an open circuit stays open.
    fn reset_interlock(&mut self);
    /// The emission watchdog's interval (zero: off).
    fn watchdog(&self) -> Duration;
    /// Sets the watchdog's interval.
    fn set_watchdog(&mut self, interval: Duration);
    /// A telegram reached the main module at `now` (the watchdog is fed).
    fn feed_watchdog(&mut self, now: Duration);
    /// The power setpoint, 0.1 % (0-1000).
    fn power_permille(&self) -> u16;
    /// Sets the power setpoint (0-1000, checked by the machine).
    fn set_power_permille(&mut self, permille: u16) -> bool;
    /// Whether the SELECT's RF is on.
    fn rf(&self) -> bool;
    /// Switches the RF.
    fn set_rf(&mut self, on: bool) -> bool;
    /// Channel 0's wavelength, pm (inside the crystal's range, checked by the machine): the
    /// channel the light goes through.
    fn set_wavelength_0(&mut self, pm: u32) -> bool;
    /// Channel 0's amplitude, 0.1 % (0-1000, checked by the machine).
    fn set_amplitude_0(&mut self, permille: u16) -> bool;
}

/// What a bus unit is: addresses, module types and the SELECT's crystal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SuperKUnit {
    /// Main module address (A.6 [C2]: 0x0F).
    pub laser: u8,
    /// RF driver address (A.6 [C]: 0x10 + rotary switch).
    pub rf: u8,
    /// The main module's type register (A.8: 0x60 SuperK EXTREME / FIANIUM).
    pub laser_type: u8,
    /// The RF driver's type register (A.8: 0x66).
    pub rf_type: u8,
    /// Whether the main module has the emission watchdog register (`0x36`); `false` models a
    /// module that NACKs it, which the driver must refuse to run.
    pub watchdog_register: bool,
    /// The connected crystal's range, pm.
    pub crystal_pm: (u32, u32),
}

impl Default for SuperKUnit {
    /// The default addresses and types, a watchdog, a 500-900 nm crystal.
    fn default() -> Self {
        SuperKUnit {
            laser: superk::ADDRESS,
            rf: rf::ADDRESS,
            laser_type: 0x60,
            rf_type: 0x66,
            watchdog_register: true,
            crystal_pm: (500_000, 900_000),
        }
    }
}

/// How one request is handled, as the wrapper's fault plan decides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handling {
    /// Carry it out and answer.
    Answer,
    /// Carry it out and send no reply.
    DropReply,
    /// Carry it out and damage the reply's CRC.
    CorruptReply,
    /// Answer with this message type (BUSY, CRC error, NACK) without carrying it out.
    Refuse(MsgType),
}

/// The SuperK + SELECT on one bus, over a device state `S`.
#[derive(Debug)]
pub struct SuperKMachine<S> {
    /// Addresses, types, crystal.
    pub unit: SuperKUnit,
    /// The device state.
    pub state: S,
    /// RF-driver channel registers (wavelength pm, amplitude 0.1 %), as written.
    channels: [(u32, u16); rf::CHANNELS],
    /// Telegrams received (a damaged one is skipped, as a module that cannot read a
    /// request ignores it, A.7).
    pub inbox: Inbox<Telegram>,
}

/// The main module's and the RF driver's serial numbers (register `0x65`).
pub const SERIAL_NUMBERS: (&str, &str) = ("EMU-SK-0001", "EMU-RF-0001");

impl<S: SuperKState> SuperKMachine<S> {
    /// A unit over `state`, every channel at 0.
    pub fn new(unit: SuperKUnit, state: S) -> Self {
        SuperKMachine {
            unit,
            state,
            channels: [(0, 0); rf::CHANNELS],
            inbox: Inbox::new(),
        }
    }

    /// Whether a module of the unit answers `t` (nobody answers any other address).
    pub fn addressed(&self, t: &Telegram) -> bool {
        t.dest == self.unit.laser || t.dest == self.unit.rf
    }

    fn status_bits(&self, module: u8) -> u16 {
        if module != self.unit.laser {
            return u16::from(self.state.rf());
        }
        let mut bits = u16::from(self.state.emission()) * superk::STATUS_EMISSION;
        match self.state.interlock() {
            InterlockState::Ok => {}
            InterlockState::Open { .. } => {
                bits |= superk::STATUS_INTERLOCK_OFF | superk::STATUS_INTERLOCK_LOOP
            }
            _ => bits |= superk::STATUS_INTERLOCK_OFF,
        }
        bits
    }

    /// What a READ of `register` on `module` answers; `None`: NACK (no such readable
    /// register).
    pub fn read(&self, module: u8, register: u8) -> Option<Vec<u8>> {
        let s = &self.state;
        let laser = module == self.unit.laser;
        Some(match register {
            generic::MODULE_TYPE => vec![if laser {
                self.unit.laser_type
            } else {
                self.unit.rf_type
            }],
            generic::SERIAL_NUMBER => if laser {
                SERIAL_NUMBERS.0
            } else {
                SERIAL_NUMBERS.1
            }
            .as_bytes()
            .to_vec(),
            generic::STATUS => self.status_bits(module).to_le_bytes().to_vec(),
            generic::ERROR_CODE => vec![0],
            superk::EMISSION if laser => {
                vec![if s.emission() { superk::EMISSION_ON } else { 0 }]
            }
            superk::INTERLOCK if laser => s.interlock().to_register().to_le_bytes().to_vec(),
            superk::WATCHDOG if laser && self.unit.watchdog_register => {
                vec![s.watchdog().as_secs().min(255) as u8]
            }
            superk::POWER if laser => s.power_permille().to_le_bytes().to_vec(),
            rf::RF_POWER if !laser => vec![u8::from(s.rf())],
            rf::MIN_WAVELENGTH if !laser => self.unit.crystal_pm.0.to_le_bytes().to_vec(),
            rf::MAX_WAVELENGTH if !laser => self.unit.crystal_pm.1.to_le_bytes().to_vec(),
            r if !laser && channel(r, rf::WAVELENGTH_0).is_some() => self.channels
                [usize::from(r - rf::WAVELENGTH_0)]
            .0
            .to_le_bytes()
            .to_vec(),
            r if !laser && channel(r, rf::AMPLITUDE_0).is_some() => self.channels
                [usize::from(r - rf::AMPLITUDE_0)]
            .1
            .to_le_bytes()
            .to_vec(),
            _ => return None,
        })
    }

    /// Carries out a WRITE; `false`: NACK.
    fn write(&mut self, module: u8, register: u8, data: &[u8]) -> bool {
        let laser = module == self.unit.laser;
        let s = &mut self.state;
        match register {
            superk::EMISSION if laser => match data {
                [superk::EMISSION_ON] => s.set_emission(true),
                [0] => s.set_emission(false),
                _ => false,
            },
            superk::INTERLOCK if laser => match le_u16(data) {
                Some(0) => {
                    s.relays_off();
                    true
                }
                // A reset only clears "waiting for reset"; an open chain stays open (A.9 [C]).
                Some(_) => {
                    s.reset_interlock();
                    true
                }
                None => false,
            },
            superk::WATCHDOG if laser && self.unit.watchdog_register => match data {
                [secs] => {
                    s.set_watchdog(Duration::from_secs(u64::from(*secs)));
                    true
                }
                _ => false,
            },
            superk::POWER if laser => match le_u16(data) {
                Some(p) if p <= 1000 => s.set_power_permille(p),
                _ => false,
            },
            rf::RF_POWER if !laser => match data {
                [v @ (0 | 1)] => s.set_rf(*v == 1),
                _ => false,
            },
            r if !laser && channel(r, rf::WAVELENGTH_0).is_some() => {
                let ch = usize::from(r - rf::WAVELENGTH_0);
                let (lo, hi) = self.unit.crystal_pm;
                match le_u32(data) {
                    Some(pm) if (lo..=hi).contains(&pm) => {
                        if ch == 0 && !s.set_wavelength_0(pm) {
                            return false;
                        }
                        self.channels[ch].0 = pm;
                        true
                    }
                    _ => false,
                }
            }
            r if !laser && channel(r, rf::AMPLITUDE_0).is_some() => {
                let ch = usize::from(r - rf::AMPLITUDE_0);
                match le_u16(data) {
                    Some(a) if a <= 1000 => {
                        if ch == 0 && !s.set_amplitude_0(a) {
                            return false;
                        }
                        self.channels[ch].1 = a;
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

    /// Handles one telegram addressed to the unit, received at `now`; returns the reply's
    /// bytes (none for a dropped reply). A telegram to the main module feeds the watchdog,
    /// whatever the handling.
    pub fn answer(&mut self, t: &Telegram, now: Duration, handling: Handling) -> Vec<u8> {
        if t.dest == self.unit.laser {
            self.state.feed_watchdog(now);
        }
        let (kind, data) = match handling {
            Handling::Refuse(kind) => (kind, vec![]),
            _ => self.execute(t),
        };
        let mut wire = Telegram {
            dest: t.src,
            src: t.dest,
            kind,
            register: t.register,
            data,
        }
        .to_bytes();
        match handling {
            Handling::DropReply => Vec::new(),
            Handling::CorruptReply => {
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

/// The channel (0-7) of a per-channel register `r` of the block starting at `first`.
fn channel(r: u8, first: u8) -> Option<u8> {
    r.checked_sub(first)
        .filter(|&c| usize::from(c) < rf::CHANNELS)
}

/// A device state of plain values on a clock advanced by hand (the fake's).
#[derive(Debug, Clone, PartialEq)]
pub struct BenchLaser {
    /// Emission on.
    pub emission: bool,
    /// The interlock.
    pub interlock: InterlockState,
    /// Watchdog interval (zero: off).
    pub watchdog: Duration,
    /// Power setpoint, 0.1 %.
    pub power_permille: u16,
    /// The SELECT's RF on.
    pub rf: bool,
    /// The model's clock.
    pub now: Duration,
    /// When a telegram last reached the main module.
    pub last_fed: Duration,
    /// Times the watchdog switched emission off.
    pub watchdog_trips: u32,
}

impl Default for BenchLaser {
    /// Emission off, interlock OK, watchdog off, power 0, RF off, at time zero.
    fn default() -> Self {
        BenchLaser {
            emission: false,
            interlock: InterlockState::Ok,
            watchdog: Duration::ZERO,
            power_permille: 0,
            rf: false,
            now: Duration::ZERO,
            last_fed: Duration::ZERO,
            watchdog_trips: 0,
        }
    }
}

impl BenchLaser {
    /// Advances the clock; an armed watchdog not fed for longer than its interval switches
    /// emission off (F.1), as the simulated source's does.
    pub fn advance(&mut self, dt: Duration) {
        self.now += dt;
        let starved =
            !self.watchdog.is_zero() && self.now.saturating_sub(self.last_fed) > self.watchdog;
        if starved && self.emission {
            self.emission = false;
            self.watchdog_trips += 1;
        }
    }
}

impl SuperKState for BenchLaser {
    fn emission(&self) -> bool {
        self.emission
    }
    fn set_emission(&mut self, on: bool) -> bool {
        if on && self.interlock != InterlockState::Ok {
            return false;
        }
        self.emission = on;
        true
    }
    fn interlock(&self) -> InterlockState {
        self.interlock
    }
    fn relays_off(&mut self) {
        self.interlock = InterlockState::WaitingForReset;
        self.emission = false;
    }
    fn reset_interlock(&mut self) {
        if self.interlock == InterlockState::WaitingForReset {
            self.interlock = InterlockState::Ok;
        }
    }
    fn watchdog(&self) -> Duration {
        self.watchdog
    }
    fn set_watchdog(&mut self, interval: Duration) {
        self.watchdog = interval;
    }
    fn feed_watchdog(&mut self, now: Duration) {
        self.last_fed = now;
    }
    fn power_permille(&self) -> u16 {
        self.power_permille
    }
    fn set_power_permille(&mut self, permille: u16) -> bool {
        self.power_permille = permille;
        true
    }
    fn rf(&self) -> bool {
        self.rf
    }
    fn set_rf(&mut self, on: bool) -> bool {
        self.rf = on;
        true
    }
    fn set_wavelength_0(&mut self, _pm: u32) -> bool {
        true
    }
    fn set_amplitude_0(&mut self, _permille: u16) -> bool {
        true
    }
}
