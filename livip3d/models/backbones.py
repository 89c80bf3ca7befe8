"""Backbones and necks: the LiDAR BEV backbone + neck of docs/design.md §12.1 and the image backbone + FPN.

All modules are plain convolutions, BatchNorm and ReLU, so they run unchanged on
``torch.channels_last`` inputs (nothing reshapes or views the feature maps).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BEVBackbone", "BEVNeck", "Bottleneck", "FPN", "SmallImageBackbone", "ResNet50Backbone", "ImageEncoder",
           "build_image_backbone", "normalize_and_pad"]


def _conv_bn_relu(in_channels: int, out_channels: int, stride: int, eps: float = 1e-3) -> list[nn.Module]:
    return [nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(out_channels, eps=eps, momentum=0.01), nn.ReLU(inplace=True)]


class BEVBackbone(nn.Module):
    """SECOND-style BEV backbone (docs/design.md §12.1): stages of 3x3 conv (no bias) + BN(eps 1e-3) + ReLU.

    Stage i starts with one conv of stride ``strides[i]`` to ``out_channels[i]`` and adds
    ``blocks[i]`` stride-1 convs (mmdet3d's ``layer_nums`` meaning).

    Input: (B, in_channels, H, W) pillar canvas. Output: a list of the stage outputs, stage i of
    shape (B, out_channels[i], H / prod(strides[:i+1]), W / ...).
    """

    def __init__(self, in_channels: int = 64, out_channels: Sequence[int] = (64, 128, 256),
                 blocks: Sequence[int] = (2, 4, 4), strides: Sequence[int] = (2, 2, 2)) -> None:
        super().__init__()
        if not len(out_channels) == len(blocks) == len(strides):
            raise ValueError(f"out_channels, blocks and strides must have one entry per stage, got "
                             f"{tuple(out_channels)}, {tuple(blocks)}, {tuple(strides)}")
        stages = []
        previous = in_channels
        for width, count, stride in zip(out_channels, blocks, strides):
            layers = _conv_bn_relu(previous, width, stride)
            for _ in range(count):
                layers += _conv_bn_relu(width, width, 1)
            stages.append(nn.Sequential(*layers))
            previous = width
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(out_channels)

    def forward(self, canvas: torch.Tensor) -> list[torch.Tensor]:
        outputs = []
        x = canvas
        for stage in self.stages:
            x = stage(x)
            outputs.append(x)
        return outputs


class BEVNeck(nn.Module):
    """SECOND FPN neck (docs/design.md §12.1): per stage a ConvTranspose2d (kernel = stride, no bias) + BN + ReLU
    to a common resolution, concatenated along channels.

    Input: the `BEVBackbone` outputs. Output: (B, sum(out_channels), H', W'), H' = the first stage's
    height times ``upsample_strides[0]`` (paper: 256 channels at 256 x 256, 0.4 m cells).
    """

    def __init__(self, in_channels: Sequence[int] = (64, 128, 256), out_channels: Sequence[int] = (64, 96, 96),
                 upsample_strides: Sequence[int] = (1, 2, 4)) -> None:
        super().__init__()
        if not len(in_channels) == len(out_channels) == len(upsample_strides):
            raise ValueError("in_channels, out_channels and upsample_strides must have one entry per stage")
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.ConvTranspose2d(cin, cout, stride, stride=stride, bias=False),
                          nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True))
            for cin, cout, stride in zip(in_channels, out_channels, upsample_strides))
        self.out_channels = sum(out_channels)

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.cat([block(x) for block, x in zip(self.blocks, features)], dim=1)


class FPN(nn.Module):
    """Feature pyramid: 1x1 laterals, top-down nearest upsampling and add, 3x3 output convs, and
    extra levels by stride-2 3x3 convs on the last output (mmdet ``add_extra_convs='on_output'``).

    Input: C_i maps (N, in_channels[i], H_i, W_i), finest first. Output: ``num_outs`` maps
    (N, out_channels, H_l, W_l), finest first.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int = 256, num_outs: int = 4) -> None:
        super().__init__()
        if num_outs < len(in_channels):
            raise ValueError(f"num_outs = {num_outs} is fewer than the {len(in_channels)} input levels")
        self.laterals = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.outputs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        self.extras = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)
                                    for _ in range(num_outs - len(in_channels)))

    def forward(self, features: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [conv(x) for conv, x in zip(self.laterals, features)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                              mode="nearest")
        outs = [conv(x) for conv, x in zip(self.outputs, laterals)]
        for i, conv in enumerate(self.extras):
            outs.append(conv(outs[-1] if i == 0 else F.relu(outs[-1])))
        return outs


class _StagedBackbone(nn.Module):
    """An image trunk as `stem` then `stages` (an nn.ModuleList): returns every stage's output."""

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(images)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class SmallImageBackbone(_StagedBackbone):
    """A small CNN for CPU runs: a stride-4 stem, then stages at strides 8, 16, 32 (widths
    ``widths``), each conv-BN-ReLU twice. Output: 3 maps at strides 8/16/32, finest first."""

    def __init__(self, widths: Sequence[int] = (32, 64, 128), stem: int = 16) -> None:
        super().__init__()
        self.stem = nn.Sequential(*_conv_bn_relu(3, stem, 2, 1e-5), *_conv_bn_relu(stem, stem, 2, 1e-5))
        stages, previous = [], stem
        for width in widths:
            stages.append(nn.Sequential(*_conv_bn_relu(previous, width, 2, 1e-5), *_conv_bn_relu(width, width, 1, 1e-5)))
            previous = width
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(widths)


class Bottleneck(nn.Module):
    """torchvision's ResNet bottleneck (v1.5: the stride sits on the 3x3 conv): 1x1 -> 3x3 -> 1x1
    (expansion 4), BN after each conv, ReLU, identity or 1x1-conv + BN shortcut. Attribute names
    are torchvision's (conv1, bn1, conv2, bn2, conv3, bn3, relu, downsample), so state_dicts match."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        width = planes
        self.conv1 = nn.Conv2d(inplanes, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class _BuiltinResNet50(nn.Module):
    """The torchvision ResNet-50 architecture without its classifier, in plain torch (for machines
    without torchvision): conv1 7x7/2 (64) + bn1 + relu + maxpool 3x3/2, then layer1..layer4 of
    [3, 4, 6, 3] bottlenecks of widths 64/128/256/512 (outputs 256/512/1024/2048). Initialised as
    torchvision does (Kaiming normal fan-out for convs, BN weight 1 and bias 0); no weights loaded."""

    def __init__(self, layers: Sequence[int] = (3, 4, 6, 3)) -> None:
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, layers[0], 1)
        self.layer2 = self._make_layer(128, layers[1], 2)
        self.layer3 = self._make_layer(256, layers[2], 2)
        self.layer4 = self._make_layer(512, layers[3], 2)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, planes: int, blocks: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * Bottleneck.expansion:
            downsample = nn.Sequential(nn.Conv2d(self.inplanes, planes * Bottleneck.expansion, 1, stride=stride,
                                                 bias=False),
                                       nn.BatchNorm2d(planes * Bottleneck.expansion))
        layers = [Bottleneck(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * Bottleneck.expansion
        layers += [Bottleneck(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)


def _resnet50_trunk(source: str) -> nn.Module:
    """A randomly initialised ResNet-50 with conv1 .. layer4 attributes: torchvision's when
    ``source`` is "torchvision", the built-in copy when "builtin", torchvision's if importable
    else the built-in one when "auto"."""
    if source not in ("auto", "torchvision", "builtin"):
        raise ValueError(f"resnet50 source must be 'auto', 'torchvision' or 'builtin', got {source!r}")
    if source != "builtin":
        try:
            import torchvision
        except ImportError as error:  # optional extra: fall back to the built-in copy
            if source == "torchvision":
                raise ImportError("resnet50 source='torchvision' needs torchvision installed") from error
        else:
            return torchvision.models.resnet50(weights=None)
    return _BuiltinResNet50()


class ResNet50Backbone(_StagedBackbone):
    """ResNet-50 trunk (random init, no weights downloaded), C3..C5 at strides 8/16/32 with
    512/1024/2048 channels (23.5M parameters). torchvision's network when torchvision is installed,
    else a built-in copy of the same architecture (same modules, parameter names and shapes);
    ``source`` ("auto", "torchvision", "builtin") forces one. ``self.source`` says which was used.

    Layout (the same either way): ``stem`` = conv1, bn1, relu, maxpool, layer1 (stride 4, 256
    channels); ``stages`` = layer2, layer3, layer4."""

    def __init__(self, source: str = "auto") -> None:
        super().__init__()
        net = _resnet50_trunk(source)
        self.source = "builtin" if isinstance(net, _BuiltinResNet50) else "torchvision"
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)
        self.stages = nn.ModuleList([net.layer2, net.layer3, net.layer4])
        self.out_channels = (512, 1024, 2048)


def build_image_backbone(name: str, **kwargs) -> nn.Module:
    """"small" (`SmallImageBackbone`, kwargs passed on) or "resnet50" (`ResNet50Backbone`; kwarg
    ``source``: "auto" (torchvision when installed, else the built-in copy), "torchvision", "builtin")."""
    if name == "small":
        return SmallImageBackbone(**kwargs)
    if name == "resnet50":
        return ResNet50Backbone(**kwargs)
    raise ValueError(f"image backbone must be 'small' or 'resnet50', got {name!r}")


class ImageEncoder(nn.Module):
    """Multi-camera image features: backbone + FPN, L levels at strides 8/16/32/64.

    Input: (B, Ncam, 3, H, W) images in [0, 1]; they are normalized per channel and zero padded at
    the bottom/right to a multiple of ``pad_divisor`` (paper: 900 -> 928). Output: L tensors
    (B, Ncam, C, H_l, W_l) (paper: 116x200, 58x100, 29x50, 15x25 with C = 256), and the padded
    (H, W).
    """

    def __init__(self, backbone: str = "small", out_channels: int = 256, num_levels: int = 4,
                 pad_divisor: int = 32, **backbone_kwargs) -> None:
        super().__init__()
        self.backbone = build_image_backbone(backbone, **backbone_kwargs)
        self.neck = FPN(self.backbone.out_channels, out_channels, num_levels)
        self.pad_divisor = pad_divisor
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor, channels_last: bool = False) -> tuple[list[torch.Tensor], tuple[int, int]]:
        """channels_last: run the backbone and FPN on ``torch.channels_last`` maps (the levels are
        then views of (B * Ncam, C, H_l, W_l) channels-last tensors)."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, Ncam, 3, H, W), got shape {tuple(images.shape)}")
        batch, cams, _, height, width = images.shape
        pad_h = -height % self.pad_divisor
        pad_w = -width % self.pad_divisor
        x = normalize_and_pad(images.reshape(batch * cams, 3, height, width), self.mean, self.std, pad_h, pad_w,
                              channels_last)
        levels = self.neck(self.backbone(x))
        return [lvl.reshape(batch, cams, *lvl.shape[1:]) for lvl in levels], (height + pad_h, width + pad_w)


def normalize_and_pad(images: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, pad_h: int, pad_w: int,
                      channels_last: bool) -> torch.Tensor:
    """``F.pad((images - mean) / std, (0, pad_w, 0, pad_h))`` in the memory format asked for,
    bitwise the same, written straight into the padded output: two passes over the images (the
    subtraction into the output's interior, the division in place) and the padding strips
    zeroed, instead of four full passes (subtract, divide, pad, layout). images (N, 3, H, W);
    mean, std (1, 3, 1, 1). With autograd on for images that need a gradient, the plain ops."""
    mean, std = mean.to(images.dtype), std.to(images.dtype)
    if images.requires_grad and torch.is_grad_enabled():  # out= arguments do not record a graph
        x = F.pad((images - mean) / std, (0, pad_w, 0, pad_h))
        return x.contiguous(memory_format=torch.channels_last) if channels_last else x
    n, c, height, width = images.shape
    layout = torch.channels_last if channels_last else torch.contiguous_format
    out = torch.empty((n, c, height + pad_h, width + pad_w), dtype=images.dtype, device=images.device,
                      memory_format=layout)
    if pad_h:
        out[:, :, height:].zero_()
    if pad_w:
        out[:, :, :height, width:].zero_()
    interior = out[:, :, :height, :width]
    torch.sub(images, mean, out=interior)
    interior.div_(std)
    return out
