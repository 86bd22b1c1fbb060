#!/usr/bin/env bash
# Data-parallel speed on one machine (docs/results/data-parallel.md): CALICO pre-training at the same global batch,
# one process with N compute threads against N MPI ranks with one thread each, REPS times interleaved; prints, per
# run and stage, the median frames/s of the steps after the first and the share of the step time this rank spent
# in collectives (`comm_s` of metrics.jsonl: all-reduces and waiting for the slowest rank).
# Usage: scripts/dp-speed.sh [RANKS=2] [STEPS=12] [BATCH=2] [REPS=3]   (needs what scripts/mpi-test.sh needs)
set -euo pipefail
cd "$(dirname "$0")/.."
RANKS=${1:-2}
STEPS=${2:-12}
BATCH=${3:-2}
REPS=${4:-3}
OUT=${DP_SPEED_OUT:-runs/dp-speed}
cargo test --workspace --features xtask/mpi --test mpi --no-run
BIN=target/debug/xtask
rm -rf "$OUT"
mkdir -p "$OUT"
args=(pretrain --batch "$BATCH" --set "prc.max_steps=$STEPS" --set "rad.max_steps=$STEPS")
for rep in $(seq 1 "$REPS"); do
  echo "== rep $rep: 1 process x $RANKS threads"
  CANDLE_NUM_THREADS=1 RAYON_NUM_THREADS=$RANKS "$BIN" "${args[@]}" --run "$OUT/one-$rep" >"$OUT/one-$rep.log" 2>&1
  echo "== rep $rep: $RANKS ranks x 1 thread"
  mpirun --allow-run-as-root --oversubscribe -n "$RANKS" -x CANDLE_NUM_THREADS=1 -x RAYON_NUM_THREADS=1 \
    "$BIN" "${args[@]}" --run "$OUT/ranks-$rep" >"$OUT/ranks-$rep.log" 2>&1
done
python3 - "$OUT" "$REPS" <<'PY'
import json, statistics, sys
out, reps = sys.argv[1], int(sys.argv[2])
print(f"{'run':<9} {'stage':<5} {'frames/s (median)':>18} {'step s (median)':>16} {'comm share':>11}")
for run in ("one", "ranks"):
    for rep in range(1, reps + 1):
        for stage in ("prc", "rad"):
            rows = [json.loads(l) for l in open(f"{out}/{run}-{rep}/{stage}/metrics.jsonl")][1:]
            fps = statistics.median(r["frames_per_s"] for r in rows)
            step = statistics.median(r["step_s"] for r in rows)
            share = sum(r["comm_s"] for r in rows) / sum(r["step_s"] for r in rows)
            print(f"{run}-{rep:<5} {stage:<5} {fps:>18.3f} {step:>16.3f} {share:>11.3f}")
PY
