//! HDF5 exports end to end: a photon-mode `acquire --sim`, then `runs export` as npy, NeXus
//! and Photon-HDF5 (`recon --format nexus` is checked in `cli.rs`, on a recon it already runs).
//! The NeXus counts are read back in Rust with
//! `hdf5-rust` (a pure-Rust reader independent of the writer) and must equal histogram.npy bin
//! for bin; then `scripts/check_hdf5.py` reads both files with h5py (libhdf5) and runs
//! phconvert's Photon-HDF5 validator, where `.venv` (or `ALLPHOTONS_HDF5_PYTHON`) has h5py and
//! phconvert; otherwise a SKIPPED banner (`ALLPHOTONS_REQUIRE_HDF5_CHECK=1`, set by `.ci/run`
//! with its `.venv`, fails instead). Bad input: an unknown run, a Photon-HDF5 export of a
//! histogram-only run.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_allphotons");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn allphotons(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("binary runs")
}

fn json(o: &Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("stdout is JSON")
}

fn acquire(store: &str, photon_mode: bool) -> serde_json::Value {
    let mut args = vec![
        "acquire",
        "--sim",
        "--seconds",
        "5",
        "--photons",
        "20000",
        "--wavelength-nm",
        "628",
        "--power",
        "100",
        "--store",
        store,
        "--no-live",
        "--json",
    ];
    if photon_mode {
        args.push("--photon-mode");
    }
    let v = json(&allphotons(&args));
    assert_eq!(v["state"], "finished", "{v}");
    v
}

fn hdf5_python() -> Result<PathBuf, String> {
    let py = std::env::var_os("ALLPHOTONS_HDF5_PYTHON")
        .map_or_else(|| root().join(".venv/bin/python"), PathBuf::from);
    if !py.exists() {
        return Err(format!("no Python environment at {}", py.display()));
    }
    // As in check_hdf5.py: phconvert's package compiles numba functions at import (seconds)
    // that the validator does not use.
    let out = Command::new(&py)
        .env("NUMBA_DISABLE_JIT", "1")
        .args(["-c", "import h5py, phconvert"])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!("{} cannot import h5py and phconvert", py.display()));
    }
    Ok(py)
}

fn check_with_h5py_and_phconvert(args: &[&Path]) {
    let py = match hdf5_python() {
        Ok(py) => py,
        Err(why) => {
            if std::env::var_os("ALLPHOTONS_REQUIRE_HDF5_CHECK").is_some_and(|v| v == "1") {
                panic!("ALLPHOTONS_REQUIRE_HDF5_CHECK=1 but the h5py/phconvert check cannot run: {why}");
            }
            let bar = "=".repeat(78);
            let _ = writeln!(
                std::io::stderr(),
                "\n{bar}\nSKIPPED: the h5py and phconvert checks of the HDF5 exports did not run: \
                 {why}.\nMake the environment with scripts/apt-clients.sh --venv (h5py and \
                 phconvert from PyPI into .venv) or set ALLPHOTONS_HDF5_PYTHON.\n{bar}\n"
            );
            return;
        }
    };
    let [npy, nexus, photons] = args else {
        unreachable!("three paths")
    };
    let out = Command::new(py)
        .arg(root().join("scripts/check_hdf5.py"))
        .arg("--npy")
        .arg(npy)
        .arg("--nexus")
        .arg(nexus)
        .arg("--photon-hdf5")
        .arg(photons)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "h5py/phconvert check failed:\n{text}");
    assert!(text.contains("ok nexus"), "{text}");
    assert!(text.contains("ok photon-hdf5"), "{text}");
    let _ = writeln!(std::io::stderr(), "{text}");
}

#[test]
fn a_photon_mode_run_exports_as_nexus_and_photon_hdf5_that_h5py_and_phconvert_accept() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_s = store.to_str().unwrap();
    let v = acquire(store_s, true);
    let id = v["run_id"].as_str().unwrap().to_owned();
    let photons = v["photons"].as_u64().unwrap();
    let manifest = json(&allphotons(&[
        "runs", "--store", store_s, "show", &id, "--json",
    ]));
    let detections = manifest["counters"]["detections"].as_u64().unwrap();
    assert!(
        detections >= photons,
        "{detections} detections, {photons} photons"
    );

    let npy = tmp.path().join("npy");
    let nexus = tmp.path().join("run.nxs");
    let ph = tmp.path().join("run.photon.h5");
    let e = json(&allphotons(&[
        "runs",
        "--store",
        store_s,
        "export",
        &id,
        "--out",
        npy.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(
        (e["format"].as_str(), e["photons"].as_u64()),
        (Some("npy"), Some(photons))
    );
    let e = json(&allphotons(&[
        "runs",
        "--store",
        store_s,
        "export",
        &id,
        "--format",
        "nexus",
        "--out",
        nexus.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(
        (e["format"].as_str(), e["photons"].as_u64()),
        (Some("nexus"), Some(photons))
    );
    let e = json(&allphotons(&[
        "runs",
        "--store",
        store_s,
        "export",
        &id,
        "--format",
        "photon-hdf5",
        "--out",
        ph.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(e["photons"].as_u64(), Some(detections));
    assert_eq!(e["histogram_photons"].as_u64(), Some(photons));

    // Read back in Rust: the NeXus counts equal histogram.npy bin for bin.
    let m = allphotons_files::folder::load_measurement(&npy).unwrap();
    let h = hdf5_rust::Hdf5File::open(&nexus).unwrap();
    let (shape, bits) = h.read_f64("entry/data/counts").unwrap();
    assert_eq!(shape, vec![32, 32, 64]);
    let counts: Vec<f64> = bits.into_iter().map(f64::from_bits).collect();
    assert_eq!(counts, m.histogram.iter().copied().collect::<Vec<_>>());
    assert_eq!(m.histogram.sum(), photons as f64);
    let p = hdf5_rust::Hdf5File::open(&ph).unwrap();
    assert_eq!(
        p.read_i64("photon_data/timestamps").unwrap().1.len() as u64,
        detections
    );

    check_with_h5py_and_phconvert(&[&npy, &nexus, &ph]);
}

#[test]
fn exports_name_a_missing_run_and_refuse_photon_hdf5_of_a_histogram_only_run() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("runs");
    let store_s = store.to_str().unwrap();
    let out = tmp.path().join("x.h5");
    let out_s = out.to_str().unwrap();
    for format in ["nexus", "photon-hdf5"] {
        let o = allphotons(&[
            "runs",
            "--store",
            store_s,
            "export",
            "20200101-000000-000",
            "--format",
            format,
            "--out",
            out_s,
        ]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("no run 20200101-000000-000 in the run store"),
            "{format}: {err}"
        );
    }
    let v = acquire(store_s, false);
    let id = v["run_id"].as_str().unwrap();
    let o = allphotons(&[
        "runs",
        "--store",
        store_s,
        "export",
        id,
        "--format",
        "photon-hdf5",
        "--out",
        out_s,
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "run {id} kept no photons (it was not acquired in photon mode"
        )),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
}
