//! The simulated side of the rig: Monte Carlo photon transport through scattering slabs
//! ([`mc`]), the replay data drawn from it ([`replay`]) and a simulated SPAD camera, laser and
//! AOTF ([`spad`]).
//!
//! Device models (SPAD camera, laser, stage) will implement the `drivers` crate's traits once
//! those exist; this crate does no I/O beyond encoding and decoding replay data through
//! `std::io::{Read, Write}`.

#![warn(missing_docs)]

pub mod mc;
pub mod replay;
pub mod spad;
