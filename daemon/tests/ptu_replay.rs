//! The PTU replay camera end to end: a PicoQuant PTU file written here byte by byte from the
//! published layout (HydraHarp v2 T3 records, multi-wrap overflow records, a marker, photons
//! past the time window), named by a rig file (`[devices.spad] driver = "ptu-replay"`,
//! `path`, `bin_ps`), replayed by `allphotons serve --config` through the ingest path of a
//! real camera. The run's histogram must equal, bin for bin, what `allphotons import ptu`
//! makes of the same file; a file damaged between runs fails its run with the file and byte
//! offset named and the laser off.
//!
//! The daemons run one test at a time (`SERIAL`), as in `serve.rs`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use allphotons_files::folder::load_measurement;
use serde_json::{json, Value};

mod common;
use common::{agent, call, ptu_file as ptu};

static SERIAL: Mutex<()> = Mutex::new(());

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

/// The geometry a PTU file cannot know (for `import ptu`).
const GEOMETRY: &str =
    "[sensor]\npixel_pitch_mm = 1.5\n[medium]\nn = 1.4\nd1_mm = 8.0\nd2_mm = 8.0\n";

/// HydraHarp record format 2, T3: special bit 31, channel 25-30, dtime 10-24, nsync 0-9.
fn hydra(special: bool, channel: u32, dtime: u32, nsync: u32) -> u32 {
    (u32::from(special) << 31) | (channel << 25) | (dtime << 10) | nsync
}

/// HydraHarp v2 T3 at a 1 MHz sync with a 4 ps dtime unit: per channel 0-3 a decaying curve
/// over 64 bins of 16 ps (dtime / 4), 40 photons past bin 63, a marker, and an overflow
/// record of 5 wraps (5.12 ms) every 100 photons (about 0.5 s of file time). Returns the
/// records, the per-channel counts per bin they hold and the last photon's time, s.
fn records() -> (Vec<u32>, Vec<[u64; 64]>, f64) {
    let mut counts = vec![[0u64; 64]; 4];
    let mut photons = Vec::new();
    for (c, row) in counts.iter_mut().enumerate() {
        for (bin, n) in row.iter_mut().enumerate() {
            let t = bin as f64;
            let s = 4.0 + c as f64;
            *n = (60.0 * (t / s).powf(1.5) * (-t / (2.0 * s)).exp()).round() as u64;
            for j in 0..*n {
                photons.push((c as u32, bin as u32 * 4 + (j % 4) as u32));
            }
        }
    }
    for j in 0..40u32 {
        photons.push((j % 4, 64 * 4 + j));
    }
    // Interleave the channels and times deterministically.
    photons.sort_by_key(|&(c, d)| (d.wrapping_mul(2_654_435_761) ^ c) % 10_007);
    let mut records = Vec::new();
    let mut last_s = 0.0;
    for (k, &(c, dtime)) in photons.iter().enumerate() {
        if k % 100 == 0 && k > 0 {
            records.push(hydra(true, 63, 0, 5));
        }
        if k == 500 {
            records.push(hydra(true, 2, 0, 5));
        }
        let nsync = (k % 100) as u32 * 10;
        records.push(hydra(false, c, dtime, nsync));
        last_s = ((k / 100) as f64 * 5.0 * 1024.0 + f64::from(nsync)) * 1e-6;
    }
    (records, counts, last_s)
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn rig_file(dir: &Path) -> PathBuf {
    let rig = dir.join("rig.toml");
    std::fs::write(
        &rig,
        format!(
            "[devices.spad]\ndriver = \"ptu-replay\"\npath = \"replay.ptu\"\nbin_ps = 16.0\n\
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
}

impl Daemon {
    fn start(dir: &Path) -> Daemon {
        let rig = rig_file(dir);
        let log = dir.join("serve.log");
        let mut cmd = Command::new(BIN);
        cmd.args(["serve", "--config"])
            .arg(&rig)
            .args(["--log-format", "json"]);
        let (child, base) = common::spawn_listening(cmd, &log);
        Daemon { child, base, log }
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

    /// Starts a `seconds` acquisition and waits for it to end in `state`: (status, manifest).
    fn acquire(&self, seconds: f64, state: &str) -> (Value, Value) {
        let body = json!({"duration_s": seconds, "wavelength_nm": 628.0, "power_percent": 40.0});
        let (code, started) = self.post("/api/acquisitions", &body.to_string());
        assert_eq!(code, 201, "{started}");
        let t = Instant::now();
        let s = loop {
            let (_, s) = self.get("/api/status");
            if s["acquisition"]["run_id"] == started["run_id"] && s["acquisition"]["state"] == state
            {
                break s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "never {state}: {s}; log: {}",
                std::fs::read_to_string(&self.log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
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
        assert!(self.child.wait().unwrap().success());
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

/// The manifest's input files, (path, SHA-256), each checked for its size on disk.
fn replay_inputs(m: &Value) -> Vec<(PathBuf, String)> {
    m["provenance"]["inputs"]
        .as_array()
        .unwrap_or_else(|| panic!("no inputs: {m}"))
        .iter()
        .map(|i| {
            let path = PathBuf::from(i["path"].as_str().unwrap());
            assert_eq!(
                i["bytes"].as_u64(),
                Some(std::fs::metadata(&path).unwrap().len())
            );
            (path, i["sha256"].as_str().unwrap().to_owned())
        })
        .collect()
}

#[test]
fn a_replayed_file_gives_the_run_the_histogram_import_gives_it() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (records, counts, last_s) = records();
    assert!((0.3..1.0).contains(&last_s), "{last_s} s of records");
    let file = dir.join("replay.ptu");
    std::fs::write(
        &file,
        ptu(0x0101_0304, records.len(), 1e-6, 4e-12, &records),
    )
    .unwrap();
    // The import of the same file, on the same bins.
    std::fs::write(dir.join("geometry.toml"), GEOMETRY).unwrap();
    let o = Command::new(BIN)
        .args(["import", "ptu"])
        .arg(&file)
        .arg("--out")
        .arg(dir.join("imported"))
        .arg("--scene")
        .arg(dir.join("geometry.toml"))
        .args(["--bin-ps", "16", "--bins", "64", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    let imported = load_measurement(&dir.join("imported")).unwrap().histogram;
    assert_eq!(imported.dim(), (1, 4, 64));
    let in_window: u64 = counts.iter().flatten().sum();
    assert_eq!(summary["photons_histogrammed"].as_u64(), Some(in_window));
    assert_eq!(summary["photons_outside_window"].as_u64(), Some(40));

    let d = Daemon::start(dir);
    let (_, s) = d.get("/api/status");
    assert!(
        s.to_string().contains("PTU replay of"),
        "the camera is the replay: {s}"
    );
    // Longer than the file: the replay's end of data ends the run, cleanly.
    let (s, m) = d.acquire(20.0, "finished");
    assert_eq!(m["state"], "finished", "{m}");
    assert_eq!(m["stopped_by"], "end_of_data", "{m}");
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(m["counters"]["photons"].as_u64(), Some(in_window), "{m}");
    assert_eq!(m["counters"]["dropped_frames"], 0);
    // The file's sync rate (T3: one over MeasDesc_GlobalResolution, 1 us) is the run's
    // repetition rate; the file and the rig file are its inputs, with their SHA-256.
    assert_eq!(m["parameters"]["laser_repetition_rate_hz"], 1e6, "{m}");
    assert_eq!(
        replay_inputs(&m),
        [
            (
                dir.join("rig.toml"),
                common::sha256sum(&dir.join("rig.toml"))
            ),
            (file.clone(), common::sha256sum(&file)),
        ],
        "{m}"
    );
    // Paced by the records' own time (speed 1): the run lasts at least until the last photon.
    let wall_s = (m["stopped_unix_ms"].as_u64().unwrap() - m["started_unix_ms"].as_u64().unwrap())
        as f64
        / 1e3;
    assert!(
        wall_s >= last_s && wall_s < last_s + 5.0,
        "{wall_s} s for {last_s} s of records"
    );
    let run_id = m["run_id"].as_str().unwrap();
    let o = Command::new(BIN)
        .args(["runs", "--store"])
        .arg(dir.join("runs"))
        .args(["export", run_id, "--out"])
        .arg(dir.join("exported"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let run = load_measurement(&dir.join("exported")).unwrap().histogram;
    assert_eq!(run.dim(), (32, 32, 64));
    // Channel c is pixel c (row 0) in the run and column c in the import: bin for bin.
    for c in 0..4 {
        for t in 0..64 {
            assert_eq!(run[[0, c, t]], imported[[0, c, t]], "channel {c} bin {t}");
            assert_eq!(run[[0, c, t]], counts[c][t] as f64, "channel {c} bin {t}");
        }
    }
    assert_eq!(run.sum(), in_window as f64);
    d.stop();
}

#[test]
fn a_file_damaged_between_runs_fails_its_run_with_the_offset_named_and_the_laser_off() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let file = dir.join("replay.ptu");
    let good = [hydra(false, 0, 10, 1), hydra(false, 1, 20, 2)];
    std::fs::write(&file, ptu(0x0101_0304, 2, 1e-6, 4e-12, &good)).unwrap();
    let d = Daemon::start(dir);
    let (_, m) = d.acquire(20.0, "finished");
    assert_eq!(m["counters"]["photons"].as_u64(), Some(2), "{m}");
    let good_sha = common::sha256sum(&file);
    assert_eq!(
        replay_inputs(&m)[1],
        (file.clone(), good_sha.clone()),
        "{m}"
    );

    // An undefined special record (channel 20) as record 2: the two photons before it reach
    // the run, which fails naming the file and the record's offset.
    let bad = [
        hydra(false, 0, 10, 1),
        hydra(false, 1, 20, 2),
        hydra(true, 20, 0, 3),
        hydra(false, 1, 20, 4),
    ];
    let bytes = ptu(0x0101_0304, bad.len(), 1e-6, 4e-12, &bad);
    let offset = bytes.len() - 8;
    std::fs::write(&file, &bytes).unwrap();
    let (s, m) = d.acquire(20.0, "failed");
    let reason = s["acquisition"]["reason"].as_str().unwrap().to_owned();
    assert!(
        reason.contains("camera: reading frames")
            && reason.contains(&file.display().to_string())
            && reason.contains(&format!("record 2 at byte offset {offset}"))
            && reason.contains("special record with channel 20"),
        "{reason}"
    );
    assert_eq!(m["state"], "failed");
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    assert_eq!(m["counters"]["photons"].as_u64(), Some(2), "{m}");
    // Each run records the file as it replayed it: the damaged one's checksum, not the first.
    let bad_sha = common::sha256sum(&file);
    assert_ne!(bad_sha, good_sha);
    assert_eq!(replay_inputs(&m)[1], (file.clone(), bad_sha), "{m}");

    // Truncated: the header claims 4 records, 3 follow; refused when the run starts it.
    std::fs::write(&file, &bytes[..bytes.len() - 4]).unwrap();
    let (s, m) = d.acquire(20.0, "failed");
    let reason = s["acquisition"]["reason"].as_str().unwrap().to_owned();
    assert!(
        reason.contains("camera: starting the stream")
            && reason.contains(&file.display().to_string())
            && reason.contains(
                "claims 4 records (16 bytes) but only 12 bytes follow Header_End at byte offset"
            ),
        "{reason}"
    );
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    // Gone between runs: the run's provenance cannot hash it, so it lists the file under
    // `unreadable_inputs` with the reason (and only the rig among the inputs), and the
    // camera fails the run naming it, with the laser off.
    std::fs::remove_file(&file).unwrap();
    let (s, m) = d.acquire(20.0, "failed");
    let reason = s["acquisition"]["reason"].as_str().unwrap().to_owned();
    assert!(
        reason.contains("camera: starting the stream")
            && reason.contains(&file.display().to_string()),
        "{reason}"
    );
    assert_eq!(m["laser_emitting_after"], false);
    assert_eq!(s["laser_emitting"], false);
    let unreadable = m["provenance"]["unreadable_inputs"]
        .as_array()
        .unwrap_or_else(|| panic!("no unreadable_inputs: {m}"));
    assert_eq!(unreadable.len(), 1, "{m}");
    assert_eq!(unreadable[0]["path"], file.display().to_string(), "{m}");
    let why = unreadable[0]["error"].as_str().unwrap();
    assert!(why.contains(&file.display().to_string()), "{why}");
    let inputs = replay_inputs(&m);
    assert_eq!(inputs.len(), 1, "only the rig file: {m}");
    assert_eq!(inputs[0].0, dir.join("rig.toml"), "{m}");
    // Nothing is left running: the next run on a mended file works.
    std::fs::write(&file, ptu(0x0101_0304, 2, 1e-6, 4e-12, &good)).unwrap();
    let (_, m) = d.acquire(20.0, "finished");
    assert_eq!(m["stopped_by"], "end_of_data");
    assert!(m["provenance"].get("unreadable_inputs").is_none(), "{m}");
    d.stop();

    // A damaged file named at start-up: serve refuses, naming it.
    std::fs::write(&file, &bytes[..bytes.len() - 4]).unwrap();
    let o = Command::new(BIN)
        .args(["serve", "--config"])
        .arg(rig_file(dir))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = text(&o);
    assert!(
        err.contains("devices.spad")
            && err.contains(&file.display().to_string())
            && err.contains("claims 4 records"),
        "{err}"
    );
}
