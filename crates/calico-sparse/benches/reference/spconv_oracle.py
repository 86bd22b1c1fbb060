"""spconv 2.3.8 run of calico-sparse's parity stack (tests/spconv_parity.rs).

Reads what the test wrote into DIR (meta.json and raw little-endian arrays; weights in calico's
[k0, k1, k2, c_in, c_out] layout), builds SubMConv3d -> SparseConv3d -> SparseInverseConv3d with those
weights, runs the forward and the backward of L = sum(y1*r1) + sum(y2*r2) + sum(y3*r3), and writes the
outputs and gradients back into DIR (weight gradients in calico's layout again).

usage: python spconv_oracle.py DIR
"""
import json
import sys

import numpy as np
import torch
import spconv.pytorch as spconv
from spconv.pytorch import ops as spconv_ops


def cpu_only_backward_fix():
    """spconv 2.3.8's `indice_conv_backward` asks torch for the current CUDA stream before it takes its CPU
    branch (which never uses it), and that raises on a machine without an NVIDIA driver; hand it a null stream."""
    if not torch.cuda.is_available():
        spconv_ops.get_current_stream = lambda: 0


def main(d):
    cpu_only_backward_fix()
    torch.set_num_threads(1)
    meta = json.load(open(f"{d}/meta.json"))
    cin, c1, c2, c3 = meta["channels"]

    def read(name, dtype, cols):
        return torch.from_numpy(np.fromfile(f"{d}/{name}", dtype=dtype).reshape(-1, cols).copy())

    coords = read("coords.i32", np.int32, 4)
    x = read("x.f32", np.float32, cin).requires_grad_()
    subm = spconv.SubMConv3d(cin, c1, 3, bias=True, indice_key="subm1")
    down = spconv.SparseConv3d(c1, c2, 3, stride=2, padding=1, bias=True, indice_key="down")
    up = spconv.SparseInverseConv3d(c2, c3, 3, indice_key="down", bias=True)
    layers = {"subm": subm, "down": down, "up": up}
    with torch.no_grad():
        for name, layer in layers.items():
            ci, co = layer.in_channels, layer.out_channels
            w = np.fromfile(f"{d}/{name}.weight.f32", dtype=np.float32).reshape(3, 3, 3, ci, co)
            # calico [k0, k1, k2, in, out] -> spconv 2.x KRSC [out, k0, k1, k2, in]
            layer.weight.copy_(torch.from_numpy(w).permute(4, 0, 1, 2, 3))
            layer.bias.copy_(torch.from_numpy(np.fromfile(f"{d}/{name}.bias.f32", dtype=np.float32)))
    t = spconv.SparseConvTensor(x, coords, meta["spatial_shape"], meta["batch_size"])
    y1 = subm(t)
    y2 = down(y1)
    y3 = up(y2)
    # r2 is given per output site (calico's sorted order): align it with spconv's own output order.
    r2_sites = read("r2_coords.i32", np.int32, 4).numpy()
    row_of = {tuple(s): i for i, s in enumerate(r2_sites)}
    out2 = y2.indices.numpy()
    order = [row_of[tuple(s)] for s in out2]
    r2 = read("r2.f32", np.float32, c2)[order]
    r1 = read("r1.f32", np.float32, c1)
    r3 = read("r3.f32", np.float32, c3)
    loss = (y1.features * r1).sum() + (y2.features * r2).sum() + (y3.features * r3).sum()
    loss.backward()

    def write(name, t):
        t.detach().contiguous().numpy().astype(np.float32).tofile(f"{d}/out.{name}.f32")

    write("y1", y1.features)
    out2.astype(np.int32).tofile(f"{d}/out.y2_coords.i32")
    write("y2", y2.features)
    write("y3", y3.features)
    write("dx", x.grad)
    for name, layer in layers.items():
        write(f"{name}.weight", layer.weight.grad.permute(1, 2, 3, 4, 0))
        write(f"{name}.bias", layer.bias.grad)
    json.dump({"spconv_weight_shape": list(subm.weight.shape), "algo": str(subm.algo)}, open(f"{d}/out.json", "w"))


if __name__ == "__main__":
    main(sys.argv[1])
