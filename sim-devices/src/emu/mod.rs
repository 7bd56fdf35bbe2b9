//! Emulators that speak the real wire protocols on a pseudo-terminal, so the real serial
//! drivers (or any other client) can be tested against simulated devices through the real
//! transport.
//!
//! Each emulator is a protocol front end ([`Protocol`]) over the simulated device state:
//! [`nkt::SuperKEmulator`] (NKT Interbus: SuperK EXTREME + SELECT RF driver) over
//! [`crate::rig::SimOptics`], the shared optical state the simulated camera sees;
//! [`apt::AptEmulator`] (Thorlabs APT) and [`zaber::ZaberEmulator`] (Zaber ASCII) over
//! [`stage::StageModel`] (a stage model with an injected clock and completion events).
//! Framing and message encoding come from the `drivers` crate's sans-IO codecs; nothing here
//! re-implements a codec.
//!
//! [`Emulator::spawn`] serves a front end on a new pty from a thread with its own clock (the
//! time since it started), which drives the state: the laser's watchdog switches emission off
//! when no telegram reaches the main module for longer than its interval, and stage moves
//! take distance / velocity and then report completion.
//!
//! [`spad_usb::SpadUsbEmulator`] is the simulated camera behind the drivers' `UsbLink` (no pty:
//! USB has no pseudo-device), serving [`crate::rig::SimCamera`] frames in the SPAD wire format;
//! [`lmm5::Lmm5Emulator`] is the LMM5 combiner behind the `HidLink`. [`plug`] puts either on
//! an emulated bus (the drivers' `UsbBus` / `HidBus`) that a test unplugs and plugs back in.
//!
//! Faults ([`Faults`]) are aimed at requests by number (the n-th request the device
//! receives) or at "the next request"; each front end applies them the way its protocol
//! allows (see [`Fault`]).
//!
//! **Architecture invariant:** the pty is the only I/O in this crate, and it goes through the
//! `drivers` crate's transport (nothing here names serialport).

pub mod apt;
pub mod lmm5;
pub mod nkt;
pub mod plug;
pub mod spad_usb;
pub mod stage;
pub mod zaber;

use std::collections::{BTreeMap, VecDeque};
use std::fmt;
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use allphotons_drivers::link::SerialLink;
use allphotons_drivers::transport::serial::SerialPortLink;
use allphotons_drivers::Result;

/// Bytes an [`Emulator`] has received from and sent to the host ([`Emulator::traffic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Traffic {
    /// Bytes received from the host.
    pub received: u64,
    /// Bytes sent to the host.
    pub sent: u64,
}

/// A fault injected into the handling of one request.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Fault {
    /// Carry out the request but lose its reply (APT and moves: lose the completion message).
    DropReply,
    /// Carry out the request and damage the reply: a flipped CRC byte (Interbus), a wrong LRC
    /// checksum (Zaber), a damaged message ID (APT, which has no checksum).
    CorruptReply,
    /// Refuse without carrying out: BUSY (Interbus), `RJ ... AGAIN` (Zaber), an HW_RESPONSE
    /// error report (APT, which has no busy answer).
    Busy,
    /// Refuse as not allowed: NACK (Interbus); on APT and Zaber the same as [`Fault::Busy`].
    Nack,
    /// Hang: ignore this request and everything that arrives for the given time, and send
    /// nothing (no replies, no completions); traffic in that time does not feed the watchdog.
    Stall(Duration),
    /// Unplug: close the pty, so the client sees the port vanish; the device state runs on
    /// without a link (an armed watchdog still switches emission off).
    Disconnect,
}

impl Fault {
    /// The name used in fault specifications.
    pub fn name(&self) -> &'static str {
        match self {
            Fault::DropReply => "drop",
            Fault::CorruptReply => "corrupt",
            Fault::Busy => "busy",
            Fault::Nack => "nack",
            Fault::Stall(_) => "stall",
            Fault::Disconnect => "disconnect",
        }
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fault::Stall(d) => write!(f, "stall:{}", d.as_secs_f64()),
            other => f.write_str(other.name()),
        }
    }
}

/// How long [`Fault::Stall`] lasts when the specification does not say.
pub const DEFAULT_STALL: Duration = Duration::from_secs(2);

#[derive(Debug, Default)]
struct FaultState {
    /// Faults by the 1-based number of the request they hit.
    at: BTreeMap<u64, Fault>,
    /// Faults for the next requests, in order.
    next: VecDeque<Fault>,
    /// Requests received so far.
    requests: u64,
    /// Faults applied, with the request number.
    applied: Vec<(u64, Fault)>,
}

/// The faults planned for an emulator; cloning shares them, so a test can aim a fault after
/// the emulator has started.
#[derive(Debug, Clone, Default)]
pub struct Faults(Arc<Mutex<FaultState>>);

impl Faults {
    /// No faults.
    pub fn none() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, FaultState> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Parses `KIND@N[,KIND@N...]`: KIND is `drop`, `corrupt`, `busy`, `nack`, `stall` (with
    /// an optional duration in seconds, `stall:1.5@N`; 2 s if omitted) or `disconnect`, and N
    /// the 1-based number of the request it hits. An empty string means no faults.
    pub fn parse(spec: &str) -> std::result::Result<Self, String> {
        let faults = Faults::none();
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (kind, n) = item.split_once('@').ok_or_else(|| {
                format!("fault {item:?}: expected KIND@N, e.g. drop@3 (N = request number)")
            })?;
            let n: u64 = n
                .parse()
                .ok()
                .filter(|&n| n >= 1)
                .ok_or_else(|| format!("fault {item:?}: N must be a request number >= 1"))?;
            let (name, arg) = match kind.split_once(':') {
                Some((k, a)) => (k, Some(a)),
                None => (kind, None),
            };
            let fault = match (name, arg) {
                ("drop", None) => Fault::DropReply,
                ("corrupt", None) => Fault::CorruptReply,
                ("busy", None) => Fault::Busy,
                ("nack", None) => Fault::Nack,
                ("disconnect", None) => Fault::Disconnect,
                ("stall", None) => Fault::Stall(DEFAULT_STALL),
                ("stall", Some(s)) => Fault::Stall(
                    s.parse::<f64>()
                        .ok()
                        .filter(|s| s.is_finite() && *s > 0.0 && *s <= 3600.0)
                        .map(Duration::from_secs_f64)
                        .ok_or_else(|| {
                            format!("fault {item:?}: the stall time must be 0 < s <= 3600 seconds")
                        })?,
                ),
                _ => {
                    return Err(format!(
                        "fault {item:?}: unknown kind {kind:?}; use drop, corrupt, busy, nack, stall[:SECONDS] or disconnect"
                    ))
                }
            };
            if faults.lock().at.insert(n, fault).is_some() {
                return Err(format!("fault {item:?}: request {n} already has a fault"));
            }
        }
        Ok(faults)
    }

    /// Aims `fault` at request number `n` (1-based).
    pub fn at(&self, n: u64, fault: Fault) -> &Self {
        self.lock().at.insert(n, fault);
        self
    }

    /// Aims `fault` at the next request not already aimed at.
    pub fn next(&self, fault: Fault) -> &Self {
        self.lock().next.push_back(fault);
        self
    }

    /// Counts one request received and returns the fault aimed at it, if any.
    pub fn take(&self) -> Option<Fault> {
        let mut s = self.lock();
        s.requests += 1;
        let n = s.requests;
        let f = s.at.remove(&n).or_else(|| s.next.pop_front());
        if let Some(f) = f {
            s.applied.push((n, f));
        }
        f
    }

    /// Requests received so far.
    pub fn requests(&self) -> u64 {
        self.lock().requests
    }

    /// Faults applied so far, with the number of the request each hit.
    pub fn applied(&self) -> Vec<(u64, Fault)> {
        self.lock().applied.clone()
    }

    /// Faults planned and not yet applied.
    pub fn pending(&self) -> usize {
        let s = self.lock();
        s.at.len() + s.next.len()
    }
}

/// What a front end wants done after some bytes arrived.
#[derive(Debug, Default, PartialEq)]
pub struct Output {
    /// Bytes to send to the host.
    pub bytes: Vec<u8>,
    /// Hang for this long (sending `bytes` first).
    pub stall: Option<Duration>,
    /// Close the link (after sending `bytes`).
    pub disconnect: bool,
}

impl Output {
    /// Applies a stall or disconnect fault; returns whether the request should be processed.
    pub fn apply(&mut self, fault: Option<Fault>) -> bool {
        match fault {
            Some(Fault::Stall(d)) => {
                self.stall = Some(d);
                false
            }
            Some(Fault::Disconnect) => {
                self.disconnect = true;
                false
            }
            _ => true,
        }
    }

    /// Whether the requests after this one should be left unread (a stall or disconnect).
    pub fn halted(&self) -> bool {
        self.stall.is_some() || self.disconnect
    }
}

/// A protocol front end over simulated device state.
///
/// `now` is the emulator's clock (time since it started; only moves forward).
pub trait Protocol: Send + 'static {
    /// A short name for messages (`nkt`, `apt`, `zaber`).
    fn name(&self) -> &'static str;
    /// Takes bytes the host sent. Complete requests are handled in order; after a request
    /// that stalls or disconnects, the rest is dropped.
    fn receive(&mut self, bytes: &[u8], now: Duration) -> Output;
    /// Time has passed: advances the device state and returns unsolicited bytes (move
    /// completions).
    fn tick(&mut self, now: Duration) -> Vec<u8>;
}

#[derive(Debug, Default)]
struct RunState {
    disconnected: bool,
    stalls: u64,
    bytes_in: u64,
    bytes_out: u64,
}

/// A front end served on a pty by its own thread; dropping it stops the thread and closes the
/// pty.
pub struct Emulator {
    path: String,
    started: Instant,
    name: &'static str,
    stop: Arc<AtomicBool>,
    state: Arc<Mutex<RunState>>,
    thread: Option<JoinHandle<()>>,
}

impl fmt::Debug for Emulator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Emulator")
            .field("name", &self.name)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

/// How often the serving thread looks for bytes and advances the clock.
const POLL: Duration = Duration::from_millis(2);

impl Emulator {
    /// Creates a pty and serves `protocol` on its master side.
    pub fn spawn(mut protocol: impl Protocol) -> Result<Self> {
        let allphotons_drivers::transport::serial::PtyPair {
            mut master,
            slave,
            path,
        } = allphotons_drivers::transport::serial::pty_pair()?;
        master.set_timeout(POLL)?;
        let name = protocol.name();
        let stop = Arc::new(AtomicBool::new(false));
        let state = Arc::new(Mutex::new(RunState::default()));
        let (flag, st) = (stop.clone(), state.clone());
        let started = Instant::now();
        let thread = std::thread::Builder::new()
            .name(format!("emulate-{name}"))
            .spawn(move || serve(master, slave, &mut protocol, started, &flag, &st))
            .map_err(|e| allphotons_drivers::Error::Io {
                kind: e.kind(),
                message: format!("cannot start the {name} emulator thread: {e}"),
            })?;
        Ok(Emulator {
            path,
            started,
            name,
            stop,
            state,
            thread: Some(thread),
        })
    }

    /// The pty's path: what a client opens as its serial port.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The emulator's clock: the time since it started, the `now` its device state runs on.
    pub fn now(&self) -> Duration {
        self.started.elapsed()
    }

    fn lock(&self) -> MutexGuard<'_, RunState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether an injected disconnect (or a failed pty) has ended serving.
    pub fn disconnected(&self) -> bool {
        self.lock().disconnected
    }

    /// Stalls injected so far.
    pub fn stalls(&self) -> u64 {
        self.lock().stalls
    }

    /// Bytes received from and sent to the host so far.
    pub fn traffic(&self) -> Traffic {
        let s = self.lock();
        Traffic {
            received: s.bytes_in,
            sent: s.bytes_out,
        }
    }

    /// Stops serving and closes the pty.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Serves until stopped. The slave side stays open while serving so the master never reads
/// EIO between clients. After a disconnect (injected, or the pty failing) both sides are
/// closed and the device state runs on without a link until stopped: an emitting laser is
/// still switched off by its watchdog, a moving stage still arrives.
fn serve(
    mut master: SerialPortLink,
    slave: SerialPortLink,
    protocol: &mut dyn Protocol,
    start: Instant,
    stop: &AtomicBool,
    state: &Mutex<RunState>,
) {
    let lock = || state.lock().unwrap_or_else(|p| p.into_inner());
    let mut stalled_until = Duration::ZERO;
    let mut buf = [0u8; 1024];
    while !stop.load(Ordering::Relaxed) {
        let got = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
            Err(_) => break,
        };
        let now = start.elapsed();
        let stalled = now < stalled_until;
        let mut out = Output::default();
        if got > 0 {
            lock().bytes_in += got as u64;
            if !stalled {
                out = protocol.receive(&buf[..got], now);
            }
        }
        let unsolicited = protocol.tick(start.elapsed());
        if !stalled {
            out.bytes.extend(unsolicited);
        }
        if !out.bytes.is_empty() {
            if master.write_all(&out.bytes).is_err() || master.flush().is_err() {
                break;
            }
            lock().bytes_out += out.bytes.len() as u64;
        }
        if out.disconnect {
            break;
        }
        if let Some(d) = out.stall {
            stalled_until = now + d;
            lock().stalls += 1;
        }
    }
    if stop.load(Ordering::Relaxed) {
        return;
    }
    // Marked before the pty closes, so a client that sees the port vanish sees the flag too.
    lock().disconnected = true;
    drop(master);
    drop(slave);
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(POLL);
        protocol.tick(start.elapsed());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_specifications_parse_and_hit_the_numbered_requests() {
        let f = Faults::parse("drop@2, corrupt@3,stall:0.5@4,disconnect@6").unwrap();
        f.next(Fault::Busy);
        assert_eq!(
            f.take(),
            Some(Fault::Busy),
            "request 1 takes the queued fault"
        );
        assert_eq!(f.take(), Some(Fault::DropReply));
        assert_eq!(f.take(), Some(Fault::CorruptReply));
        assert_eq!(f.take(), Some(Fault::Stall(Duration::from_millis(500))));
        assert_eq!(f.take(), None);
        assert_eq!(f.take(), Some(Fault::Disconnect));
        assert_eq!(f.requests(), 6);
        assert_eq!(f.applied().len(), 5);
        assert_eq!(f.pending(), 0);
        assert_eq!(
            Faults::parse("stall@1").unwrap().take(),
            Some(Fault::Stall(DEFAULT_STALL))
        );
        assert!(Faults::parse("").unwrap().take().is_none());
    }

    #[test]
    fn bad_fault_specifications_say_what_is_wrong() {
        let e = Faults::parse("drop").unwrap_err();
        assert!(e.contains("expected KIND@N"), "{e}");
        let e = Faults::parse("drop@0").unwrap_err();
        assert!(e.contains("request number >= 1"), "{e}");
        let e = Faults::parse("melt@2").unwrap_err();
        assert!(e.contains("unknown kind \"melt\""), "{e}");
        let e = Faults::parse("stall:-1@2").unwrap_err();
        assert!(e.contains("stall time"), "{e}");
        let e = Faults::parse("drop@2,busy@2").unwrap_err();
        assert!(e.contains("already has a fault"), "{e}");
    }
}
