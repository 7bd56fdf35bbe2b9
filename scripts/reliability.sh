#!/usr/bin/env bash
# Regenerates docs/reliability.md: runs the hardening, run-store fuzzing and fault-injection
# tests SCALE times their CI size (default 10), each appending what it tried and what held to
# one figures file, then writes the page from it. Any failing check stops the run.
set -euo pipefail
cd "$(dirname "$0")/.."
export ALLPHOTONS_RELIABILITY_SCALE="${SCALE:-10}"
export ALLPHOTONS_RELIABILITY_LOG="$PWD/target/reliability-figures.jsonl"
mkdir -p target
rm -f "$ALLPHOTONS_RELIABILITY_LOG"
cargo test --release --locked -p allphotons-runstore --lib damaged_runs_are_read_honestly
cargo test --release --locked -p allphotons-daemon --test emulate no_injected_fault_leaves_emission_on
cargo test --release --locked -p allphotons-daemon --test hardening
cargo test --release --locked -p allphotons-daemon --test hardening write_reliability_doc -- --ignored
