"""PyTorch reference of the *tiny* calico camera encoder step, for side-by-side CPU timing.

Same network as `CameraEncoderConfig::tiny()` in calico-models (narrow ResNet-10: basic blocks
[1,1,1,1], base width 16, stages 2..4 -> 32/64/128 ch; GeneralizedLSSFPN -> 32 ch with bilinear
upsampling; LSS with D = 30 bins over [1, 60) m step 2, C = 16, 64x176 images, 8x22 features,
128x128 @ 0.8 m pooled with index_add, 3-conv downsample block -> 16 x 64 x 64), the same 6-camera
rig and the same loss (sum(y * r)). Run it from the workspace root with the pinned environment of
requirements.txt (made on first use in target/py/ref-torch):

    PY=$(bash scripts/ref-venv.sh ref-torch crates/calico-models/benches/reference/requirements.txt)
    "$PY" crates/calico-models/benches/reference/camera_torch.py --threads 2

and compare with `cargo bench -p calico-models --bench camera_profile` (CALICO_PRESET=tiny), whose
"whole encoder" line measures the same thing, in the same shell session.
"""

import argparse
import math
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn(cin, cout, k, s):
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout))


class Basic(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.a = conv_bn(cin, cout, 3, stride)
        self.b = conv_bn(cout, cout, 3, 1)
        self.down = conv_bn(cin, cout, 1, stride) if stride != 1 or cin != cout else None

    def forward(self, x):
        y = self.b(F.relu(self.a(x)))
        return F.relu(y + (self.down(x) if self.down is not None else x))


class TinyResNet(nn.Module):
    def __init__(self, w=16):
        super().__init__()
        self.stem = conv_bn(3, w, 7, 2)
        self.layers = nn.ModuleList([Basic(w, w, 1), Basic(w, 2 * w, 2), Basic(2 * w, 4 * w, 2), Basic(4 * w, 8 * w, 2)])

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.stem(x)), 3, 2, 1)
        outs = []
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i >= 1:
                outs.append(x)
        return outs


class ConvModule(nn.Sequential):
    def __init__(self, cin, cout, k):
        super().__init__(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class GeneralizedLSSFPN(nn.Module):
    def __init__(self, ins=(32, 64, 128), out=32):
        super().__init__()
        n = len(ins)
        self.lat = nn.ModuleList([ConvModule(ins[i] + (ins[i + 1] if i == n - 2 else out), out, 1) for i in range(n - 1)])
        self.fpn = nn.ModuleList([ConvModule(out, out, 3) for _ in range(n - 1)])

    def forward(self, xs):
        xs = list(xs)
        for i in range(len(xs) - 2, -1, -1):
            up = F.interpolate(xs[i + 1], size=xs[i].shape[2:], mode="bilinear", align_corners=False)
            xs[i] = self.fpn[i](self.lat[i](torch.cat([xs[i], up], 1)))
        return xs[0]


def rig_indices(n_cams, h, w, fh, fw, dbound, xb, nx):
    """Voxel index of every frustum point (numpy, as calico's frustum_indices), -> (points,) int64."""
    depths = np.arange(*dbound)
    us = np.linspace(0, w - 1, fw)
    vs = np.linspace(0, h - 1, fh)
    resize = w / 1600.0
    rh = int(900 * resize)
    k_inv = np.linalg.inv(np.array([[1260.0, 0, 800], [0, 1260.0, 450], [0, 0, 1]]))
    dd, vv, uu = np.meshgrid(depths, vs, us, indexing="ij")
    out = []
    for yaw in [0.0, 0.95, -0.95, 1.9, -1.9, math.pi][:n_cams]:
        s, c = math.sin(yaw), math.cos(yaw)
        rot = np.array([[c, 0, -s], [s, 0, c], [0, -1.0, 0]])  # columns right, down, forward
        u0 = uu / resize
        v0 = (vv + (rh - h)) / resize
        pc = np.stack([u0 * dd, v0 * dd, dd], -1) @ k_inv.T
        p = pc @ rot.T + np.array([0.0, 0.5, 1.5])
        ix = np.floor((p[..., 0] - xb[0]) / xb[2])
        iy = np.floor((p[..., 1] - xb[0]) / xb[2])
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < nx) & (p[..., 2] >= -10) & (p[..., 2] < 10)
        out.append(np.where(ok, ix * nx + iy, nx * nx).reshape(-1))
    return torch.from_numpy(np.concatenate(out).astype(np.int64))


class TinyCameraEncoder(nn.Module):
    def __init__(self, n_cams=6):
        super().__init__()
        self.backbone, self.neck = TinyResNet(), GeneralizedLSSFPN()
        self.D, self.C, self.nx = 30, 16, 128
        self.depthnet = nn.Conv2d(32, self.D + self.C, 1)
        c = self.C
        self.downsample = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(True),
            nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(True),
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(True),
        )
        self.idx = rig_indices(n_cams, 64, 176, 8, 22, (1.0, 60.0, 2.0), (-51.2, 51.2, 0.8), self.nx)

    def forward(self, images):
        b, n = images.shape[:2]
        x = self.neck(self.backbone(images.flatten(0, 1)))
        x = self.depthnet(x)
        depth = x[:, : self.D].softmax(1)
        ctx = x[:, self.D :]
        feats = ctx.transpose(0, 1).unsqueeze(2) * depth.unsqueeze(0)  # (C, bn, D, fh, fw)
        feats = feats.reshape(self.C, -1)
        acc = feats.new_zeros(self.C, self.nx * self.nx + 1).index_add_(1, self.idx, feats)
        bev = acc[:, :-1].reshape(self.C, b, self.nx, self.nx).transpose(0, 1)
        return self.downsample(bev)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc = TinyCameraEncoder().train()
    images = torch.randn(1, 6, 3, 64, 176)
    r = torch.randn(1, 16, 64, 64)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, in-grid points {(enc.idx < 128 * 128).sum().item()} of {enc.idx.numel()}")
    fwd, step = [], []
    for rep in range(args.reps + 1):
        enc.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        y = enc(images)
        t1 = time.perf_counter()
        (y * r).sum().backward()
        t2 = time.perf_counter()
        if rep > 0:
            fwd.append(t1 - t0)
            step.append(t2 - t0)
    with torch.no_grad():
        enc.eval()
        t0 = time.perf_counter()
        enc(images)
        ev = time.perf_counter() - t0
    print(f"whole encoder (1 frame = 6 images): forward eval {ev * 1e3:.1f} ms, forward train {np.median(fwd) * 1e3:.1f} ms, "
          f"forward+backward {np.median(step) * 1e3:.1f} ms (median of {args.reps}); output {tuple(y.shape)}")


if __name__ == "__main__":
    main()
