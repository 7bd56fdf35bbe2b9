//! allphotons' file formats: measurement folders, `.npy` arrays and report pictures.
//!
//! Everything that touches the file system for a measurement lives here, so `recon` stays
//! pure and `config` only ever sees text.
//!
//! **Architecture invariant:** this crate knows files and nothing else: no devices, no
//! threads, no service, no command line; it depends only on `config` (for `scene.toml`) and
//! the array and picture codecs.
//!
//! Arrays keep the NumPy axis order of the folder contract, (rows, columns, time bins) =
//! (y, x, t).
//!
//! - [`folder`]: `load_measurement`, `write_measurement`, `load_mask`;
//! - [`npy`]: `read_histogram`, `read_array2`, `read_array1`, `write_npy`;
//! - [`chart`]: `Chart` (scatter and line charts), `write_panels` (images with colour bars),
//!   each as PNG and SVG, text in the embedded DejaVu Sans;
//! - [`provenance`]: `Provenance` (software version and commit, UTC time, command line or
//!   request, input files' SHA-256), written into every result.json and run manifest;
//! - [`hdf5`]: `Tree`, a small HDF5 writer (groups, n-D datasets, attributes) over the
//!   pure-Rust `hdf5-writer` crate;
//! - [`increments`]: `write_increments` (a run's histogram increments, one HDF5 file per block,
//!   the files its event-model documents reference);
//! - [`point_image`]: `write_point_image` (a scan point's image as an HDF5 file beside its
//!   `.npy`, the file the scan's event-model documents reference);
//! - [`nexus`]: `write_nexus` (a measurement, its rig and its reconstruction as NeXus/HDF5);
//! - [`photon_hdf5`]: `write_photon_hdf5` (a photon-mode run as Photon-HDF5 0.5);
//! - [`ptu`]: `PtuReader` (PicoQuant TTTR files: header tags and T2 / T3 records, streamed).
//!
//! Errors are [`IoError`]s whose messages name the file (and the key, axis or index) and say
//! what to do about it.

pub mod chart;
mod error;
pub mod folder;
pub mod hdf5;
pub mod increments;
pub mod nexus;
pub mod npy;
pub mod photon_hdf5;
pub mod point_image;
pub mod provenance;
pub mod ptu;

pub use error::IoError;
