#!/usr/bin/env bash
# Data-parallel pre-training and fine-tuning under OpenMPI, 2 ranks against 1 process (xtask/tests/mpi.rs); .ci/run
# runs it after the workspace tests. The same workspace selection as `cargo test --workspace` keeps every shared
# crate's features the same, so this build adds only the MPI crates and relinks xtask (calico-mpi's Cargo.toml
# aligns syn's features for the rest).
# Needs (Debian, as root): apt-get install openmpi-bin libopenmpi-dev libclang-dev
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v mpirun >/dev/null || ! dpkg -s libopenmpi-dev libclang-dev >/dev/null 2>&1; then
  echo "needs openmpi-bin libopenmpi-dev libclang-dev (apt-get install them as root)" >&2
  exit 2
fi
cargo test --workspace --features xtask/mpi --test mpi -- --nocapture "$@"
