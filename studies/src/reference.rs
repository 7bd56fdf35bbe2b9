//! Running Python reference implementations of the method for the benchmarks: the script's
//! JSON on stdout, or a one-line reason why it did not run. The JAX reconstruction and SciPy
//! localization references are not part of this repository: a lab that has them names the
//! script (`--reference-script`) or their folder (`--reference-dir`, env
//! `ALLPHOTONS_REFERENCE_DIR`); without either, the reference column says it was not run.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Environment variable naming the folder of the Python reference scripts.
pub const REFERENCE_DIR_ENV: &str = "ALLPHOTONS_REFERENCE_DIR";

/// The reference script `name`: the flag, else `$ALLPHOTONS_REFERENCE_DIR/name`, else none.
pub fn script(flag: Option<&Path>, name: &str) -> Option<PathBuf> {
    flag.map(Path::to_path_buf).or_else(|| {
        std::env::var_os(REFERENCE_DIR_ENV)
            .filter(|d| !d.is_empty())
            .map(|d| PathBuf::from(d).join(name))
    })
}

/// The interpreter to use: the flag, else `ALLPHOTONS_REF_PYTHON`, else `python3`.
pub fn python(flag: Option<&str>) -> String {
    flag.map(str::to_owned)
        .or_else(|| std::env::var("ALLPHOTONS_REF_PYTHON").ok())
        .unwrap_or_else(|| "python3".to_owned())
}

/// Runs `python script args...` and parses its stdout as JSON.
pub fn run_json<I, S>(
    python: &str,
    script: Option<&Path>,
    args: I,
) -> Result<serde_json::Value, String>
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let Some(script) = script else {
        return Err(format!(
            "no reference script given (--reference-script, --reference-dir or \
             {REFERENCE_DIR_ENV}); the Python references are not part of this repository"
        ));
    };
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
