"""pillar_encode (docs/design.md §6): the fused inference chain points -> canvas against the unfused
reference chain (equal up to the summation order of the Linear), CUDA against CPU, checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import (
    PAPER_RANGE,
    PAPER_VOXEL_SIZE,
    assert_canvas_close,
    assert_same,
    describe,
    devices,
    random_voxelize_case,
    stable_seed,
    to_device,
)
from livip3d import ops, reference
from livip3d.data.synthetic import random_points, synthetic_lidar

SMALL_SIZE = (0.25, 0.5, 2.0)
SMALL_RANGE = (-2.0, -3.0, -1.0, 2.0, 3.0, 1.0)  # 16 x 12 x 1


def make_weights(gen, out_channels, channels, dtype=torch.float32, positive_share=0.5, scale=0.3):
    weight = (torch.randn(out_channels, channels + 5, generator=gen, dtype=torch.float64) * scale).to(dtype)
    magnitude = torch.rand(out_channels, generator=gen, dtype=torch.float64) * 2 + 0.1
    sign = torch.where(torch.rand(out_channels, generator=gen, dtype=torch.float64) < positive_share, 1.0, -1.0)
    bias = (magnitude * sign).to(dtype)
    return weight, bias


def both(points, weight, bias, voxel_size, point_cloud_range, max_points=32, max_voxels=20000):
    args = (weight, bias, voxel_size, point_cloud_range, max_points, max_voxels)
    return ops.pillar_encode(points, *args), reference.pillar_encode(points, *args)


def check(points, weight, bias, voxel_size, point_cloud_range, max_points=32, max_voxels=20000, context=""):
    fused, expected = both(points, weight, bias, voxel_size, point_cloud_range, max_points, max_voxels)
    assert_canvas_close(fused, expected, context)
    # Cells without a pillar are exactly zero, even for positive biases.
    _, coors, _ = ops.hard_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels)
    occupied = torch.zeros(fused.shape[0], fused.shape[2], fused.shape[3], dtype=torch.bool)
    b = coors[:, 0].long().cpu() if coors.shape[1] == 4 else torch.zeros(coors.shape[0], dtype=torch.long)
    occupied[b, coors[:, -2].long().cpu(), coors[:, -1].long().cpu()] = True
    assert bool((fused.cpu().permute(0, 2, 3, 1)[~occupied] == 0).all()), context
    return fused, expected


# ------------------------------------------------------------------------- exact semantics
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_padded_slot_relu_bias(dtype):
    """Padded slots hold zero features, so they give ReLU(bias) to the max: a pillar with fewer
    than max_points points never encodes below its positive biases; a full pillar can."""
    voxel_size, point_cloud_range = (1.0, 1.0, 2.0), (0.0, 0.0, -1.0, 4.0, 2.0, 1.0)
    points = torch.tensor([
        [0.5, 0.5, 0.0, 100.0], [0.5, 0.5, 0.0, 120.0], [0.5, 0.5, 0.0, 90.0],  # cell (0, 0): full (3)
        [2.5, 1.5, 0.0, 100.0],  # cell (1, 2): one point, two padded slots
    ], dtype=dtype)
    weight = torch.zeros(3, 9, dtype=dtype)
    weight[:, 3] = torch.tensor([-1.0, -1.0, 0.5], dtype=dtype)  # intensity only
    bias = torch.tensor([2.0, -2.0, -1.0], dtype=dtype)
    canvas = ops.pillar_encode(points, weight, bias, voxel_size, point_cloud_range, max_points=3)
    expected = torch.zeros(1, 3, 2, 4, dtype=dtype)
    expected[0, :, 0, 0] = torch.tensor([0.0, 0.0, 59.0], dtype=dtype)  # full: max_k ReLU(w f_k + b)
    expected[0, :, 1, 2] = torch.tensor([2.0, 0.0, 49.0], dtype=dtype)  # padded slots: ReLU(2) = 2
    assert_same(canvas, expected, "canvas")
    assert_same(reference.pillar_encode(points, weight, bias, voxel_size, point_cloud_range, 3), expected, "ref")
    # With max_points 4 the first pillar has a padded slot too.
    canvas = ops.pillar_encode(points, weight, bias, voxel_size, point_cloud_range, max_points=4)
    assert canvas[0, 0, 0, 0] == 2.0


def test_matches_unfused_ops(gen):
    """The fused op is the chain of the other ops (up to the Linear's summation order)."""
    points = random_points(2000, SMALL_RANGE, num_features=5, seed=4)
    weight, bias = make_weights(gen, 16, 5)
    voxels, coors, num_points = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 6, 100)
    features = ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    pillars = torch.relu(features.double() @ weight.double().t() + bias.double()).amax(1)
    chain = ops.pillar_scatter(pillars, coors, (12, 16), 1)
    fused = ops.pillar_encode(points, weight, bias, SMALL_SIZE, SMALL_RANGE, 6, 100)
    assert_canvas_close(fused, chain.float())


# ------------------------------------------------------------------------------ synthetic
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("max_points, max_voxels", [(32, 20000), (4, 6000)])
def test_synthetic(synthetic_cloud, gen, dtype, max_points, max_voxels):
    weight, bias = make_weights(gen, 24, 5, dtype)
    fused, expected = check(synthetic_cloud.to(dtype), weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE,
                            max_points, max_voxels)
    assert fused.shape == (1, 24, 512, 512) and fused.dtype == dtype
    assert int((fused.abs().sum(1) > 0).sum()) > max_voxels * 0.9


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_synthetic_batched(synthetic_cloud, gen, dtype):
    clouds = [synthetic_cloud.to(dtype), torch.empty(0, 5, dtype=dtype),
              synthetic_lidar(2, seed=11, azimuth_steps=400, dtype=dtype)]
    weight, bias = make_weights(gen, 8, 5, dtype)
    fused, _ = check(clouds, weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 8000)
    assert fused.shape == (3, 8, 512, 512)
    assert bool((fused[1] == 0).all()) and bool((fused[0] != 0).any()) and bool((fused[2] != 0).any())
    # A batch is its clouds encoded one by one.
    for b, cloud in enumerate(clouds):
        alone = ops.pillar_encode(cloud, weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 8000)
        assert_same(fused[b : b + 1], alone, "canvas", f"cloud {b}")


# --------------------------------------------------------------------------------- random
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("max_points", [1, 3, 32])
@pytest.mark.parametrize("positive_share", [0.0, 0.5, 1.0])
def test_random(gen, seed, dtype, max_points, positive_share):
    points = random_points(3000, SMALL_RANGE, num_features=4, outside_fraction=0.2, seed=seed, dtype=dtype)
    weight, bias = make_weights(gen, 24, 4, dtype, positive_share)
    check(points, weight, bias, SMALL_SIZE, SMALL_RANGE, max_points, 150)
    clouds = [points[:1000], points[1000:1000], points[1000:]]
    check(clouds, weight, bias, SMALL_SIZE, SMALL_RANGE, max_points, 150)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half(gen, seed, dtype):
    """Half points: features and the PFN run in float32, one rounding at the end; so the result is
    the float32 chain on the same (half-valued) inputs, rounded once."""
    points = random_points(3000, SMALL_RANGE, num_features=5, seed=seed, dtype=dtype)
    weight, bias = make_weights(gen, 16, 5, dtype)
    fused = ops.pillar_encode(points, weight, bias, SMALL_SIZE, SMALL_RANGE, 5, 150)
    expected = reference.pillar_encode(points.float(), weight.float(), bias.float(), SMALL_SIZE, SMALL_RANGE, 5, 150)
    assert fused.dtype == dtype
    scale = float(expected.abs().max())
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(fused.float(), expected, rtol=eps, atol=1e-5 * scale)


@pytest.mark.parametrize("device", devices)
def test_empty(device, gen):
    weight, bias = make_weights(gen, 8, 4)
    weight, bias = weight.to(device), bias.abs().to(device)  # positive biases: still zero without pillars
    points = torch.empty(0, 4, device=device)
    canvas = ops.pillar_encode(points, weight, bias, SMALL_SIZE, SMALL_RANGE)
    assert canvas.shape == (1, 8, 12, 16) and canvas.device == points.device and bool((canvas == 0).all())
    canvas = ops.pillar_encode([points, points], weight, bias, SMALL_SIZE, SMALL_RANGE)
    assert canvas.shape == (2, 8, 12, 16) and bool((canvas == 0).all())


def test_non_contiguous(gen, seed):
    points = random_points(1500, SMALL_RANGE, num_features=5, seed=seed)
    weight, bias = make_weights(gen, 12, 5)
    expected = ops.pillar_encode(points, weight, bias, SMALL_SIZE, SMALL_RANGE, 6, 100)
    wide = torch.cat([torch.randn(1500, 2), points], 1)[:, 2:]
    weight_t = weight.t().contiguous().t()
    bias_s = torch.stack([bias, bias], 1)[:, 1]
    assert not (wide.is_contiguous() or weight_t.is_contiguous() or bias_s.is_contiguous())
    assert_same(ops.pillar_encode(wide, weight_t, bias_s, SMALL_SIZE, SMALL_RANGE, 6, 100), expected, "canvas")


# ---------------------------------------------------------------------------------- sweep
SWEEP_CHUNKS, SWEEP_CASES = 10, 100


def _sweep_case(chunk, i):
    rng = np.random.default_rng(stable_seed(f"pillar_encode sweep {chunk} {i}"))
    case = random_voxelize_case(rng, max_n=300, max_z_cells=1)
    first = case["points"] if isinstance(case["points"], torch.Tensor) else case["points"][0]
    gen = torch.Generator().manual_seed(stable_seed(f"pillar_encode sweep weights {chunk} {i}"))
    weight, bias = make_weights(gen, int(rng.integers(1, 9)), first.shape[1], first.dtype,
                                float(rng.choice([0.0, 0.5, 1.0])), float(rng.choice([0.01, 0.3, 3.0])))
    # NaN or inf in a feature channel would poison the Linear; keep them to the coordinates.
    clouds = [case["points"]] if isinstance(case["points"], torch.Tensor) else case["points"]
    for cloud in clouds:
        cloud[:, 3:] = torch.nan_to_num(cloud[:, 3:], nan=0.5, posinf=1.5, neginf=-1.5)
    case.update(weight=weight, bias=bias)
    return case


def _call(case, fn, device="cpu"):
    return fn(to_device(case["points"], device), case["weight"].to(device), case["bias"].to(device),
              case["voxel_size"], case["point_cloud_range"], case["max_points"], case["max_voxels"])


@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep(chunk):
    for i in range(SWEEP_CASES):
        case = _sweep_case(chunk, i)
        context = f"case ({chunk}, {i}): {describe({k: v for k, v in case.items() if k not in ('weight', 'bias')})}"
        assert_canvas_close(_call(case, ops.pillar_encode), _call(case, reference.pillar_encode), context)


@pytest.mark.cuda
@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep_cuda(chunk):
    for i in range(SWEEP_CASES):
        case = _sweep_case(chunk, i)
        gpu = _call(case, ops.pillar_encode, "cuda")
        assert gpu.is_cuda
        assert_canvas_close(gpu, _call(case, ops.pillar_encode), f"case ({chunk}, {i})")


# ------------------------------------------------------------------------------------ CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(synthetic_cloud, gen, seed, dtype):
    weight, bias = make_weights(gen, 64, 5, dtype)
    problems = [
        (synthetic_cloud.to(dtype), PAPER_VOXEL_SIZE, PAPER_RANGE, 32, 20000),
        (synthetic_cloud.to(dtype), PAPER_VOXEL_SIZE, PAPER_RANGE, 3, 5000),
        ([synthetic_cloud.to(dtype), random_points(5000, PAPER_RANGE, seed=seed, dtype=dtype)],
         PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 12000),
    ]
    for index, (points, voxel_size, point_cloud_range, max_points, max_voxels) in enumerate(problems):
        args = (voxel_size, point_cloud_range, max_points, max_voxels)
        cpu = ops.pillar_encode(points, weight, bias, *args)
        gpu = ops.pillar_encode(to_device(points, "cuda"), weight.cuda(), bias.cuda(), *args)
        assert gpu.is_cuda
        assert_canvas_close(gpu, cpu, f"problem {index}")


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_cuda_half(gen, seed, dtype):
    points = random_points(20000, PAPER_RANGE, seed=seed, dtype=dtype)
    weight, bias = make_weights(gen, 32, 5, dtype)
    cpu = ops.pillar_encode(points, weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 10000)
    gpu = ops.pillar_encode(points.cuda(), weight.cuda(), bias.cuda(), PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 10000)
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(gpu.cpu().float(), cpu.float(), rtol=2 * eps, atol=1e-5 * float(cpu.abs().max()))


@pytest.mark.cuda
def test_cuda_repeatable(synthetic_cloud, gen):
    weight, bias = make_weights(gen, 64, 5)
    points, weight, bias = synthetic_cloud.cuda(), weight.cuda(), bias.cuda()
    first = ops.pillar_encode(points, weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 8000)
    for run in range(20):
        assert_same(ops.pillar_encode(points, weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 8000), first,
                    "canvas", f"run {run}")


# --------------------------------------------------------------------------------- opcheck
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("batched", [False, True])
def test_opcheck(device, batched, gen, seed):
    points = random_points(300, SMALL_RANGE, num_features=4, seed=seed).to(device)
    weight, bias = make_weights(gen, 6, 4)
    args = (points, [120, 0, 180] if batched else [], list(SMALL_SIZE), list(SMALL_RANGE), 5, 40,
            weight.to(device), bias.to(device))
    torch.library.opcheck(torch.ops.livip3d.pillar_encode, args)


# ------------------------------------------------------------------------------- bad input
_P = random_points(60, SMALL_RANGE, num_features=5, seed=9)
_W, _B = make_weights(torch.Generator().manual_seed(1), 6, 5)

BAD_INPUTS = [
    ("weight 1-D", lambda: (_P, _W[0], _B[:1]), ValueError, r"weight must have shape \(F, 10\)"),
    ("weight too few columns", lambda: (_P, _W[:, :9], _B), ValueError, r"weight must have shape \(F, 10\)"),
    ("weight too many columns", lambda: (_P, torch.cat([_W, _W[:, :1]], 1), _B), ValueError, r"weight must have shape"),
    ("weight 3-D", lambda: (_P, _W[None], _B), ValueError, r"weight must have shape"),
    ("weight float64", lambda: (_P, _W.double(), _B), TypeError, r"weight \(Double\)"),
    ("weight float16", lambda: (_P, _W.half(), _B), TypeError, r"weight \(Half\)"),
    ("weight integer", lambda: (_P, _W.int(), _B), TypeError, r"weight \(Int\)"),
    ("bias too long", lambda: (_P, _W, torch.cat([_B, _B[:1]])), ValueError, r"bias must have shape \(6,\)"),
    ("bias too short", lambda: (_P, _W, _B[:5]), ValueError, r"bias must have shape \(6,\)"),
    ("bias 2-D", lambda: (_P, _W, _B[None]), ValueError, r"bias must have shape"),
    ("bias scalar", lambda: (_P, _W, _B[0]), ValueError, r"bias must have shape"),
    ("bias float64", lambda: (_P, _W, _B.double()), TypeError, r"bias \(Double\)"),
    ("integer points", lambda: (_P.int(), _W, _B), TypeError, r"points must have a floating dtype"),
    ("points 2 channels", lambda: (_P[:, :2], _W, _B), ValueError, r"points must have at least 3 channels"),
    ("points 1-D", lambda: (_P[:, 0], _W, _B), ValueError, r"points must be a 2-D tensor"),
    ("clouds: channels differ", lambda: ([_P, _P[:, :4]], _W, _B), ValueError, r"points\[1\] has 4 channels"),
]


@pytest.mark.parametrize("make, error, match", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input(make, error, match):
    points, weight, bias = make()
    with pytest.raises(error, match=match):
        ops.pillar_encode(points, weight, bias, SMALL_SIZE, SMALL_RANGE, 4, 20)


@pytest.mark.parametrize("voxel_size, point_cloud_range, max_points, max_voxels, match", [
    ((0.25, 0.5, 0.5), SMALL_RANGE, 4, 20, r"pillar grid \(one z cell\)"),  # a 3-D grid: 4 z cells
    ((0.25, 0.5, 1.0), SMALL_RANGE, 4, 20, r"pillar grid"),
    ((0.25, 0.5), SMALL_RANGE, 4, 20, r"voxel_size must have 3 values"),
    (SMALL_SIZE, SMALL_RANGE[:5], 4, 20, r"point_cloud_range must have 6 values"),
    ((0.3, 0.5, 2.0), SMALL_RANGE, 4, 20, r"voxel_size: the x extent"),
    ((-0.25, 0.5, 2.0), SMALL_RANGE, 4, 20, r"voxel_size: the x size"),
    (SMALL_SIZE, (2.0, -3.0, -1.0, 2.0, 3.0, 1.0), 4, 20, r"point_cloud_range: the x low end"),
    (SMALL_SIZE, SMALL_RANGE, 0, 20, r"max_points must be at least 1"),
    (SMALL_SIZE, SMALL_RANGE, 4, 0, r"max_voxels must be at least 1"),
])
def test_bad_grid_and_limits(voxel_size, point_cloud_range, max_points, max_voxels, match):
    with pytest.raises(ValueError, match=match):
        ops.pillar_encode(_P, _W, _B, voxel_size, point_cloud_range, max_points, max_voxels)


@pytest.mark.cuda
def test_bad_input_cuda_devices():
    p, w, b = _P.cuda(), _W.cuda(), _B.cuda()
    with pytest.raises(ValueError, match=r"weight \(cpu\)"):
        ops.pillar_encode(p, _W, b, SMALL_SIZE, SMALL_RANGE, 4, 20)
    with pytest.raises(ValueError, match=r"bias \(cpu\)"):
        ops.pillar_encode(p, w, _B, SMALL_SIZE, SMALL_RANGE, 4, 20)
    with pytest.raises(ValueError, match=r"weight \(cuda"):
        ops.pillar_encode(_P, w, b, SMALL_SIZE, SMALL_RANGE, 4, 20)
    with pytest.raises(ValueError, match=r"points\[1\] is on cpu"):
        ops.pillar_encode([p, _P], w, b, SMALL_SIZE, SMALL_RANGE, 4, 20)


# ------------------------------------------------------------------- non-differentiable ops
@pytest.mark.filterwarnings("ignore:.*an autograd kernel was not registered")
@pytest.mark.parametrize("op_name", ["pillar_encode", "pillar_features", "hard_voxelize"])
def test_not_differentiable_is_explicit(op_name):
    """A documented non-differentiable op must either give outputs that do not require grad or
    raise on backward, never silently drop the gradient."""
    points = _P.clone().requires_grad_(True)
    weight = _W.clone().requires_grad_(True)
    if op_name == "pillar_encode":
        out, leaf = ops.pillar_encode(points, weight, _B, SMALL_SIZE, SMALL_RANGE, 4, 20), weight
    elif op_name == "pillar_features":
        voxels, coors, num_points = ops.hard_voxelize(_P, SMALL_SIZE, SMALL_RANGE, 4, 20)
        leaf = voxels.requires_grad_(True)
        out = ops.pillar_features(leaf, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    else:
        out, leaf = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 4, 20)[0], points
    if not out.requires_grad:
        return  # explicit: nothing to backpropagate
    try:
        out.sum().backward()
    except RuntimeError:
        return  # explicit: backward refuses
    assert leaf.grad is not None, "backward succeeded but gave no gradient to an input that requires grad"


# ------------------------------------------------------------- PillarEncoder BatchNorm precision
def _exact_grid_cloud(cloud):
    """The cloud with x, y, z on a 1/1024 m lattice and a grid of 0.25 m cells on whole metres:
    float32 and float64 then voxelize alike (p - lo and the division are exact), so a float64
    copy of the encoder is the truth of the float32 one."""
    cloud = cloud.clone()
    cloud[:, :3] = torch.round(cloud[:, :3] * 1024) / 1024
    return cloud, (0.25, 0.25, 8.0), (-51.0, -51.0, -5.0, 51.0, 51.0, 3.0)


def _bn_precision(cloud, device):
    import copy

    from livip3d.models import PillarEncoder

    points, voxel_size, point_cloud_range = _exact_grid_cloud(cloud)
    torch.manual_seed(0)
    encoder = PillarEncoder(voxel_size=voxel_size, point_cloud_range=point_cloud_range).train()
    with torch.no_grad():
        encoder.norm.weight.uniform_(0.5, 1.5)
        encoder.norm.bias.uniform_(-0.5, 0.5)
    truth = copy.deepcopy(encoder).double()
    with torch.no_grad():
        expected = truth(points.double())
        got = encoder.to(device)(points.to(device)).cpu().double()

    def rel(a, b):
        return float((a.cpu().double() - b).abs().max() / b.abs().max())

    return rel(got, expected), rel(encoder.norm.running_var, truth.norm.running_var)


def test_pillar_encoder_batch_norm_precision(synthetic_cloud):
    """Training-mode float32 against a float64 truth on a 10-sweep cloud: the BatchNorm over the
    (M, F, P) layout mmdet3d uses (an (M * P, F) view lost ~1e-3 of the canvas and ~4e-4 of the
    running variance here; this layout ~3e-7 and ~7e-8)."""
    canvas_error, running_var_error = _bn_precision(synthetic_cloud, "cpu")
    assert canvas_error < 1e-5, canvas_error
    assert running_var_error < 1e-6, running_var_error


@pytest.mark.cuda
def test_pillar_encoder_batch_norm_precision_cuda(synthetic_cloud):
    canvas_error, running_var_error = _bn_precision(synthetic_cloud, "cuda")
    assert canvas_error < 1e-5, canvas_error
    assert running_var_error < 1e-6, running_var_error


# ------------------------------------------------- optional decorations: f_center z, distance
ENCODE_OPTIONS = [dict(with_center_z=True), dict(with_distance=True), dict(with_center_z=True, with_distance=True)]
ENCODE_OPTION_IDS = ["center_z", "distance", "both"]


def _weights_for(gen, out_channels, channels, options, dtype=torch.float32):
    extra = int(options.get("with_center_z", False)) + int(options.get("with_distance", False))
    weight, bias = make_weights(gen, out_channels, channels + extra, dtype)
    return weight, bias


@pytest.mark.parametrize("options", ENCODE_OPTIONS, ids=ENCODE_OPTION_IDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_options_match_reference(synthetic_cloud, gen, dtype, options):
    weight, bias = _weights_for(gen, 24, 5, options, dtype)
    points = synthetic_cloud[:60000].to(dtype)
    args = (weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 20, 30000)
    fused = ops.pillar_encode([points[:25000], points[25000:]], *args, **options)
    expected = reference.pillar_encode([points[:25000], points[25000:]], *args, **options)
    assert_canvas_close(fused, expected, str(options))


@pytest.mark.parametrize("options", ENCODE_OPTIONS, ids=ENCODE_OPTION_IDS)
def test_options_random(gen, seed, options):
    points = random_points(800, SMALL_RANGE, num_features=4, seed=seed)
    weight, bias = _weights_for(gen, 20, 4, options)
    for max_points in (1, 3, 32):
        args = (weight, bias, SMALL_SIZE, SMALL_RANGE, max_points, 60)
        assert_canvas_close(ops.pillar_encode(points, *args, **options),
                            reference.pillar_encode(points, *args, **options), f"max_points {max_points}")


@pytest.mark.parametrize("options", ENCODE_OPTIONS, ids=ENCODE_OPTION_IDS)
def test_options_weight_width_checked(gen, options):
    weight, bias = make_weights(gen, 6, 5)  # C + 5 columns: too few with an option on
    width = 10 + len(options)
    with pytest.raises(ValueError, match=rf"weight must have shape \(F, {width}\)"):
        ops.pillar_encode(_P, weight, bias, SMALL_SIZE, SMALL_RANGE, 4, 20, **options)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("options", ENCODE_OPTIONS, ids=ENCODE_OPTION_IDS)
def test_opcheck_options(device, options, gen, seed):
    points = random_points(300, SMALL_RANGE, num_features=4, seed=seed).to(device)
    weight, bias = _weights_for(gen, 6, 4, options)
    args = (points, [120, 180], list(SMALL_SIZE), list(SMALL_RANGE), 5, 40, weight.to(device), bias.to(device),
            options.get("with_center_z", False), options.get("with_distance", False))
    torch.library.opcheck(torch.ops.livip3d.pillar_encode, args)


# ----------------------------------------------------------------------- non-finite inputs
NON_FINITE = [float("nan"), float("inf"), float("-inf")]


def _assert_same_non_finite(fused, expected, context):
    """Non-finite where the reference is, with the same value (NaN, +inf or -inf); the rest close."""
    f, e = fused.detach().cpu(), expected.detach().cpu()
    assert torch.equal(torch.isnan(f), torch.isnan(e)), f"NaN positions differ [{context}]"
    assert torch.equal(torch.isposinf(f), torch.isposinf(e)), f"+inf positions differ [{context}]"
    assert torch.equal(torch.isneginf(f), torch.isneginf(e)), f"-inf positions differ [{context}]"
    finite = torch.isfinite(e)
    assert_canvas_close(f[finite], e[finite], context)


def _non_finite_cases(points, weight, bias, value):
    channels = points.shape[1]
    for channel in range(channels):  # a value in every point channel (x, y, z: outside the grid)
        bad = points.clone()
        bad[::7, channel] = value
        yield f"points channel {channel}", bad, weight, bias
    for row, column in ((0, 0), (3, channels + 2), (5, channels + 4)):  # a raw, f_cluster and f_center weight
        bad = weight.clone()
        bad[row, column] = value
        yield f"weight[{row}, {column}]", points, bad, bias
    bad = bias.clone()
    bad[2] = value
    yield "bias[2]", points, weight, bad


def _check_non_finite(points, weight, bias, value, voxel_size, point_cloud_range, max_points, options=None,
                      device="cpu"):
    options = options or {}
    for name, p, w, b in _non_finite_cases(points, weight, bias, value):
        args = (w.to(device), b.to(device), voxel_size, point_cloud_range, max_points, 500)
        fused = ops.pillar_encode(to_device(p, device), *args, **options)
        expected = reference.pillar_encode(p, w, b, voxel_size, point_cloud_range, max_points, 500, **options)
        _assert_same_non_finite(fused, expected, f"{name} = {value}")
        if not bool(torch.isfinite(expected).all()):
            assert not bool(torch.isfinite(fused).all())


@pytest.mark.parametrize("options", [{}, dict(with_center_z=True, with_distance=True)], ids=["default", "both"])
@pytest.mark.parametrize("value", NON_FINITE, ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_non_finite_match_reference(gen, seed, dtype, value, options):
    """NaN and +-inf in every floating input (each point channel, weights, bias): the fused op
    gives the reference's non-finite values (the PFN max and ReLU propagate NaN), with full and
    padded voxels (max_points 2 and 32)."""
    points = random_points(600, SMALL_RANGE, num_features=5, seed=seed).to(dtype)
    weight, bias = _weights_for(gen, 20, 5, options, dtype)
    for max_points in (2, 32):
        _check_non_finite(points, weight, bias, value, SMALL_SIZE, SMALL_RANGE, max_points, options)


def test_nan_intensity_is_not_dropped(gen):
    """The case that went wrong: one NaN intensity in a voxel made `y > best` false and the max
    kept the other points' value; now the pillar is NaN, as the reference and the training path."""
    points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [0.2, 0.2, 0.0, float("nan")], [1.1, 1.1, 0.0, 2.0]])
    weight = torch.ones(3, 9)
    bias = torch.zeros(3)
    canvas = ops.pillar_encode(points, weight, bias, (1.0, 1.0, 2.0), (0.0, 0.0, -1.0, 2.0, 2.0, 1.0), 4, 10)
    expected = reference.pillar_encode(points, weight, bias, (1.0, 1.0, 2.0), (0.0, 0.0, -1.0, 2.0, 2.0, 1.0), 4, 10)
    assert torch.isnan(canvas[0, :, 0, 0]).all() and torch.isnan(expected[0, :, 0, 0]).all()
    assert torch.isfinite(canvas[0, :, 1, 1]).all()
    _assert_same_non_finite(canvas, expected, "canvas")


@pytest.mark.cuda
@pytest.mark.parametrize("options", [{}, dict(with_center_z=True, with_distance=True)], ids=["default", "both"])
@pytest.mark.parametrize("value", NON_FINITE, ids=["nan", "inf", "-inf"])
def test_non_finite_match_reference_cuda(gen, seed, value, options):
    points = random_points(600, SMALL_RANGE, num_features=5, seed=seed)
    weight, bias = _weights_for(gen, 20, 5, options)
    for max_points in (2, 32):
        _check_non_finite(points, weight, bias, value, SMALL_SIZE, SMALL_RANGE, max_points, options, device="cuda")


@pytest.mark.cuda
@pytest.mark.parametrize("options", ENCODE_OPTIONS, ids=ENCODE_OPTION_IDS)
def test_options_cuda_matches_cpu(synthetic_cloud, gen, options):
    weight, bias = _weights_for(gen, 64, 5, options)
    args = (weight, bias, PAPER_VOXEL_SIZE, PAPER_RANGE, 20, 30000)
    cpu = ops.pillar_encode(synthetic_cloud, *args, **options)
    gpu = ops.pillar_encode(synthetic_cloud.cuda(), weight.cuda(), bias.cuda(), *args[2:], **options)
    assert_canvas_close(gpu.cpu(), cpu, str(options))
