//! The rig's owner inside the service: one dedicated thread (`rig-controller`) holds the
//! devices between acquisitions and the running [`Acquisition`] during one.
//!
//! The API talks to it over a bounded queue of [`Command`]s ([`QUEUE`] deep; a full queue is
//! answered 503 at once, never waited for) and gets each answer on a oneshot channel. What
//! viewers read goes the other way through `tokio::sync::watch` channels, which hold only the
//! newest value: the [`Status`] (published when it changes, at most every [`STATUS_EVERY`]
//! unless an acquisition starts or ends) and the latest live [`SnapshotView`] (looked for every
//! [`TICK`]). A slow or stalled viewer therefore never holds up the
//! controller, and the controller never holds up the acquisition thread (it only reads the
//! engine's progress and snapshot under their short locks).
//!
//! Between acquisitions the controller reads the laser's status and interlock every
//! [`LASER_POLL`], so the status reports the laser's own word; during an acquisition the engine
//! owns the laser and emission is on exactly while the engine's state is `acquiring`
//! (`EmissionGuard`). On the simulated rig the simulated optics are read directly.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use allphotons_drivers::device::source::LostSource;
use allphotons_drivers::device::Instrument;
use serde::Serialize;
use tokio::sync::{oneshot, watch};

use super::error::ApiError;
use super::scans::{self, MakeScanSetup, ScanParts, ScanView};
use allphotons_engine::acquire::live::Snapshot;
use allphotons_engine::acquire::{Acquisition, Progress, Request, Rig, Setup, State};
use allphotons_engine::scan::ScanDevices;
use allphotons_runstore::RunState;

use super::documents::DocumentHub;

/// How often the controller looks at a running acquisition for a new live snapshot.
pub const TICK: Duration = Duration::from_millis(10);
/// How often a changing status is published (20 per second).
pub const STATUS_EVERY: Duration = Duration::from_millis(50);
/// Commands queued for the controller before the API answers 503.
pub const QUEUE: usize = 8;
/// How often the idle controller reads the laser's status.
pub const LASER_POLL: Duration = Duration::from_secs(1);
/// Longest wait for a started acquisition to create its run (pre-flight and device set-up).
const START_WAIT: Duration = Duration::from_secs(10);
/// Longest wait for an aborted acquisition to end before the abort is answered.
const ABORT_WAIT: Duration = Duration::from_secs(10);

/// Makes the [`Setup`] of the next acquisition (store, run spec, live reconstruction).
pub type SetupFactory = Box<dyn FnMut() -> Result<Setup, String> + Send>;
/// Reads emission from the hardware itself where the rig allows (the simulated optics).
pub type EmissionProbe = Box<dyn Fn() -> bool + Send>;
/// Opens the camera again after its link was lost (the argument counts the attempts).
pub type ReopenCamera = Box<dyn FnMut(u64) -> Result<Box<dyn Instrument>, String> + Send>;
/// Opens the light source (laser + AOTF) again after its link was lost (the argument counts
/// the attempts).
pub type ReopenSource = Box<dyn FnMut(u64) -> Result<Box<dyn Instrument>, String> + Send>;
/// How often the idle controller tries to reopen a lost camera or laser.
pub const RECONNECT_EVERY: Duration = Duration::from_secs(1);

/// What the controller is asked to do.
#[derive(Debug)]
pub enum Command {
    /// Start an acquisition; `echo` is the request as the API received it.
    Start {
        /// The engine's request (boxed: it is the largest command by far).
        request: Box<Request>,
        /// The request as JSON, reported back in the status.
        echo: serde_json::Value,
        /// The answer.
        reply: oneshot::Sender<Result<Started, ApiError>>,
    },
    /// Abort the running acquisition and wait for it to end.
    Abort {
        /// The answer: the ended acquisition.
        reply: oneshot::Sender<Result<AcquisitionView, ApiError>>,
    },
    /// Start a stage scan of `plan` (soft limits checked first).
    StartScan {
        /// The validated plan.
        plan: allphotons_config::ScanPlan,
        /// The answer: the scan as started.
        reply: oneshot::Sender<Result<ScanView, ApiError>>,
    },
    /// Cancel the running scan and wait for it to end.
    AbortScan {
        /// The answer: the scan as it ended.
        reply: oneshot::Sender<Result<ScanView, ApiError>>,
    },
    /// Stop whatever emits: abort the acquisition, cancel the scan, switch emission off on the
    /// idle rig and read it back.
    Stop {
        /// The answer.
        reply: oneshot::Sender<StopReport>,
    },
    /// Abort whatever runs, switch emission off, finalize the run, and stop.
    Shutdown {
        /// Give up waiting for the acquisition thread at this instant.
        deadline: Instant,
        /// The answer.
        reply: oneshot::Sender<ShutdownReport>,
    },
}

/// The answer to a start.
#[derive(Debug, Clone, Serialize)]
pub struct Started {
    /// The new run's id.
    pub run_id: String,
    /// Its folder.
    pub folder: String,
    /// The engine's state when answered.
    pub state: &'static str,
}

/// What `POST /api/stop` did.
#[derive(Debug, Clone, Serialize)]
pub struct StopReport {
    /// What was stopped: `acquisition`, `scan` (empty when nothing ran).
    pub stopped: Vec<&'static str>,
    /// The aborted acquisition as it ended.
    pub acquisition: Option<AcquisitionView>,
    /// The cancelled scan as it ended.
    pub scan: Option<ScanView>,
    /// Emission as read after switching it off (null when it could not be read).
    pub laser_emitting_after: Option<bool>,
    /// What did not go as asked (an abort that did not end in time, a laser that did not
    /// answer); empty when everything stopped.
    pub problems: Vec<String>,
}

/// What the shutdown did.
#[derive(Debug, Clone, Serialize)]
pub struct ShutdownReport {
    /// Whether every acquisition ended and its run was finalized before the deadline.
    pub finalized: bool,
    /// The acquisition that was running, as it ended (or as it stood at the deadline).
    pub acquisition: Option<AcquisitionView>,
    /// Emission as read after switching it off (None if it could not be read).
    pub laser_emitting_after: Option<bool>,
}

/// One device as the status reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceView {
    /// `source` (laser + AOTF) or `camera`.
    pub role: &'static str,
    /// The driver's description (model, link, serial number).
    pub identity: String,
    /// `ready`, `busy` (pre-flight or finishing), `emitting` / `streaming` (acquiring),
    /// `off` (shutting down), `lost` (the devices did not come back from a fault), `reconnecting`
    /// (the camera's link went down; it is being reopened every second).
    pub state: &'static str,
}

/// The laser as the status reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LaserView {
    /// Whether emission is on (null when it could not be read).
    pub emitting: Option<bool>,
    /// Where `emitting` comes from: `simulated optics`, `laser status` (read every second
    /// between acquisitions) or `acquisition engine` (on exactly while acquiring).
    pub reported_by: &'static str,
    /// The interlock as last read between acquisitions.
    pub interlock: Option<String>,
    /// `ok`, or `lost` while the laser's link is down (the service reopens it every second).
    pub link: &'static str,
}

/// The latest live estimate, summarised for the status.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiveView {
    /// Photons the estimate used.
    pub photons: u64,
    /// mu_s', 1/mm.
    pub mu_s_prime_per_mm: f64,
    /// mu_a, 1/mm.
    pub mu_a_per_mm: f64,
    /// 1-sigma counting-noise interval of mu_s', 1/mm.
    pub mu_s_prime_sigma_per_mm: Option<f64>,
    /// 1-sigma counting-noise interval of mu_a, 1/mm.
    pub mu_a_sigma_per_mm: Option<f64>,
    /// Relative misfit.
    pub misfit: f64,
    /// Streaming updates so far.
    pub updates: usize,
}

/// The current (or, when none runs, the last) acquisition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcquisitionView {
    /// Run id, once the run exists.
    pub run_id: Option<String>,
    /// Run folder, once the run exists.
    pub folder: Option<String>,
    /// Engine state: idle, preparing, acquiring, finishing, finished, aborted, failed.
    pub state: &'static str,
    /// Why it was aborted or failed.
    pub reason: Option<String>,
    /// Seconds since emission went on.
    pub elapsed_s: f64,
    /// Frames received.
    pub frames: u64,
    /// Photons in the time window.
    pub photons: u64,
    /// Photons outside the time window.
    pub photons_outside_window: u64,
    /// Frames lost (frame-counter gaps).
    pub dropped_frames: u64,
    /// Photons per second so far.
    pub photons_per_s: f64,
    /// The request as received.
    pub request: serde_json::Value,
    /// The latest live estimate.
    pub live: Option<LiveView>,
    /// Emission as the laser reported it after the end (null while running or unread).
    pub laser_emitting_after: Option<bool>,
    /// What ended a finished run: `time_limit`, `photon_target` or `precision` (null while
    /// running and for runs that did not finish).
    pub stopped_by: Option<&'static str>,
}

/// Counters since the service started (the Prometheus metrics).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Totals {
    /// Acquisitions started.
    pub acquisitions_started: u64,
    /// Acquisitions that ended finished.
    pub acquisitions_finished: u64,
    /// Acquisitions that ended aborted.
    pub acquisitions_aborted: u64,
    /// Acquisitions that ended failed.
    pub acquisitions_failed: u64,
    /// Frames received.
    pub frames: u64,
    /// Photons in the time window.
    pub photons: u64,
    /// Frames lost.
    pub dropped_frames: u64,
    /// Live reconstruction updates.
    pub recon_updates: u64,
    /// Live snapshots published to viewers.
    pub snapshots_published: u64,
    /// Latency of the newest snapshot (histogram posted -> estimate published), s.
    pub recon_latency_s: Option<f64>,
    /// Sum of the published snapshots' latencies, s.
    pub recon_latency_sum_s: f64,
}

/// Everything `GET /api/status` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Status {
    /// `running`, `shutting down` or `stopped`.
    pub service: &'static str,
    /// Which rig: `built-in sim` or the rig file.
    pub rig: String,
    /// Whether the laser is emitting (the same as `laser.emitting`).
    pub laser_emitting: Option<bool>,
    /// The laser.
    pub laser: LaserView,
    /// Each device and its state.
    pub devices: Vec<DeviceView>,
    /// Whether an acquisition is in progress (preparing, acquiring or finishing).
    pub acquiring: bool,
    /// Whether a stage scan is in progress (its source may emit while `acquiring` is false).
    pub scanning: bool,
    /// The current acquisition, or the last one when none runs.
    pub acquisition: Option<AcquisitionView>,
    /// Counters since the service started.
    pub totals: Totals,
}

/// The latest live estimate with its image, as `GET /api/snapshot` and the event stream send it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SnapshotView {
    /// The run it belongs to.
    pub run_id: Option<String>,
    /// Photons in the histogram the estimate used.
    pub photons: u64,
    /// mu_a, 1/mm.
    pub mu_a_per_mm: f64,
    /// mu_s', 1/mm.
    pub mu_s_prime_per_mm: f64,
    /// Relative misfit.
    pub misfit: f64,
    /// Streaming updates so far.
    pub updates: usize,
    /// Histogram posted -> estimate published, ms.
    pub latency_ms: f64,
    /// Reasons for low confidence.
    pub low_confidence: Vec<String>,
    /// Target image rows.
    pub rows: usize,
    /// Target image columns.
    pub cols: usize,
    /// Normalised target image, `rows` arrays of `cols` values.
    pub target: Vec<Vec<f64>>,
    /// Centre of each time bin, ps: the time axis of `curve` and `model_curve`.
    pub time_ps: Vec<f64>,
    /// Pixel-summed photons per time bin.
    pub curve: Vec<f64>,
    /// The current model fit summed over the pixels per time bin, on the data's scale (five
    /// significant digits).
    pub model_curve: Vec<f64>,
    /// Photons per pixel summed over the time bins (the time-averaged frame, not normalised),
    /// `rows` arrays of `cols` values.
    pub time_averaged: Vec<Vec<f64>>,
    /// Every estimate of this run so far (thinned to at most [`HISTORY_POINTS`]), oldest
    /// first: mu_s' and mu_a against photons.
    pub history: History,
}

/// Most estimates a snapshot's [`History`] holds; beyond it every other point is dropped.
pub const HISTORY_POINTS: usize = 512;

/// The run's estimates so far, as parallel arrays.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct History {
    /// Photons each estimate used.
    pub photons: Vec<u64>,
    /// mu_s', 1/mm.
    pub mu_s_prime_per_mm: Vec<f64>,
    /// mu_a, 1/mm.
    pub mu_a_per_mm: Vec<f64>,
}

impl History {
    /// Appends the estimate of `s`, first dropping every other point when full.
    pub(crate) fn push(&mut self, s: &Snapshot) {
        if self.photons.len() >= HISTORY_POINTS {
            fn every_other<T: Copy>(v: &mut Vec<T>) {
                *v = v.iter().copied().step_by(2).collect();
            }
            every_other(&mut self.photons);
            every_other(&mut self.mu_s_prime_per_mm);
            every_other(&mut self.mu_a_per_mm);
        }
        self.photons.push(s.photons);
        self.mu_s_prime_per_mm.push(s.mu_s_prime_per_mm);
        self.mu_a_per_mm.push(s.mu_a_per_mm);
    }
}

/// `v` to five significant digits (keeps the event stream small at 10 updates per second).
pub(crate) fn five_digits(v: f64) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let scale = 10f64.powi(4 - v.abs().log10().floor() as i32);
    if !scale.is_finite() || scale == 0.0 {
        return v;
    }
    (v * scale).round() / scale
}

impl SnapshotView {
    fn new(run_id: Option<String>, s: &Snapshot, history: History) -> Self {
        let cols = s.cols.max(1);
        Self {
            run_id,
            photons: s.photons,
            mu_a_per_mm: s.mu_a_per_mm,
            mu_s_prime_per_mm: s.mu_s_prime_per_mm,
            misfit: s.misfit,
            updates: s.updates,
            latency_ms: s.latency_ms,
            low_confidence: s.low_confidence.clone(),
            rows: s.rows,
            cols: s.cols,
            target: s.target.chunks(cols).map(<[f64]>::to_vec).collect(),
            time_ps: s.time_ps.clone(),
            curve: s.curve.clone(),
            model_curve: s.model_curve.iter().copied().map(five_digits).collect(),
            time_averaged: s.time_averaged.chunks(cols).map(<[f64]>::to_vec).collect(),
            history,
        }
    }
}

/// What the controller starts with.
pub struct Parts {
    /// The devices.
    pub rig: Rig,
    /// Names the rig in the status.
    pub rig_name: String,
    /// Makes each acquisition's setup.
    pub setup: SetupFactory,
    /// The store the setups write to (for the run folder in answers).
    pub store_root: PathBuf,
    /// Emission read from the hardware itself, where the rig has a way.
    pub emission_probe: Option<EmissionProbe>,
    /// Reopens the camera after a disconnect, where the rig has a way.
    pub reopen_camera: Option<ReopenCamera>,
    /// Reopens the light source after its link was lost, where the rig has a way.
    pub reopen_source: Option<ReopenSource>,
    /// A hardware stage (APT or Zaber through its driver), reported with the devices.
    pub stage: Option<Box<dyn Instrument>>,
    /// What scans run on (None: scans are refused with the reason in `no_scan`).
    pub scan: Option<ScanParts>,
    /// Why the rig cannot scan, when `scan` is None.
    pub no_scan: String,
}

impl std::fmt::Debug for Parts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Parts")
            .field("rig", &self.rig)
            .field("rig_name", &self.rig_name)
            .finish_non_exhaustive()
    }
}

/// The watch channels the controller publishes to.
#[derive(Debug)]
pub struct Published {
    /// The status.
    pub status: watch::Receiver<Arc<Status>>,
    /// The latest live snapshot.
    pub snapshot: watch::Receiver<Option<Arc<SnapshotView>>>,
    /// The current (or last) scan.
    pub scan: watch::Receiver<Option<Arc<ScanView>>>,
    /// The event-model documents of acquisitions and scans, live.
    pub documents: DocumentHub,
}

struct Current {
    acq: Acquisition,
    echo: serde_json::Value,
}

struct Controller {
    rig: Option<Rig>,
    identities: [String; 2],
    parts_setup: SetupFactory,
    store_root: PathBuf,
    probe: Option<EmissionProbe>,
    current: Option<Current>,
    last: Option<AcquisitionView>,
    totals: Totals,
    done_totals: Totals,
    laser: LaserView,
    last_laser_poll: Option<Instant>,
    service: &'static str,
    rig_name: String,
    status_tx: watch::Sender<Arc<Status>>,
    snapshot_tx: watch::Sender<Option<Arc<SnapshotView>>>,
    snapshot_seen: Option<(usize, u64)>,
    history: History,
    last_status: Option<Instant>,
    reopen_camera: Option<ReopenCamera>,
    /// Why the camera is lost (its link went down in a run), until it is reopened.
    camera_lost: Option<String>,
    reconnect_attempts: u64,
    last_reconnect: Option<Instant>,
    reopen_source: Option<ReopenSource>,
    /// Why the laser is lost (its link went down), until it is reopened.
    laser_lost: Option<String>,
    laser_reconnect_attempts: u64,
    last_laser_reconnect: Option<Instant>,
    stage: Option<Box<dyn Instrument>>,
    stage_identity: Option<String>,
    scan_devices: Option<ScanDevices>,
    make_scan_setup: Option<MakeScanSetup>,
    scan_laser: Option<allphotons_config::rig::LaserLimits>,
    no_scan: String,
    scan_running: Option<scans::Running>,
    scan_probe: Option<EmissionProbe>,
    scan_tx: watch::Sender<Option<Arc<ScanView>>>,
    documents: DocumentHub,
}

/// Starts the controller thread; it ends after a [`Command::Shutdown`] or when every sender
/// of `commands` is gone, dropping the watch senders (so event streams end).
pub fn spawn(
    parts: Parts,
    commands: Receiver<Command>,
) -> std::io::Result<(Published, std::thread::JoinHandle<()>)> {
    let identities = [parts.rig.source.describe(), parts.rig.camera.describe()];
    let laser = LaserView {
        emitting: None,
        reported_by: "laser status",
        interlock: None,
        link: "ok",
    };
    let mut c = Controller {
        rig: Some(parts.rig),
        identities,
        parts_setup: parts.setup,
        store_root: parts.store_root,
        probe: parts.emission_probe,
        current: None,
        last: None,
        totals: Totals::default(),
        done_totals: Totals::default(),
        laser,
        last_laser_poll: None,
        service: "running",
        rig_name: parts.rig_name,
        status_tx: watch::Sender::new(Arc::new(placeholder_status())),
        snapshot_tx: watch::Sender::new(None),
        snapshot_seen: None,
        history: History::default(),
        last_status: None,
        reopen_camera: parts.reopen_camera,
        camera_lost: None,
        reconnect_attempts: 0,
        last_reconnect: None,
        reopen_source: parts.reopen_source,
        laser_lost: None,
        laser_reconnect_attempts: 0,
        last_laser_reconnect: None,
        stage_identity: parts.stage.as_ref().map(|s| s.describe()),
        stage: parts.stage,
        make_scan_setup: None,
        scan_laser: None,
        scan_devices: None,
        no_scan: parts.no_scan,
        scan_running: None,
        scan_probe: None,
        scan_tx: watch::Sender::new(None),
        documents: DocumentHub::default(),
    };
    if let Some(sp) = parts.scan {
        c.scan_devices = Some(sp.devices);
        c.make_scan_setup = Some(sp.make_setup);
        c.scan_laser = Some(sp.laser);
        c.scan_probe = sp.emission_probe;
    }
    c.poll_laser();
    c.publish();
    let published = Published {
        status: c.status_tx.subscribe(),
        snapshot: c.snapshot_tx.subscribe(),
        scan: c.scan_tx.subscribe(),
        documents: c.documents.clone(),
    };
    let thread = std::thread::Builder::new()
        .name("rig-controller".into())
        .spawn(move || {
            let span = tracing::info_span!("rig_controller");
            let _enter = span.enter();
            c.run(&commands);
        })?;
    Ok((published, thread))
}

fn placeholder_status() -> Status {
    Status {
        service: "running",
        rig: String::new(),
        laser_emitting: None,
        laser: LaserView {
            emitting: None,
            reported_by: "laser status",
            interlock: None,
            link: "ok",
        },
        devices: Vec::new(),
        acquiring: false,
        scanning: false,
        acquisition: None,
        totals: Totals::default(),
    }
}

fn view(p: &Progress, folder: Option<String>, echo: &serde_json::Value) -> AcquisitionView {
    AcquisitionView {
        run_id: p.run_id.clone(),
        folder,
        state: p.state.as_str(),
        reason: None,
        elapsed_s: p.elapsed_s,
        frames: p.frames,
        photons: p.photons,
        photons_outside_window: p.photons_outside,
        dropped_frames: p.dropped_frames,
        photons_per_s: p.photons_per_s,
        request: echo.clone(),
        live: None,
        laser_emitting_after: None,
        stopped_by: None,
    }
}

/// `off`, `EMITTING` or `unread`, for logs.
pub fn emission_word(emitting: Option<bool>) -> &'static str {
    match emitting {
        Some(false) => "off",
        Some(true) => "EMITTING",
        None => "unread",
    }
}

fn live_view(s: &Snapshot) -> LiveView {
    LiveView {
        photons: s.photons,
        mu_s_prime_per_mm: s.mu_s_prime_per_mm,
        mu_a_per_mm: s.mu_a_per_mm,
        mu_s_prime_sigma_per_mm: s.mu_s_prime_sigma_per_mm,
        mu_a_sigma_per_mm: s.mu_a_sigma_per_mm,
        misfit: s.misfit,
        updates: s.updates,
    }
}

impl Controller {
    fn run(&mut self, commands: &Receiver<Command>) {
        loop {
            match commands.recv_timeout(TICK) {
                Ok(Command::Start {
                    request,
                    echo,
                    reply,
                }) => {
                    let answer = self.start(*request, echo);
                    let _ = reply.send(answer);
                }
                Ok(Command::Abort { reply }) => {
                    let answer = self.abort();
                    let _ = reply.send(answer);
                }
                Ok(Command::StartScan { plan, reply }) => {
                    let answer = self.start_scan(plan);
                    let _ = reply.send(answer);
                }
                Ok(Command::AbortScan { reply }) => {
                    let answer = self.abort_scan();
                    let _ = reply.send(answer);
                }
                Ok(Command::Stop { reply }) => {
                    let report = self.stop_emission();
                    let _ = reply.send(report);
                }
                Ok(Command::Shutdown { deadline, reply }) => {
                    let report = self.shutdown(deadline);
                    let _ = reply.send(report);
                    return;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    // The API is gone without a shutdown: end safely all the same.
                    self.shutdown(Instant::now() + ABORT_WAIT);
                    return;
                }
            }
            self.poll();
        }
    }

    fn folder(&self, run_id: &Option<String>) -> Option<String> {
        run_id
            .as_ref()
            .map(|id| self.store_root.join(id).display().to_string())
    }

    fn start(&mut self, request: Request, echo: serde_json::Value) -> Result<Started, ApiError> {
        if self.service != "running" {
            return Err(ApiError::unavailable(
                "the service is shutting down; nothing was started",
            ));
        }
        if let Some(cur) = &self.current {
            let p = cur.acq.progress();
            return Err(ApiError::conflict(format!(
                "an acquisition is already running (run {}, {}); abort it first with \
                 POST /api/acquisitions/current/abort; nothing was changed",
                p.run_id.as_deref().unwrap_or("not yet created"),
                p.state.as_str()
            )));
        }
        if let Some(scan) = &self.scan_running {
            return Err(ApiError::conflict(format!(
                "scan {} is running; abort it first with POST /api/scans/current/abort; nothing \
                 was changed",
                scan.view().id
            )));
        }
        if let Some(why) = &self.laser_lost {
            return Err(ApiError::unavailable(format!(
                "the laser is disconnected ({why}); the service is reopening it ({} attempts so \
                 far); try again shortly; nothing was started",
                self.laser_reconnect_attempts
            )));
        }
        if let Some(why) = &self.camera_lost {
            return Err(ApiError::unavailable(format!(
                "the camera is disconnected ({why}); the service is reopening it ({} attempts \
                 so far); try again shortly; nothing was started",
                self.reconnect_attempts
            )));
        }
        let Some(rig) = self.rig.take() else {
            return Err(ApiError::unavailable(
                "the devices did not come back from an earlier fault; restart the service",
            ));
        };
        let setup = match (self.parts_setup)() {
            Ok(mut s) => {
                s.document_sink = Some(self.documents.sink());
                s
            }
            Err(e) => {
                self.rig = Some(rig);
                return Err(ApiError::internal(format!(
                    "cannot set up the acquisition: {e}"
                )));
            }
        };
        let acq = match Acquisition::start(rig, request, setup) {
            Ok(a) => a,
            Err(refused) => {
                self.rig = Some(refused.rig);
                tracing::info!(message = "Acquisition request refused.", error = %refused.error);
                return Err(ApiError::from_acquire(&refused.error));
            }
        };
        let waited = Instant::now();
        while acq.progress().run_id.is_none() && !acq.is_done() && waited.elapsed() < START_WAIT {
            std::thread::sleep(Duration::from_millis(2));
        }
        self.totals.acquisitions_started += 1;
        self.done_totals.acquisitions_started += 1;
        self.snapshot_seen = None;
        self.history = History::default();
        self.current = Some(Current { acq, echo });
        self.poll();
        self.publish();
        // It may have ended already (a pre-flight failure ends before the run exists).
        let (run_id, state, reason) = match (&self.current, &self.last) {
            (Some(cur), _) => {
                let p = cur.acq.progress();
                (p.run_id, p.state.as_str(), None)
            }
            (None, Some(last)) => (last.run_id.clone(), last.state, last.reason.clone()),
            (None, None) => (None, "failed", None),
        };
        match run_id {
            Some(run_id) => {
                tracing::info!(message = "Acquisition started.", run_id = %run_id);
                Ok(Started {
                    folder: self.store_root.join(&run_id).display().to_string(),
                    run_id,
                    state,
                })
            }
            None => Err(ApiError::unavailable(format!(
                "the acquisition did not start: {}",
                reason.unwrap_or_else(|| "pre-flight and device set-up took too long".into())
            ))),
        }
    }

    fn abort(&mut self) -> Result<AcquisitionView, ApiError> {
        let Some(cur) = &self.current else {
            return Err(ApiError::conflict(
                "no acquisition is running; nothing was changed",
            ));
        };
        cur.acq.abort();
        tracing::info!(message = "Abort requested.");
        let waited = Instant::now();
        while self.current.is_some() && waited.elapsed() < ABORT_WAIT {
            std::thread::sleep(Duration::from_millis(5));
            self.poll();
        }
        match (&self.current, &self.last) {
            (None, Some(last)) => Ok(last.clone()),
            _ => Err(ApiError::unavailable(format!(
                "the acquisition has not ended {} s after the abort; the laser watchdog switches \
                 emission off if the device thread is stuck",
                ABORT_WAIT.as_secs()
            ))),
        }
    }

    /// `POST /api/stop`: whatever emits stops, then emission off on the idle rig, read back.
    fn stop_emission(&mut self) -> StopReport {
        let mut report = StopReport {
            stopped: Vec::new(),
            acquisition: None,
            scan: None,
            laser_emitting_after: None,
            problems: Vec::new(),
        };
        tracing::info!(message = "Stop emission requested.");
        if self.current.is_some() {
            report.stopped.push("acquisition");
            match self.abort() {
                Ok(v) => report.acquisition = Some(v),
                Err(e) => report.problems.push(e.message),
            }
        }
        if self.scan_running.is_some() {
            report.stopped.push("scan");
            match self.abort_scan() {
                Ok(v) => report.scan = Some(v),
                Err(e) => report.problems.push(e.message),
            }
        }
        if let Some(laser) = self.rig.as_mut().and_then(|r| r.source.as_laser()) {
            if let Err(e) = laser.set_emission(false) {
                report
                    .problems
                    .push(format!("laser: switching emission off: {e}"));
            }
            match laser.status() {
                Ok(s) => report.laser_emitting_after = Some(s.emission),
                Err(e) => report
                    .problems
                    .push(format!("laser: reading the status: {e}")),
            }
        }
        if let Some(probe) = &self.probe {
            report.laser_emitting_after =
                Some(probe() || report.laser_emitting_after.unwrap_or(false));
        }
        if let Some(probe) = &self.scan_probe {
            report.laser_emitting_after =
                Some(probe() || report.laser_emitting_after.unwrap_or(false));
        }
        if report.laser_emitting_after == Some(true) {
            report.problems.push(
                "the laser still reports emission after switching it off; check it now".into(),
            );
        }
        self.laser.emitting = report.laser_emitting_after;
        self.publish();
        report
    }

    fn shutdown(&mut self, deadline: Instant) -> ShutdownReport {
        self.service = "shutting down";
        if let Some(cur) = &self.current {
            tracing::info!(message = "Aborting the acquisition for shutdown.");
            cur.acq
                .abort_because("the service shut down (SIGINT/SIGTERM) during the acquisition");
        }
        if let Some(scan) = &self.scan_running {
            tracing::info!(message = "Cancelling the scan for shutdown.");
            scan.cancel();
        }
        self.publish();
        while self.scan_running.as_ref().is_some_and(|s| !s.is_done()) && Instant::now() < deadline
        {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.poll_scan();
        let aborted = self.current.is_some();
        while self.current.is_some() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
            self.poll();
        }
        if let Some(cur) = &self.current {
            let p = cur.acq.progress();
            let folder = self.folder(&p.run_id);
            return ShutdownReport {
                finalized: false,
                acquisition: Some(view(&p, folder, &cur.echo)),
                laser_emitting_after: None,
            };
        }
        // A hardware stage stops where it is (a move left running outlives the service).
        if let Some(stage) = self.stage.as_mut().and_then(|s| s.as_stage()) {
            for axis in 0..stage.axes() {
                if let Err(error) = stage.stop(axis) {
                    tracing::warn!(message = "Stage stop failed at shutdown.", axis, %error);
                }
            }
        }
        // Belt and braces: emission off on the idle rig, read back.
        let laser_emitting_after = self.rig.as_mut().and_then(|rig| {
            let laser = rig.source.as_laser()?;
            if let Err(error) = laser.set_emission(false) {
                tracing::error!(message = "Laser emission off failed at shutdown.", %error);
            }
            laser.status().ok().map(|s| s.emission)
        });
        let laser_emitting_after = match &self.probe {
            Some(probe) => Some(probe() || laser_emitting_after.unwrap_or(false)),
            None => laser_emitting_after,
        };
        self.laser.emitting = laser_emitting_after;
        self.service = "stopped";
        self.publish();
        ShutdownReport {
            finalized: true,
            acquisition: if aborted { self.last.clone() } else { None },
            laser_emitting_after,
        }
    }

    /// Reopens a lost light source, at most every [`RECONNECT_EVERY`].
    fn try_reconnect_laser(&mut self) {
        if self.laser_lost.is_none() || self.rig.is_none() {
            return;
        }
        if self
            .last_laser_reconnect
            .is_some_and(|t| t.elapsed() < RECONNECT_EVERY)
        {
            return;
        }
        let Some(reopen) = self.reopen_source.as_mut() else {
            return;
        };
        self.last_laser_reconnect = Some(Instant::now());
        self.laser_reconnect_attempts += 1;
        match reopen(self.laser_reconnect_attempts) {
            Ok(source) => {
                let identity = source.describe();
                tracing::info!(
                    message = "Laser reconnected.",
                    attempts = self.laser_reconnect_attempts,
                    device = %identity
                );
                if let Some(rig) = self.rig.as_mut() {
                    rig.source = source;
                }
                self.identities[0] = identity;
                self.laser_lost = None;
                self.laser_reconnect_attempts = 0;
                self.last_laser_poll = None;
                self.poll_laser();
                self.publish();
            }
            Err(error) => {
                // One line at the first failure and then every 30 attempts, not every second.
                if self.laser_reconnect_attempts % 30 == 1 {
                    tracing::warn!(
                        message = "Laser reconnect failed; trying again every second.",
                        attempt = self.laser_reconnect_attempts,
                        %error
                    );
                }
            }
        }
    }

    /// Marks the laser lost (its link is down): the status says so, starts are refused and the
    /// controller reopens it.
    fn lose_laser(&mut self, why: String) {
        tracing::error!(
            message = "Laser link lost; the service will reopen it every second.",
            why = %why
        );
        // Let the old drivers go (their drop switches emission off and closes the shutter as
        // far as the links allow) and free their ports for the reopen: an AOTF lost on its own
        // leaves the laser's port held otherwise.
        if self.reopen_source.is_some() {
            if let Some(rig) = self.rig.as_mut() {
                rig.source = Box::new(LostSource::new(why.clone()));
            }
        }
        self.laser_lost = Some(why);
        self.laser.emitting = None;
        self.laser.interlock = None;
        self.last_laser_reconnect = None;
    }

    /// Reopens a lost camera, at most every [`RECONNECT_EVERY`].
    fn try_reconnect(&mut self) {
        if self.camera_lost.is_none() || self.rig.is_none() {
            return;
        }
        if let Some(t) = self.last_reconnect {
            if t.elapsed() < RECONNECT_EVERY {
                return;
            }
        }
        let Some(reopen) = self.reopen_camera.as_mut() else {
            return;
        };
        self.last_reconnect = Some(Instant::now());
        self.reconnect_attempts += 1;
        match reopen(self.reconnect_attempts) {
            Ok(camera) => {
                let identity = camera.describe();
                tracing::info!(
                    message = "Camera reconnected.",
                    attempts = self.reconnect_attempts,
                    device = %identity
                );
                if let Some(rig) = self.rig.as_mut() {
                    rig.camera = camera;
                }
                self.identities[1] = identity;
                self.camera_lost = None;
                self.reconnect_attempts = 0;
                self.publish();
            }
            Err(error) => tracing::warn!(
                message = "Camera reconnect failed; trying again.",
                attempt = self.reconnect_attempts,
                %error
            ),
        }
    }

    fn laser_poll_due(&self) -> bool {
        match self.last_laser_poll {
            Some(t) => t.elapsed() >= LASER_POLL,
            None => true,
        }
    }

    fn poll_laser(&mut self) {
        let Some(rig) = self.rig.as_mut() else {
            return;
        };
        self.last_laser_poll = Some(Instant::now());
        if self.laser_lost.is_some() {
            return;
        }
        let Some(laser) = rig.source.as_laser() else {
            return;
        };
        match laser.status() {
            Ok(s) => {
                self.laser.emitting = Some(s.emission);
                self.laser.interlock = Some(s.interlock.describe());
                // An AOTF on a link of its own is part of the source: losing it loses the
                // source (reopened with the laser).
                if let Some(Err(error)) = rig.source.as_aotf().map(|a| a.check_link()) {
                    if error.is_disconnect() {
                        self.lose_laser(format!("its AOTF's link went down while idle: {error}"));
                    } else {
                        tracing::warn!(message = "AOTF link check failed.", %error);
                    }
                }
            }
            Err(error) if error.is_disconnect() => {
                self.lose_laser(format!("its link went down while idle: {error}"));
            }
            Err(error) => {
                tracing::warn!(message = "Laser status read failed.", %error);
                self.laser.emitting = None;
            }
        }
    }

    /// Publishes the running scan's progress; collects it (devices back, report) when it ends.
    fn poll_scan(&mut self) {
        let Some(running) = &self.scan_running else {
            return;
        };
        let view = if running.is_done() {
            let running = self.scan_running.take().expect("checked");
            let (devices, view) = running.finish();
            self.scan_devices = devices;
            tracing::info!(
                message = "Scan ended.",
                scan_id = %view.id,
                state = view.state,
                done = view.done,
                total = view.total,
                reason = view.reason.as_deref().unwrap_or("")
            );
            view
        } else {
            running.view()
        };
        self.scan_tx.send_if_modified(|old| {
            if old.as_deref() == Some(&view) {
                false
            } else {
                *old = Some(Arc::new(view));
                true
            }
        });
    }

    fn start_scan(&mut self, plan: allphotons_config::ScanPlan) -> Result<ScanView, ApiError> {
        if self.service != "running" {
            return Err(ApiError::unavailable(
                "the service is shutting down; nothing was started",
            ));
        }
        if let Some(s) = &self.scan_running {
            return Err(ApiError::conflict(format!(
                "scan {} is already running; abort it first with POST /api/scans/current/abort; \
                 nothing was changed",
                s.view().id
            )));
        }
        if self.current.is_some() {
            return Err(ApiError::conflict(
                "an acquisition is running; a scan starts once it has ended; nothing was changed",
            ));
        }
        let (Some(make), Some(laser), Some(devices)) = (
            &self.make_scan_setup,
            &self.scan_laser,
            self.scan_devices.take(),
        ) else {
            return Err(ApiError::unavailable(format!(
                "this rig cannot scan: {}; nothing was changed",
                self.no_scan
            )));
        };
        let setup = make(plan);
        match scans::start(
            devices,
            setup,
            &self.store_root,
            laser,
            Some(self.documents.sink()),
        ) {
            Ok(running) => {
                let view = running.view();
                tracing::info!(message = "Scan started.", scan_id = %view.id, points = view.total);
                self.scan_running = Some(running);
                self.poll_scan();
                Ok(view)
            }
            Err((devices, e)) => {
                self.scan_devices = Some(devices);
                tracing::info!(message = "Scan request refused.", error = %e.message);
                Err(e)
            }
        }
    }

    fn abort_scan(&mut self) -> Result<ScanView, ApiError> {
        let Some(s) = &self.scan_running else {
            return Err(ApiError::conflict(
                "no scan is running; nothing was changed",
            ));
        };
        s.cancel();
        tracing::info!(message = "Scan abort requested.");
        let waited = Instant::now();
        while self.scan_running.is_some() && waited.elapsed() < ABORT_WAIT {
            std::thread::sleep(Duration::from_millis(5));
            self.poll_scan();
        }
        match (&self.scan_running, self.scan_tx.borrow().as_deref()) {
            (None, Some(v)) => Ok(v.clone()),
            _ => Err(ApiError::unavailable(format!(
                "the scan has not ended {} s after the abort",
                ABORT_WAIT.as_secs()
            ))),
        }
    }

    /// Looks at the running acquisition (collecting it when it has ended) and publishes.
    fn poll(&mut self) {
        self.poll_scan();
        if let Some(cur) = &self.current {
            let p = cur.acq.progress();
            let snap = cur.acq.snapshot();
            if cur.acq.is_done() {
                let cur = self.current.take().expect("checked");
                self.collect(cur);
            } else {
                let mut v = view(&p, self.folder(&p.run_id), &cur.echo);
                v.live = snap.as_ref().map(live_view);
                self.totals.frames = self.done_totals.frames + p.frames;
                self.totals.photons = self.done_totals.photons + p.photons;
                self.totals.dropped_frames = self.done_totals.dropped_frames + p.dropped_frames;
                if let Some(s) = &snap {
                    self.totals.recon_updates = self.done_totals.recon_updates + s.updates as u64;
                    self.offer_snapshot(p.run_id.clone(), s);
                }
                self.last = Some(v);
            }
        } else {
            if self.laser_poll_due() {
                self.poll_laser();
            }
            self.try_reconnect();
            self.try_reconnect_laser();
        }
        let due = match self.last_status {
            Some(t) => t.elapsed() >= STATUS_EVERY,
            None => true,
        };
        if due {
            self.publish();
        }
    }

    fn offer_snapshot(&mut self, run_id: Option<String>, s: &Snapshot) {
        let key = (s.updates, s.photons);
        if self.snapshot_seen == Some(key) {
            return;
        }
        self.snapshot_seen = Some(key);
        self.history.push(s);
        self.totals.snapshots_published += 1;
        self.totals.recon_latency_s = Some(s.latency_ms / 1e3);
        self.totals.recon_latency_sum_s += s.latency_ms / 1e3;
        self.done_totals.snapshots_published = self.totals.snapshots_published;
        self.done_totals.recon_latency_s = self.totals.recon_latency_s;
        self.done_totals.recon_latency_sum_s = self.totals.recon_latency_sum_s;
        self.snapshot_tx
            .send_replace(Some(Arc::new(SnapshotView::new(
                run_id,
                s,
                self.history.clone(),
            ))));
    }

    fn collect(&mut self, cur: Current) {
        let echo = cur.echo;
        let waited = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| cur.acq.wait()));
        let o = match waited {
            Ok(o) => o,
            Err(panic) => {
                // The engine's guard switched emission off while unwinding; the devices went
                // down with the thread, so the service refuses further acquisitions.
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".to_owned());
                tracing::error!(
                    message = "The acquisition thread panicked; the devices are lost until restart.",
                    error = %what
                );
                let mut v = self.last.clone().unwrap_or(AcquisitionView {
                    run_id: None,
                    folder: None,
                    state: State::Failed.as_str(),
                    reason: None,
                    elapsed_s: 0.0,
                    frames: 0,
                    photons: 0,
                    photons_outside_window: 0,
                    dropped_frames: 0,
                    photons_per_s: 0.0,
                    request: echo,
                    live: None,
                    laser_emitting_after: None,
                    stopped_by: None,
                });
                v.state = State::Failed.as_str();
                v.reason = Some(format!("the acquisition thread panicked: {what}"));
                self.done_totals.acquisitions_failed += 1;
                self.totals = self.done_totals.clone();
                self.last = Some(v);
                return;
            }
        };
        let run_id = o
            .manifest
            .as_ref()
            .map(|m| m.run_id.clone())
            .or(o.progress.run_id.clone());
        let mut v = view(&o.progress, self.folder(&run_id), &echo);
        v.run_id = run_id.clone();
        v.state = o.state.as_str();
        v.reason.clone_from(&o.reason);
        v.laser_emitting_after = match &self.probe {
            Some(probe) => Some(probe() || o.laser_emitting_after.unwrap_or(false)),
            None => o.laser_emitting_after,
        };
        v.live = o.snapshot.as_ref().map(live_view);
        v.stopped_by = o.stopped_by.map(|b| b.as_str());
        if let Some(s) = &o.snapshot {
            self.offer_snapshot(run_id.clone(), s);
        }
        let d = &mut self.done_totals;
        d.frames += o.progress.frames;
        d.photons += o.progress.photons;
        d.dropped_frames += o.progress.dropped_frames;
        d.recon_updates += o.live.steps;
        match o.state {
            State::Finished => d.acquisitions_finished += 1,
            State::Aborted => d.acquisitions_aborted += 1,
            _ => d.acquisitions_failed += 1,
        }
        self.totals = self.done_totals.clone();
        tracing::info!(
            message = "Acquisition ended.",
            run_id = run_id.as_deref().unwrap_or("-"),
            state = o.state.as_str(),
            photons = o.progress.photons,
            frames = o.progress.frames,
            dropped_frames = o.progress.dropped_frames,
            laser_after = emission_word(v.laser_emitting_after),
            reason = o.reason.as_deref().unwrap_or("")
        );
        let interrupted = o.state == State::Interrupted
            || o.manifest.as_ref().map(|m| m.state) == Some(RunState::Interrupted);
        let run = run_id.as_deref().unwrap_or("-");
        // The devices are back before a lost one is marked (marking lets its drivers go).
        self.rig = Some(o.rig);
        match (interrupted, o.lost_device) {
            (true, Some("laser" | "aotf")) => {
                self.lose_laser(format!("its link was lost in run {run}"));
            }
            (true, _) => {
                tracing::warn!(
                    message =
                        "Camera link lost; the run keeps its data and the camera will be reopened.",
                    run_id = run
                );
                self.camera_lost = Some(format!("its link was lost in run {run}"));
                self.last_reconnect = None;
            }
            (false, _) => {}
        }
        if self.laser_lost.is_none() {
            self.laser.emitting = v.laser_emitting_after;
        }
        self.last = Some(v);
        self.last_laser_poll = None;
        self.publish();
    }

    fn publish(&mut self) {
        self.last_status = Some(Instant::now());
        let running = self.current.as_ref().map(|c| c.acq.progress().state);
        let acquiring = running.is_some();
        let (emitting, reported_by) = match (&self.probe, running) {
            (Some(probe), _) => (Some(probe()), "simulated optics"),
            (None, Some(state)) => (Some(state == State::Acquiring), "acquisition engine"),
            (None, None) => (self.laser.emitting, "laser status"),
        };
        // While a scan runs its own source is the one that can emit: report it (or'ed with
        // the acquisition source, which is idle then: acquisitions are refused during scans).
        let (emitting, reported_by) = match (&self.scan_running, &self.scan_probe) {
            (Some(_), Some(probe)) => (
                Some(probe() || emitting.unwrap_or(false)),
                "scan source (simulated optics)",
            ),
            _ => (emitting, reported_by),
        };
        let (source_state, camera_state) = match (self.service, running) {
            ("stopped", _) => ("off", "off"),
            (_, Some(State::Acquiring)) => ("emitting", "streaming"),
            (_, Some(_)) => ("busy", "busy"),
            (_, None) if self.rig.is_none() => ("lost", "lost"),
            (_, None) if self.laser_lost.is_some() => (
                "lost",
                if self.camera_lost.is_some() {
                    "reconnecting"
                } else {
                    "ready"
                },
            ),
            (_, None) if self.camera_lost.is_some() => ("ready", "reconnecting"),
            (_, None) => ("ready", "ready"),
        };
        let laser = LaserView {
            emitting,
            reported_by,
            interlock: self.laser.interlock.clone(),
            link: if self.laser_lost.is_some() {
                "lost"
            } else {
                "ok"
            },
        };
        let status = Status {
            service: self.service,
            rig: self.rig_name.clone(),
            laser_emitting: emitting,
            laser,
            devices: [
                Some(DeviceView {
                    role: "source",
                    identity: self.identities[0].clone(),
                    state: source_state,
                }),
                Some(DeviceView {
                    role: "camera",
                    identity: self.identities[1].clone(),
                    state: camera_state,
                }),
                self.stage_identity.clone().map(|identity| DeviceView {
                    role: "stage",
                    identity,
                    state: if self.service == "stopped" {
                        "off"
                    } else {
                        "ready"
                    },
                }),
            ]
            .into_iter()
            .flatten()
            .collect(),
            acquiring,
            scanning: self.scan_running.is_some(),
            acquisition: self.last.clone(),
            totals: self.totals.clone(),
        };
        self.status_tx.send_if_modified(|old| {
            if **old == status {
                false
            } else {
                *old = Arc::new(status);
                true
            }
        });
    }
}
