//! The acquisition engine: a timed acquisition on the rig's devices, written to the run store
//! as it arrives, with a live reconstruction beside it (issue 6, items 2-4).
//!
//! States: `idle -> preparing -> acquiring -> finishing -> finished | aborted | failed`
//! ([`State`]). [`Acquisition::start`] checks the request (refused without touching anything)
//! and starts the device session on its own thread, which
//! 1. *prepares*: reads the interlock (must be OK) and the laser status, switches emission off,
//!    sets power, arms the laser watchdog, tunes the AOTF, configures the camera, creates the run
//!    and starts the camera;
//! 2. *acquires*: switches emission on through an [`EmissionGuard`] and starts the [`ingest`]
//!    thread, which reads the camera and sums its frames, until the duration or the photon
//!    target is reached, an abort is asked for ([`Acquisition::abort`], a cancellation flag the
//!    session checks every 10 ms) or a device or the run writer fails;
//! 3. *finishes*: switches emission (and the AOTF's RF) off **first**, stops the camera, appends
//!    the last histogram increment, and finishes the run as `finished`, `aborted`, `failed`, or
//!    `interrupted` when the camera's link was lost (the data up to the fault are kept).
//!
//! Laser safety (docs/design.md 6): emission is switched on only inside step 2, and the guard
//! switches it off when the loop ends for any reason, including an unwinding panic or an early
//! return (its `Drop`). The laser's own watchdog (armed in step 1 and fed by status reads every
//! [`STATUS_EVERY`]) covers a killed process.
//!
//! Data paths, each with its own policy:
//! - run writer: lossless. Frames are summed into a dense (rows, columns, bins) increment that
//!   is appended every [`Setup::increment_interval`] as a histogram record (sparse when that is
//!   smaller). If the writer's queue is full the run fails loudly ([`allphotons_runstore`]).
//! - dropped frames: gaps in the frame counter become `FrameGap` records, summed in the
//!   manifest's `dropped_frames`.
//! - photon mode ([`Request::photon_mode`]): every detection of the increment's frames
//!   (frame, pixel, TDC code, the frame's marker flags; one photon per pixel and frame at most)
//!   is appended as a `Photons` record right after its histogram record, through the same
//!   lossless writer, so a crash or `runs recover` treats both alike. An increment is taken
//!   early when its photons reach `limits::MAX_BATCH_DETECTIONS`, and the acquisition ends
//!   (`detection_cap`) at [`Setup::max_detections`].
//! - live reconstruction: the cumulative histogram goes to [`live`]'s newest-only mailbox after
//!   every increment; the worker thread never blocks the device session.
//!
//! TDC codes to time bins: pixel value `k` (0 = no photon) is the reverse start-stop code, so
//! the photon's bin in the run's histogram is `zero_code - k` ([`TimeWindow`]); codes of photons
//! before bin 0 or after the last bin are counted as outside the window.

mod accumulate;
pub mod cpu;
pub mod documents;
mod error;
mod ingest;
pub mod live;
pub mod sim;
pub mod until;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::{Mode, RowMask, SIZE};
use allphotons_drivers::device::{Instrument, Interlock};
use allphotons_drivers::Error as DeviceError;
use serde::Serialize;

use accumulate::Accumulator;
pub use error::AcquireError;
use live::{Cumulative, Latest, LiveCounters, LiveSetup, Mailbox, Snapshot};
use until::StoppedBy;

use allphotons_runstore::documents::DocumentSink;
use allphotons_runstore::{Manifest, Record, RunSpec, RunState, RunStore, WriterSettings};
use documents::AcquisitionDocuments;

/// How often the laser status is read during acquisition (also feeds its watchdog).
pub const STATUS_EVERY: Duration = Duration::from_millis(250);
/// The laser watchdog armed for the acquisition.
pub const WATCHDOG: Duration = Duration::from_secs(2);
/// Frames asked for per camera read: 64 KiB of pixels, so a batch is still in the ingest core's
/// cache when it is summed (256-frame batches ran 25-40 % slower in `bench ingest`).
const BATCH: usize = 32;
/// Wait per camera read.
const READ_TIMEOUT: Duration = Duration::from_millis(100);
/// Longest wait of the session for the reader's next batch (bounds how late an abort, the
/// laser status read or an increment can be).
const RECV_WAIT: Duration = Duration::from_millis(10);
/// Consecutive read timeouts (while the camera should be streaming) before the run fails.
const MAX_TIMEOUTS: u32 = 20;

/// Where an acquisition stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    /// Not started.
    Idle,
    /// Pre-flight and device set-up; emission off.
    Preparing,
    /// Emission on, frames arriving.
    Acquiring,
    /// Emission off, writing the last records.
    Finishing,
    /// Ended as planned.
    Finished,
    /// Stopped on request.
    Aborted,
    /// Stopped by a fault.
    Failed,
    /// Stopped because a device's link was lost (the run keeps the data up to the fault; the
    /// manifest says `interrupted` too).
    Interrupted,
}

impl State {
    /// The lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            State::Idle => "idle",
            State::Preparing => "preparing",
            State::Acquiring => "acquiring",
            State::Finishing => "finishing",
            State::Finished => "finished",
            State::Aborted => "aborted",
            State::Failed => "failed",
            State::Interrupted => "interrupted",
        }
    }
}

/// A timed acquisition.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// Longest acquisition time (emission on).
    pub duration: Duration,
    /// Stop early once this many photons are in the window.
    pub photon_target: Option<u64>,
    /// Stop early once the live estimate is this precise ([`until`]; needs the live
    /// reconstruction).
    pub until: Option<until::Precision>,
    /// AOTF wavelength, nm.
    pub wavelength_nm: f64,
    /// Laser power setpoint, percent.
    pub power_percent: f64,
    /// Camera frame period.
    pub exposure: Duration,
    /// TCSPC (timing) or photon counting.
    pub mode: Mode,
    /// Photon mode: keep every detection (frame, pixel, TDC code, the frame's marker flags)
    /// in the run beside the histogram (timing mode only; at most [`Setup::max_detections`]).
    pub photon_mode: bool,
}

/// The rig's devices for one acquisition: the source has the laser (and the AOTF), the camera
/// the SPAD camera.
#[derive(Debug)]
pub struct Rig {
    /// Laser with AOTF (one instrument, as the SuperK with its SELECT).
    pub source: Box<dyn Instrument>,
    /// The SPAD camera.
    pub camera: Box<dyn Instrument>,
}

/// Maps TDC codes to the run histogram's time bins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimeWindow {
    /// The code of a photon at the leading edge of bin 0.
    pub zero_code: u16,
    /// Bins kept.
    pub bins: usize,
}

/// Everything about the acquisition that is not the request.
#[derive(Debug)]
pub struct Setup {
    /// Where the run goes.
    pub store: RunStore,
    /// Writer flush interval and queue.
    pub writer: WriterSettings,
    /// What the manifest records (the request is added to its parameters).
    pub spec: RunSpec,
    /// TDC codes to bins.
    pub window: TimeWindow,
    /// How often a histogram increment is appended (and posted to the live worker).
    pub increment_interval: Duration,
    /// Allowed power, percent (upper bound).
    pub max_power_percent: f64,
    /// Allowed wavelengths, nm.
    pub wavelength_nm: [f64; 2],
    /// The live reconstruction, if wanted (timing mode only).
    pub live: Option<LiveSetup>,
    /// Receives each event-model document the run writes to `documents.jsonl` (the service's
    /// `/api/documents`); the file is written either way.
    pub document_sink: Option<DocumentSink>,
    /// Photon mode: the acquisition ends (`stopped_by` `detection_cap`) once the run holds
    /// this many detections (normally [`allphotons_config::limits::MAX_RUN_DETECTIONS`]); it
    /// may exceed it by one camera read (at most 32 frames of 1024 pixels).
    pub max_detections: u64,
}

/// What the engine reports while running.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    /// The state.
    pub state: State,
    /// The run id, once created.
    pub run_id: Option<String>,
    /// Seconds since emission went on.
    pub elapsed_s: f64,
    /// Frames received.
    pub frames: u64,
    /// Photons in the window.
    pub photons: u64,
    /// Photons outside the window.
    pub photons_outside: u64,
    /// Frames lost (frame counter gaps).
    pub dropped_frames: u64,
    /// Photons per second so far.
    pub photons_per_s: f64,
}

/// How an acquisition ended.
#[derive(Debug)]
pub struct Outcome {
    /// Finished, aborted or failed.
    pub state: State,
    /// Why it was aborted or failed.
    pub reason: Option<String>,
    /// The run's final manifest (absent when the pre-flight failed before the run existed).
    pub manifest: Option<Manifest>,
    /// The run folder.
    pub folder: Option<std::path::PathBuf>,
    /// Final counters.
    pub progress: Progress,
    /// The last live estimate.
    pub snapshot: Option<Snapshot>,
    /// Live worker counters.
    pub live: LiveCounters,
    /// Live histograms replaced before the worker took them.
    pub live_merged: u64,
    /// CPU time of the acquisition's threads while acquiring.
    pub cpu: cpu::ThreadCpu,
    /// Emission as the laser reported it after the end (None if it could not be read).
    pub laser_emitting_after: Option<bool>,
    /// The device whose lost link ended the run (`laser`, `aotf`, `camera`), if one did.
    pub lost_device: Option<&'static str>,
    /// What ended a finished run (time limit, photon target or precision); None otherwise.
    pub stopped_by: Option<StoppedBy>,
    /// With `until`: the photons of the live estimate that met the target and its relative
    /// interval (the run holds the photons that arrived while it was computed, too).
    pub precision_met: Option<(u64, f64)>,
    /// The devices, handed back for the next acquisition.
    pub rig: Rig,
}

/// Switches emission off when dropped; the only way the engine switches emission on.
#[derive(Debug)]
pub struct EmissionGuard<'a> {
    source: &'a mut dyn Instrument,
    on: bool,
}

impl<'a> EmissionGuard<'a> {
    /// Switches emission on (and the AOTF's RF, if the source has one).
    pub fn switch_on(source: &'a mut dyn Instrument) -> Result<Self, AcquireError> {
        let guard = Self { source, on: true };
        if let Some(aotf) = guard.source.as_aotf() {
            aotf.set_rf(true)
                .map_err(|e| AcquireError::device("aotf", "switching RF on", e))?;
        }
        let laser = guard.source.as_laser().expect("checked in pre-flight");
        laser
            .set_emission(true)
            .map_err(|e| AcquireError::device("laser", "switching emission on", e))?;
        Ok(guard)
    }

    /// The source while emitting.
    pub fn source(&mut self) -> &mut dyn Instrument {
        self.source
    }

    /// Switches emission off, then the AOTF's RF; an error is returned but the guard keeps
    /// trying on drop.
    pub fn off(&mut self) -> Result<(), AcquireError> {
        if !self.on {
            return Ok(());
        }
        let laser = self.source.as_laser().expect("checked in pre-flight");
        laser
            .set_emission(false)
            .map_err(|e| AcquireError::device("laser", "switching emission off", e))?;
        self.on = false;
        if let Some(aotf) = self.source.as_aotf() {
            if let Err(error) = aotf.set_rf(false) {
                tracing::warn!(message = "AOTF RF off failed after emission off.", %error);
            }
        }
        tracing::info!(message = "Laser emission off.");
        Ok(())
    }
}

impl Drop for EmissionGuard<'_> {
    fn drop(&mut self) {
        if self.on {
            if let Err(error) = self.off() {
                tracing::error!(message = "Laser emission off failed; the watchdog must switch it off.", %error);
            }
        }
    }
}

struct Shared {
    progress: Mutex<Progress>,
    latest: Latest,
    cancel: AtomicBool,
    /// Why the session was asked to stop (recorded in the run), when not simply on request.
    cancel_reason: Mutex<Option<String>>,
    /// The live estimate that met the `until` target: (photons, relative interval).
    precision_met: Mutex<Option<(u64, f64)>>,
}

impl Shared {
    fn update(&self, f: impl FnOnce(&mut Progress)) {
        f(&mut self.progress.lock().unwrap_or_else(|p| p.into_inner()));
    }
}

/// A request refused by [`Acquisition::start`], with the untouched devices.
#[derive(Debug)]
pub struct Refused {
    /// Why.
    pub error: AcquireError,
    /// The devices, handed back.
    pub rig: Rig,
}

/// A running acquisition.
#[derive(Debug)]
pub struct Acquisition {
    shared: Arc<SharedDebug>,
    thread: Option<JoinHandle<Outcome>>,
}

/// `Shared` with a Debug that does not print the histogram.
struct SharedDebug(Shared);

impl std::fmt::Debug for SharedDebug {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

fn check_request(r: &Request, setup: &Setup) -> Result<(), AcquireError> {
    let bad = |field, what, value, expected: String| {
        Err(AcquireError::BadRequest {
            field,
            what,
            value,
            expected,
        })
    };
    let max = setup.max_power_percent;
    if !(r.power_percent.is_finite() && r.power_percent > 0.0 && r.power_percent <= max) {
        return bad(
            "power_percent",
            "power (%)",
            r.power_percent,
            format!("must be in (0, {max}]"),
        );
    }
    let [lo, hi] = setup.wavelength_nm;
    if !(r.wavelength_nm.is_finite() && r.wavelength_nm >= lo && r.wavelength_nm <= hi) {
        return bad(
            "wavelength_nm",
            "wavelength (nm)",
            r.wavelength_nm,
            format!("must be in [{lo}, {hi}]"),
        );
    }
    let d = r.duration.as_secs_f64();
    if !(d > 0.0 && d <= 86_400.0) {
        return bad(
            "duration",
            "duration (s)",
            d,
            "must be in (0, 86400]".into(),
        );
    }
    let e = r.exposure.as_secs_f64();
    if !(e > 0.0 && e <= d) {
        return bad(
            "exposure",
            "exposure (s)",
            e,
            format!("must be in (0, {d}] (the duration)"),
        );
    }
    if r.photon_mode && r.mode != Mode::Timing {
        return bad(
            "photon_mode",
            "photon mode",
            1.0,
            "keeps TDC codes, so it needs timing (TCSPC) mode; a counting-mode pixel value is a \
             count, not a detection"
                .into(),
        );
    }
    if r.photon_mode && setup.max_detections == 0 {
        return bad(
            "photon_mode",
            "detection cap",
            0.0,
            "must be at least 1".into(),
        );
    }
    if r.photon_target == Some(0) {
        return bad(
            "photon_target",
            "photon target",
            0.0,
            "must be at least 1".into(),
        );
    }
    if let Some(u) = r.until {
        if setup.live.is_none() || r.mode != Mode::Timing {
            return bad(
                "until",
                "until precision (%)",
                100.0 * u.relative,
                "needs the live reconstruction, which runs in timing (TCSPC) mode on a rig \
                 with a scene; without it use duration_s or photon_target"
                    .into(),
            );
        }
    }
    if setup.window.bins == 0 || usize::from(setup.window.zero_code) >= 1024 {
        return bad(
            "window",
            "time window zero code",
            f64::from(setup.window.zero_code),
            "must be below 1024 with at least one bin".into(),
        );
    }
    Ok(())
}

impl Acquisition {
    /// Checks the request and starts the device session thread (and the live worker).
    ///
    /// A bad request is refused here and touches no device; the rig is then handed back.
    pub fn start(rig: Rig, request: Request, setup: Setup) -> Result<Self, Box<Refused>> {
        if let Err(error) = check_request(&request, &setup) {
            return Err(Box::new(Refused { error, rig }));
        }
        let shared = Arc::new(SharedDebug(Shared {
            progress: Mutex::new(Progress {
                state: State::Idle,
                run_id: None,
                elapsed_s: 0.0,
                frames: 0,
                photons: 0,
                photons_outside: 0,
                dropped_frames: 0,
                photons_per_s: 0.0,
            }),
            latest: Arc::new(Mutex::new(None)),
            cancel: AtomicBool::new(false),
            cancel_reason: Mutex::new(None),
            precision_met: Mutex::new(None),
        }));
        let s = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("acquisition".into())
            .spawn(move || session(rig, request, setup, &s.0))
            .expect("the OS can start a thread");
        Ok(Self {
            shared,
            thread: Some(thread),
        })
    }

    /// Asks the session to stop; emission goes off within one frame batch. The run records
    /// "aborted on request".
    pub fn abort(&self) {
        self.shared.0.cancel.store(true, Ordering::SeqCst);
    }

    /// As [`Self::abort`], with the reason the run records (e.g. "the service shut down").
    pub fn abort_because(&self, reason: impl Into<String>) {
        *self
            .shared
            .0
            .cancel_reason
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some(reason.into());
        self.abort();
    }

    /// The current counters.
    pub fn progress(&self) -> Progress {
        self.shared
            .0
            .progress
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The latest live estimate.
    pub fn snapshot(&self) -> Option<Snapshot> {
        self.shared
            .0
            .latest
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Whether the session has ended.
    pub fn is_done(&self) -> bool {
        match &self.thread {
            Some(t) => t.is_finished(),
            None => true,
        }
    }

    /// Waits for the end.
    pub fn wait(mut self) -> Outcome {
        let thread = self.thread.take().expect("waited once");
        match thread.join() {
            Ok(outcome) => outcome,
            // The guard has switched emission off while unwinding; the devices went with it.
            Err(panic) => std::panic::resume_unwind(panic),
        }
    }
}

impl Drop for Acquisition {
    fn drop(&mut self) {
        // Dropping a running acquisition aborts it and waits: emission must not outlive it.
        if let Some(thread) = self.thread.take() {
            self.shared.0.cancel.store(true, Ordering::SeqCst);
            let _ = thread.join();
        }
    }
}

/// Why the acquiring loop ended.
enum End {
    Done(until::StoppedBy),
    Aborted,
    Fault(AcquireError),
}

fn session(mut rig: Rig, request: Request, setup: Setup, shared: &Shared) -> Outcome {
    shared.update(|p| p.state = State::Preparing);
    let Setup {
        store,
        writer: writer_settings,
        mut spec,
        window,
        increment_interval,
        live,
        document_sink,
        max_detections,
        ..
    } = setup;
    let mailbox: Arc<Mailbox<Cumulative>> = Arc::new(Mailbox::default());
    let live_mode = request.mode == Mode::Timing;
    let live_thread = live.filter(|_| live_mode).map(|l| {
        let (m, latest) = (Arc::clone(&mailbox), Arc::clone(&shared.latest));
        std::thread::Builder::new()
            .name("live-recon".into())
            .spawn(move || live::run(l, &m, &latest))
            .expect("the OS can start a thread")
    });
    let mut acc = Accumulator::new(window, request.mode);
    if request.photon_mode {
        acc.keep_photons();
    }
    let mut run_writer = None;
    let mut docs: Option<AcquisitionDocuments> = None;
    let mut cpu = cpu::ThreadCpu::default();
    let result = (|| -> Result<End, AcquireError> {
        preflight(&mut rig)?;
        configure(&mut rig, &request)?;
        let devices = [
            ("source".to_owned(), rig.source.describe()),
            ("camera".to_owned(), rig.camera.describe()),
        ];
        spec.devices.extend(devices);
        let mut params = serde_json::json!({
            "duration_s": request.duration.as_secs_f64(),
            "photon_target": request.photon_target,
            "until": request.until.map(|u| u.to_string()),
            "wavelength_nm": request.wavelength_nm,
            "power_percent": request.power_percent,
            "exposure_s": request.exposure.as_secs_f64(),
            "mode": match request.mode { Mode::Timing => "tcspc", _ => "counting" },
            "time_window": {"zero_code": window.zero_code, "bins": acc.window.bins},
            "photon_mode": request.photon_mode,
        });
        // The provenance names the request that started the run (the command line alone
        // does not, for a run started through the API); a setup's own provenance (its inputs)
        // gets the request too.
        let provenance = spec
            .provenance
            .get_or_insert_with(|| allphotons_files::provenance::Provenance::capture().to_json());
        if provenance
            .get("request")
            .is_none_or(serde_json::Value::is_null)
        {
            provenance["request"] = params.clone();
        }
        if let (Some(obj), serde_json::Value::Object(extra)) =
            (params.as_object_mut(), spec.parameters.take())
        {
            obj.extend(extra);
        }
        spec.parameters = params;
        let writer = run_writer.insert(store.create(spec.clone(), writer_settings)?);
        let run_id = writer.run_id().to_owned();
        docs = AcquisitionDocuments::open(
            &store.root().join(&run_id),
            &run_id,
            "acquire",
            &spec,
            [SIZE, SIZE, acc.window.bins],
            live_thread.is_some(),
            document_sink,
            writer_settings.flush_interval,
        );
        shared.update(|p| p.run_id = Some(run_id.clone()));
        tracing::info!(message = "Run created.", run_id = %run_id);
        let camera = rig.camera.as_spad_camera().expect("checked in pre-flight");
        camera
            .start()
            .map_err(|e| AcquireError::device("camera", "starting the stream", e))?;
        let rows = camera.format().rows;
        let (end, loop_cpu) = acquire_loop(
            &mut *rig.source,
            &mut *rig.camera,
            &request,
            rows,
            &mut acc,
            writer,
            &mailbox,
            &mut docs,
            increment_interval,
            max_detections,
            shared,
        );
        cpu = loop_cpu;
        Ok(end)
    })();
    // The guard inside the loop has already switched emission off; belt and braces here.
    let laser_emitting_after = safe_off(&mut rig);
    shared.update(|p| p.state = State::Finishing);
    if let Some(camera) = rig.camera.as_spad_camera() {
        if let Err(error) = camera.stop() {
            tracing::warn!(message = "Camera stop failed.", %error);
        }
    }
    let mut lost_device = None;
    let mut stopped_by = None;
    let (mut state, mut run_state, mut reason) = match result {
        Ok(End::Done(by)) => {
            stopped_by = Some(by);
            (State::Finished, RunState::Finished, None)
        }
        Ok(End::Aborted) => (
            State::Aborted,
            RunState::Aborted,
            Some(
                shared
                    .cancel_reason
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .clone()
                    .unwrap_or_else(|| "aborted on request".to_owned()),
            ),
        ),
        Ok(End::Fault(e)) | Err(e) => {
            tracing::error!(message = "Acquisition failed.", error = %e);
            lost_device = e.lost_device();
            if e.is_disconnect() {
                (
                    State::Interrupted,
                    RunState::Interrupted,
                    Some(e.to_string()),
                )
            } else {
                (State::Failed, RunState::Failed, Some(e.to_string()))
            }
        }
    };
    let mut manifest = None;
    let mut folder = None;
    if let Some(mut writer) = run_writer {
        // Data up to the end or the fault are kept.
        if let Some((inc, photons)) = acc.take() {
            let described = docs.is_some().then(|| inc.clone());
            let appended = writer
                .append(Record::Histogram(inc))
                .and_then(|()| match photons {
                    Some(p) => writer.append(Record::Photons(p)),
                    None => Ok(()),
                });
            match appended {
                Ok(()) => {
                    if let (Some(d), Some(inc)) = (docs.as_mut(), described) {
                        d.increment(&inc);
                    }
                }
                Err(e) => {
                    state = State::Failed;
                    run_state = RunState::Failed;
                    reason = Some(e.to_string());
                }
            }
        }
        folder = Some(store.root().join(writer.run_id()));
        writer.set_laser_emitting_after(laser_emitting_after);
        writer.set_stopped_by(stopped_by.map(|b| b.as_str().to_owned()));
        match writer.finish(run_state, reason.clone()) {
            Ok(m) => {
                if m.state == RunState::Failed && state != State::Failed {
                    state = State::Failed;
                    reason.clone_from(&m.reason);
                }
                manifest = Some(m);
            }
            Err(e) => {
                state = State::Failed;
                reason = Some(e.to_string());
            }
        }
    }
    mailbox.post_merging(
        Cumulative {
            histogram: Arc::new(acc.cumulative.clone()),
            photons: acc.photons,
            posted: Instant::now(),
            oldest_frame: acc.oldest_unposted.take(),
            newest_frame: acc.newest_frame,
        },
        Cumulative::merge,
    );
    mailbox.close();
    let live_counters = live_thread
        .map(|t| t.join().unwrap_or_default())
        .unwrap_or_default();
    if let Some(mut d) = docs {
        if let Some(s) = shared
            .latest
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
        {
            d.live(s);
        }
        let run_state = manifest.as_ref().map_or(
            match state {
                State::Finished => RunState::Finished,
                State::Aborted => RunState::Aborted,
                _ => RunState::Failed,
            },
            |m| m.state,
        );
        d.stop(run_state, reason.as_deref());
    }
    shared.update(|p| p.state = state);
    let progress = shared
        .progress
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    let snapshot = shared
        .latest
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    Outcome {
        state,
        reason,
        manifest,
        folder,
        progress,
        snapshot,
        cpu: cpu::ThreadCpu {
            live_s: live_counters.cpu_s,
            ..cpu
        },
        live: live_counters,
        live_merged: mailbox.counters().replaced,
        laser_emitting_after,
        lost_device,
        stopped_by,
        precision_met: *shared
            .precision_met
            .lock()
            .unwrap_or_else(|p| p.into_inner()),
        rig,
    }
}

/// Switches emission off whatever happened, and reads it back.
fn safe_off(rig: &mut Rig) -> Option<bool> {
    let laser = rig.source.as_laser()?;
    if let Err(error) = laser.set_emission(false) {
        tracing::error!(message = "Laser emission off failed.", %error);
    }
    match laser.status() {
        Ok(s) => Some(s.emission),
        Err(error) => {
            tracing::error!(message = "Laser status read failed after emission off.", %error);
            None
        }
    }
}

fn preflight(rig: &mut Rig) -> Result<(), AcquireError> {
    let describe = rig.source.describe();
    let Some(laser) = rig.source.as_laser() else {
        return Err(AcquireError::Missing {
            role: "source",
            describe,
            capability: "laser",
        });
    };
    let interlock = laser
        .interlock()
        .map_err(|e| AcquireError::device("laser", "reading the interlock", e))?;
    if interlock != Interlock::Ok {
        return Err(AcquireError::Interlock {
            state: format!("{interlock:?}"),
        });
    }
    let status = laser
        .status()
        .map_err(|e| AcquireError::device("laser", "reading the status", e))?;
    if status.error {
        return Err(AcquireError::device(
            "laser",
            "pre-flight",
            DeviceError::Rejected {
                reason: format!("the laser reports an error (status 0x{:X})", status.raw),
            },
        ));
    }
    let describe = rig.camera.describe();
    if rig.camera.as_spad_camera().is_none() {
        return Err(AcquireError::Missing {
            role: "camera",
            describe,
            capability: "SPAD camera",
        });
    }
    Ok(())
}

fn configure(rig: &mut Rig, r: &Request) -> Result<(), AcquireError> {
    let laser = rig.source.as_laser().expect("checked in pre-flight");
    let dev = |action| move |e| AcquireError::device("laser", action, e);
    laser
        .set_emission(false)
        .map_err(dev("switching emission off"))?;
    laser
        .set_watchdog(WATCHDOG)
        .map_err(dev("arming the watchdog"))?;
    laser
        .set_power(r.power_percent)
        .map_err(dev("setting the power"))?;
    if let Some(aotf) = rig.source.as_aotf() {
        let dev = |action| move |e| AcquireError::device("aotf", action, e);
        aotf.set_wavelength(0, r.wavelength_nm)
            .map_err(dev("setting the wavelength"))?;
        aotf.set_amplitude(0, 100.0)
            .map_err(dev("setting the amplitude"))?;
    }
    let camera = rig.camera.as_spad_camera().expect("checked in pre-flight");
    let dev = |action| move |e| AcquireError::device("camera", action, e);
    camera.stop().map_err(dev("stopping a previous stream"))?;
    camera.set_mode(r.mode).map_err(dev("setting the mode"))?;
    camera
        .set_exposure(r.exposure)
        .map_err(dev("setting the exposure"))?;
    Ok(())
}

fn acquire_loop(
    source: &mut dyn Instrument,
    camera: &mut dyn Instrument,
    request: &Request,
    rows: RowMask,
    acc: &mut Accumulator,
    writer: &mut allphotons_runstore::RunWriter,
    mailbox: &Mailbox<Cumulative>,
    docs: &mut Option<AcquisitionDocuments>,
    increment_interval: Duration,
    max_detections: u64,
    shared: &Shared,
) -> (End, cpu::ThreadCpu) {
    let camera = camera.as_spad_camera().expect("checked in pre-flight");
    let mut guard = match EmissionGuard::switch_on(source) {
        Ok(g) => g,
        Err(e) => return (End::Fault(e), cpu::ThreadCpu::default()),
    };
    let cpu_start = cpu::thread_cpu_s();
    let started = Instant::now();
    if let Some(d) = docs.as_mut() {
        d.emission_on();
    }
    shared.update(|p| p.state = State::Acquiring);
    tracing::info!(
        message = "Acquiring.",
        wavelength_nm = request.wavelength_nm,
        power_percent = request.power_percent
    );
    let plan = ingest::Plan {
        mode: request.mode,
        rows,
        batch: BATCH,
        read_timeout: READ_TIMEOUT,
        max_timeouts: MAX_TIMEOUTS,
        increment_interval,
        photon_target: request.photon_target,
        max_detections: request.photon_mode.then_some(max_detections),
    };
    let cap_reached = |c: &ingest::Counters| {
        request.photon_mode && c.detections.load(Ordering::SeqCst) >= max_detections
    };
    let target_reached = |c: &ingest::Counters| {
        request
            .photon_target
            .is_some_and(|t| c.photons.load(Ordering::SeqCst) >= t)
    };
    // The estimate that met the `until` target: (photons it used, its relative interval).
    let precise_enough = || -> Option<(u64, f64)> {
        let u = request.until?;
        let latest = shared.latest.lock().unwrap_or_else(|p| p.into_inner());
        let s = latest.as_ref()?;
        let r = u.relative_of(s)?;
        (r <= u.relative).then_some((s.photons, r))
    };
    let (end, ingest_cpu, counters) = std::thread::scope(|scope| {
        let ingest = ingest::Ingest::start(scope, camera, acc, plan);
        let counters = Arc::clone(&ingest.counters);
        let mut last_status = started;
        let end = loop {
            if shared.cancel.load(Ordering::SeqCst) {
                break End::Aborted;
            }
            if target_reached(&counters) {
                break End::Done(StoppedBy::PhotonTarget);
            }
            if cap_reached(&counters) {
                tracing::warn!(
                    message = "Photon mode detection cap reached; the acquisition ends.",
                    max_detections
                );
                break End::Done(StoppedBy::DetectionCap);
            }
            if let Some((photons, relative)) = precise_enough() {
                tracing::info!(
                    message = "Precision reached.",
                    until = %request.until.expect("checked by precise_enough"),
                    photons,
                    relative
                );
                *shared
                    .precision_met
                    .lock()
                    .unwrap_or_else(|p| p.into_inner()) = Some((photons, relative));
                break End::Done(StoppedBy::Precision);
            }
            if started.elapsed() >= request.duration {
                break End::Done(StoppedBy::TimeLimit);
            }
            match ingest.next(RECV_WAIT) {
                Some(ingest::Message::Failed(_)) if target_reached(&counters) => {
                    break End::Done(StoppedBy::PhotonTarget)
                }
                Some(ingest::Message::Failed(_)) if cap_reached(&counters) => {
                    break End::Done(StoppedBy::DetectionCap)
                }
                Some(ingest::Message::Failed(DeviceError::EndOfData { what })) => {
                    tracing::info!(message = "The camera's data ended.", what = %what);
                    break End::Done(StoppedBy::EndOfData);
                }
                Some(ingest::Message::Failed(e)) => {
                    break End::Fault(AcquireError::device("camera", "reading frames", e))
                }
                Some(m) => {
                    if let Err(e) = deliver(m, writer, mailbox, docs, shared) {
                        break End::Fault(e.into());
                    }
                }
                None => {}
            }
            if last_status.elapsed() >= STATUS_EVERY {
                last_status = Instant::now();
                let laser = guard.source().as_laser().expect("checked in pre-flight");
                match laser.status() {
                    Ok(s) if !s.emission => {
                        break End::Fault(AcquireError::device(
                            "laser",
                            "acquiring",
                            DeviceError::Rejected {
                                reason: format!(
                                    "emission went off by itself (interlock {:?})",
                                    s.interlock
                                ),
                            },
                        ))
                    }
                    Ok(_) => {}
                    Err(e) => {
                        break End::Fault(AcquireError::device("laser", "reading the status", e))
                    }
                }
                // An AOTF on a link of its own (an LMM5 on USB HID) can be lost on its own.
                if let Some(aotf) = guard.source().as_aotf() {
                    if let Err(e) = aotf.check_link() {
                        break End::Fault(AcquireError::device("aotf", "checking its link", e));
                    }
                }
            }
            publish_progress(shared, &counters, started);
        };
        // Emission off first, before anything else can fail or wait.
        let end = match guard.off() {
            Err(e) => End::Fault(e),
            Ok(()) => end,
        };
        // What the camera had already delivered is data: it reaches the run.
        let (left, ingest_cpu) = ingest.stop();
        let mut end = end;
        for m in left {
            if let ingest::Message::Failed(e) = m {
                tracing::warn!(message = "Camera error after the end.", error = %e);
            } else if let Err(e) = deliver(m, writer, mailbox, docs, shared) {
                if matches!(end, End::Done(_) | End::Aborted) {
                    end = End::Fault(e.into());
                }
            }
        }
        (end, ingest_cpu, counters)
    });
    publish_progress(shared, &counters, started);
    let cpu = cpu::ThreadCpu {
        session_s: cpu::since(cpu_start),
        ingest_s: ingest_cpu,
        live_s: None,
    };
    (end, cpu)
}

/// Hands an ingest message to the run (and the live worker), and describes what reached the
/// run in its documents (with the newest live estimate, when it is new).
fn deliver(
    m: ingest::Message,
    writer: &mut allphotons_runstore::RunWriter,
    mailbox: &Mailbox<Cumulative>,
    docs: &mut Option<AcquisitionDocuments>,
    shared: &Shared,
) -> Result<(), allphotons_runstore::RunStoreError> {
    match m {
        ingest::Message::Gap(gap) => {
            tracing::warn!(
                message = "Frames dropped.",
                missing = gap.missing,
                after_frame = gap.after_frame
            );
            let missing = gap.missing;
            writer.append(Record::FrameGap(gap))?;
            if let Some(d) = docs.as_mut() {
                d.gap(missing);
            }
            Ok(())
        }
        ingest::Message::Increment(inc, photons, cumulative) => {
            let Some(d) = docs.as_mut() else {
                writer.append(Record::Histogram(inc))?;
                if let Some(p) = photons {
                    writer.append(Record::Photons(p))?;
                }
                mailbox.post_merging(cumulative, Cumulative::merge);
                return Ok(());
            };
            // The record goes to the writer; the event describes it once it was accepted.
            let described = inc.clone();
            writer.append(Record::Histogram(inc))?;
            if let Some(p) = photons {
                writer.append(Record::Photons(p))?;
            }
            mailbox.post_merging(cumulative, Cumulative::merge);
            d.increment(&described);
            if let Some(s) = shared
                .latest
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .as_ref()
            {
                d.live(s);
            }
            Ok(())
        }
        ingest::Message::Failed(_) => Ok(()),
    }
}

/// Copies the ingest counters into the shared progress.
fn publish_progress(shared: &Shared, c: &ingest::Counters, started: Instant) {
    let elapsed = started.elapsed().as_secs_f64();
    let photons = c.photons.load(Ordering::SeqCst);
    shared.update(|p| {
        p.elapsed_s = elapsed;
        p.frames = c.frames.load(Ordering::SeqCst);
        p.photons = photons;
        p.photons_outside = c.outside.load(Ordering::SeqCst);
        p.dropped_frames = c.dropped.load(Ordering::SeqCst);
        p.photons_per_s = photons as f64 / elapsed.max(1e-9);
    });
}

#[cfg(test)]
mod tests;
