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

use crate::codec::apt::Message;
use crate::codec::interbus::{InterlockState, MsgType, Telegram};
use crate::codec::zaber::ZCommand;
use crate::error::{hex, Error, Result};
use crate::link::{HidLink, SerialLink, UsbLink};
use crate::model::apt::{self, AptMachine, AptUnit};
use crate::model::stage::{StageModel, StageModelConfig};
use crate::model::superk::{BenchLaser, Handling, SuperKMachine, SuperKUnit};
use crate::model::zaber::{self, ZaberAxes, ZaberMachine};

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
        self.machine.inbox.push(bytes);
        while let Some(t) = self.machine.inbox.next_request() {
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
                    self.machine.inbox.clear();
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

/// One channel of a [`FakeApt`], as the machine left it after the last request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FakeAptChannel {
    /// Position in counts (the position counter).
    pub position: i32,
    /// Homed since power-up.
    pub homed: bool,
}

/// An APT controller: the [`AptMachine`] (a KDC101 at 0x50 for one channel; the rack at 0x11
/// and its bays 0x21 + i as well) over a stage on a clock that jumps to the end of every
/// motion, so moves complete at once and MOT_MOVE_COMPLETED (long form) / MOT_MOVE_HOMED /
/// MOT_MOVE_STOPPED follow the request's own reply; with a queue of [`Fault`]s, one per
/// request to the controller.
#[derive(Debug)]
pub struct FakeApt {
    /// Each channel by ident (1..=n) after the last request: a read-back for tests.
    pub channels: BTreeMap<u8, FakeAptChannel>,
    /// End of travel in counts (a hardware limit switch): a move beyond it stops there and
    /// still reports MOT_MOVE_COMPLETED (with the limit bit), as a real controller does.
    /// `None`: no end.
    pub max_position: Option<i32>,
    /// The other end of travel in counts, as [`FakeApt::max_position`]. `None`: no end.
    pub min_position: Option<i32>,
    /// Faults for the next requests ([`Fault::DropReply`] and [`Fault::CorruptReply`] also
    /// hit the completion message of a motion they start).
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every request received, in order.
    pub requests: Vec<Message>,
    /// The machine and its stage.
    pub machine: AptMachine,
    /// The fake's clock.
    pub now: Duration,
}

impl Default for FakeApt {
    fn default() -> Self {
        Self::new()
    }
}

impl FakeApt {
    /// One channel (ident 1), at 0, not homed: a KDC101 with a Z8 scale (34 554.96 counts/mm)
    /// at 10 mm/s.
    pub fn new() -> Self {
        Self::with_channels(1)
    }

    /// `n` channels (idents 1..=n; a BBD202-like rack for n > 1), at 0, not homed.
    pub fn with_channels(n: usize) -> Self {
        let unit = AptUnit {
            notes: "fake".into(),
            ..AptUnit::default()
        };
        Self::with_unit(unit, n)
    }

    /// A controller of `unit` with `n` channels at 0 (at 10 mm/s), not homed.
    pub fn with_unit(unit: AptUnit, n: usize) -> Self {
        let stage = StageModel::new(StageModelConfig {
            axes: n,
            travel_mm: (f64::NEG_INFINITY, f64::INFINITY),
            start_mm: 0.0,
            ..StageModelConfig::default()
        });
        let mut fake = FakeApt {
            channels: BTreeMap::new(),
            max_position: None,
            min_position: None,
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
            machine: AptMachine::new(unit, stage),
            now: Duration::ZERO,
        };
        fake.read_back();
        fake
    }

    fn read_back(&mut self) {
        let stage = &self.machine.stage;
        self.channels = (0..stage.axes())
            .map(|axis| {
                let ch = FakeAptChannel {
                    position: self.machine.position(axis, self.now),
                    homed: stage.homed(axis).unwrap_or(false),
                };
                (axis as u8 + 1, ch)
            })
            .collect();
    }
}

impl SerialDevice for FakeApt {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let k = self.machine.counts_per_mm();
        let end = self
            .max_position
            .map_or(f64::INFINITY, |c| f64::from(c) / k);
        self.machine.stage.set_travel_mm((f64::NEG_INFINITY, end));
        self.machine.inbox.push(bytes);
        while let Some(m) = self.machine.inbox.next_request() {
            self.requests.push(m.clone());
            if !self.machine.addressed(&m) {
                continue;
            }
            let handling = match self.faults.pop_front() {
                Some(Fault::Disconnect) => {
                    self.connected = false;
                    self.machine.inbox.clear();
                    break;
                }
                Some(Fault::Busy | Fault::Nack) => apt::Handling::Refuse,
                Some(Fault::DropReply) => apt::Handling::DropReply,
                Some(Fault::CorruptReply) => apt::Handling::CorruptReply,
                Some(Fault::Pass | Fault::CrcError) | None => apt::Handling::Answer,
            };
            out.extend(self.machine.answer(&m, self.now, handling));
            // Moves complete at once: the clock jumps to the end of the motion.
            if let Some(t) = self.machine.stage.settles_at() {
                self.now = self.now.max(t);
            }
            out.extend(self.machine.tick(self.now));
        }
        self.read_back();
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
    /// Position in microsteps (a move gets there at once; BUSY lasts for the polls).
    pub position: i64,
    /// Homed since power-up (else the `WR` warning shows): set when a homing's polls are
    /// over, as the emulator sets it when the homing move ends.
    pub homed: bool,
    /// Polls left that still answer BUSY.
    pub busy_polls: u32,
    /// The motion under way is a homing.
    pub homing: bool,
}

/// A Zaber ASCII device: the [`ZaberMachine`] over axes in microsteps on a clock of status
/// polls (every motion reports BUSY for `busy_polls_per_move` polls, then IDLE), with a queue
/// of [`Fault`]s, one per command to the device.
#[derive(Debug)]
pub struct FakeZaber {
    /// Device address.
    pub device: u8,
    /// Axes 1..=n.
    pub axes: Vec<FakeZaberAxis>,
    /// BUSY polls after each motion command.
    pub busy_polls_per_move: u32,
    /// A hardware limit (every axis), microsteps: a move beyond it stops there and the axis
    /// goes IDLE short of its target. `None`: no limit.
    pub max_position: Option<i64>,
    /// The axes' range, microsteps: a target outside is refused `BADDATA` (the emulator's
    /// range is its stage's travel). `None`: any target.
    pub range: Option<(i64, i64)>,
    /// Faults for the next requests.
    pub faults: VecDeque<Fault>,
    /// Cable in.
    pub connected: bool,
    /// Every command received, in order.
    pub requests: Vec<ZCommand>,
    machine: ZaberMachine,
}

/// The fake's axes as the machine sees them: microsteps on a clock of polls.
struct PolledAxes<'a> {
    axes: &'a mut [FakeZaberAxis],
    busy_polls_per_move: u32,
    max_position: Option<i64>,
    range: Option<(i64, i64)>,
}

impl ZaberAxes for PolledAxes<'_> {
    fn axes(&self) -> usize {
        self.axes.len()
    }
    fn position(&self, axis: usize, _now: Duration) -> i64 {
        self.axes[axis].position
    }
    fn busy(&self, axis: usize, _now: Duration) -> bool {
        self.axes[axis].busy_polls > 0
    }
    fn homed(&self, axis: usize) -> bool {
        self.axes[axis].homed
    }
    fn in_range(&self, _axis: usize, target: i64) -> bool {
        self.range
            .is_none_or(|(lo, hi)| (lo..=hi).contains(&target))
    }
    fn settle(&mut self, _now: Duration) {
        for a in self
            .axes
            .iter_mut()
            .filter(|a| a.busy_polls == 0 && a.homing)
        {
            a.homing = false;
            a.homed = true;
        }
    }
    fn home(&mut self, axis: usize, _now: Duration) {
        let a = &mut self.axes[axis];
        a.position = 0;
        a.homed = false;
        a.homing = true;
        a.busy_polls = self.busy_polls_per_move;
    }
    fn move_to(&mut self, axis: usize, target: i64, _now: Duration) {
        let a = &mut self.axes[axis];
        a.position = target.min(self.max_position.unwrap_or(i64::MAX));
        a.homing = false;
        a.busy_polls = self.busy_polls_per_move;
    }
    fn stop(&mut self, axis: usize, _now: Duration) {
        let a = &mut self.axes[axis];
        a.homing = false;
        a.busy_polls = 0;
    }
    fn polled(&mut self, axis: usize, _now: Duration) {
        let a = &mut self.axes[axis];
        a.busy_polls = a.busy_polls.saturating_sub(1);
    }
}

impl FakeZaber {
    /// Device 1 with `axes` axes at 0, not homed, no range, no limit.
    pub fn new(axes: usize) -> Self {
        FakeZaber {
            device: 1,
            axes: vec![FakeZaberAxis::default(); axes],
            busy_polls_per_move: 2,
            max_position: None,
            range: None,
            faults: VecDeque::new(),
            connected: true,
            requests: Vec::new(),
            machine: ZaberMachine::new(1),
        }
    }
}

impl SerialDevice for FakeZaber {
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.machine.device = self.device;
        self.machine.inbox.push(bytes);
        while let Some(c) = self.machine.inbox.next_request() {
            self.requests.push(c.clone());
            if !self.machine.addressed(&c) {
                continue;
            }
            let handling = match self.faults.pop_front() {
                Some(Fault::Disconnect) => {
                    self.connected = false;
                    self.machine.inbox.clear();
                    return out;
                }
                Some(Fault::Busy | Fault::Nack) => zaber::Handling::Refuse,
                Some(Fault::DropReply) => zaber::Handling::DropReply,
                Some(Fault::CorruptReply) => zaber::Handling::CorruptReply,
                Some(Fault::Pass | Fault::CrcError) | None => zaber::Handling::Answer,
            };
            let mut axes = PolledAxes {
                axes: &mut self.axes,
                busy_polls_per_move: self.busy_polls_per_move,
                max_position: self.max_position,
                range: self.range,
            };
            // The fake's clock is its polls: no time passes.
            out.extend(self.machine.answer(&mut axes, &c, Duration::ZERO, handling));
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

    let crate::transport::serial::PtyPair {
        mut master,
        slave,
        path,
    } = crate::transport::serial::pty_pair()?;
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
