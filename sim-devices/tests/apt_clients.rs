//! Third-party Thorlabs clients against the APT emulator's pty: pylablib's `KinesisMotor`
//! (standalone and rack mode) and thorlabs_apt_device's `KDC101` and `BBD20x` open the pty,
//! read the controller's info and status, home, move and read parameters back
//! (`scripts/apt_clients.py` does the driving; each case runs it against a fresh emulator
//! in this process).
//!
//! The clients are Python packages, so the test needs a Python environment with `pylablib`,
//! `thorlabs-apt-device` and `pyserial`: `scripts/apt-clients.sh --venv` makes one in `.venv` at
//! the workspace root (from PyPI). `ALLPHOTONS_APT_PYTHON` names another interpreter. Without
//! one the test prints a loud SKIPPED banner and passes, so `cargo test` needs only Rust;
//! `ALLPHOTONS_REQUIRE_APT_CLIENTS=1` turns a skip into a failure.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use allphotons_sim_devices::emu::apt::{AptConfig, AptEmulator};
use allphotons_sim_devices::emu::stage::{StageModel, StageModelConfig};
use allphotons_sim_devices::emu::{Emulator, Faults, Traffic};

/// pty pair creation is not thread-safe: one emulator at a time.
static PTY: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    PTY.lock().unwrap_or_else(|p| p.into_inner())
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
        .to_path_buf()
}

/// The interpreter with the clients, or why there is none.
fn python() -> Result<PathBuf, String> {
    let py = match std::env::var_os("ALLPHOTONS_APT_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => root().join(".venv/bin/python"),
    };
    if !py.exists() {
        return Err(format!("no Python environment at {}", py.display()));
    }
    let out = Command::new(&py)
        .args(["-c", "import pylablib, thorlabs_apt_device, serial"])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} cannot import the clients: {}",
            py.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(py)
}

fn skip(why: &str) {
    if std::env::var_os("ALLPHOTONS_REQUIRE_APT_CLIENTS").is_some_and(|v| v == "1") {
        panic!("ALLPHOTONS_REQUIRE_APT_CLIENTS=1 but the APT client test cannot run: {why}");
    }
    let bar = "=".repeat(78);
    // Straight to stderr, past the test harness's capture, so `cargo test` shows it.
    let _ = writeln!(
        std::io::stderr(),
        "\n{bar}\nSKIPPED: the third-party APT client test did not run: {why}.\nMake the \
         environment with scripts/apt-clients.sh --venv (pylablib, thorlabs-apt-device and pyserial \
         from PyPI into .venv) or set ALLPHOTONS_APT_PYTHON.\n{bar}\n"
    );
}

/// Runs `client` against a fresh emulator of `axes` axes; returns the script's output, or
/// panics with it.
fn drive(py: &Path, axes: usize, client: &str) -> String {
    let _g = serial();
    let stage = StageModel::new(StageModelConfig {
        axes,
        velocity_mm_s: 25.0,
        ..StageModelConfig::default()
    });
    let faults = Faults::none();
    let emu = AptEmulator::new(AptConfig::default(), stage.clone(), faults.clone());
    let emu = Emulator::spawn(emu).unwrap();
    let started = Instant::now();
    let out = Command::new(py)
        .arg(root().join("scripts/apt_clients.py"))
        .args([emu.path(), client])
        .env("APT_AXES", axes.to_string())
        .stdin(Stdio::null())
        .output()
        .expect("run scripts/apt_clients.py");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let took = started.elapsed();
    let Traffic {
        received: rx,
        sent: tx,
    } = emu.traffic();
    let _ = writeln!(
        std::io::stderr(),
        "--- {client} on {axes} axis(es): exit {:?} in {:.1} s, {} requests, {rx} bytes in, \
         {tx} bytes out\n{text}",
        out.status.code(),
        took.as_secs_f64(),
        faults.requests()
    );
    assert!(
        out.status.success(),
        "{client} on a {axes}-axis emulator failed:\n{text}"
    );
    assert!(text.contains(&format!("PASSED {client}")), "{text}");
    // The stage the clients drove is where they said it is (every axis was homed).
    for a in 0..axes {
        let standalone = client == "pylablib" || client == "tad-kdc101";
        let touched = !standalone || a == 0;
        assert_eq!(
            stage.homed(a).unwrap(),
            touched,
            "{client}: axis {a} homed as expected"
        );
    }
    assert!(took < Duration::from_secs(60));
    text
}

#[test]
fn pylablib_and_thorlabs_apt_device_drive_the_emulator_standalone_and_as_a_rack() {
    let py = match python() {
        Ok(p) => p,
        Err(why) => return skip(&why),
    };
    // One axis: a KDC101 at 0x50.
    let out = drive(&py, 1, "pylablib");
    assert!(out.contains("model=KDC101"), "{out}");
    drive(&py, 1, "tad-kdc101");
    // Two axes (the `emulate apt` default): 0x50 is the first axis, as a standalone unit;
    // the rack at 0x11 and the bays 0x21, 0x22 answer the rack clients.
    let out = drive(&py, 2, "pylablib");
    assert!(
        out.contains("model=BBD202") && out.contains("channels=2"),
        "{out}"
    );
    let out = drive(&py, 2, "pylablib-rack");
    assert!(out.contains("ok ch2 homed"), "{out}");
    drive(&py, 2, "tad-kdc101");
    let out = drive(&py, 2, "tad-bbd");
    assert!(
        out.contains("ok bay1 homed") && out.contains("from 0x22"),
        "{out}"
    );
}
