//! The run store ("no data loss"): one folder per run that survives a
//! crash, and the tools to list, recover and export runs.
//!
//! ```text
//! <store>/<run id>/manifest.json   what the run is and where it stands, replaced atomically
//! <store>/<run id>/records.log     append-only framed records, each with a CRC-32
//! <store>/<run id>/documents.jsonl Bluesky event-model documents, one `[name, doc]` a line
//! <store>/<run id>/increments-NNNN.h5 the histogram increments as HDF5, each closed as the run
//!                                  goes (the open one at the end, or by `recover`),
//!                                  referenced by the documents
//! ```
//!
//! [`documents::DocumentWriter`] writes `documents.jsonl` for whoever composes the documents
//! (the engine); `recover` ends a killed writer's documents with a `fail` stop.
//!
//! - [`RunStore::create`] makes the folder, writes the first manifest (state `running`) and
//!   starts a [`RunWriter`], whose thread flushes the log at a bounded interval;
//! - [`record::scan`] validates every record, resynchronises after a damaged one and reports
//!   each damaged span apart from a torn tail;
//! - [`RunStore::recover`] rebuilds the manifest of a run whose writer was killed (state
//!   `interrupted`, counters from the valid records), also when `manifest.json` is unusable;
//!   it refuses while a live writer holds the run's `writer.lock`; the log is never modified;
//! - [`RunStore::mark_interrupted_runs`] recovers every run left `running` by a dead writer
//!   (the daemon calls it at start-up);
//! - [`RunStore::export`] sums the histogram increments into the measurement-folder layout of
//!   the README's "Measurement folder" (`histogram.npy` + `scene.toml`), so `allphotons recon` and NumPy read
//!   any run, finished or recovered, and writes `export.json`: photons exported against the
//!   manifest's count, the log's damage, and low-confidence reasons that `recon` carries into
//!   `result.json`;
//! - [`RunStore::export_nexus`] writes the same histogram as one NeXus/HDF5 file with the rig,
//!   the scene and the per-record series; [`RunStore::photons`] reads a photon-mode run's
//!   detections ([`record::PhotonBatch`]) and [`RunStore::export_photon_hdf5`] writes them as
//!   Photon-HDF5.
//!
//! Run ids are names, never paths: [`validate_run_id`] checks every id an entry point is given,
//! and a manifest whose `run_id` is not its folder's name is refused (issue 13).
//!
//! **Architecture invariant:** the store knows files, records and manifests, never devices,
//! threads of the engine or the service: export writes measurement folders through
//! `allphotons_files::folder`, identities and the rig configuration arrive as strings and JSON
//! snapshots, and the writer's only thread is its own flusher. Nothing here writes outside the
//! store's folder or the export destination it is given.

pub mod documents;
mod error;
pub mod increments;
pub mod lock;
pub mod manifest;
pub mod record;
mod writer;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use allphotons_config::limits::{
    MAX_ARRAY_ELEMENTS, MAX_RUN_DETECTIONS, MAX_RUN_ID_CHARS, MAX_SMALL_FILE_BYTES,
};
use allphotons_config::parse_scatter_scene;
use ndarray::Array3;
use serde::{Deserialize, Serialize};

pub use error::RunStoreError;
pub use manifest::{Counters, Manifest, RunState, Verified};
pub use record::{Record, ScanReport};
pub use writer::RunWriter;

/// The log's file name inside a run folder.
pub const LOG_FILE: &str = "records.log";

/// The note `export` writes beside `histogram.npy` and `scene.toml`.
pub const EXPORT_NOTE_FILE: &str = "export.json";

/// Where `recover` keeps an unusable `manifest.json` it replaced with one rebuilt from the log.
pub const DAMAGED_MANIFEST_FILE: &str = "manifest.json.damaged";

/// Checks that `id` is a run id: a plain name of the form the store makes
/// (`YYYYMMDD-HHMMSS-mmm`, maybe with a `-N` suffix), in general 1 to [`MAX_RUN_ID_CHARS`]
/// characters of `[A-Za-z0-9._-]`, not starting with a dot and without `..`. Every entry point
/// that takes an id checks it before the id meets a path.
pub fn validate_run_id(id: &str) -> Result<(), RunStoreError> {
    let ok = !id.is_empty()
        && id.len() <= MAX_RUN_ID_CHARS
        && !id.starts_with('.')
        && !id.contains("..")
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(RunStoreError::BadId(id.to_owned()))
    }
}

/// The start time encoded in a store-made run id (`YYYYMMDD-HHMMSS-mmm...`), ms since the
/// Unix epoch.
fn stamp_unix_ms(id: &str) -> Option<u64> {
    let b = id.as_bytes();
    if b.len() < 19 || b[8] != b'-' || b[15] != b'-' {
        return None;
    }
    let num = |r: std::ops::Range<usize>| id.get(r)?.parse::<i64>().ok();
    let (year, month, day) = (num(0..4)?, num(4..6)?, num(6..8)?);
    let (h, m, s, ms) = (num(9..11)?, num(11..13)?, num(13..15)?, num(16..19)?);
    if !(1..=12).contains(&month) || !(1..=31).contains(&day) || h > 23 || m > 59 || s > 60 {
        return None;
    }
    // Howard Hinnant's days_from_civil.
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (month + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let secs = days * 86_400 + h * 3600 + m * 60 + s;
    u64::try_from(secs * 1000 + ms).ok()
}

/// Milliseconds since the Unix epoch, now.
pub fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// `YYYYMMDD-HHMMSS-mmm` in UTC, the form of run ids.
fn utc_stamp(ms: u64) -> String {
    let secs = ms / 1000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}-{:03}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60,
        ms % 1000
    )
}

/// What a new run records about itself in its manifest.
#[derive(Debug, Clone, Default)]
pub struct RunSpec {
    /// Snapshot of the rig configuration.
    pub config: serde_json::Value,
    /// Device identities (role -> identity string).
    pub devices: BTreeMap<String, String>,
    /// Acquisition parameters.
    pub parameters: serde_json::Value,
    /// The measurement `scene.toml` text for export, if known.
    pub scene_toml: Option<String>,
    /// The manifest's provenance (`allphotons_files::provenance`: with the request that
    /// started the run, the input files' checksums); `None`: this process, now.
    pub provenance: Option<serde_json::Value>,
}

/// Writer settings.
#[derive(Debug, Clone, Copy)]
pub struct WriterSettings {
    /// Longest time an accepted record waits before it is fsynced.
    pub flush_interval: Duration,
    /// Records queued before the run fails as "writer fell behind".
    pub capacity: usize,
}

impl Default for WriterSettings {
    fn default() -> Self {
        Self {
            flush_interval: Duration::from_millis(200),
            capacity: 1024,
        }
    }
}

/// What `recover` did.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoverReport {
    /// The rebuilt manifest.
    pub manifest: Manifest,
    /// The scan of the log.
    pub scan: ScanReport,
    /// The increments' HDF5 files written from the recovered records.
    pub increments: increments::IncrementFiles,
}

/// What `export` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    /// The measurement folder.
    pub out: PathBuf,
    /// Histogram shape (rows, columns, bins).
    pub shape: (usize, usize, usize),
    /// Photons in the exported histogram.
    pub photons: u64,
    /// Histogram records summed.
    pub histogram_records: u64,
    /// The scan of the log.
    pub scan: ScanReport,
    /// What `export.json` says.
    pub note: ExportNote,
}

/// `export.json` in an exported folder: how the histogram compares with what the run claims.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExportNote {
    /// The run.
    pub run_id: String,
    /// Its state in the manifest.
    pub state: String,
    /// Photons in the exported histogram (the valid histogram records).
    pub photons: u64,
    /// Photons the manifest claims; `None` while it has no final count (state `running`).
    pub manifest_photons: Option<u64>,
    /// Histogram records summed.
    pub histogram_records: u64,
    /// Valid records in the log.
    pub log_records: u64,
    /// Bytes in the log.
    pub log_bytes: u64,
    /// Each damaged span of the log (offset, length, why, what was lost).
    pub damaged: Vec<String>,
    /// The torn tail, if the log has one (normal after a crash).
    pub torn_tail: Option<String>,
    /// Why a reconstruction of this folder is low-confidence; `recon` copies these into
    /// `result.json`'s `low_confidence_reasons`.
    pub low_confidence_reasons: Vec<String>,
}

impl ExportNote {
    /// Reads `export.json` from a measurement folder: `Ok(None)` when there is none.
    pub fn read(dir: &Path) -> Result<Option<ExportNote>, String> {
        let path = dir.join(EXPORT_NOTE_FILE);
        let mut text = String::new();
        let read = fs::File::open(&path).and_then(|f| {
            use std::io::Read;
            f.take(MAX_SMALL_FILE_BYTES).read_to_string(&mut text)
        });
        match read {
            Ok(_) => serde_json::from_str(&text)
                .map(Some)
                .map_err(|e| format!("{EXPORT_NOTE_FILE}: not a valid export note ({e})")),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(format!("cannot read {EXPORT_NOTE_FILE}: {e}")),
        }
    }
}

/// What [`RunStore::mark_interrupted_runs`] changed.
#[derive(Debug, Default)]
pub struct MarkedRuns {
    /// Runs left `running` by a dead writer, now recovered (to `interrupted`, or to the final
    /// state their log holds).
    pub recovered: Vec<RecoverReport>,
    /// Runs that could not be looked at or recovered.
    pub problems: Vec<RunStoreError>,
}

impl MarkedRuns {
    /// Whether nothing was changed and nothing went wrong.
    pub fn is_empty(&self) -> bool {
        self.recovered.is_empty() && self.problems.is_empty()
    }
}

impl std::fmt::Display for MarkedRuns {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ids: Vec<String> = self
            .recovered
            .iter()
            .map(|r| format!("{} -> {}", r.manifest.run_id, r.manifest.state.as_str()))
            .collect();
        write!(f, "recovered [{}]", ids.join(", "))?;
        for p in &self.problems {
            write!(f, "; {p}")?;
        }
        Ok(())
    }
}

/// Run folders with valid ids (id, path) and a problem for each folder whose name is not one.
type RunFolders = (Vec<(String, PathBuf)>, Vec<RunStoreError>);

/// What [`RunStore::list`] finds: the runs, and the folders that are not readable runs.
#[derive(Debug)]
pub struct RunList {
    /// Every run's manifest, oldest first, verified against its log.
    pub runs: Vec<Manifest>,
    /// Folders without a readable manifest, each as its error.
    pub problems: Vec<RunStoreError>,
}

/// A folder of run folders.
#[derive(Debug, Clone)]
pub struct RunStore {
    root: PathBuf,
}

impl RunStore {
    /// A store rooted at `root` (created on the first run).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The folder holding the run folders.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The folder of run `id`: a valid id whose folder holds a manifest or a log.
    fn run_dir(&self, id: &str) -> Result<PathBuf, RunStoreError> {
        validate_run_id(id)?;
        let dir = self.root.join(id);
        let is_run = dir.join(manifest::MANIFEST_FILE).is_file() || dir.join(LOG_FILE).is_file();
        if !dir.is_dir() || !is_run {
            return Err(RunStoreError::NoSuchRun {
                id: id.to_owned(),
                store: self.root.clone(),
            });
        }
        Ok(dir)
    }

    /// Creates a run folder and starts its writer.
    pub fn create(
        &self,
        spec: RunSpec,
        settings: WriterSettings,
    ) -> Result<RunWriter, RunStoreError> {
        self.create_gated(spec, settings, None)
    }

    /// [`Self::create`] with the writer thread waiting for `gate` before it starts (tests).
    fn create_gated(
        &self,
        spec: RunSpec,
        settings: WriterSettings,
        gate: Option<std::sync::mpsc::Receiver<()>>,
    ) -> Result<RunWriter, RunStoreError> {
        self.create_with(spec, settings, gate, increments::INCREMENT_FILE_CELLS)
    }

    /// [`Self::create_gated`] with increments files of at most `file_cells` counts (tests:
    /// files of a few increments).
    fn create_with(
        &self,
        spec: RunSpec,
        settings: WriterSettings,
        gate: Option<std::sync::mpsc::Receiver<()>>,
        file_cells: u64,
    ) -> Result<RunWriter, RunStoreError> {
        let root = &self.root;
        fs::create_dir_all(root).map_err(|e| RunStoreError::write(root, root, e))?;
        let started = unix_ms();
        let stamp = utc_stamp(started);
        let mut attempt = 1u32;
        let (run_id, dir) = loop {
            let id = if attempt == 1 {
                stamp.clone()
            } else {
                format!("{stamp}-{attempt}")
            };
            let dir = self.root.join(&id);
            match fs::create_dir(&dir) {
                Ok(()) => break (id, dir),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => attempt += 1,
                Err(e) => return Err(RunStoreError::write(root, &dir, e)),
            }
        };
        // The lock comes first: from the manifest on, the run is never without its writer.
        let lock = lock::hold_for_writer(&dir)?;
        let manifest =
            Manifest {
                format: manifest::FORMAT_VERSION,
                run_id,
                state: RunState::Running,
                reason: None,
                software_version: env!("CARGO_PKG_VERSION").to_owned(),
                started_unix_ms: started,
                stopped_unix_ms: None,
                flush_interval_ms: settings.flush_interval.as_millis() as u64,
                config: spec.config,
                devices: spec.devices,
                parameters: spec.parameters,
                scene_toml: spec.scene_toml,
                counters: Counters::default(),
                recovery: None,
                laser_emitting_after: None,
                stopped_by: None,
                provenance: Some(spec.provenance.unwrap_or_else(|| {
                    allphotons_files::provenance::Provenance::capture().to_json()
                })),
                verified: None,
            };
        manifest::write(&dir, &manifest)?;
        let log_path = dir.join(LOG_FILE);
        let log = fs::OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| RunStoreError::write(root, &log_path, e))?;
        manifest::sync_dir(&dir)?;
        Ok(RunWriter::start(
            dir,
            manifest,
            lock,
            log,
            settings.flush_interval,
            settings.capacity.max(1),
            gate,
            file_cells,
        ))
    }

    /// The run folders of the store with valid ids (a folder holding a manifest or a log),
    /// and a problem for each such folder whose name is not a valid id.
    fn run_folders(&self) -> Result<RunFolders, RunStoreError> {
        let entries = match fs::read_dir(&self.root) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok((Vec::new(), Vec::new()))
            }
            Err(error) => return Err(RunStoreError::read(&self.root, &self.root, error)),
        };
        let mut runs = Vec::new();
        let mut problems = Vec::new();
        for entry in entries.flatten() {
            let path = entry.path();
            let is_run = path.is_dir()
                && (path.join(manifest::MANIFEST_FILE).exists() || path.join(LOG_FILE).exists());
            if !is_run {
                continue;
            }
            let name = entry.file_name().to_string_lossy().into_owned();
            match validate_run_id(&name) {
                Ok(()) => runs.push((name, path)),
                Err(e) => problems.push(e),
            }
        }
        runs.sort();
        Ok((runs, problems))
    }

    /// Every run's manifest, oldest first, each with [`Manifest::verified`] filled from a scan
    /// of its log (totals of the valid records, damage, whether a `running` run's writer is
    /// alive); folders without a readable manifest are reported in [`RunList::problems`].
    pub fn list(&self) -> Result<RunList, RunStoreError> {
        let (folders, mut problems) = self.run_folders()?;
        let mut runs = Vec::new();
        for (_, dir) in folders {
            match manifest::read(&dir) {
                Ok(mut m) => {
                    m.verified = Some(self.verify(&dir, &m));
                    runs.push(m);
                }
                Err(e) => problems.push(e),
            }
        }
        Ok(RunList { runs, problems })
    }

    /// Scans the log of the run in `dir` against its manifest.
    fn verify(&self, dir: &Path, m: &Manifest) -> Verified {
        let mut counters = Counters::default();
        let scanned = self.scan_dir(dir, |r| counters.add(&r));
        let writer_alive = (m.state == RunState::Running).then(|| lock::writer_alive(dir));
        let mut status = match writer_alive {
            Some(false) => "interrupted (writer gone)".to_owned(),
            _ => m.state.as_str().to_owned(),
        };
        let (damaged_spans, damaged_bytes, torn_tail_bytes, problem) = match &scanned {
            Ok(scan) => (
                scan.damaged.len() as u64,
                scan.damaged_bytes(),
                scan.torn_tail.as_ref().map_or(0, |t| t.length),
                None,
            ),
            Err(e) => (0, 0, 0, Some(e.to_string())),
        };
        if damaged_spans > 0 {
            status.push_str(", log damaged");
        } else if problem.is_some() {
            status.push_str(", log unreadable");
        }
        Verified {
            counters,
            damaged_spans,
            damaged_bytes,
            torn_tail_bytes,
            matches_manifest: m.state != RunState::Running
                && problem.is_none()
                && counters == m.counters,
            writer_alive,
            status,
            problem,
        }
    }

    /// One run's manifest.
    pub fn show(&self, id: &str) -> Result<Manifest, RunStoreError> {
        manifest::read(&self.run_dir(id)?)
    }

    /// Scans a run's log, calling `each` for every valid record.
    pub fn scan(&self, id: &str, each: impl FnMut(Record)) -> Result<ScanReport, RunStoreError> {
        self.scan_dir(&self.run_dir(id)?, each)
    }

    fn scan_dir(&self, dir: &Path, each: impl FnMut(Record)) -> Result<ScanReport, RunStoreError> {
        let path = dir.join(LOG_FILE);
        let read_error = |error| RunStoreError::read(&self.root, &path, error);
        let file = fs::File::open(&path).map_err(read_error)?;
        record::scan(std::io::BufReader::new(file), each).map_err(read_error)
    }

    /// Recovers every run left `running` whose writer lock no live process holds (a writer
    /// that died: crash, SIGKILL, power loss), as [`Self::recover`] does; runs being written
    /// are left alone. Returns what it changed and what it could not look at.
    pub fn mark_interrupted_runs(&self) -> MarkedRuns {
        let mut marked = MarkedRuns::default();
        let folders = match self.run_folders() {
            Ok((folders, _)) => folders,
            Err(e) => {
                marked.problems.push(e);
                return marked;
            }
        };
        for (id, dir) in folders {
            // Unreadable manifests are for `runs recover`, which says what it rebuilt.
            let Ok(m) = manifest::read(&dir) else {
                continue;
            };
            if m.state != RunState::Running || lock::writer_alive(&dir) {
                continue;
            }
            match self.recover(&id) {
                Ok(report) => marked.recovered.push(report),
                // The writer came back to life in between, or the run ended meanwhile.
                Err(RunStoreError::Locked { .. } | RunStoreError::NotRunning { .. }) => {}
                Err(e) => marked.problems.push(e),
            }
        }
        marked
    }

    /// Rebuilds the manifest of a run left `running` by a killed writer.
    ///
    /// The counters come from the valid records. The state becomes `interrupted`, unless the
    /// last valid record is the writer's final state change (the crash came after the log was
    /// complete but before the manifest was replaced): then that state and its time are kept.
    /// A run whose `writer.lock` a live process holds is refused ([`RunStoreError::Locked`]).
    ///
    /// When `manifest.json` is missing or unusable, a manifest is rebuilt from the log and the
    /// folder name (the run id): the start time from the id, everything the log does not hold
    /// as placeholders named in `recovery.unknown_fields`; the old file is kept as
    /// `manifest.json.damaged`. The log is left untouched.
    ///
    /// The increments files the writer closed during the run are kept where the log holds
    /// their blocks whole; only the rest (the block that was open, anything missing or
    /// stale) is written from the log's valid records ([`increments`]).
    pub fn recover(&self, id: &str) -> Result<RecoverReport, RunStoreError> {
        self.recover_with(id, increments::INCREMENT_FILE_CELLS)
    }

    /// [`Self::recover`] for increments files of `file_cells` counts (tests).
    fn recover_with(&self, id: &str, file_cells: u64) -> Result<RecoverReport, RunStoreError> {
        let dir = self.run_dir(id)?;
        let _lock = lock::hold_for_repair(&dir)?;
        let (mut manifest, rebuilt_because) = match manifest::read(&dir) {
            Ok(m) if m.state != RunState::Running => {
                return Err(RunStoreError::NotRunning {
                    run_id: m.run_id,
                    state: m.state.as_str(),
                })
            }
            Ok(m) => (m, None),
            Err(e @ (RunStoreError::BadManifest { .. } | RunStoreError::Read { .. })) => {
                (skeleton_manifest(id), Some(e.to_string()))
            }
            Err(e) => return Err(e),
        };
        let mut counters = Counters::default();
        let mut last_state = None;
        let mut first_time = None;
        let scan = self.scan_dir(&dir, |r| {
            counters.add(&r);
            if let Record::State(change) = &r {
                first_time.get_or_insert(change.unix_ms);
            }
            last_state = match r {
                Record::State(change) => Some(change),
                _ => None,
            };
        });
        let scan = match (scan, &rebuilt_because) {
            (Ok(scan), _) => scan,
            (Err(log), Some(manifest)) => {
                return Err(RunStoreError::Unrecoverable {
                    run_id: id.to_owned(),
                    manifest: manifest.clone(),
                    log: log.to_string(),
                })
            }
            (Err(e), None) => return Err(e),
        };
        let now = unix_ms();
        let final_change = last_state.filter(|c| {
            matches!(
                c.state,
                RunState::Finished | RunState::Aborted | RunState::Failed
            )
        });
        match final_change {
            Some(change) => {
                manifest.state = change.state;
                manifest.reason = change.reason;
                manifest.stopped_unix_ms = Some(change.unix_ms);
            }
            None => {
                manifest.state = RunState::Interrupted;
                manifest.reason = Some(match scan.summary() {
                    None => "the writer stopped without finishing the run".to_owned(),
                    Some(what) => {
                        format!("the writer stopped without finishing the run; {what}")
                    }
                });
                manifest.stopped_unix_ms = Some(now);
            }
        }
        let mut unknown_fields = Vec::new();
        if rebuilt_because.is_some() {
            manifest.started_unix_ms = match stamp_unix_ms(id).or(first_time) {
                Some(t) => t,
                None => {
                    unknown_fields.push("started_unix_ms".to_owned());
                    0
                }
            };
            unknown_fields.extend(
                [
                    "software_version",
                    "flush_interval_ms",
                    "config",
                    "devices",
                    "parameters",
                    "scene_toml",
                    "laser_emitting_after",
                    "stopped_by",
                ]
                .map(str::to_owned),
            );
            let old = dir.join(manifest::MANIFEST_FILE);
            if old.exists() {
                let keep = dir.join(DAMAGED_MANIFEST_FILE);
                fs::rename(&old, &keep).map_err(|e| RunStoreError::write(&self.root, &keep, e))?;
            }
        }
        manifest.counters = counters;
        manifest.recovery = Some(manifest::Recovery {
            recovered_unix_ms: now,
            valid_bytes: scan.valid_bytes,
            discarded_bytes: scan.discarded_bytes(),
            stop: scan.summary(),
            damaged_bytes: scan.damaged_bytes(),
            rebuilt_because,
            unknown_fields,
        });
        manifest::write(&dir, &manifest)?;
        // The increments' HDF5 files from the records that survived (the writer never got to
        // write them, or wrote them before a crash that came later).
        let files = increments::write_files_with(&dir, id, file_cells)?;
        // The documents of a killed writer end with a `fail` stop, as the manifest does; its
        // reason says how many increments the files hold (datums past them, written for
        // records the crash lost, address no row).
        documents::close_interrupted(
            &dir,
            &format!(
                "interrupted: the writer was gone; recovered as {}; {} increments recovered \
                 into {} HDF5 file(s) ({} closed during the run, kept)",
                manifest.state.as_str(),
                files.increments,
                files.files.len(),
                files.kept.len()
            ),
        )?;
        Ok(RecoverReport {
            manifest,
            scan,
            increments: files,
        })
    }

    /// Writes the run's summed histogram and scene as a measurement folder in `out`, with
    /// `export.json` ([`ExportNote`]): the photons exported against the manifest's count, the
    /// log's damage, and the low-confidence reasons that follow from them.
    ///
    /// The scene is the manifest's `scene_toml` unless `scene_toml` is given.
    pub fn export(
        &self,
        id: &str,
        out: &Path,
        scene_toml: Option<(&str, &Path)>,
    ) -> Result<ExportReport, RunStoreError> {
        let s = self.sum(id, scene_toml)?;
        allphotons_files::folder::write_measurement(out, &s.scene, s.histogram.view(), &[])?;
        let note_path = out.join(EXPORT_NOTE_FILE);
        let text = serde_json::to_string_pretty(&s.note).expect("the note serialises") + "\n";
        fs::write(&note_path, text).map_err(|e| RunStoreError::write(out, &note_path, e))?;
        Ok(s.report(out))
    }

    /// The run's summed histogram in memory, exactly as [`Self::export`] writes it, with the
    /// manifest, the photons summed and the export note (the Python package's `load_run`).
    pub fn histogram(&self, id: &str) -> Result<RunHistogram, RunStoreError> {
        let s = self.sum(id, None)?;
        Ok(RunHistogram {
            manifest: s.manifest,
            histogram: s.histogram,
            photons: s.photons,
            histogram_records: s.histogram_records,
            note: s.note,
        })
    }

    /// Writes the run as one NeXus/HDF5 file `out` ([`allphotons_files::nexus`]): the same
    /// histogram as [`Self::export`] bin for bin, with SI axes, the rig and the scene from the
    /// manifest, one entry per histogram record, and the export note as `/entry/export_note`.
    pub fn export_nexus(
        &self,
        id: &str,
        out: &Path,
        scene_toml: Option<(&str, &Path)>,
    ) -> Result<ExportReport, RunStoreError> {
        use allphotons_files::nexus::{write_nexus, NexusFile};
        let s = self.sum(id, scene_toml)?;
        let m = &s.manifest;
        let iso = |ms: u64| {
            allphotons_files::provenance::utc_rfc3339(UNIX_EPOCH + Duration::from_millis(ms))
        };
        let mut provenance = allphotons_files::provenance::Provenance::capture().to_json();
        provenance["run_provenance"] = m.provenance.clone().unwrap_or(serde_json::Value::Null);
        let file = NexusFile {
            title: format!("run {}", m.run_id),
            counts: s.histogram.view(),
            scene: &s.scene,
            instrument: instrument_of(m),
            increments: Some(s.increments.clone()),
            result: None,
            start_time: (m.started_unix_ms > 0).then(|| iso(m.started_unix_ms)),
            end_time: m.stopped_unix_ms.map(iso),
            provenance,
            export_note: Some(serde_json::to_string(&s.note).expect("the note serialises")),
        };
        write_nexus(out, &file)?;
        Ok(s.report(out))
    }

    /// Every photon a photon-mode run kept ([`record::PhotonBatch`] records), in log order.
    /// A run without photon records is refused ([`RunStoreError::NoPhotons`]); more than
    /// [`MAX_RUN_DETECTIONS`] photons are refused while reading, before more is kept.
    pub fn photons(&self, id: &str) -> Result<RunPhotons, RunStoreError> {
        let dir = self.run_dir(id)?;
        let manifest = manifest::read(&dir)?;
        let mut p = RunPhotons {
            rows: 0,
            cols: 0,
            codes: 0,
            frame: Vec::new(),
            pixel: Vec::new(),
            code: Vec::new(),
            flags: Vec::new(),
            histogram_photons: 0,
            batches: 0,
            manifest,
            scan: ScanReport::default(),
        };
        let mut shape = None;
        let mut problem = None;
        let mut index = 0u64;
        let run_id = p.manifest.run_id.clone();
        p.scan = self.scan(id, |r| {
            match &r {
                Record::Histogram(h) => p.histogram_photons += h.photons(),
                Record::Photons(b) if problem.is_none() => {
                    let this = (b.rows, b.cols, b.codes);
                    match shape {
                        None => shape = Some(this),
                        Some(s) if s != this => {
                            problem = Some(RunStoreError::PhotonShapeMismatch {
                                run_id: run_id.clone(),
                                index,
                                expected: s,
                                found: this,
                            });
                        }
                        Some(_) => {}
                    }
                    if p.pixel.len() as u64 + b.len() as u64 > MAX_RUN_DETECTIONS {
                        problem = Some(RunStoreError::TooManyPhotons {
                            run_id: run_id.clone(),
                            limit: MAX_RUN_DETECTIONS,
                        });
                    }
                    if problem.is_none() {
                        p.frame
                            .extend(b.frame.iter().map(|&f| b.first_frame + u64::from(f)));
                        p.pixel.extend_from_slice(&b.pixel);
                        p.code.extend_from_slice(&b.code);
                        p.flags.extend_from_slice(&b.flags);
                        p.batches += 1;
                    }
                }
                _ => {}
            }
            index += 1;
        })?;
        if let Some(e) = problem {
            return Err(e);
        }
        let Some((rows, cols, codes)) = shape else {
            return Err(RunStoreError::NoPhotons(run_id));
        };
        (p.rows, p.cols, p.codes) = (rows, cols, codes);
        Ok(p)
    }

    /// Writes a photon-mode run as a Photon-HDF5 file `out` ([`allphotons_files::photon_hdf5`]).
    /// The frame period, the excitation wavelength and the histogram window come from the
    /// manifest's parameters, one TDC code's width from its scene (`sensor.bin_width_ps`: a
    /// code is a histogram bin), the laser's repetition rate from `options` or the parameters'
    /// `laser_repetition_rate_hz`.
    pub fn export_photon_hdf5(
        &self,
        id: &str,
        out: &Path,
        options: &PhotonExportOptions,
    ) -> Result<PhotonExportReport, RunStoreError> {
        use allphotons_files::photon_hdf5::{write_photon_hdf5, PhotonData};
        let p = self.photons(id)?;
        let m = &p.manifest;
        let invalid = |what: &str| RunStoreError::Invalid {
            file: format!("{}/{}", m.run_id, manifest::MANIFEST_FILE),
            what: what.to_owned(),
        };
        let scene = match &m.scene_toml {
            Some(text) => parse_scatter_scene(
                text,
                &Path::new(&m.run_id)
                    .join(manifest::MANIFEST_FILE)
                    .join("scene_toml"),
            )
            .map_err(RunStoreError::Scene)?,
            None => return Err(RunStoreError::NoScene(m.run_id.clone())),
        };
        let params = &m.parameters;
        let exposure_s = params["exposure_s"]
            .as_f64()
            .filter(|e| e.is_finite() && *e > 0.0)
            .ok_or_else(|| invalid("parameters.exposure_s (the frame period) is missing"))?;
        let rep_rate = options
            .laser_repetition_rate_hz
            .or_else(|| params["laser_repetition_rate_hz"].as_f64())
            .ok_or_else(|| {
                invalid(
                    "parameters.laser_repetition_rate_hz is missing: the laser's repetition \
                     rate is unknown for this run (its rig file states no [laser] \
                     repetition_rate_hz and the drivers read none from the devices, or the PTU \
                     file it was imported from has no TTResult_SyncRate); give it with \
                     --laser-rep-rate-hz",
                )
            })?;
        let window = (
            params["time_window"]["zero_code"].as_u64().unwrap_or(0) as u16,
            params["time_window"]["bins"].as_u64().unwrap_or(0) as u32,
        );
        let rows = u16::try_from(p.rows).map_err(|_| invalid("photon batch rows"))?;
        let cols = u16::try_from(p.cols).map_err(|_| invalid("photon batch columns"))?;
        let codes = u16::try_from(p.codes.min(u32::from(u16::MAX)))
            .map_err(|_| invalid("photon batch codes"))?;
        let timestamps: Vec<i64> = p.frame.iter().map(|&f| f as i64).collect();
        let provenance = allphotons_files::provenance::Provenance::capture();
        let utc = provenance.utc.clone();
        let frames = m.counters.frames + m.counters.dropped_frames;
        let data = PhotonData {
            description: format!(
                "allphotons photon-mode run {}: every detection of a {} x {} SPAD array \
                 (timestamps count camera frames, nanotimes TDC codes)",
                m.run_id, p.rows, p.cols
            ),
            run_id: m.run_id.clone(),
            timestamps: &timestamps,
            timestamps_unit_s: exposure_s,
            codes: &p.code,
            tcspc_unit_s: scene.sensor.bin_width_ps * 1e-12,
            tcspc_num_bins: codes,
            detectors: &p.pixel,
            flags: &p.flags,
            rows,
            cols,
            window,
            laser_repetition_rate_hz: rep_rate,
            excitation_wavelength_m: params["wavelength_nm"].as_f64().map(|w| w * 1e-9),
            acquisition_duration_s: frames as f64 * exposure_s,
            author: options.author.clone(),
            creation_time: utc.get(..19).unwrap_or(&utc).replace('T', " "),
            filename: out
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            software_version: provenance.version.clone(),
            provenance: provenance.to_json(),
        };
        write_photon_hdf5(out, &data)?;
        Ok(PhotonExportReport {
            out: out.to_owned(),
            photons: p.pixel.len() as u64,
            batches: p.batches,
            histogram_photons: p.histogram_photons,
            scan: p.scan,
        })
    }

    /// The run's histogram records summed (the common part of the exports).
    fn sum(&self, id: &str, scene_toml: Option<(&str, &Path)>) -> Result<Summed, RunStoreError> {
        let dir = self.run_dir(id)?;
        let manifest = manifest::read(&dir)?;
        let scene = match scene_toml {
            Some((text, source)) => parse_scatter_scene(text, source),
            None => match &manifest.scene_toml {
                // Named relative to the store: messages reach HTTP clients.
                Some(text) => parse_scatter_scene(
                    text,
                    &Path::new(&manifest.run_id)
                        .join(manifest::MANIFEST_FILE)
                        .join("scene_toml"),
                ),
                None => return Err(RunStoreError::NoScene(manifest.run_id)),
            },
        }
        .map_err(RunStoreError::Scene)?;
        let mut shape: Option<(u32, u32, u32)> = None;
        let mut flat: Vec<f64> = Vec::new();
        let mut histogram_records = 0u64;
        let mut photons = 0u64;
        let mut mismatch = None;
        let mut index = 0u64;
        let mut increments = allphotons_files::nexus::Increments::default();
        let scan = self.scan(id, |r| {
            if let Record::Histogram(h) = &r {
                let this = (h.rows, h.cols, h.bins);
                match shape {
                    // The scan has checked the shape against the limit; checked again here,
                    // before the buffer is allocated.
                    None if h.cells() <= MAX_ARRAY_ELEMENTS as u64 && h.check().is_ok() => {
                        shape = Some(this);
                        flat = vec![0.0; h.cells() as usize];
                    }
                    None => {}
                    Some(s) if s != this => {
                        mismatch.get_or_insert((index, s, this));
                    }
                    Some(_) => {}
                }
                if shape == Some(this) {
                    h.add_into(&mut flat);
                    photons += h.photons();
                    histogram_records += 1;
                    increments.first_frame.push(h.first_frame);
                    increments.frames.push(h.frames);
                    increments.photons.push(h.photons());
                }
            }
            index += 1;
        })?;
        if let Some((index, expected, found)) = mismatch {
            return Err(RunStoreError::ShapeMismatch {
                run_id: manifest.run_id,
                index,
                expected,
                found,
            });
        }
        let Some((rows, cols, bins)) = shape else {
            return Err(RunStoreError::NoHistogram(manifest.run_id));
        };
        let dims = (rows as usize, cols as usize, bins as usize);
        let histogram =
            Array3::from_shape_vec(dims, flat).expect("the buffer has rows * cols * bins cells");
        let note = export_note(&manifest, &scan, photons, histogram_records);
        Ok(Summed {
            manifest,
            scene,
            histogram,
            photons,
            histogram_records,
            increments,
            scan,
            note,
        })
    }
}

/// A run's histogram records summed, ready to be written in either format.
/// A run's summed histogram ([`RunStore::histogram`]).
#[derive(Debug, Clone)]
pub struct RunHistogram {
    /// The run's manifest.
    pub manifest: Manifest,
    /// The summed counts, (rows, columns, time bins).
    pub histogram: Array3<f64>,
    /// The photons summed.
    pub photons: u64,
    /// The histogram records summed.
    pub histogram_records: u64,
    /// What `export.json` would say: photons against the manifest, damage, reasons.
    pub note: ExportNote,
}

struct Summed {
    manifest: Manifest,
    scene: allphotons_config::ScatterScene,
    histogram: Array3<f64>,
    photons: u64,
    histogram_records: u64,
    increments: allphotons_files::nexus::Increments,
    scan: ScanReport,
    note: ExportNote,
}

impl Summed {
    fn report(self, out: &Path) -> ExportReport {
        let (r, c, b) = self.histogram.dim();
        ExportReport {
            out: out.to_owned(),
            shape: (r, c, b),
            photons: self.photons,
            histogram_records: self.histogram_records,
            scan: self.scan,
            note: self.note,
        }
    }
}

/// The rig as the manifest records it: device identities and the acquisition's parameters.
fn instrument_of(m: &Manifest) -> allphotons_files::nexus::Instrument {
    let p = &m.parameters;
    allphotons_files::nexus::Instrument {
        devices: m
            .devices
            .iter()
            .map(|(r, i)| (r.clone(), i.clone()))
            .collect(),
        wavelength_nm: p["wavelength_nm"].as_f64(),
        power_percent: p["power_percent"].as_f64(),
        exposure_s: p["exposure_s"].as_f64(),
        mode: p["mode"].as_str().map(str::to_owned),
    }
}

/// Every photon of a photon-mode run ([`RunStore::photons`]).
#[derive(Debug, Clone)]
pub struct RunPhotons {
    /// Sensor rows.
    pub rows: u32,
    /// Sensor columns.
    pub cols: u32,
    /// TDC codes.
    pub codes: u32,
    /// Each photon's frame (device frame counter).
    pub frame: Vec<u64>,
    /// Each photon's pixel, `row * cols + col`.
    pub pixel: Vec<u16>,
    /// Each photon's TDC code.
    pub code: Vec<u16>,
    /// The marker flags of each photon's frame.
    pub flags: Vec<u16>,
    /// Photons in the run's histogram records (those inside the time window).
    pub histogram_photons: u64,
    /// Photon records read.
    pub batches: u64,
    /// The run's manifest.
    pub manifest: Manifest,
    /// The scan of the log.
    pub scan: ScanReport,
}

/// Options of [`RunStore::export_photon_hdf5`].
#[derive(Debug, Clone, Default)]
pub struct PhotonExportOptions {
    /// The laser's repetition rate, Hz, when the manifest does not record it (or to override).
    pub laser_repetition_rate_hz: Option<f64>,
    /// `/identity/author`.
    pub author: String,
}

/// What [`RunStore::export_photon_hdf5`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotonExportReport {
    /// The file.
    pub out: PathBuf,
    /// Photons written.
    pub photons: u64,
    /// Photon records read.
    pub batches: u64,
    /// Photons in the run's histogram (inside its time window).
    pub histogram_photons: u64,
    /// The scan of the log.
    pub scan: ScanReport,
}

/// A manifest for a run whose `manifest.json` is unusable: the id, placeholders for the rest.
fn skeleton_manifest(id: &str) -> Manifest {
    Manifest {
        format: manifest::FORMAT_VERSION,
        run_id: id.to_owned(),
        state: RunState::Running,
        reason: None,
        software_version: "unknown".to_owned(),
        started_unix_ms: 0,
        stopped_unix_ms: None,
        flush_interval_ms: 0,
        config: serde_json::Value::Null,
        devices: BTreeMap::new(),
        parameters: serde_json::Value::Null,
        scene_toml: None,
        counters: Counters::default(),
        recovery: None,
        laser_emitting_after: None,
        stopped_by: None,
        provenance: None,
        verified: None,
    }
}

/// The export note: what was exported against what the manifest claims.
fn export_note(
    m: &Manifest,
    scan: &ScanReport,
    photons: u64,
    histogram_records: u64,
) -> ExportNote {
    let manifest_photons = (m.state != RunState::Running).then_some(m.counters.photons);
    let mut reasons = Vec::new();
    if scan.is_damaged() {
        let lost = format!(
            "{} bytes in {} damaged span(s) of the log were skipped",
            scan.damaged_bytes(),
            scan.damaged.len()
        );
        reasons.push(match manifest_photons {
            Some(claimed) => {
                format!("run log damaged: {photons} of {claimed} photons recovered; {lost}")
            }
            None => format!(
                "run log damaged: {photons} photons recovered (the manifest has no final \
                 count); {lost}"
            ),
        });
    } else if let Some(claimed) = manifest_photons.filter(|&c| c != photons) {
        reasons.push(format!(
            "run log and manifest disagree: {photons} photons in the log's valid records, \
             {claimed} in the manifest"
        ));
    }
    ExportNote {
        run_id: m.run_id.clone(),
        state: m.state.as_str().to_owned(),
        photons,
        manifest_photons,
        histogram_records,
        log_records: scan.records,
        log_bytes: scan.total_bytes,
        damaged: scan.damaged.iter().map(ToString::to_string).collect(),
        torn_tail: scan.torn_tail.as_ref().map(ToString::to_string),
        low_confidence_reasons: reasons,
    }
}

#[cfg(test)]
mod tests;
