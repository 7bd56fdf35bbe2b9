//! Helpers shared by the tests that start `allphotons serve` as a process.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// Spawns `cmd` (an `allphotons serve ...` command) with its stderr in `log`, and reads the
/// address it prints first (`listening on http://ADDR`). Panics with the log when the first
/// line is anything else.
pub fn spawn_listening(mut cmd: Command, log: &Path) -> (Child, String) {
    let mut child = cmd
        .env_remove("ALLPHOTONS_TOKEN")
        .stdout(Stdio::piped())
        .stderr(File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    match line.trim().strip_prefix("listening on ") {
        Some(base) => (child, base.to_owned()),
        None => {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "first stdout line {line:?}; log: {}",
                std::fs::read_to_string(log).unwrap_or_default()
            )
        }
    }
}

/// `allphotons serve --config rig.toml --log-format json` on a rig file in `dir`: the simulated
/// camera beside a real SuperK driver (with its SELECT on the laser's bus) on `laser_port`
/// (an emulator's pty), the store in `dir/runs`, an ephemeral loopback port; `extra` goes in
/// front of the file (a stage, say). Returns the process, its base URL and its log file.
#[allow(dead_code)] // not every test file starts a daemon on a rig file
pub fn serve_with_laser_on(
    dir: &Path,
    laser_port: &str,
    extra: &str,
) -> (Child, String, std::path::PathBuf) {
    let rig = dir.join("rig.toml");
    std::fs::write(
        &rig,
        format!(
            "{extra}[devices.spad]\ndriver = \"sim\"\n\
             [devices.laser]\ndriver = \"superk\"\nport = \"{laser_port}\"\n\
             [devices.aotf]\ndriver = \"superk-select\"\nbus = \"laser\"\n\
             [laser]\nwavelength_nm = [500.0, 800.0]\n\
             [storage]\nfolder = {:?}\n[api]\nlisten = \"127.0.0.1:0\"\n",
            dir.join("runs").display().to_string()
        ),
    )
    .unwrap();
    let log = dir.join("serve.log");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_allphotons"));
    cmd.args(["serve", "--config"])
        .arg(&rig)
        .args(["--log-format", "json"]);
    let (child, base) = spawn_listening(cmd, &log);
    (child, base, log)
}

/// An HTTP agent for the daemon's API: statuses are answers, not errors; one minute per call.
#[allow(dead_code)] // not every test file calls the API
pub fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(std::time::Duration::from_secs(60)))
        .build()
        .into()
}

/// The status and the JSON body (or the body as a string) of an API call.
#[allow(dead_code)] // not every test file calls the API
pub fn call(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> (u16, serde_json::Value) {
    let mut r = r.expect("the daemon answers");
    let code = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    let v = serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text));
    (code, v)
}

/// The SHA-256 of `path` (lower-case hex) as coreutils' `sha256sum` computes it: an
/// implementation independent of the one the provenance is written with.
#[allow(dead_code)] // not every test file checks checksums
pub fn sha256sum(path: &Path) -> String {
    let o = Command::new("sha256sum")
        .arg(path)
        .output()
        .expect("sha256sum runs");
    assert!(o.status.success(), "sha256sum {}", path.display());
    let out = String::from_utf8(o.stdout).unwrap();
    let sum = out.split_whitespace().next().unwrap_or_default().to_owned();
    assert_eq!(sum.len(), 64, "sha256sum printed {out:?}");
    sum
}

/// A hand-built PTU file (PicoQuant's tagged header, independent of the reader under test):
/// the record type `code`, `claimed` records in the header, the two resolutions, `Header_End`,
/// then `records` as little-endian u32.
#[allow(dead_code)] // not every test file writes PTU files
pub fn ptu_file(code: u32, claimed: usize, global_s: f64, res_s: f64, records: &[u32]) -> Vec<u8> {
    let mut b = b"PQTTTR\0\0".to_vec();
    b.extend_from_slice(b"1.0.00\0\0");
    let mut tag = |name: &str, kind: u32, value: u64| {
        let mut id = [0u8; 32];
        id[..name.len()].copy_from_slice(name.as_bytes());
        b.extend_from_slice(&id);
        b.extend_from_slice(&(-1i32).to_le_bytes());
        b.extend_from_slice(&kind.to_le_bytes());
        b.extend_from_slice(&value.to_le_bytes());
    };
    tag("TTResultFormat_TTTRRecType", 0x1000_0008, u64::from(code));
    tag("TTResult_NumberOfRecords", 0x1000_0008, claimed as u64);
    tag("MeasDesc_GlobalResolution", 0x2000_0008, global_s.to_bits());
    tag("MeasDesc_Resolution", 0x2000_0008, res_s.to_bits());
    tag("Header_End", 0xFFFF_0008, 0);
    for r in records {
        b.extend_from_slice(&r.to_le_bytes());
    }
    b
}
