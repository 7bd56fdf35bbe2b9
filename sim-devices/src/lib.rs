//! The simulated side of the rig: Monte Carlo photon transport through scattering slabs
//! ([`mc`]), the replay data drawn from it ([`replay`]) and a simulated SPAD camera, laser and
//! AOTF ([`spad`]), and [`rig`], which puts them behind the `drivers` crate's `Instrument`,
//! `Laser`, `Aotf` and `SpadCamera` traits; a simulated translation stage ([`stage`], behind
//! `Stage`) and the hidden tag scene it carries ([`scene`]), whose wall image the simulated
//! camera serves in photon-counting mode. [`emu`] serves the simulated source and a stage
//! model on a pseudo-terminal in the real wire protocols (NKT Interbus, Thorlabs APT, Zaber
//! ASCII), so the real serial drivers can be tested against them.
//!
//! This crate does no file I/O: replay data go through `std::io::{Read, Write}`, and the
//! emulators' pty is opened through the `drivers` crate's serial transport.

#![warn(missing_docs)]

pub mod emu;
pub mod mc;
pub mod replay;
pub mod rig;
pub mod scene;
pub mod spad;
pub mod stage;
