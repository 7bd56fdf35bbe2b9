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
