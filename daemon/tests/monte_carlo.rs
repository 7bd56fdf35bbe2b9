//! Reconstruction of Monte Carlo data (not drawn from either forward model): the shipped
//! replay-derived folders in `sim-devices/data/` (issue 2, "tests on Monte Carlo data").
//!
//! Evidence for the model choice (docs/design.md 4.1): on the mostly opaque "A" mask the thesis's
//! two-half-slab model fits best; on the clear slab only the full-slab model is right.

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

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../sim-devices/data")
        .join(name)
}

fn recon(folder: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "recon",
        folder.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(&args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn a_mask_through_a_monte_carlo_slab() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = data("slab2x8-a");
    let v = recon(
        &folder,
        tmp.path(),
        &["--model", "thesis", "--lateral", "padded"],
    );
    let musp = v["mu_s_prime_per_mm"].as_f64().unwrap();
    let truth = read_f64_npy(&folder.join("mask.npy"));
    let target = read_f64_npy(&tmp.path().join("target.npy"));
    let tavg = read_f64_npy(&tmp.path().join("time_averaged.npy"));
    let early = read_f64_npy(&tmp.path().join("early.npy"));
    let (i, it, ie) = (
        iou(&target, &truth),
        iou(&tavg, &truth),
        iou(&early, &truth),
    );
    println!(
        "Monte Carlo 2 x 8 mm, A mask: mu_s' {musp:.4} (truth 1.0), mu_a {:.5} (truth 0.01), IoU {i:.3} vs time-averaged {it:.3}, early {ie:.3}",
        v["mu_a_per_mm"].as_f64().unwrap()
    );
    // issue 2: mu_s' within 10 % on Monte Carlo data with the better model
    assert!((musp - 1.0).abs() < 0.10, "mu_s' {musp}");
    assert!(i > it && i > ie, "IoU {i} vs baselines {it}, {ie}");
    assert!(i >= 0.8, "IoU {i}");
}

#[test]
fn clear_monte_carlo_slab_needs_the_full_slab_model() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = data("slab2x8-clear");
    let full = recon(&folder, &tmp.path().join("full"), &["--model", "full-slab"]);
    let thesis = recon(&folder, &tmp.path().join("thesis"), &["--model", "thesis"]);
    let (mf, mt) = (
        full["mu_s_prime_per_mm"].as_f64().unwrap(),
        thesis["mu_s_prime_per_mm"].as_f64().unwrap(),
    );
    println!(
        "Monte Carlo clear slab: mu_s' full-slab model {mf:.4}, thesis model {mt:.4} (truth 1.0)"
    );
    assert!((mf - 1.0).abs() < 0.03, "full-slab mu_s' {mf}");
    // docs/design.md 4.1: the two-half-slab model does not reduce to the full slab
    assert!(
        (mt - 1.0).abs() > 0.10,
        "thesis mu_s' {mt} unexpectedly right"
    );
}
