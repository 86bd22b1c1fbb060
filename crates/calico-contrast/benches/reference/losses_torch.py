#!/usr/bin/env python3
"""PyTorch CPU reference of calico-contrast's losses, compared side by side with the Rust implementation.

The same formulas as crates/calico-contrast/src/losses.rs and bevdistill.rs, written the way a researcher
would write them in PyTorch (masked_fill + logsumexp, cross_entropy). In one run it alternates ROUNDS times:
  1. the Rust example (`reference_compare`, which writes the seeded inputs, its loss values, gradients and
     timings under OUT), then
  2. the PyTorch losses on the same inputs (read from OUT), timed the same way,
and prints, per loss and point count, the median forward and forward+backward times of both sides (all
rounds pooled), the relative difference of the loss values and the largest gradient difference relative
to the largest PyTorch gradient. It also recomputes the BEVDistill Gaussian foreground weights with
CenterPoint's gaussian_radius / draw_heatmap_gaussian (NumPy) and compares them with the Rust weights.

Usage (from the workspace root; the pinned environment of requirements.txt is made on first use in
target/py/ref-torch):
  cargo build --release -p calico-contrast --example reference_compare
  PY=$(bash scripts/ref-venv.sh ref-torch crates/calico-contrast/benches/reference/requirements.txt)
  "$PY" crates/calico-contrast/benches/reference/losses_torch.py \
      --rust target/release/examples/reference_compare --out target/contrast-ref --rounds 3 --reps 5
Both sides use 2 threads (torch.set_num_threads(2), RAYON_NUM_THREADS=2).
"""
import argparse
import json
import os
import statistics
import subprocess
import time

import numpy as np
import torch
import torch.nn.functional as F


def load_f32(path, shape):
    return torch.from_numpy(np.fromfile(path, dtype="<f4").reshape(shape).copy())


# ---------------------------------------------------------------- losses (same formulas as the Rust crate)
def plrc_direction(logits, r):
    """Rows are anchors: semantic-rich rows, positives = same region (incl. self), candidates = all."""
    rich = r >= 0
    pos = (r[:, None] == r[None, :]) & rich[:, None]
    lse = torch.logsumexp(logits, dim=1)
    mean_pos = (logits * pos).sum(1) / pos.sum(1).clamp(min=1)
    return ((lse - mean_pos) * rich).sum() / rich.sum().clamp(min=1)


def plrc_from_logits(logits, r):
    return 0.5 * (plrc_direction(logits, r) + plrc_direction(logits.T, r))


def rapc_from_logits(logits, r):
    p = logits.shape[0]
    same = (r[:, None] == r[None, :]) & (r[:, None] >= 0)
    excluded = same & ~torch.eye(p, dtype=torch.bool)
    masked = logits.masked_fill(excluded, float("-inf"))
    diag = logits.diagonal()
    return 0.5 * ((torch.logsumexp(masked, 1) - diag).mean() + (torch.logsumexp(masked, 0) - diag).mean())


def plrc(z1, z2, r, cfg):
    return plrc_from_logits(z1 @ z2.T / cfg["plrc_tau"], r)


def rapc(z1, z2, r, cfg):
    return rapc_from_logits(z1 @ z2.T / cfg["rapc_tau"], r)


def prc(z1, z2, r, cfg):
    a = cfg["prc_alpha"]
    if cfg["plrc_tau"] == cfg["rapc_tau"]:
        logits = z1 @ z2.T / cfg["plrc_tau"]
        return a * plrc_from_logits(logits, r) + (1 - a) * rapc_from_logits(logits, r)
    return a * plrc(z1, z2, r, cfg) + (1 - a) * rapc(z1, z2, r, cfg)


def rad(s, t, r, cfg):
    logits = s @ t.detach().T / cfg["rad_tau"]
    ce = torch.logsumexp(logits, 1) - logits.diagonal()
    uniq, inv, counts = torch.unique(r.clamp(min=-1), return_inverse=True, return_counts=True)
    w = 1.0 / (len(uniq) * counts[inv].to(s.dtype))
    return (w * ce).sum()


def pointcontrast(z1, z2, cfg):
    logits = z1 @ z2.T / cfg["point_contrast_tau"]
    return F.cross_entropy(logits, torch.arange(z1.shape[0]))


def plrc_grid(z1, z2, gr, cfg):
    g = cfg["plrc_grid"]
    return g["loss_scale"] * plrc_from_logits(z1 @ z2.T / g["tau"], gr)


def sym_nce(a, b, tau):
    logits = a @ b.T / tau
    target = torch.arange(a.shape[0])
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def simipu(z1, z2, zc, cfg):
    s = cfg["simipu"]
    return s["intra_weight"] * sym_nce(z1, z2, s["tau"]) + s["inter_weight"] * sym_nce(z1, zc, s["tau"])


def bevdistill(sm, tm, w):
    d = ((sm - tm.detach()) ** 2).sum(1)  # [B, X, Y]
    return (d * w).sum() / w.sum()


# ---------------------------------------------------------------- CenterPoint Gaussian masks (NumPy)
def gaussian_radius(det_size, min_overlap=0.5):
    height, width = det_size
    a1, b1, c1 = 1, height + width, width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4, 2 * (height + width), (1 - min_overlap) * width * height
    r2 = (b2 + np.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (height + width), (min_overlap - 1) * width * height
    r3 = (b3 + np.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def gaussian2d(shape, sigma=1):
    m, n = [(ss - 1.0) / 2.0 for ss in shape]
    y, x = np.ogrid[-m:m + 1, -n:n + 1]
    h = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    h[h < np.finfo(h.dtype).eps * h.max()] = 0
    return h


def draw_heatmap_gaussian(heatmap, center, radius):
    """CenterPoint's draw on a [H, W] map indexed [y, x]; here H = ny... our layout is [X, Y], so pass the
    transposed view (heatmap[x, y]) and center (y, x) swapped accordingly."""
    diameter = 2 * radius + 1
    gaussian = gaussian2d((diameter, diameter), sigma=diameter / 6)
    x, y = int(center[0]), int(center[1])
    height, width = heatmap.shape[0:2]
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    masked_heatmap = heatmap[y - top:y + bottom, x - left:x + right]
    masked_gaussian = gaussian[radius - top:radius + bottom, radius - left:radius + right]
    if min(masked_gaussian.shape) > 0 and min(masked_heatmap.shape) > 0:
        np.maximum(masked_heatmap, masked_gaussian, out=masked_heatmap)
    return heatmap


def foreground_weights(meta):
    nx, ny = meta["map_dims"]
    x_min, y_min, cell = meta["frame"]
    bd = meta["config"]["bevdistill"]
    heat_yx = np.zeros((ny, nx), dtype=np.float64)  # CenterPoint layout [H = y, W = x]
    for cx, cy, length, width, _yaw in meta["boxes_xy_l_w_yaw"]:
        l_cells, w_cells = length / cell, width / cell
        radius = max(bd["min_radius_cells"], int(gaussian_radius((l_cells, w_cells), min_overlap=bd["min_overlap"])))
        coor_x, coor_y = (cx - x_min) / cell, (cy - y_min) / cell
        if not (0 <= coor_x < nx and 0 <= coor_y < ny):
            continue
        draw_heatmap_gaussian(heat_yx, (coor_x, coor_y), radius)
    return heat_yx.T.reshape(-1)  # back to [X, Y]


# ---------------------------------------------------------------- timing and comparison
def inputs_for(out, p):
    d = os.path.join(out, str(p))
    with open(os.path.join(d, "inputs.json")) as f:
        meta = json.load(f)
    dd = meta["d"]
    nx, ny = meta["map_dims"]
    x = {
        "z1": load_f32(os.path.join(d, "z1.f32"), (p, dd)),
        "z2": load_f32(os.path.join(d, "z2.f32"), (p, dd)),
        "zc": load_f32(os.path.join(d, "zc.f32"), (p, dd)),
        "student_map": load_f32(os.path.join(d, "student_map.f32"), (1, dd, nx, ny)),
        "teacher_map": load_f32(os.path.join(d, "teacher_map.f32"), (1, dd, nx, ny)),
        "fg": load_f32(os.path.join(d, "fg_weights.f32"), (nx, ny)),
    }
    return meta, x


def case_fn(name, meta, x):
    cfg = meta["config"]
    r = torch.tensor(meta["regions"], dtype=torch.int64)
    gr = torch.tensor(meta["grid_regions"], dtype=torch.int64)
    table = {
        "prc": (["z1", "z2"], lambda v: prc(v["z1"], v["z2"], r, cfg)),
        "plrc": (["z1", "z2"], lambda v: plrc(v["z1"], v["z2"], r, cfg)),
        "rapc": (["z1", "z2"], lambda v: rapc(v["z1"], v["z2"], r, cfg)),
        "rad": (["z1"], lambda v: rad(v["z1"], x["z2"], r, cfg)),
        "pointcontrast": (["z1", "z2"], lambda v: pointcontrast(v["z1"], v["z2"], cfg)),
        "plrc_grid": (["z1", "z2"], lambda v: plrc_grid(v["z1"], v["z2"], gr, cfg)),
        "simipu": (["z1", "z2", "zc"], lambda v: simipu(v["z1"], v["z2"], v["zc"], cfg)),
        "bevdistill": (["student_map"], lambda v: bevdistill(v["student_map"], x["teacher_map"], x["fg"][None])),
    }
    return table[name]


def run_torch_case(name, meta, x, reps):
    leaves, f = case_fn(name, meta, x)
    def fresh():
        return {k: x[k].clone().requires_grad_(True) for k in leaves}
    v = fresh()
    f(v).backward()  # warm-up
    fwd, fwd_bwd = [], []
    with torch.no_grad():
        for _ in range(reps):
            v = {k: x[k].clone() for k in leaves}
            t0 = time.perf_counter()
            f(v).item()
            fwd.append((time.perf_counter() - t0) * 1e3)
    for _ in range(reps):
        v = fresh()
        t0 = time.perf_counter()
        loss = f(v)
        loss.backward()
        fwd_bwd.append((time.perf_counter() - t0) * 1e3)
    return loss.item(), {k: v[k].grad.numpy().reshape(-1) for k in leaves}, fwd, fwd_bwd


def run_torch_f64(name, meta, x):
    """The same loss in float64 (the accuracy yardstick for both f32 implementations)."""
    x64 = {k: v.double() for k, v in x.items()}
    leaves, f = case_fn(name, meta, x64)
    v = {k: x64[k].clone().requires_grad_(True) for k in leaves}
    loss = f(v)
    loss.backward()
    return loss.item(), {k: v[k].grad.numpy().reshape(-1) for k in leaves}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rust", required=True, help="path of the built reference_compare example")
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(2)
    env = dict(os.environ, RAYON_NUM_THREADS="2")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}; load before: {os.getloadavg()}")
    times = {}  # (loss, p) -> {"rust_fwd": [...], ...}
    rust_cases, torch_results = {}, {}
    for rnd in range(args.rounds):
        subprocess.run([args.rust, args.out, str(args.reps)], check=True, env=env, stdout=subprocess.DEVNULL)
        with open(os.path.join(args.out, "rust_results.json")) as f:
            rust = json.load(f)
        for c in rust["cases"]:
            key = (c["loss"], c["p"])
            rust_cases[key] = c
            t = times.setdefault(key, {"rust_fwd": [], "rust_fwd_bwd": [], "torch_fwd": [], "torch_fwd_bwd": []})
            t["rust_fwd"] += c["fwd_ms"]
            t["rust_fwd_bwd"] += c["fwd_bwd_ms"]
        for p in sorted({k[1] for k in rust_cases}):
            meta, x = inputs_for(args.out, p)
            for (name, pp) in [k for k in rust_cases if k[1] == p]:
                value, grads, fwd, fwd_bwd = run_torch_case(name, meta, x, args.reps)
                if (name, p) not in torch_results:
                    torch_results[(name, p)] = (value, grads, run_torch_f64(name, meta, x))
                times[(name, p)]["torch_fwd"] += fwd
                times[(name, p)]["torch_fwd_bwd"] += fwd_bwd
        print(f"round {rnd + 1}/{args.rounds} done; load {os.getloadavg()}")
    med = statistics.median
    print()
    hdr = (f"{'loss':>13} {'P':>5} | {'rust fwd':>9} {'torch fwd':>9} | {'rust f+b':>9} {'torch f+b':>9} {'ratio':>6} | "
           f"{'val r-t':>8} {'grad r-t':>8} | {'val r-64':>8} {'val t-64':>8} {'grad r-64':>9} {'grad t-64':>9}")
    print(hdr)
    print("-" * len(hdr))
    worst_val, worst_grad = 0.0, 0.0
    for key in sorted(rust_cases, key=lambda k: (k[1], k[0])):
        name, p = key
        c = rust_cases[key]
        tv, tg, (v64, g64) = torch_results[key]
        val_rel = abs(c["value"] - tv) / max(abs(tv), 1e-30)
        rel = lambda a, b: np.abs(a - b).max() / max(np.abs(b).max(), 1e-30)
        grad_rel, grad_r64, grad_t64 = 0.0, 0.0, 0.0
        for g, file in c["grads"].items():
            rg = np.fromfile(os.path.join(args.out, str(p), file), dtype="<f4").astype(np.float64)
            grad_rel = max(grad_rel, rel(rg, tg[g].astype(np.float64)))
            grad_r64 = max(grad_r64, rel(rg, g64[g]))
            grad_t64 = max(grad_t64, rel(tg[g].astype(np.float64), g64[g]))
        if set(tg) - set(c["grads"]):
            grad_rel = float("nan")
        val_r64, val_t64 = abs(c["value"] - v64) / abs(v64), abs(tv - v64) / abs(v64)
        worst_val, worst_grad = max(worst_val, val_rel), max(worst_grad, grad_rel)
        t = times[key]
        rf, tf = med(t["rust_fwd"]), med(t["torch_fwd"])
        rfb, tfb = med(t["rust_fwd_bwd"]), med(t["torch_fwd_bwd"])
        print(f"{name:>13} {p:>5} | {rf:9.2f} {tf:9.2f} | {rfb:9.2f} {tfb:9.2f} {rfb / tfb:6.2f} | "
              f"{val_rel:8.1e} {grad_rel:8.1e} | {val_r64:8.1e} {val_t64:8.1e} {grad_r64:9.1e} {grad_t64:9.1e}")
    print(f"\ntimes: median ms over {args.rounds} rounds x {args.reps} reps; ratio = rust / torch (fwd+bwd)")
    print("r-t: rust f32 vs torch f32; r-64 / t-64: each f32 side vs torch float64 (value: relative; grad: max abs"
          " diff / max |grad|)")
    print(f"largest value rel diff {worst_val:.2e}, largest grad diff / max |grad| {worst_grad:.2e}")
    for p in sorted({k[1] for k in rust_cases}):
        meta, x = inputs_for(args.out, p)
        fg_np = foreground_weights(meta)
        diff = np.abs(fg_np - x["fg"].numpy().reshape(-1).astype(np.float64)).max()
        print(f"BEVDistill foreground weights P={p}: max |numpy CenterPoint - rust| = {diff:.2e}, "
              f"cells > 0: {(fg_np > 0).sum()}")
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
