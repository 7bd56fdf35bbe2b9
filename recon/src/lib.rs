//! Pure numerics for allphotons: no I/O, no TOML, no async. Problems in the data come back as
//! error values or flags, never as panics.
//!
//! - [`localize`]: hidden tags around a corner from a relay-wall intensity image (DESIGN.md 4.2).

pub mod localize;
