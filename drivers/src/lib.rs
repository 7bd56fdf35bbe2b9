//! Device traits, sans-IO wire-protocol codecs and blocking drivers for the allphotons rig.
//!
//! Data flow: bytes from a [`link`] -> [`codec`] frames -> [`device`] drivers behind the
//! object-safe traits in [`device`]. Codecs do no I/O; drivers are blocking with explicit
//! timeouts, and the daemon runs each on its own thread.
//!
//! **Architecture invariant:** this crate knows nothing of tokio, TOML or the `recon` crate.
#![warn(missing_docs)]

pub mod codec;
pub mod device;
pub mod error;
pub mod link;
#[cfg(feature = "testing")]
pub mod testing;
pub mod transport;

pub use error::{Error, Result};
