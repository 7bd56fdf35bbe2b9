//! The `allphotons` binary through its command line: outputs, exit codes and error messages.

use std::path::Path;
use std::process::{Command, Output};

fn allphotons(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(args)
        .output()
        .expect("binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn synth(dir: &Path, extra: &[&str]) {
    let mut args = vec![
        "synth",
        "scatter",
        "--out",
        dir.to_str().unwrap(),
        "--pixels",
        "16",
        "--bins",
        "40",
        "--photons",
        "1e6",
    ];
    args.extend_from_slice(extra);
    let o = allphotons(&args);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
}

#[test]
fn synth_then_recon_writes_the_documented_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &["--mask", "wedge"]);
    for f in ["histogram.npy", "scene.toml", "mask.npy"] {
        assert!(meas.join(f).exists(), "{f} missing");
    }
    let out = tmp.path().join("r");
    let o = allphotons(&[
        "recon",
        meas.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--format",
        "nexus",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // `--format nexus`: the folder's histogram bin for bin and the result in SI units, read
    // back with a pure-Rust HDF5 reader independent of the writer.
    let nxs = hdf5_rust::Hdf5File::open(out.join("result.nxs")).unwrap();
    let f64s = |name: &str| -> Vec<f64> {
        let (_, bits) = nxs.read_f64(name).unwrap();
        bits.into_iter().map(f64::from_bits).collect()
    };
    let m = allphotons_files::folder::load_measurement(&meas).unwrap();
    assert_eq!(
        f64s("entry/data/counts"),
        m.histogram.iter().copied().collect::<Vec<_>>()
    );
    let mu = f64s("entry/result/mu_s_prime")[0];
    let want = v["mu_s_prime_per_mm"].as_f64().unwrap() * 1e3;
    assert!((mu - want).abs() <= 1e-12 * want, "{mu} 1/m against {want}");
    assert_eq!(
        nxs.read_attr_str("entry/result/mu_a", "units").unwrap(),
        "1/m"
    );
    let (ny, nx, _) = m.histogram.dim();
    assert_eq!(
        nxs.dataset_shape("entry/result/target").unwrap(),
        vec![ny, nx]
    );
    if let Some(sigma) = v["mu_s_prime_sigma_per_mm"].as_f64() {
        let got = f64s("entry/result/mu_s_prime_errors")[0];
        assert!((got - sigma * 1e3).abs() <= 1e-12 * got, "{got}");
    }
    for key in [
        "mu_a_per_mm",
        "mu_s_prime_per_mm",
        "kernel",
        "iterations",
        "misfit",
        "wall_time_s",
        "model",
    ] {
        assert!(!v[key].is_null(), "result.json lacks {key}");
    }
    assert_eq!(v["kernel"], "extrapolated");
    assert_eq!(v["model"], "full-slab");
    // the image sum it used, and the Poisson noise of a model-drawn folder
    assert!(
        v["image_pairs"].as_u64().unwrap() > 4,
        "{}",
        v["image_pairs"]
    );
    assert_eq!(v["image_pairs_setting"], "converged");
    assert_eq!(v["count_dispersion"], 1.0);
    assert!(v["replay_effective_photons"].is_null());
    assert!(v["model_bias_test"]["statistic"]
        .as_f64()
        .unwrap()
        .is_finite());
    let musp = v["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!((musp - 1.0).abs() < 0.05, "mu_s' {musp}");
    for f in [
        "result.json",
        "target.npy",
        "target.png",
        "comparison.png",
        "curve.png",
        "convergence.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    assert!(v["files"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f == "convergence.png"));
    // Provenance: this build's version and commit, a UTC time, the command line and the
    // SHA-256 of each input file, checked against an independent digest (sha256sum) where the
    // machine has one.
    let p = &v["provenance"];
    assert_eq!(p["software"], "allphotons");
    assert_eq!(p["version"], env!("CARGO_PKG_VERSION"));
    // The commit the binary was built from: this checkout's HEAD (cargo built both from it).
    let head = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
    assert_eq!(p["commit"], head.as_deref().unwrap_or("unknown"));
    let utc = p["utc"].as_str().unwrap();
    assert!(
        utc.len() == 24 && utc.ends_with('Z') && utc.as_bytes()[10] == b'T',
        "{utc}"
    );
    assert_eq!(p["command"][1], "recon");
    assert_eq!(p["command"][2], meas.to_str().unwrap());
    let inputs = p["inputs"].as_array().unwrap();
    let names: Vec<&str> = inputs
        .iter()
        .map(|i| i["path"].as_str().unwrap().rsplit('/').next().unwrap())
        .collect();
    assert_eq!(names, ["scene.toml", "histogram.npy", "mask.npy"]);
    for i in inputs {
        let path = i["path"].as_str().unwrap();
        assert_eq!(
            i["bytes"].as_u64().unwrap(),
            std::fs::metadata(path).unwrap().len()
        );
        if let Ok(o) = Command::new("sha256sum").arg(path).output() {
            let text = String::from_utf8_lossy(&o.stdout);
            assert_eq!(
                i["sha256"].as_str().unwrap(),
                text.split(' ').next().unwrap()
            );
        }
    }
    assert!(
        v["settings"]["weights_detail"]["l1"].as_f64().is_some(),
        "{}",
        v["settings"]
    );
    assert_eq!(v["lateral"], "periodic");
}

/// Every command logs through tracing with `--log-format`: with RUST_LOG=info a recon's events
/// reach stderr as JSON objects, and without RUST_LOG a successful one-shot command logs
/// nothing below a warning.
#[test]
fn every_command_logs_in_the_format_asked_for() {
    let tmp = tempfile::tempdir().unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &[]);
    let run = |rust_log: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_allphotons"));
        cmd.args(["--log-format", "json", "recon"])
            .arg(&meas)
            .arg("--out")
            .arg(tmp.path().join("r"));
        match rust_log {
            Some(level) => cmd.env("RUST_LOG", level),
            None => cmd.env_remove("RUST_LOG"),
        };
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        stderr(&o)
    };
    let quiet = run(None);
    assert!(quiet.is_empty(), "{quiet}");
    let verbose = run(Some("info"));
    let lines: Vec<serde_json::Value> = verbose
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert!(!lines.is_empty(), "no events at RUST_LOG=info");
    for l in &lines {
        assert!(l["level"].is_string() && l["fields"].is_object(), "{l}");
    }
}

#[test]
fn thesis_preset_and_kernel_are_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &["--model", "thesis", "--kernel", "thesis"]);
    let out = tmp.path().join("r");
    let o = allphotons(&[
        "recon",
        meas.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--preset",
        "thesis",
        "--model",
        "thesis",
        "--kernel",
        "thesis",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["kernel"], "thesis");
    assert_eq!(v["settings"]["medium_solver"], "rmsprop");
    assert_eq!(v["settings"]["mu_a_estimate"], "naive");
}

/// The shipped replay folder: the dispersion comes from its scene.toml (1e7 counts from
/// 999 392 effective photons: 1 + 1e7 / 999 392 = 11.006), the image-pair count is the one
/// asked for, and --image-pairs is refused with the thesis kernel, whose four terms define it.
#[test]
fn replay_folder_reports_its_dispersion_and_the_image_pairs_used() {
    let tmp = tempfile::tempdir().unwrap();
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim-devices/data/slab2x8-a");
    let out = tmp.path().join("r");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "recon",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        allphotons(&args)
    };
    let o = run(&["--image-pairs", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["image_pairs"], 3);
    assert_eq!(v["image_pairs_setting"], "3");
    let d = v["count_dispersion"].as_f64().unwrap();
    assert!(
        (d - (1.0 + 1e7 / 999_392.18)).abs() < 1e-3,
        "dispersion {d}"
    );
    assert_eq!(v["model_bias_test"]["dispersion"], v["count_dispersion"]);
    let o = run(&["--kernel", "thesis", "--image-pairs", "3"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--image-pairs"), "{}", stderr(&o));
}

fn replace_in(path: &Path, from: &str, to: &str) {
    let s = std::fs::read_to_string(path).unwrap();
    assert!(s.contains(from), "{from:?} not in {}", path.display());
    std::fs::write(path, s.replacen(from, to, 1)).unwrap();
}

#[test]
fn bad_inputs_fail_with_a_message_naming_the_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("r");
    let run = |dir: &Path| {
        allphotons(&[
            "recon",
            dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
    };
    // a folder that does not exist
    let o = run(&tmp.path().join("nowhere"));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nowhere"), "{}", stderr(&o));
    // non-physical and unknown keys
    let cases: &[(&str, &str, &str)] = &[
        ("d1_mm = 8.0", "d1_mm = -3.0", "medium.d1_mm"),
        // Finite but not physical (exited 0 with no flag before issue 13).
        ("d1_mm = 8.0", "d1_mm = 1e300", "medium.d1_mm"),
        ("n = 1.4", "n = 40.0", "medium.n"),
        ("n = 1.4", "n = 0.5", "medium.n"),
        (
            "bin_width_ps = 50.0",
            "bin_width_ps = nan",
            "sensor.bin_width_ps",
        ),
        ("[medium]", "[medium]\ncolour = \"red\"", "medium.colour"),
    ];
    for (i, (from, to, key)) in cases.iter().enumerate() {
        let meas = tmp.path().join(format!("bad{i}"));
        synth(&meas, &[]);
        replace_in(&meas.join("scene.toml"), from, to);
        let o = run(&meas);
        assert!(!o.status.success(), "{key}: exit 0");
        assert!(stderr(&o).contains(key), "{key}: {}", stderr(&o));
        assert!(!out.join("result.json").exists(), "{key}: wrote a result");
    }
    // a histogram of the wrong dtype
    let meas = tmp.path().join("dtype");
    synth(&meas, &[]);
    let mut bytes = std::fs::read(meas.join("histogram.npy")).unwrap();
    let pos = bytes.windows(3).position(|w| w == b"<f8").unwrap();
    bytes[pos..pos + 3].copy_from_slice(b"<i8");
    std::fs::write(meas.join("histogram.npy"), bytes).unwrap();
    let o = run(&meas);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("histogram.npy") && stderr(&o).contains("int64"),
        "{}",
        stderr(&o)
    );
    // a Gaussian spot without its width is a scene error naming the key
    let meas = tmp.path().join("illum");
    synth(&meas, &[]);
    replace_in(
        &meas.join("scene.toml"),
        "kind = \"uniform\"",
        "kind = \"gaussian\"",
    );
    let o = run(&meas);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("illumination.sigma_mm"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn gaussian_spot_illumination_round_trips() {
    let tmp = tempfile::tempdir().unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &["--spot-sigma-mm", "10", "--pitch-mm", "3"]);
    let out = tmp.path().join("r");
    let o = allphotons(&[
        "recon",
        meas.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let musp = v["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!((musp - 1.0).abs() < 0.05, "mu_s' {musp}");
}

#[test]
fn bad_flags_fail() {
    let tmp = tempfile::tempdir().unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &[]);
    let o = allphotons(&[
        "recon",
        meas.to_str().unwrap(),
        "--out",
        tmp.path().join("r").to_str().unwrap(),
        "--tv=-1",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--tv"), "{}", stderr(&o));
    let o = allphotons(&[
        "synth",
        "scatter",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--photons=-5",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--photons"));
}

#[test]
fn simulate_mc_prints_json_totals_and_writes_a_measurement_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mc");
    let o = allphotons(&[
        "simulate",
        "mc",
        "--slab-mm",
        "4",
        "--mu-a",
        "0.01",
        "--mu-s",
        "1",
        "--g",
        "0",
        "--n",
        "1.4",
        "--mask",
        "a",
        "--mask-depth-mm",
        "2",
        "--source",
        "plane",
        "--photons",
        "40000",
        "--seed",
        "3",
        "--white",
        "--pixels",
        "8",
        "--pitch-mm",
        "1.5",
        "--bins",
        "16",
        "--counts",
        "1e4",
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--quiet",
    ]);
    assert!(o.status.success(), "simulate failed: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in ["reflectance", "transmittance", "absorbed"] {
        let (value, err) = (
            v[key]["value"].as_f64().unwrap(),
            v[key]["stderr"].as_f64().unwrap(),
        );
        assert!(
            value > 0.0 && value < 1.0 && err > 0.0 && err < 0.05,
            "{key}: {value} +- {err}"
        );
    }
    assert_eq!(v["photons"].as_u64(), Some(40000));
    assert!(v["scattering_events_per_s"].as_f64().unwrap() > 0.0);
    // Energy balance: specular + R + T + medium + mask + truncated = 1.
    let sum: f64 = [
        "reflectance",
        "transmittance",
        "absorbed",
        "mask_absorbed",
        "truncated",
    ]
    .iter()
    .map(|k| v[k]["value"].as_f64().unwrap())
    .sum::<f64>()
        + v["specular"].as_f64().unwrap();
    assert!((sum - 1.0).abs() < 1e-9, "balance {sum}");
    for f in [
        "histogram.npy",
        "scene.toml",
        "mask.npy",
        "photons.replay",
        "mc.json",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // The folder is a valid measurement: it states the simulated slab, and the
    // reconstruction's own reader loads it and fits all of its counts.
    let scene = std::fs::read_to_string(out.join("scene.toml")).unwrap();
    assert!(
        scene.contains("d1_mm = 2.0") && scene.contains("mu_s_prime_per_mm = 1.0"),
        "{scene}"
    );
    let fitted = out.with_extension("recon");
    let o = allphotons(&[
        "recon",
        out.to_str().unwrap(),
        "--out",
        fitted.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        o.status.success(),
        "recon of the Monte Carlo folder: {}",
        stderr(&o)
    );
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(r["photons"].as_f64().unwrap() > 0.0, "{r}");
}

#[test]
fn simulate_mc_rejects_bad_optics_by_name() {
    let o = allphotons(&[
        "simulate",
        "mc",
        "--slab-mm",
        "4",
        "--mu-a",
        "0.01",
        "--mu-s",
        "1",
        "--g",
        "1.5",
        "--n",
        "1.4",
        "--photons",
        "10",
        "--seed",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("g: must be in (-1, 1), got 1.5"),
        "{}",
        stderr(&o)
    );
    let o = allphotons(&[
        "simulate",
        "mc",
        "--slab-mm",
        "4",
        "--mu-a",
        "0.01",
        "--mu-s",
        "1",
        "--g",
        "0",
        "--n",
        "1.4",
        "--mask",
        "a",
        "--mask-depth-mm",
        "5",
        "--photons",
        "10",
        "--seed",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("mask depth_mm"), "{}", stderr(&o));
}

#[test]
fn bench_spad_prints_figures_and_rejects_bad_flags() {
    let o = allphotons(&["bench", "spad", "--frames", "8", "--repeat", "1", "--json"]);
    assert!(o.status.success(), "bench spad failed: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["frames"], 8);
    assert_eq!(v["timestamps_per_pass"], 8 * 1024);
    assert!(v["fused_histogram"]["timestamps_per_s"].as_f64().unwrap() > 0.0);
    let o = allphotons(&["bench", "spad", "--codes", "gamma"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--codes must be uniform or pulse, got gamma"),
        "{}",
        stderr(&o)
    );
}

/// Discovery lists what it can and reports what it cannot (no USB access in containers) without
/// failing or panicking (docs/design.md 3: rusb's global helpers panic there).
#[test]
fn devices_lists_without_panicking() {
    let o = allphotons(&["devices", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["devices"].is_array() && v["problems"].is_array(), "{v}");
    for d in v["devices"].as_array().unwrap() {
        assert!(
            ["serial", "usb", "hid"].contains(&d["transport"].as_str().unwrap()),
            "{d}"
        );
    }
}

/// `udev-rules` writes one well-formed rule for every USB/HID id in the registry, in the
/// subsystem its transport puts the node in, with the group and a stable name; a shared
/// vendor-wide id gets one rule; a hostile group name is refused.
#[test]
fn udev_rules_cover_every_registered_usb_id() {
    use allphotons_config::registry::{Transport, DRIVERS};
    let o = allphotons(&["udev-rules", "--group", "lab"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    let rules: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .collect();
    for r in &rules {
        for token in r.split(", ") {
            let ok = ["==", "+=", "="].iter().any(|op| {
                token.split_once(op).is_some_and(|(k, v)| {
                    !k.is_empty()
                        && k.chars()
                            .all(|c| c.is_ascii_alphanumeric() || "{}_".contains(c))
                        && v.len() >= 2
                        && v.starts_with('"')
                        && v.ends_with('"')
                })
            });
            assert!(ok, "malformed token {token:?} in {r}");
        }
        assert!(
            r.contains("GROUP=\"lab\", MODE=\"0660\", SYMLINK+=\"allphotons-"),
            "{r}"
        );
    }
    let mut expected = Vec::new();
    for d in DRIVERS {
        let subsystem = match d.transport {
            Transport::Usb | Transport::VendorLibrary => "usb",
            Transport::Hid => "hidraw",
            Transport::Serial | Transport::SerialOrLaserBus => "tty",
            Transport::Sim | Transport::File => continue,
        };
        for id in d.usb_ids {
            let mut m = format!(
                "SUBSYSTEM==\"{subsystem}\", ATTRS{{idVendor}}==\"{:04x}\"",
                id.vid
            );
            if let Some(p) = id.pid {
                m += &format!(", ATTRS{{idProduct}}==\"{p:04x}\"");
            }
            let found: Vec<_> = rules.iter().filter(|r| r.starts_with(&m)).collect();
            assert!(!found.is_empty(), "no rule for {} {m}", d.name);
            if !expected.contains(&m) {
                expected.push(m);
            }
        }
    }
    // FTDI's vendor-wide id is registered for two stage drivers but ruled once.
    assert_eq!(rules.len(), expected.len(), "{text}");
    assert!(text.contains("allphotons-lmm5-%s{serial}"), "{text}");
    let bad = allphotons(&["udev-rules", "--group", "x\", RUN+=\"/bin/sh"]);
    assert!(!bad.status.success());
    assert!(
        stderr(&bad).contains("a group name is letters, digits, - and _ only"),
        "{}",
        stderr(&bad)
    );
}

/// `devices --drivers` prints the registry itself, entry for entry: the table `rig.toml`
/// validation reads is the one the operator sees.
#[test]
fn devices_drivers_prints_the_registry() {
    use allphotons_config::registry::DRIVERS;
    let o = allphotons(&["devices", "--drivers", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let printed = v["drivers"].as_array().unwrap();
    assert_eq!(printed.len(), DRIVERS.len(), "{v}");
    for (p, d) in printed.iter().zip(DRIVERS) {
        assert_eq!(p["name"], d.name.as_str(), "{p}");
        assert_eq!(p["role"], d.kind.role(), "{p}");
        assert_eq!(p["transport"], d.transport.as_str(), "{p}");
        assert_eq!(p["served"], d.served, "{p}");
        assert_eq!(
            p["usb_ids"].as_array().unwrap().len(),
            d.usb_ids.len(),
            "{p}"
        );
    }
    let text = allphotons(&["devices", "--drivers"]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert_eq!(text.lines().count(), DRIVERS.len(), "{text}");
    assert!(
        text.contains("lmm5") && text.contains("1bdb:0300"),
        "{text}"
    );
}

#[test]
fn simulate_mc_two_layers_and_a_reflectance_histogram_from_the_replay() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mc");
    let o = allphotons(&[
        "simulate",
        "mc",
        "--slab-mm",
        "1",
        "--mu-a",
        "0.05",
        "--mu-s",
        "2",
        "--g",
        "0.5",
        "--n",
        "1.4",
        "--layer2-mm",
        "1",
        "--layer2-mu-s",
        "4",
        "--layer2-n",
        "1.33",
        "--photons",
        "20000",
        "--seed",
        "4",
        "--white",
        "--pixels",
        "16",
        "--pitch-mm",
        "1",
        "--bins",
        "40",
        "--irf-fwhm-ps",
        "0",
        "--counts",
        "0",
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--quiet",
    ]);
    assert!(o.status.success(), "simulate failed: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["layers"].as_u64(), Some(2));
    let rd = v["reflectance"]["value"].as_f64().unwrap();
    let sum: f64 = [
        "reflectance",
        "transmittance",
        "absorbed",
        "mask_absorbed",
        "truncated",
    ]
    .iter()
    .map(|k| v[k]["value"].as_f64().unwrap())
    .sum::<f64>()
        + v["specular"].as_f64().unwrap();
    assert!((sum - 1.0).abs() < 1e-9, "balance {sum}");
    // The stack is 2 mm thick: the measurement folder's mask plane defaults to its middle.
    let scene = std::fs::read_to_string(out.join("scene.toml")).unwrap();
    assert!(scene.contains("d1_mm = 1.0"), "{scene}");
    let refl = tmp.path().join("refl");
    let o = allphotons(&[
        "simulate",
        "replay",
        out.join("photons.replay").to_str().unwrap(),
        "--out",
        refl.to_str().unwrap(),
        "--face",
        "entry",
        "--pixels",
        "64",
        "--pitch-mm",
        "1",
        "--bins",
        "400",
        "--t0-ps=-100",
        "--irf-fwhm-ps",
        "0",
        "--counts",
        "0",
    ]);
    assert!(o.status.success(), "replay failed: {}", stderr(&o));
    let cube: ndarray::Array3<f64> = ndarray_npy::read_npy(refl.join("reflectance.npy")).unwrap();
    // The photons that left through the entry face within the 64 mm field and 20 ns window:
    // (nearly) all of the diffuse reflectance of the run, at the run's mu_a per layer.
    let drawn = cube.sum();
    assert!(
        drawn <= rd * (1.0 + 1e-6) && drawn > 0.99 * rd,
        "{drawn} vs R_d {rd}"
    );
}

/// `--background uniform` and `--model perforated-sheet` reach the reconstruction and
/// result.json. A floor of 20 % of the signal (synth's Poisson dark counts) in a window that
/// starts 400 ps before the light is estimated within 5 % and leaves mu_s' within 3 % of the
/// floor-free twin (the issue's bounds); in a window with no bins before the light the floor
/// rests on the tail, and the result must say so rather than pass as a good one.
#[test]
fn a_background_floor_is_fitted_and_reported_when_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let recon = |dir: &Path, extra: &[&str]| -> serde_json::Value {
        let out = dir.with_extension("out");
        let mut args = vec![
            "recon",
            dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        let o = allphotons(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    // 1e6 photons over 16 x 16 pixels x 40 bins: 20 % of that per pixel and bin.
    let floor = 0.2 * 1e6 / (16.0 * 16.0 * 40.0);
    let floor_arg = format!("{floor}");
    let (clean, floored) = (tmp.path().join("clean"), tmp.path().join("floored"));
    synth(&clean, &["--mask", "wedge", "--t0-ps=-400"]);
    synth(
        &floored,
        &[
            "--mask",
            "wedge",
            "--t0-ps=-400",
            "--dark-per-bin",
            &floor_arg,
        ],
    );
    let c = recon(&clean, &[]);
    assert_eq!(c["background"], "off");
    assert_eq!(c["background_per_bin"], 0.0);
    // The 1-sigma intervals are reported; at 1e6 photons mu_s' is known to a few percent.
    let (mus, sigma) = (
        c["mu_s_prime_per_mm"].as_f64().unwrap(),
        c["mu_s_prime_sigma_per_mm"].as_f64().unwrap(),
    );
    assert!(sigma > 0.0 && sigma < 0.05 * mus, "mu_s' {mus} +- {sigma}");
    assert!(c["mu_a_sigma_per_mm"].as_f64().unwrap() > 0.0);
    assert_eq!(c["settings"]["weights"], "relative");
    let v = recon(&floored, &["--background", "uniform"]);
    assert_eq!(v["background"], "uniform");
    let got = v["background_per_bin"].as_f64().unwrap();
    assert!(
        (got - floor).abs() <= 0.05 * floor,
        "floor {got} per bin, synthesised {floor}"
    );
    let sigma = v["background_sigma_per_bin"].as_f64().unwrap();
    assert!(sigma > 0.0 && sigma < 0.05 * floor, "sigma {sigma}");
    let (a, b) = (
        c["mu_s_prime_per_mm"].as_f64().unwrap(),
        v["mu_s_prime_per_mm"].as_f64().unwrap(),
    );
    assert!(
        (b - a).abs() <= 0.03 * a,
        "mu_s' {b} with the floor, {a} without"
    );
    // No bins before the light: the floor is a tail fit, flagged as such.
    let late = tmp.path().join("late");
    synth(&late, &["--mask", "wedge", "--dark-per-bin", &floor_arg]);
    let v = recon(&late, &["--background", "uniform"]);
    assert_eq!(v["low_confidence"], true, "{v}");
    assert!(
        v["low_confidence_reasons"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r
                .as_str()
                .unwrap()
                .starts_with("background: the window has no bins")),
        "{}",
        v["low_confidence_reasons"]
    );
    let v = recon(&clean, &["--model", "perforated-sheet"]);
    assert_eq!(v["model"], "perforated-sheet");
    let v = recon(&clean, &["--weights", "discrepancy", "--l1", "2e-3"]);
    assert_eq!(v["settings"]["weights"], "discrepancy");
    assert_eq!(v["weights_chosen"]["rule"], "discrepancy");
    assert!(
        v["weights_chosen"]["scale"].as_f64().unwrap() >= 1.0,
        "{}",
        v["weights_chosen"]
    );
    let o = allphotons(&["recon", clean.to_str().unwrap(), "--background", "grey"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--background"), "{}", stderr(&o));
}

/// `--model auto` fits from the simplest candidate up and keeps the first whose model-bias
/// test passes, listing what it tried; on data the full slab made of a clear slab it stops at
/// the full slab; on the full slab's data of a wedge mask (a mask that light crosses once,
/// which is not physical) the full slab's re-crossing test names what counting the
/// re-crossings would move.
#[test]
fn the_automatic_model_keeps_the_simplest_candidate_that_passes_and_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let auto = |dir: &Path, out: &Path| -> serde_json::Value {
        let o = allphotons(&[
            "recon",
            dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
            "--model",
            "auto",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let clear = tmp.path().join("clear.npy");
    ndarray_npy::write_npy(&clear, &ndarray::Array2::<f64>::ones((16, 16))).unwrap();
    let meas = tmp.path().join("m");
    synth(&meas, &["--mask", clear.to_str().unwrap()]);
    let v = auto(&meas, &tmp.path().join("r1"));
    let choice = &v["model_choice"];
    assert_eq!(choice["kept"], "full-slab/off", "{choice}");
    assert_eq!(v["recrossing_test"]["moved"], serde_json::json!([]), "{v}");
    assert_eq!(
        choice["candidates"].as_array().unwrap().len(),
        1,
        "{choice}"
    );
    assert_eq!(choice["candidates"][0]["biased"], false);
    assert!(choice["why"].as_str().unwrap().starts_with("the simplest"));
    assert_eq!(v["model"], "full-slab");

    let wedge = tmp.path().join("w");
    synth(&wedge, &["--mask", "wedge"]);
    let v = auto(&wedge, &tmp.path().join("r3"));
    let first = &v["model_choice"]["candidates"][0];
    assert_eq!(first["model"], "full-slab", "{first}");
    assert_eq!(first["biased"], true, "{first}");
    assert!(
        !first["recrossing_moved"].as_array().unwrap().is_empty(),
        "{first}"
    );

    // On the Monte Carlo slab (a mask photons re-cross, which no candidate is built from):
    // daemon/tests/monte_carlo.rs, `the_automatic_model_holds_on_a_masked_monte_carlo_slab`.
    // Elsewhere `auto` means nothing and is refused by name.
    let o = allphotons(&[
        "synth",
        "scatter",
        "--out",
        tmp.path().join("s").to_str().unwrap(),
        "--model",
        "auto",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--model auto chooses among fitted models"),
        "{}",
        stderr(&o)
    );
}
