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
//! The SuperK's protocol is one state machine, [`SuperKMachine`], that the fake here
//! runs on a clock advanced by hand ([`FakeSuperK`]) and the real-time emulator of
//! `allphotons_sim_devices::emu::nkt` runs over the simulated optics, served on a pty
//! (`allphotons emulate nkt`): both answer every telegram alike. The APT and Zaber fakes still
//! do just enough of their protocols to test the drivers, beside their emulators
//! (`allphotons_sim_devices::emu::{apt, zaber}`).

use std::collections::{BTreeMap, VecDeque};
use std::io::{self, Read, Write};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use crate::codec::apt::{self, id, AptFramer, Body, DcStatus, HwInfo, Message};
use crate::codec::interbus::{InterlockState, MsgType, Telegram};
use crate::codec::zaber::{AxisStatus, Reply, ReplyFlag, Warning, ZCommand, ZaberFramer};
use crate::codec::RxBuffer;
use crate::error::{hex, Error, Result};
use crate::link::{HidLink, SerialLink, UsbLink};
use crate::model::superk::{BenchLaser, Handling, SuperKMachine, SuperKUnit};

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

/// A SuperK EXTREME main module and a SELECT RF driver on one Interbus: the
/// [`SuperKMachine`] over a [`BenchLaser`], answering at once on a clock advanced by hand
/// ([`FakeSuperK::advance`]), with a queue of [`Fault`]s, one per request to the unit.
#[derive(Debug)]
pub struct FakeSuperK {
    /// The machine and its state.
    pub machine: SuperKMachine<BenchLaser>,
    /// Faults for the next requests to the unit, one each.
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every request received, in order (to any address).
    pub requests: Vec<Telegram>,
}

impl Default for FakeSuperK {
    fn default() -> Self {
        Self::new()
    }
}

impl FakeSuperK {
    /// Emission off, watchdog disabled, interlock OK, a 500-900 nm crystal.
    pub fn new() -> Self {
        Self::with_unit(SuperKUnit::default())
    }

    /// A fake of `unit` (other module types, no watchdog register, another crystal).
    pub fn with_unit(unit: SuperKUnit) -> Self {
        FakeSuperK {
            machine: SuperKMachine::new(unit, BenchLaser::default()),
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
        }
    }

    /// Emission is on.
    pub fn emission(&self) -> bool {
        self.machine.state.emission
    }

    /// The SELECT's RF is on.
    pub fn rf_on(&self) -> bool {
        self.machine.state.rf
    }

    /// What a READ of the register answers (`None`: NACK).
    pub fn register(&self, module: u8, register: u8) -> Option<Vec<u8>> {
        self.machine.read(module, register)
    }

    /// Sets the interlock as the hardware would: not OK stops emission.
    pub fn set_interlock(&mut self, interlock: InterlockState) {
        if interlock != InterlockState::Ok {
            self.machine.state.emission = false;
        }
        self.machine.state.interlock = interlock;
    }

    /// Advances the model's clock; a starved watchdog switches emission off.
    pub fn advance(&mut self, dt: Duration) {
        self.machine.state.advance(dt);
    }
}

impl SerialDevice for FakeSuperK {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.machine.push(bytes);
        while let Some(t) = self.machine.next_request() {
            self.requests.push(t.clone());
            if !self.machine.addressed(&t) {
                continue; // nobody at that address
            }
            let handling = match self.faults.pop_front() {
                Some(Fault::Busy) => Handling::Refuse(MsgType::Busy),
                Some(Fault::CrcError) => Handling::Refuse(MsgType::CrcError),
                Some(Fault::Nack) => Handling::Refuse(MsgType::Nack),
                Some(Fault::DropReply) => Handling::DropReply,
                Some(Fault::CorruptReply) => Handling::CorruptReply,
                Some(Fault::Disconnect) => {
                    self.connected = false;
                    self.machine.clear_input();
                    break;
                }
                Some(Fault::Pass) | None => Handling::Answer,
            };
            let now = self.machine.state.now;
            out.extend(self.machine.answer(&t, now, handling));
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
