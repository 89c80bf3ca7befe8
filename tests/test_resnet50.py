"""The ResNet-50 image backbone: the built-in copy (used when torchvision is absent) has
torchvision's architecture, strides and parameter names."""
import builtins

import pytest
import torch

from livip3d.models.backbones import ImageEncoder, ResNet50Backbone

# torchvision.models.resnet50(): 25,557,032 parameters, of which fc holds 2048 * 1000 + 1000.
TRUNK_PARAMETERS = 25_557_032 - 2_049_000


def _hide_torchvision(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "torchvision" or name.startswith("torchvision."):
            raise ImportError("no torchvision")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_builtin_parameter_count_and_layout():
    net = ResNet50Backbone(source="builtin")
    assert net.source == "builtin"
    assert sum(p.numel() for p in net.parameters()) == TRUNK_PARAMETERS
    blocks = [len(net.stem[4])] + [len(stage) for stage in net.stages]
    assert blocks == [3, 4, 6, 3]
    keys = net.state_dict()
    # 53 convs and 53 BNs (weight, bias, running mean / var, num_batches_tracked): torchvision's 320 minus fc
    assert len(keys) == 53 + 53 * 5
    assert tuple(keys["stem.0.weight"].shape) == (64, 3, 7, 7)
    assert tuple(keys["stem.4.0.downsample.0.weight"].shape) == (256, 64, 1, 1)
    assert tuple(keys["stages.0.0.conv2.weight"].shape) == (128, 128, 3, 3)  # v1.5: stride on the 3x3
    assert net.stages[0][0].conv2.stride == (2, 2) and net.stages[0][0].conv1.stride == (1, 1)
    assert tuple(keys["stages.2.2.conv3.weight"].shape) == (2048, 512, 1, 1)


def test_builtin_strides_and_channels():
    torch.manual_seed(0)
    net = ResNet50Backbone(source="builtin").eval()
    with torch.no_grad():
        outs = net(torch.rand(1, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(1, 512, 8, 12), (1, 1024, 4, 6), (1, 2048, 2, 3)]
    assert all(torch.isfinite(o).all() for o in outs)


def test_fallback_without_torchvision(monkeypatch):
    _hide_torchvision(monkeypatch)
    assert ResNet50Backbone().source == "builtin"
    with pytest.raises(ImportError, match="torchvision"):
        ResNet50Backbone(source="torchvision")
    with pytest.raises(ValueError, match="source"):
        ResNet50Backbone(source="timm")


def test_image_encoder_resnet50_feeds_fpn(monkeypatch):
    _hide_torchvision(monkeypatch)
    encoder = ImageEncoder("resnet50", out_channels=32).eval()
    with torch.no_grad():
        levels, padded = encoder(torch.rand(1, 2, 3, 60, 90))
    assert padded == (64, 96)
    assert [tuple(lvl.shape) for lvl in levels] == [(1, 2, 32, 8, 12), (1, 2, 32, 4, 6), (1, 2, 32, 2, 3),
                                                    (1, 2, 32, 1, 2)]


def test_builtin_matches_torchvision_state_dict():
    pytest.importorskip("torchvision")
    builtin = ResNet50Backbone(source="builtin").state_dict()
    vision = ResNet50Backbone(source="torchvision").state_dict()
    assert list(builtin) == list(vision)
    assert all(builtin[k].shape == vision[k].shape and builtin[k].dtype == vision[k].dtype for k in builtin)
    # and the same function: torchvision's weights loaded into the built-in copy give its outputs
    a, b = ResNet50Backbone(source="builtin").eval(), ResNet50Backbone(source="torchvision").eval()
    a.load_state_dict(b.state_dict())
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for got, want in zip(a(x), b(x)):
            torch.testing.assert_close(got, want)
