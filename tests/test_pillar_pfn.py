"""pillar_pfn (docs/design.md §6.1): the folded PFN layer on voxels against the unfused reference
(pillar_features, Linear, ReLU, max), bitwise equal to pillar_encode after the scatter, CUDA
against CPU, padded slots, non-finite values, checks."""
from __future__ import annotations

import pytest
import torch

from helpers import assert_same, devices
from livip3d import ops, reference
from livip3d.data.synthetic import random_points

SIZE = (0.25, 0.5, 2.0)
RANGE = (-2.0, -3.0, -1.0, 2.0, 3.0, 1.0)  # 16 x 12 x 1
OPTIONS = [{}, dict(with_center_z=True), dict(with_distance=True), dict(with_center_z=True, with_distance=True)]
OPTION_IDS = ["default", "center_z", "distance", "both"]


def _weights(gen, out_channels, channels, options=None, dtype=torch.float64, scale=0.3):
    width = channels + 5 + sum(bool(v) for v in (options or {}).values())
    weight = torch.randn(out_channels, width, generator=gen, dtype=torch.float64) * scale
    bias = torch.randn(out_channels, generator=gen, dtype=torch.float64)
    return weight.to(dtype), bias.to(dtype)


def _voxels(seed, dtype=torch.float64, max_points=6, batched=True, channels=5):
    """Voxels of one or two random clouds (some pillars full, most padded), coors with the batch."""
    clouds = [random_points(n, RANGE, num_features=channels, seed=seed + i).to(dtype) for i, n in enumerate((400, 250))]
    voxels, coors, num_points = ops.hard_voxelize(clouds if batched else clouds[0], SIZE, RANGE, max_points, 500)
    return voxels, num_points, coors


def _error(got, truth):
    scale = max(float(truth.abs().max()), 1e-30)
    return float((got.double() - truth).abs().max()) / scale


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("batched", [False, True], ids=["zyx", "bzyx"])
def test_matches_reference(device, options, batched, gen, seed):
    """float64 to rounding; float32 within 4x the reference's own float32 error against the
    float64 truth."""
    voxels, num_points, coors = _voxels(seed, batched=batched)
    weight, bias = _weights(gen, 24, 5, options)
    truth = reference.pillar_pfn(voxels, num_points, coors, weight, bias, SIZE, RANGE, **options)
    to = dict(device=device)
    got = ops.pillar_pfn(voxels.to(**to), num_points.to(**to), coors.to(**to), weight.to(**to), bias.to(**to),
                         SIZE, RANGE, **options).cpu()
    assert got.shape == (voxels.shape[0], 24) and got.dtype == torch.float64
    torch.testing.assert_close(got, truth, rtol=1e-12, atol=1e-12 * float(truth.abs().max()))
    v32, w32, b32 = voxels.float(), weight.float(), bias.float()
    ours = ops.pillar_pfn(v32.to(**to), num_points.to(**to), coors.to(**to), w32.to(**to), b32.to(**to), SIZE, RANGE,
                          **options).cpu()
    theirs = reference.pillar_pfn(v32, num_points, coors, w32, b32, SIZE, RANGE, **options)
    assert ours.dtype == torch.float32
    assert _error(ours, truth) <= 4 * _error(theirs, truth) + 2 ** -23, (_error(ours, truth), _error(theirs, truth))


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scattered_equals_pillar_encode_bitwise(device, options, dtype, gen, seed):
    """pillar_scatter(pillar_pfn(hard_voxelize(points))) is pillar_encode(points), bit for bit: the
    same decoration and the same per-channel sums, only the voxelization done beforehand."""
    clouds = [random_points(n, RANGE, num_features=4, seed=seed + i).to(dtype).to(device) for i, n in enumerate((500, 300))]
    weight, bias = (t.to(device) for t in _weights(gen, 20, 4, options, dtype))
    voxels, coors, num_points = ops.hard_voxelize(clouds, SIZE, RANGE, 5, 400)
    canvas = ops.pillar_scatter(ops.pillar_pfn(voxels, num_points, coors, weight, bias, SIZE, RANGE, **options),
                                coors, (12, 16), 2)
    assert_same(canvas, ops.pillar_encode(clouds, weight, bias, SIZE, RANGE, 5, 400, **options), "canvas")


@pytest.mark.parametrize("device", devices)
def test_padded_slots_and_num_points(device, gen, seed):
    """Slots from num_points on count as zero features whatever they hold (NaN included);
    num_points is clamped to [0, P] (0: every slot padded, the pillar is ReLU(bias))."""
    voxels, num_points, coors = _voxels(seed)
    weight, bias = _weights(gen, 8, 5)
    args = (weight.to(device), bias.to(device), SIZE, RANGE)
    clean = ops.pillar_pfn(voxels.to(device), num_points.to(device), coors.to(device), *args).cpu()
    dirty = voxels.clone()
    slot = torch.arange(voxels.shape[1])[None, :]
    dirty[slot.expand(voxels.shape[0], -1) >= num_points[:, None].long()] = float("nan")
    assert_same(ops.pillar_pfn(dirty.to(device), num_points.to(device), coors.to(device), *args).cpu(), clean)
    clamped = num_points.clone()
    clamped[::3], clamped[1::3] = 1000, -5
    got = ops.pillar_pfn(voxels.to(device), clamped.to(device), coors.to(device), *args).cpu()
    expected = reference.pillar_pfn(voxels, clamped, coors, weight, bias, SIZE, RANGE)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got[1::3], torch.relu(bias).expand(got[1::3].shape[0], -1))


@pytest.mark.parametrize("device", devices)
def test_empty(device):
    weight, bias = torch.ones(4, 10, device=device), torch.zeros(4, device=device)
    voxels = torch.zeros(0, 3, 5, device=device)
    out = ops.pillar_pfn(voxels, torch.zeros(0, dtype=torch.int32, device=device),
                         torch.zeros(0, 4, dtype=torch.int32, device=device), weight, bias, SIZE, RANGE)
    assert out.shape == (0, 4) and out.device.type == device
    voxels, num_points, coors = (t.to(device) for t in _voxels(1, torch.float32))
    none = ops.pillar_pfn(voxels, num_points, coors, weight[:0], bias[:0], SIZE, RANGE)
    assert none.shape == (voxels.shape[0], 0)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision(device, dtype, gen, seed):
    """Half and bfloat16 voxels and weights, computed in float32 and rounded once: within 2x the
    reference's own error (it rounds the decoration and the product to the dtype) against the
    float64 truth of the same rounded inputs."""
    voxels, num_points, coors = _voxels(seed, torch.float32)
    weight, bias = _weights(gen, 16, 5, dtype=torch.float32)
    low = [t.to(dtype) for t in (voxels, weight, bias)]
    truth = reference.pillar_pfn(low[0].double(), num_points, coors, low[1].double(), low[2].double(), SIZE, RANGE)
    got = ops.pillar_pfn(low[0].to(device), num_points.to(device), coors.to(device), low[1].to(device),
                         low[2].to(device), SIZE, RANGE).cpu()
    theirs = reference.pillar_pfn(low[0], num_points, coors, low[1], low[2], SIZE, RANGE)
    assert got.dtype == dtype
    assert _error(got, truth) <= 2 * _error(theirs, truth) + 2 ** -10


NON_FINITE = [float("nan"), float("inf"), float("-inf")]


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("value", NON_FINITE, ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("options", [{}, dict(with_center_z=True, with_distance=True)], ids=["default", "both"])
def test_non_finite_match_reference(device, value, options, gen, seed):
    """A non-finite value in each voxel channel, in the weight and in the bias: the reference's
    NaN and infinity positions (ReLU and the max propagate NaN)."""
    voxels, num_points, coors = _voxels(seed, max_points=3)
    weight, bias = _weights(gen, 12, 5, options)
    cases = []
    for channel in range(voxels.shape[2]):
        bad = voxels.clone()
        bad[::5, 0, channel] = value
        cases.append((f"voxels channel {channel}", bad, weight, bias))
    bad_w = weight.clone()
    bad_w[2, 3] = value
    cases += [("weight", voxels, bad_w, bias), ("bias", voxels, weight, torch.where(torch.arange(12) == 5, value, bias))]
    for name, v, w, b in cases:
        expected = reference.pillar_pfn(v, num_points, coors, w, b, SIZE, RANGE, **options)
        got = ops.pillar_pfn(v.to(device), num_points.to(device), coors.to(device), w.to(device), b.to(device),
                             SIZE, RANGE, **options).cpu()
        for test in (torch.isnan, torch.isposinf, torch.isneginf):
            assert torch.equal(test(got), test(expected)), f"{name} = {value}: {test.__name__} positions differ"
        finite = torch.isfinite(expected)
        torch.testing.assert_close(got[finite], expected[finite], rtol=1e-12, atol=1e-12, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("device", devices)
def test_opcheck(device, gen, seed):
    voxels, num_points, coors = _voxels(seed, torch.float32)
    weight, bias = _weights(gen, 6, 5, dict(with_distance=True), torch.float32)
    args = (voxels, num_points, coors, list(SIZE), list(RANGE), weight, bias, False, True)
    torch.library.opcheck(torch.ops.livip3d.pillar_pfn, tuple(a.to(device) if isinstance(a, torch.Tensor) else a
                                                              for a in args))


_V, _N, _C = _voxels(3, torch.float32, batched=False)
_W, _B = _weights(torch.Generator().manual_seed(1), 6, 5, dtype=torch.float32)
BAD_INPUTS = [
    ("weight too few columns", lambda: (_V, _N, _C, _W[:, :9], _B), ValueError, r"weight must have shape \(F, 10\)"),
    ("weight 1-D", lambda: (_V, _N, _C, _W[0], _B[:1]), ValueError, r"weight must have shape \(F, 10\)"),
    ("bias too short", lambda: (_V, _N, _C, _W, _B[:5]), ValueError, r"bias must have shape \(6,\)"),
    ("weight float64", lambda: (_V, _N, _C, _W.double(), _B), TypeError, r"weight \((Double|torch.float64)\).*dtype of voxels"),
    ("bias float16", lambda: (_V, _N, _C, _W, _B.half()), TypeError, r"bias \((Half|torch.float16)\).*dtype of voxels"),
    ("voxels 2-D", lambda: (_V[:, 0], _N, _C, _W, _B), ValueError, r"voxels must be a 3-D tensor"),
    ("integer voxels", lambda: (_V.int(), _N, _C, _W, _B), TypeError, r"voxels must have a floating dtype"),
    ("num_points int64", lambda: (_V, _N.long(), _C, _W, _B), TypeError, r"num_points must be int32"),
    ("coors 2 columns", lambda: (_V, _N, _C[:, :2], _W, _B), ValueError, r"coors must have shape"),
    ("weight a list", lambda: (_V, _N, _C, _W.tolist(), _B), TypeError, r"weight must be a torch.Tensor"),
    ("no slots", lambda: (_V[:, :0], _N, _C, _W, _B), ValueError, r"voxels must have at least one slot"),
]


@pytest.mark.parametrize("make, error, match", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input(make, error, match):
    with pytest.raises(error, match=match):
        ops.pillar_pfn(*make(), SIZE, RANGE)
    if not isinstance(make()[3], list):  # the reference checks the same contract
        with pytest.raises(error, match=match):
            reference.pillar_pfn(*make(), SIZE, RANGE)


@pytest.mark.cuda
def test_bad_input_cuda_devices():
    v, n, c, w, b = (t.cuda() for t in (_V, _N, _C, _W, _B))
    with pytest.raises(ValueError, match=r"weight \(cpu\) and bias \(cuda:0\) must be on the device of voxels"):
        ops.pillar_pfn(v, n, c, _W, b, SIZE, RANGE)
    with pytest.raises(ValueError, match=r"num_points \(cpu\)|must be on one device"):
        ops.pillar_pfn(v, _N, c, w, b, SIZE, RANGE)


def test_not_differentiable_is_explicit():
    weight = _W.clone().requires_grad_(True)
    out = ops.pillar_pfn(_V, _N, _C, weight, _B, SIZE, RANGE)
    with pytest.raises(RuntimeError, match="pillar_pfn is not differentiable"):
        out.sum().backward()
