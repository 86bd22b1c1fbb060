#!/usr/bin/env python3
"""Converts a PyTorch checkpoint (`.pth`) into the safetensors state dict `camera.backbone_init` reads.

Usage: pth_to_safetensors.py IN.pth OUT.safetensors

Takes the `state_dict` or `model` sub-dict when the checkpoint has one (mmdet, timm training checkpoints),
else the checkpoint itself (torchvision, timm release weights); keeps the tensors only, made contiguous (a
safetensors file stores plain buffers). Needs `torch` and `safetensors` (`pip install torch safetensors`).
For example, torchvision's ImageNet ResNet-50:

    python -c "import torch, torchvision; torch.save(torchvision.models.resnet50(weights='IMAGENET1K_V2').state_dict(), 'r50.pth')"
    python scripts/pth_to_safetensors.py r50.pth r50.safetensors
"""

import sys

import torch
from safetensors.torch import save_file


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    src, dst = sys.argv[1], sys.argv[2]
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(ckpt, dict) and isinstance(ckpt.get(key), dict):
            ckpt = ckpt[key]
            break
    tensors = {k: v.detach().clone().contiguous() for k, v in ckpt.items() if isinstance(v, torch.Tensor)}
    skipped = sorted(k for k, v in ckpt.items() if not isinstance(v, torch.Tensor))
    save_file(tensors, dst)
    print(f"{dst}: {len(tensors)} tensors" + (f" (skipped non-tensors: {', '.join(skipped)})" if skipped else ""))


if __name__ == "__main__":
    main()
