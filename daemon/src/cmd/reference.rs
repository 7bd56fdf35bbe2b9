//! Running the Python reference implementations (`../shared/reference/python/`) for the
//! benchmarks: the script's JSON on stdout, or a one-line reason why it did not run.

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;

/// The interpreter to use: the flag, else `ALLPHOTONS_REF_PYTHON`, else `python3`.
pub fn python(flag: Option<&str>) -> String {
    flag.map(str::to_owned)
        .or_else(|| std::env::var("ALLPHOTONS_REF_PYTHON").ok())
        .unwrap_or_else(|| "python3".to_owned())
}

/// Runs `python script args...` and parses its stdout as JSON.
pub fn run_json<I, S>(python: &str, script: &Path, args: I) -> Result<serde_json::Value, String>
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    if !script.exists() {
        return Err(format!("reference script {} not found", script.display()));
    }
    let o = Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .map_err(|e| format!("cannot run {python}: {e}"))?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        return Err(format!(
            "reference failed: {}",
            err.lines().last().unwrap_or("")
        ));
    }
    serde_json::from_slice(&o.stdout).map_err(|e| format!("reference output is not JSON: {e}"))
}
