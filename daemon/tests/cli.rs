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
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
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
    let musp = v["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!((musp - 1.0).abs() < 0.05, "mu_s' {musp}");
    for f in [
        "result.json",
        "target.npy",
        "target.png",
        "comparison.png",
        "curve.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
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
    // non-uniform illumination is refused, not silently treated as uniform
    let meas = tmp.path().join("illum");
    synth(&meas, &[]);
    replace_in(
        &meas.join("scene.toml"),
        "kind = \"uniform\"",
        "kind = \"gaussian\"\nsigma_mm = 5.0",
    );
    let o = run(&meas);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("uniform plane wave"), "{}", stderr(&o));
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
