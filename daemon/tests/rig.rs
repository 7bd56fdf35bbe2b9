//! `allphotons serve --config rig.toml` on a mixed rig: the real SuperK driver on the NKT
//! emulator's pty (`allphotons emulate nkt`, its own process) beside the simulated camera.
//!
//! The unforgivable bug is a laser left emitting: SIGKILL the daemon mid-acquisition and the
//! emulated laser must switch emission off by its own watchdog (armed at 2 s by the engine)
//! within the watchdog period plus a margin. A normal end, an abort and SIGTERM must leave it
//! off without the watchdog.
//!
//! One lock serialises the tests: each starts an emulator and a daemon with a paced camera.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

static SERIAL: Mutex<()> = Mutex::new(());
mod common;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");
/// The watchdog the acquisition engine arms (`acquire::WATCHDOG`).
const WATCHDOG_S: f64 = 2.0;

/// An `allphotons emulate nkt` process and the lines it prints after the pty path.
struct Emulate {
    child: Child,
    lines: Receiver<(Instant, String)>,
    path: String,
}

impl Emulate {
    fn start() -> Self {
        Self::device("nkt")
    }

    fn device(name: &str) -> Self {
        let mut child = Command::new(BIN)
            .args(["emulate", name])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                if tx.send((Instant::now(), l)).is_err() {
                    break;
                }
            }
        });
        let (_, path) = lines.recv_timeout(Duration::from_secs(20)).unwrap();
        assert!(path.starts_with("/dev/"), "{path}");
        Emulate { child, lines, path }
    }

    fn next(&self, limit: Duration) -> (Instant, String) {
        self.lines
            .recv_timeout(limit)
            .expect("a state line from the emulator")
    }
}

impl Drop for Emulate {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Daemon {
    child: Child,
    base: String,
    log: std::path::PathBuf,
}

impl Daemon {
    fn start(dir: &Path, laser_port: &str) -> Self {
        Self::with(dir, laser_port, "")
    }

    /// `extra` is appended to the rig file (a stage, say).
    fn with(dir: &Path, laser_port: &str, extra: &str) -> Self {
        let (child, base, log) = common::serve_with_laser_on(dir, laser_port, extra);
        Daemon { child, base, log }
    }

    fn call(&self, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(30)))
            .build()
            .into();
        let url = format!("{}{path}", self.base);
        let r = match (method, body) {
            ("GET", _) => agent.get(&url).call(),
            (_, b) => agent
                .post(&url)
                .header("Content-Type", "application/json")
                .send(b.unwrap_or(json!({})).to_string()),
        };
        let mut r = r.unwrap();
        let code = r.status().as_u16();
        (
            code,
            serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap(),
        )
    }

    fn status(&self) -> Value {
        self.call("GET", "/api/status", None).1
    }

    fn wait_status(&self, pred: impl Fn(&Value) -> bool) -> Value {
        let t = Instant::now();
        loop {
            let s = self.status();
            if pred(&s) {
                return s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "status never matched: {s}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn start_acquisition(&self, seconds: f64) -> Value {
        let (code, v) = self.call(
            "POST",
            "/api/acquisitions",
            Some(json!({"duration_s": seconds, "wavelength_nm": 628, "power_percent": 40})),
        );
        assert_eq!(code, 201, "{v}");
        v
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn sigkill_of_the_daemon_mid_acquisition_leaves_the_laser_to_its_watchdog() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let emu = Emulate::start();
    let mut d = Daemon::start(tmp.path(), &emu.path);
    let s = d.status();
    assert_eq!(
        s["devices"][0]["identity"],
        "NKT SuperK at 0x0F + SELECT RF driver at 0x10 (mirrored into the simulated camera's optics)"
    );
    assert_eq!(s["laser"]["reported_by"], "laser status");
    d.start_acquisition(30.0);
    let (_, on) = emu.next(Duration::from_secs(20));
    assert_eq!(on, "emission on");
    // The simulated camera sees the emulated laser's light.
    let s = d.wait_status(|s| s["acquisition"]["photons"].as_u64().unwrap_or(0) > 10_000);
    assert_eq!(s["laser_emitting"], true);
    assert_eq!(s["laser"]["reported_by"], "acquisition engine");
    let killed = Instant::now();
    d.signal("-KILL");
    d.child.wait().unwrap();
    let (when, off) = emu.next(Duration::from_secs(10));
    let after = when.duration_since(killed).as_secs_f64();
    assert_eq!(off, "emission off (watchdog)");
    // Fed at most one status period (250 ms) plus a request before the kill; tripped once the
    // 2 s interval has passed, seen by the emulator's 20 ms state poll.
    assert!(
        (WATCHDOG_S - 0.5..=WATCHDOG_S + 1.0).contains(&after),
        "emission off {after:.3} s after SIGKILL (watchdog {WATCHDOG_S} s)"
    );
    // A fresh client reads emission off from the emulator.
    let o = Command::new(BIN)
        .args(["laser", "--port", &emu.path, "status", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let st: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(st["emission"], false);
}

#[test]
fn normal_end_abort_and_sigterm_leave_the_emulated_laser_off_without_the_watchdog() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let emu = Emulate::start();
    let mut d = Daemon::start(tmp.path(), &emu.path);
    let limit = Duration::from_secs(20);

    // Normal end.
    let first = d.start_acquisition(0.3);
    assert_eq!(emu.next(limit).1, "emission on");
    assert_eq!(emu.next(limit).1, "emission off");
    let s = d.wait_status(|s| s["acquisition"]["state"] == "finished");
    assert_eq!(s["acquisition"]["run_id"], first["run_id"]);
    assert_eq!(s["acquisition"]["laser_emitting_after"], false);
    assert!(
        s["acquisition"]["photons"].as_u64().unwrap() > 10_000,
        "{s}"
    );

    // Abort.
    d.start_acquisition(30.0);
    assert_eq!(emu.next(limit).1, "emission on");
    let (code, v) = d.call("POST", "/api/acquisitions/current/abort", None);
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["state"], "aborted");
    assert_eq!(v["laser_emitting_after"], false);
    assert_eq!(emu.next(limit).1, "emission off");
    let s = d.wait_status(|s| s["laser"]["reported_by"] == "laser status");
    assert_eq!(s["laser_emitting"], false);

    // SIGTERM mid-acquisition: finalized, emission off, exit 0.
    d.start_acquisition(30.0);
    assert_eq!(emu.next(limit).1, "emission on");
    d.signal("-TERM");
    let (t, off) = emu.next(limit);
    assert_eq!(off, "emission off");
    let status = d.child.wait().unwrap();
    assert!(status.success(), "{status}");
    let log = std::fs::read_to_string(&d.log).unwrap();
    assert!(log.contains("\"laser_after\":\"off\""), "{log}");
    // Nothing more from the emulator: no watchdog trip follows.
    std::thread::sleep(Duration::from_secs_f64(WATCHDOG_S + 0.5));
    assert!(emu.lines.try_recv().is_err(), "a line after {t:?}");
}

#[test]
fn an_apt_stage_on_its_port_is_opened_through_the_driver_and_scans_with_it_are_refused() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let laser = Emulate::start();
    let stage = Emulate::device("apt");
    let stage_rig = format!(
        "[devices.stage]\ndriver = \"apt\"\nport = \"{}\"\n\
         [stage]\nx_limits = [0.0, 50.0]\nz_limits = [0.0, 25.0]\n",
        stage.path
    );
    let d = Daemon::with(tmp.path(), &laser.path, &stage_rig);
    let s = d.status();
    assert_eq!(s["devices"][2]["role"], "stage");
    assert_eq!(s["devices"][2]["state"], "ready");
    let identity = s["devices"][2]["identity"].as_str().unwrap();
    assert!(
        identity.starts_with("Thorlabs ") && identity.ends_with("(2 axes)"),
        "{identity}"
    );
    let (code, v) = d.call(
        "POST",
        "/api/scans",
        Some(json!({"x_mm": [10, 20, 2], "z_mm": [5, 10, 2]})),
    );
    assert_eq!(code, 503, "{v}");
    assert!(
        v["error"].as_str().unwrap().starts_with(
            "this rig cannot scan: devices.stage (driver \"apt\") is a hardware stage"
        ),
        "{v}"
    );
    let (_, v) = d.call("GET", "/api/scans", None);
    assert_eq!(v["scans"], json!([]));
}

/// A `spad-usb` camera and an LMM5 that are not plugged in: `serve` names the camera it looked
/// for (by id and serial) and opens nothing else; an LMM5 beside an answering SuperK is named
/// by the ids the registry lists for it. (With the devices present the same assembly is driven through the
/// service's controller on emulated buses: `service/tests/usb_devices.rs`.)
#[test]
fn serve_names_the_usb_camera_and_the_hid_combiner_it_could_not_find() {
    let tmp = tempfile::tempdir().unwrap();
    let refused = |name: &str, text: &str| {
        let rig = tmp.path().join(name);
        std::fs::write(&rig, text).unwrap();
        let o = Command::new(BIN)
            .args(["serve", "--listen", "127.0.0.1:0", "--config"])
            .arg(&rig)
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(
            o.stdout.is_empty(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let err = refused(
        "spad.toml",
        "[devices.spad]\ndriver = \"spad-usb\"\nid = \"1209:0001\"\nserial = \"NOT-HERE\"\n\
         [devices.laser]\ndriver = \"sim\"\n",
    );
    // Found nothing, or (a container without USB) no USB stack at all: either way, named.
    assert!(
        err.contains("devices.spad: no USB device with id 1209:0001 serial NOT-HERE found")
            || err.contains("devices.spad: no USB devices available (libusb could not initialise"),
        "{err}"
    );
    // The SuperK answers (the NKT emulator); the combiner beside it is not plugged in.
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let emu = Emulate::start();
    let err = refused(
        "lmm5.toml",
        &format!(
            "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"superk\"\n\
             port = \"{}\"\n[devices.aotf]\ndriver = \"lmm5\"\nlines_nm = [640.0]\n",
            emu.path
        ),
    );
    // hidapi finds no such device, or (no hidraw in a container) no HID stack at all.
    assert!(
        err.contains("devices.aotf: no HID device with id 1bdb:0300 or 1428:0300 found")
            || err.contains("devices.aotf: no HID devices available ("),
        "{err}"
    );
}
