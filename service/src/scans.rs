//! Stage scans inside the service: the rig controller starts [`allphotons_engine::scan::run_scan`] on a
//! `scan` thread that owns the scan devices while it runs (the controller keeps serving
//! commands and can cancel it through the scan's flag), collects the devices when it ends and
//! writes the report.
//!
//! Scan folders live in `<store>/scans/<id>` (the layout of [`allphotons_engine::scan`]): a scan the
//! service did not finish (a kill, a cancel) keeps its points and is resumed by
//! `allphotons scan --sim --resume <folder>`. `GET /api/scans/{id}` reads the folder, so it
//! answers for earlier scans too.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use allphotons_config::rig::LaserLimits;
use allphotons_config::ScanPlan;
use allphotons_drivers::device::{check_targets, TargetRefused};
use serde::Serialize;

use super::error::ApiError;
use allphotons_engine::scan::{
    create_scan, read_points, read_setup, report, run_scan_with, write_report, PointRecord,
    ScanDevices, ScanEnd, ScanSetup,
};

/// Makes the [`ScanSetup`] (wall, hidden volume, devices) of a plan.
pub type MakeScanSetup = Box<dyn Fn(ScanPlan) -> ScanSetup + Send>;

/// What the controller needs to scan: the devices and how a plan becomes a setup.
pub struct ScanParts {
    /// The stage, the source and the camera a scan drives.
    pub devices: ScanDevices,
    /// Plan -> setup.
    pub make_setup: MakeScanSetup,
    /// The rig's `[laser]` limits, which every plan's power and wavelength must respect.
    pub laser: LaserLimits,
    /// Whether the scan's own source is emitting (simulated optics); None: the scan's
    /// emission is reported from its engine (on while a point is being counted).
    pub emission_probe: Option<super::controller::EmissionProbe>,
}

impl std::fmt::Debug for ScanParts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScanParts")
            .field("devices", &self.devices)
            .finish_non_exhaustive()
    }
}

/// A scan as the API and the `scan` event report it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScanView {
    /// The scan's id (its folder name under `<store>/scans`).
    pub id: String,
    /// Its folder.
    pub folder: String,
    /// `running`, `complete`, `cancelled`, `failed` (or, read from disk for a scan the
    /// service is not running, `incomplete`).
    pub state: &'static str,
    /// Points times repeats recorded.
    pub done: usize,
    /// Points times repeats in the plan.
    pub total: usize,
    /// Why it failed.
    pub reason: Option<String>,
    /// The last recorded point.
    pub last_point: Option<PointRecord>,
    /// The report's RMS error after the stage -> wall fit, metres, once complete.
    pub rms_error_m: Option<f64>,
}

/// The folder of the scans under a store.
pub fn scans_root(store: &Path) -> PathBuf {
    store.join("scans")
}

/// A running scan.
pub struct Running {
    /// What it reports.
    pub view: Arc<Mutex<ScanView>>,
    cancel: Arc<AtomicBool>,
    thread: JoinHandle<(ScanDevices, Result<ScanEnd, String>)>,
}

impl std::fmt::Debug for Running {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Running").finish_non_exhaustive()
    }
}

fn lock(v: &Mutex<ScanView>) -> std::sync::MutexGuard<'_, ScanView> {
    v.lock().unwrap_or_else(|p| p.into_inner())
}

impl Running {
    /// The current view.
    pub fn view(&self) -> ScanView {
        lock(&self.view).clone()
    }

    /// Asks the scan to stop after the current point's counting (emission off at once).
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::SeqCst);
    }

    /// Whether the thread has ended.
    pub fn is_done(&self) -> bool {
        self.thread.is_finished()
    }

    /// Joins the thread: the devices back and the final view.
    pub fn finish(self) -> (Option<ScanDevices>, ScanView) {
        let mut view = self.view();
        match self.thread.join() {
            Ok((devices, result)) => {
                match result {
                    Ok(ScanEnd::Complete) => view.state = "complete",
                    Ok(ScanEnd::Cancelled) => view.state = "cancelled",
                    Err(e) => {
                        view.state = "failed";
                        view.reason = Some(e);
                    }
                }
                if view.state == "complete" {
                    match report(Path::new(&view.folder))
                        .and_then(|r| write_report(Path::new(&view.folder), &r).map(|_| r))
                    {
                        Ok(r) => view.rms_error_m = Some(r.rms_error_m),
                        Err(e) => {
                            view.state = "failed";
                            view.reason = Some(format!("the report: {e:#}"));
                        }
                    }
                }
                (Some(devices), view)
            }
            Err(_) => {
                view.state = "failed";
                view.reason = Some("the scan thread panicked; the scan devices are lost".into());
                (None, view)
            }
        }
    }
}

/// Checks the plan's power and wavelength against the rig's laser limits and every point
/// against the stage's soft limits (nothing is created or moved on a refusal), creates the scan
/// folder and starts the scan thread.
pub fn start(
    mut devices: ScanDevices,
    setup: ScanSetup,
    store: &Path,
    laser: &LaserLimits,
    sink: Option<allphotons_runstore::documents::DocumentSink>,
) -> Result<Running, (ScanDevices, ApiError)> {
    if let Err(errors) = setup.plan.check_laser(laser, Path::new("request body")) {
        let field = errors
            .errors()
            .first()
            .map(|e| e.key.trim_start_matches("scan.").to_owned());
        let text = errors
            .errors()
            .iter()
            .map(|e| format!("{}: {}", e.key.trim_start_matches("scan."), e.message))
            .collect::<Vec<_>>()
            .join("; ");
        let e = ApiError::new(
            axum::http::StatusCode::UNPROCESSABLE_ENTITY,
            format!("bad scan plan for this rig: {text}; nothing was changed"),
        );
        let e = match field {
            Some(f) => e.field(f),
            None => e,
        };
        return Err((devices, e));
    }
    if let Err(e) = check_limits(&mut devices, &setup.plan) {
        return Err((devices, e));
    }
    let id = format!("scan-{}", allphotons_runstore::unix_ms());
    let dir = scans_root(store).join(&id);
    if let Err(e) = create_scan(&dir, &setup) {
        return Err((
            devices,
            ApiError::internal(format!("cannot create the scan folder: {e:#}")),
        ));
    }
    let total = setup.plan.points_mm.len() * setup.plan.repeats;
    let view = Arc::new(Mutex::new(ScanView {
        id,
        folder: dir.display().to_string(),
        state: "running",
        done: 0,
        total,
        reason: None,
        last_point: None,
        rms_error_m: None,
    }));
    let cancel = Arc::new(AtomicBool::new(false));
    let (v, c) = (Arc::clone(&view), Arc::clone(&cancel));
    let thread = std::thread::Builder::new()
        .name("scan".into())
        .spawn(move || {
            let result = run_scan_with(&dir, &mut devices, &c, sink, |p, r| {
                let mut v = lock(&v);
                v.done = p.done;
                v.last_point = Some(r.clone());
            })
            .map_err(|e| format!("{e:#}"));
            (devices, result)
        })
        .expect("the OS can start a thread");
    Ok(Running {
        view,
        cancel,
        thread,
    })
}

/// Every point inside the stage's soft limits (the one check, [`check_targets`]): a refusal is
/// the client's (422, naming the axis's field) unless the stage could not read its limits.
fn check_limits(devices: &mut ScanDevices, plan: &ScanPlan) -> Result<(), ApiError> {
    let Some(stage) = devices.stage.as_stage() else {
        return Err(ApiError::unavailable(
            "the scan rig's stage device is not a stage",
        ));
    };
    match check_targets(&*stage, plan.points_mm.iter().map(|p| &p[..])) {
        Ok(()) => Ok(()),
        Err(e @ TargetRefused::Unreadable { .. }) => Err(ApiError::unavailable(e.to_string())),
        Err(e) => {
            let axis = match &e {
                TargetRefused::Outside { axis, .. } => *axis,
                _ => 1,
            };
            Err(ApiError::new(
                axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                format!("{e}; nothing was changed"),
            )
            .field(if axis == 0 { "x_mm" } else { "z_mm" }))
        }
    }
}

/// A scan folder as the API reports it: the view (state `incomplete` or `complete` from
/// disk unless `running` says otherwise), the plan, every point and the report.
pub fn detail(
    store: &Path,
    id: &str,
    running: Option<ScanView>,
) -> Result<serde_json::Value, ApiError> {
    check_id(id)?;
    let dir = scans_root(store).join(id);
    if !dir.join("scan.json").exists() {
        return Err(ApiError::not_found(format!(
            "no scan {id} in {}; GET /api/scans lists them",
            scans_root(store).display()
        )));
    }
    let setup = read_setup(&dir).map_err(|e| ApiError::internal(format!("{e:#}")))?;
    let points = read_points(&dir).map_err(|e| ApiError::internal(format!("{e:#}")))?;
    let report: Option<serde_json::Value> = std::fs::read(dir.join("report.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let total = setup.plan.points_mm.len() * setup.plan.repeats;
    let view = match running.filter(|v| v.id == id) {
        Some(v) => v,
        None => ScanView {
            id: id.to_owned(),
            folder: dir.display().to_string(),
            state: if report.is_some() {
                "complete"
            } else {
                "incomplete"
            },
            done: points.len(),
            total,
            reason: None,
            last_point: points.last().cloned(),
            rms_error_m: report.as_ref().and_then(|r| r["rms_error_m"].as_f64()),
        },
    };
    let mut v = serde_json::to_value(&view).expect("the view serialises");
    v["plan"] = serde_json::to_value(&setup.plan).expect("the plan serialises");
    v["points"] = serde_json::to_value(&points).expect("points serialise");
    v["report"] = report.unwrap_or(serde_json::Value::Null);
    Ok(v)
}

/// Every scan folder, oldest first, summarised as [`ScanView`]s.
pub fn list(store: &Path, running: Option<ScanView>) -> Result<Vec<serde_json::Value>, ApiError> {
    let root = scans_root(store);
    let mut ids: Vec<String> = match std::fs::read_dir(&root) {
        Ok(d) => d
            .filter_map(|e| e.ok())
            .filter(|e| e.path().join("scan.json").exists())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => {
            return Err(ApiError::internal(format!(
                "{}: cannot list: {e}",
                root.display()
            )))
        }
    };
    ids.sort();
    ids.iter()
        .map(|id| {
            let mut v = detail(store, id, running.clone())?;
            if let Some(o) = v.as_object_mut() {
                o.remove("points");
                o.remove("report");
            }
            Ok(v)
        })
        .collect()
}

fn check_id(id: &str) -> Result<(), ApiError> {
    let ok = !id.is_empty()
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(ApiError::new(
            axum::http::StatusCode::BAD_REQUEST,
            format!("scan id {id:?}: letters, digits, - and _ only"),
        )
        .field("id"))
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use allphotons_config::parse_scan_plan;
    use allphotons_sim_devices::stage::{AxisConfig, SimStage};

    use super::*;

    fn devices(axes: usize) -> ScanDevices {
        let stage = || Box::new(SimStage::new(vec![AxisConfig::travel_50mm(); axes]).unwrap());
        ScanDevices {
            source: stage(),
            camera: stage(),
            stage: stage(),
        }
    }

    fn plan(x: &str, z: &str) -> ScanPlan {
        parse_scan_plan(
            &format!("[scan]\nx_mm = {x}\nz_mm = {z}\n"),
            Path::new("t.toml"),
        )
        .unwrap()
    }

    /// The service's pre-flight is the one per-axis check: a one-axis stage is not let
    /// through (its z targets have no axis), a point outside x's limits on it is refused, and
    /// on two axes each axis's limits hold with the field named.
    #[test]
    fn a_one_axis_stage_and_points_outside_any_axis_are_refused() {
        let refusal = |axes, x, z| {
            let e = check_limits(&mut devices(axes), &plan(x, z)).unwrap_err();
            (e.status.as_u16(), e.field.unwrap(), e.message)
        };
        assert_eq!(
            refusal(1, "[10.0, 60.0, 2]", "[10.0, 20.0, 2]"),
            (
                422,
                "z_mm".to_owned(),
                "scan point 0 (10, 10) mm has 2 coordinate(s) but the stage has 1 axis/axes; \
                 nothing was changed"
                    .to_owned()
            )
        );
        assert_eq!(
            refusal(2, "[10.0, 20.0, 2]", "[10.0, 60.0, 2]"),
            (
                422,
                "z_mm".to_owned(),
                "scan point 2 (10, 60) mm: axis 1 target 60 mm is outside the stage's soft \
                 limits [0, 50] mm; nothing was changed"
                    .to_owned()
            )
        );
        assert!(check_limits(&mut devices(2), &plan("[0.0, 50.0, 3]", "[0.0, 50.0, 3]")).is_ok());
        assert!(check_limits(&mut devices(3), &plan("[0.0, 50.0, 3]", "[0.0, 50.0, 3]")).is_ok());
    }
}
