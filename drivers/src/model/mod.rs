//! Device models: what an instrument answers on its bus, as a state machine over the device's
//! state, with no I/O and no clock of its own (the caller passes the time).
//!
//! One machine per instrument serves both the in-memory fakes the drivers are tested against
//! (`crate::testing`, feature `testing`: a clock advanced by hand, answers at once) and the
//! real-time emulators of `allphotons_sim_devices::emu` (a pty, the simulated rig's state), so a
//! reply the driver tests rely on is the reply the emulator sends. Each machine reuses the
//! codecs for every byte; what it adds is device behaviour, marked with its section of
//! `docs/protocols.md`.
//!
//! - [`superk`]: the SuperK EXTREME main module and the SELECT RF driver on NKT Interbus.
//! - [`apt`]: a Thorlabs APT controller (a K-cube, or a rack with bays) over [`stage`].
//! - [`zaber`]: a Zaber ASCII device over axes in microsteps ([`stage`] for the emulator).
//! - [`stage`]: the translation stage the motion controllers drive: positions in mm, moves
//!   that take distance / velocity, homing, stop, completion events.

pub mod apt;
pub mod stage;
pub mod superk;
pub mod zaber;

use std::marker::PhantomData;

use crate::codec::apt::{AptFramer, Message};
use crate::codec::interbus::{InterbusFramer, Telegram};
use crate::codec::zaber::{ZCommand, ZaberFramer};
use crate::codec::{Framer, RxBuffer};

/// A request a device model reads off its bus: how the bus is cut into frames and how a frame
/// decodes.
pub trait Request: Sized {
    /// The bus's framing.
    type Framer: Framer;
    /// The request in `frame`; `None`: a frame the device cannot read.
    fn decode(frame: &[u8]) -> Option<Self>;
}

impl Request for Telegram {
    type Framer = InterbusFramer;
    fn decode(frame: &[u8]) -> Option<Self> {
        Telegram::decode(frame).ok()
    }
}

impl Request for Message {
    type Framer = AptFramer;
    fn decode(frame: &[u8]) -> Option<Self> {
        Message::decode(frame).ok()
    }
}

impl Request for ZCommand {
    type Framer = ZaberFramer;
    fn decode(frame: &[u8]) -> Option<Self> {
        ZCommand::parse(frame).ok()
    }
}

/// The bytes a device model has received, read as requests `R`: a frame that does not decode
/// is skipped, as a device ignores what it cannot read.
#[derive(Debug)]
pub struct Inbox<R> {
    rx: RxBuffer,
    kind: PhantomData<fn() -> R>,
}

impl<R: Request> Inbox<R> {
    /// Nothing received.
    pub fn new() -> Self {
        Inbox {
            rx: RxBuffer::new(),
            kind: PhantomData,
        }
    }

    /// Takes bytes from the bus.
    pub fn push(&mut self, bytes: &[u8]) {
        self.rx.push(bytes);
    }

    /// The next whole request received, skipping frames that do not decode.
    pub fn next_request(&mut self) -> Option<R> {
        while let Some(frame) = self.rx.pop_frame::<R::Framer>() {
            if let Some(r) = R::decode(&frame) {
                return Some(r);
            }
        }
        None
    }

    /// Drops what is left of the bytes received (after a stall or an unplugged cable).
    pub fn clear(&mut self) {
        self.rx.clear();
    }
}

impl<R: Request> Default for Inbox<R> {
    fn default() -> Self {
        Self::new()
    }
}

/// How a motion controller's machine ([`apt`], [`zaber`]) handles one request, as the fault
/// plan of the fake or emulator that runs it decides (each protocol's module says what a
/// damaged reply and a refusal are there).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handling {
    /// Carry it out and answer.
    Answer,
    /// Carry it out and send no reply.
    DropReply,
    /// Carry it out and damage the reply.
    CorruptReply,
    /// Refuse without carrying it out.
    Refuse,
}
