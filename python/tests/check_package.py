"""The installed `allphotons` wheel against the `allphotons` binary (driven by
daemon/tests/python_package.rs, which installs the wheel into a fresh virtual environment and
runs this with its interpreter):

  reconstruct  the package's reconstruct on histogram.npy + scene.toml equals `allphotons recon`'s
               result.json (mu_s', mu_a, their sigmas) and target.npy to 1e-12, the scene given
               as a path and as text; a histogram with a NaN is refused naming the bin
  localize     the package's localize on image.npy equals `allphotons localize`'s tags to 1e-12
  load_run     a run of `acquire --sim` loads with the histogram of `runs export` bin for bin
               and the manifest's photons (and no detections); a run of `acquire --sim
               --photon-mode` loads with its detections as NumPy arrays, as many (and as many
               records, and in-window photons) as `runs export --format photon-hdf5` writes,
               frames in order, those inside the time window rebuilding the histogram bin for bin
  load_scan    a 6-point `scan --sim` loads with both points, their images and the report
  client       against `serve --sim`: an acquisition started, live snapshots of that run with
               growing photons, abort: the run aborted, the laser off in the status
               (`laser_emitting` and `laser.emitting`)

Usage: python check_package.py --bin target/debug/allphotons --work DIR
Prints `ok <name> ...` per check; any failure raises (non-zero exit).
"""

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import allphotons

TOL = 1e-12


def run(bin_, *args):
    out = subprocess.run([bin_, *map(str, args)], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"`allphotons {' '.join(map(str, args))}` failed:\n{out.stderr}")
    return out.stdout


def close(a, b, what):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, f"{what}: shapes {a.shape} and {b.shape}"
    diff = float(np.max(np.abs(a - b))) if a.size else 0.0
    assert diff <= TOL, f"{what}: the package and the CLI differ by {diff:.3e} (bound {TOL})"
    return diff


def check_reconstruct(bin_, work):
    meas, out = work / "meas", work / "recon"
    run(bin_, "synth", "scatter", "--out", meas, "--pixels", "16", "--bins", "40", "--photons", "1e6")
    run(bin_, "recon", meas, "--out", out)
    cli = json.loads((out / "result.json").read_text())
    target_cli = np.load(out / "target.npy")
    hist = np.load(meas / "histogram.npy")
    worst = 0.0
    for scene in (meas / "scene.toml", (meas / "scene.toml").read_text()):
        py = allphotons.reconstruct(hist, scene)
        for key in ("mu_s_prime_per_mm", "mu_a_per_mm", "mu_s_prime_sigma_per_mm", "mu_a_sigma_per_mm", "misfit"):
            worst = max(worst, close(py[key], cli[key], key))
        worst = max(worst, close(py["target"], target_cli, "target"))
        assert isinstance(py["target"], np.ndarray) and py["target"].dtype == np.float64
        # The same document, field for field, less what differs by nature (time, inputs, files).
        missing = set(cli) - set(py)
        assert not missing, f"result.json fields the package lacks: {sorted(missing)}"
        assert py["low_confidence_reasons"] == cli["low_confidence_reasons"]
        assert py["model"] == cli["model"] == "full-slab" and py["kernel"] == cli["kernel"]
        assert py["files"] == []
        sha = [i["sha256"] for i in py["provenance"]["inputs"]]
        assert len(sha) >= 1 and all(len(s) == 64 for s in sha), py["provenance"]
    print(f"ok reconstruct: mu_s' {py['mu_s_prime_per_mm']:.6f}/mm, mu_a {py['mu_a_per_mm']:.6f}/mm, "
          f"target {py['target'].shape}, largest difference from `allphotons recon` {worst:.1e} "
          f"(bound {TOL}), scene as path and as text")
    bad = hist.copy()
    bad[3, 4, 17] = math.nan
    try:
        allphotons.reconstruct(bad, meas / "scene.toml")
    except allphotons.Error as e:
        assert "row 3, column 4, bin 17" in str(e), str(e)
        print(f"ok reconstruct refuses a NaN: {e}")
    else:
        raise AssertionError("a histogram with a NaN was reconstructed")
    try:
        allphotons.reconstruct(hist, "[sensor]\nbin_ps = -1\n")
    except allphotons.Error as e:
        assert "<scene text>" in str(e), str(e)
        print("ok reconstruct refuses a bad scene text, naming it")
    else:
        raise AssertionError("a bad scene was accepted")


def check_localize(bin_, work):
    tags, out = work / "tags", work / "loc"
    run(bin_, "synth", "tags", "--out", tags, "--tags", "1", "--photons", "1e6", "--seed", "3")
    run(bin_, "localize", tags, "--out", out)
    cli = json.loads((out / "result.json").read_text())
    py = allphotons.localize(np.load(tags / "image.npy"), tags / "scene.toml")
    assert py["k"] == cli["k"], (py["k"], cli["k"])
    worst = 0.0
    for a, b in zip(py["tags"], cli["tags"]):
        worst = max(worst, close(a["position_m"], b["position_m"], "tag position"))
        worst = max(worst, close(a["uncertainty_m"], b["uncertainty_m"], "tag uncertainty"))
        worst = max(worst, close(a["intensity"], b["intensity"], "tag intensity"))
    assert py["model_image"].shape == np.load(tags / "image.npy").shape
    print(f"ok localize: K = {py['k']}, tag at {py['tags'][0]['position_m']}, largest difference "
          f"from `allphotons localize` {worst:.1e}")


def check_load_run(bin_, work):
    store = work / "runs"
    v = json.loads(run(bin_, "acquire", "--sim", "--seconds", "5", "--photons", "20000", "--wavelength-nm", "628",
                       "--power", "100", "--store", store, "--no-live", "--json"))
    run_id = v["run_id"]
    run(bin_, "runs", "--store", store, "export", run_id, "--out", work / "export")
    exported = np.load(work / "export" / "histogram.npy")
    for r in (allphotons.load_run(run_id, store=store), allphotons.load_run(store / run_id)):
        assert r["run_id"] == run_id
        assert r["histogram"].shape == exported.shape
        assert np.array_equal(r["histogram"], exported), "load_run and runs export differ"
        assert r["photons"] == r["manifest"]["counters"]["photons"] == int(exported.sum())
    assert r["detections"] is None, "a run without photon mode has no detections"
    print(f"ok load_run: {run_id}, {r['photons']} photons, histogram {r['histogram'].shape} equal to "
          f"`runs export` bin for bin")


def check_load_run_detections(bin_, work):
    store = work / "runs"
    v = json.loads(run(bin_, "acquire", "--sim", "--seconds", "0.3", "--photon-mode", "--wavelength-nm", "628",
                       "--power", "100", "--store", store, "--no-live", "--json"))
    run_id = v["run_id"]
    e = json.loads(run(bin_, "runs", "--store", store, "--json", "export", run_id, "--format", "photon-hdf5",
                       "--out", work / "photons.h5"))
    r = allphotons.load_run(run_id, store=store)
    d = r["detections"]
    assert d is not None, "a photon-mode run has detections"
    n = d["count"]
    assert n > 0 and n == e["photons"], f"{n} detections, the export {e['photons']}"
    assert d["records"] == e["photon_records"] and d["in_window"] == e["histogram_photons"]
    assert r["manifest"]["counters"]["detections"] == n
    for key, dtype in (("pixel", np.uint16), ("code", np.uint16), ("frame", np.uint64), ("flags", np.uint16)):
        assert d[key].dtype == dtype and d[key].shape == (n,), f"{key}: {d[key].dtype} {d[key].shape}"
    assert (d["rows"], d["cols"]) == (32, 32) and d["pixel"].max() < 32 * 32
    assert np.all(np.diff(d["frame"].astype(np.int64)) >= 0), "frames in order"
    # The detections inside the run's time window rebuild its histogram bin for bin.
    window = r["manifest"]["parameters"]["time_window"]
    b = window["zero_code"] - d["code"].astype(np.int64)
    inside = (b >= 0) & (b < window["bins"])
    rebuilt = np.zeros(r["histogram"].shape)
    np.add.at(rebuilt, (d["pixel"][inside] // d["cols"], d["pixel"][inside] % d["cols"], b[inside]), 1)
    assert np.array_equal(rebuilt, r["histogram"]), "the detections in the window are not the histogram"
    assert int(inside.sum()) == d["in_window"] == r["photons"]
    print(f"ok load_run detections: {run_id}, {n} detections in {d['records']} records as the Photon-HDF5 "
          f"export counts them, {int(inside.sum())} in the window rebuilding the histogram bin for bin")


def check_load_scan(bin_, work):
    scan = work / "scan"
    run(bin_, "scan", "--sim", "--x-mm", "10,40,3", "--z-mm", "10,20,2", "--dwell-s", "0.05", "--settle-s",
        "0.02", "--out", scan, "--json")
    s = allphotons.load_scan(scan)
    assert len(s["points"]) == 6, s["points"]
    for p in s["points"]:
        assert p["image"].ndim == 2 and p["image"].sum() > 0
        expect = np.load(scan / "points" / f"{p['point']:04d}-{p['repeat']:02d}.npy")
        assert np.array_equal(p["image"], expect)
    assert s["report"] is not None and "rms_error_m" in s["report"], s["report"]
    print(f"ok load_scan: {len(s['points'])} points with images, report rms_error_m {s['report']['rms_error_m']}")


def check_client(bin_, work):
    daemon = subprocess.Popen([bin_, "serve", "--sim", "--listen", "127.0.0.1:0", "--store", str(work / "serve-runs")],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = daemon.stdout.readline().strip()
        assert line.startswith("listening on "), line
        c = allphotons.Client(line.split(" ")[-1])
        assert c.status()["laser_emitting"] is False
        started = c.acquire(duration_s=30, wavelength_nm=628, power_percent=40)
        run_id = started["run_id"]
        photons = []
        t0 = time.monotonic()
        for snap in c.snapshots(run_id=run_id, timeout=60):
            assert isinstance(snap["target"], np.ndarray) and snap["target"].ndim == 2
            photons.append(snap["photons"])
            if len(photons) >= 3:
                break
        assert len(photons) >= 3, f"only {len(photons)} snapshots of {run_id} in {time.monotonic() - t0:.1f} s"
        assert all(b > a for a, b in zip(photons, photons[1:])), f"photons did not grow: {photons}"
        assert c.status()["acquiring"] is True
        ended = c.abort()
        status = c.status()
        assert status["acquiring"] is False, status
        assert status["laser_emitting"] is False and status["laser"]["emitting"] is False, status["laser"]
        acq = status["acquisition"]
        assert acq["run_id"] == run_id and acq["state"] == "aborted", acq
        assert acq["laser_emitting_after"] is False, acq
        try:
            c.abort()
        except allphotons.ApiError as e:
            assert e.status == 409, e
        else:
            raise AssertionError("a second abort was accepted")
        print(f"ok client: {run_id} snapshots with photons {photons}, aborted ({ended.get('state')}), "
              f"laser_emitting {status['laser_emitting']}, laser.emitting {status['laser']['emitting']}")
    finally:
        daemon.terminate()
        daemon.wait(timeout=20)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--work", required=True, type=Path)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    print(f"allphotons {allphotons.__version__} from {allphotons.__file__}")
    check_reconstruct(a.bin, a.work)
    check_localize(a.bin, a.work)
    check_load_run(a.bin, a.work)
    check_load_run_detections(a.bin, a.work)
    check_load_scan(a.bin, a.work)
    check_client(a.bin, a.work)
    print("ok all")


if __name__ == "__main__":
    sys.exit(main())
