#!/usr/bin/env bash
# Third-party Thorlabs clients against `allphotons emulate apt` (docs/apt-emulator.md).
#
#   scripts/apt-clients.sh            make .venv if needed, then run every client against the
#                                     emulator binary with 1 and with 2 (the default) axes
#   scripts/apt-clients.sh --venv     only make .venv (what sim-devices/tests/apt_clients.rs
#                                     daemon/tests/documents.rs, daemon/tests/hdf5_export.rs and
#                                     daemon/tests/python_package.rs use; they skip loudly
#                                     without it)
#
# The environment is .venv at the workspace root (git-ignored), with the client versions this
# was checked with, from PyPI: pylablib 1.4.5 (it brings numpy, scipy, pandas and PyQt5, about
# 1.5 minutes to install), thorlabs-apt-device 0.3.8, pyserial 3.5, event-model 1.24.0 for
# scripts/check_documents.py (the Bluesky document schemas; a few seconds), and h5py 3.16.0
# (libhdf5 in its wheel) with phconvert 0.10.2 (the Photon-HDF5 validator; it brings PyTables)
# for scripts/check_hdf5.py (wheels; 1 min 47 s here, mostly the download), and maturin 1.9.6,
# which builds the Python package's wheel (python/, daemon/tests/python_package.rs). The emulator binary is
# target/debug/allphotons (`cargo build -p allphotons-daemon`) or $ALLPHOTONS_BIN. Each run
# prints the client's `ok ...` lines; the script exits non-zero if any client failed.
set -euo pipefail
cd "$(dirname "$0")/.."

venv() {
  if .venv/bin/python -c "import pylablib, thorlabs_apt_device, serial, event_model, h5py, phconvert" \
    2>/dev/null && [ -x .venv/bin/maturin ]; then
    return 0
  fi
  python3 -m venv .venv
  .venv/bin/pip install --quiet pylablib==1.4.5 thorlabs-apt-device==0.3.8 pyserial==3.5 \
    event-model==1.24.0 h5py==3.16.0 phconvert==0.10.2 maturin==1.9.6
}

venv
if [ "${1:-}" = "--venv" ]; then
  exit 0
fi

BIN=${ALLPHOTONS_BIN:-target/debug/allphotons}
if [ ! -x "$BIN" ]; then
  echo "apt-clients: no emulator binary at $BIN (cargo build -p allphotons-daemon, or set ALLPHOTONS_BIN)" >&2
  exit 1
fi

failed=0
run() {
  local axes=$1 client=$2 out pid path=""
  out=$(mktemp)
  "$BIN" emulate apt --axes "$axes" --velocity-mm-s 25 >"$out" &
  pid=$!
  for _ in $(seq 100); do
    path=$(head -n 1 "$out")
    [ -n "$path" ] && break
    sleep 0.05
  done
  echo "== $client against 'allphotons emulate apt --axes $axes' on $path"
  if ! APT_AXES=$axes .venv/bin/python scripts/apt_clients.py "$path" "$client"; then
    failed=1
  fi
  kill -TERM "$pid"
  wait "$pid" || true
  echo "   emulator said: $(tail -n +2 "$out" | tr '\n' ';')"
  rm -f "$out"
}

for client in pylablib tad-kdc101; do
  run 1 "$client"
done
for client in pylablib pylablib-rack tad-kdc101 tad-bbd; do
  run 2 "$client"
done
exit $failed
