#!/usr/bin/env bash
# The table of docs/bench/masked-slabs.md: `allphotons recon CASE --model auto` on every
# measurement folder of sim-devices/data/cases/ (made by scripts/mc-cases.sh), one markdown row
# a case: the model kept, the errors of mu_s' and mu_a against the truth in scene.toml, whether
# the result is flagged and by which test, the IoU of the target above half its maximum against
# the clear part of mask.npy, and the kept fit's time. Needs Python 3 with NumPy for the IoU
# (PYTHON picks the interpreter; without NumPy that column reads "-").
#
# With --known-mask every case's own mask.npy is held in place of the target (`recon
# --known-mask`): the medium fitted with the mask known, so what is left is the model's error.
#
# RECON_ARGS adds flags to every `recon` (e.g. RECON_ARGS="--alternations 30").
#
#   scripts/masked-slabs.sh [--model NAME] [--known-mask] [CASE ...]
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${ALLPHOTONS_BIN:-target/release/allphotons}
[ -x "$bin" ] || cargo build --release -p allphotons-daemon
py=${PYTHON:-python3}
model=auto
known=0
if [ "${1:-}" = --model ]; then model=$2; shift 2; fi
if [ "${1:-}" = --known-mask ]; then known=1; shift; fi
cases=("$@")
[ ${#cases[@]} -gt 0 ] || cases=($(ls sim-devices/data/cases))
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "| case | model kept | mu_s' error | mu_a error | flagged by | IoU (half max) | kept fit s |"
echo "|---|---|---|---|---|---|---|"
for name in "${cases[@]}"; do
  dir=sim-devices/data/cases/$name
  extra=()
  [ $known = 1 ] && extra=(--known-mask "$dir/mask.npy")
  # shellcheck disable=SC2086
  "$bin" recon "$dir" --out "$out/$name" --model "$model" "${extra[@]}" ${RECON_ARGS:-} >/dev/null
  "$py" - "$dir" "$out/$name" <<'PY'
import json, sys, tomllib
case, res = sys.argv[1], sys.argv[2]
r = json.load(open(f"{res}/result.json"))
truth = tomllib.load(open(f"{case}/scene.toml", "rb"))["truth"]
err = lambda k, t: f"{100 * (r[k] / truth[t] - 1):+.1f} %"
kept = r.get("model_choice", {}).get("kept", f"{r['model']}/{r['background']}")
tests = []
if r["model_bias_test"]["biased"]:
    tests.append("misfit")
rc = r.get("recrossing_test")
if rc and rc["biased"]:
    tests.append("re-crossing (" + ", ".join(rc["moved"]) + ")")
reasons = r["low_confidence_reasons"]
for kind in ["model dependence", "model validity"]:
    named = [x[len(kind) + 4:].split(":")[0] for x in reasons if x.startswith(kind + " in ")]
    if named:
        tests.append(f"{kind.split()[1]} ({', '.join(named)})")
if any(x.startswith("mu_s' did not settle") for x in reasons):
    tests.append("unsettled")
others = [x for x in reasons if not x.startswith(("model ", "mu_s' did not settle"))]
if others:
    tests.append(f"{len(others)} other")
try:
    import numpy as np
    t = np.load(f"{res}/target.npy")
    m = np.load(f"{case}/mask.npy") > 0.5
    a = t >= 0.5 * t.max()
    iou = f"{(a & m).sum() / max((a | m).sum(), 1):.3f}"
except Exception:
    iou = "-"
name = case.rstrip("/").split("/")[-1]
print(f"| {name} | {kept} | {err('mu_s_prime_per_mm', 'mu_s_prime_per_mm')} | "
      f"{err('mu_a_per_mm', 'mu_a_per_mm')} | {', '.join(tests) or 'no'} | {iou} | "
      f"{r['wall_time_s']:.1f} |")
PY
done
