//! Unit tests of the service's pure parts: the listen check, request parsing and refusals,
//! the metrics text. The service as a whole is tested end to end in `daemon/tests/serve.rs`.

use axum::http::StatusCode;

use super::api::tests_support::{cookie_token, parse_start, query_token, same_secret};
use super::check_listen;
use super::controller::{AcquisitionView, LaserView, Status, Totals};
use super::error::ApiError;
use super::metrics;
use allphotons_engine::acquire::sim::{sim_rig, LiveRecon, SimRig, SimTemplate};
use allphotons_engine::acquire::AcquireError;
use allphotons_engine::scatter_setup::ReconModel;

/// The built-in simulated rig (camera seed 1) without live reconstruction, its runs in
/// `store`.
fn sim_without_live(store: &std::path::Path) -> (SimRig, SimTemplate) {
    sim_rig(
        &allphotons_config::RigConfig::sim(),
        1,
        ReconModel::default(),
        LiveRecon::Off,
        store.to_owned(),
    )
    .unwrap()
}

#[test]
fn only_loopback_may_listen_without_a_token() {
    for ok in ["127.0.0.1:7878", "127.0.0.2:0", "[::1]:7878"] {
        assert!(check_listen(ok.parse().unwrap(), None).is_ok(), "{ok}");
    }
    for bad in ["0.0.0.0:7878", "192.0.2.1:80", "[::]:7878"] {
        let e = check_listen(bad.parse().unwrap(), None).unwrap_err();
        assert!(
            e.to_string()
                .starts_with(&format!("refusing to listen on {bad} without a token")),
            "{e}"
        );
        assert!(check_listen(bad.parse().unwrap(), Some("0123456789abcdef")).is_ok());
    }
    let e = check_listen("127.0.0.1:0".parse().unwrap(), Some("  ")).unwrap_err();
    assert!(e.to_string().contains("--token is empty"));
}

#[test]
fn tokens_compare_whole() {
    assert!(same_secret(b"abc", b"abc"));
    assert!(!same_secret(b"abc", b"abd"));
    assert!(!same_secret(b"abc", b"abcd"));
    assert!(!same_secret(b"", b"a"));
}

#[test]
fn a_browser_token_comes_from_the_query_or_the_cookie() {
    let q = |uri: &str| query_token(&uri.parse().unwrap());
    assert_eq!(q("/api/events?token=abc"), Some("abc".into()));
    assert_eq!(
        q("/api/events?x=1&token=a%2Db%20c+d"),
        Some("a-b c d".into())
    );
    // A malformed escape is kept as it is (and then fails the comparison).
    assert_eq!(q("/?token=ab%2"), Some("ab%2".into()));
    assert_eq!(q("/?token=ab%zz"), Some("ab%zz".into()));
    assert_eq!(q("/?tokens=abc"), None);
    assert_eq!(q("/?token"), None);
    assert_eq!(q("/api/status"), None);
    let mut h = axum::http::HeaderMap::new();
    assert_eq!(cookie_token(&h), None);
    h.append(
        "cookie",
        "a=1; allphotons_token=secret; b=2".parse().unwrap(),
    );
    assert_eq!(cookie_token(&h), Some("secret".into()));
    let mut h = axum::http::HeaderMap::new();
    h.append("cookie", "x_allphotons_token=no".parse().unwrap());
    h.append("cookie", "allphotons_token=yes".parse().unwrap());
    assert_eq!(cookie_token(&h), Some("yes".into()));
}

#[test]
fn the_snapshot_history_keeps_its_ends_and_stays_bounded() {
    use super::controller::{five_digits, History, HISTORY_POINTS};
    let snap = |photons: u64| allphotons_engine::acquire::live::Snapshot {
        photons,
        mu_a_per_mm: 0.01,
        mu_s_prime_per_mm: 1.0 + photons as f64 * 1e-6,
        mu_s_prime_sigma_per_mm: None,
        mu_a_sigma_per_mm: None,
        rows: 0,
        cols: 0,
        target: vec![],
        misfit: 0.0,
        updates: 0,
        latency_ms: 0.0,
        low_confidence: vec![],
        time_ps: vec![],
        curve: vec![],
        model_curve: vec![],
        time_averaged: vec![],
        frame_latency_ms: None,
        newest_frame_latency_ms: None,
    };
    let mut h = History::default();
    for p in 1..=2000u64 {
        h.push(&snap(p));
        assert!(h.photons.len() <= HISTORY_POINTS, "{}", h.photons.len());
        assert_eq!(h.photons.len(), h.mu_s_prime_per_mm.len());
        assert_eq!(h.photons.len(), h.mu_a_per_mm.len());
    }
    assert_eq!(h.photons.first(), Some(&1));
    assert_eq!(h.photons.last(), Some(&2000));
    assert!(h.photons.windows(2).all(|w| w[1] > w[0]));
    assert!(h.photons.len() > HISTORY_POINTS / 2);
    assert_eq!(h.mu_s_prime_per_mm.last(), Some(&(1.0 + 2000.0 * 1e-6)));

    assert_eq!(five_digits(123_456.7), 123_460.0);
    assert_eq!(five_digits(0.000_123_456_7), 0.000_123_46);
    assert_eq!(five_digits(-4.567_891_2), -4.5679);
    assert_eq!(five_digits(0.0), 0.0);
    assert_eq!(five_digits(5e-324), 5e-324);
    assert!(five_digits(f64::NAN).is_nan());
}

#[test]
fn request_bodies_are_parsed_strictly_and_name_the_field() {
    let r =
        parse_start(br#"{"duration_s": 0.5, "wavelength_nm": 628, "power_percent": 40}"#).unwrap();
    assert_eq!(r.duration.as_secs_f64(), 0.5);
    assert_eq!(r.exposure.as_secs_f64(), 50e-6);
    assert_eq!(r.photon_target, None);
    assert_eq!(r.mode, allphotons_drivers::codec::spad::Mode::Timing);
    let r = parse_start(
        br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "photon_target": 3e6,
            "exposure_us": 100, "mode": "counting"}"#,
    )
    .unwrap();
    assert_eq!(r.photon_target, Some(3_000_000));
    assert_eq!(r.exposure.as_secs_f64(), 100e-6);
    assert_eq!(r.mode, allphotons_drivers::codec::spad::Mode::Counting);
    let r = parse_start(
        br#"{"duration_s": 60, "wavelength_nm": 628, "power_percent": 40, "until": "mu-s-prime:2%"}"#,
    )
    .unwrap();
    assert_eq!(
        r.until.map(|u| u.to_string()).as_deref(),
        Some("mu-s-prime:2%")
    );
    let cases: [(&[u8], StatusCode, Option<&str>); 9] = [
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "x": 1}"#, StatusCode::BAD_REQUEST, Some("x")),
        (br#"{"duration_s": 1, "wavelength_nm": 628}"#, StatusCode::BAD_REQUEST, Some("power_percent")),
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "mode": "fast"}"#, StatusCode::BAD_REQUEST, Some("mode")),
        (br#"{"duration_s": 0, "wavelength_nm": 628, "power_percent": 40}"#, StatusCode::UNPROCESSABLE_ENTITY, Some("duration_s")),
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "photon_target": 2.5}"#, StatusCode::UNPROCESSABLE_ENTITY, Some("photon_target")),
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "exposure_us": -5}"#, StatusCode::UNPROCESSABLE_ENTITY, Some("exposure_us")),
        (b"[1, 2]", StatusCode::BAD_REQUEST, None),
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "until": "mu-s-prime:0%"}"#, StatusCode::UNPROCESSABLE_ENTITY, Some("until")),
        (br#"{"duration_s": 1, "wavelength_nm": 628, "power_percent": 40, "until": 2}"#, StatusCode::BAD_REQUEST, Some("until")),
    ];
    for (body, status, field) in cases {
        let e = parse_start(body).unwrap_err();
        assert_eq!(e.status, status, "{}: {e}", String::from_utf8_lossy(body));
        assert_eq!(
            e.field.as_deref(),
            field,
            "{}: {e}",
            String::from_utf8_lossy(body)
        );
        assert!(e.message.ends_with("nothing was changed"), "{e}");
    }
}

#[test]
fn engine_refusals_name_the_api_field() {
    let e = ApiError::from_acquire(&AcquireError::BadRequest {
        field: "exposure",
        what: "exposure (s)",
        value: 2.0,
        expected: "must be in (0, 1] (the duration)".into(),
    });
    assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(e.field.as_deref(), Some("exposure_us"));
    assert_eq!(
        e.message,
        "exposure_us = 2000000 is out of range: exposure (s) must be in (0, 1] (the duration); \
         nothing was changed"
    );
    let e = ApiError::from_acquire(&AcquireError::Interlock {
        state: "Open".into(),
    });
    assert_eq!(e.status, StatusCode::CONFLICT);
    assert!(e.message.contains("interlock is Open"));
}

#[test]
fn metrics_are_prometheus_text() {
    let status = Status {
        service: "running",
        rig: "built-in sim".into(),
        laser_emitting: Some(true),
        laser: LaserView {
            emitting: Some(true),
            reported_by: "simulated optics",
            interlock: Some("ok".into()),
            link: "ok",
        },
        devices: Vec::new(),
        acquiring: true,
        scanning: false,
        acquisition: Some(AcquisitionView {
            run_id: Some("r".into()),
            folder: None,
            state: "acquiring",
            reason: None,
            elapsed_s: 1.0,
            frames: 20_000,
            photons: 700_000,
            photons_outside_window: 0,
            dropped_frames: 3,
            photons_per_s: 7.5e5,
            request: serde_json::Value::Null,
            live: None,
            laser_emitting_after: None,
            stopped_by: None,
        }),
        totals: Totals {
            acquisitions_started: 2,
            acquisitions_finished: 1,
            frames: 30_000,
            photons: 900_000,
            dropped_frames: 3,
            recon_updates: 12,
            snapshots_published: 4,
            recon_latency_s: Some(0.05),
            recon_latency_sum_s: 0.25,
            ..Totals::default()
        },
    };
    let text = metrics::render(&status);
    for line in [
        "# TYPE allphotons_frames_total counter",
        "allphotons_frames_total 30000",
        "allphotons_photons_total 900000",
        "allphotons_photons_per_second 750000",
        "allphotons_dropped_frames_total 3",
        "allphotons_acquisitions_total{result=\"started\"} 2",
        "allphotons_acquisitions_total{result=\"finished\"} 1",
        "allphotons_acquisitions_total{result=\"aborted\"} 0",
        "allphotons_laser_emitting 1",
        "allphotons_acquiring 1",
        "# TYPE allphotons_recon_latency_seconds summary",
        "allphotons_recon_latency_seconds_sum 0.25",
        "allphotons_recon_latency_seconds_count 4",
        "allphotons_recon_last_latency_seconds 0.05",
    ] {
        assert!(text.lines().any(|l| l == line), "no {line:?} in\n{text}");
    }
    // Every sample line is `name[{labels}] value` with a HELP and TYPE before its family.
    for l in text.lines().filter(|l| !l.starts_with('#')) {
        let (name, value) = l.rsplit_once(' ').unwrap();
        assert!(value.parse::<f64>().is_ok(), "{l}");
        let family = name.split('{').next().unwrap();
        let family = family
            .strip_suffix("_sum")
            .or_else(|| family.strip_suffix("_count"))
            .unwrap_or(family);
        assert!(text.contains(&format!("# TYPE {family} ")), "{l}");
    }
}

/// The controller on the simulated rig without its optics probe, as it runs on hardware: the
/// laser's state comes from the laser's status between acquisitions and from the engine
/// during one.
#[test]
fn the_controller_reports_the_laser_from_its_status_and_the_engine_and_shuts_down_safely() {
    use std::time::{Duration, Instant};

    use allphotons_drivers::codec::spad::Mode;
    use tokio::sync::oneshot;

    use super::controller::{spawn, Command, Parts, QUEUE};
    use allphotons_engine::acquire::Request;

    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let (sim, template) = sim_without_live(&store);
    let optics = sim.optics.clone();
    let parts = Parts {
        rig: sim.rig,
        rig_name: "test".into(),
        setup: Box::new(move || template.setup().map_err(|e| e.to_string())),
        store_root: store.clone(),
        emission_probe: None,
        reopen_camera: None,
        reopen_source: None,
        stage: None,
        scan: None,
        no_scan: "no stage".into(),
    };
    let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
    let (published, thread) = spawn(parts, rx).unwrap();
    let status = || published.status.borrow().clone();
    let wait = |what: &str, pred: &dyn Fn(&Status) -> bool| {
        let t = Instant::now();
        loop {
            let s = status();
            if pred(&s) {
                return s;
            }
            assert!(t.elapsed() < Duration::from_secs(20), "{what}: {s:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    let s = status();
    assert_eq!(s.laser.reported_by, "laser status");
    assert_eq!(s.laser_emitting, Some(false));
    assert_eq!(s.laser.interlock.as_deref(), Some("ok"));

    let request = Request {
        duration: Duration::from_secs(20),
        photon_target: None,
        until: None,
        wavelength_nm: 628.0,
        power_percent: 40.0,
        exposure: Duration::from_micros(50),
        mode: Mode::Timing,
        photon_mode: false,
    };
    let start = |request: Request| {
        let (reply, answer) = oneshot::channel();
        tx.send(Command::Start {
            request: Box::new(request),
            echo: serde_json::json!({}),
            reply,
        })
        .unwrap();
        answer.blocking_recv().unwrap()
    };
    let started = start(request.clone()).unwrap();
    assert_eq!(
        std::path::PathBuf::from(&started.folder),
        store.join(&started.run_id)
    );
    let s = wait("acquiring", &|s| {
        s.acquisition.as_ref().is_some_and(|a| a.frames > 0)
    });
    assert_eq!(s.laser.reported_by, "acquisition engine");
    assert_eq!(s.laser_emitting, Some(true));
    assert!(optics.emission());
    assert_eq!(s.devices[0].state, "emitting");
    assert_eq!(s.devices[1].state, "streaming");
    let e = start(request).unwrap_err();
    assert_eq!(e.status, StatusCode::CONFLICT);

    let (reply, answer) = oneshot::channel();
    tx.send(Command::Abort { reply }).unwrap();
    let ended = answer.blocking_recv().unwrap().unwrap();
    assert_eq!(ended.state, "aborted");
    assert_eq!(ended.laser_emitting_after, Some(false));
    assert!(!optics.emission());
    let s = status();
    assert_eq!(s.laser.reported_by, "laser status");
    assert_eq!(s.laser_emitting, Some(false));
    assert!(!s.acquiring);
    assert_eq!(s.totals.acquisitions_aborted, 1);
    assert_eq!(s.totals.frames, ended.frames);

    let (reply, answer) = oneshot::channel();
    tx.send(Command::Shutdown {
        deadline: Instant::now() + Duration::from_secs(10),
        reply,
    })
    .unwrap();
    let report = answer.blocking_recv().unwrap();
    assert!(report.finalized);
    assert_eq!(report.laser_emitting_after, Some(false));
    thread.join().unwrap();
    assert_eq!(status().service, "stopped");
    // The controller is gone: its watch senders with it (event streams end).
    assert!(published.status.has_changed().is_err());
}

/// A camera whose link goes down mid-run: the run fails (interrupted, data kept), starts are
/// refused with 503 while the controller reopens the camera, and it is ready again after a
/// failed and a successful reopen.
#[test]
fn a_lost_camera_is_reopened_before_the_next_acquisition() {
    use std::time::{Duration, Instant};

    use allphotons_drivers::codec::spad::Mode;
    use allphotons_drivers::device::Instrument;
    use tokio::sync::oneshot;

    use super::controller::{spawn, Command, Parts, QUEUE, RECONNECT_EVERY};
    use allphotons_engine::acquire::Request;

    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let (sim, template) = sim_without_live(&store);
    sim.faults.disconnect_at_frame(2000);
    let (spec, optics, faults) = (
        sim.camera_spec.clone(),
        sim.optics.clone(),
        sim.faults.clone(),
    );
    let parts = Parts {
        rig: sim.rig,
        rig_name: "test".into(),
        setup: Box::new(move || template.setup().map_err(|e| e.to_string())),
        store_root: store.clone(),
        emission_probe: None,
        reopen_source: None,
        reopen_camera: Some(Box::new(move |attempt| {
            if attempt == 1 {
                return Err("still unplugged".into());
            }
            spec.reopen(&optics, &faults, attempt)
                .map(|c| Box::new(c) as Box<dyn Instrument>)
                .map_err(|e| e.to_string())
        })),
        stage: None,
        scan: None,
        no_scan: "no stage".into(),
    };
    let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
    let (published, thread) = spawn(parts, rx).unwrap();
    let status = || published.status.borrow().clone();
    let start = || {
        let (reply, answer) = oneshot::channel();
        tx.send(Command::Start {
            request: Box::new(Request {
                duration: Duration::from_secs(20),
                photon_target: None,
                until: None,
                wavelength_nm: 628.0,
                power_percent: 40.0,
                exposure: Duration::from_micros(50),
                mode: Mode::Timing,
                photon_mode: false,
            }),
            echo: serde_json::json!({}),
            reply,
        })
        .unwrap();
        answer.blocking_recv().unwrap()
    };
    start().unwrap();
    let t = Instant::now();
    while status().acquiring {
        assert!(t.elapsed() < Duration::from_secs(20));
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = status();
    let a = s.acquisition.clone().unwrap();
    // The API says what the manifest says (issue 13): the run was interrupted, not failed.
    assert_eq!(a.state, "interrupted");
    assert_eq!(a.frames, 2000);
    assert_eq!(a.laser_emitting_after, Some(false));
    assert_eq!(s.devices[1].state, "reconnecting");
    let e = start().unwrap_err();
    assert_eq!(e.status, StatusCode::SERVICE_UNAVAILABLE);
    assert!(e.message.contains("the camera is disconnected"), "{e}");
    // The first reopen fails, the second (one RECONNECT_EVERY later) succeeds.
    while status().devices[1].state != "ready" {
        assert!(t.elapsed() < RECONNECT_EVERY * 10, "{:?}", status());
        std::thread::sleep(Duration::from_millis(10));
    }
    let started = start().unwrap();
    assert_ne!(Some(started.run_id), a.run_id);
    let (reply, answer) = oneshot::channel();
    tx.send(Command::Shutdown {
        deadline: Instant::now() + Duration::from_secs(10),
        reply,
    })
    .unwrap();
    let report = answer.blocking_recv().unwrap();
    assert!(report.finalized);
    assert_eq!(report.acquisition.unwrap().state, "aborted");
    assert_eq!(report.laser_emitting_after, Some(false));
    thread.join().unwrap();
}
