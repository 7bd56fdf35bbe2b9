#!/usr/bin/env python3
"""Checks allphotons' HDF5 exports with the reference HDF5 library (h5py, libhdf5) and with
phconvert's Photon-HDF5 validator.

    python scripts/check_hdf5.py --npy FOLDER --nexus FILE.nxs [--result FILE.nxs]
                                 [--photon-hdf5 FILE.h5]

--npy is the measurement folder `runs export ID` wrote (histogram.npy), --nexus the file
`runs export ID --format nexus` wrote from the same run, --result what `recon --format nexus`
wrote from that folder, --photon-hdf5 the file `runs export ID --format photon-hdf5` wrote.

NeXus: every group has NX_class; /entry/data is NXdata with @signal "counts" and @axes
[y, x, t]; counts equal histogram.npy bin for bin (float64, exactly); y and x in metres and t in
seconds (@units) with the pixel pitch and bin width of the folder's scene.toml; the rig
(NXinstrument, NXdetector, NXsource), the sample (NXsample) and the per-record series (NXlog,
its photons adding up to the histogram's total); the result's mu_s' and mu_a in 1/m.

Photon-HDF5: phconvert.hdf5.assert_valid_photon_hdf5 (descriptions, mandatory fields, types,
detector counts; the root format fields required); then the photons whose TDC code falls in
the run's histogram window (/user/allphotons zero_code, bins; code = tcspc_num_bins - 1 -
nanotime) are exactly the histogram's total, and every pixel's count in /setup/detectors
matches the photons it detected.

Prints `ok ...` per check and exits non-zero naming the first problem.
"""
import argparse
import math
import os
import sys
import tomllib
import warnings

# phconvert's package imports its PicoQuant reader, whose numba functions compile at import
# (8 s here); the validator never calls them, so they run uncompiled.
os.environ.setdefault("NUMBA_DISABLE_JIT", "1")

import h5py
import numpy as np


def text(v):
    return v.decode() if isinstance(v, (bytes, np.bytes_)) else str(v)


def check_nexus(path, npy_folder):
    hist = np.load(os.path.join(npy_folder, "histogram.npy"))
    with open(os.path.join(npy_folder, "scene.toml"), "rb") as f:
        scene = tomllib.load(f)
    with h5py.File(path, "r") as f:
        groups = []
        f.visititems(lambda n, o: groups.append(n) if isinstance(o, h5py.Group) else None)
        for g in groups:
            assert "NX_class" in f[g].attrs, f"{path}: group /{g} has no NX_class"
        assert text(f.attrs["default"]) == "entry", f"{path}: root @default"
        entry = f["entry"]
        assert text(entry.attrs["NX_class"]) == "NXentry"
        data = entry["data"]
        assert text(data.attrs["NX_class"]) == "NXdata"
        assert text(data.attrs["signal"]) == "counts"
        axes = [text(a) for a in data.attrs["axes"]]
        assert axes == ["y", "x", "t"], f"{path}: @axes {axes}"
        counts = data["counts"]
        assert counts.dtype == np.float64, f"{path}: counts dtype {counts.dtype}"
        assert counts.shape == hist.shape, f"{path}: counts {counts.shape}, npy {hist.shape}"
        c = counts[()]
        diff = np.argwhere(c != hist)
        assert diff.size == 0, f"{path}: counts differ from histogram.npy first at {diff[0]}"
        pitch = scene["sensor"]["pixel_pitch_mm"] * 1e-3
        bin_s = scene["sensor"]["bin_width_ps"] * 1e-12
        for name, unit, n in [("y", "m", hist.shape[0]), ("x", "m", hist.shape[1]),
                              ("t", "s", hist.shape[2])]:
            axis = data[name]
            assert text(axis.attrs["units"]) == unit, f"{path}: {name} @units"
            assert axis.shape == (n,), f"{path}: axis {name} has {axis.shape}"
        x = data["x"][()]
        assert math.isclose(x[1] - x[0], pitch, rel_tol=1e-12), f"{path}: x step {x[1] - x[0]}"
        t = data["t"][()]
        assert math.isclose(t[1] - t[0], bin_s, rel_tol=1e-9), f"{path}: t step {t[1] - t[0]}"
        for g, cls in [("instrument", "NXinstrument"), ("instrument/detector", "NXdetector"),
                       ("instrument/source", "NXsource"), ("sample", "NXsample"),
                       ("provenance", "NXnote")]:
            assert text(entry[g].attrs["NX_class"]) == cls, f"{path}: /entry/{g}"
        assert text(entry["sample/thickness"].attrs["units"]) == "m"
        if "increments" in entry:
            inc = entry["increments"]
            assert text(inc.attrs["NX_class"]) == "NXlog"
            total = int(inc["value"][()].sum())
            assert total == int(hist.sum()), f"{path}: increments {total}, histogram {hist.sum()}"
            assert text(inc["time"].attrs["units"]) == "s"
        if "result" in entry:
            r = entry["result"]
            assert text(r.attrs["NX_class"]) == "NXprocess"
            for name in ["mu_s_prime", "mu_a"]:
                assert text(r[name].attrs["units"]) == "1/m", f"{path}: {name} @units"
                assert math.isfinite(float(r[name][()])), f"{path}: {name}"
            assert r["target"].shape == hist.shape[:2]
    print(f"ok nexus {path}: counts {hist.shape} equal histogram.npy bin for bin, "
          f"{len(groups)} groups with NX_class")


def check_photon_hdf5(path, npy_folder):
    import phconvert
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        phconvert.hdf5.assert_valid_photon_hdf5(path, require_rootformat=True)
    notes = sorted({str(w.message).strip() for w in caught if "Photon-HDF5" in str(w.message)})
    hist = np.load(os.path.join(npy_folder, "histogram.npy"))
    with h5py.File(path, "r") as f:
        ts = f["photon_data/timestamps"][()]
        nt = f["photon_data/nanotimes"][()]
        det = f["photon_data/detectors"][()]
        assert len(ts) == len(nt) == len(det) > 0, f"{path}: photon arrays"
        assert np.all(np.diff(ts) >= 0), f"{path}: timestamps not in order"
        nbins = int(f["photon_data/nanotimes_specs/tcspc_num_bins"][()])
        zero = int(f["user/allphotons/zero_code"][()])
        bins = int(f["user/allphotons/bins"][()])
        code = (nbins - 1) - nt.astype(np.int64)
        b = zero - code
        inside = int(np.count_nonzero((b >= 0) & (b < bins)))
        assert inside == int(hist.sum()), \
            f"{path}: {inside} photons in the window, the histogram holds {int(hist.sum())}"
        counts = f["setup/detectors/counts"][()]
        ids = f["setup/detectors/id"][()]
        want = np.bincount(det, minlength=len(ids))
        assert np.array_equal(counts, want[ids]), f"{path}: /setup/detectors/counts"
        # The same pixels and bins as the histogram: rebuild it from the photons.
        rows = int(f["user/allphotons/rows"][()])
        cols = int(f["user/allphotons/cols"][()])
        keep = (b >= 0) & (b < bins)
        rebuilt = np.zeros((rows, cols, bins))
        np.add.at(rebuilt, (det[keep] // cols, det[keep] % cols, b[keep]), 1)
        assert np.array_equal(rebuilt, hist), f"{path}: photons do not rebuild histogram.npy"
    print(f"ok photon-hdf5 {path}: phconvert's validator accepts it; {len(ts)} photons, "
          f"{inside} in the window rebuild histogram.npy bin for bin"
          + "".join(f"\n   validator note: {n}" for n in notes))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--npy", required=True)
    p.add_argument("--nexus")
    p.add_argument("--result")
    p.add_argument("--photon-hdf5")
    a = p.parse_args()
    for path in [a.nexus, a.result]:
        if path:
            check_nexus(path, a.npy)
    if a.photon_hdf5:
        check_photon_hdf5(a.photon_hdf5, a.npy)


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        sys.exit(f"check_hdf5: {e}")
