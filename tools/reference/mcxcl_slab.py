#!/usr/bin/env python3
"""MCX-CL peer for `allphotons bench mc --reference-python PY`: the issue-4 slab in MCX-CL.

The slab of `bench mc`: 16 mm thick, mu_a = 0, mu_s = 1/mm, g = 0 (isotropic), n = 1.4 inside
and 1 outside, a plane-wave source over 80 mm x 80 mm (the same lateral extent as the
allphotons run's uniform source). Prints one JSON line: photons, wall-clock seconds of the
simulation as MCX reports it, photons/s, and the device.

Needs `pip install pmcxcl` and an OpenCL CPU device (Debian: `apt install pocl-opencl-icd`).
pmcxcl builds its kernel only when the system libstdc++ is loaded with RTLD_GLOBAL before the
import, which this script does.
"""
import argparse
import ctypes
import json
import os
import sys
import time

ctypes.CDLL("libstdc++.so.6", mode=ctypes.RTLD_GLOBAL)

# MCX prints notes, progress and its device table on stdout: everything goes to stderr until
# the result, so stdout holds only the JSON line.
STDOUT = os.dup(1)
os.dup2(2, 1)

import numpy as np  # noqa: E402
import pmcxcl  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--photons", type=float, default=1e6)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    lateral, thick = 80, 16
    vol = np.ones((lateral, lateral, thick), dtype="uint8")
    cfg = {
        "nphoton": int(a.photons),
        "vol": vol,
        "unitinmm": 1.0,
        # Medium 0 is the outside (n = 1), medium 1 the slab.
        "prop": [[0, 0, 1, 1], [0.0, 1.0, 0.0, 1.4]],
        "tstart": 0,
        "tend": 5e-9,
        "tstep": 5e-9,
        "srctype": "planar",
        "srcpos": [0, 0, 0],
        "srcdir": [0, 0, 1],
        "srcparam1": [lateral, 0, 0, 0],
        "srcparam2": [0, lateral, 0, 0],
        "issrcfrom0": 1,
        "isreflect": 1,
        "seed": a.seed,
        "autopilot": 1,
    }
    t0 = time.perf_counter()
    res = pmcxcl.run(cfg)
    wall = time.perf_counter() - t0
    dev = pmcxcl.gpuinfo()
    sys.stdout.flush()
    os.dup2(STDOUT, 1)
    stat = res.get("stat", {}) if isinstance(res, dict) else {}
    runtime_s = float(stat.get("runtime", wall * 1e3)) / 1e3
    print(json.dumps({
        "photons": int(a.photons),
        "runtime_s": runtime_s,
        "wall_s": wall,
        "photons_per_s": a.photons / runtime_s if runtime_s > 0 else None,
        "device": dev[0]["name"] if dev else None,
    }))


if __name__ == "__main__":
    main()
