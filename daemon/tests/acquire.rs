//! `allphotons acquire --sim` end to end: a timed acquisition on the shipped Monte Carlo replay
//! data (sim-devices/data/slab2x8-a: mu_s' = 1.0/mm, "A" mask) through the engine and the run
//! store, exported with `runs export` and reconstructed with `recon --model thesis --lateral
//! padded` (the model issue 2 found right for this mostly opaque mask).

use std::path::{Path, PathBuf};
use std::process::Command;

use allphotons_recon::scatter::metrics::iou_half_max as iou;
use ndarray::Array2;
use ndarray_npy::read_npy;

/// A 2-D float64 `.npy` (mask, target, baseline frames), flattened row-major.
fn read_f64_npy(path: &Path) -> Vec<f64> {
    let a: Array2<f64> = read_npy(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    a.iter().copied().collect()
}

fn run(args: &[&str]) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn mask() -> Vec<f64> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../sim-devices/data/slab2x8-a/mask.npy");
    read_f64_npy(&path)
}

#[test]
fn a_simulated_acquisition_on_monte_carlo_data_reconstructs_mu_s_and_the_mask() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_s = store.to_str().unwrap();
    let v = run(&[
        "acquire",
        "--sim",
        "--seconds",
        "20",
        "--photons",
        "3e6",
        "--wavelength-nm",
        "628",
        "--power",
        "100",
        "--store",
        store_s,
        "--model",
        "thesis",
        "--lateral",
        "padded",
        "--json",
    ]);
    assert_eq!(v["state"], "finished", "{v}");
    assert_eq!(v["run_state"], "finished");
    assert_eq!(v["laser_emitting_after"], false);
    assert_eq!(v["dropped_frames"], 0);
    let photons = v["photons"].as_u64().unwrap();
    assert!(photons >= 3_000_000, "{photons}");
    let live = v["mu_s_prime_per_mm"].as_f64().unwrap();
    let id = v["run_id"].as_str().unwrap();
    assert!(Path::new(v["folder"].as_str().unwrap())
        .join("manifest.json")
        .is_file());
    let manifest = run(&["runs", "--store", store_s, "show", id, "--json"]);
    assert_eq!(manifest["counters"]["photons"].as_u64(), Some(photons));
    assert_eq!(manifest["state"], "finished");

    let meas = tmp.path().join("meas");
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args([
            "runs",
            "--store",
            store_s,
            "export",
            id,
            "--out",
            meas.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("recon");
    let r = run(&[
        "recon",
        meas.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model",
        "thesis",
        "--lateral",
        "padded",
        "--json",
    ]);
    let musp = r["mu_s_prime_per_mm"].as_f64().unwrap();
    let target = read_f64_npy(&out.join("target.npy"));
    let truth = mask();
    let i = iou(&target, &truth);
    let it = iou(&read_f64_npy(&out.join("time_averaged.npy")), &truth);
    println!(
        "acquire --sim: {photons} photons in {:.2} s ({} frames), live mu_s' {live:.4}; export recon mu_s' {musp:.4} (truth 1.0), mu_a {:.5} (truth 0.01), IoU {i:.3} vs time-averaged {it:.3}",
        v["elapsed_s"].as_f64().unwrap(),
        v["frames"],
        r["mu_a_per_mm"].as_f64().unwrap()
    );
    // issue 6: the run's export reconstructs to the simulation's mu_s' within 10 %
    assert!((musp - 1.0).abs() < 0.10, "mu_s' {musp}");
    assert!((live - 1.0).abs() < 0.15, "live mu_s' {live}");
    assert!(i >= 0.7 && i > it, "IoU {i} vs time-averaged {it}");
}

#[test]
fn acquire_without_sim_is_refused_with_a_message() {
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args([
            "acquire",
            "--seconds",
            "1",
            "--wavelength-nm",
            "628",
            "--power",
            "40",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--sim"));
}

#[test]
fn the_demo_acquires_with_live_reconstruction_and_reconstructs_the_exported_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let v = run(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--photons",
        "3e5",
        "--json",
    ]);
    assert_eq!(v["laser_emitting_after"], false);
    assert_eq!(v["dropped_frames"], 0);
    assert!(v["photons"].as_u64().unwrap() >= 300_000, "{v}");
    assert!(v["live"]["updates"].as_u64().unwrap() >= 1, "{v}");
    // 3e5 photons: mu_s' is bias-limited near +8 % with the thesis model (README), the mask's
    // IoU about 0.85 (docs/bench/photons.md).
    let musp = v["estimate"]["mu_s_prime_per_mm"].as_f64().unwrap();
    assert!((musp - 1.0).abs() < 0.15, "mu_s' {musp}");
    let iou = v["iou_half_max"].as_f64().unwrap();
    assert!(iou > 0.75, "IoU {iou}");
    // mu_a is shown beside its truth with both intervals.
    assert_eq!(v["truth"]["mu_a_per_mm"], 0.01);
    assert!(v["estimate"]["mu_a_per_mm"].as_f64().unwrap() > 0.0, "{v}");
    for key in ["mu_s_prime_sigma_per_mm", "mu_a_sigma_per_mm"] {
        assert!(
            v["estimate"][key].as_f64().is_some_and(|s| s > 0.0),
            "{key}: {v}"
        );
    }
    assert!(Path::new(v["png"].as_str().unwrap()).is_file());
    assert!(out.join("measurement/histogram.npy").is_file());
    let run = Path::new(v["run_folder"].as_str().unwrap());
    assert!(run.join("manifest.json").is_file());
}

#[test]
fn runs_report_writes_the_fit_and_convergence_figures_of_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_s = store.to_str().unwrap();
    let v = run(&[
        "acquire",
        "--sim",
        "--seconds",
        "5",
        "--photons",
        "3e5",
        "--wavelength-nm",
        "628",
        "--power",
        "100",
        "--store",
        store_s,
        "--json",
    ]);
    let id = v["run_id"].as_str().unwrap();
    let photons = v["photons"].as_f64().unwrap();
    let r = run(&["runs", "--store", store_s, "report", id, "--json"]);
    assert_eq!(r["run_id"], id);
    assert_eq!(r["photons"].as_f64(), Some(photons));
    let mu_s = r["mu_s_prime_per_mm"].as_f64().unwrap();
    let sigma = r["mu_s_prime_sigma_per_mm"].as_f64().unwrap();
    // The report's default full-slab model is known to read this masked slab (truth 1/mm)
    // 14-17 % high (README, "where it fails"); the run's counting noise adds its own 1-sigma.
    assert!(
        sigma > 0.0 && (1.14 - 4.0 * sigma..=1.17 + 4.0 * sigma).contains(&mu_s),
        "mu_s' {mu_s} +- {sigma}"
    );
    let dir = store.join(id).join("report");
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("result.json")).unwrap()).unwrap();
    assert_eq!(on_disk, r);
    for f in [
        "curve.png",
        "convergence.png",
        "comparison.png",
        "histogram.npy",
    ] {
        let bytes = std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(bytes.len() > 100, "{f}");
    }
    // Another folder, and a run that does not exist.
    let out = tmp.path().join("elsewhere");
    run(&[
        "runs",
        "--store",
        store_s,
        "report",
        id,
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.join("curve.png").is_file());
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(["runs", "--store", store_s, "report", "20000101-000000-000"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("20000101-000000-000"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
