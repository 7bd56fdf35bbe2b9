//! The simulated rig behind the `drivers` traits: a supercontinuum laser with its AOTF
//! ([`SimSource`]: `Instrument` + `Laser` + `Aotf`, like the SuperK with its SELECT on one link)
//! and the SPAD camera ([`SimCamera`]: `Instrument` + `SpadCamera`) wrapping [`SimSpad`].
//!
//! Both share one optical state ([`SimOptics`]) so that the camera sees what the source emits:
//! signal photons arrive at a rate set by the laser's emission and power and the AOTF's
//! transmission at the selected wavelength (amplitude, RF on/off); with emission off, RF off or
//! the wavelength outside the supercontinuum the camera records dark counts only.
//!
//! Test hooks, shared handles that stay with the test while the devices move to the daemon's
//! device thread:
//! - [`SimOptics`]: the laser's real emission state (what a safety test asserts on), the
//!   interlock (open it to test the pre-flight);
//! - [`CameraFaults`]: make the camera fail with `Disconnected` at a given frame, or lose frames
//!   (the frame counter then jumps, as on a real link).
//!
//! Frames are paced in real time: `next_frames` hands out the frames due since `start` at one
//! per exposure, and sleeps (at most the timeout) when none is due. When frame generation is
//! slower than the exposure, frames arrive late but none is lost.
//!
//! Pixel values follow the drivers' SPAD format: 0 = no photon, otherwise the reverse
//! start-stop TDC code, so a photon at time `t` after the pulse has code
//! `1023 - floor(t / bin_width)` (the simulated TDC has 1023 bins, codes 1..=1023).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::{Footer, FrameBatch, FrameFormat, Mode, RowMask, TDC_CODES};
use allphotons_drivers::device::{Aotf, Instrument, Interlock, Laser, LaserStatus, SpadCamera};
use allphotons_drivers::{Error, Result};

use crate::scene::{HiddenScene, TagScene};
use crate::spad::{self, SimSpad};
use crate::stage::{AxisConfig, SimStage, StageHandle};

/// The supercontinuum's spectral range, nm: the AOTF passes nothing outside it.
pub const SPECTRUM_NM: (f64, f64) = (450.0, 2000.0);

/// Source parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceConfig {
    /// Output power at 100 % setpoint, mW.
    pub max_power_mw: f64,
    /// AOTF peak transmission at full amplitude, in [0, 1].
    pub aotf_peak: f64,
    /// AOTF pass band FWHM, nm.
    pub aotf_fwhm_nm: f64,
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self {
            max_power_mw: 100.0,
            aotf_peak: 0.9,
            aotf_fwhm_nm: 4.0,
        }
    }
}

#[derive(Debug)]
struct OpticsState {
    config: SourceConfig,
    emission: bool,
    power_percent: f64,
    interlock: Interlock,
    watchdog: Duration,
    wavelength_nm: f64,
    amplitude_percent: f64,
    rf: bool,
    /// Times emission was switched on (for tests).
    emission_on_count: u64,
    /// When the watchdog was last fed, on the caller's clock (see [`SimOptics::feed_watchdog`]).
    last_fed: Duration,
    /// Times the watchdog switched emission off.
    watchdog_trips: u64,
}

/// A copy of the simulated source's state at one moment (what an emulator's status reports
/// and what a test asserts on).
#[derive(Debug, Clone, PartialEq)]
pub struct OpticsSnapshot {
    /// The laser is emitting.
    pub emission: bool,
    /// Power setpoint, percent.
    pub power_percent: f64,
    /// Interlock state.
    pub interlock: Interlock,
    /// Watchdog interval (zero = disabled).
    pub watchdog: Duration,
    /// AOTF wavelength, nm.
    pub wavelength_nm: f64,
    /// AOTF amplitude, percent.
    pub amplitude_percent: f64,
    /// AOTF RF on.
    pub rf: bool,
    /// Times emission was switched on.
    pub emission_on_count: u64,
    /// Times the watchdog switched emission off.
    pub watchdog_trips: u64,
}

/// The shared optical state of the simulated source; cloning shares it.
#[derive(Debug, Clone)]
pub struct SimOptics(Arc<Mutex<OpticsState>>);

impl SimOptics {
    /// A source that is off, interlock OK, AOTF at 700 nm, amplitude 0, RF off.
    pub fn new(config: SourceConfig) -> Self {
        Self(Arc::new(Mutex::new(OpticsState {
            config,
            emission: false,
            power_percent: 0.0,
            interlock: Interlock::Ok,
            watchdog: Duration::ZERO,
            wavelength_nm: 700.0,
            amplitude_percent: 0.0,
            rf: false,
            emission_on_count: 0,
            last_fed: Duration::ZERO,
            watchdog_trips: 0,
        })))
    }

    /// The whole state at once.
    pub fn snapshot(&self) -> OpticsSnapshot {
        let s = self.lock();
        OpticsSnapshot {
            emission: s.emission,
            power_percent: s.power_percent,
            interlock: s.interlock.clone(),
            watchdog: s.watchdog,
            wavelength_nm: s.wavelength_nm,
            amplitude_percent: s.amplitude_percent,
            rf: s.rf,
            emission_on_count: s.emission_on_count,
            watchdog_trips: s.watchdog_trips,
        }
    }

    /// Communication reached the laser at `now` (any clock that only moves forward, shared
    /// with [`SimOptics::tick`]): the watchdog starts counting again.
    pub fn feed_watchdog(&self, now: Duration) {
        self.lock().last_fed = now;
    }

    /// Time has reached `now`: an armed watchdog (interval > 0) that has not been fed for
    /// longer than its interval switches emission off, as the SuperK does (docs/protocols.md F.1).
    /// Returns whether it did so now.
    pub fn tick(&self, now: Duration) -> bool {
        let mut s = self.lock();
        let starved = !s.watchdog.is_zero() && now.saturating_sub(s.last_fed) > s.watchdog;
        if starved && s.emission {
            s.emission = false;
            s.watchdog_trips += 1;
            return true;
        }
        false
    }

    /// Switches the interlock relays off, as a write of 0 to the SuperK's interlock register
    /// does: emission stops and the interlock waits for a reset.
    pub fn interlock_relays_off(&self) {
        self.set_interlock(Interlock::NeedsReset);
    }

    fn lock(&self) -> MutexGuard<'_, OpticsState> {
        // A panicked holder leaves plain numbers behind; they are still the state.
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether the laser is emitting now.
    pub fn emission(&self) -> bool {
        self.lock().emission
    }

    /// How many times emission has been switched on.
    pub fn emission_on_count(&self) -> u64 {
        self.lock().emission_on_count
    }

    /// Sets the interlock (an open interlock also stops emission, as on the laser).
    pub fn set_interlock(&self, interlock: Interlock) {
        let mut s = self.lock();
        if interlock != Interlock::Ok {
            s.emission = false;
        }
        s.interlock = interlock;
    }

    /// The power setpoint, percent.
    pub fn power_percent(&self) -> f64 {
        self.lock().power_percent
    }

    /// The laser and AOTF as the camera model sees them, and the selected wavelength.
    fn optics(&self) -> (spad::Laser, spad::Aotf, f64) {
        let s = self.lock();
        let in_spectrum = s.wavelength_nm >= SPECTRUM_NM.0 && s.wavelength_nm <= SPECTRUM_NM.1;
        let laser = spad::Laser {
            emission: s.emission,
            power_mw: s.config.max_power_mw * s.power_percent / 100.0,
        };
        let peak = if s.rf && in_spectrum {
            s.config.aotf_peak * s.amplitude_percent / 100.0
        } else {
            0.0
        };
        let aotf = spad::Aotf {
            wavelength_nm: s.wavelength_nm,
            peak,
            fwhm_nm: s.config.aotf_fwhm_nm,
        };
        (laser, aotf, s.wavelength_nm)
    }
}

/// The simulated laser and AOTF as one instrument.
#[derive(Debug)]
pub struct SimSource {
    optics: SimOptics,
}

impl SimSource {
    /// The source over `optics` (keep a clone to watch it).
    pub fn new(optics: SimOptics) -> Self {
        Self { optics }
    }
}

impl Instrument for SimSource {
    fn describe(&self) -> String {
        "simulated supercontinuum laser with AOTF".into()
    }
    fn as_laser(&mut self) -> Option<&mut dyn Laser> {
        Some(self)
    }
    fn as_aotf(&mut self) -> Option<&mut dyn Aotf> {
        Some(self)
    }
}

fn check_range(what: &str, v: f64, min: f64, max: f64) -> Result<()> {
    if v.is_finite() && v >= min && v <= max {
        Ok(())
    } else {
        Err(Error::out_of_range(what, v, min, max))
    }
}

impl Laser for SimSource {
    fn set_emission(&mut self, on: bool) -> Result<()> {
        let mut s = self.optics.lock();
        if on {
            if s.interlock != Interlock::Ok {
                return Err(Error::Interlock {
                    state: format!("{:?}", s.interlock),
                });
            }
            s.emission_on_count += 1;
        }
        s.emission = on;
        Ok(())
    }
    fn set_power(&mut self, percent: f64) -> Result<()> {
        check_range("laser power (%)", percent, 0.0, 100.0)?;
        self.optics.lock().power_percent = percent;
        Ok(())
    }
    fn power(&mut self) -> Result<f64> {
        Ok(self.optics.lock().power_percent)
    }
    fn interlock(&mut self) -> Result<Interlock> {
        Ok(self.optics.lock().interlock.clone())
    }
    fn reset_interlock(&mut self) -> Result<()> {
        let mut s = self.optics.lock();
        if s.interlock == Interlock::NeedsReset {
            s.interlock = Interlock::Ok;
        }
        Ok(())
    }
    fn set_watchdog(&mut self, interval: Duration) -> Result<()> {
        self.optics.lock().watchdog = interval;
        Ok(())
    }
    fn watchdog(&mut self) -> Result<Duration> {
        Ok(self.optics.lock().watchdog)
    }
    fn status(&mut self) -> Result<LaserStatus> {
        let s = self.optics.lock();
        Ok(LaserStatus {
            emission: s.emission,
            interlock: s.interlock.clone(),
            error: false,
            raw: u32::from(s.emission),
        })
    }
}

impl Aotf for SimSource {
    fn channels(&self) -> usize {
        1
    }
    fn set_wavelength(&mut self, channel: usize, nm: f64) -> Result<()> {
        check_range("AOTF channel", channel as f64, 0.0, 0.0)?;
        check_range("AOTF wavelength (nm)", nm, SPECTRUM_NM.0, SPECTRUM_NM.1)?;
        self.optics.lock().wavelength_nm = nm;
        Ok(())
    }
    fn set_amplitude(&mut self, channel: usize, percent: f64) -> Result<()> {
        check_range("AOTF channel", channel as f64, 0.0, 0.0)?;
        check_range("AOTF amplitude (%)", percent, 0.0, 100.0)?;
        self.optics.lock().amplitude_percent = percent;
        Ok(())
    }
    fn check_link(&mut self) -> Result<()> {
        Ok(())
    }

    fn set_rf(&mut self, on: bool) -> Result<()> {
        self.optics.lock().rf = on;
        Ok(())
    }
}

/// Faults to inject into a [`SimCamera`]; cloning shares them.
#[derive(Debug, Clone, Default)]
pub struct CameraFaults(Arc<FaultState>);

#[derive(Debug)]
struct FaultState {
    /// Frame counter at which `next_frames` fails with `Disconnected` (u64::MAX = never).
    fail_at: AtomicU64,
    /// Frames to lose before the next one read out.
    drop_pending: AtomicU64,
    /// Drop `drop_burst` frames each time the counter passes a multiple of this (0 = never).
    drop_every: AtomicU64,
    drop_burst: AtomicU64,
}

impl Default for FaultState {
    fn default() -> Self {
        Self {
            fail_at: AtomicU64::new(u64::MAX),
            drop_pending: AtomicU64::new(0),
            drop_every: AtomicU64::new(0),
            drop_burst: AtomicU64::new(0),
        }
    }
}

impl CameraFaults {
    /// The camera disconnects when its frame counter reaches `frame`.
    pub fn disconnect_at_frame(&self, frame: u64) {
        self.0.fail_at.store(frame, Ordering::SeqCst);
    }

    /// Loses `n` frames before the next one read out.
    pub fn drop_frames(&self, n: u64) {
        self.0.drop_pending.fetch_add(n, Ordering::SeqCst);
    }

    /// Loses `burst` frames after every `every` frames read out.
    pub fn drop_periodically(&self, every: u64, burst: u64) {
        self.0.drop_burst.store(burst, Ordering::SeqCst);
        self.0.drop_every.store(every, Ordering::SeqCst);
    }
}

/// Where a camera's photons come from (one per camera, so the variants' sizes do not matter).
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
enum Photons {
    /// Monte Carlo replay through the slab (timing and counting modes).
    Replay(SimSpad),
    /// The hidden tag scene on the stage (counting mode only: intensity images).
    Tags(HiddenScene),
}

impl Photons {
    fn counter(&self) -> u64 {
        match self {
            Photons::Replay(s) => s.counter(),
            Photons::Tags(t) => t.counter(),
        }
    }
    fn drop_frames(&mut self, n: u64) {
        match self {
            Photons::Replay(s) => s.drop_frames(n),
            Photons::Tags(t) => t.drop_frames(n),
        }
    }
}

/// The simulated SPAD camera behind the drivers' trait.
#[derive(Debug)]
pub struct SimCamera {
    photons: Photons,
    optics: SimOptics,
    faults: CameraFaults,
    mode: Mode,
    exposure: Duration,
    rows: RowMask,
    streaming: Option<Instant>,
    read_out: u64,
    last_counter: Option<u64>,
    dropped: u64,
    disconnected: bool,
    /// Frames as fast as they are asked for, without real-time pacing.
    free_running: bool,
}

impl SimCamera {
    /// A camera around `spad` (its TDC must have 1023 bins for the drivers' 10-bit codes; the
    /// cube 32 x 32), seeing the light of `optics`.
    pub fn new(spad: SimSpad, optics: SimOptics, faults: CameraFaults) -> Result<Self> {
        let (rows, cols) = spad.shape();
        if (rows, cols) != (32, 32) || spad.config().bins != TDC_CODES - 1 {
            return Err(Error::Unsupported {
                what: format!(
                    "a simulated camera of {rows} x {cols} pixels and {} TDC bins (needs 32 x 32 and {})",
                    spad.config().bins,
                    TDC_CODES - 1
                ),
            });
        }
        let exposure = Duration::from_secs_f64(
            spad.config().pulses_per_frame as f64 / spad.config().rep_rate_hz,
        );
        Ok(Self {
            photons: Photons::Replay(spad),
            optics,
            faults,
            mode: Mode::Timing,
            exposure,
            rows: RowMask::ALL,
            streaming: None,
            read_out: 0,
            last_counter: None,
            dropped: 0,
            disconnected: false,
            free_running: false,
        })
    }

    /// A camera in photon-counting mode looking at the hidden tag scene ([`crate::scene`]) on
    /// the relay wall (32 x 32 pixels), its tags excited by the light of `optics`. Timing mode
    /// is refused (the scene gives intensity images only).
    pub fn hidden_scene(
        scene: HiddenScene,
        optics: SimOptics,
        faults: CameraFaults,
    ) -> Result<Self> {
        let (rows, cols) = scene.shape();
        if (rows, cols) != (32, 32) {
            return Err(Error::Unsupported {
                what: format!("a simulated camera of {rows} x {cols} pixels (needs 32 x 32)"),
            });
        }
        Ok(Self {
            photons: Photons::Tags(scene),
            optics,
            faults,
            mode: Mode::Counting,
            exposure: Duration::from_millis(10),
            rows: RowMask::ALL,
            streaming: None,
            read_out: 0,
            last_counter: None,
            dropped: 0,
            disconnected: false,
            free_running: false,
        })
    }

    fn not_while_streaming(&self, what: &str) -> Result<()> {
        if self.streaming.is_some() {
            return Err(Error::Rejected {
                reason: format!("{what} while streaming; stop first"),
            });
        }
        Ok(())
    }

    /// Reads out one frame and appends it to `batch`.
    fn one_frame(&mut self, batch: &mut FrameBatch) -> Result<()> {
        let f = &self.faults.0;
        let counter = self.photons.counter();
        if counter >= f.fail_at.load(Ordering::SeqCst) {
            self.disconnected = true;
            self.streaming = None;
        }
        if self.disconnected {
            return Err(Error::Disconnected {
                reason: "simulated SPAD camera unplugged (injected fault)".into(),
            });
        }
        let mut lose = f.drop_pending.swap(0, Ordering::SeqCst);
        let every = f.drop_every.load(Ordering::SeqCst);
        if self.read_out > 0 && self.read_out.checked_rem(every) == Some(0) {
            lose += f.drop_burst.load(Ordering::SeqCst);
        }
        self.photons.drop_frames(lose);
        let (laser, aotf, nm) = self.optics.optics();
        let mode = match self.mode {
            Mode::Timing => spad::Mode::Tcspc,
            Mode::Counting => spad::Mode::PhotonCounting,
        };
        let counter = match &mut self.photons {
            Photons::Replay(spad) => {
                spad.set_wavelength_nm(nm);
                // Sim codes 0..=1022 are written as the camera's 1..=1023, "no photon" as 0.
                let pixels = batch.push_zeroed(None);
                spad.frame_into(mode, &laser, &aotf, pixels, spad::Encoding::Camera)
            }
            Photons::Tags(scene) => {
                // The tags glow with the excitation reaching them: the laser's power through
                // the AOTF at the selected wavelength.
                let excitation = if laser.emission {
                    laser.power_mw * aotf.transmission(nm)
                } else {
                    0.0
                };
                let sim = scene
                    .frame(excitation, self.exposure.as_secs_f64())
                    .map_err(|e| Error::Unsupported {
                        what: format!("simulated hidden scene: {e}"),
                    })?;
                batch.push(&sim.data, None);
                sim.counter
            }
        };
        self.read_out += 1;
        if let Some(last) = self.last_counter {
            self.dropped += counter - last - 1;
        }
        self.last_counter = Some(counter);
        let pixels = batch.last_mut();
        for r in 0..32 {
            if !self.rows.contains(r) {
                pixels[r * 32..(r + 1) * 32].fill(0);
            }
        }
        batch.set_last_footer(Some(Footer {
            frame_count: counter as u32,
            ..Footer::default()
        }));
        Ok(())
    }
}

impl Instrument for SimCamera {
    fn describe(&self) -> String {
        match self.photons {
            Photons::Replay(_) => "simulated SPAD 32x32 camera (Monte Carlo replay)".into(),
            Photons::Tags(_) => "simulated SPAD 32x32 camera (hidden tag scene)".into(),
        }
    }
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        Some(self)
    }
}

impl SpadCamera for SimCamera {
    fn set_mode(&mut self, mode: Mode) -> Result<()> {
        self.not_while_streaming("changing the mode")?;
        if mode == Mode::Timing && matches!(self.photons, Photons::Tags(_)) {
            return Err(Error::Unsupported {
                what: "timing mode on the hidden tag scene (it gives intensity images only; use counting mode)".into(),
            });
        }
        self.mode = mode;
        Ok(())
    }
    fn set_exposure(&mut self, exposure: Duration) -> Result<()> {
        self.not_while_streaming("changing the exposure")?;
        let s = exposure.as_secs_f64();
        check_range("SPAD exposure (s)", s, 1e-6, 10.0)?;
        self.exposure = exposure;
        if let Photons::Replay(spad) = &mut self.photons {
            let pulses = (s * spad.config().rep_rate_hz).round() as u64;
            spad.set_pulses_per_frame(pulses);
        }
        Ok(())
    }
    fn set_roi(&mut self, rows: RowMask) -> Result<()> {
        self.not_while_streaming("changing the rows")?;
        self.rows = rows;
        Ok(())
    }
    fn format(&self) -> FrameFormat {
        FrameFormat {
            rows: self.rows,
            ..FrameFormat::FULL16
        }
    }
    fn start(&mut self) -> Result<()> {
        if self.disconnected {
            return Err(Error::Disconnected {
                reason: "simulated SPAD camera unplugged (injected fault)".into(),
            });
        }
        self.streaming = Some(Instant::now());
        self.read_out = 0;
        Ok(())
    }
    fn stop(&mut self) -> Result<()> {
        self.streaming = None;
        Ok(())
    }
    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        timeout: Duration,
    ) -> Result<usize> {
        batch.clear();
        let Some(started) = self.streaming else {
            return Err(if self.disconnected {
                Error::Disconnected {
                    reason: "simulated SPAD camera unplugged (injected fault)".into(),
                }
            } else {
                Error::Unsupported {
                    what: "reading frames while not streaming; start first".into(),
                }
            });
        };
        let n = if self.free_running {
            max.max(1)
        } else {
            self.wait_for_due(started, max, timeout)?
        };
        for _ in 0..n {
            match self.one_frame(batch) {
                Ok(()) => {}
                // Frames already read are handed over; the fault shows on the next call.
                Err(_) if !batch.is_empty() => break,
                Err(e) => return Err(e),
            }
        }
        Ok(batch.len())
    }
    fn dropped_frames(&self) -> u64 {
        self.dropped
    }
}

impl SimCamera {
    /// Hands out frames as fast as they are asked for (consecutive frame counters, each frame
    /// drawn for the set exposure's pulses) instead of one per exposure in real time: for
    /// benchmarks that measure how fast a reader keeps up with the simulated camera.
    pub fn set_free_running(&mut self, on: bool) {
        self.free_running = on;
    }

    /// Waits (at most `timeout`) for the next frame due in real time since `started`; returns
    /// how many frames are due (at most `max`).
    fn wait_for_due(&self, started: Instant, max: usize, timeout: Duration) -> Result<usize> {
        let period = self.exposure.as_secs_f64();
        let due_at = |n: u64| started + Duration::from_secs_f64(n as f64 * period);
        // The first frame is due one exposure after start.
        let next = due_at(self.read_out + 1);
        let now = Instant::now();
        if next > now {
            let wait = next - now;
            if wait > timeout {
                std::thread::sleep(timeout);
                return Err(Error::Timeout {
                    waited_ms: timeout.as_millis() as u64,
                    attempts: 1,
                });
            }
            std::thread::sleep(wait);
        }
        let elapsed = started.elapsed().as_secs_f64();
        let due = ((elapsed / period).floor() as u64).saturating_sub(self.read_out);
        Ok((due.max(1) as usize).min(max.max(1)))
    }
}

/// The simulated rig of the tag experiments ([`hidden_tag_rig`]).
#[derive(Debug)]
pub struct TagRig {
    /// Laser and AOTF.
    pub source: SimSource,
    /// The camera in counting mode, looking at the wall.
    pub camera: SimCamera,
    /// The stage carrying the tags.
    pub stage: SimStage,
    /// The shared optical state (test hook).
    pub optics: SimOptics,
    /// The shared stage state (test hook).
    pub stage_state: StageHandle,
}

/// Builds the tag rig: the source, a stage with `axes` carrying the tags of `scene`, and the
/// camera seeing the wall, with one optical state shared by source and camera.
pub fn hidden_tag_rig(
    scene: TagScene,
    axes: Vec<AxisConfig>,
    source: SourceConfig,
    seed: u64,
) -> Result<TagRig> {
    let stage = SimStage::new(axes)?;
    let stage_state = stage.handle();
    let hidden =
        HiddenScene::new(scene, stage_state.clone(), seed).map_err(|e| Error::Unsupported {
            what: format!("simulated hidden scene: {e}"),
        })?;
    let optics = SimOptics::new(source);
    let camera = SimCamera::hidden_scene(hidden, optics.clone(), CameraFaults::default())?;
    Ok(TagRig {
        source: SimSource::new(optics.clone()),
        camera,
        stage,
        optics,
        stage_state,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spad::SpadConfig;
    use allphotons_drivers::codec::spad::Frame;
    use ndarray::Array3;

    fn rig() -> (SimSource, SimCamera, SimOptics, CameraFaults) {
        // Every pixel: 1e-3 detections per pulse at 1 mW, full transmission, all at 1 ns.
        let mut cube = Array3::zeros((32, 32, 100));
        for r in 0..32 {
            for c in 0..32 {
                cube[[r, c, 20]] = 1e-3;
            }
        }
        let config = SpadConfig {
            bin_width_ps: 50.0,
            bins: 1023,
            pulses_per_frame: 1000,
            rep_rate_hz: 20e6,
            dark_count_rate_hz: 1000.0,
            jitter_fwhm_ps: 0.0,
            dead_time_ns: 50.0,
            detected_per_pulse_per_mw: 1e-3,
            wavelength_nm: 700.0,
        };
        let spad = SimSpad::new(config, &cube, 50.0, 3).unwrap();
        let optics = SimOptics::new(SourceConfig::default());
        let faults = CameraFaults::default();
        let cam = SimCamera::new(spad, optics.clone(), faults.clone()).unwrap();
        (SimSource::new(optics.clone()), cam, optics, faults)
    }

    fn photons(frames: &[Frame]) -> usize {
        frames
            .iter()
            .map(|f| f.pixels.iter().filter(|&&p| p != 0).count())
            .sum()
    }

    #[test]
    fn the_camera_sees_the_source_and_only_dark_counts_when_it_is_off() {
        let (mut src, mut cam, optics, _) = rig();
        cam.set_exposure(Duration::from_micros(50)).unwrap();
        cam.start().unwrap();
        // Off: dark 1 kHz x 50 us = 0.05 per pixel-frame.
        let mut dark = Vec::new();
        while dark.len() < 200 {
            dark.extend(
                cam.next_frames(200 - dark.len(), Duration::from_secs(1))
                    .unwrap(),
            );
        }
        let dark_fill = photons(&dark) as f64 / (200.0 * 1024.0);
        let want = 1.0 - (-0.05f64).exp();
        assert!((dark_fill - want).abs() < 0.006, "dark fill {dark_fill}");
        let l = src.as_laser().unwrap();
        l.set_power(50.0).unwrap();
        l.set_emission(true).unwrap();
        let a = src.as_aotf().unwrap();
        a.set_wavelength(0, 628.0).unwrap();
        a.set_amplitude(0, 100.0).unwrap();
        a.set_rf(true).unwrap();
        assert!(optics.emission());
        let mut lit = Vec::new();
        while lit.len() < 200 {
            lit.extend(
                cam.next_frames(200 - lit.len(), Duration::from_secs(1))
                    .unwrap(),
            );
        }
        // 50 mW x 0.9 x 1e-3 x 1e-3 x 1000 pulses = 0.045 signal + 0.05 dark per pixel-frame.
        let fill = photons(&lit) as f64 / (200.0 * 1024.0);
        let want = 1.0 - (-0.095f64).exp();
        assert!((fill - want).abs() < 0.008, "fill {fill} vs {want}");
        // Signal photons at 1 ns: code 1023 - 20 = 1003.
        let at_1ns = lit
            .iter()
            .flat_map(|f| &f.pixels)
            .filter(|&&p| p == 1003)
            .count();
        assert!(at_1ns as f64 > 0.8 * 0.045 * 200.0 * 1024.0, "{at_1ns}");
    }

    #[test]
    fn a_free_running_camera_hands_out_every_frame_asked_for_at_once() {
        let (_src, mut cam, _, _) = rig();
        // One frame per 10 s in real time: a paced read of 100 frames would time out.
        cam.set_exposure(Duration::from_secs(10)).unwrap();
        cam.set_free_running(true);
        cam.start().unwrap();
        let t = Instant::now();
        let mut batch = FrameBatch::with_capacity(100);
        assert_eq!(
            cam.read_frames(&mut batch, 100, Duration::from_millis(50))
                .unwrap(),
            100
        );
        assert!(t.elapsed() < Duration::from_secs(5));
        let counters: Vec<u32> = batch
            .iter()
            .map(|f| f.footer.expect("the sim camera writes footers").frame_count)
            .collect();
        assert_eq!(counters, (0..100).collect::<Vec<u32>>());
        assert_eq!(cam.dropped_frames(), 0);
        cam.stop().unwrap();
        cam.set_free_running(false);
        cam.start().unwrap();
        assert!(matches!(
            cam.read_frames(&mut batch, 1, Duration::from_millis(50)),
            Err(Error::Timeout { .. })
        ));
    }

    #[test]
    fn injected_drops_show_as_counter_gaps_and_a_disconnect_fails_reads() {
        let (_, mut cam, _, faults) = rig();
        cam.set_exposure(Duration::from_micros(20)).unwrap();
        cam.start().unwrap();
        let a = cam.next_frames(1, Duration::from_secs(1)).unwrap();
        faults.drop_frames(3);
        let b = cam.next_frames(1, Duration::from_secs(1)).unwrap();
        let (ca, cb) = (
            a[0].footer.unwrap().frame_count,
            b[0].footer.unwrap().frame_count,
        );
        assert_eq!(cb - ca, 4);
        assert_eq!(cam.dropped_frames(), 3);
        faults.disconnect_at_frame(10);
        let mut got = 0;
        let err = loop {
            match cam.next_frames(4, Duration::from_secs(1)) {
                Ok(f) => got += f.len(),
                Err(e) => break e,
            }
        };
        assert!(err.is_disconnect(), "{err}");
        assert_eq!(got, 10 - 5, "frames 5..9 before the fault at 10");
        assert!(cam.start().is_err());
    }

    #[test]
    fn emission_is_refused_with_the_interlock_open() {
        let (mut src, _, optics, _) = rig();
        optics.set_interlock(Interlock::Open {
            reason: "door".into(),
        });
        let e = src.as_laser().unwrap().set_emission(true).unwrap_err();
        assert!(matches!(e, Error::Interlock { .. }), "{e}");
        assert!(!optics.emission());
    }
}
