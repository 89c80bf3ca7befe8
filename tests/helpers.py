"""Plain helpers shared by the test modules (fixtures and hooks stay in conftest.py).

Test modules import them with ``from helpers import ...`` (pytest puts tests/ on sys.path); a test
module never imports another test module or conftest.py. Sections:

* devices: ``devices``, the ``device`` parametrization (``"cpu"``, and ``"cuda"`` carrying the cuda
  mark: conftest.py skips it where there is no GPU or livip3d has no CUDA kernels);
* seeds and comparison: ``stable_seed``, ``assert_same`` (bitwise, naming the first differing row),
  ``assert_voxelization_equal``, ``assert_canvas_close``;
* voxelization problems: ``PAPER_VOXEL_SIZE`` / ``PAPER_RANGE``, ``FLOAT_DTYPES``,
  ``random_voxelize_case`` (and ``random_grid``, ``random_cloud``), ``to_device``, ``describe``;
* multi-camera problems (multi_camera_sample / multi_camera_gather): the camera rigs, ``CAMERA_RANGE``,
  ``random_camera_problem``, ``camera_problem`` (one of ``CAMERA_CONFIGS``), the exact-edge cameras,
  ``camera_gradcheck_problem``, the bad-argument table ``CAMERA_BAD``, tolerances, ``reference_gather``;
* BEV problems: ``bev_attention_inputs`` / ``bev_smooth_inputs`` (bev_deformable_attention),
  ``bev_sample_inputs`` (bev_sample);
* host syncs: ``CountSyncs``, a dispatch mode counting the calls that would synchronize on a GPU.
"""
from __future__ import annotations

import math
import zlib
from collections import Counter
from typing import Iterable, Sequence

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from livip3d.reference.bev_deformable import bev_deformable_grid, bev_sample
from livip3d.reference.multi_camera import project_reference_points


# ------------------------------------------------------------------------------------ devices
# `@pytest.mark.parametrize("device", devices)`: the CUDA case carries the cuda mark, so that
# conftest.py skips it without a GPU (it is always collected) and `-m cuda` selects it.
devices = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]


# ---------------------------------------------------------------------- voxelization constants
PAPER_VOXEL_SIZE = (0.2, 0.2, 8.0)
PAPER_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

FLOAT_DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]
_INT_VIEW = {torch.float64: torch.int64, torch.float32: torch.int32, torch.float16: torch.int16,
             torch.bfloat16: torch.int16}


# --------------------------------------------------------------------------------------- seeds
def stable_seed(text: str) -> int:
    return zlib.crc32(text.encode()) & 0x7FFFFFFF


# ---------------------------------------------------------------------------------- comparison
def _differs(a: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """Elementwise: the bits differ."""
    if a.dtype.is_floating_point:
        return a.contiguous().view(_INT_VIEW[a.dtype]) != e.contiguous().view(_INT_VIEW[e.dtype])
    return a != e


def assert_same(actual: torch.Tensor, expected: torch.Tensor, name: str = "tensor", context: str = "",
                nan_bits: bool = True) -> None:
    """Same dtype, shape and bits (so NaNs of the same bits compare equal and -0.0 differs from
    0.0). nan_bits=False lets a NaN equal any NaN: for results of two devices, whose arithmetic
    makes NaNs of different bits (inf - inf is 0xffc00000 on x86, 0x7fffffff on an NVIDIA GPU). On
    a mismatch the message names the first differing row (dim 0) and element and shows both rows."""
    where = f" [{context}]" if context else ""
    assert isinstance(actual, torch.Tensor), f"{name}{where}: not a tensor: {type(actual)}"
    assert actual.dtype == expected.dtype, f"{name}{where}: dtype {actual.dtype} != {expected.dtype}"
    assert actual.shape == expected.shape, f"{name}{where}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    a, e = actual.detach().cpu().contiguous(), expected.detach().cpu().contiguous()
    bad = _differs(a, e)
    if not nan_bits and a.dtype.is_floating_point:
        bad &= ~(a.isnan() & e.isnan())
    if not bool(bad.any()):
        return
    if a.dim() == 0:
        raise AssertionError(f"{name}{where} differs: {a.item()} != {e.item()}")
    index = tuple(int(i) for i in torch.nonzero(bad)[0])
    rows = bad.reshape(a.shape[0], -1).any(dim=1)
    if a.dtype.is_floating_point:
        by_value = ~((a == e) | (a.isnan() & e.isnan()))
        note = "" if bool(by_value.any()) else " (equal values: signed zeros or NaN payloads differ)"
    else:
        note = ""
    row = index[0]
    detail = (f"{int(rows.sum())} of {a.shape[0]} rows differ{note}; first at row {row}, element {index}: "
              f"{a[index].item()} != {e[index].item()}")
    if a[row].numel() <= 512:
        detail += f"\n  actual   row {row}: {a[row].tolist()}\n  expected row {row}: {e[row].tolist()}"
    raise AssertionError(f"{name}{where} differs: {detail}")


def assert_voxelization_equal(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor], context: str = "",
                              names: Iterable[str] = ("voxels", "coors", "num_points", "num_voxels")) -> None:
    """Every output of a voxelization (or any op) the same: dtype, shape and bits."""
    a, b = tuple(a), tuple(b)
    assert len(a) == len(b), f"{len(a)} outputs != {len(b)} [{context}]"
    for x, y, name in zip(a, b, names):
        assert_same(x, y, name, context)


def assert_canvas_close(actual: torch.Tensor, expected: torch.Tensor, context: str = "") -> None:
    """pillar_encode tolerance: the fused Linear sums in another order than torch's."""
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, (
        f"{actual.dtype}{tuple(actual.shape)} != {expected.dtype}{tuple(expected.shape)} [{context}]")
    a, e = actual.detach().cpu(), expected.detach().cpu()
    scale = float(e.abs().max()) if e.numel() else 0.0
    tol = {torch.float64: 1e-12, torch.float32: 1e-5}[a.dtype]
    torch.testing.assert_close(a, e, rtol=tol, atol=tol * scale, msg=lambda m: f"{m} [{context}]")


# ----------------------------------------------------------------------- random voxelizations
_SIZES = (0.1, 0.2, 0.25, 0.3, 0.5, 1.0, 2.0)


def random_grid(rng: np.random.Generator, max_cells: int = 6, max_z_cells: int = 3):
    """A tiny random grid: (voxel_size, point_cloud_range, (nx, ny, nz))."""
    dims = [int(rng.integers(1, max_cells + 1)), int(rng.integers(1, max_cells + 1)),
            int(rng.integers(1, max_z_cells + 1))]
    size = [float(rng.choice(_SIZES)) for _ in range(3)]
    lo = [float(np.round(rng.uniform(-5.0, 5.0), int(rng.integers(0, 3)))) for _ in range(3)]
    hi = [lo[d] + dims[d] * size[d] for d in range(3)]
    return size, lo + hi, tuple(dims)


def random_cloud(rng: np.random.Generator, n: int, channels: int, voxel_size, point_cloud_range,
                 dtype: torch.dtype) -> torch.Tensor:
    """n points (n, channels) in `dtype` mixing every hard case of voxelization: uniform points
    partly outside the range, points on cell boundaries and on the range ends, points just
    below hi / just below lo, tight clusters (full voxels), duplicates, NaN and inf."""
    lo = np.array(point_cloud_range[:3])
    hi = np.array(point_cloud_range[3:])
    size = np.array(voxel_size)
    extent = hi - lo
    dims = np.round(extent / size).astype(np.int64)
    xyz = lo + (rng.random((n, 3)) * 1.4 - 0.2) * extent
    kind = rng.integers(0, 8, size=n)
    # Exactly on a boundary lo + k * size, k in 0..dims (k = dims is hi itself).
    k = rng.integers(0, dims + 1, size=(n, 3))
    boundary = lo + k * size
    on_axis = rng.random((n, 3)) < 0.6
    xyz = np.where((kind == 1)[:, None] & on_axis, boundary, xyz)
    # Clusters around a few cell centres: many points in few voxels.
    centres = lo + (rng.integers(0, dims, size=(3, 3)) + 0.5) * size
    pick = rng.integers(0, 3, size=n)
    cluster = centres[pick] + rng.normal(0, 0.2, size=(n, 3)) * size
    xyz = np.where((kind >= 5)[:, None], cluster, xyz)
    points = np.concatenate([xyz, rng.normal(0, 10, size=(n, channels - 3))], axis=1)
    # Duplicates of earlier rows.
    if n > 1:
        dup = np.flatnonzero(kind == 4)
        points[dup] = points[rng.integers(0, n, size=dup.size)]
    t = torch.from_numpy(points).to(dtype)
    if n:
        hi_t = torch.tensor(hi, dtype=dtype).expand(n, 3)
        lo_t = torch.tensor(lo, dtype=dtype).expand(n, 3)
        below_hi = torch.nextafter(hi_t, torch.full_like(hi_t, -math.inf))
        below_lo = torch.nextafter(lo_t, torch.full_like(lo_t, -math.inf))
        axis = torch.from_numpy(rng.integers(0, 3, size=n))
        rows = torch.arange(n)
        special = torch.from_numpy(kind == 2)
        choice = torch.from_numpy(rng.integers(0, 4, size=n))
        value = torch.stack([below_hi[rows, axis], hi_t[rows, axis], lo_t[rows, axis], below_lo[rows, axis]], 1)
        value = value[rows, choice]
        t[special, axis[special]] = value[special]
        bad = torch.from_numpy(kind == 3) & torch.from_numpy(rng.random(n) < 0.3)
        bad_value = torch.tensor([math.nan, math.inf, -math.inf], dtype=dtype)[torch.from_numpy(rng.integers(0, 3, size=n))]
        t[bad, axis[bad]] = bad_value[bad]
    return t


def random_voxelize_case(rng: np.random.Generator, dtypes=(torch.float32, torch.float64), max_n: int = 400,
                         max_z_cells: int = 3) -> dict:
    """A random hard_voxelize problem: points (a tensor or a list of 1..3 clouds) and arguments."""
    voxel_size, point_cloud_range, _ = random_grid(rng, max_z_cells=max_z_cells)
    dtype = dtypes[int(rng.integers(0, len(dtypes)))]
    channels = int(rng.integers(3, 7))
    # Mostly small clouds, sometimes up to max_n points.
    n = int(rng.integers(0, max_n + 1)) if rng.random() < 0.3 else int(rng.integers(0, 60))
    if rng.random() < 0.5:
        points = random_cloud(rng, n, channels, voxel_size, point_cloud_range, dtype)
    else:
        clouds = int(rng.integers(1, 4))
        cuts = np.sort(rng.integers(0, n + 1, size=clouds - 1))
        sizes = np.diff(np.concatenate([[0], cuts, [n]]))
        points = [random_cloud(rng, int(s), channels, voxel_size, point_cloud_range, dtype) for s in sizes]
    return dict(points=points, voxel_size=voxel_size, point_cloud_range=point_cloud_range,
                max_points=int(rng.integers(1, 9)),
                # Often few enough that the cap drops voxels.
                max_voxels=int(rng.integers(1, 9) if rng.random() < 0.4 else rng.integers(1, 61)))


def to_device(points, device):
    if isinstance(points, torch.Tensor):
        return points.to(device)
    return [p.to(device) for p in points]


def describe(case: dict) -> str:
    pts = case["points"]
    shape = tuple(pts.shape) if isinstance(pts, torch.Tensor) else [tuple(p.shape) for p in pts]
    dtype = pts.dtype if isinstance(pts, torch.Tensor) else pts[0].dtype
    rest = {k: v for k, v in case.items() if k != "points"}
    return f"points {shape} {dtype}, {rest}"


# ---------------------------- multi-camera problems (multi_camera_sample, multi_camera_gather)
CAMERA_EPS = 1e-5  # the ops' default eps
NUSCENES_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def loop_project(ref_point, matrix, pc_range, height, width, eps=CAMERA_EPS):
    """One point, one camera, Python floats: (gx, gy, depth, valid)."""
    p = [ref_point[i] * (pc_range[i + 3] - pc_range[i]) + pc_range[i] for i in range(3)] + [1.0]
    u, v, d = (matrix[r][0] * p[0] + matrix[r][1] * p[1] + matrix[r][2] * p[2] + matrix[r][3] * p[3]
               for r in range(3))
    denominator = d if d > eps else eps  # max(d, eps); a NaN depth leaves u, v NaN anyway
    gx = u / denominator / width * 2 - 1
    gy = v / denominator / height * 2 - 1
    valid = bool(d > eps and -1 < gx < 1 and -1 < gy < 1)  # NaN compares False
    return gx, gy, d, valid


def camera_matrix(yaw_deg, fx, fy, cx, cy, position=(0.0, 0.0, 1.6), pitch_deg=0.0):
    """lidar2img = K @ [R | t] of a pinhole camera at `position` looking along yaw (0 = +x,
    90 = +y), pitched down by pitch_deg; camera axes x right, y down, z forward."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    extrinsic[:3, 3] = -rotation @ np.asarray(position)
    intrinsic = np.eye(4)
    intrinsic[0, 0], intrinsic[1, 1], intrinsic[0, 2], intrinsic[1, 2] = fx, fy, cx, cy
    return intrinsic @ extrinsic


def nuscenes_rig(batch=1, height=900.0, width=1600.0):
    """Six cameras 60 degrees apart (front, front-left, back-left, back, back-right, front-right),
    nuScenes-like intrinsics: horizontal FOV ~64 degrees, so neighbours barely overlap."""
    yaws = [0, 60, 120, 180, 240, 300]
    mats = [camera_matrix(yaw, 1266.0, 1266.0, width / 2, height / 2) for yaw in yaws]
    return torch.from_numpy(np.stack([np.stack(mats)] * batch))


def random_rig(rng, batch, cams, sizes):
    """Random cameras around the origin; sizes[b][cam] = (H, W) of that camera."""
    out = np.zeros((batch, cams, 4, 4))
    for b in range(batch):
        for cam in range(cams):
            height, width = sizes[b][cam]
            f = rng.uniform(0.4, 1.2) * width
            out[b, cam] = camera_matrix(rng.uniform(0, 360), f, f * rng.uniform(0.9, 1.1),
                                        width * rng.uniform(0.4, 0.6), height * rng.uniform(0.4, 0.6),
                                        position=rng.uniform(-1, 1, 3), pitch_deg=rng.uniform(-10, 10))
    return torch.from_numpy(out)


CAMERA_RANGE = (-8.0, -6.0, -2.0, 8.0, 6.0, 2.0)


def random_camera_problem(rng, batch, queries, cams, channels, level_sizes, per_camera, dtype=torch.float64):
    if per_camera:
        sizes_np = np.stack([rng.integers(24, 60, (batch, cams)), rng.integers(32, 90, (batch, cams))], -1)
        image_size = torch.from_numpy(sizes_np.astype(np.float64))
        sizes = sizes_np.tolist()
    else:
        image_size = (48, 64)
        sizes = [[list(image_size)] * cams] * batch
    lidar2img = random_rig(rng, batch, cams, sizes).to(dtype)
    ref_np = rng.random((batch, queries, 3))
    # Every other query aimed into a random camera (pixel inside the image, depth 1..10 m), so
    # that all problems have valid pairs whatever the random rig.
    lo, extent = np.array(CAMERA_RANGE[:3]), np.array(CAMERA_RANGE[3:]) - np.array(CAMERA_RANGE[:3])
    for b in range(batch):
        for q in range(1, queries, 2):
            cam = int(rng.integers(0, cams))
            height, width = sizes[b][cam]
            depth = rng.uniform(1, 10)
            pixel = np.array([rng.uniform(0, width) * depth, rng.uniform(0, height) * depth, depth, 1.0])
            point = np.linalg.solve(lidar2img[b, cam].numpy(), pixel)
            ref_np[b, q] = (point[:3] - lo) / extent
    ref = torch.from_numpy(ref_np).to(dtype)
    # Some hard points: non-finite coordinates and points outside the [0, 1] box.
    special = [math.nan, math.inf, -math.inf, -0.3, 1.4]
    for b in range(batch):
        for q in range(0, queries, 5):
            ref[b, q, int(rng.integers(0, 3))] = special[(q // 5 + b) % len(special)]
    feats = [torch.from_numpy(rng.normal(size=(batch, cams, channels, h, w))).to(dtype) for h, w in level_sizes]
    logits = torch.from_numpy(rng.normal(size=(batch, queries, cams * len(level_sizes))) * 2).to(dtype)
    return feats, ref, lidar2img, logits, image_size


CAMERA_CONFIGS = [
    dict(batch=1, queries=7, cams=1, channels=1, level_sizes=[(4, 5)], per_camera=False, weight_mode="softmax"),
    dict(batch=2, queries=13, cams=3, channels=4, level_sizes=[(6, 8), (3, 4), (1, 1)], per_camera=True,
         weight_mode="softmax"),
    dict(batch=3, queries=9, cams=4, channels=2, level_sizes=[(5, 7), (2, 9)], per_camera=False,
         weight_mode="sigmoid"),
    dict(batch=1, queries=25, cams=6, channels=3, level_sizes=[(8, 12), (4, 6), (2, 3), (1, 2)], per_camera=True,
         weight_mode="sigmoid"),
    dict(batch=2, queries=30, cams=5, channels=5, level_sizes=[(12, 16), (6, 8)], per_camera=True,
         weight_mode="softmax"),
]


# The exact-edge cameras: pc_range (0, 0, 0, 1, 1, 1) makes p = ref exactly; with W = 16, H = 8
# (EDGE_WIDTH, EDGE_HEIGHT) every step is exact.
EDGE_WIDTH, EDGE_HEIGHT = 16.0, 8.0
EDGE_RANGE = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
EDGE_CAMERAS = [
    # cam0: pixel (16 x, 8 y) at depth 1: gx = 2x - 1, gy = 2y - 1 exactly.
    [[EDGE_WIDTH, 0, 0, 0], [0, EDGE_HEIGHT, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]],
    # cam1: depth z, pixel (8 z, 4 z) / z = the image centre when z > eps.
    [[0, 0, EDGE_WIDTH / 2, 0], [0, 0, EDGE_HEIGHT / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    # cam2: depth -z (behind for z > 0), pixel (8e-5, 4e-5) / max(d, eps): inside the image
    # bounds when d <= eps, so only the depth test rejects those points.
    [[0, 0, 0, EDGE_WIDTH / 2 * CAMERA_EPS], [0, 0, 0, EDGE_HEIGHT / 2 * CAMERA_EPS], [0, 0, -1, 0], [0, 0, 0, 1]],
]
EDGE_TINY = 2.0 ** -20


def edge_queries(dtype):
    eps = torch.tensor(CAMERA_EPS, dtype=dtype)
    above_eps = float(torch.nextafter(eps, torch.tensor(1.0, dtype=dtype)))
    nan, inf = math.nan, math.inf
    return [  # (x, y, z), expected validity in (cam0, cam1, cam2)
        ((0.5, 0.5, 0.5), (True, True, False)),
        ((0.0, 0.5, 0.5), (False, True, False)),  # gx = -1 exactly
        ((1.0, 0.5, 0.5), (False, True, False)),  # gx = +1 exactly
        ((0.5, 0.0, 0.5), (False, True, False)),  # gy = -1 exactly
        ((0.5, 1.0, 0.5), (False, True, False)),  # gy = +1 exactly
        ((EDGE_TINY, 1 - EDGE_TINY, float(eps)), (True, False, False)),  # just inside; cam1 depth == eps
        ((0.25, 0.75, above_eps), (True, True, False)),  # cam1 depth just above eps
        ((0.5, 0.5, 0.0), (True, False, False)),  # depth 0 (cam1) and -0 (cam2)
        ((nan, 0.5, 0.5), (False, False, False)),
        ((0.5, 0.5, inf), (False, False, False)),
        ((0.5, -inf, 0.5), (False, False, False)),
        ((nan, nan, nan), (False, False, False)),
        ((0.0, 0.0, 0.0), (False, False, False)),  # seen by no camera: zero output
        ((0.5, 0.5, -0.5), (True, False, True)),  # in front of cam2 only
        ((0.5, 0.5, -float(eps)), (True, False, False)),  # cam2 depth == eps
        ((EDGE_TINY, EDGE_TINY, 0.5), (True, True, False)),
    ]


def camera_gradcheck_problem(seed):
    """Small float64 problem whose points are well away from every validity edge and whose
    sampling positions are away from the bilinear kinks (integer pixel coordinates)."""
    rng = np.random.default_rng(seed)
    batch, cams, channels, level_sizes, queries = 2, 3, 2, [(4, 5), (2, 3)], 4
    sizes = [[(48, 64)] * cams] * batch
    lidar2img = random_rig(rng, batch, cams, sizes)
    ref = np.zeros((batch, queries, 3))
    for b in range(batch):
        found = []
        while len(found) < queries:
            point = rng.random(3)
            good, seen = True, 0
            for cam in range(cams):
                gx, gy, d, _ = loop_project(point.tolist(), lidar2img[b, cam].tolist(), CAMERA_RANGE, 48, 64)
                inside = d > 0.2 and abs(gx) < 0.9 and abs(gy) < 0.9
                outside = d < -0.2 or (d > 0.2 and (abs(gx) > 1.1 or abs(gy) > 1.1))
                if inside:
                    seen += 1
                    for h, w in level_sizes:
                        for coord, n in ((gx, w), (gy, h)):
                            pixel = ((coord + 1) * n - 1) / 2
                            good &= abs(pixel - round(pixel)) > 1e-3
                good &= inside or outside
            # Mostly points seen by at least one camera, and one seen by none per sample.
            wanted_seen = len(found) < queries - 1
            if good and ((seen > 0) == wanted_seen):
                found.append(point)
        ref[b] = np.stack(found)
    feats = [torch.from_numpy(rng.normal(size=(batch, cams, channels, h, w))).requires_grad_(True)
             for h, w in level_sizes]
    logits = torch.from_numpy(rng.normal(size=(batch, queries, cams * len(level_sizes)))).requires_grad_(True)
    return feats, torch.from_numpy(ref).requires_grad_(True), lidar2img, logits


# Bad arguments of the multi-camera ops: (id, change to camera_base_args(), error type, message match).
def camera_base_args():
    feats = [torch.randn(2, 3, 4, 6, 8), torch.randn(2, 3, 4, 3, 4)]
    return dict(mlvl_feats=feats, reference_points=torch.rand(2, 5, 3), lidar2img=torch.randn(2, 3, 4, 4),
                logits=torch.randn(2, 5, 6), pc_range=CAMERA_RANGE, image_size=(48, 64))


def _level(index, tensor):
    def change(args):
        args["mlvl_feats"] = list(args["mlvl_feats"])
        args["mlvl_feats"][index] = tensor
    return change


def _set(key, value):
    def change(args):
        args[key] = value
    return change


CAMERA_BAD = [
    ("no levels", _set("mlvl_feats", []), ValueError, r"mlvl_feats"),
    ("feats not a list", _set("mlvl_feats", torch.randn(2, 3, 4, 6, 8)), TypeError, r"mlvl_feats"),
    ("level not a tensor", _level(1, [1.0]), TypeError, r"mlvl_feats\[1\]"),
    ("level B", _level(1, torch.randn(3, 3, 4, 3, 4)), ValueError, r"mlvl_feats\[1\]"),
    ("level Ncam", _level(1, torch.randn(2, 2, 4, 3, 4)), ValueError, r"mlvl_feats\[1\]"),
    ("level C", _level(1, torch.randn(2, 3, 5, 3, 4)), ValueError, r"mlvl_feats\[1\]"),
    ("level 4-D", _level(1, torch.randn(2, 3, 4, 3)), ValueError, r"mlvl_feats\[1\]"),
    ("level empty", _level(0, torch.randn(2, 3, 4, 0, 4)), ValueError, r"mlvl_feats\[0\]"),
    ("level int", _level(1, torch.ones(2, 3, 4, 3, 4, dtype=torch.int32)), TypeError, r"mlvl_feats\[1\]"),
    ("level dtype", _level(1, torch.randn(2, 3, 4, 3, 4, dtype=torch.float64)), TypeError, r"mlvl_feats\[1\]"),
    ("level device", _level(1, torch.randn(2, 3, 4, 3, 4, device="meta")), ValueError, r"mlvl_feats\[1\]"),
    ("logits last dim", _set("logits", torch.randn(2, 5, 7)), ValueError, r"logits.*Ncam \* L"),
    ("logits Nq", _set("logits", torch.randn(2, 4, 6)), ValueError, r"logits"),
    ("logits 2-D", _set("logits", torch.randn(2, 30)), ValueError, r"logits"),
    ("logits int", _set("logits", torch.ones(2, 5, 6, dtype=torch.int64)), TypeError, r"logits"),
    ("logits device", _set("logits", torch.randn(2, 5, 6, device="meta")), ValueError, r"logits"),
    ("lidar2img 3x4", _set("lidar2img", torch.randn(2, 3, 3, 4)), ValueError, r"lidar2img"),
    ("lidar2img Ncam", _set("lidar2img", torch.randn(2, 4, 4, 4)), ValueError, r"lidar2img"),
    ("lidar2img B", _set("lidar2img", torch.randn(1, 3, 4, 4)), ValueError, r"lidar2img"),
    ("lidar2img int", _set("lidar2img", torch.ones(2, 3, 4, 4, dtype=torch.int32)), TypeError, r"lidar2img"),
    ("lidar2img numpy", _set("lidar2img", np.zeros((2, 3, 4, 4))), TypeError, r"lidar2img"),
    ("reference_points 2", _set("reference_points", torch.rand(2, 5, 2)), ValueError, r"reference_points"),
    ("reference_points B", _set("reference_points", torch.rand(3, 5, 3)), ValueError, r"reference_points"),
    ("reference_points 2-D", _set("reference_points", torch.rand(5, 3)), ValueError, r"reference_points"),
    ("reference_points int", _set("reference_points", torch.ones(2, 5, 3, dtype=torch.int64)), TypeError,
     r"reference_points"),
    ("reference_points device", _set("reference_points", torch.rand(2, 5, 3, device="meta")), ValueError,
     r"reference_points"),
    ("image_size 3", _set("image_size", (48, 64, 3)), ValueError, r"image_size"),
    ("image_size zero", _set("image_size", (0, 64)), ValueError, r"image_size"),
    ("image_size str", _set("image_size", "48x64"), ValueError, r"image_size"),
    ("image_size tensor last", _set("image_size", torch.ones(2, 3, 3)), ValueError, r"image_size"),
    ("image_size tensor Ncam", _set("image_size", torch.ones(2, 4, 2)), ValueError, r"image_size"),
    ("image_size tensor bool", _set("image_size", torch.ones(2, 3, 2, dtype=torch.bool)), TypeError, r"image_size"),
    ("image_size device", _set("image_size", torch.ones(2, 3, 2, device="meta")), ValueError, r"image_size"),
    ("pc_range 5", _set("pc_range", (0, 0, 0, 1, 1)), ValueError, r"pc_range"),
    ("pc_range nan", _set("pc_range", (0, 0, 0, 1, math.nan, 1)), ValueError, r"pc_range"),
    ("weight_mode", _set("weight_mode", "max"), ValueError, r"weight_mode"),
    ("eps", _set("eps", 0.0), ValueError, r"eps"),
]


# The fused ops against the reference.
CAMERA_TOL = {torch.float32: dict(rtol=1e-5, atol=1e-6), torch.float64: dict(rtol=1e-12, atol=1e-12)}
CAMERA_GRAD_TOL = {torch.float32: dict(rtol=1e-4, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-11)}
WEIGHT_MODES = ["softmax", "sigmoid"]


def assert_camera_out_close(out, expected, dtype, **kwargs):
    """Forward tolerance: float32 sums up to Ncam * L weighted samples, in the same order as the
    reference but with weights that may differ by an ulp (exp, sigmoid): a few ulps of the largest
    output value."""
    scale = max(1.0, float(expected.abs().max())) if expected.numel() else 1.0
    torch.testing.assert_close(out, expected, rtol=CAMERA_TOL[dtype]["rtol"], atol=CAMERA_TOL[dtype]["atol"] * 4 * scale,
                               **kwargs)


def camera_problem(np_rng, config, dtype):
    """random_camera_problem of CAMERA_CONFIGS[config] (its weight_mode left out)."""
    cfg = {k: v for k, v in CAMERA_CONFIGS[config].items() if k != "weight_mode"}
    return random_camera_problem(np_rng, dtype=dtype, **cfg)


def camera_forward_backward(fn, feats, ref, lidar2img, logits, pc_range, image_size, weight_mode, grad_out):
    """The op's outputs and the gradients of sum(out * grad_out) wrt the levels, ref and logits."""
    leaves = [f.detach().clone().requires_grad_() for f in feats]
    ref = ref.detach().clone().requires_grad_()
    logits = logits.detach().clone().requires_grad_()
    out, mask = fn(leaves, ref, lidar2img, logits, pc_range, image_size, weight_mode)
    grads = torch.autograd.grad((out * grad_out).sum(), [*leaves, ref, logits])
    return out.detach(), mask, grads


def to_cuda(inputs):
    return [[f.cuda() for f in t] if isinstance(t, list) else (t.cuda() if isinstance(t, torch.Tensor) else t)
            for t in inputs]

def reference_gather(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps=1e-5):
    """Pure torch: the reference projection, one F.grid_sample per level, zeros where invalid."""
    dtype = torch.float64 if torch.float64 in (mlvl_feats[0].dtype, reference_points.dtype, lidar2img.dtype) \
        else torch.float32
    grid, _, valid = project_reference_points(reference_points.to(dtype), lidar2img.to(dtype), pc_range, image_size,
                                              eps)  # (B, Ncam, Nq, 2), (B, Ncam, Nq)
    zero = torch.zeros((), dtype=dtype, device=grid.device)
    grid = torch.where(valid[..., None], grid, zero)
    batch, cams, queries = valid.shape
    samples = []
    for feat in mlvl_feats:
        channels, height, width = feat.shape[2:]
        flat = feat.to(dtype).reshape(batch * cams, channels, height, width)
        s = F.grid_sample(flat, grid.reshape(batch * cams, queries, 1, 2), mode="bilinear", padding_mode="zeros",
                          align_corners=False)
        samples.append(s.reshape(batch, cams, channels, queries).permute(0, 3, 1, 2))  # (B, Nq, Ncam, C)
    mask = valid.permute(0, 2, 1)
    sampled = torch.where(mask[..., None, None], torch.stack(samples, dim=3), zero)
    return sampled.to(mlvl_feats[0].dtype), mask


def gather_backward(fn, feats, ref, lidar2img, pc_range, image_size, grad):
    leaves = [f.detach().clone().requires_grad_() for f in feats]
    ref = ref.detach().clone().requires_grad_()
    sampled, mask = fn(leaves, ref, lidar2img, pc_range, image_size)
    grads = torch.autograd.grad((sampled * grad).sum(), [*leaves, ref])
    return sampled.detach(), mask, grads


# ----------------------------------------- BEV problems (bev_deformable_attention, bev_sample)
def bev_attention_inputs(shape, ref_mode="interior", offset_std=1.0, dtype=torch.float64, generator=None,
                         ref_range=None):
    batch, num_query, channels, num_heads, height, width, num_points, hidden, _ = shape
    d = channels // num_heads
    g = generator
    value = torch.randn(batch, channels, height, width, generator=g, dtype=torch.float64)
    if ref_range is not None:
        lo, hi = ref_range
        ref = lo + (hi - lo) * torch.rand(batch, num_query, 2, generator=g, dtype=torch.float64)
    elif ref_mode == "interior":
        ref = 0.1 + 0.8 * torch.rand(batch, num_query, 2, generator=g, dtype=torch.float64)
    else:
        ref = torch.rand(batch, num_query, 2, generator=g, dtype=torch.float64)
        if ref_mode == "edges":
            # Exactly on the map edges (0 and 1) for some coordinates, interior for the others.
            pick = torch.randint(0, 3, ref.shape, generator=g)
            ref = torch.where(pick == 0, 0.0, torch.where(pick == 1, 1.0, ref))
            ref[0, 0] = torch.tensor([0.0, 1.0], dtype=torch.float64)
    offsets = offset_std * torch.randn(batch, num_query, num_heads, num_points, 2, generator=g, dtype=torch.float64)
    query = torch.randn(batch, num_query, channels, generator=g, dtype=torch.float64)
    w1 = 0.6 * torch.randn(hidden, 2 * d + 2, generator=g, dtype=torch.float64)
    b1 = 0.3 * torch.randn(hidden, generator=g, dtype=torch.float64)
    w2 = torch.randn(1, hidden, generator=g, dtype=torch.float64)
    b2 = torch.randn(1, generator=g, dtype=torch.float64)
    return [t.to(dtype) for t in (value, ref, offsets, query, w1, b1, w2, b2)]


def bev_pixel_coordinates(inputs, shape, offset_scale):
    """Pre-border pixel coordinates of every centre and offset sample (float64 tensor, flattened)."""
    _, ref, offsets, *_ = inputs
    height, width = shape[4], shape[5]
    centre_grid, grid, _ = bev_deformable_grid(ref, offsets, height, width, offset_scale)
    pts = torch.cat([centre_grid.reshape(-1, 2), grid.reshape(-1, 2)])
    return torch.stack([((pts[:, 0] + 1) * width - 1) / 2, ((pts[:, 1] + 1) * height - 1) / 2], 1)


def bev_smooth_inputs(shape, gen, offset_std, offset_scale, ref_range, margin=1e-3):
    """Inputs with no sample within `margin` pixels of a bilinear / border kink (the integer pixel
    coordinates, 0 and size - 1 included) and no ReLU pre-activation within `margin` of 0."""
    num_heads = shape[3]
    for _ in range(200):
        inputs = bev_attention_inputs(shape, offset_std=offset_std, generator=gen, ref_range=ref_range)
        pix = bev_pixel_coordinates(inputs, shape, offset_scale)
        if shape[4] == 1:
            pix = pix[:, :1]
        if float((pix - pix.round()).abs().min()) < margin:
            continue
        value, ref, offsets, query, w1, b1, w2, b2 = inputs
        _, grid, delta = bev_deformable_grid(ref, offsets, shape[4], shape[5], offset_scale)
        samples = bev_sample(value, grid, num_heads)
        d = shape[2] // num_heads
        q = query.reshape(*query.shape[:2], num_heads, 1, d).expand(-1, -1, -1, shape[6], -1)
        pre = torch.nn.functional.linear(torch.cat([samples, q, delta], -1), w1, b1)
        if float(pre.abs().min()) < margin:
            continue
        return inputs
    raise AssertionError("could not draw smooth inputs")

def bev_sample_inputs(shape, spread=1.5, dtype=torch.float64, device="cpu", gen=None):
    batch, nq, channels, heads, height, width, points = shape
    value = torch.randn(batch, channels, height, width, generator=gen, dtype=torch.float64)
    # Most points inside, many outside the map (border padding), some on the edges exactly.
    grid = spread * (2 * torch.rand(batch, nq, heads, points, 2, generator=gen, dtype=torch.float64) - 1)
    edge = torch.rand(grid.shape, generator=gen) < 0.1
    grid = torch.where(edge, torch.sign(grid), grid)
    return value.to(device, dtype), grid.to(device, dtype)


# -------------------------------------------------------------------------------- host syncs
SYNCING = {"_local_scalar_dense", "nonzero", "masked_select", "unique", "equal", "is_nonzero"}


class CountSyncs(TorchDispatchMode):
    """Counts, by name, the calls that synchronize with the host on CUDA (``.item()`` / ``bool()`` /
    ``int()`` on a tensor, ``nonzero``, boolean-mask indexing), seen on any device; ``calls`` is a
    Counter."""

    def __init__(self):
        super().__init__()
        self.calls = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        if name in SYNCING:
            self.calls[name] += 1
        elif name in ("index", "index_put", "index_put_", "_index_put_impl_") and len(args) > 1:
            if any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1] or ()):
                self.calls["boolean-mask indexing"] += 1
        return func(*args, **(kwargs or {}))
