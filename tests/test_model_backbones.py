"""Backend switch, BEV backbone + neck, image backbone + FPN."""
import pytest
import torch

from livip3d import ops, reference
from livip3d.models.backbones import BEVBackbone, BEVNeck, FPN, ImageEncoder
from livip3d.models.backend import ops_for


def test_ops_for_picks_implementations():
    fused, ref = ops_for("fused"), ops_for("reference")
    assert fused.bev_deformable_attention is ops.bev_deformable_attention
    assert ref.bev_deformable_attention is reference.bev_deformable_attention
    assert ref.multi_camera_sample is reference.multi_camera_sample
    expected = ops.multi_camera_sample if hasattr(ops, "multi_camera_sample") else reference.multi_camera_sample
    assert fused.multi_camera_sample is expected
    assert fused.fused_multi_camera == hasattr(ops, "multi_camera_sample")
    with pytest.raises(ValueError, match="backend"):
        ops_for("cuda")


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


def test_ops_for_takes_fused_multi_camera_once_merged(monkeypatch):
    def fused_stand_in(*args, **kwargs):
        return reference.multi_camera_sample(*args, **kwargs)

    monkeypatch.setattr(ops, "multi_camera_sample", fused_stand_in, raising=False)
    chosen = ops_for("fused")
    assert chosen.multi_camera_sample is fused_stand_in and chosen.fused_multi_camera
    assert ops_for("reference").multi_camera_sample is reference.multi_camera_sample
