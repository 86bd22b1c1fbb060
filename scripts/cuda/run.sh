#!/usr/bin/env bash
# Runs a calico binary built by scripts/cuda/build.sh on a GPU machine, with the CUDA libraries (cudart, cuBLAS,
# cuRAND, NCCL, cuDNN) of that machine's PyTorch virtualenv on LD_LIBRARY_PATH and the driver's libcuda.so.1.
# usage: scripts/cuda/run.sh <binary or binary.xz> [program args]   e.g.  run.sh .gpu/xtask.xz pretrain --device cuda:0
#   PY   the Python whose `nvidia` wheels to use (default python3)
set -euo pipefail
BIN=$(realpath "${1:?usage: $0 <binary[.xz]> [args]}"); shift
if [[ $BIN == *.xz ]]; then
  OUTBIN=$(mktemp)
  python3 -c 'import lzma,shutil,sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2],"wb"))' "$BIN" "$OUTBIN"
  BIN=$OUTBIN; chmod +x "$BIN"
fi
NV=$("${PY:-python3}" -c 'import nvidia; print(list(nvidia.__path__)[0])')
export LD_LIBRARY_PATH="$NV/cu13/lib:$NV/cudnn/lib:$NV/nccl/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# libcuda.so.1 is the driver's; add its usual folders in case the loader does not know them.
ldconfig -p 2>/dev/null | grep -q 'libcuda\.so\.1 ' ||
  LD_LIBRARY_PATH="$LD_LIBRARY_PATH:/usr/local/nvidia/lib64:/usr/local/nvidia/lib:/usr/lib/x86_64-linux-gnu"
echo "glibc: $(ldd --version | head -1)"
ldd "$BIN" | grep -E 'not found|libcuda|cublas|curand|cudart|nccl|cudnn' || true
exec "$BIN" "$@"
