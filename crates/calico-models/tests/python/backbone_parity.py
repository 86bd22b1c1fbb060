"""Reference features of torchvision ResNet-18/50, torchvision Swin-T and timm Swin-T for backbone_parity.rs.

Usage: backbone_parity.py OUT_DIR

For every case it builds the reference model with seeded random weights (BatchNorm running statistics set
from a few training batches, then perturbed, so that eval mode differs from train mode; LayerNorm affines,
biases and relative-position tables perturbed so that none is at its trivial init), saves its state dict as
`<case>.safetensors` and the seeded images and the multi-scale features calico's backbone returns as
`<case>.io.safetensors` (`images`, `eval.<i>`, and for the ResNets `train.<i>`: batch statistics), NCHW,
computed in float64 (stored as float32).

- ResNet (`resnet18`, `resnet50`, 2 x 3 x 224 x 224): the outputs of layer2..layer4 (calico's
  `out_indices = [1, 2, 3]`).
- Swin (`tv_swin_t` at 1 x 3 x 256 x 704, BEVFusion's size; `timm_swin_t` at 1 x 3 x 448 x 448): the outputs
  of stages 1..3, each through mmdet's output LayerNorm: an identity-affine one for stages 1 and 2 (the
  ImageNet models have none; calico keeps its `norm1`/`norm2` at init) and the model's final `norm` for
  stage 3. Eval only: Swin has no BatchNorm, and train mode differs by the random stochastic depth alone.
"""

import sys
from pathlib import Path

import numpy as np
import timm
import torch
import torch.nn.functional as F
import torchvision
from safetensors.torch import save_file


def perturb(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Moves every LayerNorm/BatchNorm affine, every bias and every relative-position table off its init."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if isinstance(dict(model.named_modules()).get(name.rsplit(".", 1)[0]), (torch.nn.LayerNorm, torch.nn.BatchNorm2d)):
                if name.endswith("weight"):
                    p.copy_(1.0 + 0.2 * noise)
                else:
                    p.copy_(0.1 * noise)
            elif name.endswith("bias"):
                p.add_(0.05 * noise)
            elif name.endswith("relative_position_bias_table"):
                p.copy_(0.5 * noise)


def set_bn_stats(model: torch.nn.Module, shape, gen: torch.Generator) -> None:
    """Running statistics from 3 training batches (cumulative average), then perturbed."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(shape, generator=gen))
        for m in bns:
            m.momentum = 0.1
            std = m.running_var.sqrt()
            m.running_mean.add_(0.2 * std * torch.randn(m.running_mean.shape, generator=gen))
            m.running_var.mul_(torch.empty(m.running_var.shape).uniform_(0.7, 1.4, generator=gen))


def resnet_features(model, x):
    x = model.maxpool(model.relu(model.bn1(model.conv1(x))))
    x = model.layer1(x)
    outs = []
    for layer in (model.layer2, model.layer3, model.layer4):
        x = layer(x)
        outs.append(x)
    return outs


def stage_norms(stages, final_norm):
    """NHWC stage outputs -> NCHW through mmdet's output norms (identity affine, then the final norm)."""
    outs = [F.layer_norm(s, (s.shape[-1],), eps=1e-5) for s in stages[:-1]] + [final_norm(stages[-1])]
    return [o.permute(0, 3, 1, 2).contiguous() for o in outs]


def tv_swin_features(model, x):
    x = model.features[0](x)
    stages = []
    for k in range(1, 8):
        x = model.features[k](x)
        if k in (3, 5, 7):
            stages.append(x)
    return stage_norms(stages, model.norm)


def timm_swin_features(model, x):
    x = model.patch_embed(x)
    stages = []
    for i, layer in enumerate(model.layers):
        x = layer(x)
        if i >= 1:
            stages.append(x)
    return stage_norms(stages, model.norm)


def save_case(out: Path, name: str, model, images, features, bn: bool) -> None:
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(out / f"{name}.safetensors"))
    io = {"images": images.contiguous()}
    # The reference runs in float64 on the float32 weights and images (exactly representable), so the
    # comparison measures calico's float32 error alone, not the sum of two float32 errors.
    model = model.double()
    x = images.double()
    model.eval()
    with torch.no_grad():
        for i, f in enumerate(features(model, x)):
            io[f"eval.{i}"] = f.float().contiguous()
        if bn:
            model.train()
            for i, f in enumerate(features(model, x)):
                io[f"train.{i}"] = f.float().contiguous()
    save_file(io, str(out / f"{name}.io.safetensors"))
    print(name, {k: list(v.shape) for k, v in io.items()})


def main() -> None:
    out = Path(sys.argv[1])
    torch.manual_seed(0)
    np.random.seed(0)
    gen = torch.Generator().manual_seed(1234)
    for name, ctor in (("resnet18", torchvision.models.resnet18), ("resnet50", torchvision.models.resnet50)):
        model = ctor(weights=None)
        perturb(model, gen)
        shape = (2, 3, 224, 224)
        set_bn_stats(model, shape, gen)
        images = torch.randn(shape, generator=gen)
        save_case(out, name, model, images, resnet_features, bn=True)

    model = torchvision.models.swin_t(weights=None)
    perturb(model, gen)
    images = torch.randn((1, 3, 256, 704), generator=gen)
    save_case(out, "tv_swin_t", model, images, tv_swin_features, bn=False)

    # timm rolls before it pads (mmdet and torchvision pad, then roll), and shrinks the window / skips the
    # shift where a stage map is no larger than the window: 448 x 448 needs neither (stage maps 112, 56, 28,
    # 14, all multiples of 7 and larger than 7).
    model = timm.create_model(
        "swin_tiny_patch4_window7_224", pretrained=False, img_size=(448, 448), drop_path_rate=0.0
    )
    perturb(model, gen)
    images = torch.randn((1, 3, 448, 448), generator=gen)
    save_case(out, "timm_swin_t", model, images, timm_swin_features, bn=False)


if __name__ == "__main__":
    main()
