//! Where a result came from: the software (version and the commit it was built from), when (UTC),
//! what asked for it (the command line, and the API request for a run started over the API)
//! and the input files with their SHA-256, as one JSON object (`provenance`) in every
//! result.json and run manifest.
//!
//! The commit is known to the binary, not to this library: the `allphotons` executable records
//! it at build time (`git rev-parse HEAD`, its build script) and hands it over at start-up
//! ([`set_commit`]); a library user that does not gets `"unknown"`, which says so rather than
//! guessing.

use std::io::Read;
use std::path::Path;
use std::sync::OnceLock;
use std::time::{SystemTime, UNIX_EPOCH};

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::IoError;

static COMMIT: OnceLock<String> = OnceLock::new();

/// Records the commit the running program was built from (once; later calls are ignored).
pub fn set_commit(commit: &str) {
    let _ = COMMIT.set(commit.to_owned());
}

/// The commit recorded by [`set_commit`], or `"unknown"`.
pub fn commit() -> &'static str {
    COMMIT.get().map_or("unknown", String::as_str)
}

/// One input file: where it was read, its size and its SHA-256 (lower-case hex).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputFile {
    /// The path as given.
    pub path: String,
    /// Bytes read.
    pub bytes: u64,
    /// SHA-256 of the contents.
    pub sha256: String,
}

impl InputFile {
    /// Reads the file at `path` and records its size and SHA-256.
    pub fn read(path: &Path) -> Result<Self, IoError> {
        let fail = |error: std::io::Error| IoError::Read {
            path: path.to_owned(),
            error,
        };
        let mut file = std::fs::File::open(path).map_err(fail)?;
        let mut hash = Sha256::new();
        let mut buf = vec![0u8; 1 << 16];
        let mut bytes = 0u64;
        loop {
            let n = file.read(&mut buf).map_err(fail)?;
            if n == 0 {
                break;
            }
            hash.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(Self {
            path: path.display().to_string(),
            bytes,
            sha256: hex(&hash.finalize()),
        })
    }

    /// An input already read into memory (a rig file as it was loaded): `path` names it,
    /// with the size and SHA-256 of `bytes`.
    pub fn from_bytes(path: &str, bytes: &[u8]) -> Self {
        Self {
            path: path.to_owned(),
            bytes: bytes.len() as u64,
            sha256: hex(&Sha256::digest(bytes)),
        }
    }

    /// The JSON object listed in `provenance.inputs`.
    pub fn to_json(&self) -> Value {
        json!({"path": self.path, "bytes": self.bytes, "sha256": self.sha256})
    }
}

/// The provenance of one result or run.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// `allphotons` and its version (the crate version of this build).
    pub software: String,
    /// The version alone.
    pub version: String,
    /// The commit the program was built from ([`commit`]).
    pub commit: String,
    /// When it was made, RFC 3339 UTC with milliseconds.
    pub utc: String,
    /// The process's command line, program first.
    pub command: Vec<String>,
    /// The API request that started it, if any.
    pub request: Option<Value>,
    /// The input files read, in the order read.
    pub inputs: Vec<InputFile>,
}

impl Provenance {
    /// This process, now: version, commit, time and command line; no request, no inputs yet.
    pub fn capture() -> Self {
        Self {
            software: "allphotons".to_owned(),
            version: env!("CARGO_PKG_VERSION").to_owned(),
            commit: commit().to_owned(),
            utc: utc_rfc3339(SystemTime::now()),
            command: std::env::args_os()
                .map(|a| a.to_string_lossy().into_owned())
                .collect(),
            request: None,
            inputs: Vec::new(),
        }
    }

    /// With the API request that started it.
    pub fn with_request(mut self, request: Value) -> Self {
        self.request = Some(request);
        self
    }

    /// Reads `path` and records its size and SHA-256.
    pub fn add_input(&mut self, path: &Path) -> Result<(), IoError> {
        self.inputs.push(InputFile::read(path)?);
        Ok(())
    }

    /// Records an input given in memory rather than as a file (an array handed to the Python
    /// package), under `name`, with its size and the SHA-256 of `bytes`.
    pub fn add_bytes(&mut self, name: &str, bytes: &[u8]) {
        self.inputs.push(InputFile::from_bytes(name, bytes));
    }

    /// Records every one of `paths` that exists (a measurement folder's optional files).
    pub fn add_inputs_present(&mut self, paths: &[&Path]) -> Result<(), IoError> {
        for p in paths {
            if p.is_file() {
                self.add_input(p)?;
            }
        }
        Ok(())
    }

    /// The JSON object written as `provenance`.
    pub fn to_json(&self) -> Value {
        json!({
            "software": self.software,
            "version": self.version,
            "commit": self.commit,
            "utc": self.utc,
            "command": self.command,
            "request": self.request,
            "inputs": self.inputs.iter().map(InputFile::to_json).collect::<Vec<_>>(),
        })
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `t` as RFC 3339 UTC with milliseconds, e.g. `2026-12-24T05:10:00.123Z` (a time before 1970
/// reads as the epoch).
pub fn utc_rfc3339(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, day) = civil_from_days(days as i64);
    format!(
        "{y:04}-{m:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60,
        d.subsec_millis()
    )
}

/// The proleptic Gregorian date of `z` days after 1970-01-01 (Howard Hinnant's
/// `civil_from_days`, public domain).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn times_are_utc_calendar_dates() {
        let at = |s: u64, ms: u64| {
            utc_rfc3339(UNIX_EPOCH + Duration::from_secs(s) + Duration::from_millis(ms))
        };
        assert_eq!(at(0, 0), "1970-01-01T00:00:00.000Z");
        // 2000-02-29 (a leap day of a century leap year) and the day after.
        assert_eq!(at(951_782_400, 5), "2000-02-29T00:00:00.005Z");
        assert_eq!(at(951_868_799, 999), "2000-02-29T23:59:59.999Z");
        assert_eq!(at(951_868_800, 0), "2000-03-01T00:00:00.000Z");
        // 2100 is not a leap year: 2100-02-28 is followed by 2100-03-01.
        assert_eq!(at(4_107_456_000, 0), "2100-02-28T00:00:00.000Z");
        assert_eq!(at(4_107_542_400, 0), "2100-03-01T00:00:00.000Z");
        assert_eq!(at(1_798_090_200, 0), "2026-12-24T05:30:00.000Z");
    }

    #[test]
    fn inputs_carry_their_sha256() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("abc.txt");
        std::fs::write(&p, b"abc").unwrap();
        let mut prov = Provenance::capture();
        prov.add_input(&p).unwrap();
        prov.add_inputs_present(&[&dir.path().join("absent.npy")])
            .unwrap();
        // FIPS 180-2's example: SHA-256("abc").
        assert_eq!(
            prov.inputs,
            [InputFile {
                path: p.display().to_string(),
                bytes: 3,
                sha256: "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad".into(),
            }]
        );
        assert_eq!(prov.commit, "unknown");
        let j = prov.to_json();
        assert_eq!(j["software"], "allphotons");
        assert_eq!(j["inputs"][0]["sha256"], prov.inputs[0].sha256);
        assert!(j["command"][0].as_str().is_some());
        let e = prov
            .add_input(&dir.path().join("gone.npy"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("cannot read ") && e.contains("gone.npy"),
            "{e}"
        );
    }
}
