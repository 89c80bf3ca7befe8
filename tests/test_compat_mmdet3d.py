"""livip3d.compat.mmdet3d against the real upstream code: mmdet3d 1.4's own
``voxel_encoders/pillar_encoder.py``, ``voxel_encoders/utils.py`` and
``middle_encoders/pillar_scatter.py``, loaded from the installed mmdet3d package files (nothing of
theirs is copied here), with small stand-ins for the mmcv pieces they import (mmcv has no wheel
for this torch): ``mmcv.cnn.build_norm_layer`` (BN1d) and ``mmcv.ops.DynamicScatter`` (unused by
these classes), and a stand-in ``mmdet3d.registry`` (the real one imports mmcv and mmdet).

Needs ``pip install mmengine`` and ``pip install --no-deps mmdet3d==1.4.0``; skipped otherwise.
"""
from __future__ import annotations

import copy
import importlib.util
import math
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn as nn

from helpers import devices
from livip3d import ops
from livip3d.data.synthetic import random_points

mmengine = pytest.importorskip("mmengine", reason="mmengine is not installed (pip install mmengine)")
_MMDET3D = importlib.util.find_spec("mmdet3d")
if _MMDET3D is None:
    pytest.skip("mmdet3d is not installed (pip install --no-deps mmdet3d==1.4.0)", allow_module_level=True)

from livip3d.compat import mmdet3d as compat  # noqa: E402  (after the skips: it needs mmengine)

ROOT = Path(_MMDET3D.submodule_search_locations[0])


# ------------------------------------------------------------------------ upstream, as shipped
def _build_norm_layer(cfg, num_features, postfix=""):
    """mmcv's build_norm_layer for the 1-D batch norms of mmdet3d's pillar configs."""
    cfg = dict(cfg)
    kind = cfg.pop("type")
    requires_grad = cfg.pop("requires_grad", True)
    if kind not in ("BN1d", "naiveSyncBN1d"):
        raise NotImplementedError(kind)
    layer = nn.BatchNorm1d(num_features, **cfg)
    for p in layer.parameters():
        p.requires_grad = requires_grad
    return f"bn{postfix}", layer


def _load_upstream():
    stand_ins = {
        "mmcv": types.ModuleType("mmcv"),
        "mmcv.cnn": types.ModuleType("mmcv.cnn"),
        "mmcv.ops": types.ModuleType("mmcv.ops"),
        "mmdet3d": types.ModuleType("mmdet3d"),
        "mmdet3d.registry": types.ModuleType("mmdet3d.registry"),
    }
    stand_ins["mmcv.cnn"].build_norm_layer = _build_norm_layer
    stand_ins["mmcv.ops"].DynamicScatter = type("DynamicScatter", (nn.Module,), {})  # compiled; unused here
    stand_ins["mmdet3d"].__path__ = []
    stand_ins["mmdet3d.registry"].MODELS = mmengine.registry.Registry("upstream mmdet3d models (test)")
    saved = {name: sys.modules.get(name) for name in stand_ins}
    sys.modules.update(stand_ins)
    loaded = {}
    try:
        for package, files in (("voxel_encoders", ("utils", "pillar_encoder")), ("middle_encoders", ("pillar_scatter",))):
            name = f"_upstream_mmdet3d.{package}"
            pkg = types.ModuleType(name)
            pkg.__path__ = [str(ROOT / "models" / package)]
            sys.modules.setdefault("_upstream_mmdet3d", types.ModuleType("_upstream_mmdet3d")).__path__ = []
            sys.modules[name] = pkg
            for file in files:
                spec = importlib.util.spec_from_file_location(f"{name}.{file}", ROOT / "models" / package / f"{file}.py")
                module = importlib.util.module_from_spec(spec)
                sys.modules[spec.name] = module
                spec.loader.exec_module(module)
                loaded[file] = module
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return loaded


UPSTREAM = _load_upstream()
UpstreamPFN = UPSTREAM["pillar_encoder"].PillarFeatureNet
UpstreamScatter = UPSTREAM["pillar_scatter"].PointPillarsScatter

KITTI_RANGE = [0, -39.68, -3, 69.12, 39.68, 1]
NUS_RANGE = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
# (constructor, max_num_points) of mmdet3d's configs that use PillarFeatureNet
# (configs/_base_/models/pointpillars_hv_secfpn_kitti.py, centerpoint_pillar02_second_secfpn_nus.py
# with the nuScenes range its centerpoint_pillar02 configs set), a nuScenes PointPillars-shaped
# one (mmdet3d's own nuScenes PointPillars uses HardVFE), and the other options, for coverage.
CONFIGS = {
    "pointpillars_kitti": (dict(in_channels=4, feat_channels=[64], with_distance=False, voxel_size=[0.16, 0.16, 4],
                                point_cloud_range=KITTI_RANGE), 32),
    "centerpoint_pillar_nus": (dict(in_channels=5, feat_channels=[64], with_distance=False, voxel_size=(0.2, 0.2, 8),
                                    norm_cfg=dict(type="BN1d", eps=1e-3, momentum=0.01), legacy=False,
                                    point_cloud_range=NUS_RANGE), 20),
    "pointpillars_nus_shape": (dict(in_channels=5, feat_channels=[64], voxel_size=(0.2, 0.2, 8),
                                    point_cloud_range=NUS_RANGE), 20),
    "distance": (dict(in_channels=4, feat_channels=[32], with_distance=True, legacy=False,
                      voxel_size=[0.16, 0.16, 4], point_cloud_range=KITTI_RANGE), 32),
    "legacy_distance": (dict(in_channels=4, feat_channels=[32], with_distance=True, voxel_size=[0.16, 0.16, 4],
                             point_cloud_range=KITTI_RANGE), 32),
    "no_cluster_center": (dict(in_channels=4, feat_channels=[32], with_cluster_center=False,
                               voxel_size=[0.16, 0.16, 4], point_cloud_range=KITTI_RANGE), 32),
    "no_voxel_center_distance": (dict(in_channels=5, feat_channels=[32], with_voxel_center=False, with_distance=True,
                                      voxel_size=(0.2, 0.2, 8), point_cloud_range=NUS_RANGE), 20),
    "two_layers": (dict(in_channels=4, feat_channels=[32, 64], voxel_size=[0.16, 0.16, 4],
                        point_cloud_range=KITTI_RANGE), 32),
    "two_layers_avg": (dict(in_channels=5, feat_channels=[16, 32], mode="avg", legacy=False, voxel_size=(0.2, 0.2, 8),
                            point_cloud_range=NUS_RANGE), 20),
    "avg": (dict(in_channels=4, feat_channels=[32], mode="avg", voxel_size=[0.16, 0.16, 4],
                 point_cloud_range=KITTI_RANGE), 32),
}
FUSED_EXPECTED = {name: name != "legacy_distance" for name in CONFIGS}


def _grid(cfg):
    size, pcr = cfg["voxel_size"], cfg["point_cloud_range"]
    return (round((pcr[4] - pcr[1]) / size[1]), round((pcr[3] - pcr[0]) / size[0]))  # (ny, nx)


def _clouds(cfg, seed, n=(2500, 1800)):
    """Two clouds, dense enough that some pillars fill up; intensities and times as channels."""
    pcr, size = cfg["point_cloud_range"], cfg["voxel_size"]
    box = (pcr[0], pcr[1], pcr[2], pcr[0] + 40 * size[0], pcr[1] + 30 * size[1], pcr[5])  # a corner of 40 x 30 pillars
    clouds = []
    for i, count in enumerate(n):
        parts = [random_points(count, box, num_features=cfg["in_channels"], seed=seed + i)]
        for j in range(3):  # three pillars with more points than max_num_points
            lo_x, lo_y = pcr[0] + (5 + 7 * j) * size[0], pcr[1] + (4 + 5 * j) * size[1]
            cell = (lo_x + 0.1 * size[0], lo_y + 0.1 * size[1], pcr[2], lo_x + 0.9 * size[0], lo_y + 0.9 * size[1], pcr[5])
            parts.append(random_points(70, cell, num_features=cfg["in_channels"], seed=seed + 10 * i + j + 100))
        clouds.append(torch.cat(parts))
    return clouds


def _voxels(cfg, max_points, seed, dtype=torch.float64):
    clouds = [c.to(dtype) for c in _clouds(cfg, seed)]
    voxels, coors, num_points = ops.hard_voxelize(clouds, cfg["voxel_size"], cfg["point_cloud_range"], max_points,
                                                  20000)
    return voxels, coors, num_points


def _randomize(module, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64) * (0.3 if "linear" in name else 0.2)
                    + (1.0 if name.endswith("norm.weight") else 0.0))
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=gen, dtype=torch.float64))
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=gen, dtype=torch.float64) + 0.5)
    return module


def _pair(cfg, seed=0, dtype=torch.float64):
    theirs = _randomize(UpstreamPFN(**copy.deepcopy(cfg)), seed).to(dtype)
    ours = compat.PillarFeatureNet(**copy.deepcopy(cfg)).to(dtype)
    ours.load_state_dict(theirs.state_dict(), strict=True)
    return theirs, ours


def _run(module, voxels, num_points, coors, grad_out=None):
    """Output and gradients (every parameter, and the voxels): upstream's legacy mode writes into
    its input, so it gets a non-leaf copy of its own."""
    leaf = voxels.clone().requires_grad_(True)
    out = module(leaf * 1, num_points, coors)
    if grad_out is None:
        return out.detach(), None
    params = [p for p in module.parameters() if p.requires_grad]
    grads = torch.autograd.grad((out * grad_out).sum(), [leaf] + params)
    return out.detach(), grads


def _close(actual, expected, tol, context):
    scale = max(float(expected.abs().max()), 1.0) if expected.numel() else 1.0
    torch.testing.assert_close(actual, expected, rtol=tol, atol=tol * scale, msg=lambda m: f"{m} [{context}]")


# ---------------------------------------------------------------------------- PillarFeatureNet
def test_state_dict_keys_and_attributes_are_mmdet3ds():
    for name, (cfg, _) in CONFIGS.items():
        theirs, ours = UpstreamPFN(**copy.deepcopy(cfg)), compat.PillarFeatureNet(**copy.deepcopy(cfg))
        assert list(ours.state_dict()) == list(theirs.state_dict()), name
        for key, value in theirs.state_dict().items():
            assert ours.state_dict()[key].shape == value.shape, (name, key)
        for attr in ("in_channels", "legacy", "vx", "vy", "vz", "x_offset", "y_offset", "z_offset",
                     "point_cloud_range", "_with_distance", "_with_cluster_center", "_with_voxel_center"):
            assert getattr(ours, attr) == getattr(theirs, attr), (name, attr)
        for a, b in zip(ours.pfn_layers, theirs.pfn_layers):
            assert (a.units, a.last_vfe, a.mode, type(a.norm)) == (b.units, b.last_vfe, b.mode, type(b.norm)), name
            assert (a.norm.eps, a.norm.momentum) == (b.norm.eps, b.norm.momentum), name
        assert ours.fused == FUSED_EXPECTED[name], name


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("training", [True, False], ids=["train", "eval"])
def test_float64_matches_upstream(name, training, device):
    """Forward, every gradient (the voxels and each parameter) and the BatchNorm running
    statistics equal mmdet3d's to 1e-10 in float64 (both on `device`)."""
    cfg, max_points = CONFIGS[name]
    theirs, ours = (m.to(device) for m in _pair(cfg, seed=len(name)))
    theirs.train(training)
    ours.train(training)
    voxels, coors, num_points = (t.to(device) for t in _voxels(cfg, max_points, seed=3))
    assert bool((num_points == max_points).any()) and bool((num_points < max_points).any())
    out_theirs, _ = _run(theirs, voxels, num_points, coors)
    grad_out = torch.randn(out_theirs.shape, dtype=torch.float64,
                           generator=torch.Generator().manual_seed(5)).to(device)
    theirs.load_state_dict(ours.state_dict())  # the first run moved the running statistics
    expected, expected_grads = _run(theirs, voxels, num_points, coors, grad_out)
    got, got_grads = _run(ours, voxels, num_points, coors, grad_out)
    _close(got, expected, 1e-10, f"{name} forward")
    names = ["voxels"] + [n for n, p in theirs.named_parameters() if p.requires_grad]
    for label, a, b in zip(names, got_grads, expected_grads):
        _close(a, b, 1e-10, f"{name} grad {label}")
    for key, value in theirs.state_dict().items():
        _close(ours.state_dict()[key].double(), value.double(), 1e-10, f"{name} {key}")


def test_does_not_modify_its_input():
    cfg, max_points = CONFIGS["pointpillars_kitti"]  # legacy: mmdet3d writes f_center into its input
    _, ours = _pair(cfg)
    voxels, coors, num_points = _voxels(cfg, max_points, seed=1)
    before = voxels.clone()
    ours(voxels, num_points, coors)
    assert torch.equal(voxels, before)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("name", ["pointpillars_kitti", "centerpoint_pillar_nus", "distance", "legacy_distance"])
@pytest.mark.parametrize("training", [True, False], ids=["train", "eval"])
def test_float32_within_4x_upstreams_error(name, training, device):
    """float32 on `device` against the float64 truth (upstream in float64 on the CPU, same voxels):
    our error is at most 4x upstream's own float32 error on that device, forward and gradients
    and the BatchNorm running statistics."""
    cfg, max_points = CONFIGS[name]
    truth, _ = _pair(cfg, seed=11)
    theirs32, ours32 = (m.to(device) for m in _pair(cfg, seed=11, dtype=torch.float32))
    voxels, coors, num_points = _voxels(cfg, max_points, seed=4, dtype=torch.float32)
    grad_out = None
    results = {}
    for label, module, dtype, on in (("truth", truth, torch.float64, "cpu"), ("theirs", theirs32, torch.float32, device),
                                     ("ours", ours32, torch.float32, device)):
        module.train(training)
        args = (voxels.to(on, dtype), num_points.to(on), coors.to(on))
        out, _ = _run(module, *args)
        if grad_out is None:
            grad_out = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        state = {k: v.cpu() for k, v in copy.deepcopy(module.state_dict()).items()}
        module.load_state_dict(_pair(cfg, seed=11, dtype=dtype)[0].state_dict())
        out, grads = _run(module, *args, grad_out.to(on, dtype))
        results[label] = (out.cpu(), [g.cpu() for g in grads]), state
    (truth_out, truth_grads), truth_state = results["truth"]
    for what, pick in (("forward", lambda r: [r[0][0]]), ("grads", lambda r: list(r[0][1])),
                       ("running stats", lambda r: [v for k, v in r[1].items() if "running" in k])):
        for i, (t, a, b) in enumerate(zip(pick(results["truth"]), pick(results["theirs"]), pick(results["ours"]))):
            scale = max(float(t.abs().max()), 1e-30)
            err_theirs = float((a.double() - t).abs().max()) / scale
            err_ours = float((b.double() - t).abs().max()) / scale
            assert err_ours <= 4 * max(err_theirs, 2 ** -24), f"{name} {what}[{i}]: ours {err_ours:.3g}, upstream {err_theirs:.3g}"


# ------------------------------------------------------------------------ canvas and checkpoint
@pytest.mark.parametrize("name", ["pointpillars_kitti", "centerpoint_pillar_nus", "distance", "two_layers",
                                  "legacy_distance"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_upstream_checkpoint_loads_strictly_and_gives_the_same_canvas(tmp_path, name, dtype):
    cfg, max_points = CONFIGS[name]
    theirs = _randomize(UpstreamPFN(**copy.deepcopy(cfg)), seed=7).to(dtype).eval()
    path = tmp_path / "pfn.pth"
    torch.save(theirs.state_dict(), path)
    ours = compat.PillarFeatureNet(**copy.deepcopy(cfg)).to(dtype).eval()
    ours.load_state_dict(torch.load(path, weights_only=True), strict=True)
    ny, nx = _grid(cfg)
    scatter_theirs, scatter_ours = UpstreamScatter(cfg["feat_channels"][-1], [ny, nx]), \
        compat.PointPillarsScatter(cfg["feat_channels"][-1], [ny, nx])
    clouds = [c.to(dtype) for c in _clouds(cfg, seed=9)]
    voxels, coors, num_points = ops.hard_voxelize(clouds, cfg["voxel_size"], cfg["point_cloud_range"], max_points,
                                                  20000)
    with torch.no_grad():
        expected = scatter_theirs(theirs(voxels.clone(), num_points, coors), coors, batch_size=2)
        got = scatter_ours(ours(voxels, num_points, coors), coors, batch_size=2)
        points_canvas = ours.forward_points(clouds, max_points, 20000)
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    _close(got, expected, tol, f"{name} canvas")
    _close(points_canvas, expected, tol, f"{name} forward_points canvas")


def test_forward_points_is_the_fused_op_in_eval(monkeypatch):
    cfg, max_points = CONFIGS["centerpoint_pillar_nus"]
    _, ours = _pair(cfg, dtype=torch.float32)
    calls = []
    real = ops.pillar_encode
    monkeypatch.setattr(ops, "pillar_encode", lambda *a, **k: calls.append(k) or real(*a, **k))
    ours.eval().forward_points(_clouds(cfg, seed=2), max_points)
    assert calls == [dict(with_center_z=True, with_distance=False)]
    ours.train().forward_points(_clouds(cfg, seed=2), max_points)  # training: voxelize -> forward -> scatter
    assert len(calls) == 1


def test_wrong_checkpoint_shape_names_the_key_and_both_shapes():
    theirs = UpstreamPFN(in_channels=5, feat_channels=[64], voxel_size=(0.2, 0.2, 8), point_cloud_range=NUS_RANGE)
    ours = compat.PillarFeatureNet(in_channels=4, feat_channels=[64], voxel_size=(0.2, 0.2, 8),
                                   point_cloud_range=NUS_RANGE)
    with pytest.raises(ValueError, match=r"'pfn_layers\.0\.linear\.weight' has shape \(64, 11\).*expects \(64, 10\)"):
        ours.load_state_dict(theirs.state_dict())
    # mmengine's loader only warns about a size mismatch; ours still refuses.
    from mmengine.runner.checkpoint import load_state_dict
    with pytest.raises(ValueError, match=r"pfn_layers\.0\.linear\.weight"):
        load_state_dict(ours, theirs.state_dict(), strict=False)
    wrapped = nn.Sequential(ours)  # the key carries its parent's prefix
    with pytest.raises(ValueError, match=r"'0\.pfn_layers\.0\.linear\.weight'"):
        wrapped.load_state_dict(nn.Sequential(theirs).state_dict())


def test_bad_constructor_and_inputs():
    with pytest.raises(ValueError, match="mode"):
        compat.PillarFeatureNet(mode="min")
    with pytest.raises(ValueError, match="feat_channels"):
        compat.PillarFeatureNet(feat_channels=[])
    with pytest.raises(ValueError, match="norm_cfg type"):
        compat.PillarFeatureNet(norm_cfg=dict(type="GN", num_groups=4))
    cfg, max_points = CONFIGS["pointpillars_kitti"]
    _, ours = _pair(cfg)
    voxels, coors, num_points = _voxels(cfg, max_points, seed=1)
    with pytest.raises(ValueError, match=r"features must be \(M, P, 4\)"):
        ours(voxels[..., :3], num_points, coors)
    with pytest.raises(ValueError, match=r"coors must be"):
        ours(voxels, num_points, coors[:, 1:])


def test_norm_requires_grad_false_is_honoured():
    cfg = dict(CONFIGS["pointpillars_kitti"][0], norm_cfg=dict(type="BN1d", eps=1e-3, momentum=0.01,
                                                                requires_grad=False))
    theirs, ours = UpstreamPFN(**copy.deepcopy(cfg)), compat.PillarFeatureNet(**copy.deepcopy(cfg))
    assert [p.requires_grad for p in ours.parameters()] == [p.requires_grad for p in theirs.parameters()]


# ------------------------------------------------------------------------- PointPillarsScatter
@pytest.mark.parametrize("batch_size", [None, 1, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scatter_matches_upstream_bitwise(batch_size, dtype):
    cfg, max_points = CONFIGS["pointpillars_kitti"]
    ny, nx = _grid(cfg)
    clouds = _clouds(cfg, seed=6)[: (batch_size or 1)] if batch_size != 3 else _clouds(cfg, seed=6) + _clouds(cfg, 8)[:1]
    voxels, coors, _ = ops.hard_voxelize(clouds, cfg["voxel_size"], cfg["point_cloud_range"], max_points, 20000)
    feats = torch.randn(coors.shape[0], 16, dtype=dtype)
    theirs, ours = UpstreamScatter(16, [ny, nx]), compat.PointPillarsScatter(16, (ny, nx))
    grad = torch.randn(max(batch_size or 1, 1), 16, ny, nx, dtype=dtype)
    results = []
    for module in (theirs, ours):
        leaf = feats.clone().requires_grad_(True)
        out = module(leaf, coors, batch_size) if batch_size is not None else module(leaf, coors)
        (out * grad).sum().backward()
        results.append((out.detach(), leaf.grad))
    assert results[1][0].shape == results[0][0].shape
    assert torch.equal(results[1][0], results[0][0]) and torch.equal(results[1][1], results[0][1])


# -------------------------------------------------------------------------------- Voxelization
def test_voxelization_is_hard_voxelize_with_train_and_test_limits():
    cfg, _ = CONFIGS["pointpillars_kitti"]
    layer = compat.Voxelization(cfg["voxel_size"], cfg["point_cloud_range"], max_num_points=5, max_voxels=(30, 50))
    assert layer.grid_size.tolist() == [432, 496, 1] and layer.pcd_shape == [1, 496, 432]
    points = _clouds(cfg, seed=1)[0]
    for training, limit in ((True, 30), (False, 50)):
        layer.train(training)
        got = layer(points)
        expected = ops.hard_voxelize(points, cfg["voxel_size"], cfg["point_cloud_range"], 5, limit)
        assert got[0].shape[0] == limit
        for a, b in zip(got, expected):
            assert torch.equal(a, b)
        assert got[1].shape[1] == 3 and got[1].dtype == torch.int32 and got[2].dtype == torch.int32
    assert compat.Voxelization(cfg["voxel_size"], cfg["point_cloud_range"], 5, 40).max_voxels == (40, 40)
    with pytest.raises(ValueError, match="max_num_points"):  # -1 is dynamic voxelization (test_dynamic_voxelize.py)
        compat.Voxelization(cfg["voxel_size"], cfg["point_cloud_range"], -2)


# -------------------------------------------------------------------------------- registries
def test_built_through_the_real_mmengine_registry():
    from mmengine.registry import MODELS, Registry

    cfg, _ = CONFIGS["centerpoint_pillar_nus"]
    pfn = MODELS.build(dict(type="LiViP3DPillarFeatureNet", **copy.deepcopy(cfg)))
    assert type(pfn) is compat.PillarFeatureNet and not pfn.legacy and pfn.raw_channels == 5
    scatter = MODELS.build(dict(type="LiViP3DPointPillarsScatter", in_channels=64, output_shape=(512, 512)))
    assert type(scatter) is compat.PointPillarsScatter and (scatter.ny, scatter.nx) == (512, 512)
    voxel_layer = MODELS.build(dict(type="LiViP3DVoxelization", voxel_size=cfg["voxel_size"],
                                    point_cloud_range=NUS_RANGE, max_num_points=20, max_voxels=(30000, 40000)))
    assert type(voxel_layer) is compat.Voxelization
    attn = MODELS.build(dict(type="LiViP3DDetr3DCrossAtten", embed_dims=32, num_heads=4, num_levels=2, num_points=1,
                             num_cams=3))
    assert type(attn).__name__ == "Detr3DCrossAtten" and attn.num_cams == 3
    # A child registry, as mmdet3d 1.x's MODELS is, finds them through its parent.
    child = Registry("model", parent=MODELS, scope="livip3d_test_child")
    assert type(child.build(dict(type="LiViP3DPillarFeatureNet", **copy.deepcopy(cfg)))) is compat.PillarFeatureNet
    assert set(compat.REGISTERED_NAMES) == {"LiViP3DPillarFeatureNet", "LiViP3DPointPillarsScatter",
                                            "LiViP3DVoxelization", "LiViP3DDetr3DCrossAtten"}


def test_config_file_with_custom_imports(tmp_path):
    """The README's recipe: custom_imports in a config file, then MODELS.build."""
    from mmengine.config import Config
    from mmengine.registry import MODELS

    (tmp_path / "cfg.py").write_text(
        "custom_imports = dict(imports=['livip3d.compat.mmdet3d'], allow_failed_imports=False)\n"
        "voxel_encoder = dict(type='LiViP3DPillarFeatureNet', in_channels=4, feat_channels=[64], with_distance=False,\n"
        "                     voxel_size=[0.16, 0.16, 4], point_cloud_range=[0, -39.68, -3, 69.12, 39.68, 1])\n")
    config = Config.fromfile(str(tmp_path / "cfg.py"))
    assert type(MODELS.build(config.voxel_encoder)) is compat.PillarFeatureNet


def test_import_without_mmengine_says_what_to_install():
    code = ("import sys; sys.modules['mmengine'] = None; sys.modules['mmengine.registry'] = None\n"
            "try:\n    import livip3d.compat.mmdet3d\nexcept ImportError as e:\n    print('IMPORT-ERROR', e)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                            cwd=str(Path(__file__).resolve().parents[1]))
    assert "IMPORT-ERROR" in result.stdout, result.stderr
    assert "pip install mmengine" in result.stdout


@pytest.mark.parametrize("name", ["pointpillars_kitti", "centerpoint_pillar_nus"])
def test_eval_without_grad_folds_the_norm_and_agrees(name):
    """In eval mode under no_grad the single 'max' layer runs with its BatchNorm folded in; with
    gradients asked for it runs unfolded (mmdet3d's rounding); both give upstream's output."""
    cfg, max_points = CONFIGS[name]
    theirs, ours = _pair(cfg, seed=5)
    theirs.eval(), ours.eval()
    voxels, coors, num_points = _voxels(cfg, max_points, seed=6)
    assert ours._eval_fold() is not None
    with torch.no_grad():
        folded = ours(voxels, num_points, coors)
        want = theirs(voxels.clone(), num_points, coors)
    unfolded = ours(voxels.clone().requires_grad_(True), num_points, coors)
    _close(folded, want, 1e-10, f"{name} folded")
    _close(unfolded.detach(), want, 1e-10, f"{name} unfolded")


def test_eval_fold_is_cached_and_never_stale():
    """The folded (weight, bias) is computed once and served again while nothing changed; an
    optimizer step, an in-place write to a running statistic, ``load_state_dict`` and a new
    ``.data`` each give a fresh fold, so the output always equals upstream's with the same state."""
    cfg, max_points = CONFIGS["centerpoint_pillar_nus"]
    theirs, ours = _pair(cfg, seed=5)
    theirs.eval(), ours.eval()
    voxels, coors, num_points = _voxels(cfg, max_points, seed=6)
    first = ours._eval_fold(voxels.dtype)
    assert ours._eval_fold(voxels.dtype) is first  # served from the cache

    clouds = [c.double() for c in _clouds(cfg, seed=6)]  # the clouds `voxels` came from
    ny, nx = _grid(cfg)
    scatter = UpstreamScatter(cfg["feat_channels"][-1], [ny, nx])

    def check(label):
        theirs.load_state_dict(ours.state_dict())
        with torch.no_grad():
            expected = theirs(voxels.clone(), num_points, coors)
            _close(ours(voxels, num_points, coors), expected, 1e-10, label)
            canvas = scatter(expected, coors, batch_size=2)
            _close(ours.forward_points(clouds, max_points, 20000), canvas, 1e-10, f"{label}, forward_points")
            _close(ours.forward_points(clouds[0], max_points, 20000), canvas[:1], 1e-10, f"{label}, one cloud")

    check("fresh")
    optimizer = torch.optim.SGD(ours.parameters(), lr=0.1)
    ours.pfn_layers[0].linear.weight.grad = torch.ones_like(ours.pfn_layers[0].linear.weight)
    optimizer.step()
    assert ours._eval_fold(voxels.dtype) is not first
    check("after an optimizer step")
    ours.pfn_layers[0].norm.running_var.mul_(2.0)
    check("after an in-place running_var write")
    state = copy.deepcopy(ours.state_dict())
    state["pfn_layers.0.norm.bias"] += 0.5
    ours.load_state_dict(state)
    check("after load_state_dict")
    ours.pfn_layers[0].norm.weight.data = ours.pfn_layers[0].norm.weight.data * -1.0
    check("after a new .data")


def test_eval_under_autocast_runs_in_low_precision():
    """The folded eval path under torch.autocast: bf16 features (as F.linear gives there), close
    to the float32 result."""
    cfg, max_points = CONFIGS["centerpoint_pillar_nus"]
    _, ours = _pair(cfg, dtype=torch.float32)
    ours.eval()
    voxels, coors, num_points = _voxels(cfg, max_points, seed=6, dtype=torch.float32)
    with torch.no_grad():
        expected = ours(voxels, num_points, coors)
        with torch.autocast("cpu", torch.bfloat16):
            got = ours(voxels, num_points, coors)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), expected, rtol=2 ** -7, atol=2 ** -7 * float(expected.abs().max()))
