//! `allphotons bench ingest`: sustained ingest of the acquisition engine (issue 6, "speed").
//!
//! Three runs of the real engine ([`allphotons_engine::acquire::Acquisition`]: accumulation, lossless run
//! writer, live reconstruction at 10 Hz), each checked for zero dropped frames and a finished
//! run whose manifest holds every photon:
//! 1. the simulated camera alone (no engine) at 1 us exposure, where its real-time pacing never
//!    waits: the most frames the simulated rig can deliver, the baseline of run 2;
//! 2. the engine on that camera: ingest as fast as the simulated camera delivers; and the engine
//!    on the same camera free-running (frames as fast as they are asked for) at the PF32's
//!    full-frame period, beside the free-running camera alone;
//! 3. the engine on pre-generated frames (drawn once from the simulated camera at the default
//!    50 us exposure, then handed out without pacing, with consecutive frame counters), and on
//!    full frames (a photon in every pixel, the PF32's worst case): the engine's own limit.
//!
//! 4. with `--pf32-library`, the PF32 driver's own cost: the simulated PF32 library's frames
//!    read in process (the library's work alone) against the same library opened through the
//!    driver (the dynamic loader, the C calls, the footer's frame-count check and the copy into
//!    the engine's batch), both free-running at the PF32's 4 us full-frame period; the
//!    difference per frame against the goal of 10 % of the frame period.
//!
//! Latency: each live snapshot records when the oldest and the newest frame first included in
//! it arrived from the camera ([`allphotons_engine::acquire::live::Snapshot::frame_latency_ms`]); the
//! histogram goes to the live worker every 100 ms (10 Hz refresh).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use allphotons_config::RigConfig;
use allphotons_drivers::codec::spad::{
    Footer, Frame, FrameBatch, FrameFormat, Mode, RowMask, PIXELS,
};
use allphotons_drivers::device::{Instrument, SpadCamera};
use allphotons_drivers::Result as DeviceResult;
use anyhow::Context;
use serde_json::{json, Value};

use allphotons_engine::acquire::sim::{sim_rig, LiveRecon};
use allphotons_engine::acquire::{Acquisition, Request, Rig, State};
use allphotons_engine::scatter_setup::ReconModel;

/// The PF32's full-frame rate, frames/s (docs/protocols.md E.3).
pub const PF32_FRAMES_PER_S: f64 = 250e3;
/// Goal: at least this many times the PF32's full-frame rate.
pub const GOAL_FACTOR: f64 = 5.0;
/// Goal: snapshot latency, ms.
pub const GOAL_LATENCY_MS: f64 = 100.0;
/// Goal: the PF32 driver's cost per frame, as a share of the full-frame period.
pub const GOAL_PF32_DRIVER_SHARE: f64 = 0.10;

/// Options of `bench ingest` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct IngestOptions {
    /// Seconds per engine run.
    pub seconds: f64,
    /// Work folder (run store of the benchmark's runs; removed afterwards).
    pub out: PathBuf,
    /// A PF32 library to measure the PF32 driver on (the simulated one:
    /// target/release/liballphotons_pf32_sim.so after `cargo build --release -p
    /// allphotons-pf32-sim`); without it that row is not measured.
    pub pf32_library: Option<PathBuf>,
    /// Print JSON.
    pub json: bool,
}

/// A camera that hands out pre-generated frames as fast as they are asked for, with
/// consecutive frame counters (so a lost frame would show as a gap).
#[derive(Debug)]
struct PregenCamera {
    pool: Vec<Frame>,
    next: usize,
    counter: u32,
    streaming: bool,
}

impl Instrument for PregenCamera {
    fn describe(&self) -> String {
        format!("pre-generated frames ({} in the pool)", self.pool.len())
    }
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        Some(self)
    }
}

impl SpadCamera for PregenCamera {
    fn set_mode(&mut self, _: Mode) -> DeviceResult<()> {
        Ok(())
    }
    fn set_exposure(&mut self, _: Duration) -> DeviceResult<()> {
        Ok(())
    }
    fn set_roi(&mut self, _: RowMask) -> DeviceResult<()> {
        Ok(())
    }
    fn format(&self) -> FrameFormat {
        FrameFormat::FULL16
    }
    fn start(&mut self) -> DeviceResult<()> {
        self.streaming = true;
        Ok(())
    }
    fn stop(&mut self) -> DeviceResult<()> {
        self.streaming = false;
        Ok(())
    }
    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        _: Duration,
    ) -> DeviceResult<usize> {
        batch.clear();
        for _ in 0..max.max(1) {
            batch.push(
                &self.pool[self.next].pixels,
                Some(Footer {
                    frame_count: self.counter,
                    ..Footer::default()
                }),
            );
            self.next = (self.next + 1) % self.pool.len();
            self.counter = self.counter.wrapping_add(1);
        }
        Ok(batch.len())
    }
    fn dropped_frames(&self) -> u64 {
        0
    }
}

fn store_dir(a: &IngestOptions, name: &str) -> PathBuf {
    a.out.join(name)
}

fn request(seconds: f64, exposure: Duration) -> Request {
    Request {
        duration: Duration::from_secs_f64(seconds),
        photon_target: None,
        until: None,
        wavelength_nm: 628.0,
        power_percent: 100.0,
        exposure,
        mode: Mode::Timing,
        photon_mode: false,
    }
}

fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// The camera of an engine run.
enum Camera {
    /// The simulated rig's camera, paced in real time.
    Paced,
    /// The simulated rig's camera (same scene, same optics), free-running.
    FreeRunning,
    /// Another camera on the simulated rig's source.
    Given(Box<dyn Instrument>),
}

/// One engine run on the simulated rig with `camera`.
fn engine_run(
    a: &IngestOptions,
    name: &str,
    camera: Camera,
    exposure: Duration,
) -> anyhow::Result<Value> {
    let store = store_dir(a, name);
    let (sim, template) = sim_rig(
        &RigConfig::sim(),
        1,
        ReconModel::default(),
        LiveRecon::On,
        store.clone(),
    )?;
    let camera = match camera {
        Camera::Paced => sim.rig.camera,
        Camera::FreeRunning => {
            let mut cam = sim.camera_spec.reopen(&sim.optics, &sim.faults, 0)?;
            cam.set_free_running(true);
            Box::new(cam)
        }
        Camera::Given(c) => c,
    };
    let rig = Rig {
        source: sim.rig.source,
        camera,
    };
    let setup = template.setup()?;
    let acq = Acquisition::start(rig, request(a.seconds, exposure), setup)
        .map_err(|r| anyhow::Error::new(r.error))?;
    // Every snapshot published (polled every 2 ms; `updates` tells them apart).
    let mut seen = None;
    let (mut oldest, mut newest, mut post) = (Vec::new(), Vec::new(), Vec::new());
    let mut record = |s: &allphotons_engine::acquire::live::Snapshot| {
        if seen != Some(s.updates) {
            seen = Some(s.updates);
            if let (Some(o), Some(n)) = (s.frame_latency_ms, s.newest_frame_latency_ms) {
                oldest.push(o);
                newest.push(n);
                post.push(s.latency_ms);
            }
        }
    };
    while !acq.is_done() {
        if let Some(s) = acq.snapshot() {
            record(&s);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let out = acq.wait();
    let p = &out.progress;
    let manifest_photons = out
        .manifest
        .as_ref()
        .map(|m| serde_json::to_value(m).unwrap_or_default())
        .and_then(|m| m["counters"]["photons"].as_u64());
    std::fs::remove_dir_all(&store).ok();
    let mean_photon: Vec<f64> = oldest
        .iter()
        .zip(&newest)
        .map(|(o, n)| 0.5 * (o + n))
        .collect();
    Ok(json!({
        "run": name,
        "state": out.state.as_str(),
        "reason": out.reason,
        "seconds": p.elapsed_s,
        "frames": p.frames,
        "photons": p.photons,
        "photons_outside_window": p.photons_outside,
        "dropped_frames": p.dropped_frames,
        "manifest_photons": manifest_photons,
        "frames_per_s": p.frames as f64 / p.elapsed_s.max(1e-9),
        "photons_per_s": (p.photons + p.photons_outside) as f64 / p.elapsed_s.max(1e-9),
        "photons_in_window_per_s": p.photons as f64 / p.elapsed_s.max(1e-9),
        "photons_per_frame": (p.photons + p.photons_outside) as f64 / (p.frames.max(1)) as f64,
        "live_steps": out.live.steps,
        "live_merged": out.live_merged,
        "snapshots_sampled": oldest.len(),
        "latency_ms": {
            "newest_frame_median": quantile(&newest, 0.5),
            "newest_frame_p95": quantile(&newest, 0.95),
            "mean_photon_median": quantile(&mean_photon, 0.5),
            "oldest_frame_median": quantile(&oldest, 0.5),
            "oldest_frame_max": quantile(&oldest, 1.0),
            "post_to_publish_median": quantile(&post, 0.5),
        },
        "cpu_s": out.cpu,
        "cpu_ns_per_frame": {
            "session": out.cpu.session_s.map(|c| c * 1e9 / p.frames.max(1) as f64),
            "ingest": out.cpu.ingest_s.map(|c| c * 1e9 / p.frames.max(1) as f64),
        },
        "live_cpu_share": out.cpu.live_s.map(|c| c / p.elapsed_s.max(1e-9)),
        "zero_drops": out.state == State::Finished && p.dropped_frames == 0 && manifest_photons.is_none_or(|m| m == p.photons),
    }))
}

/// The simulated camera alone at 1 us exposure (laser on through the simulated source).
fn camera_alone(seconds: f64) -> anyhow::Result<(Value, Vec<Frame>)> {
    let (mut sim, _) = sim_rig(
        &RigConfig::sim(),
        1,
        ReconModel::default(),
        LiveRecon::Off,
        std::env::temp_dir(),
    )?;
    let on = |source: &mut dyn Instrument, on: bool| -> anyhow::Result<()> {
        if let Some(aotf) = source.as_aotf() {
            aotf.set_wavelength(0, 628.0)?;
            aotf.set_amplitude(0, 100.0)?;
            aotf.set_rf(on)?;
        }
        let laser = source
            .as_laser()
            .context("the simulated source is a laser")?;
        laser.set_power(100.0)?;
        laser.set_emission(on)?;
        Ok(())
    };
    on(&mut *sim.rig.source, true)?;
    let cam = sim
        .rig
        .camera
        .as_spad_camera()
        .context("the simulated camera")?;
    // The pool for the pre-generated runs: 2048 frames at the default 50 us exposure.
    cam.set_mode(Mode::Timing)?;
    cam.set_exposure(Duration::from_micros(50))?;
    cam.start()?;
    let mut pool = Vec::new();
    while pool.len() < 2048 {
        pool.extend(cam.next_frames(256, Duration::from_millis(100))?);
    }
    cam.stop()?;
    cam.set_exposure(Duration::from_micros(1))?;
    let paced = read_for(cam, seconds, "sim camera alone, 1 us exposure")?;
    // The same scene free-running at the PF32's full-frame period: the baseline of the
    // engine's free-running run (what drawing the frames alone costs).
    let mut free = sim.camera_spec.reopen(&sim.optics, &sim.faults, 0)?;
    free.set_free_running(true);
    free.set_mode(Mode::Timing)?;
    free.set_exposure(Duration::from_secs_f64(1.0 / PF32_FRAMES_PER_S))?;
    let free_running = read_for(
        &mut free,
        seconds,
        "sim camera alone, free-running, 4 us frames",
    )?;
    on(&mut *sim.rig.source, false)?;
    Ok((json!({"paced": paced, "free_running": free_running}), pool))
}

/// Streams `cam` for `seconds` with no engine behind it (one reused batch); frames, photons
/// and drops per second as a JSON row named `run`.
fn read_for(cam: &mut dyn SpadCamera, seconds: f64, run: &str) -> anyhow::Result<Value> {
    cam.start()?;
    let (t, mut frames, mut photons) = (Instant::now(), 0u64, 0u64);
    let mut batch = FrameBatch::with_capacity(256);
    while t.elapsed().as_secs_f64() < seconds {
        frames += cam.read_frames(&mut batch, 256, Duration::from_millis(100))? as u64;
        photons += batch.pixels().iter().filter(|&&v| v != 0).count() as u64;
    }
    let wall = t.elapsed().as_secs_f64();
    cam.stop()?;
    Ok(json!({
        "run": run,
        "frames_per_s": frames as f64 / wall,
        "photons_per_s": photons as f64 / wall,
        "photons_per_frame": photons as f64 / frames.max(1) as f64,
        "dropped_frames": cam.dropped_frames(),
    }))
}

/// Frames per call in the PF32 runs (the engine's own read size).
const PF32_BATCH: usize = 32;

/// Rounds of the PF32 comparison: the two paths alternate, so a load change on the machine
/// lands on both; each path's rate is the median of its rounds.
const PF32_ROUNDS: usize = 6;

/// The PF32 driver's cost over the library it calls (module doc, run 4).
fn pf32_driver(library: &Path, seconds: f64) -> anyhow::Result<Value> {
    use allphotons_drivers::device::pf32::Pf32;
    use allphotons_pf32_sim::{Behaviour, SimPf32};
    let period_us = 1e6 / PF32_FRAMES_PER_S;
    // In process: the library's own work (the simulated camera's frames in the vendor's
    // layout, footer on), the same seed as the loaded library's default.
    let behaviour = Behaviour {
        free_running: true,
        seed: 1,
        ..Behaviour::default()
    };
    let mut direct = SimPf32::new(&behaviour, false).map_err(anyhow::Error::msg)?;
    direct.set_positional_data(true);
    anyhow::ensure!(
        direct.set_exposure_us(period_us),
        "the simulated PF32 refused a {period_us} us frame period"
    );
    let words = direct.words_per_frame();
    let pixel_words = words - allphotons_drivers::codec::spad::FOOTER_LEN / 2; // footer on
    let mut buf = vec![0u16; words * PF32_BATCH];
    // Through the driver: the library reads its free-running switch when the camera is
    // constructed. `measure` runs this before any engine thread exists, so setting the
    // variable races with no other thread.
    let name = library
        .to_str()
        .with_context(|| format!("--pf32-library {}: not UTF-8", library.display()))?;
    std::env::set_var("ALLPHOTONS_PF32_SIM_FREE_RUNNING", "1");
    let opened = Pf32::open(name);
    std::env::remove_var("ALLPHOTONS_PF32_SIM_FREE_RUNNING");
    let mut cam = opened?;
    cam.set_mode(Mode::Timing)?;
    cam.set_exposure(Duration::from_secs_f64(period_us * 1e-6))?;
    cam.start()?;
    let mut batch = FrameBatch::with_capacity(PF32_BATCH);
    let slice = seconds / PF32_ROUNDS as f64;
    let (mut rate_direct, mut rate_driver) = (Vec::new(), Vec::new());
    let (mut photons_direct, mut photons_driver) = ([0u64; 2], [0u64; 2]);
    for _ in 0..PF32_ROUNDS {
        let (t, mut frames) = (Instant::now(), 0u64);
        while t.elapsed().as_secs_f64() < slice {
            anyhow::ensure!(
                direct.next_frames(&mut buf, PF32_BATCH),
                "the simulated PF32 library failed to read frames in process"
            );
            frames += PF32_BATCH as u64;
            photons_direct[0] += buf
                .chunks_exact(words)
                .map(|f| f[..pixel_words].iter().filter(|&&v| v != 0).count() as u64)
                .sum::<u64>();
        }
        rate_direct.push(frames as f64 / t.elapsed().as_secs_f64());
        photons_direct[1] += frames;
        let (t, mut frames) = (Instant::now(), 0u64);
        while t.elapsed().as_secs_f64() < slice {
            frames += cam.read_frames(&mut batch, PF32_BATCH, Duration::from_millis(100))? as u64;
            photons_driver[0] += batch.pixels().iter().filter(|&&v| v != 0).count() as u64;
        }
        rate_driver.push(frames as f64 / t.elapsed().as_secs_f64());
        photons_driver[1] += frames;
    }
    cam.stop()?;
    let row = |run: &str, rates: &[f64], photons: [u64; 2]| {
        json!({
            "run": run,
            "frames_per_s": quantile(rates, 0.5),
            "frames_per_s_rounds": rates,
            "photons_per_frame": photons[0] as f64 / photons[1].max(1) as f64,
        })
    };
    let in_process = row(
        "simulated PF32 library in process, free-running, 4 us frames",
        &rate_direct,
        photons_direct,
    );
    let through = row(
        "PF32 driver through the library, free-running, 4 us frames",
        &rate_driver,
        photons_driver,
    );
    let fps = |v: &Value| v["frames_per_s"].as_f64().unwrap_or(f64::NAN);
    let driver_ns = 1e9 / fps(&through) - 1e9 / fps(&in_process);
    let share = driver_ns / (period_us * 1e3);
    Ok(json!({
        "library": name,
        "rounds": PF32_ROUNDS,
        "library_in_process": in_process,
        "through_driver": through,
        "driver_over_library_frames": fps(&through) / fps(&in_process),
        "driver_ns_per_frame": driver_ns,
        "frame_period_ns": period_us * 1e3,
        "driver_share_of_frame_period": share,
        "goal_share_of_frame_period": GOAL_PF32_DRIVER_SHARE,
        "within_goal": share < GOAL_PF32_DRIVER_SHARE,
        "dropped_frames": cam.dropped_frames(),
    }))
}

/// Measures everything; the JSON report.
pub fn measure(a: &IngestOptions) -> anyhow::Result<Value> {
    if !(a.seconds.is_finite() && a.seconds > 0.0) {
        anyhow::bail!("--seconds must be > 0, got {}", a.seconds);
    }
    // First, while this process has one thread (see `pf32_driver`).
    let pf32 = a
        .pf32_library
        .as_deref()
        .map(|lib| pf32_driver(lib, a.seconds.min(2.0)))
        .transpose()?;
    let (alone, pool) = camera_alone(a.seconds.min(2.0))?;
    let on_sim = engine_run(a, "sim", Camera::Paced, Duration::from_micros(1))?;
    let free_running = engine_run(
        a,
        "free-running",
        Camera::FreeRunning,
        Duration::from_secs_f64(1.0 / PF32_FRAMES_PER_S),
    )?;
    let pregen = |pool: Vec<Frame>| -> Box<dyn Instrument> {
        Box::new(PregenCamera {
            pool,
            next: 0,
            counter: 0,
            streaming: false,
        })
    };
    let sim_frames = engine_run(
        a,
        "pregen",
        Camera::Given(pregen(pool.clone())),
        Duration::from_micros(50),
    )?;
    // Full frames: a photon in every pixel, codes spread over the 64-bin window.
    let full: Vec<Frame> = pool
        .iter()
        .enumerate()
        .map(|(i, f)| Frame {
            pixels: (0..PIXELS)
                .map(|p| match f.pixels[p] {
                    0 => 1023 - ((p * 7 + i) % 64) as u16,
                    v => v,
                })
                .collect(),
            footer: None,
        })
        .collect();
    let full_frames = engine_run(
        a,
        "full",
        Camera::Given(pregen(full)),
        Duration::from_micros(50),
    )?;
    let goal_fps = GOAL_FACTOR * PF32_FRAMES_PER_S;
    let goal_pps = goal_fps * PIXELS as f64;
    let ratio = |v: &Value, key: &str, base: f64| v[key].as_f64().unwrap_or(0.0) / base;
    Ok(json!({
        "pf32_frames_per_s": PF32_FRAMES_PER_S,
        "goal_frames_per_s": goal_fps,
        "goal_photons_per_s": goal_pps,
        "goal_latency_ms": GOAL_LATENCY_MS,
        "refresh_hz": 10.0,
        "camera_alone": alone["paced"],
        "camera_alone_free_running": alone["free_running"],
        "free_running_over_camera_alone": ratio(&free_running, "frames_per_s", alone["free_running"]["frames_per_s"].as_f64().unwrap_or(f64::NAN)),
        "engine_on_sim_camera": on_sim,
        "engine_on_free_running_sim_camera": free_running,
        "free_running_over_goal_frames": ratio(&free_running, "frames_per_s", goal_fps),
        "engine_on_sim_camera_over_camera_alone": ratio(&on_sim, "frames_per_s", alone["paced"]["frames_per_s"].as_f64().unwrap_or(f64::NAN)),
        "engine_on_pregenerated": sim_frames,
        "engine_on_full_frames": full_frames,
        "pregenerated_over_goal_frames": ratio(&sim_frames, "frames_per_s", goal_fps),
        "full_frames_over_goal_frames": ratio(&full_frames, "frames_per_s", goal_fps),
        "full_frames_over_goal_photons": ratio(&full_frames, "photons_per_s", goal_pps),
        "pf32_driver": pf32,
    }))
}

/// Runs `bench ingest`.
pub fn run(a: IngestOptions) -> anyhow::Result<()> {
    let r = measure(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    let g = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "goal: ingest >= {GOAL_FACTOR}x the PF32 full-frame rate ({:.3e} frames/s x 1024 px) = {:.3e} frames/s, {:.3e} photons/s; snapshot latency < {GOAL_LATENCY_MS} ms at 10 Hz",
        PF32_FRAMES_PER_S,
        g(&r, "goal_frames_per_s"),
        g(&r, "goal_photons_per_s")
    );
    for (key, name) in [
        ("camera_alone", "simulated camera alone, 1 us exposure"),
        (
            "camera_alone_free_running",
            "simulated camera alone, free-running, 4 us",
        ),
    ] {
        let alone = &r[key];
        println!(
            "{name:<46} {:>10.3e} frames/s {:>10.3e} photons/s ({:.1} photons/frame)",
            g(alone, "frames_per_s"),
            g(alone, "photons_per_s"),
            g(alone, "photons_per_frame")
        );
    }
    for (key, name) in [
        (
            "engine_on_sim_camera",
            "engine on the simulated camera, 1 us",
        ),
        (
            "engine_on_free_running_sim_camera",
            "engine on the free-running sim camera, 4 us",
        ),
        (
            "engine_on_pregenerated",
            "engine on pre-generated sim frames",
        ),
        (
            "engine_on_full_frames",
            "engine on full frames (1024 photons)",
        ),
    ] {
        let v = &r[key];
        let l = &v["latency_ms"];
        println!(
            "{name:<46} {:>10.3e} frames/s {:>10.3e} photons/s ({:.1} photons/frame), {:.2}x goal frames, {:.2}x goal photons; dropped {}, {} ({}), zero drops: {}; latency newest frame {:.1} ms (p95 {:.1}), mean photon {:.1} ms, oldest frame {:.1} ms (max {:.1}); {} live steps",
            g(v, "frames_per_s"),
            g(v, "photons_per_s"),
            g(v, "photons_per_frame"),
            g(v, "frames_per_s") / g(&r, "goal_frames_per_s"),
            g(v, "photons_per_s") / g(&r, "goal_photons_per_s"),
            v["dropped_frames"],
            v["state"].as_str().unwrap_or("?"),
            v["reason"].as_str().unwrap_or("-"),
            v["zero_drops"],
            g(l, "newest_frame_median"),
            g(l, "newest_frame_p95"),
            g(l, "mean_photon_median"),
            g(l, "oldest_frame_median"),
            g(l, "oldest_frame_max"),
            v["live_steps"],
        );
        let c = &v["cpu_ns_per_frame"];
        println!(
            "{:<46} CPU per frame: ingest thread {:.0} ns (one-core ceiling {:.3e} frames/s), session thread {:.0} ns; live reconstruction {:.0} % of a core",
            "",
            g(c, "ingest"),
            1e9 / g(c, "ingest"),
            g(c, "session"),
            100.0 * g(v, "live_cpu_share"),
        );
    }
    println!(
        "engine on the simulated camera / camera alone: {:.2}x (paced, 1 us), {:.2}x (free-running, 4 us)",
        g(&r, "engine_on_sim_camera_over_camera_alone"),
        g(&r, "free_running_over_camera_alone")
    );
    let p = &r["pf32_driver"];
    if p.is_null() {
        println!(
            "PF32 driver: not measured (give --pf32-library, e.g. \
             target/release/liballphotons_pf32_sim.so after `cargo build --release -p allphotons-pf32-sim`)"
        );
    } else {
        for key in ["library_in_process", "through_driver"] {
            let v = &p[key];
            println!(
                "{:<62} {:>10.3e} frames/s ({:.1} photons/frame)",
                v["run"].as_str().unwrap_or("?"),
                g(v, "frames_per_s"),
                g(v, "photons_per_frame")
            );
        }
        println!(
            "PF32 driver cost: {:.0} ns per frame = {:.1} % of the {:.0} ns frame period (goal < {:.0} %: {}); through the driver / library alone: {:.2}x frames",
            g(p, "driver_ns_per_frame"),
            100.0 * g(p, "driver_share_of_frame_period"),
            g(p, "frame_period_ns"),
            100.0 * GOAL_PF32_DRIVER_SHARE,
            if p["within_goal"] == true { "met" } else { "NOT met" },
            g(p, "driver_over_library_frames"),
        );
    }
    Ok(())
}
