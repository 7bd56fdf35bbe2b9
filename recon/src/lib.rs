//! Pure numerics for allphotons: no I/O, no async, no configuration files.
//!
//! - [`scatter`]: time-resolved imaging through a scattering slab (thesis chapter 2): slab
//!   kernels, forward models with adjoints and derivatives, estimators of the optical
//!   properties and of the hidden mask, baselines, and a streaming reconstructor.
//! - [`localize`]: hidden tags around a corner from a relay-wall intensity image (docs/design.md 4.2).
//! - [`stats`]: the statistics helpers everything shares (a Poisson draw safe for any mean).
//!
//! Numerical trouble is reported as values ([`scatter::RecError`], low-confidence flags), never
//! as panics; preconditions that do panic are listed in `# Panics` sections.
#![warn(missing_docs)]

pub mod localize;
pub mod scatter;
pub mod stats;
