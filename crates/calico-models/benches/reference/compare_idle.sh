#!/usr/bin/env bash
# The tiny-preset side-by-side comparison with PyTorch, as benches/README.md describes it: builds the
# `model_profile` bench binary (and the `lidar_profile` one for the input dump), dumps the exact LiDAR
# inputs once, then runs compare_tiny.py at 2 threads (torch OMP_WAIT_POLICY=PASSIVE) and at 1 thread,
# 3 rounds of 3 steps each, and prints the ratio lines with the load before and after.
# Meant for a quiet machine (`uptime` load < 1): run from anywhere, e.g.
#   bash crates/calico-models/benches/reference/compare_idle.sh
# PyTorch comes from the pinned environment of requirements.txt (made on first use by scripts/ref-venv.sh in
# target/py/ref-torch), or from $PYTHON. The inputs go to $INPUTS (default target/tiny_lidar_inputs; a
# relative path is taken from the workspace root, as the bench takes it).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
PY=${PYTHON:-$(bash scripts/ref-venv.sh ref-torch crates/calico-models/benches/reference/requirements.txt)}
INPUTS=${INPUTS:-target/tiny_lidar_inputs}
case "$INPUTS" in
    /*) ;;
    *) INPUTS=$PWD/$INPUTS ;;
esac
REF=crates/calico-models/benches/reference/compare_tiny.py

echo "== build ($(date -u +%H:%M:%S), load $(cut -d' ' -f1-3 /proc/loadavg))"
mkdir -p target
if ! cargo bench -p calico-models --bench model_profile --no-run >target/compare_idle_build.log 2>&1; then
    cat target/compare_idle_build.log >&2
    exit 1
fi
BIN=$(sed -n 's/.*Executable benches\/model_profile.rs (\(.*\))/\1/p' target/compare_idle_build.log | tail -1)
if [[ -z "$BIN" || ! -x "$BIN" ]]; then
    echo "could not find the model_profile bench binary in target/compare_idle_build.log" >&2
    exit 1
fi
echo "binary: $BIN"
if [[ ! -f "$INPUTS/meta.json" ]]; then
    cargo bench -p calico-models --bench lidar_profile -- tiny-train-dump "$INPUTS"
fi

echo "== 2 threads ($(date -u +%H:%M:%S), load $(cut -d' ' -f1-3 /proc/loadavg))"
OMP_WAIT_POLICY=PASSIVE "$PY" "$REF" --rust "$BIN" --inputs "$INPUTS" --threads 2 --rounds 3 --steps 3 | tee target/compare_idle_2.txt
echo "== 1 thread ($(date -u +%H:%M:%S), load $(cut -d' ' -f1-3 /proc/loadavg))"
"$PY" "$REF" --rust "$BIN" --inputs "$INPUTS" --threads 1 --rounds 3 --steps 3 | tee target/compare_idle_1.txt

echo "== summary (wall ratio = Rust step / PyTorch step, median over rounds; load $(cut -d' ' -f1-3 /proc/loadavg))"
for t in 2 1; do
    sed -n "s/^\([a-z]*\):.*training step rust \([0-9.]*\) ms torch \([0-9.]*\) ms; ratio \([0-9.]*\) (per round \([0-9., ]*\)).*CPU time per step rust \([0-9]*\) ms torch \([0-9]*\) ms, ratio \([0-9.]*\).*/threads $t  \1: rust \2 ms, torch \3 ms, wall ratio \4 (\5), CPU ratio \8/p" \
        target/compare_idle_$t.txt
done
