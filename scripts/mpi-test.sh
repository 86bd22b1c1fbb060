#!/usr/bin/env bash
# Data-parallel pre-training under OpenMPI, 2 ranks against 1 process (xtask/tests/mpi.rs).
# Not in .ci/run yet: rsmpi's bindgen build-dependency changes the features of shared crates (syn, libc, ...), so
# this build recompiles most of the workspace (~25 min on a 2-core machine) on top of the test build.
# Needs (Debian, as root): apt-get install openmpi-bin libopenmpi-dev libclang-dev
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v mpirun >/dev/null || ! dpkg -s libopenmpi-dev libclang-dev >/dev/null 2>&1; then
  echo "needs openmpi-bin libopenmpi-dev libclang-dev (apt-get install them as root)" >&2
  exit 2
fi
cargo test --workspace --features xtask/mpi --test mpi -- --nocapture "$@"
