//! The simulated side of the rig: Monte Carlo photon transport through scattering slabs
//! ([`mc`]), the replay data drawn from it ([`replay`]) and a simulated SPAD camera, laser and
//! AOTF ([`spad`]), and [`rig`], which puts them behind the `drivers` crate's `Instrument`,
//! `Laser`, `Aotf` and `SpadCamera` traits; a simulated translation stage ([`stage`], behind
//! `Stage`) and the hidden tag scene it carries ([`scene`]), whose wall image the simulated
//! camera serves in photon-counting mode.
//!
//! This crate does no I/O beyond encoding and decoding replay data through
//! `std::io::{Read, Write}`.

#![warn(missing_docs)]

pub mod mc;
pub mod replay;
pub mod rig;
pub mod scene;
pub mod spad;
pub mod stage;
