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

/// The reconstruction issue's misleading case: a mask present and the full slab forced. The
/// full slab fits these counts to within their noise with mu_a 1-3x too high (the light that
/// re-crosses the mask reads as absorption), so the misfit test alone passes them; the
/// re-crossing test must name mu_a. On the clear slab the same test stays silent.
#[test]
fn a_mask_forced_through_the_full_slab_is_flagged_in_mu_a() {
    let tmp = tempfile::tempdir().unwrap();
    for case in ["cases/a-16-matched", "cases/slits-20-matched"] {
        let v = recon(
            &data(case),
            &tmp.path().join(case.replace('/', "-")),
            &["--model", "full-slab"],
        );
        let mu_a = v["mu_a_per_mm"].as_f64().unwrap();
        println!(
            "{case}, full slab forced: mu_a {mu_a:.4} (truth 0.01), re-crossing test {}",
            v["recrossing_test"]
        );
        // the case misleads: the number is wrong beyond the 25 % ...
        assert!(mu_a > 1.25 * 0.01, "{case}: mu_a {mu_a} is not wrong here");
        // ... and it is said so, naming the parameter
        let moved = v["recrossing_test"]["moved"].as_array().unwrap();
        assert!(moved.iter().any(|p| p == "mu_a"), "{case}: {moved:?}");
        let reasons = v["low_confidence_reasons"].as_array().unwrap();
        assert!(
            reasons.iter().any(|r| {
                let r = r.as_str().unwrap();
                r.starts_with("model bias in") && r.split(':').next().unwrap().contains("mu_a")
            }),
            "{case}: {reasons:?}"
        );
        assert_eq!(v["low_confidence"], true);
    }
    let clear = recon(
        &data("slab2x8-clear"),
        &tmp.path().join("clear"),
        &["--model", "full-slab"],
    );
    assert_eq!(
        clear["recrossing_test"]["moved"],
        serde_json::json!([]),
        "clear slab: {}",
        clear["recrossing_test"]
    );
}

/// The reconstruction issue's masked-slab bound on the shipped Monte Carlo slab ("A" mask at
/// 8 mm in 16 mm, n = 1.4 in air, opaque beyond the field; made by the project's own walker,
/// which shares nothing with the diffusion models): `--model auto` fits from the simplest
/// candidate up, stops at the first whose misfit passes, says so, and that candidate (the
/// exactly solved black sheet, zero-padded) holds mu_s' within 8 % and mu_a within 25 % of the
/// truth, with no model test flagging it, and a target at least as sharp as the full slab's.
/// Measured: mu_s' +0.5 %, mu_a -18 %.
#[test]
fn the_automatic_model_holds_on_a_masked_monte_carlo_slab() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = data("slab2x8-a");
    let v = recon(&folder, &tmp.path().join("auto"), &["--model", "auto"]);
    let choice = &v["model_choice"];
    let tried = choice["candidates"].as_array().unwrap();
    assert!(!tried.is_empty() && tried.len() <= 5, "{choice}");
    for c in tried {
        assert!(c["statistic"].as_f64().unwrap().is_finite(), "{c}");
    }
    // stopped at the first that passed: the last one tried, and the one kept
    let last = tried.last().unwrap();
    assert_eq!(last["biased"], false, "{choice}");
    assert!(
        tried[..tried.len() - 1].iter().all(|c| c["biased"] == true),
        "{choice}"
    );
    assert_eq!(
        choice["kept"],
        format!(
            "{}/{}",
            last["model"].as_str().unwrap(),
            last["background"].as_str().unwrap()
        )
    );
    assert_eq!(v["model"], "perforated-sheet", "{choice}");
    assert_eq!(v["lateral"], "zero-padded", "{choice}");
    let (musp, mua) = (
        v["mu_s_prime_per_mm"].as_f64().unwrap(),
        v["mu_a_per_mm"].as_f64().unwrap(),
    );
    let full = recon(&folder, &tmp.path().join("full"), &["--model", "full-slab"]);
    let truth = read_f64_npy(&folder.join("mask.npy"));
    let target = |dir: &str| read_f64_npy(&tmp.path().join(dir).join("target.npy"));
    let (i_auto, i_full) = (iou(&target("auto"), &truth), iou(&target("full"), &truth));
    println!(
        "slab2x8-a, --model auto: kept {}, mu_s' {musp:.4}, mu_a {mua:.5} (truth 1, 0.01), IoU \
         {i_auto:.3} (full slab {i_full:.3}, its mu_a {:.5}), reasons {}",
        choice["kept"], full["mu_a_per_mm"], v["low_confidence_reasons"]
    );
    assert!((musp - 1.0).abs() < 0.08, "mu_s' {musp}");
    assert!((mua - 0.01).abs() < 0.25 * 0.01, "mu_a {mua}");
    // no test of the model flags it (the schedule may still say it had not quite settled)
    let reasons = v["low_confidence_reasons"].as_array().unwrap();
    assert!(
        reasons
            .iter()
            .all(|r| !r.as_str().unwrap().starts_with("model ")),
        "{reasons:?}"
    );
    assert!(
        i_auto >= i_full,
        "IoU {i_auto} against the full slab's {i_full}"
    );
}

/// A mask known beforehand (`recon --known-mask`, a phantom built to a design) is held in place
/// of the target, so what is left between the fitted medium and the truth is the model's own
/// error, not the reconstructed mask's. On the index-matched "A" slab the full slab, given the
/// very mask the Monte Carlo used, still puts mu_a at more than twice the truth (the light that
/// re-crosses the mask read as absorption: physics the model lacks), and its re-crossing test
/// names mu_a. The mask file is listed among the inputs with its checksum; a mask of another
/// shape, or with a value that is not a fraction clear, is refused naming the file, before
/// anything is written.
#[test]
fn a_known_mask_is_held_and_leaves_the_model_its_own_error() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = data("cases/a-16-matched");
    let known = tmp.path().join("design.npy");
    std::fs::copy(folder.join("mask.npy"), &known).unwrap();
    let out = tmp.path().join("full");
    let v = recon(
        &folder,
        &out,
        &[
            "--model",
            "full-slab",
            "--known-mask",
            known.to_str().unwrap(),
        ],
    );
    let mask = read_f64_npy(&known);
    assert_eq!(read_f64_npy(&out.join("target.npy")), mask);
    assert_eq!(v["known_mask"], known.to_str().unwrap());
    let inputs = v["provenance"]["inputs"].as_array().unwrap();
    let sha = |path: &Path| {
        inputs
            .iter()
            .find(|i| i["path"] == path.to_str().unwrap())
            .map(|i| i["sha256"].clone())
    };
    assert!(sha(&known).is_some(), "{inputs:?}");
    assert_eq!(sha(&known), sha(&folder.join("mask.npy")), "{inputs:?}");
    let mu_a = v["mu_a_per_mm"].as_f64().unwrap();
    println!(
        "a-16-matched, full slab with the mask known: mu_s' {:.4}, mu_a {mu_a:.4} (truth 1, \
         0.01), re-crossing test {}",
        v["mu_s_prime_per_mm"], v["recrossing_test"]
    );
    assert!(
        mu_a > 2.0 * 0.01,
        "mu_a {mu_a}: the full slab's error is not there"
    );
    let moved = v["recrossing_test"]["moved"].as_array().unwrap();
    assert!(moved.iter().any(|p| p == "mu_a"), "{moved:?}");

    let refused = |mask: Array2<f64>, name: &str| {
        let path = tmp.path().join(name);
        ndarray_npy::write_npy(&path, &mask).unwrap();
        let out = tmp.path().join(format!("{name}-out"));
        let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
            .args([
                "recon",
                folder.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .args(["--known-mask", path.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(!out.join("result.json").exists());
        let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(stderr.contains(path.to_str().unwrap()), "{stderr}");
        stderr
    };
    let short = refused(Array2::ones((31, 32)), "short.npy");
    assert!(
        short.contains("the known mask is 31 x 32, the measurement has 32 x 32 pixels"),
        "{short}"
    );
    let mut bright = Array2::ones((32, 32));
    bright[[3, 4]] = 1.5;
    let bright = refused(bright, "bright.npy");
    assert!(bright.contains("[0, 1]"), "{bright}");
}
