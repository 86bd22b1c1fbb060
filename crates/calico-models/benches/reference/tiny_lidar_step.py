"""PyTorch reference of one training step of calico-models' tiny LiDAR-only detector, on CPU.

Same network and sizes as `BevFusionConfig::tiny_lidar(10)` (crates/calico-models/src/config.rs):
PillarFeatureNet (10 -> 32, on the real points, per-pillar max) + scatter to 128x128 @ 0.8 m, SECOND [32, 64, 64] layers [1, 1, 1]
strides [1, 2, 2] + SECONDFPN [32]*3 upsample [1, 2, 4], decoder SECOND [32, 64] layers [1, 1]
strides [1, 2] + FPN [32, 32] upsample [1, 2], TransFusion head (hidden 32, 10 classes,
32 proposals, 2 heads, FFN 64, one decoder layer) with the Gaussian focal heatmap loss, sigmoid
focal classification loss and L1 box loss after Hungarian matching, then one AdamW step.

The inputs (decorated pillars, pillar cells, heatmap target, box codes) are the exact tensors the
Rust side used, dumped by `cargo bench -p calico-models --bench lidar_profile -- tiny-train-dump DIR`.
Matching cost: focal class cost 0.15 + BEV L1 0.25 (the IoU3D term of the Rust cost is left out
here; it is a few hundred box pairs on the CPU, well under a millisecond in both).

Usage, from the workspace root (threads: torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "2")))):
  cargo bench -p calico-models --bench lidar_profile -- tiny-train-dump target/tiny_lidar_inputs
  PY=$(bash scripts/ref-venv.sh ref-torch crates/calico-models/benches/reference/requirements.txt)
  "$PY" crates/calico-models/benches/reference/tiny_lidar_step.py target/tiny_lidar_inputs STEPS
"""

import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "2")))
torch.manual_seed(0)


def bn2d(c, eps=1e-3, momentum=0.01):
    return nn.BatchNorm2d(c, eps=eps, momentum=momentum)


class Second(nn.Module):
    def __init__(self, c_in, outs, nums, strides):
        super().__init__()
        self.blocks = nn.ModuleList()
        for c, n, s in zip(outs, nums, strides):
            layers = [nn.Conv2d(c_in, c, 3, s, 1, bias=False), bn2d(c), nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(c, c, 3, 1, 1, bias=False), bn2d(c), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            c_in = c

    def forward(self, x):
        outs = []
        for b in self.blocks:
            x = b(x)
            outs.append(x)
        return outs


class SecondFpn(nn.Module):
    def __init__(self, ins, outs, ups):
        super().__init__()
        self.deblocks = nn.ModuleList(
            nn.Sequential(nn.ConvTranspose2d(i, o, u, u, bias=False), bn2d(o), nn.ReLU()) for i, o, u in zip(ins, outs, ups)
        )

    def forward(self, xs):
        return torch.cat([d(x) for d, x in zip(self.deblocks, xs)], 1)


class PosEmbed(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.position_embedding_head = nn.Sequential(nn.Conv1d(2, d, 1), nn.BatchNorm1d(d), nn.ReLU(), nn.Conv1d(d, d, 1))

    def forward(self, p):  # (b, n, 2) -> (b, n, d)
        return self.position_embedding_head(p.transpose(1, 2)).transpose(1, 2)


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, ffn):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_posembed, self.cross_posembed = PosEmbed(d), PosEmbed(d)

    def forward(self, q, k, qpos, kpos):
        qe, ke = self.self_posembed(qpos), self.cross_posembed(kpos)
        qp = q + qe
        q = self.norm1(q + self.self_attn(qp, qp, qp, need_weights=False)[0])
        kp = k + ke
        q = self.norm2(q + self.multihead_attn(q + qe, kp, kp, need_weights=False)[0])
        return self.norm3(q + self.linear2(F.relu(self.linear1(q))))


class Branch(nn.Module):
    def __init__(self, d, mid, out):
        super().__init__()
        self.net = nn.Sequential(nn.Conv1d(d, mid, 1, bias=False), nn.BatchNorm1d(mid), nn.ReLU(), nn.Conv1d(mid, out, 1))

    def forward(self, x):  # (b, n, d)
        return self.net(x.transpose(1, 2)).transpose(1, 2)


class TinyDetector(nn.Module):
    def __init__(self, k=10, hidden=32, proposals=32):
        super().__init__()
        self.k, self.proposals = k, proposals
        self.linear = nn.Linear(10, 32, bias=False)
        self.norm = nn.BatchNorm1d(32, eps=1e-3, momentum=0.01)
        self.enc_second = Second(32, [32, 64, 64], [1, 1, 1], [1, 2, 2])
        self.enc_fpn = SecondFpn([32, 64, 64], [32, 32, 32], [1, 2, 4])
        self.dec_second = Second(96, [32, 64], [1, 1], [1, 2])
        self.dec_fpn = SecondFpn([32, 64], [32, 32], [1, 2])
        self.shared_conv = nn.Conv2d(64, hidden, 3, 1, 1)
        self.heatmap_head = nn.Sequential(nn.Conv2d(hidden, hidden, 3, 1, 1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(), nn.Conv2d(hidden, k, 3, 1, 1))
        self.class_encoding = nn.Conv1d(k, hidden, 1)
        self.decoder = DecoderLayer(hidden, 2, 64)
        self.branches = nn.ModuleList(Branch(hidden, 32, c) for c in [2, 1, 3, 2, 2, k])

    def forward(self, feats, point_pillar, idx, nx, ny):
        # PFN on the real points only, then a per-pillar max (scatter_reduce "amax").
        h = F.relu(self.norm(self.linear(feats)))  # (n_points, 32)
        p = idx.shape[0]
        index = point_pillar.unsqueeze(1).expand(-1, h.shape[1])
        h = torch.zeros(p, h.shape[1]).scatter_reduce(0, index, h, "amax", include_self=False)  # (p, 32)
        grid = torch.zeros(32, nx * ny).index_add(1, idx, h.t()).reshape(1, 32, nx, ny)
        x = self.enc_fpn(self.enc_second(grid))
        x = self.dec_fpn(self.dec_second(x))
        feat = self.shared_conv(x)
        dense = self.heatmap_head(feat)  # (1, k, nx, ny)
        probs = dense.detach().sigmoid()
        local_max = F.max_pool2d(probs, 3, 1, 1)
        probs = probs * (probs == local_max)
        top = probs.reshape(-1).topk(self.proposals).indices
        cells, labels = top % (nx * ny), top // (nx * ny)
        flat = feat.reshape(1, feat.shape[1], nx * ny)
        q = flat[0][:, cells].t().unsqueeze(0)  # (1, n, h)
        q = q + self.class_encoding(F.one_hot(labels, self.k).float().t().unsqueeze(0)).transpose(1, 2)
        qpos = torch.stack([(cells // ny).float() + 0.5, (cells % ny).float() + 0.5], -1).unsqueeze(0)
        ar = torch.arange(nx * ny)
        kpos = torch.stack([(ar // ny).float() + 0.5, (ar % ny).float() + 0.5], -1).unsqueeze(0)
        q = self.decoder(q, flat.transpose(1, 2), qpos, kpos)
        outs = [b(q) for b in self.branches]
        center = outs[0] + qpos
        code = torch.cat([center] + outs[1:5], -1)  # (1, n, 10)
        return dense, code, outs[5]


def hungarian(cost):
    """Min-cost assignment of the rows of an (n, m) matrix, n <= m (potentials, O(n^2 m))."""
    n, m = cost.shape
    u, v, p, way = np.zeros(n + 1), np.zeros(m + 1), np.zeros(m + 1, int), np.zeros(m + 1, int)
    for i in range(1, n + 1):
        p[0], j0 = i, 0
        minv, used = np.full(m + 1, np.inf), np.zeros(m + 1, bool)
        while True:
            used[j0] = True
            i0, delta, j1 = p[j0], np.inf, 0
            for j in range(1, m + 1):
                if not used[j]:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j], way[j] = cur, j0
                    if minv[j] < delta:
                        delta, j1 = minv[j], j
            for j in range(m + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    return {p[j] - 1: j - 1 for j in range(1, m + 1) if p[j] != 0}  # row -> col


def focal(logits, target, gamma=2.0, alpha=0.25):
    p = logits.sigmoid()
    pos = -alpha * target * (1 - p) ** gamma * F.logsigmoid(logits)
    neg = -(1 - alpha) * (1 - target) * p**gamma * F.logsigmoid(-logits)
    return (pos + neg).sum()


def gaussian_focal(logits, target):
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = target.ge(1 - 1e-6).float()
    loss = -(p.log() * (1 - p) ** 2 * pos + (1 - p).log() * p**2 * (1 - target) ** 4)
    return loss.sum() / max(pos.sum().item(), 1)


def loss_fn(dense, code, cls, hm_t, gt_code, gt_labels, span_cells, code_w):
    with torch.no_grad():
        prob = cls[0].sigmoid()
        pc = prob[:, gt_labels]  # (n, g)
        cls_cost = 0.25 * (1 - pc) ** 2 * -(pc + 1e-12).log() - 0.75 * pc**2 * -(1 - pc + 1e-12).log()
        l1 = (code[0, :, None, :2] - gt_code[None, :, :2]).abs().sum(-1) / span_cells
        cost = (0.15 * cls_cost + 0.25 * l1).T.numpy()  # (g, n): rows = gts
    match = hungarian(cost)
    n, k = cls.shape[1], cls.shape[2]
    cls_t, box_t, box_w = torch.zeros(n, k), torch.zeros(n, 10), torch.zeros(n, 10)
    for g, q in match.items():
        cls_t[q, gt_labels[g]] = 1.0
        box_t[q] = gt_code[g]
        box_w[q] = code_w
    num_pos = max(len(match), 1)
    l_cls = focal(cls[0], cls_t) / num_pos
    l_box = 0.25 * ((code[0] - box_t).abs() * box_w).sum() / num_pos
    return gaussian_focal(dense, hm_t) + l_cls + l_box


def main():
    d, steps = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 5
    meta = json.load(open(f"{d}/meta.json"))
    P, N, nx, ny, K, G = (meta[k] for k in ["p", "n", "nx", "ny", "k", "g"])
    feats = torch.from_numpy(np.fromfile(f"{d}/features.f32", np.float32).reshape(N, 10))
    point_pillar = torch.from_numpy(np.fromfile(f"{d}/point_pillar.u32", np.uint32).astype(np.int64))
    idx = torch.from_numpy(np.fromfile(f"{d}/cells.u32", np.uint32).astype(np.int64))
    hm_t = torch.from_numpy(np.fromfile(f"{d}/heatmap.f32", np.float32).reshape(1, K, nx, ny))
    gt_code = torch.from_numpy(np.fromfile(f"{d}/gt_code.f32", np.float32).reshape(G, 10))
    gt_labels = torch.from_numpy(np.fromfile(f"{d}/gt_labels.u32", np.uint32).astype(np.int64))
    code_w = torch.tensor([1.0] * 8 + [0.2, 0.2])
    model = TinyDetector(K)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    fwd, bwd, stp = [], [], []
    for _ in range(steps + 1):
        t = time.perf_counter()
        dense, code, cls = model(feats, point_pillar, idx, nx, ny)
        loss = loss_fn(dense, code, cls, hm_t, gt_code, gt_labels, float(nx), code_w)
        loss.item()
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        bwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        opt.step()
        stp.append(time.perf_counter() - t)
    med = lambda v: 1e3 * float(np.median(v[1:]))
    nparams = sum(p.numel() for p in model.parameters())
    print(
        f"pytorch {torch.__version__} tiny detector train step: {nparams} parameters; forward+loss {med(fwd):.1f} ms, "
        f"backward {med(bwd):.1f} ms, optimiser {med(stp):.1f} ms, step {med(fwd) + med(bwd) + med(stp):.1f} ms "
        f"(median of {steps}, {torch.get_num_threads()} threads, {P} pillars, {N} points)"
    )


if __name__ == "__main__":
    main()
