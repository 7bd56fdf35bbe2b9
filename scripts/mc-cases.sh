#!/usr/bin/env bash
# Regenerates sim-devices/data/cases/: the masked-slab Monte Carlo matrix that the
# reconstruction's bounds are measured on (3 masks x 2 thicknesses x 2 boundaries), made by the
# project's own slab Monte Carlo (`allphotons simulate mc`), which shares nothing with the fitted
# diffusion models. Each case is a measurement folder (histogram.npy with 1e7 expected counts at
# mu_a = 0.01/mm, 64 bins of 50 ps, 150 ps IRF; scene.toml with the replay's dispersion;
# mask.npy; mc.json); the replay files (several MB each) are not kept. Survey of the models on
# them: docs/bench/masked-slabs.md.
#
#   scripts/mc-cases.sh            all twelve cases (~10 min on 2 cores)
#   scripts/mc-cases.sh a-16-air   one case by name
#
# Geometry: mu_s = 1/mm, g = 0 (mu_s' = 1/mm), n = 1.4, slab 16 or 20 mm with the mask at half
# depth, n_outside 1.0 (air: Fresnel faces) or 1.4 (matched), plane wave over 64 x 64 mm,
# 32 x 32 pixels of 1.5 mm, mask opaque beyond the field; 3e7 photons launched, one seed a case.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${ALLPHOTONS_BIN:-target/release/allphotons}
[ -x "$bin" ] || cargo build --release -p allphotons-daemon
out=sim-devices/data/cases
mkdir -p "$out"
seed=10
for mask in a wedge slits; do
  for slab in 16 20; do
    for boundary in air matched; do
      seed=$((seed + 1))
      name="$mask-$slab-$boundary"
      if [ $# -gt 0 ] && [ "$1" != "$name" ]; then continue; fi
      nout=1.0
      [ "$boundary" = matched ] && nout=1.4
      depth=$((slab / 2))
      dir="$out/$name"
      rm -rf "$dir"
      "$bin" simulate mc --slab-mm "$slab" --mu-a 0.01 --mu-s 1 --g 0 --n 1.4 \
        --n-outside "$nout" --source plane --field-mm 32 --mask "$mask" \
        --mask-depth-mm "$depth" --photons 30000000 --seed "$seed" --white \
        --out "$dir" --json --quiet > "$out/$name.json.tmp"
      [ -f "$dir/mc.json" ] || mv "$out/$name.json.tmp" "$dir/mc.json"
      rm -f "$out/$name.json.tmp" "$dir/photons.replay"
      # The counts are integers below 65535: stored as little-endian uint16 (exact; recon reads
      # any unsigned integer .npy), a quarter of the float64 file. Needs Python with NumPy;
      # without it the float64 file stays, which reads the same.
      python3 -c "import numpy as n, sys; p = sys.argv[1]; h = n.load(p); \
assert (h == h.round()).all() and 0 <= h.min() and h.max() < 65535; n.save(p, h.astype('<u2'))" \
        "$dir/histogram.npy" 2>/dev/null || true
      echo "$name: $(du -sh "$dir" | cut -f1)"
    done
  done
done
