"""Side-by-side CPU timing of the tiny preset: calico (Rust, `model_profile` bench) vs the same networks in PyTorch.

Parts (same network, same batch of one frame, same loss on both sides):
  lidar  - tiny LiDAR encoder: PillarFeatureNet (10 -> 32, real points, per-pillar max) + scatter to 128x128
           + SECOND [32, 64, 64] + SECONDFPN -> 96 x 128 x 128; loss mean(y^2); forward + backward.
  camera - tiny camera encoder (camera_torch.py: ResNet-10 w16, GeneralizedLSSFPN -> 32, LSS D = 30 on six
           64x176 images, BEV pooling, 3-conv downsample -> 16 x 64 x 64); loss sum(y * r).
  full   - BevFusionConfig::tiny(10): camera encoder without the downsample block (16 x 128 x 128) + LiDAR
           encoder (96 ch) -> ConvFuser (112 -> 64) -> decoder SECOND [32, 64] + FPN -> 64 ch -> TransFusion head
           (tiny_lidar_step.py) + BEV map head (grid resample to 100x100 @ 1 m, 2x conv3x3-BN-ReLU, 1x1 -> 6);
           detection losses + per-class sigmoid focal map loss; forward + backward + one AdamW step.

The LiDAR inputs are the exact pillars the Rust side builds (dumped by
`cargo bench -p calico-models --bench lidar_profile -- tiny-train-dump DIR`); images, map targets and the
upstream gradient are seeded random tensors of the same shapes. Each round runs the Rust bench (a subprocess,
RAYON_NUM_THREADS = --threads; the bench sets CANDLE_NUM_THREADS=1) and then PyTorch (torch.set_num_threads(
--threads)) in the same shell, so both see the same machine load; the medians over rounds and their ratio are
printed: wall-clock per training step and process CPU time (all threads) per step. On a shared, loaded machine the
CPU-time ratio at one thread is the least load-sensitive figure. Note: the Hungarian matching of the full model's
loss is plain Python on the torch side (tiny_lidar_step.hungarian, 20 boxes x 32 queries; scipy is not installed).

Usage, from the workspace root, with the pinned environment of requirements.txt
(PY=$(bash scripts/ref-venv.sh ref-torch crates/calico-models/benches/reference/requirements.txt)):
  "$PY" crates/calico-models/benches/reference/compare_tiny.py --rust target/release/deps/model_profile-HASH
      --inputs target/tiny_lidar_inputs [--parts lidar,camera,full] [--rounds 3] [--steps 3] [--threads 2]
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import camera_torch as cam  # noqa: E402
import tiny_lidar_step as lid  # noqa: E402


class LidarEncoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(10, 32, bias=False)
        self.norm = nn.BatchNorm1d(32, eps=1e-3, momentum=0.01)
        self.second = lid.Second(32, [32, 64, 64], [1, 1, 1], [1, 2, 2])
        self.fpn = lid.SecondFpn([32, 64, 64], [32, 32, 32], [1, 2, 4])

    def forward(self, feats, point_pillar, idx, nx, ny):
        h = F.relu(self.norm(self.linear(feats)))
        index = point_pillar.unsqueeze(1).expand(-1, h.shape[1])
        h = torch.zeros(idx.shape[0], h.shape[1]).scatter_reduce(0, index, h, "amax", include_self=False)
        grid = torch.zeros(32, nx * ny).index_add(1, idx, h.t()).reshape(1, 32, nx, ny)
        return self.fpn(self.second(grid))


class CameraPool(cam.TinyCameraEncoder):
    """The tiny camera encoder with `downsample = 1` (BEV 16 x 128 x 128), as in BevFusionConfig::tiny."""

    def __init__(self):
        super().__init__()
        del self.downsample

    def forward(self, images):
        b = images.shape[0]
        x = self.depthnet(self.neck(self.backbone(images.flatten(0, 1))))
        depth = x[:, : self.D].softmax(1)
        ctx = x[:, self.D :]
        feats = (ctx.transpose(0, 1).unsqueeze(2) * depth.unsqueeze(0)).reshape(self.C, -1)
        acc = feats.new_zeros(self.C, self.nx * self.nx + 1).index_add_(1, self.idx, feats)
        return acc[:, :-1].reshape(self.C, b, self.nx, self.nx).transpose(0, 1)


def conv_bn_relu(cin, cout):
    return [nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]


class TinyFusion(nn.Module):
    def __init__(self, k=10):
        super().__init__()
        self.camera, self.lidar = CameraPool(), LidarEncoder()
        self.fuser = nn.Sequential(nn.Conv2d(112, 64, 3, 1, 1, bias=False), lid.bn2d(64), nn.ReLU())
        self.head = lid.TinyDetector(k)  # its decoder and heads are used; its encoder parts are not
        self.head.dec_second = lid.Second(64, [32, 64], [1, 1], [1, 2])
        del self.head.linear, self.head.norm, self.head.enc_second, self.head.enc_fpn
        self.seg = nn.Sequential(*conv_bn_relu(64, 64), *conv_bn_relu(64, 64), nn.Conv2d(64, 6, 1))
        # grid_sample grid: output cell centres of [-50, 50] @ 1 m in the [-51.2, 51.2] @ 0.8 m input.
        c = (torch.arange(100) + 0.5 - 50.0) / 51.2  # normalised, align_corners=False
        gx, gy = torch.meshgrid(c, c, indexing="ij")  # (x, y) -> dims (H = x, W = y)
        self.register_buffer("grid", torch.stack([gy, gx], -1).unsqueeze(0))

    def forward(self, images, feats, point_pillar, idx, nx, ny):
        x = self.fuser(torch.cat([self.camera(images), self.lidar(feats, point_pillar, idx, nx, ny)], 1))
        h = self.head
        x = h.dec_fpn(h.dec_second(x))
        seg = self.seg(F.grid_sample(x, self.grid, mode="bilinear", padding_mode="zeros", align_corners=False))
        feat = h.shared_conv(x)
        dense = h.heatmap_head(feat)
        probs = dense.detach().sigmoid()
        probs = probs * (probs == F.max_pool2d(probs, 3, 1, 1))
        top = probs.reshape(-1).topk(h.proposals).indices
        cells, labels = top % (nx * ny), top // (nx * ny)
        flat = feat.reshape(1, feat.shape[1], nx * ny)
        q = flat[0][:, cells].t().unsqueeze(0)
        q = q + h.class_encoding(F.one_hot(labels, h.k).float().t().unsqueeze(0)).transpose(1, 2)
        qpos = torch.stack([(cells // ny).float() + 0.5, (cells % ny).float() + 0.5], -1).unsqueeze(0)
        ar = torch.arange(nx * ny)
        kpos = torch.stack([(ar // ny).float() + 0.5, (ar % ny).float() + 0.5], -1).unsqueeze(0)
        q = h.decoder(q, flat.transpose(1, 2), qpos, kpos)
        outs = [b(q) for b in h.branches]
        code = torch.cat([outs[0] + qpos] + outs[1:5], -1)
        return dense, code, outs[5], seg


def seg_loss(logits, target):
    p = logits.sigmoid()
    loss = -(target * (1 - p) ** 2 * F.logsigmoid(logits) + (1 - target) * p**2 * F.logsigmoid(-logits))
    return loss.mean(dim=(0, 2, 3)).sum()


def load_inputs(d):
    meta = json.load(open(f"{d}/meta.json"))
    P, N, nx, ny, K, G = (meta[k] for k in ["p", "n", "nx", "ny", "k", "g"])
    rd = lambda name, dt: np.fromfile(f"{d}/{name}", dt)
    return dict(
        feats=torch.from_numpy(rd("features.f32", np.float32).reshape(N, 10)),
        point_pillar=torch.from_numpy(rd("point_pillar.u32", np.uint32).astype(np.int64)),
        idx=torch.from_numpy(rd("cells.u32", np.uint32).astype(np.int64)),
        hm_t=torch.from_numpy(rd("heatmap.f32", np.float32).reshape(1, K, nx, ny)),
        gt_code=torch.from_numpy(rd("gt_code.f32", np.float32).reshape(G, 10)),
        gt_labels=torch.from_numpy(rd("gt_labels.u32", np.uint32).astype(np.int64)),
        nx=nx, ny=ny, k=K,
    )


def torch_part(part, inp, steps):
    torch.manual_seed(0)
    nx, ny = inp["nx"], inp["ny"]
    lidar_args = (inp["feats"], inp["point_pillar"], inp["idx"], nx, ny)
    opt = None
    if part == "lidar":
        model = LidarEncoder().train()
        loss_fn = lambda: (model(*lidar_args) ** 2).mean()
    elif part == "camera":
        model = cam.TinyCameraEncoder().train()
        images, r = torch.randn(1, 6, 3, 64, 176), torch.randn(1, 16, 64, 64)
        loss_fn = lambda: (model(images) * r).sum()
    else:
        model = TinyFusion(inp["k"]).train()
        images = torch.randn(1, 6, 3, 64, 176)
        map_t = (torch.rand(1, 6, 100, 100) > 0.8).float()
        code_w = torch.tensor([1.0] * 8 + [0.2, 0.2])
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)

        def loss_fn():
            dense, code, cls, seg = model(images, *lidar_args)
            det = lid.loss_fn(dense, code, cls, inp["hm_t"], inp["gt_code"], inp["gt_labels"], float(nx), code_w)
            return det + seg_loss(seg, map_t)

    fwd, fb, st = [], [], []
    for i in range(steps + 1):
        if i == 1:
            cpu0 = time.process_time()
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        loss = loss_fn()
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        if opt is not None:
            opt.step()
        t3 = time.perf_counter()
        if i > 0:
            fwd.append(t1 - t0), fb.append(t2 - t0), st.append(t3 - t0)
    cpu = 1e3 * (time.process_time() - cpu0) / steps
    params = sum(p.numel() for p in model.parameters())
    med = lambda v: 1e3 * float(np.median(v))
    return dict(fwd_ms=med(fwd), fwd_bwd_ms=med(fb), step_ms=med(st), cpu_step_ms=cpu, params=params)


def rust_part(binary, part, steps, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    out = subprocess.run([binary, "tiny", part, str(steps)], env=env, capture_output=True, text=True, check=True).stdout
    line = [l for l in out.splitlines() if l.startswith("RESULT")][-1]
    kv = dict(re.findall(r"(\w+)=([\w.]+)", line))
    return {k: float(v) for k, v in kv.items() if k.endswith("_ms") or k == "params"}


def uptime():
    return open("/proc/loadavg").read().split()[:3]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rust", required=True)
    ap.add_argument("--inputs", default="target/tiny_lidar_inputs")
    ap.add_argument("--parts", default="lidar,camera,full")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    inp = load_inputs(args.inputs)
    print(f"torch {torch.__version__}, threads {args.threads}, load {uptime()}")
    for part in args.parts.split(","):
        rs, ts = [], []
        for _ in range(args.rounds):
            rs.append(rust_part(args.rust, part, args.steps, args.threads))
            ts.append(torch_part(part, inp, args.steps))
        key = "step_ms"
        r = float(np.median([x[key] for x in rs]))
        t = float(np.median([x[key] for x in ts]))
        rf = float(np.median([x["fwd_ms"] for x in rs]))
        tf = float(np.median([x["fwd_ms"] for x in ts]))
        rc = float(np.median([x["cpu_step_ms"] for x in rs]))
        tc = float(np.median([x["cpu_step_ms"] for x in ts]))
        per_round = ", ".join(f"{a[key] / b[key]:.2f}" for a, b in zip(rs, ts))
        print(
            f"{part}: params rust {int(rs[0]['params'])} torch {ts[0]['params']}; forward rust {rf:.1f} ms torch {tf:.1f} ms; "
            f"training step rust {r:.1f} ms torch {t:.1f} ms; ratio {r / t:.2f} (per round {per_round}); "
            f"CPU time per step rust {rc:.0f} ms torch {tc:.0f} ms, ratio {rc / tc:.2f}; load {uptime()}"
        )


if __name__ == "__main__":
    main()
