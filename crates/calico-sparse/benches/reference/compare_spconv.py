"""calico-sparse against spconv 2.3.8 on this machine's CPU, side by side in one run.

Both sides run the same four cases on the same sites (the bench binary's `--dump`: one synthetic sweep
voxelised as voxelnet_0p075), with the same layer shapes: SubMConv3d 16 -> 16 (k 3) and SparseConv3d 16 -> 32
(k 3, stride 2, padding 1), no bias, f32; `fwd` builds the indices for a fresh tensor and convolves, `fwd_bwd`
adds the backward of the features' sum (input and weight gradients). Rounds alternate between the two sides so
that both see the same machine load; the table gives medians over all rounds.

usage (the spconv virtualenv is the parity test's: CALICO_PYTHON_TESTS=1 cargo test -p calico-sparse --test
spconv_parity creates target/py/spconv):
    cargo bench -p calico-sparse --bench sparse --no-run      # prints the bench binary's path
    target/py/spconv/bin/python crates/calico-sparse/benches/reference/compare_spconv.py \
        --rust target/release/deps/sparse-<hash> --threads 1 2 --rounds 5 --repeat 5
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

CASES = ["subm/fwd", "subm/fwd_bwd", "strided/fwd", "strided/fwd_bwd"]


def machine():
    model = "unknown CPU"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{model}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def spconv_times(sites_dir, threads, repeat):
    """Per-call milliseconds of each case in spconv, in a fresh process pinned to `threads` torch threads."""
    code = f"""
import json, time, numpy as np, torch
import spconv.pytorch as spconv
from spconv.pytorch import ops as spconv_ops
if not torch.cuda.is_available():
    # spconv 2.3.8's CPU backward asks for a CUDA stream it never uses (see spconv_oracle.py).
    spconv_ops.get_current_stream = lambda: 0
torch.set_num_threads({threads})
meta = json.load(open("{sites_dir}/meta.json"))
coords = torch.from_numpy(np.fromfile("{sites_dir}/coords.i32", dtype=np.int32).reshape(-1, 4).copy())
c = meta["channels"]
x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (coords.shape[0], c)).astype(np.float32))
subm = spconv.SubMConv3d(c, c, 3, bias=False)
strided = spconv.SparseConv3d(c, 2 * c, 3, stride=2, padding=1, bias=False)
def call(layer, backward):
    xi = x.clone().requires_grad_(backward)
    t = spconv.SparseConvTensor(xi, coords, meta["spatial_shape"], 1)
    y = (subm if layer == "subm" else strided)(t)
    if backward:
        y.features.backward(torch.ones_like(y.features))
out = {{"sites": int(coords.shape[0])}}
for case in {CASES!r}:
    layer, what = case.split("/")
    call(layer, what == "fwd_bwd")
    ms = []
    for _ in range({repeat}):
        t0 = time.perf_counter()
        call(layer, what == "fwd_bwd")
        ms.append((time.perf_counter() - t0) * 1e3)
    out[case] = sorted(ms)
print(json.dumps(out))
"""
    # Passive OpenMP waits: spinning workers would take the other core from everything else on a loaded machine.
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), OMP_WAIT_POLICY="PASSIVE")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def rust_times(binary, threads, repeat):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    out = subprocess.run([binary, "--time", str(repeat)], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rust", required=True, help="the `sparse` bench binary")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    import spconv
    import torch
    print(f"machine: {machine()}; load average before: {os.getloadavg()}")
    print(f"spconv {spconv.__version__}, torch {torch.__version__}, numpy {np.__version__}; calico: {args.rust}")
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([args.rust, "--dump", d], check=True, capture_output=True)
        for threads in args.threads:
            runs = {"calico": {c: [] for c in CASES}, "spconv": {c: [] for c in CASES}}
            sites = None
            for _ in range(args.rounds):
                for side, fn in (("calico", lambda: rust_times(args.rust, threads, args.repeat)),
                                 ("spconv", lambda: spconv_times(d, threads, args.repeat))):
                    res = fn()
                    assert sites in (None, res["sites"]), "both sides must see the same sites"
                    sites = res["sites"]
                    for c in CASES:
                        runs[side][c].extend(res[c])
            print(f"\n{threads} thread(s), {sites} sites, {args.rounds} rounds x {args.repeat} calls; medians in ms")
            print("| case | calico | spconv | spconv / calico |")
            print("|---|---|---|---|")
            for c in CASES:
                a, b = statistics.median(runs["calico"][c]), statistics.median(runs["spconv"][c])
                print(f"| sparse/{c} | {a:.2f} | {b:.2f} | {b / a:.2f} |")
    print(f"\nload average after: {os.getloadavg()}; finished {time.strftime('%Y-%m-%d %H:%M:%S')}")


if __name__ == "__main__":
    main()
