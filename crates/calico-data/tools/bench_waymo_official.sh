#!/usr/bin/env bash
# Frames per second read and converted to points (all five lasers, both returns) on the same TFRecord file, in
# one run: calico's reader (criterion bench `waymo/read_convert_env_file_*`: TFRecord CRCs, prost decode, zlib,
# conversion), the official TensorFlow conversion of the Waymo wheel (`frame_utils`) and its numpy port.
#
# Needs PYTHON: an interpreter with tensorflow-cpu, protobuf, numpy, crc32c and pillow, and WAYMO_WHEEL: the
# unzipped `waymo-open-dataset-tf-2-12-0==1.6.7` wheel (`pip download --no-deps` + `python -m zipfile -e`), e.g.
#   python3 -m venv /tmp/waymo-tf && /tmp/waymo-tf/bin/pip install tensorflow-cpu protobuf numpy crc32c pillow
#   PYTHON=/tmp/waymo-tf/bin/python WAYMO_WHEEL=/tmp/wheel-unzipped crates/calico-data/tools/bench_waymo_official.sh
# Frames: FRAMES (default 8) real-size frames (TOP 64x2650 with pixel pose, the others 200x600, both returns,
# camera projections, 1920x1280 JPEGs) written by tests/python/waymo_write_frames.py with the official protos.
set -euo pipefail
cd "$(dirname "$0")/../../.."
: "${PYTHON:?set PYTHON to a python with tensorflow-cpu}" "${WAYMO_WHEEL:?set WAYMO_WHEEL to the unzipped wheel}"
FRAMES=${FRAMES:-8}
OUT=target/waymo-bench
mkdir -p "$OUT"
FILE="$PWD/$OUT/segment-synthetic_3.tfrecord"
export PYTHONPATH="$WAYMO_WHEEL:crates/calico-data/tests/python" TF_CPP_MIN_LOG_LEVEL=2
if [ ! -f "$FILE" ]; then
  "$PYTHON" crates/calico-data/tests/python/waymo_write_frames.py "$OUT" --frames "$FRAMES" --size real --seed 3 \
    --camera-projections --no-reference
fi
echo "machine: $(nproc) cores; $(uptime)"
ls -l "$FILE"
echo "== calico"
WAYMO_BENCH_FILE="$FILE" cargo bench -p calico-data --bench waymo_points -- read_convert_env_file 2>&1 \
  | grep -E "WAYMO_BENCH_FILE|read_convert_env_file|time:|thrpt:"
echo "== python, official TensorFlow frame_utils"
"$PYTHON" crates/calico-data/tests/python/waymo_bench.py "$FILE" --repeats 3 --impl official 2>/dev/null
echo "== python, numpy port of frame_utils"
"$PYTHON" crates/calico-data/tests/python/waymo_bench.py "$FILE" --repeats 3 --impl numpy
echo "after: $(uptime)"
