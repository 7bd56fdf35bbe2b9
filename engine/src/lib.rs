//! The acquisition engine: what runs the rig, below any service or command line.
//!
//! - [`acquire`]: one timed acquisition (laser pre-flight and emission guard, camera ingest
//!   into the histogram kernels, the lossless run writer, the live reconstruction beside it);
//! - [`scan`]: stage scans (plan, pre-flight against the soft limits, per-point acquisition and
//!   localisation, resume, the calibration report);
//! - [`rig`]: the devices of a `rig.toml` opened through the real drivers (SuperK with its
//!   SELECT, APT and Zaber stages) and the laser mirrored into the simulated optics;
//! - [`scatter_setup`]: a measurement folder and a [`scatter_setup::ReconModel`] to `recon`'s
//!   numerical scene;
//! - [`report`]: a reconstruction of a measurement folder with its `result.json` and PNGs, and
//!   a run's report (export, then reconstruct).
//!
//! **Architecture invariant:** the engine knows devices through the `drivers` traits, data
//! through `runstore` and `files`, physics through `recon`; it knows no HTTP, no async runtime
//! and no command line (no axum, tokio or clap in its dependencies; a test checks this).
//! Emission is on only inside an `EmissionGuard`, which switches it off on every path out.
//!
//! Errors are typed per module (`acquire::AcquireError`, `scan::ScanError`,
//! `cases::CaseError`, `report::ReportError`, `rig::RigError`, `scatter_setup::SceneError`);
//! a cause is part of the message, never a separate `source`, so `{e}` and `{e:#}` read the
//! same whether a caller formats the error itself or through `anyhow`.

pub mod acquire;
pub mod cases;
mod chain;
pub mod documents;
pub mod ptu_replay;
pub mod report;
pub mod rig;
pub mod scan;
pub mod scatter_setup;
