//! In-memory fakes that speak the protocols, for tests here and downstream (feature
//! `testing`).
//!
//! - [`FakeSerialLink`] joins a driver to a hand-written device model ([`FakeSuperK`],
//!   [`FakeApt`], [`FakeZaber`]) over an in-memory duplex: bytes the driver writes go to the
//!   model, the model's replies wait in the read queue. An empty queue reads as a timeout at
//!   once, so fault tests do not sleep.
//! - Each model takes a queue of [`Fault`]s, one per request received.
//! - [`UsbScript`] / [`HidScript`] are expected-operation queues: the link panics on any
//!   operation it was not told to expect.
//!
//! These models do just enough of each protocol to test the drivers, on their own clock and
//! without sleeping. The full emulators (real-time watchdog and move times, driven by the
//! simulated devices' state, served on a pty, `allphotons emulate`) are
//! `allphotons_sim_devices::emu`; `drivers` cannot use them, since sim-devices depends on it.

use std::collections::{BTreeMap, VecDeque};
use std::io::{self, Read, Write};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use crate::codec::apt::{self, id, AptFramer, Body, DcStatus, HwInfo, Message};
use crate::codec::interbus::{
    generic, rf, superk, InterbusFramer, InterlockState, MsgType, Telegram,
};
use crate::codec::zaber::{AxisStatus, Reply, ReplyFlag, Warning, ZCommand, ZaberFramer};
use crate::codec::RxBuffer;
use crate::error::{hex, Error, Result};
use crate::link::{HidLink, SerialLink, UsbLink};

/// A fault to inject into the handling of one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Fault {
    /// No fault for this request (to aim a later fault at a later request).
    Pass,
    /// Carry out the request but lose the reply.
    DropReply,
    /// Carry out the request and damage one byte of the reply (the CRC for Interbus).
    CorruptReply,
    /// Answer BUSY without carrying out the request (Interbus).
    Busy,
    /// Answer "CRC error in your request" without carrying it out (Interbus).
    CrcError,
    /// Answer NACK (Interbus).
    Nack,
    /// Unplug: this and every later read or write fails with `BrokenPipe`.
    Disconnect,
}

/// A device model behind a [`FakeSerialLink`].
pub trait SerialDevice: Send + 'static {
    /// Takes bytes the host wrote; returns the bytes the device sends back.
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8>;
    /// Whether the cable is in.
    fn connected(&self) -> bool;
}

/// An in-memory serial link to a device model.
#[derive(Debug)]
pub struct FakeSerialLink<D> {
    device: Arc<Mutex<D>>,
    rx: VecDeque<u8>,
}

/// A link to `device` and a handle to inspect and steer it.
pub fn fake_serial<D: SerialDevice>(device: D) -> (FakeSerialLink<D>, Arc<Mutex<D>>) {
    let d = Arc::new(Mutex::new(device));
    (
        FakeSerialLink {
            device: d.clone(),
            rx: VecDeque::new(),
        },
        d,
    )
}

fn lock<D>(d: &Mutex<D>) -> MutexGuard<'_, D> {
    d.lock().unwrap_or_else(|p| p.into_inner())
}

fn unplugged() -> io::Error {
    io::Error::new(io::ErrorKind::BrokenPipe, "fake cable unplugged")
}

impl<D: SerialDevice> Read for FakeSerialLink<D> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if !lock(&self.device).connected() {
            return Err(unplugged());
        }
        if self.rx.is_empty() {
            return Err(io::Error::new(io::ErrorKind::TimedOut, "fake read timeout"));
        }
        let n = buf.len().min(self.rx.len());
        for (d, s) in buf.iter_mut().zip(self.rx.drain(..n)) {
            *d = s;
        }
        Ok(n)
    }
}

impl<D: SerialDevice> Write for FakeSerialLink<D> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut d = lock(&self.device);
        if !d.connected() {
            return Err(unplugged());
        }
        let reply = d.receive(buf);
        self.rx.extend(reply);
        Ok(buf.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl<D: SerialDevice> SerialLink for FakeSerialLink<D> {
    fn set_timeout(&mut self, _timeout: Duration) -> Result<()> {
        Ok(())
    }
    fn clear_input(&mut self) -> Result<()> {
        self.rx.clear();
        Ok(())
    }
}

// ------------------------------------------------------------------------------ SuperK

/// A SuperK EXTREME main module and a SELECT RF driver on one Interbus.
///
/// Emission on is NACKed while the interlock is not OK [I: the real module's answer is not
/// documented]; the watchdog drops emission after its interval without telegrams to the main
/// module, on the model's own clock ([`FakeSuperK::advance`]).
#[derive(Debug)]
pub struct FakeSuperK {
    /// Main module address.
    pub laser: u8,
    /// RF driver address.
    pub rf: u8,
    /// Register contents by (module, register).
    pub registers: BTreeMap<(u8, u8), Vec<u8>>,
    /// Interlock state.
    pub interlock: InterlockState,
    /// Faults for the next requests, one each.
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every request received, in order.
    pub requests: Vec<Telegram>,
    now: Duration,
    last_traffic: Duration,
    rx: RxBuffer,
}

impl Default for FakeSuperK {
    fn default() -> Self {
        Self::new()
    }
}

impl FakeSuperK {
    /// Emission off, watchdog disabled, interlock OK, a 500-900 nm crystal.
    pub fn new() -> Self {
        let (l, r) = (superk::ADDRESS, rf::ADDRESS);
        let mut registers = BTreeMap::new();
        registers.insert((l, generic::MODULE_TYPE), vec![0x60]);
        registers.insert((l, superk::EMISSION), vec![0]);
        registers.insert((l, superk::WATCHDOG), vec![0]);
        registers.insert((l, superk::POWER), vec![0, 0]);
        registers.insert((r, generic::MODULE_TYPE), vec![0x66]);
        registers.insert((r, rf::RF_POWER), vec![0]);
        registers.insert((r, rf::MIN_WAVELENGTH), 500_000u32.to_le_bytes().to_vec());
        registers.insert((r, rf::MAX_WAVELENGTH), 900_000u32.to_le_bytes().to_vec());
        for ch in 0..rf::CHANNELS as u8 {
            registers.insert((r, rf::WAVELENGTH_0 + ch), vec![0; 4]);
            registers.insert((r, rf::AMPLITUDE_0 + ch), vec![0; 2]);
        }
        FakeSuperK {
            laser: l,
            rf: r,
            registers,
            interlock: InterlockState::Ok,
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
            now: Duration::ZERO,
            last_traffic: Duration::ZERO,
            rx: RxBuffer::new(),
        }
    }

    /// Emission register reads "on".
    pub fn emission(&self) -> bool {
        self.registers.get(&(self.laser, superk::EMISSION)) == Some(&vec![superk::EMISSION_ON])
    }

    /// RF power register reads "on".
    pub fn rf_on(&self) -> bool {
        self.registers.get(&(self.rf, rf::RF_POWER)) == Some(&vec![1])
    }

    /// A register's bytes.
    pub fn register(&self, module: u8, register: u8) -> Option<&[u8]> {
        self.registers.get(&(module, register)).map(Vec::as_slice)
    }

    /// Advances the model's clock; a starved watchdog switches emission off.
    pub fn advance(&mut self, dt: Duration) {
        self.now += dt;
        let wd = self
            .register(self.laser, superk::WATCHDOG)
            .and_then(|b| b.first().copied())
            .unwrap_or(0);
        if wd > 0 && self.now - self.last_traffic > Duration::from_secs(u64::from(wd)) {
            self.registers
                .insert((self.laser, superk::EMISSION), vec![0]);
        }
    }

    fn status_bits(&self, module: u8) -> u16 {
        if module == self.laser {
            (u16::from(self.emission()) * superk::STATUS_EMISSION)
                | (u16::from(self.interlock != InterlockState::Ok) * superk::STATUS_INTERLOCK_OFF)
        } else {
            u16::from(self.rf_on())
        }
    }

    fn handle(&mut self, t: &Telegram) -> Option<(Telegram, bool)> {
        if t.dest != self.laser && t.dest != self.rf {
            return None; // nobody at that address
        }
        if t.dest == self.laser {
            self.last_traffic = self.now;
        }
        let reply = |kind: MsgType, data: Vec<u8>| Telegram {
            dest: t.src,
            src: t.dest,
            kind,
            register: t.register,
            data,
        };
        match self.faults.pop_front() {
            Some(Fault::Busy) => return Some((reply(MsgType::Busy, vec![]), false)),
            Some(Fault::CrcError) => return Some((reply(MsgType::CrcError, vec![]), false)),
            Some(Fault::Nack) => return Some((reply(MsgType::Nack, vec![]), false)),
            Some(Fault::Disconnect) => {
                self.connected = false;
                return None;
            }
            Some(f @ (Fault::DropReply | Fault::CorruptReply)) => {
                let r = self.execute(t, reply);
                return (f == Fault::CorruptReply).then_some((r, true));
            }
            Some(Fault::Pass) | None => {}
        }
        Some((self.execute(t, reply), false))
    }

    fn execute(&mut self, t: &Telegram, reply: impl Fn(MsgType, Vec<u8>) -> Telegram) -> Telegram {
        let key = (t.dest, t.register);
        match t.kind {
            MsgType::Read => {
                let data = if t.register == generic::STATUS {
                    Some(self.status_bits(t.dest).to_le_bytes().to_vec())
                } else if t.dest == self.laser && t.register == superk::INTERLOCK {
                    Some(self.interlock.to_register().to_le_bytes().to_vec())
                } else {
                    self.registers.get(&key).cloned()
                };
                match data {
                    Some(d) => reply(MsgType::Datagram, d),
                    None => reply(MsgType::Nack, vec![]),
                }
            }
            MsgType::Write => {
                if t.dest == self.laser && t.register == superk::INTERLOCK {
                    let v = t.data.iter().any(|&b| b != 0);
                    if v && self.interlock == InterlockState::WaitingForReset {
                        self.interlock = InterlockState::Ok;
                    } else if !v {
                        self.interlock = InterlockState::WaitingForReset;
                        self.registers
                            .insert((self.laser, superk::EMISSION), vec![0]);
                    }
                    return reply(MsgType::Ack, vec![]);
                }
                if key == (self.laser, superk::EMISSION)
                    && t.data.first() != Some(&0)
                    && self.interlock != InterlockState::Ok
                {
                    return reply(MsgType::Nack, vec![]);
                }
                if !self.registers.contains_key(&key) {
                    return reply(MsgType::Nack, vec![]);
                }
                self.registers.insert(key, t.data.clone());
                reply(MsgType::Ack, vec![])
            }
            _ => reply(MsgType::Nack, vec![]),
        }
    }
}

impl SerialDevice for FakeSuperK {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.rx.push(bytes);
        while let Some(frame) = self.rx.pop_frame::<InterbusFramer>() {
            // A damaged request is ignored (a real module may answer CRC error, docs/protocols.md
            // A.4).
            let Ok(t) = Telegram::decode(&frame) else {
                continue;
            };
            self.requests.push(t.clone());
            if let Some((r, corrupt)) = self.handle(&t) {
                let mut wire = r.to_bytes();
                if corrupt {
                    // Flip the last CRC byte (just before EOT); keep it clear of 0A/0D/5E.
                    let i = wire.len() - 2;
                    wire[i] ^= 0x01;
                    if matches!(wire[i], 0x0A | 0x0D | 0x5E) {
                        wire[i] ^= 0x03;
                    }
                }
                out.extend(wire);
            }
        }
        out
    }
    fn connected(&self) -> bool {
        self.connected
    }
}

// ------------------------------------------------------------------------------ APT

/// One channel of a [`FakeApt`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FakeAptChannel {
    /// Position in counts.
    pub position: i32,
    /// Homed since power-up.
    pub homed: bool,
}

/// A standalone APT controller (KDC101-like, dest 0x50): moves complete at once and send
/// MOT_MOVE_COMPLETED (long form) / MOT_MOVE_HOMED.
#[derive(Debug)]
pub struct FakeApt {
    /// Address (0x50).
    pub address: u8,
    /// Channels by ident.
    pub channels: BTreeMap<u8, FakeAptChannel>,
    /// Hardware info returned for HW_REQ_INFO.
    pub info: HwInfo,
    /// End of travel in counts (a hardware limit switch): a move beyond it stops there and
    /// still reports MOT_MOVE_COMPLETED, as a real controller does. `None`: no end.
    pub max_position: Option<i32>,
    /// Faults for the next requests ([`Fault::DropReply`] also drops completion messages).
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every request received, in order.
    pub requests: Vec<Message>,
    rx: RxBuffer,
}

impl Default for FakeApt {
    fn default() -> Self {
        Self::new()
    }
}

impl FakeApt {
    /// One channel (ident 1), at 0, not homed.
    pub fn new() -> Self {
        FakeApt {
            address: apt::USB_UNIT,
            channels: BTreeMap::from([(1, FakeAptChannel::default())]),
            info: HwInfo {
                serial: 27_000_001,
                model: "KDC101".into(),
                hw_type: 16,
                firmware: (3, 0, 10),
                notes: "fake".into(),
                hw_version: 1,
                mod_state: 0,
                channels: 1,
            },
            max_position: None,
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
            rx: RxBuffer::new(),
        }
    }

    fn status(&self, ch: u8) -> DcStatus {
        let c = self.channels.get(&ch).copied().unwrap_or_default();
        DcStatus {
            channel: u16::from(ch),
            position: c.position,
            velocity: 0,
            status: 0x8000_0000 | if c.homed { apt::STATUS_HOMED } else { 0 },
        }
    }

    fn handle(&mut self, m: &Message) -> Vec<Message> {
        let to_host = |id: u16, body: Body| Message {
            id,
            dest: m.src,
            src: m.dest,
            body,
        };
        let chan_pos = |b: &Body| match b {
            Body::Long(p) if p.len() == 6 => Some((
                u16::from_le_bytes([p[0], p[1]]) as u8,
                i32::from_le_bytes([p[2], p[3], p[4], p[5]]),
            )),
            _ => None,
        };
        match (m.id, &m.body) {
            (id::HW_REQ_INFO, _) => {
                vec![to_host(id::HW_GET_INFO, Body::Long(self.info.to_payload()))]
            }
            (id::MOT_MOVE_HOME, Body::Short(ch, _)) => {
                let c = self.channels.entry(*ch).or_default();
                c.position = 0;
                c.homed = true;
                vec![to_host(id::MOT_MOVE_HOMED, Body::Short(*ch, 0))]
            }
            (id::MOT_MOVE_ABSOLUTE | id::MOT_MOVE_RELATIVE, b) => match chan_pos(b) {
                Some((ch, v)) => {
                    let end = self.max_position.unwrap_or(i32::MAX);
                    let c = self.channels.entry(ch).or_default();
                    c.position = if m.id == id::MOT_MOVE_ABSOLUTE {
                        v
                    } else {
                        c.position.wrapping_add(v)
                    }
                    .min(end);
                    vec![to_host(
                        id::MOT_MOVE_COMPLETED,
                        Body::Long(self.status(ch).to_payload()),
                    )]
                }
                None => vec![],
            },
            (id::MOT_MOVE_STOP, Body::Short(ch, _)) => {
                vec![to_host(
                    id::MOT_MOVE_STOPPED,
                    Body::Long(self.status(*ch).to_payload()),
                )]
            }
            (id::MOT_REQ_DCSTATUSUPDATE, Body::Short(ch, _)) => {
                vec![to_host(
                    id::MOT_GET_DCSTATUSUPDATE,
                    Body::Long(self.status(*ch).to_payload()),
                )]
            }
            _ => vec![],
        }
    }
}

impl SerialDevice for FakeApt {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.rx.push(bytes);
        while let Some(frame) = self.rx.pop_frame::<AptFramer>() {
            let Ok(m) = Message::decode(&frame) else {
                continue;
            };
            self.requests.push(m.clone());
            if m.dest != self.address {
                continue;
            }
            let fault = self.faults.pop_front();
            if fault == Some(Fault::Disconnect) {
                self.connected = false;
                return out;
            }
            let replies = self.handle(&m);
            if fault != Some(Fault::DropReply) {
                for r in replies {
                    r.encode(&mut out).unwrap_or_default();
                }
            }
        }
        out
    }
    fn connected(&self) -> bool {
        self.connected
    }
}

// ------------------------------------------------------------------------------ Zaber

/// One axis of a [`FakeZaber`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FakeZaberAxis {
    /// Position in microsteps.
    pub position: i64,
    /// Homed since power-up (else the `WR` warning shows).
    pub homed: bool,
    /// Polls left that still answer BUSY.
    pub busy_polls: u32,
}

/// A Zaber ASCII device: every motion reports BUSY for `busy_polls_per_move` polls, then IDLE.
#[derive(Debug)]
pub struct FakeZaber {
    /// Device address.
    pub device: u8,
    /// Axes 1..=n.
    pub axes: Vec<FakeZaberAxis>,
    /// BUSY polls after each motion command.
    pub busy_polls_per_move: u32,
    /// End of travel in microsteps (every axis): a move beyond it stops there and the axis
    /// goes IDLE, as at a limit. `None`: no end.
    pub max_position: Option<i64>,
    /// Faults for the next requests.
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every command received, in order.
    pub requests: Vec<ZCommand>,
    rx: RxBuffer,
}

impl FakeZaber {
    /// Device 1 with `axes` axes at 0, not homed.
    pub fn new(axes: usize) -> Self {
        FakeZaber {
            device: 1,
            axes: vec![FakeZaberAxis::default(); axes],
            busy_polls_per_move: 2,
            max_position: None,
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
            rx: RxBuffer::new(),
        }
    }

    fn handle(&mut self, c: &ZCommand) -> Reply {
        let n = self.axes.len();
        let mut reply = Reply {
            device: self.device,
            axis: c.axis,
            flag: ReplyFlag::Ok,
            status: AxisStatus::Idle,
            warning: None,
            data: "0".into(),
        };
        let Some(ax) = (c.axis as usize).checked_sub(1).filter(|&i| i < n) else {
            reply.flag = ReplyFlag::Rejected;
            reply.data = "BADAXIS".into();
            return reply;
        };
        let busy = self.busy_polls_per_move;
        let end = self.max_position.unwrap_or(i64::MAX);
        let a = &mut self.axes[ax];
        let words: Vec<&str> = c.text.split_whitespace().collect();
        let arg = |i: usize| words.get(i).and_then(|w| w.parse::<i64>().ok());
        match words.as_slice() {
            [] => {}
            ["home"] => {
                a.position = 0;
                a.homed = true;
                a.busy_polls = busy;
            }
            ["move", "abs", _] | ["move", "rel", _] => match arg(2) {
                Some(v) => {
                    a.position = if words[1] == "abs" { v } else { a.position + v }.min(end);
                    a.busy_polls = busy;
                }
                None => {
                    reply.flag = ReplyFlag::Rejected;
                    reply.data = "BADDATA".into();
                }
            },
            ["get", "pos"] => reply.data = a.position.to_string(),
            ["stop"] => a.busy_polls = 0,
            _ => {
                reply.flag = ReplyFlag::Rejected;
                reply.data = "BADCOMMAND".into();
            }
        }
        if a.busy_polls > 0 {
            reply.status = AxisStatus::Busy;
            if words.is_empty() {
                a.busy_polls -= 1;
            }
        }
        if !a.homed {
            reply.warning = Some(Warning(*b"WR"));
        }
        reply
    }
}

impl SerialDevice for FakeZaber {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.rx.push(bytes);
        while let Some(line) = self.rx.pop_frame::<ZaberFramer>() {
            let Ok(c) = ZCommand::parse(&line) else {
                continue;
            };
            self.requests.push(c.clone());
            if c.device != 0 && c.device != self.device {
                continue;
            }
            let fault = self.faults.pop_front();
            if fault == Some(Fault::Disconnect) {
                self.connected = false;
                return out;
            }
            let mut wire = self.handle(&c).to_bytes();
            match fault {
                Some(Fault::DropReply) => continue,
                Some(Fault::CorruptReply) => wire[0] = b'?',
                _ => {}
            }
            out.extend(wire);
        }
        out
    }
    fn connected(&self) -> bool {
        self.connected
    }
}

// ------------------------------------------------------------------------------ USB / HID

/// One expected USB operation.
#[derive(Debug, Clone, PartialEq)]
pub enum UsbOp {
    /// A bulk write of exactly these bytes to `endpoint`, answered with `result`.
    Write {
        /// Endpoint.
        endpoint: u8,
        /// Bytes expected.
        data: Vec<u8>,
        /// What the write returns (`Ok(())` = all bytes written).
        result: Result<()>,
    },
    /// A bulk read from `endpoint`, answered with these bytes or this error.
    Read {
        /// Endpoint.
        endpoint: u8,
        /// Bytes delivered, or the error.
        result: Result<Vec<u8>>,
    },
}

/// The expected-operation queue shared by a [`ScriptedUsbLink`] and the test.
#[derive(Debug, Clone, Default)]
pub struct UsbScript(Arc<Mutex<VecDeque<UsbOp>>>);

impl UsbScript {
    /// An empty script.
    pub fn new() -> Self {
        Self::default()
    }
    /// Expects a successful write of `data` to `endpoint`.
    pub fn expect_write(&self, endpoint: u8, data: &[u8]) -> &Self {
        self.push(UsbOp::Write {
            endpoint,
            data: data.to_vec(),
            result: Ok(()),
        })
    }
    /// Expects a read from `endpoint` answered with `result`.
    pub fn expect_read(&self, endpoint: u8, result: Result<Vec<u8>>) -> &Self {
        self.push(UsbOp::Read { endpoint, result })
    }
    /// Appends any operation.
    pub fn push(&self, op: UsbOp) -> &Self {
        lock(&self.0).push_back(op);
        self
    }
    /// Operations still expected.
    pub fn remaining(&self) -> usize {
        lock(&self.0).len()
    }
    /// A link playing this script.
    pub fn link(&self) -> ScriptedUsbLink {
        ScriptedUsbLink(self.clone())
    }
}

/// A USB link that plays a [`UsbScript`] and panics on any operation it did not expect.
#[derive(Debug)]
pub struct ScriptedUsbLink(UsbScript);

impl UsbLink for ScriptedUsbLink {
    fn bulk_write(&mut self, endpoint: u8, data: &[u8], _timeout: Duration) -> Result<usize> {
        match lock(&self.0 .0).pop_front() {
            Some(UsbOp::Write {
                endpoint: e,
                data: d,
                result,
            }) if e == endpoint && d == data => result.map(|()| data.len()),
            other => panic!(
                "ScriptedUsbLink: unexpected bulk_write to 0x{endpoint:02X} of [{}]; expected {other:?}",
                hex(data)
            ),
        }
    }

    fn bulk_read(&mut self, endpoint: u8, buf: &mut [u8], _timeout: Duration) -> Result<usize> {
        match lock(&self.0 .0).pop_front() {
            Some(UsbOp::Read {
                endpoint: e,
                result,
            }) if e == endpoint => {
                let data = result?;
                if data.len() > buf.len() {
                    return Err(Error::Io {
                        kind: io::ErrorKind::InvalidData,
                        message: format!(
                            "transfer overflow: {} bytes into {}",
                            data.len(),
                            buf.len()
                        ),
                    });
                }
                buf[..data.len()].copy_from_slice(&data);
                Ok(data.len())
            }
            other => panic!(
                "ScriptedUsbLink: unexpected bulk_read from 0x{endpoint:02X}; expected {other:?}"
            ),
        }
    }
}

/// One expected HID operation.
#[derive(Debug, Clone, PartialEq)]
pub enum HidOp {
    /// An output report of exactly these bytes (report ID first).
    Write(Vec<u8>),
    /// An input report answered with these bytes or this error.
    Read(Result<Vec<u8>>),
}

/// The expected-operation queue shared by a [`ScriptedHidLink`] and the test.
#[derive(Debug, Clone, Default)]
pub struct HidScript(Arc<Mutex<VecDeque<HidOp>>>);

impl HidScript {
    /// An empty script.
    pub fn new() -> Self {
        Self::default()
    }
    /// Expects an output report, then answers the next read with `reply`.
    pub fn expect(&self, report: &[u8], reply: Result<Vec<u8>>) -> &Self {
        let mut q = lock(&self.0);
        q.push_back(HidOp::Write(report.to_vec()));
        q.push_back(HidOp::Read(reply));
        drop(q);
        self
    }
    /// Operations still expected.
    pub fn remaining(&self) -> usize {
        lock(&self.0).len()
    }
    /// A link playing this script.
    pub fn link(&self) -> ScriptedHidLink {
        ScriptedHidLink(self.clone())
    }
}

/// A HID link that plays a [`HidScript`] and panics on any operation it did not expect.
#[derive(Debug)]
pub struct ScriptedHidLink(HidScript);

impl HidLink for ScriptedHidLink {
    fn write_report(&mut self, report: &[u8]) -> Result<usize> {
        match lock(&self.0 .0).pop_front() {
            Some(HidOp::Write(r)) if r == report => Ok(report.len()),
            other => panic!(
                "ScriptedHidLink: unexpected report [{}]; expected {other:?}",
                hex(report)
            ),
        }
    }

    fn read_report(&mut self, buf: &mut [u8], _timeout: Duration) -> Result<usize> {
        match lock(&self.0 .0).pop_front() {
            Some(HidOp::Read(r)) => {
                let data = r?;
                let n = data.len().min(buf.len());
                buf[..n].copy_from_slice(&data[..n]);
                Ok(n)
            }
            other => panic!("ScriptedHidLink: unexpected read; expected {other:?}"),
        }
    }
}

// ------------------------------------------------------------------------------ pty

/// A device model served on the master side of a pseudo-terminal, so drivers can talk to it
/// through the real serial transport.
#[cfg(all(unix, feature = "serial"))]
#[derive(Debug)]
pub struct PtyServer {
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The slave side's path (what a client opens).
    pub path: String,
}

/// Serves `device` on a new pty; returns the server and a link opened on the slave side.
///
/// When the model reports itself unplugged the server closes the master, so the client sees
/// the port vanish.
#[cfg(all(unix, feature = "serial"))]
pub fn serve_on_pty<D: SerialDevice>(
    device: Arc<Mutex<D>>,
) -> Result<(PtyServer, crate::transport::serial::SerialPortLink)> {
    use std::sync::atomic::{AtomicBool, Ordering};

    let (mut master, slave, path) = crate::transport::serial::pty_pair()?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    master.set_timeout(Duration::from_millis(5))?;
    let thread = std::thread::spawn(move || {
        let mut buf = [0u8; 1024];
        while !flag.load(Ordering::Relaxed) {
            match master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    let (reply, up) = {
                        let mut d = lock(&device);
                        (d.receive(&buf[..n]), d.connected())
                    };
                    if !up || master.write_all(&reply).is_err() {
                        return;
                    }
                }
                Ok(_) => {}
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                Err(_) => return,
            }
        }
    });
    Ok((
        PtyServer {
            stop,
            thread: Some(thread),
            path,
        },
        slave,
    ))
}

#[cfg(all(unix, feature = "serial"))]
impl Drop for PtyServer {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
