//! The simulated side of the rig: Monte Carlo photon transport through scattering slabs
//! ([`mc`]), the replay data drawn from it ([`replay`]) and a simulated SPAD camera, laser and
//! AOTF ([`spad`]), and [`rig`], which puts them behind the `drivers` crate's `Instrument`,
//! `Laser`, `Aotf` and `SpadCamera` traits.
//!
//! This crate does no I/O beyond encoding and decoding replay data through
//! `std::io::{Read, Write}`. No stage or hidden-scene model yet.

#![warn(missing_docs)]

pub mod mc;
pub mod replay;
pub mod rig;
pub mod spad;
