//! `manifest.json`: what a run is (identity, configuration, devices, parameters) and where it
//! stands (state, counters), replaced atomically.
//!
//! [`write_atomic`] writes `manifest.json.tmp`, fsyncs it, renames it over `manifest.json` and
//! fsyncs the folder, so a reader sees either the old manifest or the new one, never a mix. A
//! stale `.tmp` left by a crash is ignored by readers and overwritten by the next write.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::RunStoreError;

/// The manifest's file name inside a run folder.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The temporary file a new manifest is written to before the rename.
#[cfg(test)]
pub const MANIFEST_TMP: &str = "manifest.json.tmp";
/// Version of the manifest and log format.
pub const FORMAT_VERSION: u32 = 1;

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[non_exhaustive]
pub enum RunState {
    /// The writer is (or was, if it crashed) appending.
    Running,
    /// Ended as planned.
    Finished,
    /// Stopped early on request.
    Aborted,
    /// Stopped by a fault (device, disk, the writer falling behind).
    Failed,
    /// The writer was killed; the manifest was rebuilt from the log by `recover`.
    Interrupted,
}

impl RunState {
    /// The lowercase name used in files and output.
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Running => "running",
            RunState::Finished => "finished",
            RunState::Aborted => "aborted",
            RunState::Failed => "failed",
            RunState::Interrupted => "interrupted",
        }
    }
}

/// Totals over the records of a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Records in the log.
    pub records: u64,
    /// Device frames whose photons are in the histogram.
    pub frames: u64,
    /// Photons in the histogram.
    pub photons: u64,
    /// Frames lost according to the device frame counter.
    pub dropped_frames: u64,
}

impl Counters {
    /// Adds one record's contribution.
    pub fn add(&mut self, record: &super::Record) {
        self.records += 1;
        match record {
            super::Record::Histogram(h) => {
                self.frames += h.frames;
                self.photons += h.photons();
            }
            super::Record::FrameGap(g) => self.dropped_frames += g.missing,
            _ => {}
        }
    }
}

/// What `recover` found in the log.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Recovery {
    /// When the manifest was rebuilt, ms since the Unix epoch.
    pub recovered_unix_ms: u64,
    /// Log bytes holding valid records.
    pub valid_bytes: u64,
    /// Log bytes after the last valid record, not accepted.
    pub discarded_bytes: u64,
    /// Why the reader stopped early, if it did.
    pub stop: Option<String>,
}

/// The contents of `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT_VERSION`] of the writer.
    pub format: u32,
    /// The run id, also the folder name.
    pub run_id: String,
    /// Where the run stands.
    pub state: RunState,
    /// Why it failed or was aborted.
    pub reason: Option<String>,
    /// `allphotons` version that wrote the run.
    pub software_version: String,
    /// Start, ms since the Unix epoch.
    pub started_unix_ms: u64,
    /// Stop, ms since the Unix epoch; `None` while running.
    pub stopped_unix_ms: Option<u64>,
    /// The flush interval the writer used, ms.
    pub flush_interval_ms: u64,
    /// Snapshot of the rig configuration.
    pub config: serde_json::Value,
    /// Device identities (role -> identity string).
    pub devices: BTreeMap<String, String>,
    /// Acquisition parameters (duration, wavelength, power, ...).
    pub parameters: serde_json::Value,
    /// The measurement `scene.toml` text that `export` writes, when the run has one.
    pub scene_toml: Option<String>,
    /// Totals over the records.
    pub counters: Counters,
    /// Set by `recover`.
    pub recovery: Option<Recovery>,
    /// Whether the laser reported emission after the acquisition switched it off (`false`:
    /// confirmed off; `None`: not read, or not an acquisition run, or recovered after a crash).
    #[serde(default)]
    pub laser_emitting_after: Option<bool>,
}

/// Reads a run folder's manifest.
pub fn read(dir: &Path) -> Result<Manifest, RunStoreError> {
    let path = dir.join(MANIFEST_FILE);
    let text = fs::read_to_string(&path).map_err(|error| RunStoreError::Read {
        path: path.clone(),
        error,
    })?;
    serde_json::from_str(&text).map_err(|e| RunStoreError::BadManifest {
        path,
        reason: e.to_string(),
    })
}

/// Writes `manifest` into `dir` atomically (temp file, fsync, rename, fsync of the folder).
pub fn write(dir: &Path, manifest: &Manifest) -> Result<(), RunStoreError> {
    let bytes = serde_json::to_vec_pretty(manifest).expect("a manifest serialises to JSON");
    write_atomic(dir, MANIFEST_FILE, &bytes)
}

/// Writes `name` in `dir` through `name.tmp`: write, fsync, rename, fsync the folder.
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), RunStoreError> {
    let tmp = write_temp(dir, name, bytes)?;
    let path = dir.join(name);
    fs::rename(&tmp, &path).map_err(|e| RunStoreError::write(&path, e))?;
    sync_dir(dir)
}

/// The first half of [`write_atomic`]: the durable temp file, not yet renamed.
pub(super) fn write_temp(
    dir: &Path,
    name: &str,
    bytes: &[u8],
) -> Result<std::path::PathBuf, RunStoreError> {
    let tmp = dir.join(format!("{name}.tmp"));
    let mut file = fs::File::create(&tmp).map_err(|e| RunStoreError::write(&tmp, e))?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| RunStoreError::write(&tmp, e))?;
    Ok(tmp)
}

/// Makes a rename or file creation in `dir` durable.
pub(super) fn sync_dir(dir: &Path) -> Result<(), RunStoreError> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| RunStoreError::write(dir, e))
}
