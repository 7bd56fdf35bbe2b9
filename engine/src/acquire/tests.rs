//! The engine on the simulated rig with injected faults: laser state asserted on the simulated
//! source after every way an acquisition can end, runs marked accordingly, data kept.

use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::Mode;
use allphotons_drivers::device::Interlock;
use allphotons_sim_devices::replay::Replay;

use super::sim::{self, SimRig};
use super::*;
use allphotons_runstore::{RunList, RunSpec, RunState, RunStore, WriterSettings};

fn replay() -> &'static Replay {
    static REPLAY: std::sync::OnceLock<Replay> = std::sync::OnceLock::new();
    REPLAY.get_or_init(|| sim::shipped_replay().unwrap())
}

fn rig() -> SimRig {
    sim::build(replay(), 5).unwrap()
}

fn setup(store: &std::path::Path, r: &SimRig) -> Setup {
    Setup {
        store: RunStore::new(store),
        writer: WriterSettings {
            flush_interval: Duration::from_millis(50),
            capacity: 1024,
        },
        spec: RunSpec {
            provenance: None,
            scene_toml: Some(r.scene_toml.clone()),
            ..RunSpec::default()
        },
        window: r.window,
        increment_interval: Duration::from_millis(50),
        max_power_percent: 100.0,
        wavelength_nm: [450.0, 2000.0],
        live: None,
        document_sink: None,
        max_detections: allphotons_config::limits::MAX_RUN_DETECTIONS,
    }
}

fn request(seconds: f64) -> Request {
    Request {
        duration: Duration::from_secs_f64(seconds),
        photon_target: None,
        until: None,
        wavelength_nm: 628.0,
        power_percent: 100.0,
        exposure: Duration::from_micros(50),
        mode: Mode::Timing,
        photon_mode: false,
    }
}

/// Waits (at most 10 s) until the laser is emitting and photons arrive.
fn wait_for_photons(a: &Acquisition, optics: &allphotons_sim_devices::rig::SimOptics) {
    let t = Instant::now();
    while !(optics.emission() && a.progress().photons > 0) {
        assert!(t.elapsed() < Duration::from_secs(10), "{:?}", a.progress());
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(a.progress().state, State::Acquiring);
}

#[test]
fn a_photon_target_ends_the_run_finished_with_emission_off() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    let s = setup(tmp.path(), &r);
    let mut req = request(10.0);
    req.photon_target = Some(50_000);
    let o = Acquisition::start(r.rig, req, s).unwrap().wait();
    assert_eq!(o.state, State::Finished, "{:?}", o.reason);
    assert!(!optics.emission());
    assert_eq!(optics.emission_on_count(), 1);
    assert_eq!(o.laser_emitting_after, Some(false));
    let m = o.manifest.unwrap();
    assert_eq!(m.state, RunState::Finished);
    assert!(o.progress.photons >= 50_000, "{}", o.progress.photons);
    assert_eq!(m.counters.photons, o.progress.photons);
    assert_eq!(m.counters.frames, o.progress.frames);
    assert_eq!(m.counters.dropped_frames, 0);
    assert!(o.progress.elapsed_s < 10.0);
    // The export holds exactly the run's photons.
    let out = tmp.path().join("export");
    let e = RunStore::new(tmp.path())
        .export(&m.run_id, &out, None)
        .unwrap();
    assert_eq!(e.shape, (32, 32, 64));
    assert_eq!(e.photons, o.progress.photons);
}

#[test]
fn abort_switches_emission_off_and_marks_the_run_aborted() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    let s = setup(tmp.path(), &r);
    let a = Acquisition::start(r.rig, request(30.0), s).unwrap();
    wait_for_photons(&a, &optics);
    let t = Instant::now();
    a.abort();
    let o = a.wait();
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    assert!(!optics.emission());
    assert_eq!(o.state, State::Aborted);
    let m = o.manifest.unwrap();
    assert_eq!(m.state, RunState::Aborted);
    assert!(m.counters.photons > 0);
    assert_eq!(m.counters.photons, o.progress.photons);
}

#[test]
fn dropping_a_running_acquisition_aborts_it_and_switches_emission_off() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    let s = setup(tmp.path(), &r);
    let a = Acquisition::start(r.rig, request(30.0), s).unwrap();
    wait_for_photons(&a, &optics);
    drop(a);
    assert!(!optics.emission());
    let RunList { runs, .. } = RunStore::new(tmp.path()).list().unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].state, RunState::Aborted);
}

#[test]
fn a_camera_disconnect_mid_run_switches_emission_off_and_keeps_the_data() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    r.faults.disconnect_at_frame(3000);
    let s = setup(tmp.path(), &r);
    let o = Acquisition::start(r.rig, request(30.0), s).unwrap().wait();
    assert!(!optics.emission());
    assert_eq!(o.laser_emitting_after, Some(false));
    // A lost device interrupts the run: the outcome and the manifest say the same.
    assert_eq!(o.state, State::Interrupted);
    assert!(
        o.reason.as_deref().unwrap().contains("disconnected"),
        "{:?}",
        o.reason
    );
    let m = o.manifest.unwrap();
    assert_eq!(m.state, RunState::Interrupted);
    // Every frame before the fault (counters 0..2999) is in the run.
    assert_eq!(m.counters.frames, 3000);
    assert_eq!(m.counters.photons, o.progress.photons);
    assert!(m.counters.photons > 10_000, "{}", m.counters.photons);
    let e = RunStore::new(tmp.path())
        .export(&m.run_id, &tmp.path().join("export"), None)
        .unwrap();
    assert_eq!(e.photons, m.counters.photons);
}

#[test]
fn dropped_frames_are_counted_and_recorded_in_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    r.faults.drop_periodically(1000, 7);
    let s = setup(tmp.path(), &r);
    let mut req = request(10.0);
    req.photon_target = Some(100_000);
    let o = Acquisition::start(r.rig, req, s).unwrap().wait();
    assert_eq!(o.state, State::Finished, "{:?}", o.reason);
    let m = o.manifest.unwrap();
    // A burst of 7 after every 1000 frames read out.
    let bursts = (o.progress.frames - 1) / 1000;
    assert!(bursts >= 1, "{} frames", o.progress.frames);
    assert_eq!(m.counters.dropped_frames, 7 * bursts);
    assert_eq!(o.progress.dropped_frames, 7 * bursts);
    let mut gaps = Vec::new();
    RunStore::new(tmp.path())
        .scan(&m.run_id, |rec| {
            if let Record::FrameGap(g) = rec {
                gaps.push(g);
            }
        })
        .unwrap();
    assert_eq!(gaps.len() as u64, bursts);
    assert!(gaps.iter().all(|g| g.missing == 7));
    // The first burst comes after frames 0..999: the gap follows frame counter 999.
    assert_eq!(gaps[0].after_frame, 999);
}

#[test]
fn an_open_interlock_fails_the_pre_flight_before_any_emission() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    optics.set_interlock(Interlock::Open {
        reason: "door open".into(),
    });
    let s = setup(tmp.path(), &r);
    let o = Acquisition::start(r.rig, request(1.0), s).unwrap().wait();
    assert_eq!(o.state, State::Failed);
    assert!(
        o.reason.as_deref().unwrap().contains("interlock"),
        "{:?}",
        o.reason
    );
    assert_eq!(optics.emission_on_count(), 0);
    assert!(o.manifest.is_none(), "no run before the pre-flight passes");
    assert_eq!(RunStore::new(tmp.path()).list().unwrap().runs.len(), 0);
}

#[test]
fn bad_requests_are_refused_and_touch_no_device() {
    let tmp = tempfile::tempdir().unwrap();
    let mut r = rig();
    for (power, nm) in [
        (150.0, 628.0),
        (0.0, 628.0),
        (50.0, 300.0),
        (f64::NAN, 628.0),
    ] {
        let s = setup(tmp.path(), &r);
        let mut req = request(1.0);
        req.power_percent = power;
        req.wavelength_nm = nm;
        let refused = *Acquisition::start(r.rig, req, s).unwrap_err();
        let e = refused.error;
        assert!(matches!(e, AcquireError::BadRequest { .. }), "{e}");
        r.rig = refused.rig;
    }
    assert_eq!(r.optics.power_percent(), 0.0);
    assert_eq!(r.optics.emission_on_count(), 0);
    assert!(!tmp.path().join("x").exists());
    assert_eq!(RunStore::new(tmp.path()).list().unwrap().runs.len(), 0);
}

#[test]
fn the_emission_guard_switches_off_when_dropped() {
    let mut r = rig();
    {
        let _guard = EmissionGuard::switch_on(&mut *r.rig.source).unwrap();
        assert!(r.optics.emission());
    }
    assert!(!r.optics.emission());
}

/// One acquisition on the simulated rig with the live reconstruction (camera seed `seed`).
fn live_run(store: &std::path::Path, seed: u64, req: Request) -> Outcome {
    let rig_config = allphotons_config::RigConfig::sim();
    let (r, template) = sim::sim_rig(
        &rig_config,
        seed,
        crate::scatter_setup::ReconModel::default(),
        sim::LiveRecon::On,
        store.to_path_buf(),
    )
    .unwrap();
    let optics = r.optics.clone();
    let o = Acquisition::start(r.rig, req, template.setup().unwrap())
        .unwrap()
        .wait();
    assert!(!optics.emission());
    o
}

/// `until` on the simulated rig, against the offline prediction: a reference run's interval
/// (2e6 photons) scaled by 1/sqrt(photons) says how many photons a 0.3 % mu_s' interval needs.
/// Over eight camera seeds, at least 80 % of the runs stop by precision with an interval at
/// most the target, their estimate within twice the combined interval (target and reference)
/// of the reference (what calibrated 1-sigma intervals promise in 95 % of runs), and the
/// estimate that met the target used
/// within 30 % of the predicted photons. Statistical precision only: the model's bias against
/// the slab's truth is not in the interval (README).
#[test]
fn until_stops_on_the_precision_near_the_predicted_photons() {
    let tmp = tempfile::tempdir().unwrap();
    let mut reference = request(60.0);
    reference.photon_target = Some(2_000_000);
    let o = live_run(tmp.path(), 100, reference);
    let s = o.snapshot.expect("the reference run has a live estimate");
    let (mu_ref, sigma_ref) = (s.mu_s_prime_per_mm, s.mu_s_prime_sigma_per_mm.unwrap());
    let target = 0.003;
    let predicted = s.photons as f64 * (sigma_ref / mu_ref / target).powi(2);
    let mut lines = Vec::new();
    let mut good = 0;
    let seeds = 1..=8u64;
    let runs = seeds.clone().count();
    for seed in seeds {
        let mut req = request(20.0);
        req.until = Some(until::Precision {
            quantity: until::Quantity::MuSPrime,
            relative: target,
        });
        let o = live_run(tmp.path(), seed, req);
        let m = o.manifest.as_ref().unwrap();
        let s = o.snapshot.as_ref().unwrap();
        // The estimate that ended the run, and the final one (the final steps refine it on
        // the same photons plus those that arrived while it was computed).
        let (met_photons, relative) = o.precision_met.unwrap_or((0, f64::NAN));
        let stopped = m.stopped_by.as_deref() == Some("precision");
        // Both estimates are noisy: the difference's 1-sigma is the two intervals combined.
        let near = (s.mu_s_prime_per_mm - mu_ref).abs() <= 2.0 * (target * mu_ref).hypot(sigma_ref);
        let photons_ratio = met_photons as f64 / predicted;
        let ok = stopped
            && o.stopped_by == Some(until::StoppedBy::Precision)
            && relative <= target
            && near
            && (photons_ratio - 1.0).abs() <= 0.3;
        good += usize::from(ok);
        lines.push(format!(
            "seed {seed}: stopped by {:?}, mu_s' {:.4} (ref {mu_ref:.4}), +- {:.3} % at {} \
             photons = {photons_ratio:.2} x predicted {predicted:.0}, run photons {}",
            m.stopped_by,
            s.mu_s_prime_per_mm,
            100.0 * relative,
            met_photons,
            o.progress.photons
        ));
    }
    assert!(
        good * 10 >= runs * 8,
        "{good}/{runs} runs met the precision near the predicted photons:\n{}",
        lines.join("\n")
    );
}

#[test]
fn until_without_the_live_reconstruction_is_refused_before_anything_is_touched() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    let mut req = request(1.0);
    req.until = Some("mu-s-prime:2%".parse().unwrap());
    let s = setup(tmp.path(), &r);
    let e = Acquisition::start(r.rig, req, s).unwrap_err();
    assert_eq!(
        e.error.to_string(),
        "bad acquisition request: until precision (%) = 2 (needs the live reconstruction, which \
         runs in timing (TCSPC) mode on a rig with a scene; without it use duration_s or \
         photon_target)"
    );
    assert_eq!(optics.emission_on_count(), 0);
}

#[test]
fn photon_mode_keeps_every_detection_beside_the_histogram_and_stops_at_its_cap() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let optics = r.optics.clone();
    let window = r.window;
    let mut s = setup(tmp.path(), &r);
    s.max_detections = 30_000;
    let mut req = request(10.0);
    req.photon_mode = true;
    let o = Acquisition::start(r.rig, req, s).unwrap().wait();
    assert_eq!(o.state, State::Finished, "{:?}", o.reason);
    assert_eq!(o.stopped_by, Some(StoppedBy::DetectionCap));
    assert!(!optics.emission());
    let m = o.manifest.unwrap();
    assert_eq!(m.stopped_by.as_deref(), Some("detection_cap"));
    assert_eq!(m.parameters["photon_mode"], true);
    // The cap is checked after each camera read: at most one read (32 frames) more.
    let d = m.counters.detections;
    assert!((30_000..30_000 + 32 * 1024).contains(&d), "{d}");
    // Each detection kept is a photon the camera gave: those whose code falls in the window
    // are exactly the histogram's photons, the rest its photons outside the window.
    let p = RunStore::new(tmp.path()).photons(&m.run_id).unwrap();
    assert_eq!(p.pixel.len() as u64, d);
    let inside = p
        .code
        .iter()
        .filter(|&&c| {
            let b = i32::from(window.zero_code) - i32::from(c);
            (0..window.bins as i32).contains(&b)
        })
        .count() as u64;
    assert_eq!(inside, m.counters.photons);
    assert_eq!(p.histogram_photons, m.counters.photons);
    assert_eq!(d - inside, o.progress.photons_outside);
    assert!(p.frame.windows(2).all(|w| w[0] <= w[1]), "frames in order");
}

#[test]
fn photon_mode_in_counting_mode_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let r = rig();
    let s = setup(tmp.path(), &r);
    let mut req = request(1.0);
    req.photon_mode = true;
    req.mode = Mode::Counting;
    let e = Acquisition::start(r.rig, req, s).unwrap_err().error;
    assert!(
        matches!(
            e,
            AcquireError::BadRequest {
                field: "photon_mode",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("timing (TCSPC) mode"), "{e}");
}
