//! `manifest.json`: what a run is (identity, configuration, devices, parameters) and where it
//! stands (state, counters), replaced atomically.
//!
//! [`write_atomic`] writes `manifest.json.tmp`, fsyncs it, renames it over `manifest.json` and
//! fsyncs the folder, so a reader sees either the old manifest or the new one, never a mix. A
//! stale `.tmp` left by a crash is ignored by readers and overwritten by the next write.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Write};
use std::path::Path;

use allphotons_config::limits::MAX_SMALL_FILE_BYTES;
use serde::{Deserialize, Serialize};

use super::error::in_store;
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
    /// Detections kept photon by photon (photon-mode runs; 0 otherwise).
    #[serde(default)]
    pub detections: u64,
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
            super::Record::Photons(p) => self.detections += p.len() as u64,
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
    /// What the reader did not accept (damaged spans, torn tail), if anything.
    pub stop: Option<String>,
    /// Bytes in damaged spans (not counting a torn tail).
    #[serde(default)]
    pub damaged_bytes: u64,
    /// Set when `manifest.json` was unusable and this manifest was rebuilt from the log: what
    /// was wrong with the old one (kept beside it as `manifest.json.damaged`).
    #[serde(default)]
    pub rebuilt_because: Option<String>,
    /// Fields a rebuilt manifest could not know (their values are placeholders).
    #[serde(default)]
    pub unknown_fields: Vec<String>,
}

/// What `RunStore::list` found by scanning a run's log; never stored in `manifest.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Verified {
    /// Totals over the records that validate.
    pub counters: Counters,
    /// Spans of the log that hold no valid record (mid-log damage).
    pub damaged_spans: u64,
    /// Bytes in those spans.
    pub damaged_bytes: u64,
    /// Bytes of an incomplete last record.
    pub torn_tail_bytes: u64,
    /// Whether the manifest's counters equal these (always `false` while running).
    pub matches_manifest: bool,
    /// For a run in state `running`: whether a live process holds its writer lock.
    pub writer_alive: Option<bool>,
    /// The state as lists show it: the manifest's, `interrupted (writer gone)` for a run left
    /// `running` by a dead writer, with `, log damaged` when the log holds damage.
    pub status: String,
    /// Why the log could not be scanned, if it could not.
    pub problem: Option<String>,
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
    /// What ended a finished acquisition: `time_limit`, `photon_target` or `precision` (its
    /// `until` target reached); None for other runs and for runs written before this field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_by: Option<String>,
    /// Where the run came from (`files::provenance`): software version and commit, UTC time of
    /// the start, the writing process's command line. The rig configuration, the request and
    /// the scene are recorded in full above, so no input checksums. None for runs written
    /// before this field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<serde_json::Value>,
    /// Filled by `RunStore::list` from a scan of the log; never written to `manifest.json`
    /// (ignored when read from it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub verified: Option<Verified>,
}

/// The store folder of a run folder (its parent), for messages relative to the store.
pub(super) fn store_of(dir: &Path) -> &Path {
    dir.parent().unwrap_or(dir)
}

/// The folder's name, which is the run id.
pub(super) fn folder_name(dir: &Path) -> String {
    dir.file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
}

/// Reads a run folder's manifest.
///
/// Refuses a file above [`MAX_SMALL_FILE_BYTES`] before reading it, and a manifest whose
/// `run_id` is not a valid run id equal to the folder's name (a run id is never a path).
pub fn read(dir: &Path) -> Result<Manifest, RunStoreError> {
    let path = dir.join(MANIFEST_FILE);
    let root = store_of(dir);
    let run_id = folder_name(dir);
    let bad = |reason: String| RunStoreError::BadManifest {
        run_id: run_id.clone(),
        file: in_store(root, &path),
        path: path.clone(),
        reason,
    };
    let mut text = String::new();
    let read = fs::File::open(&path).and_then(|file| {
        file.take(MAX_SMALL_FILE_BYTES + 1)
            .read_to_string(&mut text)
    });
    match read {
        Ok(n) if n as u64 > MAX_SMALL_FILE_BYTES => {
            return Err(bad(format!(
                "larger than the {MAX_SMALL_FILE_BYTES}-byte limit of a manifest"
            )))
        }
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad("the file is missing".to_owned()))
        }
        Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
            return Err(bad("not UTF-8 text".to_owned()))
        }
        Err(e) => return Err(RunStoreError::read(root, &path, e)),
    }
    let mut manifest: Manifest = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    manifest.verified = None;
    if manifest.run_id != run_id || super::validate_run_id(&manifest.run_id).is_err() {
        return Err(bad(format!(
            "its run_id {:?} is not its folder's name {run_id:?}",
            manifest.run_id
        )));
    }
    Ok(manifest)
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
    fs::rename(&tmp, &path).map_err(|e| RunStoreError::write(store_of(dir), &path, e))?;
    sync_dir(dir)
}

/// The first half of [`write_atomic`]: the durable temp file, not yet renamed.
pub(super) fn write_temp(
    dir: &Path,
    name: &str,
    bytes: &[u8],
) -> Result<std::path::PathBuf, RunStoreError> {
    let tmp = dir.join(format!("{name}.tmp"));
    let root = store_of(dir);
    let mut file = fs::File::create(&tmp).map_err(|e| RunStoreError::write(root, &tmp, e))?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| RunStoreError::write(root, &tmp, e))?;
    Ok(tmp)
}

/// Makes a rename or file creation in `dir` durable.
pub(super) fn sync_dir(dir: &Path) -> Result<(), RunStoreError> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| RunStoreError::write(store_of(dir), dir, e))
}
