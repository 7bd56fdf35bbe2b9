//! The Python package end to end: the `allphotons` wheel (python/, built by maturin) installed
//! into a fresh virtual environment, then `python/tests/check_package.py` run with that
//! environment's interpreter against this binary: `reconstruct` equals `allphotons recon`'s
//! result.json and target.npy to 1e-12 (scene as a path and as text), `localize` equals
//! `allphotons localize`'s tags to 1e-12, `load_run` equals `runs export` bin for bin (and for
//! a photon-mode run returns its detections as NumPy arrays, as many as `runs export --format
//! photon-hdf5` writes, those in the time window rebuilding the histogram bin for bin),
//! `load_scan` holds every point of a `scan --sim` with its image and the report, and the client
//! drives `serve --sim` (an acquisition, snapshots with growing photons, abort with the laser off
//! in the status).
//!
//! The wheel is `ALLPHOTONS_PYTHON_WHEEL` (a `.whl` file, or a folder holding one: `.ci/run`
//! builds it into `target/wheels` while the other tests run, and names in
//! `ALLPHOTONS_PYTHON_WHEEL_STATUS` the file its build's exit status lands in, which this test
//! waits for), else it is built here with maturin (`ALLPHOTONS_MATURIN`,
//! `.venv/bin/maturin` or `maturin` on the PATH). The fresh environment is made by
//! `ALLPHOTONS_PACKAGE_PYTHON` (default `python3`) with `-m venv`, and pip installs the wheel
//! and NumPy into it. Where any of that is missing the test prints a SKIPPED banner;
//! `ALLPHOTONS_REQUIRE_PYTHON_PACKAGE=1` (set by `.ci/run` once its `.venv` with maturin is
//! installed) fails instead.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The newest `allphotons-*.whl` in `dir`.
fn wheel_in(dir: &Path) -> Option<PathBuf> {
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("allphotons-") && n.ends_with(".whl"))
        })
        .max_by_key(|p| p.metadata().and_then(|m| m.modified()).ok())
}

/// Most time to wait for a wheel another process is building (`.ci/run` builds it while the
/// other tests run).
const WHEEL_BUILD_WAIT: std::time::Duration = std::time::Duration::from_secs(900);

/// Where `ALLPHOTONS_PYTHON_WHEEL_STATUS` names a file that the build of the given wheel writes
/// its exit status to when it ends, waits for it; a failed or unfinished build panics with its
/// log (`ALLPHOTONS_PYTHON_WHEEL_LOG`).
fn wait_for_wheel_build() {
    let Some(status) = std::env::var_os("ALLPHOTONS_PYTHON_WHEEL_STATUS").map(PathBuf::from) else {
        return;
    };
    let log = || {
        std::env::var_os("ALLPHOTONS_PYTHON_WHEEL_LOG")
            .and_then(|p| std::fs::read_to_string(p).ok())
            .unwrap_or_default()
    };
    let started = std::time::Instant::now();
    loop {
        if let Ok(rc) = std::fs::read_to_string(&status) {
            if rc.trim() == "0" {
                return;
            }
            panic!(
                "the wheel's build failed (exit status {}):\n{}",
                rc.trim(),
                log()
            );
        }
        if started.elapsed() > WHEEL_BUILD_WAIT {
            panic!(
                "the wheel's build did not end within {:?} ({} not written):\n{}",
                WHEEL_BUILD_WAIT,
                status.display(),
                log()
            );
        }
        std::thread::sleep(std::time::Duration::from_secs(2));
    }
}

/// The wheel to install: the one given, or one built now with maturin.
fn wheel(tmp: &Path) -> Result<PathBuf, String> {
    if let Some(given) = std::env::var_os("ALLPHOTONS_PYTHON_WHEEL").map(PathBuf::from) {
        wait_for_wheel_build();
        if given.is_file() {
            return Ok(given);
        }
        return wheel_in(&given).ok_or_else(|| {
            format!(
                "ALLPHOTONS_PYTHON_WHEEL={} is neither a wheel nor a folder holding allphotons-*.whl",
                given.display()
            )
        });
    }
    let maturin = std::env::var_os("ALLPHOTONS_MATURIN")
        .map(PathBuf::from)
        .or_else(|| {
            let venv = root().join(".venv/bin/maturin");
            venv.exists().then_some(venv)
        })
        .unwrap_or_else(|| PathBuf::from("maturin"));
    let out_dir = tmp.join("wheel");
    let o = Command::new(&maturin)
        .args(["build", "--profile", "dev", "--locked", "--out"])
        .arg(&out_dir)
        .current_dir(root().join("python"))
        .output()
        .map_err(|e| {
            format!(
                "no maturin ({}: {e}); no ALLPHOTONS_PYTHON_WHEEL given",
                maturin.display()
            )
        })?;
    if !o.status.success() {
        // maturin is there and the build failed: that is a failure of the package, not a skip.
        panic!("maturin build of python/ failed:\n{}", text(&o));
    }
    wheel_in(&out_dir).ok_or_else(|| format!("maturin wrote no wheel into {}", out_dir.display()))
}

/// A fresh virtual environment with the wheel (and NumPy) installed; its interpreter.
fn fresh_env(tmp: &Path, wheel: &Path) -> Result<PathBuf, String> {
    let python = std::env::var_os("ALLPHOTONS_PACKAGE_PYTHON")
        .map_or_else(|| PathBuf::from("python3"), PathBuf::from);
    let env = tmp.join("venv");
    let _ = std::fs::remove_dir_all(&env);
    let o = Command::new(&python)
        .args(["-m", "venv"])
        .arg(&env)
        .output()
        .map_err(|e| format!("no Python ({}: {e})", python.display()))?;
    if !o.status.success() {
        return Err(format!(
            "{} -m venv failed: {}",
            python.display(),
            text(&o).trim()
        ));
    }
    let py = env.join("bin/python");
    let o = Command::new(&py)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .arg(wheel)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !o.status.success() {
        return Err(format!(
            "pip could not install {} (and NumPy) into the fresh environment: {}",
            wheel.display(),
            text(&o).trim()
        ));
    }
    Ok(py)
}

#[test]
fn the_wheel_in_a_fresh_environment_reconstructs_localizes_loads_and_drives_the_daemon_as_the_cli_does(
) {
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("python-package-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let ready = wheel(&tmp).and_then(|w| fresh_env(&tmp, &w).map(|py| (w, py)));
    let (wheel, py) = match ready {
        Ok(v) => v,
        Err(why) => {
            if std::env::var_os("ALLPHOTONS_REQUIRE_PYTHON_PACKAGE").is_some_and(|v| v == "1") {
                panic!("ALLPHOTONS_REQUIRE_PYTHON_PACKAGE=1 but the Python package test cannot run: {why}");
            }
            let bar = "=".repeat(78);
            let _ = writeln!(
                std::io::stderr(),
                "\n{bar}\nSKIPPED: the Python package (python/) was not tested: {why}.\nInstall \
                 maturin (scripts/apt-clients.sh --venv puts it in .venv) or build the wheel \
                 (cd python && maturin build) and set ALLPHOTONS_PYTHON_WHEEL.\n{bar}\n"
            );
            return;
        }
    };
    let o = Command::new(&py)
        .arg(root().join("python/tests/check_package.py"))
        .args(["--bin", BIN, "--work"])
        .arg(tmp.join("work"))
        .output()
        .unwrap();
    let out = text(&o);
    assert!(
        o.status.success(),
        "the package check failed ({}):\n{out}",
        wheel.display()
    );
    for check in [
        "ok reconstruct:",
        "ok reconstruct refuses a NaN",
        "ok reconstruct refuses a bad scene text",
        "ok localize:",
        "ok load_run:",
        "ok load_scan:",
        "ok client:",
        "ok all",
    ] {
        assert!(out.contains(check), "no `{check}` in:\n{out}");
    }
    let _ = writeln!(std::io::stderr(), "{} installed; {out}", wheel.display());
    let _ = std::fs::remove_dir_all(&tmp);
}
