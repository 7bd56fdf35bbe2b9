//! The run store (DESIGN.md section 6, "No data loss"): one folder per run that survives a
//! crash, and the tools to list, recover and export runs.
//!
//! ```text
//! <store>/<run id>/manifest.json   what the run is and where it stands, replaced atomically
//! <store>/<run id>/records.log     append-only framed records, each with a CRC-32
//! ```
//!
//! - [`RunStore::create`] makes the folder, writes the first manifest (state `running`) and
//!   starts a [`RunWriter`], whose thread flushes the log at a bounded interval;
//! - [`record::scan`] validates every record and stops at the first torn or corrupt one;
//! - [`RunStore::recover`] rebuilds the manifest of a run whose writer was killed (state
//!   `interrupted`, counters from the valid records); the log is never modified;
//! - [`RunStore::export`] sums the histogram increments into the measurement-folder layout of
//!   DESIGN.md section 5 (`histogram.npy` + `scene.toml`), so `allphotons recon` and NumPy read
//!   any run, finished or recovered.
//!
//! This is a module of the daemon rather than its own crate: export writes measurement folders
//! through `crate::io::folder`, and the writer is driven by the daemon's acquisition engine, so
//! a separate crate would have to take the daemon's file I/O with it. Nothing here knows about
//! devices; identities and the rig configuration arrive as strings and JSON snapshots.

mod error;
pub mod manifest;
pub mod record;
mod writer;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use allphotons_config::parse_scatter_scene;
use ndarray::Array3;

pub use error::RunStoreError;
pub use manifest::{Counters, Manifest, RunState};
pub use record::{Record, ScanReport};
pub use writer::RunWriter;

/// The log's file name inside a run folder.
pub const LOG_FILE: &str = "records.log";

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

    fn run_dir(&self, id: &str) -> Result<PathBuf, RunStoreError> {
        let plain = !id.is_empty()
            && id != "."
            && id != ".."
            && Path::new(id).file_name() == Some(id.as_ref());
        if !plain {
            return Err(RunStoreError::BadId(id.to_owned()));
        }
        let dir = self.root.join(id);
        if !dir.join(manifest::MANIFEST_FILE).is_file() {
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
        fs::create_dir_all(&self.root).map_err(|e| RunStoreError::write(&self.root, e))?;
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
                Err(e) => return Err(RunStoreError::write(&dir, e)),
            }
        };
        let manifest = Manifest {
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
        };
        manifest::write(&dir, &manifest)?;
        let log_path = dir.join(LOG_FILE);
        let log = fs::OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| RunStoreError::write(&log_path, e))?;
        manifest::sync_dir(&dir)?;
        Ok(RunWriter::start(
            dir,
            manifest,
            log,
            settings.flush_interval,
            settings.capacity.max(1),
            gate,
        ))
    }

    /// Every run's manifest, oldest first; folders without a readable manifest are reported
    /// as errors in the second list.
    pub fn list(&self) -> Result<(Vec<Manifest>, Vec<RunStoreError>), RunStoreError> {
        let entries = match fs::read_dir(&self.root) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok((Vec::new(), Vec::new()))
            }
            Err(error) => {
                return Err(RunStoreError::Read {
                    path: self.root.clone(),
                    error,
                })
            }
        };
        let mut runs = Vec::new();
        let mut problems = Vec::new();
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() && path.join(manifest::MANIFEST_FILE).exists() {
                match manifest::read(&path) {
                    Ok(m) => runs.push(m),
                    Err(e) => problems.push(e),
                }
            }
        }
        runs.sort_by(|a, b| a.run_id.cmp(&b.run_id));
        Ok((runs, problems))
    }

    /// One run's manifest.
    pub fn show(&self, id: &str) -> Result<Manifest, RunStoreError> {
        manifest::read(&self.run_dir(id)?)
    }

    /// Scans a run's log, calling `each` for every valid record.
    pub fn scan(&self, id: &str, each: impl FnMut(Record)) -> Result<ScanReport, RunStoreError> {
        let path = self.run_dir(id)?.join(LOG_FILE);
        let read_error = |error| RunStoreError::Read {
            path: path.clone(),
            error,
        };
        let file = fs::File::open(&path).map_err(read_error)?;
        record::scan(std::io::BufReader::new(file), each).map_err(read_error)
    }

    /// Rebuilds the manifest of a run left `running` by a killed writer.
    ///
    /// The counters come from the valid records. The state becomes `interrupted`, unless the
    /// last valid record is the writer's final state change (the crash came after the log was
    /// complete but before the manifest was replaced): then that state and its time are kept.
    /// The log is left untouched.
    pub fn recover(&self, id: &str) -> Result<RecoverReport, RunStoreError> {
        let dir = self.run_dir(id)?;
        let mut manifest = manifest::read(&dir)?;
        if manifest.state != RunState::Running {
            return Err(RunStoreError::NotRunning {
                run_id: manifest.run_id,
                state: manifest.state.as_str(),
            });
        }
        let mut counters = Counters::default();
        let mut last_state = None;
        let scan = self.scan(id, |r| {
            counters.add(&r);
            last_state = match r {
                Record::State(change) => Some(change),
                _ => None,
            };
        })?;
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
                manifest.reason = Some(match &scan.stop {
                    None => "the writer stopped without finishing the run".to_owned(),
                    Some(stop) => {
                        format!("the writer stopped without finishing the run; {stop}")
                    }
                });
                manifest.stopped_unix_ms = Some(now);
            }
        }
        manifest.counters = counters;
        manifest.recovery = Some(manifest::Recovery {
            recovered_unix_ms: now,
            valid_bytes: scan.valid_bytes,
            discarded_bytes: scan.discarded_bytes(),
            stop: scan.stop.as_ref().map(ToString::to_string),
        });
        manifest::write(&dir, &manifest)?;
        Ok(RecoverReport { manifest, scan })
    }

    /// Writes the run's summed histogram and scene as a measurement folder in `out`.
    ///
    /// The scene is the manifest's `scene_toml` unless `scene_toml` is given.
    pub fn export(
        &self,
        id: &str,
        out: &Path,
        scene_toml: Option<(&str, &Path)>,
    ) -> Result<ExportReport, RunStoreError> {
        let dir = self.run_dir(id)?;
        let manifest = manifest::read(&dir)?;
        let scene = match scene_toml {
            Some((text, source)) => parse_scatter_scene(text, source),
            None => match &manifest.scene_toml {
                Some(text) => {
                    parse_scatter_scene(text, &dir.join(manifest::MANIFEST_FILE).join("scene_toml"))
                }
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
        let scan = self.scan(id, |r| {
            if let Record::Histogram(h) = &r {
                let this = (h.rows, h.cols, h.bins);
                match shape {
                    None => {
                        shape = Some(this);
                        flat = vec![0.0; h.cells() as usize];
                    }
                    Some(s) if s != this => {
                        mismatch.get_or_insert((index, s, this));
                    }
                    Some(_) => {}
                }
                if shape == Some(this) {
                    h.add_into(&mut flat);
                    photons += h.photons();
                    histogram_records += 1;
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
        crate::io::folder::write_measurement(out, &scene, histogram.view(), &[])?;
        Ok(ExportReport {
            out: out.to_owned(),
            shape: dims,
            photons,
            histogram_records,
            scan,
        })
    }
}

#[cfg(test)]
mod tests;
