//! The error type of the run store.
//!
//! Messages name the run and the file relative to the store (`<run id>/records.log`), never
//! the store's absolute path: they reach HTTP clients through the API (issue 13). The full
//! path stays in the variant for callers that need it.

use std::path::{Path, PathBuf};

use allphotons_config::limits::MAX_RUN_ID_CHARS;
use allphotons_config::ConfigErrors;

use super::record::RecordError;
use allphotons_files::IoError;

/// A run could not be created, written, read, recovered or exported; Display says what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunStoreError {
    /// Reading a run file failed.
    #[error("cannot read {file}: {error}; check the run store folder (--store)")]
    Read {
        /// The file relative to the store, `<run id>/<name>` (see [`in_store`]).
        file: String,
        /// The full path.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// Writing a run file failed.
    #[error(
        "cannot write {file}: {error}; check that the store folder is writable and the disk \
         not full"
    )]
    Write {
        /// The file relative to the store (see [`in_store`]).
        file: String,
        /// The full path.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// No run folder with this id.
    #[error("no run {id} in the run store; `allphotons runs list --store DIR` shows the runs")]
    NoSuchRun {
        /// The id asked for.
        id: String,
        /// The store searched.
        store: PathBuf,
    },
    /// A run id that is not a plain name of the form the store makes.
    #[error(
        "run id {0:?} is not a plain folder name (letters, digits, '.', '_' and '-', no \
         leading dot, no '..', at most {MAX_RUN_ID_CHARS} characters); use an id from \
         `allphotons runs list`"
    )]
    BadId(String),
    /// `manifest.json` is not a valid manifest.
    #[error(
        "{file}: not a valid run manifest ({reason}); `allphotons runs recover {run_id}` \
         rebuilds it from the run's log"
    )]
    BadManifest {
        /// The run (its folder name).
        run_id: String,
        /// The file relative to the store.
        file: String,
        /// The full path.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Another process holds the run's writer lock.
    #[error(
        "run {run_id} is being written by a live process ({}); let it finish or stop it, then \
         try again",
        pid_text(.pid)
    )]
    Locked {
        /// The run.
        run_id: String,
        /// The writer's process id, as it recorded it in `writer.lock`.
        pid: Option<u32>,
    },
    /// Neither the manifest nor the log of a run can be read: nothing to rebuild from.
    #[error(
        "run {run_id} cannot be rebuilt: its manifest is unusable ({manifest}) and its log \
         cannot be read ({log}); restore the run folder from a backup or remove it"
    )]
    Unrecoverable {
        /// The run.
        run_id: String,
        /// What is wrong with the manifest.
        manifest: String,
        /// Why the log cannot be read.
        log: String,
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
    /// The documents of a run were asked for out of order (a bug in the caller).
    #[error("{file}: {what}")]
    DocumentOrder {
        /// The documents file relative to the store.
        file: String,
        /// What was asked.
        what: String,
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
    /// A run whose manifest lacks what an export needs.
    #[error("{file}: {what}")]
    Invalid {
        /// The manifest relative to the store.
        file: String,
        /// What is missing or wrong.
        what: String,
    },
    /// A Photon-HDF5 export of a run that kept no photons.
    #[error(
        "run {0} kept no photons (it was not acquired in photon mode: `acquire --photon-mode`, \
         or `photon_mode: true` in POST /api/acquisitions); export it as npy or nexus instead"
    )]
    NoPhotons(String),
    /// Photon batches of different sensors or TDCs in one run.
    #[error(
        "run {run_id}: record {index} is a photon batch of a {found:?} (rows, columns, codes) \
         sensor but earlier batches have {expected:?}; the run cannot be exported as one file"
    )]
    PhotonShapeMismatch {
        /// The run.
        run_id: String,
        /// Index of the first record that disagrees.
        index: u64,
        /// The shape of the first batch.
        expected: (u32, u32, u32),
        /// This batch's shape.
        found: (u32, u32, u32),
    },
    /// More photons than an export holds in memory.
    #[error(
        "run {run_id} holds more than {limit} photons, the most an export reads \
         (limits::MAX_RUN_DETECTIONS)"
    )]
    TooManyPhotons {
        /// The run.
        run_id: String,
        /// The limit.
        limit: u64,
    },
    /// The scene to export is invalid.
    #[error("{0}")]
    Scene(ConfigErrors),
    /// Writing the measurement folder failed.
    #[error("{0}")]
    Io(#[from] IoError),
}

impl RunStoreError {
    /// A failed write of `path`, a file of the store at `root`.
    pub(crate) fn write(root: &Path, path: &Path, error: std::io::Error) -> Self {
        RunStoreError::Write {
            file: in_store(root, path),
            path: path.to_owned(),
            error,
        }
    }

    /// A failed read of `path`, a file of the store at `root`.
    pub(crate) fn read(root: &Path, path: &Path, error: std::io::Error) -> Self {
        RunStoreError::Read {
            file: in_store(root, path),
            path: path.to_owned(),
            error,
        }
    }
}

fn pid_text(pid: &Option<u32>) -> String {
    match pid {
        Some(pid) => format!("pid {pid}"),
        None => "pid unknown".to_owned(),
    }
}

/// `path` as messages show it: relative to the store `root` (`<run id>/records.log`), `the
/// run store folder` for the root itself, and only the file name for a path outside it.
pub fn in_store(root: &Path, path: &Path) -> String {
    match path.strip_prefix(root) {
        Ok(rel) if rel.as_os_str().is_empty() => "the run store folder".to_owned(),
        Ok(rel) => rel.display().to_string(),
        Err(_) => path.file_name().map_or_else(
            || "a run store file".to_owned(),
            |n| n.to_string_lossy().into_owned(),
        ),
    }
}
