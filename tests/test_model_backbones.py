"""Backend switch, BEV backbone + neck, image backbone + FPN."""
import copy
import pickle

import pytest
import torch
import torch.nn.functional as F

from helpers import devices
from livip3d import ops, reference
from livip3d.models.backbones import BEVBackbone, BEVNeck, FPN, ImageEncoder
from livip3d.models.backend import OpSet, as_opset


def test_opset_picks_implementations():
    fused, ref = OpSet("fused"), OpSet("reference")
    names = ("hard_voxelize", "pillar_features", "pillar_scatter", "pillar_encode", "multi_camera_sample",
             "bev_deformable_attention")
    for name in names:
        assert getattr(fused, name) is getattr(ops, name) and getattr(ref, name) is getattr(reference, name)
    assert fused.fused and not ref.fused and (fused.name, ref.name) == ("fused", "reference")
    with pytest.raises(ValueError, match="backend"):
        OpSet("cuda")


def test_opset_switches_in_place_and_copies_by_name():
    chosen = OpSet("reference")
    chosen.select("fused")
    assert chosen.name == "fused" and chosen.bev_deformable_attention is ops.bev_deformable_attention
    with pytest.raises(ValueError, match="backend"):
        chosen.select("cuda")
    clone = pickle.loads(pickle.dumps(chosen))
    assert clone is not chosen and clone.name == "fused" and clone.pillar_scatter is ops.pillar_scatter
    assert copy.deepcopy(chosen).name == "fused"
    assert as_opset(chosen) is chosen and as_opset("reference").name == "reference"


def test_bev_backbone_neck_shapes_and_channels_last():
    torch.manual_seed(0)
    backbone = BEVBackbone(8, (8, 16, 32), (1, 1, 1))
    neck = BEVNeck((8, 16, 32), (8, 12, 12), (1, 2, 4))
    canvas = torch.randn(2, 8, 32, 32)
    out = neck(backbone(canvas))
    assert out.shape == (2, 32, 16, 16)
    out_cl = neck(backbone(canvas.contiguous(memory_format=torch.channels_last)))
    torch.testing.assert_close(out_cl, out, rtol=1e-4, atol=1e-4)


def test_paper_widths():
    neck = BEVNeck()
    assert neck.out_channels == 256
    assert BEVBackbone().out_channels == (64, 128, 256)


def test_fpn_levels():
    fpn = FPN((4, 8, 16), 8, 4)
    feats = [torch.randn(1, 4, 16, 24), torch.randn(1, 8, 8, 12), torch.randn(1, 16, 4, 6)]
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(1, 8, 16, 24), (1, 8, 8, 12), (1, 8, 4, 6), (1, 8, 2, 3)]


def test_image_encoder_small_strides_and_padding():
    encoder = ImageEncoder("small", out_channels=16, widths=(8, 16, 16), stem=8)
    levels, padded = encoder(torch.rand(1, 2, 3, 90, 150))
    assert padded == (96, 160)
    assert [tuple(lvl.shape) for lvl in levels] == [(1, 2, 16, 12, 20), (1, 2, 16, 6, 10), (1, 2, 16, 3, 5),
                                                    (1, 2, 16, 2, 3)]
    with pytest.raises(ValueError, match="images"):
        encoder(torch.rand(2, 3, 96, 160))


def test_resnet50_backbone_when_torchvision():
    pytest.importorskip("torchvision")
    encoder = ImageEncoder("resnet50", out_channels=32)
    levels, _ = encoder(torch.rand(1, 1, 3, 64, 64))
    assert [tuple(lvl.shape[-2:]) for lvl in levels] == [(8, 8), (4, 4), (2, 2), (1, 1)]


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("pad", [(0, 0), (28, 0), (0, 16), (28, 16)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_normalize_and_pad_is_the_plain_ops_bitwise(device, channels_last, pad, dtype):
    from livip3d.models.backbones import normalize_and_pad

    images = torch.rand(4, 3, 36, 50, device=device).to(dtype)
    images[1, 2, 3, 4] = float("nan")
    mean = torch.tensor([0.485, 0.456, 0.406], device=device).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225], device=device).view(1, 3, 1, 1)
    want = F.pad((images - mean.to(dtype)) / std.to(dtype), (0, pad[1], 0, pad[0]))
    got = normalize_and_pad(images, mean, std, *pad, channels_last)
    assert torch.equal(got.isnan(), want.isnan()) and torch.equal(got.nan_to_num(), want.nan_to_num())
    assert got.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    leaf = images.clone().requires_grad_(dtype != torch.bfloat16)
    if leaf.requires_grad:  # the plain ops, so that a gradient reaches the images
        normalize_and_pad(leaf, mean, std, *pad, channels_last).nan_to_num().sum().backward()
        assert leaf.grad is not None
