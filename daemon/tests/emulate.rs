//! `allphotons emulate` with the manual-control commands driving it through its pty, as an
//! operator or a test rig would: the emulator process reports its device state on stdout, the
//! client commands report theirs in JSON.
//!
//! The tests take one lock: each starts an emulator process with a pty and a client process
//! against it, and they are cheaper one at a time on a small machine.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

#[path = "common/reliability.rs"]
mod reliability;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

fn allphotons(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("binary runs")
}

fn json(o: &Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("one JSON object on stdout")
}

/// An `allphotons emulate` process and the lines it prints.
struct Emulate {
    child: Child,
    lines: Receiver<String>,
    path: String,
}

impl Emulate {
    fn start(args: &[&str]) -> Self {
        let mut child = Command::new(BIN)
            .arg("emulate")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("emulate starts");
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let path = lines
            .recv_timeout(Duration::from_secs(20))
            .expect("the pty path as the first line");
        assert!(path.starts_with("/dev/"), "{path}");
        Emulate { child, lines, path }
    }

    /// The next state line (at most 20 s away).
    fn next(&self) -> String {
        self.lines
            .recv_timeout(Duration::from_secs(20))
            .expect("a state line from the emulator")
    }

    /// Sends SIGTERM and checks the emulator leaves with exit code 0.
    fn terminate(mut self) {
        signal(self.child.id(), "-TERM");
        let status = self.child.wait().unwrap();
        assert!(status.success(), "emulate exit {status:?}");
    }
}

impl Drop for Emulate {
    fn drop(&mut self) {
        // A failed test must not leave an emulator running.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

#[test]
fn laser_on_for_half_a_second_leaves_emission_off_in_the_emulator() {
    let _g = serial();
    let emu = Emulate::start(&["nkt"]);
    let p = emu.path.as_str();
    let v = json(&allphotons(&[
        "laser", "--port", p, "on", "--for", "0.5", "--json",
    ]));
    assert_eq!(v["emission"], false);
    assert_eq!(v["requested_s"], 0.5);
    assert!(v["interrupted"].is_null());
    let held = v["held_s"].as_f64().unwrap();
    assert!(held >= 0.5, "held {held} s");
    assert_eq!(emu.next(), "emission on");
    assert_eq!(emu.next(), "emission off");
    // The emulator's own state, read back by another client.
    let st = json(&allphotons(&["laser", "--port", p, "status", "--json"]));
    assert_eq!(st["emission"], false);
    assert_eq!(st["interlock"], "ok");
    assert_eq!(st["watchdog_s"], 3, "armed on connect");
    assert_eq!(st["status_bits"], 0);
    emu.terminate();
}

#[test]
fn power_aotf_and_stage_commands_read_back_what_they_set() {
    let _g = serial();
    let emu = Emulate::start(&["nkt"]);
    let p = emu.path.as_str();
    let v = json(&allphotons(&[
        "laser", "--port", p, "power", "40", "--json",
    ]));
    assert_eq!(v["power_percent"], 40.0);
    let v = json(&allphotons(&[
        "aotf",
        "--port",
        p,
        "set",
        "--channel",
        "0",
        "--wavelength-nm",
        "628",
        "--amplitude",
        "80",
        "--json",
    ]));
    assert_eq!(v["wavelength_nm"], 628.0);
    assert_eq!(v["crystal_nm"], serde_json::json!([500.0, 900.0]));
    let st = json(&allphotons(&["laser", "--port", p, "status", "--json"]));
    assert_eq!(st["power_percent"], 40.0);
    // Outside the crystal: refused by the driver, named, non-zero exit.
    let o = allphotons(&[
        "aotf",
        "--port",
        p,
        "set",
        "--channel",
        "0",
        "--wavelength-nm",
        "950",
        "--amplitude",
        "80",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("SELECT AOTF on {p}, channel 0"))
            && err.contains("wavelength (nm) = 950 is outside [500, 900]"),
        "{err}"
    );
    emu.terminate();

    for dialect in ["apt", "zaber"] {
        let emu = Emulate::start(&[dialect, "--velocity-mm-s", "25"]);
        let p = emu.path.as_str();
        let args = |extra: &[&'static str]| {
            let mut v = vec!["stage", "--port", p, "--dialect", dialect, "--json"];
            v.extend_from_slice(extra);
            v
        };
        let v = json(&allphotons(&args(&["home"])));
        assert_eq!(v["position_mm"], serde_json::json!([0.0, 0.0]), "{dialect}");
        let v = json(&allphotons(&args(&["move", "12.5", "3"])));
        let pos: Vec<f64> = serde_json::from_value(v["position_mm"].clone()).unwrap();
        // One count / microstep at most from the target.
        assert!(
            (pos[0] - 12.5).abs() < 1e-4 && (pos[1] - 3.0).abs() < 1e-4,
            "{dialect} {pos:?}"
        );
        let w = json(&allphotons(&args(&["where"])));
        assert_eq!(w["position_mm"], v["position_mm"], "{dialect}");
        let o = allphotons(&args(&["move", "60"]));
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("refused before sending") && err.contains("= 60 is outside [0, 50]"),
            "{dialect}: {err}"
        );
        // A scale of 0 is refused before the port is opened (it moved to 0 and printed
        // `x = NaN mm` with exit 0 before issue 13).
        let o = allphotons(&args(&["--counts-per-mm", "0", "move", "10"]));
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        let controller = if dialect == "apt" { "KDC101" } else { "Zaber" };
        assert!(
            err.contains("--counts-per-mm 0") && err.contains(controller) && !err.contains("NaN"),
            "{dialect}: {err}"
        );
        // Twice the true scale drives the axis into the end of travel at 50 mm, where it
        // reads back 25 mm of the commanded 30: a non-zero exit naming both.
        let cpm = if dialect == "apt" {
            "69109.92"
        } else {
            "41994.75"
        };
        let o = allphotons(&args(&["--counts-per-mm", cpm, "move", "30"]));
        assert!(!o.status.success(), "{dialect}: exit 0");
        let err = String::from_utf8_lossy(&o.stderr);
        // The APT controller drives into its end of travel and the read-back misses the
        // target; a Zaber device refuses a target past its travel limit itself (BADDATA).
        let expected = if dialect == "apt" {
            "reached 25.0000 mm, commanded 30.0000 mm (tolerance 0.005 mm)"
        } else {
            "BADDATA"
        };
        assert!(
            err.contains("axis x") && err.contains(expected),
            "{dialect}: {err}"
        );
        assert!(o.stdout.is_empty(), "{dialect}: printed a position");
        emu.terminate();
    }
}

#[test]
fn ctrl_c_during_laser_on_switches_emission_off() {
    let _g = serial();
    let emu = Emulate::start(&["nkt"]);
    let child = Command::new(BIN)
        .args(["laser", "--port", &emu.path, "on", "--for", "60", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert_eq!(emu.next(), "emission on");
    signal(child.id(), "-INT");
    let o = child.wait_with_output().unwrap();
    let v = json(&o);
    assert_eq!(v["interrupted"], "SIGINT");
    assert_eq!(v["emission"], false);
    assert!(v["held_s"].as_f64().unwrap() < 60.0);
    assert_eq!(emu.next(), "emission off");
    emu.terminate();
}

#[test]
fn a_lost_link_during_laser_on_fails_and_the_watchdog_switches_emission_off() {
    let _g = serial();
    // connect (requests 1-5), emission on (6-8: interlock, watchdog, emission), then status
    // polls of two reads each: the fourth read after emission on pulls the cable.
    let emu = Emulate::start(&["nkt", "--faults", "disconnect@12"]);
    let o = allphotons(&[
        "laser",
        "--port",
        &emu.path,
        "--watchdog-s",
        "1",
        "on",
        "--for",
        "30",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("lost the laser on {}", emu.path))
            && err.contains("device disconnected"),
        "{err}"
    );
    assert_eq!(emu.next(), "emission on");
    assert_eq!(emu.next(), "disconnected");
    assert_eq!(emu.next(), "emission off (watchdog)");
    emu.terminate();
}

#[test]
fn bad_fault_specifications_and_missing_ports_are_named() {
    let o = allphotons(&["emulate", "nkt", "--faults", "melt@2"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown kind \"melt\""));
    let o = allphotons(&["laser", "status"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--port is required"));
    let o = allphotons(&["laser", "--port", "/dev/allphotons-no-such-port", "status"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("cannot open the laser's port /dev/allphotons-no-such-port"),
        "{err}"
    );
}

#[test]
fn the_emulator_keeps_serving_after_its_reader_closes_stdout() {
    let _g = serial();
    let mut child = Command::new(BIN)
        .args(["emulate", "nkt"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut path = String::new();
    {
        let mut out = BufReader::new(child.stdout.take().unwrap());
        out.read_line(&mut path).unwrap();
    } // the read end closes here: the emulator's state lines now fail to write
    let path = path.trim().to_string();
    let v = json(&allphotons(&[
        "laser", "--port", &path, "on", "--for", "0.3", "--json",
    ]));
    assert_eq!(v["emission"], false);
    let st = json(&allphotons(&["laser", "--port", &path, "status", "--json"]));
    assert_eq!(st["emission"], false);
    signal(child.id(), "-TERM");
    assert!(child.wait().unwrap().success());
}

#[test]
fn a_laser_that_refuses_is_not_reported_as_a_laser_that_is_silent() {
    let _g = serial();
    // The first request of the connect (the module type) is answered with a NACK: something
    // answers on the port, so the error must say so, not "no SuperK answering".
    let emu = Emulate::start(&["nkt", "--faults", "nack@1"]);
    let o = allphotons(&["laser", "--port", &emu.path, "status"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("a device on {} answered but refused", emu.path))
            && !err.contains("no NKT SuperK answering"),
        "{err}"
    );
    drop(emu);
    // Silence is still silence: a stalled emulator times out and is named as not answering.
    let emu = Emulate::start(&["nkt", "--faults", "stall:5@1"]);
    let o = allphotons(&["laser", "--port", &emu.path, "status"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("no NKT SuperK answering on {}", emu.path)),
        "{err}"
    );
}

/// Every fault the emulator can inject, aimed at requests across connect, emission on and
/// the status polls of `laser on --for`: whatever the command reports, emission is off when
/// it has ended, at the latest when the laser's watchdog (1 s here) has run out.
#[test]
fn no_injected_fault_leaves_emission_on() {
    let _g = serial();
    let kinds = ["drop", "corrupt", "busy", "nack", "stall:1.5", "disconnect"];
    // CI aims at one request in each phase; the reliability run at every request up to 20.
    let positions: Vec<u32> = match reliability::scale() {
        1 => vec![3, 7, 10],
        s => (1..=(3 * s).min(20)).collect(),
    };
    let (mut tried, mut held, mut failed_cleanly) = (0u64, 0u64, 0u64);
    for kind in kinds {
        for &n in &positions {
            let emu = Emulate::start(&["nkt", "--faults", &format!("{kind}@{n}")]);
            let o = allphotons(&[
                "laser",
                "--port",
                &emu.path,
                "--watchdog-s",
                "1",
                "on",
                "--for",
                "0.3",
                "--json",
            ]);
            assert_ne!(
                o.status.code(),
                Some(101),
                "{kind}@{n}: the command panicked"
            );
            let err = String::from_utf8_lossy(&o.stderr).into_owned();
            if o.status.success() {
                let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
                assert_eq!(v["emission"], false, "{kind}@{n}: {v}");
            } else {
                // A failure names the port it happened on.
                assert!(err.contains(&emu.path), "{kind}@{n}: {err}");
                failed_cleanly += 1;
            }
            // The emulator's state lines until it has been quiet for 2.5 s (watchdog 1 s).
            let mut emitting = false;
            let mut lines = Vec::new();
            while let Ok(l) = emu.lines.recv_timeout(Duration::from_millis(2500)) {
                if l.starts_with("emission on") {
                    emitting = true;
                } else if l.starts_with("emission off") {
                    emitting = false;
                }
                lines.push(l);
            }
            assert!(
                !emitting,
                "{kind}@{n}: emission left on; emulator said {lines:?}; client said {err}"
            );
            tried += 1;
            held += 1;
        }
    }
    reliability::record(
        "laser emission off after an injected serial fault (`laser on --for`, emulated SuperK)",
        "fault",
        tried,
        held,
        &format!(
            "{} kinds x {} request positions; {failed_cleanly} ended in an error naming the port",
            kinds.len(),
            positions.len()
        ),
    );
}
