//! `allphotons scan --sim` end to end: a 4 x 4 stage scan of the simulated tag, killed mid-way
//! with SIGKILL and resumed, against the Cramer-Rao bound of the same scene; and the pre-flight
//! refusals.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use allphotons_recon::localize::crb::cramer_rao;
use allphotons_recon::localize::synth::Tag;
use allphotons_recon::localize::Background;
use allphotons_sim_devices::scene::{TagScene, TagSceneConfig};

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

/// Plan of the test: 4 x 4 points, 50 ms of counting each at 40 % of 100 mW through the AOTF's
/// 0.9 peak transmission.
const GRID: [&str; 4] = ["--x-mm", "10,40,4", "--z-mm", "10,40,4"];
const DWELL_S: f64 = 0.05;
const EXCITATION_MW: f64 = 0.4 * 100.0 * 0.9;

fn points_recorded(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir.join("points"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".json"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// The point `stem` (`PPPP-RR`) of the scan in `dir` has its image in `points/STEM.h5`
/// (dataset `/point/image`, one row), read with the pure-Rust `hdf5-rust` reader, equal to
/// `points/STEM.npy` bit for bit.
fn assert_hdf5_image_is_the_npy(dir: &Path, stem: &str) {
    let points = dir.join("points");
    let h = hdf5_rust::Hdf5File::open(points.join(format!("{stem}.h5")))
        .unwrap_or_else(|e| panic!("{stem}.h5: {e}"));
    let (dims, bits) = h.read_f64("point/image").unwrap();
    let npy =
        allphotons_files::npy::read_array2(&points.join(format!("{stem}.npy")), "point image")
            .unwrap();
    assert_eq!(dims, [1, npy.nrows(), npy.ncols()], "{stem}");
    let want: Vec<u64> = npy.iter().map(|v| v.to_bits()).collect();
    assert!(bits == want, "{stem}.h5 differs from {stem}.npy");
    assert!(npy.sum() > 0.0, "{stem}: an empty image");
}

#[test]
fn killed_scan_resumes_without_repeats_and_its_error_is_within_the_cramer_rao_bound() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("scan");
    let dwell = DWELL_S.to_string();
    let mut child = Command::new(BIN)
        .args(["scan", "--sim"])
        .args(GRID)
        .args(["--dwell-s", &dwell, "--settle-s", "0.02", "--out"])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once 5 points are on disk.
    let t0 = Instant::now();
    while points_recorded(&dir).len() < 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "scan did not record 5 points"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "scan ended before it was killed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = points_recorded(&dir);
    assert!(
        (5..16).contains(&before.len()),
        "{} points at the kill",
        before.len()
    );
    // Every recorded point has its HDF5 image (written durably before the record, which
    // commits the point), equal to its .npy bit for bit: the kill lost at most the point it
    // interrupted.
    for name in &before {
        assert_hdf5_image_is_the_npy(&dir, name.trim_end_matches(".json"));
    }
    let kept: Vec<Vec<u8>> = before
        .iter()
        .flat_map(|n| {
            let stem = n.trim_end_matches(".json");
            [n.clone(), format!("{stem}.h5")]
        })
        .map(|n| std::fs::read(dir.join("points").join(n)).unwrap())
        .collect();
    let out = Command::new(BIN)
        .args(["scan", "--sim", "--json", "--resume"])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "resume failed: {stderr}");
    // The resumed process starts at the first unfinished point and records each point once.
    let first = stderr.lines().next().unwrap_or_default();
    assert!(
        first.contains(&format!(
            "point {}/16 (resumed after {})",
            before.len() + 1,
            before.len()
        )),
        "first progress line: {first}"
    );
    let after = points_recorded(&dir);
    assert_eq!(after.len(), 16, "{after:?}");
    let kept_names = before.iter().flat_map(|n| {
        let stem = n.trim_end_matches(".json");
        [n.clone(), format!("{stem}.h5")]
    });
    for (name, bytes) in kept_names.zip(&kept) {
        assert_eq!(
            &std::fs::read(dir.join("points").join(&name)).unwrap(),
            bytes,
            "{name} was rewritten"
        );
    }
    for name in &after {
        assert_hdf5_image_is_the_npy(&dir, name.trim_end_matches(".json"));
    }
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["points"].as_array().unwrap().len(), 16);
    for f in ["report.json", "report.md", "report.png"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    // The bound: the Cramer-Rao 3-D RMS error of the simulated tag at each commanded point at
    // this photon budget (constant background: dark counts plus ambient light).
    let scene = TagScene::new(TagSceneConfig::example()).unwrap();
    let mut crb2 = Vec::new();
    for p in report["points"].as_array().unwrap() {
        let mm: Vec<f64> = p["commanded_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let tags: Vec<Tag> = scene
            .tags_at(&mm, EXCITATION_MW)
            .into_iter()
            .map(|t| Tag {
                position: t.position,
                intensity: t.intensity * DWELL_S,
            })
            .collect();
        let b = cramer_rao(
            scene.wall(),
            &tags,
            Background::Constant,
            &[scene.background_rate() * DWELL_S],
            2,
        )
        .unwrap();
        crb2.push(b.rms_3d[0].powi(2));
    }
    let crb_rms = (crb2.iter().sum::<f64>() / crb2.len() as f64).sqrt();
    let rms = report["rms_error_m"].as_f64().unwrap();
    println!(
        "scan RMS error after the rigid fit {:.3} mm, Cramer-Rao RMS {:.3} mm, Fisher RMS at the estimates {:.3} mm",
        rms * 1e3,
        crb_rms * 1e3,
        report["rms_uncertainty_m"].as_f64().unwrap() * 1e3
    );
    // An efficient estimator reaches the bound; the rigid fit (6 parameters from 48
    // coordinates) lowers the residual RMS by sqrt(1 - 6/48). Twice the bound leaves room for
    // the spread of a 16-point RMS (about 18 % at one sigma) and nothing else.
    assert!(
        rms < 2.0 * crb_rms,
        "RMS error {rms} m vs Cramer-Rao {crb_rms} m"
    );
    // The fitted transform: stage x runs along the wall's x, stage z along the depth.
    let r = &report["rotation"];
    assert!(r[0][0].as_f64().unwrap() > 0.99, "rotation {r}");
    assert!(r[2][2].as_f64().unwrap() > 0.99, "rotation {r}");
}

#[test]
fn plans_outside_the_stage_limits_or_with_bad_values_are_refused_before_anything_moves() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args([
            "scan", "--sim", "--x-mm", "10,60,2", "--z-mm", "10,20,2", "--out",
        ])
        .arg(tmp.path().join("a"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("scan point 1 (60, 10) mm: axis 0 target 60 mm is outside the stage's soft limits [0, 50] mm; nothing was moved"),
        "{e}"
    );
    assert!(points_recorded(&tmp.path().join("a")).is_empty());
    let plan = tmp.path().join("plan.toml");
    std::fs::write(
        &plan,
        "[scan]\nx_mm = [10.0, 20.0, 2]\nz_mm = [10.0, 20.0, 2]\npower_percent = 140\nrepeat = 2\n",
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["scan", "--sim", "--plan"])
        .arg(&plan)
        .arg("--out")
        .arg(tmp.path().join("b"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    for key in ["scan.power_percent", "scan.repeat", "plan.toml"] {
        assert!(e.contains(key), "{key} not named: {e}");
    }
    assert!(!tmp.path().join("b").exists());
    // Implausible light is refused before the folder exists (issue 13: the folder was created
    // and the scan failed at the AOTF); 2100 nm is physical but beyond the rig's [laser] range.
    for (i, (flag, value, key)) in [
        ("--wavelength-nm", "100", "scan.wavelength_nm"),
        ("--power", "0", "scan.power_percent"),
        ("--wavelength-nm", "2100", "scan.wavelength_nm"),
        ("--dwell-s", "1e300", "scan.dwell_s"),
    ]
    .into_iter()
    .enumerate()
    {
        let dir = tmp.path().join(format!("light{i}"));
        let out = Command::new(BIN)
            .args(["scan", "--sim", "--x-mm", "10,20,2", "--z-mm", "10,20,2"])
            .args([flag, value, "--out"])
            .arg(&dir)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flag} {value}: exit 0");
        assert!(e.contains(key), "{flag} {value}: {e}");
        assert!(!dir.exists(), "{flag} {value}: created {}", dir.display());
    }
    // 1000 x 1000 points is refused at once, naming the bound, with no folder.
    let out = Command::new(BIN)
        .args([
            "scan",
            "--sim",
            "--x-mm",
            "10,20,1000",
            "--z-mm",
            "10,20,1000",
            "--out",
        ])
        .arg(tmp.path().join("huge"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("1000 x 1000 = 1000000 points") && e.contains("10000"),
        "{e}"
    );
    assert!(!tmp.path().join("huge").exists());
    // A second scan into the same folder is refused; resuming a folder without a scan names it.
    let out = Command::new(BIN)
        .args(["scan", "--sim", "--resume"])
        .arg(tmp.path())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(e.contains("scan.json: cannot read"), "{e}");
}

/// A daemon process that is killed when dropped (a failing test leaves no daemon behind).
struct Daemon(std::process::Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

impl std::ops::Deref for Daemon {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Daemon {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

/// `serve --sim` on `127.0.0.1:0` with its store in `store`; returns the process and base URL.
fn serve(store: &Path) -> (Daemon, String) {
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--sim", "--listen", "127.0.0.1:0", "--store"])
        .arg(store);
    let log = store.with_extension("serve.log");
    let (child, base) = common::spawn_listening(cmd, &log);
    (Daemon(child), base)
}

fn http(method: &str, url: &str, body: Option<serde_json::Value>) -> (u16, serde_json::Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into();
    let r = match method {
        "GET" => agent.get(url).call(),
        _ => agent
            .post(url)
            .header("Content-Type", "application/json")
            .send(body.unwrap_or(serde_json::json!({})).to_string()),
    };
    let mut r = r.unwrap();
    let code = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    (code, serde_json::from_str(&text).unwrap())
}

#[test]
fn scans_through_the_service_refuse_bad_plans_report_progress_abort_and_finish() {
    use serde_json::json;
    let tmp = tempfile::tempdir().unwrap();
    let (mut child, base) = serve(&tmp.path().join("runs"));
    let url = |p: &str| format!("{base}{p}");
    // Refusals change nothing.
    let (code, v) = http(
        "POST",
        &url("/api/scans"),
        Some(json!({"x_mm": [10, 20, 2], "z_mm": [10, 20, 2], "dwel_s": 1})),
    );
    assert_eq!((code, v["field"].as_str()), (400, Some("dwel_s")), "{v}");
    let (code, v) = http(
        "POST",
        &url("/api/scans"),
        Some(json!({"x_mm": [10, 20, 2], "z_mm": [10, 20, 2], "power_percent": 140})),
    );
    assert_eq!(
        (code, v["field"].as_str()),
        (422, Some("power_percent")),
        "{v}"
    );
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .contains("must be in (0, 100] %, got 140"),
        "{v}"
    );
    let (code, v) = http(
        "POST",
        &url("/api/scans"),
        Some(json!({"x_mm": [10, 60, 2], "z_mm": [10, 20, 2]})),
    );
    assert_eq!((code, v["field"].as_str()), (422, Some("x_mm")), "{v}");
    assert_eq!(
        v["error"],
        "scan point 1 (60, 10) mm: axis 0 target 60 mm is outside the stage's soft limits [0, 50] mm; nothing was changed"
    );
    let (code, v) = http("GET", &url("/api/scans"), None);
    assert_eq!(
        (code, v["scans"].as_array().unwrap().len()),
        (200, 0),
        "{v}"
    );
    let (code, _) = http("POST", &url("/api/scans/current/abort"), None);
    assert_eq!(code, 409);

    // A 4 x 4 scan, aborted after its first point; an acquisition meanwhile is refused.
    let (code, long) = http(
        "POST",
        &url("/api/scans"),
        Some(json!({"x_mm": [10, 40, 4], "z_mm": [10, 40, 4], "dwell_s": 0.3})),
    );
    assert_eq!(code, 201, "{long}");
    assert_eq!(
        (long["state"].as_str(), long["total"].as_u64()),
        (Some("running"), Some(16))
    );
    let id = long["id"].as_str().unwrap().to_owned();
    let t = Instant::now();
    // The status reports the scan source's emission while a point is being counted.
    let mut seen_emitting = false;
    loop {
        let (_, st) = http("GET", &url("/api/status"), None);
        if st["laser_emitting"] == true {
            assert_eq!(
                st["laser"]["reported_by"], "scan source (simulated optics)",
                "{st}"
            );
            seen_emitting = true;
        }
        let (_, v) = http("GET", &url(&format!("/api/scans/{id}")), None);
        if v["done"].as_u64().unwrap() >= 1 && seen_emitting {
            assert_eq!(
                v["points"].as_array().unwrap().len() as u64,
                v["done"].as_u64().unwrap()
            );
            assert_eq!(v["plan"]["points_mm"].as_array().unwrap().len(), 16);
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let (code, v) = http(
        "POST",
        &url("/api/acquisitions"),
        Some(json!({"duration_s": 0.2, "wavelength_nm": 628, "power_percent": 40})),
    );
    assert_eq!(code, 409, "{v}");
    let (code, v) = http("POST", &url("/api/scans/current/abort"), None);
    assert_eq!((code, v["state"].as_str()), (200, Some("cancelled")), "{v}");
    let done = v["done"].as_u64().unwrap();
    assert!((1..16).contains(&done), "{v}");
    let t = Instant::now();
    loop {
        let (_, st) = http("GET", &url("/api/status"), None);
        if st["laser_emitting"] == false {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "emission still reported on: {st}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    // A 2 x 2 scan through the command line client, to the end.
    let out = Command::new(BIN)
        .args([
            "scan", "--server", &base, "--x-mm", "10,40,2", "--z-mm", "10,40,2",
        ])
        .args(["--dwell-s", "0.05", "--settle-s", "0.01", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["state"].as_str(), v["done"].as_u64(), v["total"].as_u64()),
        (Some("complete"), Some(4), Some(4)),
        "{v}"
    );
    assert_eq!(v["report"]["points"].as_array().unwrap().len(), 4);
    let rms = v["rms_error_m"].as_f64().unwrap();
    assert!(rms.is_finite() && rms < 0.01, "RMS error {rms} m");
    let folder = Path::new(v["folder"].as_str().unwrap());
    for f in ["report.json", "report.md", "report.png"] {
        assert!(folder.join(f).exists(), "{f}");
    }
    let (_, v) = http("GET", &url("/api/scans"), None);
    let states: Vec<&str> = v["scans"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["state"].as_str().unwrap())
        .collect();
    assert_eq!(states, ["incomplete", "complete"], "{v}");

    // The event stream starts with the status, then the last scan.
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(10)))
        .build()
        .into();
    let mut r = agent.get(&url("/api/events")).call().unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(r.body_mut().as_reader()));
    let mut event = String::new();
    let scan = loop {
        let l = lines.next().unwrap().unwrap();
        if let Some(e) = l.strip_prefix("event: ") {
            event = e.to_owned();
        } else if let Some(d) = l.strip_prefix("data: ") {
            if event == "scan" {
                break serde_json::from_str::<serde_json::Value>(d).unwrap();
            }
        }
    };
    assert_eq!(scan["state"], "complete");
    assert_eq!(scan["done"], 4);
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    assert!(child.wait().unwrap().success());
}

/// The points of a scan folder, in order.
fn point_records(dir: &Path) -> Vec<serde_json::Value> {
    points_recorded(dir)
        .iter()
        .map(|n| {
            serde_json::from_slice(&std::fs::read(dir.join("points").join(n)).unwrap()).unwrap()
        })
        .collect()
}

/// The largest 1-sigma (any tag, any axis) of a point, mm.
fn worst_sigma_mm(p: &serde_json::Value) -> f64 {
    p["tags"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|t| t["uncertainty_m"].as_array().unwrap().clone())
        .map(|s| s.as_f64().unwrap() * 1e3)
        .fold(0.0, f64::max)
}

/// `scan --adaptive --until tag-mm:P`: each point counts in steps of the dwell until its tag's
/// 1-sigma is within P mm on every axis. The Fisher sigma falls as 1/sqrt(photons), so a
/// fixed-dwell scan of the same points predicts the counting time each needs,
/// dwell x (sigma / P)^2: the adaptive points stop at precision, within P, at no less than
/// that time less one step and at most 30 % more than it plus one step. A target that cannot
/// be met in the longest dwell ends every point at its time limit.
#[test]
fn an_adaptive_scan_gives_each_point_the_dwell_its_precision_needs() {
    let tmp = tempfile::tempdir().unwrap();
    let line = ["--x-mm", "10,40,2", "--z-mm", "10,40,2"];
    let scan = |name: &str, extra: &[&str]| {
        let dir = tmp.path().join(name);
        let o = Command::new(BIN)
            .args(["scan", "--sim", "--json"])
            .args(line)
            .args(["--dwell-s", "0.05", "--settle-s", "0.01", "--out"])
            .arg(&dir)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        point_records(&dir)
    };
    let fixed = scan("fixed", &[]);
    let target_mm = 1.0;
    let adaptive = scan(
        "adaptive",
        &["--adaptive", "--until", "tag-mm:1", "--max-dwell-s", "3"],
    );
    assert_eq!((fixed.len(), adaptive.len()), (4, 4));
    for (f, a) in fixed.iter().zip(&adaptive) {
        assert!(f["stopped_by"].is_null(), "{f}");
        assert_eq!(f["dwell_s"], 0.05);
        let needed_s = 0.05 * (worst_sigma_mm(f) / target_mm).powi(2);
        // The test means something only if the target needs several steps.
        assert!(needed_s > 0.2, "{needed_s} s");
        let dwell = a["dwell_s"].as_f64().unwrap();
        assert_eq!(a["stopped_by"], "precision", "{a}");
        assert!(worst_sigma_mm(a) <= target_mm, "{a}");
        assert!(
            dwell >= needed_s - 0.05 - 1e-9 && dwell <= 1.3 * needed_s + 0.05 + 1e-9,
            "dwell {dwell} s, needed {needed_s} s"
        );
    }
    let limited = scan(
        "limited",
        &[
            "--adaptive",
            "--until",
            "tag-mm:0.01",
            "--max-dwell-s",
            "0.15",
        ],
    );
    for p in &limited {
        assert_eq!(p["stopped_by"], "time_limit", "{p}");
        assert!((p["dwell_s"].as_f64().unwrap() - 0.15).abs() < 1e-9, "{p}");
        assert!(worst_sigma_mm(p) > 0.01, "{p}");
    }
    // Refused by name before anything moves.
    for (args, says) in [
        (vec!["--adaptive"], "--until"),
        (
            vec!["--adaptive", "--until", "mu-a:2%"],
            "scan.until: \"mu-a:2%\": a scan stops its points on tag precision only",
        ),
        (
            vec!["--adaptive", "--until", "tag-mm:1", "--max-dwell-s", "0.01"],
            "scan.max_dwell_s: must be in [dwell_s = 0.05, 3600] s, got 0.01",
        ),
    ] {
        let o = Command::new(BIN)
            .args(["scan", "--sim"])
            .args(line)
            .args(["--dwell-s", "0.05", "--out"])
            .arg(tmp.path().join("refused"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "{args:?}: {err}");
    }
}
