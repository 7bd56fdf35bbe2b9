//! Device traits, sans-IO wire-protocol codecs and blocking drivers for the allphotons rig.
//!
//! Data flow: bytes from a [`link`] -> [`codec`] frames -> [`device`] drivers behind the
//! object-safe traits in [`device`]. Codecs do no I/O; drivers are blocking with explicit
//! timeouts, and the daemon runs each on its own thread. [`model`] holds the instruments'
//! protocol state machines (sans-IO, on a clock the caller passes), which the fakes of
//! `testing` and the emulators of `allphotons_sim_devices::emu` both run.
//!
//! **Architecture invariant:** this crate knows nothing of tokio, TOML or the `recon` crate.
#![warn(missing_docs)]

pub mod codec;
pub mod device;
pub mod error;
pub mod link;
pub mod model;
#[cfg(feature = "testing")]
pub mod testing;
pub mod transport;

pub use error::{Error, Result};
