//! The Thorlabs APT controller (`docs/protocols.md` B) over the stage model
//! ([`super::stage::StageModel`]): what a KDC101 (one axis) or a BBD20x rack (more axes)
//! answers, so the project's driver and third-party clients (pylablib's `KinesisMotor`,
//! thorlabs_apt_device's `KDC101` / `BBD20x`) can drive it. `docs/apt-emulator.md` lists every
//! message, payload and default value with its public source.
//!
//! One machine, [`AptMachine`], serves the in-memory fake `crate::testing::FakeApt` (feature
//! `testing`: a clock that jumps to the end of every motion, so moves complete at once) and
//! the real-time emulator `allphotons_sim_devices::emu::apt` (on a pty, on the emulator's
//! clock). Each wrapper keeps its own fault plan and hands each request's [`Handling`] to
//! [`AptMachine::answer`]; [`AptMachine::tick`] sends what the controller sends by itself.
//!
//! Endpoints, for any number of axes n (the machine answers more addresses than any one real
//! controller, so a client set up for either kind finds it):
//! - 0x50, the standalone USB unit: the first axis, channel ident 1, as a K-cube answers.
//!   With n > 1 this is the first axis of the rack seen as a standalone unit; its
//!   HW_GET_INFO is the rack's (same serial, model, n channels), since it is one device.
//! - 0x11, the rack controller / motherboard: HW_GET_INFO, bay occupancy, update messages;
//!   channel messages with channel ident k reach axis k (1..=n) and are answered with ident k.
//! - 0x21 + i, bay i: axis i, channel ident 1, as a card in a BBD/BSC rack answers.
//!
//! Served: HW_REQ_INFO -> HW_GET_INFO; RACK_REQ_BAYUSED -> RACK_GET_BAYUSED;
//! HW_START_UPDATEMSGS / HW_STOP_UPDATEMSGS (while started, an unsolicited
//! MOT_GET_DCSTATUSUPDATE every 100 ms from each started endpoint, through [`AptMachine::tick`]);
//! MOD_SET / REQ -> GET_CHANENABLESTATE (a disabled channel ignores motion commands and
//! reports the enabled bit clear); MOT_REQ_STATUSBITS, MOT_REQ_STATUSUPDATE,
//! MOT_REQ_DCSTATUSUPDATE, MOT_REQ_POSCOUNTER, MOT_REQ_ENCCOUNTER -> their GETs; SET / REQ ->
//! GET of velocity, jog, home, general-move, relative-move and absolute-move parameters (a
//! SET is stored and read back; the maximum velocity also sets the axis's speed);
//! MOT_SET_POSCOUNTER / MOT_SET_ENCCOUNTER (a counter offset, cleared by homing);
//! MOT_MOVE_HOME -> MOT_MOVE_HOMED when homing ends; MOT_MOVE_ABSOLUTE / MOT_MOVE_RELATIVE
//! (long form, or short form with the stored parameters), MOT_MOVE_JOG and
//! MOT_MOVE_VELOCITY -> MOT_MOVE_COMPLETED (long form with the DC status) when the move ends,
//! after distance / velocity; MOT_MOVE_STOP -> MOT_MOVE_STOPPED. Completions go out from the
//! endpoint and channel ident that commanded the motion. Status acknowledgements, identify
//! and disconnect are accepted silently; other messages are ignored, as controllers ignore
//! what they do not know.

use std::collections::BTreeSet;
use std::time::Duration;

use crate::codec::apt::{self, id, Body, DcStatus, FirmwareVersion, HwInfo, Message};
use crate::model::stage::{Completion, StageModel};
use crate::model::Inbox;

/// What a controller is: its scale and what HW_GET_INFO says (the model is a KDC101 for one
/// axis, a BBD202 rack for more).
#[derive(Debug, Clone, PartialEq)]
pub struct AptUnit {
    /// Encoder counts per mm (34 554.96 for a KDC101 with a Z8 motor).
    pub counts_per_mm: f64,
    /// Serial number reported in HW_GET_INFO.
    pub serial: u32,
    /// The notes field of HW_GET_INFO.
    pub notes: String,
}

impl Default for AptUnit {
    /// A KDC101 / Z8 scale, serial 27 000 001.
    fn default() -> Self {
        AptUnit {
            counts_per_mm: 34_554.96,
            serial: 27_000_001,
            notes: "allphotons APT emulator".into(),
        }
    }
}

/// How one request is handled ([`super::Handling`]); on APT, a dropped or damaged reply also
/// hits the completion message of a motion the request starts, a damaged one has its message
/// ID changed (APT has no checksum, so the frame answers nothing), and a refusal is an
/// HW_RESPONSE error report (APT has no busy answer).
pub use super::Handling;

/// The destination byte the project's driver uses for `axis` in a stage of `axes` axes: the
/// standalone unit for one axis, else the axis's bay.
pub fn address(axes: usize, axis: usize) -> u8 {
    if axes <= 1 {
        apt::USB_UNIT
    } else {
        BAY0 + axis as u8
    }
}

/// The rack controller / motherboard endpoint.
pub const RACK: u8 = 0x11;
/// The first bay's endpoint (bay i is `BAY0 + i`).
pub const BAY0: u8 = 0x21;
/// The period of the unsolicited status updates after HW_START_UPDATEMSGS (10 Hz).
pub const UPDATE_PERIOD: Duration = Duration::from_millis(100);

/// Channel enabled: set in every status of an enabled channel.
const STATUS_ENABLED: u32 = 0x8000_0000;
/// The acceleration the parameters report, mm/s^2 (a Z8-class figure; the model moves at
/// constant speed and does not use it).
const ACCEL_MM_S2: f64 = 1.5;
/// The jog step the parameters report at first, mm.
const JOG_STEP_MM: f64 = 0.1;

/// What a destination byte reaches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Endpoint {
    /// 0x50: the first axis as a standalone unit.
    Unit,
    /// 0x11: the rack, channels by ident.
    Rack,
    /// 0x21 + i: bay i.
    Bay(usize),
}

impl Endpoint {
    fn byte(self) -> u8 {
        match self {
            Endpoint::Unit => apt::USB_UNIT,
            Endpoint::Rack => RACK,
            Endpoint::Bay(i) => BAY0 + i as u8,
        }
    }
}

/// One axis's controller state, in device units.
#[derive(Debug, Clone, PartialEq)]
struct AxisState {
    enabled: bool,
    /// Velocity parameters: min velocity, acceleration, max velocity.
    vel: [i32; 3],
    /// Jog parameters: mode (1 continuous, 2 step), step, min velocity, acceleration, max
    /// velocity, stop mode (1 immediate, 2 profiled).
    jog: (u16, [i32; 4], u16),
    /// Home parameters: direction, limit switch, velocity, offset.
    home: (u16, u16, i32, i32),
    backlash: i32,
    rel_distance: i32,
    abs_position: i32,
    /// Added to the counted position (MOT_SET_POSCOUNTER); homing clears it.
    offset: i32,
    /// The endpoint and channel ident of the last motion command: its completion goes there.
    origin: (u8, u16),
}

fn i32_at(p: &[u8], i: usize) -> i32 {
    i32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]])
}

fn u16_at(p: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([p[i], p[i + 1]])
}

/// A payload: the channel word, then the fields.
fn payload(chan: u16, fields: &[&[u8]]) -> Vec<u8> {
    let mut p = chan.to_le_bytes().to_vec();
    for f in fields {
        p.extend_from_slice(f);
    }
    p
}

/// The APT controller over a [`StageModel`].
#[derive(Debug)]
pub struct AptMachine {
    cfg: AptUnit,
    /// The stage (shared: keep a clone to watch it).
    pub stage: StageModel,
    /// How each axis's next completion message is handled (that of its motion command).
    completion: Vec<Handling>,
    axes: Vec<AxisState>,
    /// Endpoints whose periodic status updates are on.
    updates: BTreeSet<u8>,
    /// When the next periodic update is due.
    next_update: Duration,
    /// Messages received (one that does not decode is skipped).
    pub inbox: Inbox<Message>,
}

impl AptMachine {
    /// A controller of `unit` driving `stage`, every channel enabled, the parameters at
    /// their power-up values.
    pub fn new(unit: AptUnit, stage: StageModel) -> Self {
        let n = stage.axes();
        let mut e = AptMachine {
            cfg: unit,
            stage,
            completion: vec![Handling::Answer; n],
            axes: Vec::with_capacity(n),
            updates: BTreeSet::new(),
            next_update: Duration::ZERO,
            inbox: Inbox::new(),
        };
        for axis in 0..n {
            let mm_s = e.stage.velocity_mm_s(axis).unwrap_or(1.0);
            let (v, a) = (e.velocity_units(mm_s), e.accel_units(ACCEL_MM_S2));
            let st = AxisState {
                enabled: true,
                vel: [0, a, v],
                jog: (2, [e.counts(JOG_STEP_MM), 0, a, v], 2),
                // Towards the reverse limit switch, at the move speed, no offset (the model's
                // home is 0 mm).
                home: (2, 1, v, 0),
                backlash: 0,
                rel_distance: 0,
                abs_position: 0,
                offset: 0,
                origin: (address(n, axis), 1),
            };
            e.axes.push(st);
        }
        e
    }

    fn endpoint(&self, dest: u8) -> Option<Endpoint> {
        match dest {
            apt::USB_UNIT => Some(Endpoint::Unit),
            RACK => Some(Endpoint::Rack),
            d if d >= BAY0 && usize::from(d - BAY0) < self.stage.axes() => {
                Some(Endpoint::Bay(usize::from(d - BAY0)))
            }
            _ => None,
        }
    }

    /// The axis a channel message to `ep` with channel ident `chan` reaches, and the ident
    /// its replies carry.
    fn target(&self, ep: Endpoint, chan: u16) -> Option<(usize, u16)> {
        match ep {
            Endpoint::Unit => Some((0, 1)),
            Endpoint::Bay(i) => Some((i, 1)),
            Endpoint::Rack => {
                let k = usize::from(chan);
                (1..=self.stage.axes())
                    .contains(&k)
                    .then_some((k - 1, chan))
            }
        }
    }

    /// The (axis, channel ident) pairs an endpoint's periodic updates report.
    fn reported_by(&self, ep: Endpoint) -> Vec<(usize, u16)> {
        match ep {
            Endpoint::Rack => (0..self.stage.axes()).map(|a| (a, a as u16 + 1)).collect(),
            other => self.target(other, 1).into_iter().collect(),
        }
    }

    fn counts(&self, mm: f64) -> i32 {
        (mm * self.cfg.counts_per_mm).round() as i32
    }

    fn mm(&self, counts: i32) -> f64 {
        f64::from(counts) / self.cfg.counts_per_mm
    }

    /// The controller's time unit for velocity and acceleration: 2048 / 6e6 s for a KDC101,
    /// 102.4 us for a BBD rack (velocity = counts/s x T x 65536, acceleration = counts/s^2 x
    /// T^2 x 65536; pylablib `_calculate_scale`).
    fn time_unit_s(&self) -> f64 {
        if self.stage.axes() <= 1 {
            2048.0 / 6e6
        } else {
            102.4e-6
        }
    }

    fn velocity_units(&self, mm_s: f64) -> i32 {
        let t = self.time_unit_s();
        (mm_s * self.cfg.counts_per_mm * t * 65536.0).round() as i32
    }

    fn accel_units(&self, mm_s2: f64) -> i32 {
        let t = self.time_unit_s();
        (mm_s2 * self.cfg.counts_per_mm * t * t * 65536.0).round() as i32
    }

    fn velocity_mm_s(&self, units: i32) -> f64 {
        let t = self.time_unit_s();
        f64::from(units) / (self.cfg.counts_per_mm * t * 65536.0)
    }

    /// Encoder counts per mm.
    pub fn counts_per_mm(&self) -> f64 {
        self.cfg.counts_per_mm
    }

    /// The counted position of `axis` at `now` (with the counter offset), counts.
    pub fn position(&self, axis: usize, now: Duration) -> i32 {
        let pos = self.stage.position_mm(axis, now).unwrap_or(0.0);
        self.counts(pos).wrapping_add(self.axes[axis].offset)
    }

    fn status_bits(&self, axis: usize, now: Duration) -> u32 {
        let mut bits = 0;
        if self.axes[axis].enabled {
            bits |= STATUS_ENABLED;
        }
        let motion = self.stage.moving(axis, now).ok().flatten();
        // Homing clears the homed bit until it ends, so "wait until homed" waits for it.
        if self.stage.homed(axis).unwrap_or(false) && motion != Some(Completion::Homed) {
            bits |= apt::STATUS_HOMED;
        }
        match motion {
            Some(Completion::Homed) => bits |= apt::STATUS_HOMING | 0x20,
            Some(_) => bits |= 0x10,
            None => {}
        }
        bits
    }

    fn status(&self, axis: usize, chan: u16, now: Duration) -> DcStatus {
        DcStatus {
            channel: chan,
            position: self.position(axis, now),
            velocity: 0,
            status: self.status_bits(axis, now),
        }
    }

    fn info(&self) -> HwInfo {
        let n = self.stage.axes();
        HwInfo {
            serial: self.cfg.serial,
            model: if n <= 1 { "KDC101" } else { "BBD202" }.into(),
            hw_type: 16,
            firmware: FirmwareVersion {
                major: 3,
                interim: 0,
                minor: 10,
            },
            notes: self.cfg.notes.clone(),
            hw_version: 1,
            mod_state: 0,
            channels: n as u16,
        }
    }

    fn to_host(m: &Message, msg_id: u16, body: Body) -> Message {
        Message {
            id: msg_id,
            dest: m.src,
            src: m.dest,
            body,
        }
    }

    /// Carries out one message to `ep`; returns the immediate reply, if the message has one,
    /// and the axis it reached, if any.
    fn execute(
        &mut self,
        m: &Message,
        ep: Endpoint,
        now: Duration,
    ) -> (Option<Message>, Option<usize>) {
        match (m.id, &m.body) {
            (id::HW_REQ_INFO, _) => {
                let info = Body::Long(self.info().to_payload());
                (Some(Self::to_host(m, id::HW_GET_INFO, info)), None)
            }
            (id::RACK_REQ_BAYUSED, Body::Short(bay, _)) => {
                let used = if usize::from(*bay) < self.stage.axes() {
                    0x01
                } else {
                    0x02
                };
                let r = Self::to_host(m, id::RACK_GET_BAYUSED, Body::Short(*bay, used));
                (Some(r), None)
            }
            (id::HW_START_UPDATEMSGS, _) => {
                if self.updates.is_empty() {
                    self.next_update = now;
                }
                self.updates.insert(ep.byte());
                (None, None)
            }
            (id::HW_STOP_UPDATEMSGS, _) => {
                self.updates.remove(&ep.byte());
                (None, None)
            }
            (id::MOT_ACK_DCSTATUSUPDATE | id::MOD_IDENTIFY | id::HW_DISCONNECT, _) => (None, None),
            (_, body) => {
                let chan = match body {
                    Body::Short(p1, _) => u16::from(*p1),
                    Body::Long(p) if p.len() >= 2 => u16_at(p, 0),
                    Body::Long(_) => return (None, None),
                };
                // The enable-state messages name channels 3 and 4 by bit (0x04, 0x08; pylablib
                // `_p_channel_id`); the reply carries the ident as sent.
                let enable = matches!(
                    m.id,
                    id::MOD_SET_CHANENABLESTATE | id::MOD_REQ_CHANENABLESTATE
                );
                let k = match chan {
                    0x04 if enable => 3,
                    0x08 if enable => 4,
                    c => c,
                };
                match self.target(ep, k) {
                    Some((axis, k)) => {
                        let ident = if enable && ep == Endpoint::Rack {
                            chan
                        } else {
                            k
                        };
                        (self.channel(m, ep, axis, ident, now), Some(axis))
                    }
                    None => (None, None),
                }
            }
        }
    }

    /// Starts a motion of `axis` commanded through `ep` / `chan`, if the channel is enabled.
    fn start_motion(
        &mut self,
        axis: usize,
        ep: Endpoint,
        chan: u16,
        go: impl FnOnce(&StageModel) -> crate::Result<()>,
    ) {
        if self.axes[axis].enabled && go(&self.stage).is_ok() {
            self.axes[axis].origin = (ep.byte(), chan);
        }
    }

    /// A target beyond the travel in the direction of a jog or velocity move (direction 2
    /// counts up, 1 counts down, as both clients find on a KDC101): the model stops it at
    /// the end, at the limit switch.
    fn beyond_travel(&self, direction: u8) -> Option<f64> {
        let (lo, hi) = self.stage.config().travel_mm;
        match direction {
            2 => Some(hi + 1.0),
            1 => Some(lo - 1.0),
            _ => None,
        }
    }

    /// A channel message to `axis`, answered with channel ident `chan`.
    fn channel(
        &mut self,
        m: &Message,
        ep: Endpoint,
        axis: usize,
        chan: u16,
        now: Duration,
    ) -> Option<Message> {
        let reply = |msg_id, p: Vec<u8>| Some(Self::to_host(m, msg_id, Body::Long(p)));
        let long = |n: usize| match &m.body {
            Body::Long(p) if p.len() == n => Some(p.clone()),
            _ => None,
        };
        let st = self.axes[axis].clone();
        match m.id {
            id::MOD_SET_CHANENABLESTATE => {
                if let Body::Short(_, state @ (1 | 2)) = m.body {
                    self.axes[axis].enabled = state == 1;
                }
                None
            }
            id::MOD_REQ_CHANENABLESTATE => Some(Self::to_host(
                m,
                id::MOD_GET_CHANENABLESTATE,
                Body::Short(chan as u8, if st.enabled { 1 } else { 2 }),
            )),
            id::MOT_MOVE_HOME => {
                self.start_motion(axis, ep, chan, |s| s.home(axis, now));
                None
            }
            id::MOT_MOVE_ABSOLUTE => {
                let target = long(6).map_or(st.abs_position, |p| i32_at(&p, 2));
                let mm = self.mm(target.wrapping_sub(st.offset));
                self.start_motion(axis, ep, chan, |s| s.move_to(axis, mm, now));
                None
            }
            id::MOT_MOVE_RELATIVE => {
                let d = long(6).map_or(st.rel_distance, |p| i32_at(&p, 2));
                let mm = self.mm(d);
                self.start_motion(axis, ep, chan, |s| s.move_by(axis, mm, now));
                None
            }
            id::MOT_MOVE_JOG | id::MOT_MOVE_VELOCITY => {
                let Body::Short(_, dir) = m.body else {
                    return None;
                };
                let step_mode = m.id == id::MOT_MOVE_JOG && st.jog.0 == 2;
                if step_mode {
                    let step = self.mm(st.jog.1[0]).abs();
                    let mm = match dir {
                        2 => step,
                        1 => -step,
                        _ => return None,
                    };
                    self.start_motion(axis, ep, chan, |s| s.move_by(axis, mm, now));
                } else if let Some(mm) = self.beyond_travel(dir) {
                    self.start_motion(axis, ep, chan, |s| s.move_to(axis, mm, now));
                }
                None
            }
            id::MOT_MOVE_STOP => {
                if self.stage.stop(axis, now).is_ok() {
                    self.axes[axis].origin = (ep.byte(), chan);
                }
                None
            }
            id::MOT_REQ_DCSTATUSUPDATE => reply(
                id::MOT_GET_DCSTATUSUPDATE,
                self.status(axis, chan, now).to_payload(),
            ),
            id::MOT_REQ_STATUSUPDATE => {
                let pos = self.position(axis, now).to_le_bytes();
                let bits = self.status_bits(axis, now).to_le_bytes();
                reply(
                    id::MOT_GET_STATUSUPDATE,
                    payload(chan, &[&pos, &pos, &bits]),
                )
            }
            id::MOT_REQ_STATUSBITS => {
                let bits = self.status_bits(axis, now).to_le_bytes();
                reply(id::MOT_GET_STATUSBITS, payload(chan, &[&bits]))
            }
            id::MOT_REQ_POSCOUNTER | id::MOT_REQ_ENCCOUNTER => {
                let pos = self.position(axis, now).to_le_bytes();
                reply(m.id + 1, payload(chan, &[&pos]))
            }
            id::MOT_SET_POSCOUNTER | id::MOT_SET_ENCCOUNTER => {
                if let Some(p) = long(6) {
                    let here = self.position(axis, now).wrapping_sub(st.offset);
                    self.axes[axis].offset = i32_at(&p, 2).wrapping_sub(here);
                }
                None
            }
            id::MOT_SET_VELPARAMS => {
                if let Some(p) = long(14) {
                    let vel = [i32_at(&p, 2), i32_at(&p, 6), i32_at(&p, 10)];
                    if vel[2] > 0 {
                        let mm_s = self.velocity_mm_s(vel[2]);
                        let _ = self.stage.set_velocity_mm_s(axis, mm_s);
                    }
                    self.axes[axis].vel = vel;
                }
                None
            }
            id::MOT_REQ_VELPARAMS => {
                let [a, b, c] = st.vel.map(i32::to_le_bytes);
                reply(id::MOT_GET_VELPARAMS, payload(chan, &[&a, &b, &c]))
            }
            id::MOT_SET_JOGPARAMS => {
                if let Some(p) = long(22) {
                    let v = [i32_at(&p, 4), i32_at(&p, 8), i32_at(&p, 12), i32_at(&p, 16)];
                    self.axes[axis].jog = (u16_at(&p, 2), v, u16_at(&p, 20));
                }
                None
            }
            id::MOT_REQ_JOGPARAMS => {
                let (mode, v, stop) = st.jog;
                let [a, b, c, d] = v.map(i32::to_le_bytes);
                let f: [&[u8]; 6] = [&mode.to_le_bytes(), &a, &b, &c, &d, &stop.to_le_bytes()];
                reply(id::MOT_GET_JOGPARAMS, payload(chan, &f))
            }
            id::MOT_SET_HOMEPARAMS => {
                if let Some(p) = long(14) {
                    self.axes[axis].home =
                        (u16_at(&p, 2), u16_at(&p, 4), i32_at(&p, 6), i32_at(&p, 10));
                }
                None
            }
            id::MOT_REQ_HOMEPARAMS => {
                let (dir, lim, v, off) = st.home;
                let f: [&[u8]; 4] = [
                    &dir.to_le_bytes(),
                    &lim.to_le_bytes(),
                    &v.to_le_bytes(),
                    &off.to_le_bytes(),
                ];
                reply(id::MOT_GET_HOMEPARAMS, payload(chan, &f))
            }
            id::MOT_SET_GENMOVEPARAMS | id::MOT_SET_MOVERELPARAMS | id::MOT_SET_MOVEABSPARAMS => {
                if let Some(p) = long(6) {
                    let v = i32_at(&p, 2);
                    let a = &mut self.axes[axis];
                    match m.id {
                        id::MOT_SET_GENMOVEPARAMS => a.backlash = v,
                        id::MOT_SET_MOVERELPARAMS => a.rel_distance = v,
                        _ => a.abs_position = v,
                    }
                }
                None
            }
            id::MOT_REQ_GENMOVEPARAMS | id::MOT_REQ_MOVERELPARAMS | id::MOT_REQ_MOVEABSPARAMS => {
                let v = match m.id {
                    id::MOT_REQ_GENMOVEPARAMS => st.backlash,
                    id::MOT_REQ_MOVERELPARAMS => st.rel_distance,
                    _ => st.abs_position,
                };
                reply(m.id + 1, payload(chan, &[&v.to_le_bytes()]))
            }
            _ => None,
        }
    }

    fn wire(m: &Message, handling: Handling) -> Vec<u8> {
        let mut b = m.to_bytes();
        match handling {
            Handling::DropReply => Vec::new(),
            Handling::CorruptReply => {
                // APT has no checksum: damage the message ID, so the frame answers nothing.
                b[1] ^= 0x80;
                b
            }
            _ => b,
        }
    }

    /// The periodic status updates due at `now`.
    fn updates_due(&mut self, now: Duration) -> Vec<u8> {
        let mut out = Vec::new();
        if self.updates.is_empty() || now < self.next_update {
            return out;
        }
        self.next_update = now + UPDATE_PERIOD;
        for &src in &self.updates {
            let Some(ep) = self.endpoint(src) else {
                continue;
            };
            for (axis, chan) in self.reported_by(ep) {
                let m = Message {
                    id: id::MOT_GET_DCSTATUSUPDATE,
                    dest: apt::HOST,
                    src,
                    body: Body::Long(self.status(axis, chan, now).to_payload()),
                };
                out.extend(m.to_bytes());
            }
        }
        out
    }
}

/// Messages that start a motion and are answered by a completion message later.
fn is_motion(msg_id: u16) -> bool {
    matches!(
        msg_id,
        id::MOT_MOVE_HOME
            | id::MOT_MOVE_ABSOLUTE
            | id::MOT_MOVE_RELATIVE
            | id::MOT_MOVE_STOP
            | id::MOT_MOVE_JOG
            | id::MOT_MOVE_VELOCITY
    )
}

impl AptMachine {
    /// Whether an endpoint of this controller answers `m` (B.3: the unit, the rack, a bay).
    pub fn addressed(&self, m: &Message) -> bool {
        self.endpoint(m.dest).is_some()
    }

    /// Handles one message addressed to the controller, received at `now`; returns the
    /// immediate reply's bytes (none when the message has no reply or it is dropped). A motion
    /// it starts is reported by [`AptMachine::tick`] when it ends.
    pub fn answer(&mut self, m: &Message, now: Duration, handling: Handling) -> Vec<u8> {
        let Some(ep) = self.endpoint(m.dest) else {
            return Vec::new();
        };
        if handling == Handling::Refuse {
            return Self::to_host(m, id::HW_RESPONSE, Body::Short(0, 0)).to_bytes();
        }
        let (reply, axis) = self.execute(m, ep, now);
        if let Some(axis) = axis.filter(|_| is_motion(m.id)) {
            self.completion[axis] = handling;
        }
        reply.map_or_else(Vec::new, |r| Self::wire(&r, handling))
    }

    /// What the controller sends by itself by `now`: the completion of every motion that has
    /// ended (from the endpoint and channel ident that commanded it), then the periodic status
    /// updates that are due.
    pub fn tick(&mut self, now: Duration) -> Vec<u8> {
        let mut out = Vec::new();
        for f in self.stage.completions(now) {
            let (src, chan) = self.axes[f.axis].origin;
            let msg = |msg_id, body| Message {
                id: msg_id,
                dest: apt::HOST,
                src,
                body,
            };
            if f.kind == Completion::Homed {
                // Homing sets the reference: the counter reads the model's position again.
                self.axes[f.axis].offset = 0;
            }
            let mut st = self.status(f.axis, chan, now);
            st.position = self
                .counts(f.position_mm)
                .wrapping_add(self.axes[f.axis].offset);
            if f.at_limit {
                st.status |= apt::STATUS_HW_LIMIT;
            }
            let m = match f.kind {
                Completion::Homed => msg(id::MOT_MOVE_HOMED, Body::Short(chan as u8, 0)),
                Completion::Moved => msg(id::MOT_MOVE_COMPLETED, Body::Long(st.to_payload())),
                Completion::Stopped => msg(id::MOT_MOVE_STOPPED, Body::Long(st.to_payload())),
            };
            let handling = std::mem::replace(&mut self.completion[f.axis], Handling::Answer);
            out.extend(Self::wire(&m, handling));
        }
        out.extend(self.updates_due(now));
        out
    }
}
