//! The PF32 path end to end through the dynamic loader: the simulated PF32 library
//! (`allphotons-pf32-sim`, a cdylib with the vendor's C ABI, built with this test), a rig
//! file names it (`[devices.spad] driver = "pf32"`, `library = "<path>"`), and `allphotons
//! serve --config` opens the camera through it, exactly as it would the vendor's library.
//! Faults are the library's own (its environment variables): a frame gap, a mid-run failure,
//! no camera; a missing library and a library without the PF32 symbols are named.
//!
//! The daemons run one test at a time (`SERIAL`), as in `serve.rs`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;
use common::{agent, call};

static SERIAL: Mutex<()> = Mutex::new(());

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

/// The simulated library's path. The daemon depends, through `allphotons-studies`, on
/// `allphotons-pf32-sim` (the in-process baseline of `bench ingest --pf32-library`), so the
/// build of this test already made its cdylib beside the test binary (`target/<profile>/deps`),
/// with this build's features; only where it is missing is it built here, with cargo's own
/// artifact messages naming the file.
fn library() -> &'static Path {
    static LIB: OnceLock<PathBuf> = OnceLock::new();
    LIB.get_or_init(|| {
        let beside = std::env::current_exe()
            .ok()
            .and_then(|exe| exe.parent().map(Path::to_path_buf))
            .map(|deps| deps.join(shared_library_name()));
        if let Some(lib) = beside.filter(|p| p.is_file()) {
            return lib;
        }
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let profile = if cfg!(debug_assertions) {
            "test"
        } else {
            "release"
        };
        let out = Command::new(cargo)
            .args([
                "build",
                "-p",
                "allphotons-pf32-sim",
                "--locked",
                "--profile",
            ])
            .arg(profile)
            .args(["--message-format", "json-render-diagnostics"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("cargo runs");
        assert!(
            out.status.success(),
            "building the simulated PF32 library failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        text.lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .filter(|m| m["reason"] == "compiler-artifact")
            .filter(|m| m["target"]["name"] == "allphotons_pf32_sim")
            .flat_map(|m| m["filenames"].as_array().cloned().unwrap_or_default())
            .filter_map(|f| f.as_str().map(PathBuf::from))
            .find(|p| {
                p.extension()
                    .is_some_and(|e| e == "so" || e == "dll" || e == "dylib")
            })
            .unwrap_or_else(|| panic!("no shared library among cargo's artifacts:\n{text}"))
    })
}

/// `[devices.spad] driver = "pf32"` on `library`, a simulated laser, the store in `dir/runs`.
/// The simulated library's file name on this platform (`liballphotons_pf32_sim.so`, ...).
fn shared_library_name() -> String {
    format!(
        "{}allphotons_pf32_sim{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )
}

fn rig_file(dir: &Path, library: &str) -> PathBuf {
    let rig = dir.join("rig.toml");
    std::fs::write(
        &rig,
        format!(
            "[devices.spad]\ndriver = \"pf32\"\nlibrary = {library:?}\n\
             [devices.laser]\ndriver = \"sim\"\n\
             [storage]\nfolder = {:?}\n[api]\nlisten = \"127.0.0.1:0\"\n",
            dir.join("runs").display().to_string()
        ),
    )
    .unwrap();
    rig
}

struct Daemon {
    child: Child,
    base: String,
    log: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Daemon {
    /// `serve --config` on the simulated library with the library's environment `env`.
    fn start(env: &[(&str, &str)]) -> Daemon {
        let tmp = tempfile::tempdir().unwrap();
        let rig = rig_file(tmp.path(), library().to_str().unwrap());
        let log = tmp.path().join("serve.log");
        let mut cmd = Command::new(BIN);
        cmd.args(["serve", "--config"])
            .arg(&rig)
            .args(["--log-format", "json"]);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let (child, base) = common::spawn_listening(cmd, &log);
        Daemon {
            child,
            base,
            log,
            _tmp: tmp,
        }
    }

    fn get(&self, path: &str) -> (u16, Value) {
        call(agent().get(&format!("{}{path}", self.base)).call())
    }

    fn post(&self, path: &str, body: &str) -> (u16, Value) {
        call(
            agent()
                .post(&format!("{}{path}", self.base))
                .header("Content-Type", "application/json")
                .send(body),
        )
    }

    fn wait_status(&self, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let t = Instant::now();
        loop {
            let (_, s) = self.get("/api/status");
            if pred(&s) {
                return s;
            }
            assert!(
                t.elapsed() < limit,
                "status never matched: {s}; log: {}",
                std::fs::read_to_string(&self.log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Starts an acquisition and waits for it to end in `state`; returns (status, manifest).
    fn acquire(&self, seconds: f64, state: &str) -> (Value, Value) {
        let body = json!({"duration_s": seconds, "wavelength_nm": 628.0, "power_percent": 40.0});
        let (code, started) = self.post("/api/acquisitions", &body.to_string());
        assert_eq!(code, 201, "{started}");
        let s = self.wait_status(Duration::from_secs(30), |s| {
            s["acquisition"]["run_id"] == started["run_id"] && s["acquisition"]["state"] == state
        });
        let folder = PathBuf::from(started["folder"].as_str().unwrap());
        let m = std::fs::read_to_string(folder.join("manifest.json")).unwrap();
        (s, serde_json::from_str(&m).unwrap())
    }

    fn stop(mut self) {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
        let status = self.child.wait().unwrap();
        assert!(status.success(), "{status}");
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `serve --config` on `library` with `env`, expected to refuse: its stderr.
fn refused(library: &str, env: &[(&str, &str)]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let rig = rig_file(tmp.path(), library);
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--config"]).arg(&rig);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let o = cmd.output().unwrap();
    assert!(!o.status.success());
    assert!(
        o.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn the_daemon_acquires_and_reconstructs_through_the_simulated_pf32_library() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[]);
    let lib = library().display().to_string();
    let (_, s) = d.get("/api/status");
    assert_eq!(
        s["devices"][1]["identity"].as_str(),
        Some(format!("Photon Force PF32 SIM-PF32-0001 (library {lib})").as_str()),
        "{s}"
    );
    let (s, m) = d.acquire(0.5, "finished");
    assert_eq!(m["state"], "finished");
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    let frames = m["counters"]["frames"].as_u64().unwrap();
    // 0.5 s of 50 us frames, paced by the library in real time: at least 90 % of the
    // duration's 10 000 frames, and no more than the run's wall time (start to stop, which
    // includes the stop's latency) holds, plus the two 32-frame batches in flight.
    let wall_ms = m["stopped_unix_ms"].as_u64().unwrap() - m["started_unix_ms"].as_u64().unwrap();
    assert!(
        frames >= 9_000 && frames <= wall_ms * 20 + 64,
        "{frames} frames in {wall_ms} ms"
    );
    assert_eq!(m["counters"]["dropped_frames"], 0);
    let photons = m["counters"]["photons"].as_u64().unwrap();
    assert!(photons > 100_000, "{photons}");
    assert_eq!(
        m["devices"]["camera"],
        format!("Photon Force PF32 SIM-PF32-0001 (library {lib})")
    );
    // The reconstruction of the run, from the frames the library served.
    let run_id = m["run_id"].as_str().unwrap();
    let (code, report) = d.get(&format!("/api/runs/{run_id}/report/result.json"));
    assert_eq!(code, 200, "{report}");
    assert_eq!(report["photons"].as_f64(), Some(photons as f64));
    let mu_s = report["mu_s_prime_per_mm"].as_f64().unwrap();
    let sigma = report["mu_s_prime_sigma_per_mm"].as_f64().unwrap();
    // The shipped slab's mu_s' is 1/mm; the report's full-slab model reads this masked slab
    // 14-17 % high (README, "where it fails"), the run's counting noise adds its 1-sigma.
    assert!(
        sigma > 0.0 && (1.14 - 4.0 * sigma..=1.17 + 4.0 * sigma).contains(&mu_s),
        "mu_s' {mu_s} +- {sigma}"
    );
    d.stop();
}

#[test]
fn a_frame_gap_the_library_injects_is_counted_as_dropped_frames() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let d = Daemon::start(&[("ALLPHOTONS_PF32_SIM_GAP", "2000:7")]);
    let (s, m) = d.acquire(0.3, "finished");
    assert_eq!(m["counters"]["dropped_frames"], 7, "{m}");
    assert_eq!(s["acquisition"]["dropped_frames"], 7, "{s}");
    d.stop();
}

#[test]
fn a_library_failing_mid_run_ends_the_run_with_the_laser_off_and_the_frames_kept() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // 4000 frames of 50 us (0.2 s) into a 20 s run; the engine reads 32 frames per call, so
    // the failing call is the 126th and the first 4000 frames are kept whole.
    let d = Daemon::start(&[("ALLPHOTONS_PF32_SIM_FAIL_AT", "4000")]);
    let (s, m) = d.acquire(20.0, "interrupted");
    let a = &s["acquisition"];
    let reason = a["reason"].as_str().unwrap();
    assert!(reason.contains("camera: reading frames"), "{reason}");
    assert!(
        reason.contains(&format!(
            "PF32 getNextFrames_short failed through \"{}\" and getLinkStatus reads disconnected (0)",
            library().display()
        )),
        "{reason}"
    );
    assert_eq!(a["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(m["state"], "interrupted");
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(m["counters"]["frames"].as_u64(), Some(4000));
    assert!(m["counters"]["photons"].as_u64().unwrap() > 0);
    // The camera is constructed again through the library (a replug) and the next run works.
    d.wait_status(Duration::from_secs(20), |s| {
        s["devices"][1]["state"] == "ready"
    });
    let (_, m) = d.acquire(0.3, "finished");
    assert!(m["counters"]["photons"].as_u64().unwrap() > 0);
    d.stop();
}

#[test]
fn a_missing_library_a_library_without_the_symbols_and_no_camera_each_say_so() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let err = refused("/nonexistent/libPF32_API.so", &[]);
    assert!(
        err.contains(
            "devices.spad: cannot load the PF32 library \"/nonexistent/libPF32_API.so\" ("
        ),
        "{err}"
    );
    assert!(
        err.contains(
            "); install Photon Force's PF32 SDK (its PF32_API library with Opal Kelly's \
             okFrontPanel beside it) or point [devices.spad] library at it"
        ),
        "{err}"
    );
    // A real shared library that is not the PF32 API: the C library.
    if cfg!(target_os = "linux") {
        let err = refused("libc.so.6", &[]);
        assert!(
            err.contains("devices.spad: the library \"libc.so.6\" has no symbol PF32_construct ("),
            "{err}"
        );
        assert!(
            err.contains("so it is not Photon Force's PF32 API; install"),
            "{err}"
        );
    }
    let lib = library().display().to_string();
    let err = refused(&lib, &[("ALLPHOTONS_PF32_SIM_CAMERA", "absent")]);
    assert!(
        err.contains(&format!(
            "devices.spad: no PF32 camera found through \"{lib}\" (getLinkStatus: disconnected \
             = 0); connect the camera's USB cable and power it on"
        )),
        "{err}"
    );
}
