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

#[test]
fn hydraharp_t3_records_become_the_histogram_they_were_drawn_from() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write(dir.path(), "scene.toml", GEOMETRY.as_bytes());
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
        dir.path(),
        "tpsf.ptu",
        &Ptu::new().int("TTResult_SyncRate", 80_000_000).finish(
            0x0101_0304,
            12.5e-9,
            4e-12,
            &records,
        ),
    );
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
