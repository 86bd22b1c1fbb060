#!/usr/bin/env bash
# Builds calico with candle's CUDA backend on a machine with no GPU and no CUDA toolkit (CI does, after the
# tests): nvcc, headers and libraries come from NVIDIA's PyPI wheels (CUDA 13.0.2, the set PyTorch 2.11+cu130
# pins, for driver >= 580), and a generated stub stands in for the driver's libcuda.so at link time only.
#
# usage: scripts/cuda/build.sh [cargo build args]     e.g.  scripts/cuda/build.sh --release -p xtask --features cuda
#   CALICO_CUDA_TOOLS  wheels venv + link folder (default $HOME/.cache/calico-cuda; never inside the repo)
#   CARGO_TARGET_DIR   default target/cuda, so that the CPU build in target/ keeps its binaries (a `cuda` binary
#                      cannot start without the NVIDIA driver)
#   CUDA_COMPUTE_CAP   default 90 (sm_90a: H100 / H200); there is no nvidia-smi here to detect it
# The cuDNN wheel (471 MB) is installed only when the arguments name the `cudnn` feature. Run the binary on the
# GPU machine with scripts/cuda/run.sh.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
W=${CALICO_CUDA_TOOLS:-$HOME/.cache/calico-cuda}
case "$W" in "$ROOT"|"$ROOT"/*) case "$W" in "$ROOT"/target/*) ;; *) echo "CALICO_CUDA_TOOLS must be outside the repository or under target/" >&2; exit 2;; esac;; esac
mkdir -p "$W"
if [ ! -x "$W/venv/bin/python" ]; then
  python3 -m venv "$W/venv"
fi
# The CUDA 13.0 line, pinned to match driver 580 (PTX ISA 9.0). Not the cu12 wheels: nvidia-cuda-nvcc-cu12 ships
# only ptxas (no nvcc, no cicc). pip skips what is already installed.
if [ ! -e "$W/.toolkit-13.0.2" ]; then
  "$W/venv/bin/pip" install -q "cuda-toolkit[nvcc,cudart,cccl,crt,nvvm,cublas,curand,nvrtc]==13.0.2" \
      nvidia-nccl-cu13==2.28.9
  touch "$W/.toolkit-13.0.2"
fi
if [[ " $* " == *cudnn* ]] && [ ! -e "$W/.cudnn-9.19.0.56" ]; then
  "$W/venv/bin/pip" install -q --no-deps nvidia-cudnn-cu13==9.19.0.56
  touch "$W/.cudnn-9.19.0.56"
fi
NV=$("$W/venv/bin/python" -c 'import nvidia; print(list(nvidia.__path__)[0])')

# 1. Link folder: unversioned names for -lcublas -lcurand ... (the wheels ship only libX.so.N).
mkdir -p "$W/linkroot/lib"
for f in "$NV"/cu13/lib/lib{cublas,cublasLt,cudart,curand,nvrtc}.so.* "$NV"/nccl/lib/libnccl.so.2 \
         "$NV"/cudnn/lib/libcudnn.so.9; do
  [ -e "$f" ] || continue
  b=$(basename "$f"); ln -sf "$f" "$W/linkroot/lib/${b%%.so*}.so"
done
# 2. libcuda.so is the driver's (no wheel has it): a stub with SONAME libcuda.so.1 that defines every driver entry
#    point cudarc declares. The binary records only "NEEDED libcuda.so.1"; the real driver is used at run time.
if [ ! -e "$W/linkroot/lib/libcuda.so" ]; then
  cargo fetch --manifest-path "$ROOT/Cargo.toml" -q
  CUDARC=$(cargo metadata --format-version 1 --all-features --manifest-path "$ROOT/Cargo.toml" 2>/dev/null |
    "$W/venv/bin/python" -c 'import json,sys,os; m=json.load(sys.stdin); print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"]=="cudarc"))')
  {
    echo '/* link-time stand-in for libcuda.so.1; every call returns CUDA_ERROR_NO_DEVICE (100) */'
    echo 'int cuGetErrorString(int e, const char **s){ if(s) *s = "no CUDA-capable device is detected (stub libcuda)"; return 0; }'
    echo 'int cuGetErrorName(int e, const char **s){ if(s) *s = "CUDA_ERROR_NO_DEVICE"; return 0; }'
    grep -ohE 'pub (unsafe )?fn cu[A-Za-z0-9_]+' "$CUDARC/src/driver/sys/mod.rs" | awk '{print $NF}' | sort -u |
      grep -vxE 'cuGetErrorString|cuGetErrorName' | sed 's/.*/int &(void){return 100;}/'
  } > "$W/libcuda_stub.c"
  gcc -shared -fPIC -Wl,-soname,libcuda.so.1 "$W/libcuda_stub.c" -o "$W/linkroot/lib/libcuda.so"
fi

export PATH="$NV/cu13/bin:$PATH"                  # nvcc 13.0.88 (+ cicc, ptxas through nvcc.profile)
export CUDA_HOME="$W/linkroot"                    # cudarc's build script links from $CUDA_HOME/lib
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}" # candle-kernels: 90 -> sm_90a
export CUDARC_CUDA_VERSION=13000                  # cudarc's CUDA 13.0 bindings (else parsed from nvcc --version)
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target/cuda}"
cd "$ROOT"
cargo build "$@"
echo "built into $CARGO_TARGET_DIR (needs the NVIDIA driver to start; run it with scripts/cuda/run.sh)"
