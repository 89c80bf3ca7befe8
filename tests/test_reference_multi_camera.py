"""Reference of the multi-camera projection + masked bilinear sampling (docs/design.md §7), checked against
an independent loop implementation (explicit loops over b, q, cam, level with a hand-written
bilinear zero-padding sampler, float64), against DETR3D's feature_sampling / cross attention
weighting, with float64 gradcheck, edge cases and argument checks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from livip3d.reference.multi_camera import (
    detr3d_cross_attention_sum,
    detr3d_feature_sampling,
    detr3d_img_metas,
    multi_camera_sample,
)

from helpers import (
    CAMERA_BAD as BAD,
    CAMERA_CONFIGS as CONFIGS,
    CAMERA_EPS as EPS,
    CAMERA_RANGE as SMALL_RANGE,
    EDGE_CAMERAS,
    EDGE_HEIGHT as H,
    EDGE_RANGE,
    EDGE_WIDTH as W,
    NUSCENES_RANGE,
    camera_base_args as base_args,
    camera_gradcheck_problem as gradcheck_problem,
    edge_queries,
    loop_project,
    nuscenes_rig,
    random_camera_problem as random_problem,
)


# ------------------------------------------------------------------ independent loop version
def loop_bilinear(image: np.ndarray, gx: float, gy: float) -> np.ndarray:
    """grid_sample(bilinear, zeros, align_corners=False) of one (C, H, W) image at one point."""
    _, height, width = image.shape
    x = ((gx + 1) * width - 1) / 2
    y = ((gy + 1) * height - 1) / 2
    x0, y0 = math.floor(x), math.floor(y)
    tx, ty = x - x0, y - y0
    acc = np.zeros(image.shape[0])
    for yi, wy in ((y0, 1 - ty), (y0 + 1, ty)):
        for xi, wx in ((x0, 1 - tx), (x0 + 1, tx)):
            if 0 <= xi < width and 0 <= yi < height:  # out-of-image neighbours contribute 0
                acc += wx * wy * image[:, yi, xi]
    return acc


def loop_multi_camera_sample(feats, ref, lidar2img, logits, pc_range, image_size, weight_mode="softmax", eps=EPS):
    feats = [f.detach().cpu().to(torch.float64).numpy() for f in feats]
    points = ref.detach().cpu().to(torch.float64).tolist()
    matrices = lidar2img.detach().cpu().to(torch.float64).tolist()
    z = logits.detach().cpu().to(torch.float64).tolist()
    batch, cams, channels = feats[0].shape[:3]
    levels = len(feats)
    queries = ref.shape[1]
    if isinstance(image_size, torch.Tensor) and image_size.dim() == 3:
        sizes = image_size.to(torch.float64).tolist()
    else:
        sizes = [[[float(image_size[0]), float(image_size[1])]] * cams] * batch
    out = np.zeros((batch, queries, channels))
    mask = np.zeros((batch, queries, cams), dtype=bool)
    for b in range(batch):
        for q in range(queries):
            grids = {}
            for cam in range(cams):
                height, width = sizes[b][cam]
                gx, gy, _, valid = loop_project(points[b][q], matrices[b][cam], pc_range, height, width, eps)
                mask[b, q, cam] = valid
                if valid:
                    grids[cam] = (gx, gy)
            entries = [(cam, level) for cam in sorted(grids) for level in range(levels)]
            if not entries:
                continue
            values = {(cam, level): z[b][q][cam * levels + level] for cam, level in entries}
            if weight_mode == "softmax":
                top = max(values.values())
                exps = {k: math.exp(v - top) for k, v in values.items()}
                total = sum(exps.values())
                weights = {k: e / total for k, e in exps.items()}
            else:
                weights = {k: 1.0 / (1.0 + math.exp(-v)) for k, v in values.items()}
            for cam, level in entries:
                out[b, q] += weights[cam, level] * loop_bilinear(feats[level][b, cam], *grids[cam])
    return torch.from_numpy(out), torch.from_numpy(mask)


def assert_matches_loop(feats, ref, lidar2img, logits, pc_range, image_size, weight_mode, tol):
    out, mask = multi_camera_sample(feats, ref, lidar2img, logits, pc_range, image_size, weight_mode)
    expected, expected_mask = loop_multi_camera_sample(feats, ref, lidar2img, logits, pc_range, image_size, weight_mode)
    assert out.shape == expected.shape and out.dtype == feats[0].dtype
    assert mask.dtype == torch.bool and mask.shape == expected_mask.shape
    assert torch.equal(mask, expected_mask), f"mask differs at {torch.nonzero(mask != expected_mask).tolist()}"
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.to(torch.float64), expected, rtol=tol, atol=tol)
    return out, mask


# -------------------------------------------------------------------- against the loop version
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_random_matches_loop(config, dtype, np_rng):
    cfg = dict(CONFIGS[config])
    weight_mode = cfg.pop("weight_mode")
    feats, ref, lidar2img, logits, image_size = random_problem(np_rng, dtype=dtype, **cfg)
    tol = 1e-10 if dtype == torch.float64 else 2e-4
    _, mask = assert_matches_loop(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode, tol)
    assert mask.any(), "the problem should have valid (query, camera) pairs"
    assert (~mask).any()


def test_half_features_computed_in_float32(np_rng):
    feats, ref, lidar2img, logits, image_size = random_problem(np_rng, 2, 10, 3, 4, [(6, 8), (3, 4)], True,
                                                               dtype=torch.float32)
    half = [f.half() for f in feats]
    out, mask = multi_camera_sample(half, ref, lidar2img, logits, SMALL_RANGE, image_size)
    assert out.dtype == torch.float16
    expected, expected_mask = multi_camera_sample([f.float() for f in half], ref, lidar2img, logits, SMALL_RANGE,
                                                  image_size)
    assert torch.equal(mask, expected_mask)
    assert torch.equal(out, expected.half())


def test_image_size_forms_agree(np_rng):
    feats, ref, lidar2img, logits, _ = random_problem(np_rng, 2, 12, 3, 2, [(6, 8), (3, 4)], False)
    pair = multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, (48, 64))
    as_tensor = multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, torch.tensor([48.0, 64.0]))
    per_camera = multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE,
                                     torch.tensor([48, 64]).expand(2, 3, 2))
    for other in (as_tensor, per_camera):
        assert torch.equal(pair[0], other[0]) and torch.equal(pair[1], other[1])


# ---------------------------------------------------------------------------- exact edges
@pytest.mark.parametrize("weight_mode", ["softmax", "sigmoid"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_exact_edges(dtype, weight_mode, np_rng):
    queries = edge_queries(dtype)
    ref = torch.tensor([[q for q, _ in queries]], dtype=dtype)
    expected_mask = torch.tensor([[m for _, m in queries]])
    lidar2img = torch.tensor([EDGE_CAMERAS], dtype=dtype)
    feats = [torch.from_numpy(np_rng.normal(size=(1, 3, 2, h, w))).to(dtype) for h, w in [(4, 8), (2, 3)]]
    logits = torch.from_numpy(np_rng.normal(size=(1, len(queries), 6))).to(dtype)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    out, mask = assert_matches_loop(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W), weight_mode, tol)
    assert torch.equal(mask, expected_mask)
    # Rows with no valid camera are exactly zero.
    none = ~expected_mask[0].any(-1)
    assert torch.equal(out[0, none], torch.zeros_like(out[0, none]))
    # The behind-camera points of cam2 do project inside the bounds: only the depth test drops them.
    for (point, valid) in queries[:8]:
        gx, gy, d, ok = loop_project(point, EDGE_CAMERAS[2], EDGE_RANGE, H, W)
        assert -1 < gx < 1 and -1 < gy < 1 and d <= EPS and not ok


@pytest.mark.parametrize("weight_mode", ["softmax", "sigmoid"])
def test_invalid_pairs_touch_nothing(weight_mode):
    """Finite points valid in no camera, some of whose raw projections land on the image (behind
    cam2) or on its edge (cam0), over all-inf features: zero output, zero gradients everywhere
    (the raw grid must not reach grid_sample, nor its gradient the points)."""
    ref = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]], dtype=torch.float64,
                       requires_grad=True)
    lidar2img = torch.tensor([EDGE_CAMERAS], dtype=torch.float64, requires_grad=True)
    feats = [torch.full((1, 3, 2, h, w), math.inf, dtype=torch.float64, requires_grad=True) for h, w in [(4, 8), (2, 3)]]
    logits = torch.randn(1, 4, 6, dtype=torch.float64, requires_grad=True)
    out, mask = multi_camera_sample(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W), weight_mode)
    assert not mask.any()
    assert torch.equal(out, torch.zeros_like(out))
    for grad in torch.autograd.grad(out.sum(), [*feats, logits, ref, lidar2img]):
        assert torch.equal(grad, torch.zeros_like(grad))


def test_softmax_is_joint_over_cameras_and_levels():
    """Constant features 1 (per level l: value l + 1) at the image centre of two cameras: the output
    is the softmax-weighted mean of the level values over both cameras' entries."""
    ref = torch.tensor([[[0.5, 0.5, 0.5]]], dtype=torch.float64)
    lidar2img = torch.tensor([EDGE_CAMERAS], dtype=torch.float64)
    feats = [torch.full((1, 3, 1, 4, 4), float(level + 1), dtype=torch.float64) for level in range(2)]
    logits = torch.tensor([[[0.3, -1.0, 2.0, 0.5, 9.0, 9.0]]], dtype=torch.float64)  # cam2 invalid
    out, mask = multi_camera_sample(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W))
    assert mask.tolist() == [[[True, True, False]]]
    alpha = torch.softmax(logits[0, 0, :4], 0)
    torch.testing.assert_close(out[0, 0, 0], (alpha * torch.tensor([1.0, 2.0, 1.0, 2.0], dtype=torch.float64)).sum(),
                               rtol=1e-14, atol=1e-14)
    out_sig, _ = multi_camera_sample(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W), "sigmoid")
    expected = (torch.sigmoid(logits[0, 0, :4]) * torch.tensor([1.0, 2.0, 1.0, 2.0], dtype=torch.float64)).sum()
    torch.testing.assert_close(out_sig[0, 0, 0], expected, rtol=1e-14, atol=1e-14)


def test_outside_every_camera_is_zero_with_zero_gradients(np_rng):
    lidar2img = nuscenes_rig(2)
    ref = torch.tensor(np_rng.random((2, 20, 3)))
    ref[..., 2] = 0.0  # z = -5 m ...
    ref[..., :2] = 0.5 + 0.01 * (ref[..., :2] - 0.5)  # ... within 0.5 m of the cameras: below every view
    feats = [torch.randn(2, 6, 3, 5, 7, dtype=torch.float64, requires_grad=True)]
    logits = torch.randn(2, 20, 6, dtype=torch.float64, requires_grad=True)
    ref.requires_grad_(True)
    for weight_mode in ("softmax", "sigmoid"):
        out, mask = multi_camera_sample(feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), weight_mode)
        assert not mask.any()
        assert torch.equal(out, torch.zeros_like(out))
        grads = torch.autograd.grad(out.sum(), [feats[0], logits, ref])
        for grad in grads:
            assert torch.equal(grad, torch.zeros_like(grad))


def test_nonfinite_points_and_features_do_not_leak():
    """NaN / inf points are invalid: zero output rows and zero, finite gradients; non-finite feature
    values that only invalid pairs would touch do not leak either."""
    lidar2img = nuscenes_rig(1).requires_grad_(True)
    ref = torch.tensor([[[0.75, 0.5, 0.5], [math.nan, 0.5, 0.5], [0.5, math.inf, 0.5], [0.5, 0.5, -math.inf],
                         [math.nan, math.nan, math.nan], [0.5, 0.25, 0.55]]], dtype=torch.float64,
                       requires_grad=True)
    feats = [torch.randn(1, 6, 4, 29, 50, dtype=torch.float64, requires_grad=True),
             torch.randn(1, 6, 4, 15, 25, dtype=torch.float64, requires_grad=True)]
    logits = torch.randn(1, 6, 12, dtype=torch.float64, requires_grad=True)
    for weight_mode in ("softmax", "sigmoid"):
        out, mask = multi_camera_sample(feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), weight_mode)
        assert mask[0, 0].any() and mask[0, 5].any() and not mask[0, 1:5].any()
        assert torch.isfinite(out).all()
        assert torch.equal(out[0, 1:5], torch.zeros_like(out[0, 1:5]))
        grads = torch.autograd.grad(out.sum(), [feats[0], feats[1], logits, ref, lidar2img])
        assert all(torch.isfinite(g).all() for g in grads)
        assert torch.equal(grads[3][0, 1:5], torch.zeros_like(grads[3][0, 1:5]))
        assert grads[3][0, 0].abs().sum() > 0 and grads[3][0, 5].abs().sum() > 0  # not detached
    # Every pair invalid and every feature value inf: still exactly zero, no NaN anywhere.
    bad_feats = [torch.full((1, 6, 4, 3, 5), math.inf, dtype=torch.float64, requires_grad=True)]
    bad_ref = ref[:, 1:5].detach().requires_grad_(True)
    out, mask = multi_camera_sample(bad_feats, bad_ref, lidar2img, logits[:, 1:5, :6], NUSCENES_RANGE,
                                    (900, 1600))
    assert not mask.any() and torch.equal(out, torch.zeros_like(out))
    for grad in torch.autograd.grad(out.sum(), [bad_feats[0], bad_ref]):
        assert torch.equal(grad, torch.zeros_like(grad))


# -------------------------------------------------------------------------- realistic cameras
def test_realistic_six_cameras(np_rng):
    """nuScenes-like rig, features of the padded 928 x 1600 input (strides 32 / 64) normalized by the
    unpadded 900 x 1600 image, as DETR3D does: a query is seen by about one camera."""
    batch, queries = 2, 2000
    lidar2img = nuscenes_rig(batch)
    ref = torch.from_numpy(np_rng.random((batch, queries, 3)))
    ref[..., 2] = 0.35 + 0.35 * ref[..., 2]  # z from -2.2 m to 0.6 m
    logits = torch.from_numpy(np_rng.normal(size=(batch, queries, 12)))
    feats = [torch.from_numpy(np_rng.normal(size=(batch, 6, 3, 29, 50))),
             torch.from_numpy(np_rng.normal(size=(batch, 6, 3, 15, 25)))]
    out, mask = multi_camera_sample(feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600))
    seen = mask.sum(-1).double()
    assert 0.9 < float(seen.mean()) < 1.2, float(seen.mean())
    assert int(seen.max()) <= 2
    assert float((seen == 1).double().mean()) > 0.85
    # The loop version on a slice, with one (H, W) for all and with per-camera sizes.
    small = slice(0, 40)
    sub = ([f for f in feats], ref[:, small], lidar2img, logits[:, small])
    assert_matches_loop(*sub, NUSCENES_RANGE, (900, 1600), "softmax", 1e-10)
    per_camera = torch.tensor([[900.0, 1600.0]] * 6).repeat(batch, 1, 1)
    per_camera[:, ::2] = torch.tensor([928.0, 1600.0])  # padded size on half of the cameras
    per_camera[1, 3] = torch.tensor([544.0, 900.0])  # and a reduced-resolution one
    assert_matches_loop(*sub, NUSCENES_RANGE, per_camera, "sigmoid", 1e-10)


def test_empty_queries_and_batch(np_rng):
    feats, ref, lidar2img, logits, image_size = random_problem(np_rng, 2, 5, 3, 4, [(6, 8), (3, 4)], True)
    out, mask = multi_camera_sample(feats, ref[:, :0], lidar2img, logits[:, :0], SMALL_RANGE, image_size)
    assert out.shape == (2, 0, 4) and mask.shape == (2, 0, 3)
    out, mask = multi_camera_sample([f[:0] for f in feats], ref[:0], lidar2img[:0], logits[:0], SMALL_RANGE,
                                    (48, 64))
    assert out.shape == (0, 5, 4) and mask.shape == (0, 5, 3)


# ------------------------------------------------------------------------------ gradients
@pytest.mark.parametrize("weight_mode", ["softmax", "sigmoid"])
def test_gradcheck(weight_mode, seed):
    feats, ref, lidar2img, logits = gradcheck_problem(seed)
    _, mask = multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, (48, 64), weight_mode)
    assert mask.any() and (~mask.any(-1)).any()

    def fn(f0, f1, lg, rp):
        return multi_camera_sample([f0, f1], rp, lidar2img, lg, SMALL_RANGE, (48, 64), weight_mode)[0]

    assert torch.autograd.gradcheck(fn, (*feats, logits, ref), eps=1e-6, atol=1e-6, rtol=1e-4)
    # The reference-point gradient is really there (DETR3D detaches; we do not).
    grad = torch.autograd.grad(fn(*feats, logits, ref).square().sum(), ref)[0]
    seen = mask.any(-1)
    assert (grad[seen].abs().sum(-1) > 0).all()
    assert torch.equal(grad[~seen], torch.zeros_like(grad[~seen]))


# --------------------------------------------------------------------------------- DETR3D
def detr3d_problem(np_rng, dtype, batch=2, queries=60):
    lidar2img = nuscenes_rig(batch).to(dtype)
    ref = torch.from_numpy(np_rng.random((batch, queries, 3))).to(dtype)
    ref[..., 2] = 0.3 + 0.45 * ref[..., 2]
    ref[0, 3] = math.nan
    ref[1, 7, 1] = math.inf
    ref[1, 8] = torch.tensor([0.5, 0.5, 0.0], dtype=dtype)  # below every camera
    feats = [torch.from_numpy(np_rng.normal(size=(batch, 6, 4, h, w))).to(dtype) for h, w in [(29, 50), (15, 25), (8, 13)]]
    logits = torch.from_numpy(np_rng.normal(size=(batch, queries, 18))).to(dtype)
    # img_metas as DETR3D's data pipeline gives them: numpy matrices, (H, W, 3) shapes.
    img_metas = [{"lidar2img": [m.numpy().astype(np.float64) for m in sample],
                  "img_shape": [(900, 1600, 3)] * 6} for sample in lidar2img]
    return feats, ref, lidar2img, logits, img_metas


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_detr3d_sigmoid_equivalence(dtype, np_rng):
    feats, ref, lidar2img, logits, img_metas = detr3d_problem(np_rng, dtype)
    detr3d_out, detr3d_mask = detr3d_cross_attention_sum(feats, ref, NUSCENES_RANGE, img_metas, logits)
    out, mask = multi_camera_sample(feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), "sigmoid")
    assert torch.equal(mask, detr3d_mask)
    assert mask.any() and not mask[0, 3].any() and not mask[1, 7].any() and not mask[1, 8].any()
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(out, detr3d_out, rtol=tol, atol=tol)
    # img_metas built from tensors give the same.
    again, _ = detr3d_cross_attention_sum(feats, ref, NUSCENES_RANGE, detr3d_img_metas(lidar2img, (900, 1600)), logits)
    assert torch.equal(again, detr3d_out)


def test_detr3d_gradients_match_on_finite_points(np_rng):
    feats, ref, lidar2img, logits, img_metas = detr3d_problem(np_rng, torch.float64, queries=30)
    ref[0, 3] = 0.25  # finite points only: DETR3D lets NaN points give NaN gradients
    ref[1, 7, 1] = 0.75
    inputs = [f.clone().requires_grad_(True) for f in feats] + [logits.clone().requires_grad_(True),
                                                                ref.clone().requires_grad_(True)]
    weight = torch.randn(2, 30, 4, dtype=torch.float64)
    ours = multi_camera_sample(inputs[:3], inputs[4], lidar2img, inputs[3], NUSCENES_RANGE, (900, 1600), "sigmoid")[0]
    grads = torch.autograd.grad((ours * weight).sum(), inputs)
    theirs = detr3d_cross_attention_sum(inputs[:3], inputs[4], NUSCENES_RANGE, img_metas, inputs[3])[0]
    expected = torch.autograd.grad((theirs * weight).sum(), inputs)
    for grad, exp in zip(grads, expected):
        torch.testing.assert_close(grad, exp, rtol=1e-9, atol=1e-9)
    assert grads[4].abs().sum() > 0


def test_detr3d_feature_sampling_outputs(np_rng):
    feats, ref, lidar2img, logits, img_metas = detr3d_problem(np_rng, torch.float64, queries=20)
    ref3d, sampled, mask = detr3d_feature_sampling(feats, ref, NUSCENES_RANGE, img_metas)
    batch, queries, cams, channels, levels = 2, 20, 6, 4, 3
    assert sampled.shape == (batch, channels, queries, cams, 1, levels)
    assert mask.shape == (batch, 1, queries, cams, 1, 1) and mask.dtype == torch.bool
    # DETR3D returns a clone of the normalized input points (fed to inverse_sigmoid by its caller).
    assert ref3d.shape == (batch, queries, 3) and torch.equal(ref3d.nan_to_num(-7), ref.nan_to_num(-7))
    assert ref3d.data_ptr() != ref.data_ptr()
    # Mask and valid samples against the loop version.
    points, matrices = ref.tolist(), lidar2img.tolist()
    for b in range(batch):
        for q in range(queries):
            for cam in range(cams):
                gx, gy, _, valid = loop_project(points[b][q], matrices[b][cam], NUSCENES_RANGE, 900.0, 1600.0)
                assert bool(mask[b, 0, q, cam, 0, 0]) == valid
                if valid:
                    for level in range(levels):
                        expected = loop_bilinear(feats[level][b, cam].numpy(), gx, gy)
                        np.testing.assert_allclose(sampled[b, :, q, cam, 0, level].numpy(), expected,
                                                   rtol=1e-10, atol=1e-10)
    # DETR3D's raw samples are NaN at the NaN point; its caller's nan_to_num removes them.
    assert torch.isnan(sampled[0, :, 3]).all()


# ---------------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("change, error, match", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_arguments(change, error, match):
    args = base_args()
    multi_camera_sample(**args)  # the base arguments are fine
    change(args)
    with pytest.raises(error, match=match):
        multi_camera_sample(**args)
