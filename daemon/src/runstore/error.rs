//! The error type of the run store.

use std::path::{Path, PathBuf};

use allphotons_config::ConfigErrors;

use super::record::RecordError;
use crate::io::IoError;

/// A run could not be created, written, read, recovered or exported; Display says what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunStoreError {
    /// Reading a run file failed.
    #[error("cannot read {}: {error}; check the run store folder (--store)", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// Writing a run file failed.
    #[error(
        "cannot write {}: {error}; check that the store folder is writable and the disk not full",
        path.display()
    )]
    Write {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// No run folder with this id.
    #[error("no run {id} in {}; `allphotons runs list --store DIR` shows the runs", store.display())]
    NoSuchRun {
        /// The id asked for.
        id: String,
        /// The store searched.
        store: PathBuf,
    },
    /// A run id that is not a plain folder name.
    #[error("run id {0:?} is not a plain folder name; use an id from `allphotons runs list`")]
    BadId(String),
    /// `manifest.json` is not a valid manifest.
    #[error("{}: not a valid run manifest ({reason}); run `allphotons runs recover ID`", path.display())]
    BadManifest {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        reason: String,
    },
    /// A record that cannot be appended.
    #[error("run {run_id}: {error}")]
    Record {
        /// The run.
        run_id: String,
        /// What is wrong with the record.
        error: RecordError,
    },
    /// The bounded channel to the writer is full: the disk does not keep up; the run fails.
    #[error(
        "run {run_id} failed: the run writer fell behind ({capacity} records queued); \
         no record was dropped silently, but the run is stopped - use a faster disk or a \
         longer increment interval"
    )]
    WriterBehind {
        /// The run.
        run_id: String,
        /// The channel capacity.
        capacity: usize,
    },
    /// The writer thread stopped with an error; the run fails.
    #[error("run {run_id} failed: the run writer stopped: {reason}")]
    WriterFailed {
        /// The run.
        run_id: String,
        /// Why it stopped.
        reason: String,
    },
    /// Recovery asked of a run that is not running.
    #[error("run {run_id} is {state}, not running; there is nothing to recover")]
    NotRunning {
        /// The run.
        run_id: String,
        /// Its state.
        state: &'static str,
    },
    /// Export of a run without histogram records.
    #[error("run {0} holds no histogram records; there is nothing to export")]
    NoHistogram(String),
    /// Histogram increments of different shapes in one run.
    #[error(
        "run {run_id}: record {index} has histogram shape {found:?} but earlier records have \
         {expected:?}; the run cannot be exported as one histogram"
    )]
    ShapeMismatch {
        /// The run.
        run_id: String,
        /// The record index.
        index: u64,
        /// The first shape seen.
        expected: (u32, u32, u32),
        /// This record's shape.
        found: (u32, u32, u32),
    },
    /// Export without a scene.
    #[error("run {0} has no scene.toml in its manifest; pass one with --scene FILE")]
    NoScene(String),
    /// The scene to export is invalid.
    #[error("{0}")]
    Scene(ConfigErrors),
    /// Writing the measurement folder failed.
    #[error("{0}")]
    Io(#[from] IoError),
}

impl RunStoreError {
    pub(crate) fn write(path: &Path, error: std::io::Error) -> Self {
        RunStoreError::Write {
            path: path.to_owned(),
            error,
        }
    }
}
