//! `allphotons import ptu`: PicoQuant PTU files written here byte by byte from PicoQuant's
//! published layout (the tagged header: 8-byte magic, 8-byte version, 48-byte tags; records
//! as little-endian u32), not by the reader's code, imported into measurement folders whose
//! histograms must equal, count for count, the histograms the records were drawn from.

use std::path::Path;
use std::process::{Command, Output};

use allphotons_files::folder::load_measurement;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

/// The geometry a PTU file cannot know.
const GEOMETRY: &str =
    "[sensor]\npixel_pitch_mm = 1.5\n[medium]\nn = 1.4\nd1_mm = 8.0\nd2_mm = 8.0\n";

/// A PTU header under construction.
struct Ptu(Vec<u8>);

impl Ptu {
    fn new() -> Self {
        let mut b = b"PQTTTR\0\0".to_vec();
        b.extend_from_slice(b"1.0.00\0\0");
        Ptu(b)
    }
    fn tag(mut self, name: &str, kind: u32, value: u64) -> Self {
        let mut id = [0u8; 32];
        id[..name.len()].copy_from_slice(name.as_bytes());
        self.0.extend_from_slice(&id);
        self.0.extend_from_slice(&(-1i32).to_le_bytes());
        self.0.extend_from_slice(&kind.to_le_bytes());
        self.0.extend_from_slice(&value.to_le_bytes());
        self
    }
    fn int(self, name: &str, v: i64) -> Self {
        self.tag(name, 0x1000_0008, v as u64)
    }
    fn float(self, name: &str, v: f64) -> Self {
        self.tag(name, 0x2000_0008, v.to_bits())
    }
    fn string(mut self, name: &str, text: &str) -> Self {
        let mut data = text.as_bytes().to_vec();
        data.resize(data.len().div_ceil(8) * 8 + 8, 0);
        self = self.tag(name, 0x4001_FFFF, data.len() as u64);
        self.0.extend_from_slice(&data);
        self
    }
    /// The header's required tags, `Header_End` and the records.
    fn finish(self, rec_type: u32, global_s: f64, resolution_s: f64, records: &[u32]) -> Vec<u8> {
        let mut me = self
            .string("File_Comment", "written by allphotons' import test")
            .int("TTResultFormat_TTTRRecType", i64::from(rec_type))
            .int("TTResult_NumberOfRecords", records.len() as i64)
            .float("MeasDesc_GlobalResolution", global_s)
            .float("MeasDesc_Resolution", resolution_s)
            .tag("Header_End", 0xFFFF_0008, 0);
        for r in records {
            me.0.extend_from_slice(&r.to_le_bytes());
        }
        me.0
    }
}

/// A deterministic diffuse-looking TPSF: counts in `bins` bins for pixel `k`.
fn tpsf(k: usize, bins: usize) -> Vec<u64> {
    (0..bins)
        .map(|t| {
            let t = t as f64;
            let s = 3.0 + k as f64;
            (400.0 * (t / s).powf(1.5) * (-t / (2.0 * s)).exp()).round() as u64
        })
        .collect()
}

/// HydraHarp record format 2, T3 (0x01010304): special bit 31, channel 25-30, dtime 10-24,
/// nsync 0-9; an overflow is special with channel 63 and nsync = wraps of 1024.
fn hydra_t3(special: bool, channel: u32, dtime: u32, nsync: u32) -> u32 {
    (u32::from(special) << 31) | (channel << 25) | (dtime << 10) | nsync
}

fn run(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .output()
        .expect("allphotons runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// `import ptu PTU --out OUT --scene SCENE ARGS.. --json`, which must succeed; its summary.
fn import_json(ptu: &str, out: &Path, scene: &str, args: &[&str]) -> serde_json::Value {
    let mut all = vec![
        "import",
        "ptu",
        ptu,
        "--out",
        out.to_str().unwrap(),
        "--scene",
        scene,
    ];
    all.extend_from_slice(args);
    all.push("--json");
    let o = run(&all);
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> String {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p.to_str().unwrap().to_owned()
}

/// A HydraHarp v2 T3 file: 4 channels drawn from [`tpsf`] (64 bins of 4 dtime units at 4 ps,
/// 80 MHz sync), overflows of 1 wrap, two photons past the window, one on channel 5, two
/// markers and an overflow of 3000 wraps. Returns the file, the per-channel counts drawn,
/// the records, the photons in the window and the overflow records before the last.
fn hydra_t3_file(dir: &Path) -> (String, Vec<Vec<u64>>, Vec<u32>, u64, u64) {
    // 4 ps dtime unit, 80 MHz sync; 16 ps bins are 4 dtime units; 2 x 2 pixels, 64 bins.
    let (bins, per_bin) = (64usize, 4u32);
    let want: Vec<Vec<u64>> = (0..4).map(|k| tpsf(k, bins)).collect();
    let mut records = Vec::new();
    let (mut nsync, mut overflows, mut photons) = (0u32, 0u64, 0u64);
    for t in 0..bins {
        for (k, row) in want.iter().enumerate() {
            for n in 0..row[t] {
                nsync += 1 + (n % 3) as u32;
                if nsync >= 1024 {
                    records.push(hydra_t3(true, 63, 0, nsync / 1024));
                    overflows += 1;
                    nsync %= 1024;
                }
                let dtime = t as u32 * per_bin + (n % u64::from(per_bin)) as u32;
                records.push(hydra_t3(false, k as u32, dtime, nsync));
                photons += 1;
            }
        }
    }
    // Two photons past the window, one on a channel not imported, two markers, and an
    // overflow record of 3000 wraps.
    records.push(hydra_t3(false, 0, bins as u32 * per_bin + 1, nsync));
    records.push(hydra_t3(false, 3, 30_000, nsync));
    records.push(hydra_t3(false, 5, 8, nsync));
    records.push(hydra_t3(true, 1, 0, nsync));
    records.push(hydra_t3(true, 4, 0, nsync));
    records.push(hydra_t3(true, 63, 0, 3000));
    let ptu = write(
        dir,
        "tpsf.ptu",
        &Ptu::new().int("TTResult_SyncRate", 80_000_000).finish(
            0x0101_0304,
            12.5e-9,
            4e-12,
            &records,
        ),
    );
    (ptu, want, records, photons, overflows)
}

#[test]
fn hydraharp_t3_records_become_the_histogram_they_were_drawn_from() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
    let bins = 64;
    let (ptu, want, records, photons, overflows) = hydra_t3_file(dir.path());
    let out = dir.path().join("imported");
    let s = import_json(
        &ptu,
        &out,
        &scene,
        &[
            "--channels",
            "0,1,2,3",
            "--pixels",
            "2x2",
            "--bin-ps",
            "16",
            "--bins",
            "64",
            "--t0-ps",
            "-100",
        ],
    );
    assert_eq!(s["record_type"], "HydraHarp v2 T3", "{s}");
    assert_eq!(s["records"], records.len() as u64);
    assert_eq!(s["photons"], photons + 3);
    assert_eq!(s["photons_histogrammed"], photons);
    assert_eq!(s["photons_outside_window"], 2);
    assert_eq!(s["photons_on_unmapped_channels"], 1);
    assert_eq!(s["markers"], 2);
    assert_eq!(s["overflows"], overflows + 1);
    assert_eq!(s["shape"], serde_json::json!([2, 2, 64]));
    let m = load_measurement(&out).unwrap();
    assert_eq!(m.scene.sensor.bin_width_ps, 16.0);
    assert_eq!(m.scene.sensor.t0_ps, -100.0);
    assert_eq!(m.scene.medium.d1_mm, 8.0);
    for (k, row) in want.iter().enumerate() {
        for (t, &n) in row.iter().enumerate() {
            assert_eq!(
                m.histogram[[k / 2, k % 2, t]],
                n as f64,
                "pixel {k}, bin {t}"
            );
        }
    }

    // Without --bins the window is the sync period (12.5 ns / 16 ps = 781.25 -> 782 bins),
    // and the photon at dtime 30000 (120 ns) is still outside it.
    let out = dir.path().join("period");
    let s = import_json(&ptu, &out, &scene, &["--bin-ps", "16"]);
    assert_eq!(s["bins"], 782, "{s}");
    // Every channel with photons, ascending, in one row: 0, 1, 2, 3, 5.
    assert_eq!(s["shape"], serde_json::json!([1, 5, 782]));
    assert_eq!(s["photons_outside_window"], 1);
    let m = load_measurement(&out).unwrap();
    assert_eq!(
        m.histogram[[0, 4, 2]],
        1.0,
        "channel 5's photon at 8 units = bin 2"
    );
    assert_eq!(
        m.histogram[[0, 0, bins]],
        1.0,
        "the photon just past 64 bins"
    );
}

#[test]
fn picoharp_t2_photons_are_timed_from_the_sync_channel() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
    // PicoHarp T2 (0x00010203): channel 28-31, time 0-27 in 4 ps units; channel 15 with
    // marker bits 0 is an overflow of 210 698 240 units. Channel 0 is the sync input.
    const WRAP: u64 = 210_698_240;
    let t2 = |channel: u32, time: u64| (channel << 28) | (time % WRAP) as u32;
    let period = 3125u64; // 12.5 ns in 4 ps units
    let want = tpsf(1, 40);
    let mut records = vec![t2(1, 17)]; // before the first sync
    let mut absolute = 1_000u64;
    let mut wrapped = 0u64;
    for (t, &n) in want.iter().enumerate() {
        for k in 0..n {
            // One sync per photon, each photon 4 * t + (k % 4) units after its sync.
            absolute += period;
            while absolute / WRAP > wrapped {
                records.push(15 << 28);
                wrapped += 1;
            }
            records.push(t2(0, absolute));
            let photon = absolute + 4 * t as u64 + k % 4;
            records.push(t2(1, photon));
            // Half-way through, jump past one wrap of the time tag.
            if t == 20 && k == 0 {
                absolute += WRAP;
            }
        }
    }
    let ptu = write(
        dir.path(),
        "t2.ptu",
        &Ptu::new().int("TTResult_SyncRate", 80_000_000).finish(
            0x0001_0203,
            4e-12,
            4e-12,
            &records,
        ),
    );
    let out = dir.path().join("t2");
    let s = import_json(&ptu, &out, &scene, &["--bin-ps", "16"]);
    let total: u64 = want.iter().sum();
    assert_eq!(s["record_type"], "PicoHarp T2", "{s}");
    assert_eq!(s["syncs"], total);
    assert_eq!(s["photons_before_first_sync"], 1);
    assert_eq!(s["photons_histogrammed"], total);
    assert!(s["overflows"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(s["bins"], 782, "80 MHz from TTResult_SyncRate at 16 ps");
    let m = load_measurement(&out).unwrap();
    for (t, &n) in want.iter().enumerate() {
        assert_eq!(m.histogram[[0, 0, t]], n as f64, "bin {t}");
    }
}

#[test]
fn bad_files_and_arguments_are_named_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
    let records = [hydra_t3(false, 0, 10, 1), hydra_t3(false, 0, 20, 2)];
    let good = Ptu::new().finish(0x0101_0304, 12.5e-9, 4e-12, &records);
    let ptu = write(dir.path(), "good.ptu", &good);
    let out = dir.path().join("out");
    let out_s = out.to_str().unwrap().to_owned();
    let import = |file: &str, extra: &[&str]| {
        let mut args = vec!["import", "ptu", file, "--out", &out_s, "--scene", &scene];
        args.extend_from_slice(extra);
        run(&args)
    };
    let mut bad_magic = good.clone();
    bad_magic[0] = b'X';
    let truncated = &good[..good.len() - 3];
    let conflicting = write(
        dir.path(),
        "conflict.toml",
        GEOMETRY
            .replace("[sensor]\n", "[sensor]\nbin_width_ps = 50.0\n")
            .as_bytes(),
    );
    let cases: Vec<(Output, &str)> = vec![
        (
            import(&write(dir.path(), "magic.ptu", &bad_magic), &[]),
            "magic.ptu",
        ),
        (
            import(&write(dir.path(), "short.ptu", truncated), &[]),
            "short.ptu",
        ),
        (
            import(
                &write(
                    dir.path(),
                    "kind.ptu",
                    &Ptu::new().finish(0x0001_0309, 12.5e-9, 4e-12, &records),
                ),
                &[],
            ),
            "unknown record type 0x00010309",
        ),
        (import(&ptu, &["--bin-ps", "10"]), "not a whole multiple"),
        (import(&ptu, &["--pixels", "2y2"]), "--pixels"),
        (
            import(&ptu, &["--channels", "0,1", "--pixels", "1x1"]),
            "fewer than the 2 channels",
        ),
        (import(&ptu, &["--bins", "0"]), "--bins must be at least 1"),
        (
            import(&ptu, &["--channels", "0,1,0"]),
            "names channel 0 twice (entries 1 and 3)",
        ),
        (
            import(&ptu, &["--pixels", "100000x100000", "--bins", "64"]),
            "above the array limit",
        ),
        (
            run(&["import", "ptu", &ptu, "--out", &out_s]),
            "needs --scene",
        ),
        (
            run(&[
                "import",
                "ptu",
                &ptu,
                "--out",
                &out_s,
                "--scene",
                &conflicting,
            ]),
            "sensor.bin_width_ps",
        ),
    ];
    for (o, expect) in &cases {
        assert!(!o.status.success(), "expected a failure naming {expect}");
        let t = text(o);
        assert!(t.contains(expect), "expected {expect:?} in: {t}");
        assert!(!out.exists(), "a failed import left {}: {t}", out.display());
    }
    // No partial folder is left beside --out either.
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // A folder that already holds something is not overwritten.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "data").unwrap();
    let o = import(&ptu, &[]);
    assert!(
        !o.status.success() && text(&o).contains("already exists"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read_to_string(out.join("keep.txt")).unwrap(),
        "data"
    );
}

fn python_with(modules: &str) -> Option<std::path::PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let py = std::env::var_os("ALLPHOTONS_HDF5_PYTHON")
        .map_or_else(|| root.join(".venv/bin/python"), std::path::PathBuf::from);
    let ok = Command::new(&py)
        .env("NUMBA_DISABLE_JIT", "1")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    ok.then_some(py)
}

#[test]
fn a_ptu_file_imports_into_the_run_store_as_a_photon_mode_run() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
    let (ptu, want, _, photons, _) = hydra_t3_file(dir.path());
    let store = dir.path().join("runs");
    let store_s = store.to_str().unwrap();
    let out = dir.path().join("folder");
    let flags = [
        "--channels",
        "0,1,2,3",
        "--pixels",
        "2x2",
        "--bin-ps",
        "16",
        "--bins",
        "64",
        "--store",
        store_s,
    ];
    let s = import_json(&ptu, &out, &scene, &flags);
    let id = s["run_id"].as_str().expect("a run id").to_owned();
    // Every photon on a listed channel is a detection: the window's and the two past it (a T3
    // file's dtime range always has a code), not channel 5's.
    assert_eq!(s["run_detections"], photons + 2, "{s}");
    assert_eq!(s["photons_without_a_code"], 0);
    assert_eq!(s["laser_repetition_rate_hz"], 80e6);

    let runs = |args: &[&str]| {
        let mut all = vec!["runs", "--store", store_s];
        all.extend_from_slice(args);
        let o = run(&all);
        assert!(o.status.success(), "{}", text(&o));
        o
    };
    let m: serde_json::Value =
        serde_json::from_slice(&runs(&["show", &id, "--json"]).stdout).unwrap();
    assert_eq!(m["state"], "finished", "{m}");
    assert_eq!(m["stopped_by"], "end_of_data");
    assert_eq!(m["counters"]["photons"], photons);
    assert_eq!(m["counters"]["detections"], photons + 2);
    assert_eq!(m["parameters"]["laser_repetition_rate_hz"], 80e6);
    assert_eq!(m["parameters"]["time_window"]["bins"], 64);
    // The provenance names the PTU file and the scene with their checksums.
    let inputs = m["provenance"]["inputs"].as_array().unwrap();
    assert_eq!(inputs.len(), 2, "{m}");
    assert!(inputs[0]["path"].as_str().unwrap().ends_with("tpsf.ptu"));
    assert_eq!(inputs[0]["sha256"].as_str().unwrap().len(), 64);

    // The run's histogram is the measurement folder's, bin for bin, and the records'.
    let exported = dir.path().join("exported");
    runs(&["export", &id, "--out", exported.to_str().unwrap()]);
    let folder = load_measurement(&out).unwrap();
    let from_run = load_measurement(&exported).unwrap();
    assert_eq!(from_run.histogram, folder.histogram);
    assert_eq!(from_run.scene.sensor.bin_width_ps, 16.0);
    for (k, row) in want.iter().enumerate() {
        for (t, &n) in row.iter().enumerate() {
            assert_eq!(
                from_run.histogram[[k / 2, k % 2, t]],
                n as f64,
                "pixel {k}, bin {t}"
            );
        }
    }
    // The documents name the increments' HDF5 file, which holds the histogram too.
    let run_dir = store.join(&id);
    let docs = std::fs::read_to_string(run_dir.join("documents.jsonl")).unwrap();
    assert!(docs.contains("\"command\":\"import ptu\""), "{docs}");
    assert!(docs.contains("increments-0000.h5"));
    let h = hdf5_rust::Hdf5File::open(run_dir.join("increments-0000.h5")).unwrap();
    let (dims, counts) = h.read_u32("increments/counts").unwrap();
    assert_eq!(dims[1..], [2, 2, 64]);
    let total: u64 = counts.iter().map(|&c| u64::from(c)).sum();
    assert_eq!(total, photons);

    // Photon-HDF5 and NeXus exports work on it; h5py and phconvert check them where present.
    let ph = dir.path().join("run.h5");
    let nexus = dir.path().join("run.nxs");
    runs(&[
        "export",
        &id,
        "--format",
        "photon-hdf5",
        "--out",
        ph.to_str().unwrap(),
    ]);
    runs(&[
        "export",
        &id,
        "--format",
        "nexus",
        "--out",
        nexus.to_str().unwrap(),
    ]);
    let p = hdf5_rust::Hdf5File::open(&ph).unwrap();
    assert_eq!(
        p.read_i64("photon_data/timestamps").unwrap().1.len() as u64,
        photons + 2
    );
    match python_with("h5py, phconvert") {
        Some(py) => {
            let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
            let o = Command::new(py)
                .env("NUMBA_DISABLE_JIT", "1")
                .arg(root.join("scripts/check_hdf5.py"))
                .arg("--npy")
                .arg(&exported)
                .arg("--nexus")
                .arg(&nexus)
                .arg("--photon-hdf5")
                .arg(&ph)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", text(&o));
            assert!(text(&o).contains("ok photon-hdf5"), "{}", text(&o));
        }
        None if std::env::var_os("ALLPHOTONS_REQUIRE_HDF5_CHECK").is_some_and(|v| v == "1") => {
            panic!("ALLPHOTONS_REQUIRE_HDF5_CHECK=1 but no Python with h5py and phconvert")
        }
        None => eprintln!(
            "SKIPPED: phconvert's validation of the imported run's Photon-HDF5 (no .venv with \
             h5py and phconvert; scripts/apt-clients.sh --venv makes it)"
        ),
    }

    // An unknown record type and a truncated file are refused before a run is made.
    let mut bad = std::fs::read(&ptu).unwrap();
    let at = bad
        .windows(26)
        .position(|w| w == b"TTResultFormat_TTTRRecType")
        .unwrap();
    bad[at + 40..at + 48].copy_from_slice(&0x0001_0399u64.to_le_bytes());
    let unknown = write(dir.path(), "unknown.ptu", &bad);
    let good = std::fs::read(&ptu).unwrap();
    let truncated = write(dir.path(), "truncated.ptu", &good[..good.len() - 6]);
    for (file, says) in [(&unknown, "record type"), (&truncated, "truncated.ptu")] {
        let o = run(&[
            "import", "ptu", file, "--scene", &scene, "--store", store_s, "--bins", "64",
        ]);
        assert!(!o.status.success());
        assert!(text(&o).contains(says), "{}", text(&o));
    }
    let runs_now = std::fs::read_dir(&store).unwrap().count();
    assert_eq!(runs_now, 1, "no run for the refused files");
}

#[test]
fn a_run_from_a_file_without_a_sync_rate_needs_the_rate_given_at_export() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
    // PicoHarp T2 without TTResult_SyncRate: syncs on channel 0, photons on channel 1.
    let t2 = |channel: u32, time: u32| (channel << 28) | time;
    let mut records = Vec::new();
    for k in 0..50u32 {
        records.push(t2(0, 10_000 * k));
        records.push(t2(1, 10_000 * k + 5 + k % 7));
    }
    let ptu = write(
        dir.path(),
        "t2.ptu",
        &Ptu::new().finish(0x0001_0203, 4e-12, 4e-12, &records),
    );
    let store = dir.path().join("runs");
    let store_s = store.to_str().unwrap();
    let o = run(&[
        "import", "ptu", &ptu, "--scene", &scene, "--store", store_s, "--bins", "16", "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(s["out"].is_null(), "no folder without --out: {s}");
    assert!(s["laser_repetition_rate_hz"].is_null(), "{s}");
    let id = s["run_id"].as_str().unwrap();
    let h5 = dir.path().join("t2.h5");
    let export = |extra: &[&str]| {
        let mut all = vec![
            "runs",
            "--store",
            store_s,
            "export",
            id,
            "--format",
            "photon-hdf5",
            "--out",
        ];
        all.push(h5.to_str().unwrap());
        all.extend_from_slice(extra);
        run(&all)
    };
    // Unknown: the error says so and names the flag; nothing is written.
    let o = export(&[]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("repetition rate is unknown"), "{t}");
    assert!(t.contains("--laser-rep-rate-hz"), "{t}");
    assert!(!h5.exists());
    let o = export(&["--laser-rep-rate-hz", "25e6"]);
    assert!(o.status.success(), "{}", text(&o));
    let p = hdf5_rust::Hdf5File::open(&h5).unwrap();
    let (_, rate) = p
        .read_f64("photon_data/measurement_specs/laser_repetition_rate")
        .unwrap();
    assert_eq!(f64::from_bits(rate[0]), 25e6);
    assert_eq!(p.read_i64("photon_data/timestamps").unwrap().1.len(), 50);
}
