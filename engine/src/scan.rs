//! Stage scans (issue: the daemon, item 5): at each point of a [`ScanPlan`] move the stage, wait
//! for move-complete and settle, count photons with emission on, localize the tags, record.
//!
//! A scan folder holds `scan.json` (the plan, the devices, the localization setup), one
//! `points/PPPP-RR.json` per finished point and repeat (with its image in
//! `points/PPPP-RR.npy` and, for the event-model documents, the same image in the HDF5 file
//! `points/PPPP-RR.h5`, written durably before the record), and at the end `report.json`,
//! `report.md` and `report.png`. A point's JSON is written last, atomically (temp file, fsync,
//! rename), so it is the commit marker: a scan killed at any moment is resumed by [`run_scan`]
//! on the same folder at the first point without one, and no finished point is acquired twice.
//!
//! Emission is on only while a point is counting, through [`EmissionGuard`]: off at the end of
//! every point, on cancel, on any error (the guard's drop), so a stage move never happens with
//! the laser on.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use allphotons_config::rig::LaserLimits;
use allphotons_config::{ConfigErrors, ScanPlan};
use allphotons_drivers::codec::spad::Mode;
use allphotons_drivers::device::{check_targets, Instrument, TargetRefused};
use allphotons_files::IoError;
use allphotons_recon::localize::calibration::{fit_rigid, Calibration};
use allphotons_recon::localize::{
    localize, Background, HiddenVolume, LocalizeError, LocalizeOptions, Vec3, Wall,
};
use allphotons_runstore::RunStoreError;
use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::acquire::{AcquireError, EmissionGuard};
use crate::chain::Chain;
use allphotons_files::chart::{Axis, Chart, Marker, Series};
use allphotons_files::npy::write_npy;
use allphotons_files::point_image::{write_point_image, PointImage, IMAGE_DATASET};
use allphotons_runstore::documents::{
    close_interrupted, now_s, DocumentSink, DocumentWriter, ExitStatus,
};
use allphotons_runstore::manifest::write_atomic;
use allphotons_runstore::unix_ms;

/// Why a scan could not be created, read, run or reported. Each message names the file,
/// field or device at fault; a cause is part of the message (not a `source`), so `{e}` and
/// `{e:#}` read the same.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ScanError {
    /// The folder given for a new scan already holds one.
    #[error(
        "{}: already holds a scan; resume it with `allphotons scan --resume {}` or choose \
         another --out",
        dir.display(),
        dir.display()
    )]
    Exists {
        /// The folder.
        dir: PathBuf,
    },
    /// `scan.json` could not be read.
    #[error("{}: cannot read; is {} a scan folder?: {error}", path.display(), dir.display())]
    NotAScan {
        /// `scan.json`.
        path: PathBuf,
        /// The folder given as a scan.
        dir: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// A file or folder of the scan could not be created, listed, read or written.
    #[error("{}: {what}: {error}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What was being done: `cannot create the scan folder`, `cannot list`, ...
        what: &'static str,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// An entry of the points folder could not be read while listing it.
    #[error("{error}")]
    Entry {
        /// The points folder.
        dir: PathBuf,
        /// The operating system's error.
        error: std::io::Error,
    },
    /// `scan.json` or a point record does not parse.
    #[error("{}: {what}: {error}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// `not a valid scan file` or `not a valid point record`.
        what: &'static str,
        /// The parser's error (line and column).
        error: serde_json::Error,
    },
    /// A record could not be encoded as JSON.
    #[error("{0}")]
    Encode(#[from] serde_json::Error),
    /// The plan of `scan.json` is out of bounds (each problem names the file and key).
    #[error("{0}")]
    Plan(ConfigErrors),
    /// `scan.json`'s `move_timeout_s` is out of range.
    #[error("{}: move_timeout_s must be in (0, 3600] s, got {value}", path.display())]
    MoveTimeout {
        /// `scan.json`.
        path: PathBuf,
        /// The value it holds.
        value: f64,
    },
    /// `scan.json` names a background model localization does not know.
    #[error(
        "scan.json: unknown background model {name:?}; use none, constant, linear or quadratic"
    )]
    UnknownBackground {
        /// The name as written.
        name: String,
    },
    /// A time that is not a duration (negative, not finite, too long).
    #[error("{what} = {value} s: {error}")]
    Seconds {
        /// The setting it comes from.
        what: &'static str,
        /// Its value, seconds.
        value: f64,
        /// Why it is not a duration.
        error: std::time::TryFromFloatSecsError,
    },
    /// The plan's power or wavelength is outside the rig's `[laser]` limits.
    #[error("{0}; nothing was created")]
    Laser(ConfigErrors),
    /// A point is outside the stage's soft limits.
    #[error("{0}; nothing was moved")]
    SoftLimits(TargetRefused),
    /// A device of the scan is not the kind its role needs.
    #[error("{0}")]
    WrongDevice(&'static str),
    /// A device call failed.
    #[error("{action}: {error}")]
    Device {
        /// What the scan was doing, with the device: `laser: setting power`, `stage axis 1:
        /// homing`, ...
        action: String,
        /// The driver's error.
        error: allphotons_drivers::Error,
    },
    /// Emission could not be switched on or off.
    #[error("{}", Chain(.0))]
    Emission(#[from] AcquireError),
    /// The camera delivered too few frames before the point's deadline.
    #[error("camera: {frames} of {wanted} frames before the deadline")]
    Deadline {
        /// Frames read.
        frames: u64,
        /// Frames the point needs.
        wanted: u64,
    },
    /// The wall of `scan.json` is not a wall.
    #[error("{0}")]
    Wall(LocalizeError),
    /// A point's image could not be shaped as the wall.
    #[error("{0}")]
    Shape(#[from] ndarray::ShapeError),
    /// A point record or `scan.json` could not be written.
    #[error("{}", Chain(.0))]
    Store(#[from] RunStoreError),
    /// A point's image or the report's picture could not be written.
    #[error("{0}")]
    File(#[from] IoError),
    /// Too few points have a localization for the stage calibration.
    #[error(
        "{}: {found} points with a localization; the stage calibration needs at least 3",
        dir.display()
    )]
    TooFewPoints {
        /// The scan folder.
        dir: PathBuf,
        /// Points with a localization.
        found: usize,
    },
    /// The rigid stage -> wall fit failed.
    #[error("stage calibration: {0}")]
    Calibration(LocalizeError),
}

/// What the functions of this module return.
pub type ScanResult<T> = Result<T, ScanError>;

fn device(action: impl Into<String>) -> impl FnOnce(allphotons_drivers::Error) -> ScanError {
    let action = action.into();
    move |error| ScanError::Device { action, error }
}

/// The devices a scan drives.
#[derive(Debug)]
pub struct ScanDevices {
    /// Laser with AOTF.
    pub source: Box<dyn Instrument>,
    /// The SPAD camera (counting mode).
    pub camera: Box<dyn Instrument>,
    /// The two-axis stage carrying the tags.
    pub stage: Box<dyn Instrument>,
}

/// How a scan localizes and what it records about itself.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScanSetup {
    /// The plan.
    pub plan: ScanPlan,
    /// Wall pixels (rows, columns) and points (metres, wall frame, row-major).
    pub wall_shape: (usize, usize),
    /// Wall point per pixel.
    pub wall_points_m: Vec<Vec3>,
    /// Wall normal towards the hidden side.
    pub wall_normal: Vec3,
    /// Where tags may be.
    pub hidden_volume_m: (Vec3, Vec3),
    /// Device descriptions (role -> identity).
    pub devices: Vec<(String, String)>,
    /// Longest wait for one move, seconds.
    pub move_timeout_s: f64,
    /// Background models the localization chooses among (by BIC, with the number of tags),
    /// by name (`none`, `constant`, `linear`, `quadratic`).
    pub backgrounds: Vec<String>,
}

impl ScanSetup {
    fn backgrounds(&self) -> ScanResult<Vec<Background>> {
        self.backgrounds
            .iter()
            .map(|name| {
                Background::ALL
                    .into_iter()
                    .find(|b| b.name() == name)
                    .ok_or_else(|| ScanError::UnknownBackground { name: name.clone() })
            })
            .collect()
    }

    fn wall(&self) -> ScanResult<Wall> {
        Wall::new(
            self.wall_shape.0,
            self.wall_shape.1,
            self.wall_points_m.clone(),
            allphotons_recon::localize::Normals::Uniform(self.wall_normal),
        )
        .map_err(ScanError::Wall)
    }
}

/// One estimated tag of a point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointTag {
    /// Position, metres (wall frame).
    pub position_m: Vec3,
    /// Intensity, counts in the point's image.
    pub intensity: f64,
    /// One-sigma uncertainty per axis from the Fisher information, metres.
    pub uncertainty_m: Vec3,
    /// Whether the estimate is flagged low-confidence.
    pub low_confidence: bool,
}

/// What one point and repeat recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointRecord {
    /// Index in the plan.
    pub point: usize,
    /// Repeat, from 0.
    pub repeat: usize,
    /// Commanded stage position (axis 0, axis 1), mm.
    pub commanded_mm: [f64; 2],
    /// Position the stage reported after the move, mm.
    pub reached_mm: [f64; 2],
    /// Frames summed.
    pub frames: u64,
    /// Frames the camera lost (frame counter gaps) while counting.
    pub dropped_frames: u64,
    /// Counts in the image.
    pub photons: u64,
    /// The tags found, brightest first.
    pub tags: Vec<PointTag>,
    /// Start and end, milliseconds since the Unix epoch.
    pub unix_ms: (u64, u64),
    /// Counting time, seconds (frames x frame period); None in folders written before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dwell_s: Option<f64>,
    /// What ended an adaptive point's counting: `precision` (every tag's 1-sigma within the
    /// plan's `tag-mm`) or `time_limit` (its `max_dwell_s`); None for a fixed dwell.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_by: Option<String>,
}

/// Whether every tag of a localization is located within `tag_mm` (1-sigma, every axis); no
/// tag is not precise.
pub fn tags_within(tags: &[PointTag], tag_mm: f64) -> bool {
    !tags.is_empty()
        && tags.iter().all(|t| {
            t.uncertainty_m
                .iter()
                .all(|s| s.is_finite() && s * 1e3 <= tag_mm)
        })
}

/// How a call of [`run_scan`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum ScanEnd {
    /// Every point is recorded.
    Complete,
    /// Cancelled; the folder resumes where it stopped.
    Cancelled,
}

/// Progress of a scan, for the caller's display.
#[derive(Debug, Clone, Copy)]
pub struct ScanProgress {
    /// Points (times repeats) recorded, including earlier runs of the folder.
    pub done: usize,
    /// Points times repeats in the plan.
    pub total: usize,
    /// Recorded before this call (skipped on resume).
    pub resumed_from: usize,
}

/// The documents of one call of [`run_scan_with`].
#[derive(Debug)]
struct ScanDocuments {
    writer: DocumentWriter,
}

impl ScanDocuments {
    fn open(dir: &Path, setup: &ScanSetup, sink: Option<DocumentSink>) -> Option<Self> {
        use crate::documents::scalar;
        let opened = (|| {
            let mut meta = serde_json::Map::new();
            let id = dir
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            meta.insert("scan_folder".into(), id.into());
            meta.insert("plan_name".into(), "scan".into());
            meta.insert("command".into(), "scan".into());
            meta.insert("plan".into(), serde_json::to_value(&setup.plan)?);
            let devices: serde_json::Map<String, serde_json::Value> = setup
                .devices
                .iter()
                .map(|(role, id)| (role.clone(), id.clone().into()))
                .collect();
            meta.insert("devices".into(), devices.into());
            meta.insert("resumed_from".into(), read_points(dir)?.len().into());
            meta.insert(
                "versions".into(),
                serde_json::json!({"allphotons": env!("CARGO_PKG_VERSION")}),
            );
            let mut w = DocumentWriter::start(dir, meta, sink, Duration::from_millis(200))?;
            let mut keys = serde_json::Map::new();
            let (rows, cols) = setup.wall_shape;
            keys.insert(
                "image".into(),
                serde_json::json!({
                    "source": "camera", "dtype": "array", "dtype_numpy": "<f8",
                    "shape": [rows, cols], "dims": ["y", "x"], "external": "STREAM:",
                }),
            );
            for k in ["point", "repeat"] {
                keys.insert(k.into(), scalar("plan", "integer", None));
            }
            for k in ["commanded_x_mm", "commanded_z_mm"] {
                keys.insert(k.into(), scalar("plan", "number", Some("mm")));
            }
            for k in ["reached_x_mm", "reached_z_mm"] {
                keys.insert(k.into(), scalar("stage", "number", Some("mm")));
            }
            for k in ["frames", "dropped_frames", "photons"] {
                keys.insert(k.into(), scalar("camera", "integer", None));
            }
            keys.insert("tags".into(), scalar("localize", "integer", None));
            // null where no tag was found.
            for k in ["tag_x_m", "tag_y_m", "tag_z_m", "tag_sigma_m"] {
                keys.insert(k.into(), scalar("localize", "number", Some("m")));
            }
            let objects = serde_json::json!({
                "camera": ["image", "frames", "dropped_frames", "photons"],
                "stage": ["reached_x_mm", "reached_z_mm"],
                "localize": ["tags", "tag_x_m", "tag_y_m", "tag_z_m", "tag_sigma_m"],
                "plan": ["point", "repeat", "commanded_x_mm", "commanded_z_mm"],
            });
            let plan = serde_json::to_value(&setup.plan)?;
            let config =
                serde_json::json!({"plan": crate::documents::configuration("plan", &plan)});
            w.descriptor("primary", keys.into(), config, objects)?;
            Ok::<_, ScanError>(w)
        })();
        match opened {
            Ok(writer) => Some(Self { writer }),
            Err(e) => {
                crate::documents::give_up("the start of the scan", &format!("{e:#}"));
                None
            }
        }
    }

    /// The point's image resource, datum and event; false when the documents gave up.
    fn point(&mut self, name: &str, r: &PointRecord, shape: (usize, usize)) -> bool {
        let w = &mut self.writer;
        let written = (|| {
            let resource = w.stream_resource(
                "image",
                crate::documents::HDF5_MIMETYPE,
                &format!("{POINTS_DIR}/{name}.{POINT_HDF5_EXT}"),
                // `shape`, `dtype` and `frames` as the `.npy` resource had them, for readers of
                // earlier scans' documents.
                serde_json::json!({
                    "shape": [shape.0, shape.1],
                    "dtype": "<f8",
                    "frames": 1,
                    "dataset": IMAGE_DATASET,
                    "chunk_shape": [1, shape.0, shape.1],
                    "dims": ["point", "y", "x"],
                    "dtype_numpy": "<f8",
                    "point": r.point,
                    "repeat": r.repeat,
                    "npy": format!("{POINTS_DIR}/{name}.npy"),
                    "swmr": false,
                    "written": "before the point's record, durably (one file per point)",
                }),
            )?;
            let seq = w.next_seq_num("primary").unwrap_or(1);
            w.stream_datum(&resource, "primary", (0, 1), (seq, seq + 1))?;
            let tag = r.tags.first();
            let at = |a: usize| tag.map_or(serde_json::Value::Null, |t| t.position_m[a].into());
            let sigma = tag.map_or(serde_json::Value::Null, |t| {
                t.uncertainty_m
                    .iter()
                    .map(|s| s * s)
                    .sum::<f64>()
                    .sqrt()
                    .into()
            });
            let data: serde_json::Map<String, serde_json::Value> = [
                ("point", r.point.into()),
                ("repeat", r.repeat.into()),
                ("commanded_x_mm", r.commanded_mm[0].into()),
                ("commanded_z_mm", r.commanded_mm[1].into()),
                ("reached_x_mm", r.reached_mm[0].into()),
                ("reached_z_mm", r.reached_mm[1].into()),
                ("frames", r.frames.into()),
                ("dropped_frames", r.dropped_frames.into()),
                ("photons", r.photons.into()),
                ("tags", r.tags.len().into()),
                ("tag_x_m", at(0)),
                ("tag_y_m", at(1)),
                ("tag_z_m", at(2)),
                ("tag_sigma_m", sigma),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .collect();
            w.event("primary", now_s(), data, &[])
        })();
        match written {
            Ok(_) => true,
            Err(e) => {
                crate::documents::give_up("a scan point's event", &e);
                false
            }
        }
    }

    fn stop(self, exit: ExitStatus, reason: &str) {
        if let Err(e) = self.writer.stop(exit, Some(reason)) {
            crate::documents::give_up("the stop of the scan", &e);
        }
    }
}

const SCAN_FILE: &str = "scan.json";
const POINTS_DIR: &str = "points";

fn point_name(point: usize, repeat: usize) -> String {
    format!("{point:04}-{repeat:02}")
}

/// The counted image of a point and repeat in scan folder `dir` (`points/PPPP-RR.npy`).
pub fn point_image_path(dir: &Path, point: usize, repeat: usize) -> PathBuf {
    dir.join(POINTS_DIR)
        .join(format!("{}.npy", point_name(point, repeat)))
}

/// The extension of a point's HDF5 image file.
const POINT_HDF5_EXT: &str = "h5";

/// The counted image of a point and repeat in scan folder `dir` as HDF5 (`points/PPPP-RR.h5`,
/// [`allphotons_files::point_image`]: the same values as [`point_image_path`]'s `.npy`), the
/// file the scan's event-model documents reference. Points recorded before scans wrote it
/// have none.
pub fn point_hdf5_path(dir: &Path, point: usize, repeat: usize) -> PathBuf {
    dir.join(POINTS_DIR)
        .join(format!("{}.{POINT_HDF5_EXT}", point_name(point, repeat)))
}

/// The report file a complete scan holds (`report.json`).
pub const REPORT_FILE: &str = "report.json";

/// Creates a scan folder with its `scan.json`; refuses a folder that already holds a scan.
pub fn create_scan(dir: &Path, setup: &ScanSetup) -> ScanResult<()> {
    if dir.join(SCAN_FILE).exists() {
        return Err(ScanError::Exists {
            dir: dir.to_owned(),
        });
    }
    std::fs::create_dir_all(dir.join(POINTS_DIR)).map_err(|error| ScanError::Io {
        path: dir.to_owned(),
        what: "cannot create the scan folder",
        error,
    })?;
    let bytes = serde_json::to_vec_pretty(setup)?;
    write_atomic(dir, SCAN_FILE, &bytes)?;
    Ok(())
}

/// Reads the setup of a scan folder.
pub fn read_setup(dir: &Path) -> ScanResult<ScanSetup> {
    let path = dir.join(SCAN_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(error) => {
            return Err(ScanError::NotAScan {
                path,
                dir: dir.to_owned(),
                error,
            })
        }
    };
    let setup: ScanSetup = match serde_json::from_str(&text) {
        Ok(setup) => setup,
        Err(error) => {
            return Err(ScanError::Json {
                path,
                what: "not a valid scan file",
                error,
            })
        }
    };
    // A folder's plan is checked like a new one: every count, time and setting bounded.
    setup.plan.check(&path).map_err(ScanError::Plan)?;
    let t = setup.move_timeout_s;
    if !(t.is_finite() && t > 0.0 && t <= 3_600.0) {
        return Err(ScanError::MoveTimeout { path, value: t });
    }
    Ok(setup)
}

/// Seconds as a `Duration`, refusing what `Duration::from_secs_f64` would panic on
/// (negative, non-finite, beyond `Duration::MAX`).
fn seconds(what: &'static str, s: f64) -> ScanResult<Duration> {
    Duration::try_from_secs_f64(s).map_err(|error| ScanError::Seconds {
        what,
        value: s,
        error,
    })
}

/// Pre-flight of a new scan, before its folder is created and before anything moves or emits:
/// the plan's power and wavelength within the rig's `[laser]` limits (`source` names the plan
/// in messages) and every point inside the stage's soft limits.
pub fn preflight(
    devices: &mut ScanDevices,
    plan: &ScanPlan,
    laser: &LaserLimits,
    source: &Path,
) -> ScanResult<()> {
    plan.check_laser(laser, source).map_err(ScanError::Laser)?;
    check_limits(devices, plan)
}

/// The recorded points of a scan folder, in plan order. A JSON that does not parse is an error
/// naming it (points are written atomically, so it is not a torn write).
pub fn read_points(dir: &Path) -> ScanResult<Vec<PointRecord>> {
    let mut out = Vec::new();
    let points = dir.join(POINTS_DIR);
    let entries = match std::fs::read_dir(&points) {
        Ok(entries) => entries,
        Err(error) => {
            return Err(ScanError::Io {
                path: points,
                what: "cannot list",
                error,
            })
        }
    };
    for e in entries {
        let path = e
            .map_err(|error| ScanError::Entry {
                dir: points.clone(),
                error,
            })?
            .path();
        if path.extension().is_some_and(|x| x == "json") {
            let text = match std::fs::read_to_string(&path) {
                Ok(text) => text,
                Err(error) => {
                    return Err(ScanError::Io {
                        path,
                        what: "cannot read",
                        error,
                    })
                }
            };
            match serde_json::from_str::<PointRecord>(&text) {
                Ok(record) => out.push(record),
                Err(error) => {
                    return Err(ScanError::Json {
                        path,
                        what: "not a valid point record",
                        error,
                    })
                }
            }
        }
    }
    out.sort_by_key(|p| (p.point, p.repeat));
    Ok(out)
}

/// Runs (or resumes) the scan in `dir` on `devices` until every point is recorded or `cancel`
/// is set. `progress` is called after each recorded point.
pub fn run_scan(
    dir: &Path,
    devices: &mut ScanDevices,
    cancel: &AtomicBool,
    progress: impl FnMut(ScanProgress, &PointRecord),
) -> ScanResult<ScanEnd> {
    run_scan_with(dir, devices, cancel, None, progress)
}

/// [`run_scan`], handing each event-model document it writes to `sink` too.
///
/// Each call is one Bluesky run appended to the folder's `documents.jsonl`: `start` (the scan
/// id, plan, devices, where it resumed), stream `primary` with one event per recorded point
/// and repeat (stage positions, frames, photons, the brightest tag), the point's image
/// (`points/PPPP-RR.h5`, dataset `/point/image`, row 0: the values of `points/PPPP-RR.npy`) as a
/// `stream_resource` (`application/x-hdf5`, as a run's increments files) and `stream_datum`
/// before its event, and `stop`: `success` (complete), `abort` (cancelled) or `fail` (an
/// error, with its text). A run left without a stop by a killed process gets a `fail` stop
/// when the folder is resumed, before the new start.
pub fn run_scan_with(
    dir: &Path,
    devices: &mut ScanDevices,
    cancel: &AtomicBool,
    sink: Option<DocumentSink>,
    progress: impl FnMut(ScanProgress, &PointRecord),
) -> ScanResult<ScanEnd> {
    if let Err(e) = close_interrupted(dir, "interrupted: the scan process was gone; resumed") {
        crate::documents::give_up("the stop of an interrupted scan", &e);
    }
    let setup = read_setup(dir);
    let mut docs = setup
        .as_ref()
        .ok()
        .and_then(|setup| ScanDocuments::open(dir, setup, sink));
    let result =
        setup.and_then(|setup| scan_points(dir, &setup, devices, cancel, &mut docs, progress));
    if let Some(d) = docs {
        let (exit, reason) = match &result {
            Ok(ScanEnd::Complete) => (ExitStatus::Success, String::new()),
            Ok(ScanEnd::Cancelled) => (ExitStatus::Abort, "cancelled".to_owned()),
            Err(e) => (ExitStatus::Fail, format!("{e:#}")),
        };
        d.stop(exit, &reason);
    }
    result
}

fn scan_points(
    dir: &Path,
    setup: &ScanSetup,
    devices: &mut ScanDevices,
    cancel: &AtomicBool,
    docs: &mut Option<ScanDocuments>,
    mut progress: impl FnMut(ScanProgress, &PointRecord),
) -> ScanResult<ScanEnd> {
    let plan = &setup.plan;
    let wall = setup.wall()?;
    // Everything the folder says is checked before a device is touched.
    let mut options = LocalizeOptions::new(HiddenVolume {
        min: setup.hidden_volume_m.0,
        max: setup.hidden_volume_m.1,
    });
    options.max_tags = plan.max_tags;
    options.backgrounds = setup.backgrounds()?;
    let done: std::collections::HashSet<(usize, usize)> = read_points(dir)?
        .iter()
        .map(|p| (p.point, p.repeat))
        .collect();
    let total = plan.points_mm.len() * plan.repeats;
    let resumed_from = done.len();
    let mut count = resumed_from;
    if resumed_from > 0 {
        tracing::info!(message = "Resuming scan.", folder = %dir.display(), recorded = resumed_from, total);
    }
    check_limits(devices, plan)?;
    let timeout = seconds("move_timeout_s", setup.move_timeout_s)?;
    let settle = seconds("scan.settle_s", plan.settle_s)?;
    prepare(devices, plan, timeout)?;
    for (point, &target) in plan.points_mm.iter().enumerate() {
        if (0..plan.repeats).all(|r| done.contains(&(point, r))) {
            continue;
        }
        if cancel.load(Ordering::SeqCst) {
            return Ok(ScanEnd::Cancelled);
        }
        let reached = move_to(devices, target, timeout)?;
        std::thread::sleep(settle);
        for repeat in 0..plan.repeats {
            if done.contains(&(point, repeat)) {
                continue;
            }
            let started = unix_ms();
            let locate = |image: &[u64]| -> Result<Vec<PointTag>, String> {
                let image: Vec<f64> = image.iter().map(|&c| c as f64).collect();
                localize(&wall, &image, &options)
                    .map(|r| {
                        r.tags
                            .iter()
                            .map(|t| PointTag {
                                position_m: t.position,
                                intensity: t.intensity,
                                uncertainty_m: t.sigma,
                                low_confidence: t.low_confidence,
                            })
                            .collect()
                    })
                    .map_err(|e| e.to_string())
            };
            // An adaptive point stops when its tags are located well enough; the localization
            // that said so is the point's (the image has not changed since).
            let mut met: Option<Vec<PointTag>> = None;
            let precise = |image: &[u64]| {
                let Some(a) = plan.adaptive else { return false };
                match locate(image) {
                    Ok(tags) if tags_within(&tags, a.tag_mm) => {
                        met = Some(tags);
                        true
                    }
                    _ => false,
                }
            };
            let Some(counted) = count_photons(devices, plan, cancel, precise)? else {
                return Ok(ScanEnd::Cancelled);
            };
            let image: Vec<f64> = counted.image.iter().map(|&c| c as f64).collect();
            let located = match met.take().filter(|_| counted.precise) {
                Some(tags) => Ok(tags),
                None => locate(&counted.image),
            };
            let tags = match located {
                Ok(tags) => tags,
                Err(e) => {
                    tracing::warn!(message = "No localization at this point.", point, repeat, error = %e);
                    Vec::new()
                }
            };
            let stopped_by = plan.adaptive.map(|_| {
                if counted.precise {
                    "precision"
                } else {
                    "time_limit"
                }
                .to_owned()
            });
            let record = PointRecord {
                point,
                repeat,
                commanded_mm: target,
                reached_mm: reached,
                frames: counted.frames,
                dropped_frames: counted.dropped,
                photons: counted.image.iter().sum(),
                tags,
                unix_ms: (started, unix_ms()),
                dwell_s: Some(counted.frames as f64 * plan.exposure_ms * 1e-3),
                stopped_by,
            };
            let name = point_name(point, repeat);
            let (rows, cols) = setup.wall_shape;
            write_point_image(
                &point_hdf5_path(dir, point, repeat),
                &PointImage {
                    scan: dir
                        .file_name()
                        .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                    point,
                    repeat,
                    shape: (rows, cols),
                    image: image.clone(),
                    commanded_mm: target,
                    reached_mm: reached,
                },
            )?;
            let img = Array2::from_shape_vec((rows, cols), image)?;
            write_npy(&dir.join(POINTS_DIR).join(format!("{name}.npy")), &img)?;
            write_atomic(
                &dir.join(POINTS_DIR),
                &format!("{name}.json"),
                &serde_json::to_vec_pretty(&record)?,
            )?;
            if let Some(d) = docs.as_mut() {
                if !d.point(&name, &record, setup.wall_shape) {
                    *docs = None;
                }
            }
            count += 1;
            progress(
                ScanProgress {
                    done: count,
                    total,
                    resumed_from,
                },
                &record,
            );
        }
    }
    Ok(ScanEnd::Complete)
}

/// Pre-flight: every point inside the stage's soft limits, before anything moves or emits
/// (the one check, [`check_targets`]).
fn check_limits(devices: &mut ScanDevices, plan: &ScanPlan) -> ScanResult<()> {
    let stage = devices
        .stage
        .as_stage()
        .ok_or(ScanError::WrongDevice("the stage device is not a stage"))?;
    check_targets(&*stage, plan.points_mm.iter().map(|p| &p[..])).map_err(ScanError::SoftLimits)
}

/// Laser power and wavelength, camera mode and exposure, before the first point.
fn prepare(devices: &mut ScanDevices, plan: &ScanPlan, home_timeout: Duration) -> ScanResult<()> {
    let laser = devices
        .source
        .as_laser()
        .ok_or(ScanError::WrongDevice("the source is not a laser"))?;
    laser
        .set_power(plan.power_percent)
        .map_err(device("laser: setting power"))?;
    if let Some(aotf) = devices.source.as_aotf() {
        aotf.set_wavelength(0, plan.wavelength_nm)
            .map_err(device("aotf: setting the wavelength"))?;
        aotf.set_amplitude(0, 100.0)
            .map_err(device("aotf: setting the amplitude"))?;
    }
    let camera = devices
        .camera
        .as_spad_camera()
        .ok_or(ScanError::WrongDevice(
            "the camera device is not a SPAD camera",
        ))?;
    camera
        .set_mode(Mode::Counting)
        .map_err(device("camera: counting mode"))?;
    camera
        .set_exposure(seconds("scan.exposure_ms / 1000", plan.exposure_ms * 1e-3)?)
        .map_err(device("camera: exposure"))?;
    // Home every axis used: after a start or a crash the stage's position is not known.
    let stage = devices
        .stage
        .as_stage()
        .ok_or(ScanError::WrongDevice("the stage device is not a stage"))?;
    for axis in 0..2 {
        stage
            .home(axis, home_timeout)
            .map_err(device(format!("stage axis {axis}: homing")))?;
    }
    Ok(())
}

/// Moves both axes and waits for move-complete; returns the positions reached.
fn move_to(devices: &mut ScanDevices, target: [f64; 2], timeout: Duration) -> ScanResult<[f64; 2]> {
    let stage = devices
        .stage
        .as_stage()
        .ok_or(ScanError::WrongDevice("not a stage"))?;
    for (axis, mm) in target.iter().enumerate() {
        stage
            .move_absolute(axis, *mm)
            .map_err(device(format!("stage axis {axis}: move to {mm} mm")))?;
    }
    let mut reached = [0.0; 2];
    for (axis, r) in reached.iter_mut().enumerate() {
        *r = stage
            .wait_move_complete(axis, timeout)
            .map_err(device(format!(
                "stage axis {axis}: waiting for move-complete"
            )))?;
    }
    Ok(reached)
}

struct Counted {
    image: Vec<u64>,
    frames: u64,
    dropped: u64,
    /// An adaptive point's `precise` check ended it before its longest dwell.
    precise: bool,
}

/// Counts with emission on for the plan's dwell, or for an adaptive plan in steps of the dwell
/// until `precise(image)` says so or its longest dwell has passed (emission stays on between
/// the steps: the check runs on the image so far while the camera streams); `None` when
/// cancelled (emission is off again either way).
fn count_photons(
    devices: &mut ScanDevices,
    plan: &ScanPlan,
    cancel: &AtomicBool,
    mut precise: impl FnMut(&[u64]) -> bool,
) -> ScanResult<Option<Counted>> {
    let frames_in = |s: f64| (s / (plan.exposure_ms * 1e-3)).round().max(1.0) as u64;
    let step = frames_in(plan.dwell_s);
    let wanted = plan
        .adaptive
        .map_or(step, |a| frames_in(a.max_dwell_s).max(step));
    let mut met = false;
    let frame_timeout = seconds(
        "frame timeout (20 frame periods)",
        (plan.exposure_ms * 1e-3 * 20.0).max(1.0),
    )?;
    // Source and camera are separate fields: the guard holds the one, the loop the other.
    let camera = devices
        .camera
        .as_spad_camera()
        .ok_or(ScanError::WrongDevice("not a camera"))?;
    let dropped_before = camera.dropped_frames();
    let mut guard = EmissionGuard::switch_on(devices.source.as_mut())?;
    camera.start().map_err(device("camera: start"))?;
    let mut image = vec![0u64; 0];
    let mut frames = 0;
    let deadline = Instant::now()
        + frame_timeout.saturating_mul(u32::try_from(wanted).unwrap_or(u32::MAX).max(1));
    let result = (|| -> ScanResult<bool> {
        while frames < wanted {
            if cancel.load(Ordering::SeqCst) {
                return Ok(false);
            }
            if Instant::now() > deadline {
                return Err(ScanError::Deadline { frames, wanted });
            }
            let batch = camera
                .next_frames((wanted - frames) as usize, frame_timeout)
                .map_err(device("camera: reading frames"))?;
            for f in batch.iter().take((wanted - frames) as usize) {
                if image.is_empty() {
                    image = vec![0; f.pixels.len()];
                }
                for (a, &v) in image.iter_mut().zip(&f.pixels) {
                    *a += u64::from(v);
                }
                frames += 1;
                if plan.adaptive.is_some()
                    && frames % step == 0
                    && frames < wanted
                    && precise(&image)
                {
                    met = true;
                    return Ok(true);
                }
            }
        }
        Ok(true)
    })();
    // Emission off first, then the camera, whatever happened.
    let off = guard.off();
    drop(guard);
    let stopped = camera.stop();
    let dropped = camera.dropped_frames() - dropped_before;
    off?;
    let finished = result?;
    stopped.map_err(device("camera: stop"))?;
    Ok(finished.then_some(Counted {
        image,
        frames,
        dropped,
        precise: met,
    }))
}

/// The scan report: per-point estimate against commanded position and the fitted stage -> wall
/// transform (recon's rigid calibration).
#[derive(Debug, Clone, Serialize)]
pub struct ScanReport {
    /// Points with a localization (the brightest tag, averaged over repeats).
    pub points: Vec<ReportPoint>,
    /// Points without any tag found.
    pub missing: Vec<usize>,
    /// Stage -> wall rotation (row-major) and translation (metres).
    pub rotation: [[f64; 3]; 3],
    /// See `rotation`.
    pub translation_m: Vec3,
    /// RMS of the 3-D residuals, metres.
    pub rms_error_m: f64,
    /// Largest 3-D residual, metres.
    pub max_error_m: f64,
    /// RMS of the per-point Fisher uncertainty (3-D), metres: what the RMS error should be near.
    pub rms_uncertainty_m: f64,
}

/// One row of the report.
#[derive(Debug, Clone, Serialize)]
pub struct ReportPoint {
    /// Plan index.
    pub point: usize,
    /// Commanded stage position, mm.
    pub commanded_mm: [f64; 2],
    /// Mean estimate, metres (wall frame).
    pub estimate_m: Vec3,
    /// The commanded position through the fitted transform, metres.
    pub predicted_m: Vec3,
    /// Estimate minus prediction, 3-D norm, metres.
    pub error_m: f64,
    /// 3-D Fisher uncertainty of the mean estimate, metres.
    pub uncertainty_m: f64,
}

/// Stage coordinates of a commanded position as a 3-D point in metres (axis 0 along x, axis 1
/// along z; the rigid fit finds the real orientation).
fn stage_point(mm: [f64; 2]) -> Vec3 {
    [mm[0] * 1e-3, 0.0, mm[1] * 1e-3]
}

/// A point with a localization: its brightest tag averaged over the repeats.
struct Located {
    point: usize,
    commanded_mm: [f64; 2],
    estimate_m: Vec3,
    /// 3-D Fisher uncertainty of the mean, metres.
    sigma_m: f64,
}

/// Builds the report from the recorded points.
pub fn report(dir: &Path) -> ScanResult<ScanReport> {
    let records = read_points(dir)?;
    let mut by_point: std::collections::BTreeMap<usize, Vec<&PointRecord>> = Default::default();
    for r in &records {
        by_point.entry(r.point).or_default().push(r);
    }
    let mut missing = Vec::new();
    let mut rows = Vec::new();
    for (point, recs) in &by_point {
        let found: Vec<&PointTag> = recs.iter().filter_map(|r| r.tags.first()).collect();
        if found.is_empty() {
            missing.push(*point);
            continue;
        }
        let n = found.len() as f64;
        let mut mean = [0.0; 3];
        let mut var = 0.0;
        for t in &found {
            for a in 0..3 {
                mean[a] += t.position_m[a] / n;
            }
            var += t.uncertainty_m.iter().map(|s| s * s).sum::<f64>() / (n * n);
        }
        rows.push(Located {
            point: *point,
            commanded_mm: recs[0].commanded_mm,
            estimate_m: mean,
            sigma_m: var.sqrt(),
        });
    }
    if rows.len() < 3 {
        return Err(ScanError::TooFewPoints {
            dir: dir.to_owned(),
            found: rows.len(),
        });
    }
    let stage: Vec<Vec3> = rows.iter().map(|r| stage_point(r.commanded_mm)).collect();
    let est: Vec<Vec3> = rows.iter().map(|r| r.estimate_m).collect();
    let Calibration {
        transform,
        errors,
        rms,
        ..
    } = fit_rigid(&stage, &est).map_err(ScanError::Calibration)?;
    let points: Vec<ReportPoint> = rows
        .iter()
        .zip(&errors)
        .map(|(r, e)| ReportPoint {
            point: r.point,
            commanded_mm: r.commanded_mm,
            estimate_m: r.estimate_m,
            predicted_m: transform.apply(stage_point(r.commanded_mm)),
            error_m: *e,
            uncertainty_m: r.sigma_m,
        })
        .collect();
    let rms_uncertainty_m =
        (points.iter().map(|p| p.uncertainty_m.powi(2)).sum::<f64>() / points.len() as f64).sqrt();
    Ok(ScanReport {
        max_error_m: errors.iter().copied().fold(0.0, f64::max),
        points,
        missing,
        rotation: transform.rotation,
        translation_m: transform.translation,
        rms_error_m: rms,
        rms_uncertainty_m,
    })
}

/// Writes `report.json`, `report.md` (a table) and `report.png` (estimates and commanded
/// positions through the fitted transform, x against z, like thesis fig. 3-10).
/// `report.json` carries the provenance (version, commit, UTC time, the command line, and
/// `scan.json`, the plan and setup, with its SHA-256).
pub fn write_report(dir: &Path, report: &ScanReport) -> ScanResult<Vec<PathBuf>> {
    let json = dir.join(REPORT_FILE);
    let mut provenance = allphotons_files::provenance::Provenance::capture();
    provenance.add_input(&dir.join(SCAN_FILE))?;
    let mut value = serde_json::to_value(report)?;
    value["provenance"] = provenance.to_json();
    if let Err(error) = std::fs::write(&json, serde_json::to_vec_pretty(&value)?) {
        return Err(ScanError::Io {
            path: json,
            what: "cannot write",
            error,
        });
    }
    let mut md = String::from(
        "| point | commanded x, z (mm) | estimate x, y, z (mm) | predicted x, y, z (mm) | error (mm) | sigma (mm) |\n|---:|---|---|---|---:|---:|\n",
    );
    let mm = |v: Vec3| format!("{:.2}, {:.2}, {:.2}", v[0] * 1e3, v[1] * 1e3, v[2] * 1e3);
    for p in &report.points {
        md.push_str(&format!(
            "| {} | {:.2}, {:.2} | {} | {} | {:.3} | {:.3} |\n",
            p.point,
            p.commanded_mm[0],
            p.commanded_mm[1],
            mm(p.estimate_m),
            mm(p.predicted_m),
            p.error_m * 1e3,
            p.uncertainty_m * 1e3
        ));
    }
    md.push_str(&format!(
        "\nRMS error {:.3} mm (largest {:.3} mm) after the rigid stage -> wall fit; RMS Fisher uncertainty {:.3} mm; {} of {} points without a tag.\n",
        report.rms_error_m * 1e3,
        report.max_error_m * 1e3,
        report.rms_uncertainty_m * 1e3,
        report.missing.len(),
        report.points.len() + report.missing.len()
    ));
    let md_path = dir.join("report.md");
    if let Err(error) = std::fs::write(&md_path, md) {
        return Err(ScanError::Io {
            path: md_path,
            what: "cannot write",
            error,
        });
    }
    let est: Vec<(f64, f64)> = report
        .points
        .iter()
        .map(|p| (p.estimate_m[0] * 1e3, p.estimate_m[2] * 1e3))
        .collect();
    let pred: Vec<(f64, f64)> = report
        .points
        .iter()
        .map(|p| (p.predicted_m[0] * 1e3, p.predicted_m[2] * 1e3))
        .collect();
    let png = dir.join("report.png");
    let mut chart = Chart::new(
        Axis::linear("x, wall frame (mm)"),
        Axis::linear("z, depth (mm)"),
        800,
        520,
    )
    .with(Series::points(
        "commanded (fitted transform)",
        pred,
        [40, 90, 200],
        Marker::FilledSquare,
    ))
    .with(Series::points(
        "estimated",
        est,
        [210, 60, 40],
        Marker::OpenCircle,
    ));
    chart.numbered = true;
    chart.write(&png)?;
    let svg = allphotons_files::chart::svg_path(&png);
    Ok(vec![json, md_path, png, svg])
}
