"""multi_camera_gather: the unweighted per-camera, per-level samples of the multi-camera projection
(docs/design.md §8) against a pure-torch gather built from the reference projection and F.grid_sample, and
against DETR3D's feature_sampling; gradients, gradcheck, opcheck, fake tensors, bad arguments,
a randomized sweep, and CUDA tests."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from livip3d import ops
from livip3d.reference.multi_camera import detr3d_feature_sampling, detr3d_img_metas

from helpers import (
    CAMERA_BAD as BAD,
    CAMERA_CONFIGS as CONFIGS,
    CAMERA_GRAD_TOL as GRAD_TOL,
    CAMERA_RANGE as SMALL_RANGE,
    CAMERA_TOL as TOL,
    NUSCENES_RANGE,
    assert_camera_out_close as assert_out_close,
    camera_base_args as base_args,
    camera_gradcheck_problem as gradcheck_problem,
    camera_problem as problem,
    gather_backward,
    nuscenes_rig,
    random_camera_problem as random_problem,
    reference_gather,
    to_cuda,
)


def assert_all_close(got, expected, tol):
    for i, (a, e) in enumerate(zip(got, expected)):
        assert a.shape == e.shape and a.dtype == e.dtype, i
        assert torch.isfinite(a).all(), i
        scale = max(1.0, float(e.abs().max())) if e.numel() else 1.0
        torch.testing.assert_close(a, e, rtol=tol["rtol"], atol=tol["atol"] * scale, msg=lambda m: f"grad {i}: {m}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_forward_and_backward_match_reference(config, dtype, np_rng):
    feats, ref, lidar2img, _, image_size = problem(np_rng, config, dtype)
    sampled, mask = ops.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    expected, e_mask = reference_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    assert sampled.shape == (ref.shape[0], ref.shape[1], feats[0].shape[1], len(feats), feats[0].shape[2])
    assert sampled.dtype == dtype and torch.equal(mask, e_mask) and mask.any() and (~mask).any()
    assert bool((expected != 0).any())
    assert torch.equal(sampled[~mask], torch.zeros_like(sampled[~mask]))
    torch.testing.assert_close(sampled, expected, **TOL[dtype])
    grad = torch.from_numpy(np_rng.normal(size=tuple(sampled.shape))).to(dtype)
    _, _, got = gather_backward(ops.multi_camera_gather, feats, ref, lidar2img, SMALL_RANGE, image_size, grad)
    _, _, e_grads = gather_backward(reference_gather, feats, ref, lidar2img, SMALL_RANGE, image_size, grad)
    assert all(bool((g != 0).any()) for g in e_grads)
    assert_all_close(got, e_grads, GRAD_TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_detr3d_feature_sampling_where_valid(dtype, np_rng):
    """DETR3D's layout (B, C, Nq, Ncam, 1, L) is a permutation of ours; its samples where the mask
    is False (raw, or NaN for NaN points) are ours times the mask."""
    lidar2img = nuscenes_rig(2).to(dtype)
    ref = torch.from_numpy(np_rng.random((2, 50, 3))).to(dtype)
    ref[..., 2] = 0.3 + 0.45 * ref[..., 2]
    ref[0, 3] = math.nan
    feats = [torch.from_numpy(np_rng.normal(size=(2, 6, 4, h, w))).to(dtype) for h, w in [(29, 50), (15, 25)]]
    sampled, mask = ops.multi_camera_gather(feats, ref, lidar2img, NUSCENES_RANGE, (900, 1600))
    img_metas = detr3d_img_metas(lidar2img, (900, 1600))
    _, detr3d, detr3d_mask = detr3d_feature_sampling(feats, ref, NUSCENES_RANGE, img_metas)
    assert torch.equal(mask, detr3d_mask.reshape(2, 50, 6)) and mask.any()
    ours = sampled.permute(0, 4, 1, 2, 3).unsqueeze(4)  # (B, C, Nq, Ncam, 1, L)
    theirs = torch.nan_to_num(detr3d) * detr3d_mask
    torch.testing.assert_close(ours, theirs, **TOL[dtype])


def test_sample_is_weighted_gather(np_rng):
    """multi_camera_sample in sigmoid mode = sum over cameras and levels of sigmoid(logit) * gather."""
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 3, torch.float64)
    sampled, mask = ops.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    out, out_mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, "sigmoid")
    weights = torch.sigmoid(logits).view(*sampled.shape[:4], 1)
    assert torch.equal(mask, out_mask)
    torch.testing.assert_close((weights * sampled).sum((2, 3)), out, rtol=1e-12, atol=1e-12)


def test_nonfinite_points_give_zeros_and_zero_gradients():
    lidar2img = nuscenes_rig(1)
    ref = torch.tensor([[[0.75, 0.5, 0.5], [math.nan, 0.5, 0.5], [0.5, math.inf, 0.5], [0.5, 0.5, 0.0]]],
                       dtype=torch.float64)
    feats = [torch.randn(1, 6, 3, 29, 50, dtype=torch.float64)]
    grad = torch.randn(1, 4, 6, 1, 3, dtype=torch.float64)
    sampled, mask, grads = gather_backward(ops.multi_camera_gather, feats, ref, lidar2img, NUSCENES_RANGE,
                                           (900, 1600), grad)
    assert mask[0, 0].any() and not mask[0, 1:].any()
    assert torch.equal(sampled[0, 1:], torch.zeros_like(sampled[0, 1:]))
    assert torch.isfinite(grads[1]).all() and torch.equal(grads[1][0, 1:], torch.zeros_like(grads[1][0, 1:]))
    assert grads[1][0, 0].abs().sum() > 0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_and_bfloat16_cpu(dtype, np_rng):
    feats, ref, lidar2img, _, image_size = problem(np_rng, 3, torch.float32)
    low = [f.to(dtype) for f in feats]
    sampled, mask = ops.multi_camera_gather(low, ref, lidar2img, SMALL_RANGE, image_size)
    expected, e_mask = reference_gather([f.float() for f in low], ref, lidar2img, SMALL_RANGE, image_size)
    assert sampled.dtype == dtype and torch.equal(mask, e_mask)
    # Computed in float32 and rounded once, as the reference at this precision does.
    assert torch.equal(sampled, expected.to(dtype))


def test_gradcheck(seed):
    feats, ref, lidar2img, _ = gradcheck_problem(seed)

    def fn(f0, f1, rp):
        return ops.multi_camera_gather([f0, f1], rp, lidar2img, SMALL_RANGE, (48, 64))[0]

    assert torch.autograd.gradcheck(fn, (*feats, ref), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(dtype, np_rng):
    feats, ref, lidar2img, _, image_size = problem(np_rng, 1, dtype)
    feats = [f.requires_grad_() for f in feats]
    ref = ref.nan_to_num(0.5).requires_grad_()
    torch.library.opcheck(torch.ops.livip3d.multi_camera_gather.default,
                          (feats, ref, lidar2img, list(SMALL_RANGE), image_size, 1e-5))
    sampled, _ = ops.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    torch.library.opcheck(torch.ops.livip3d._multi_camera_gather_backward.default,
                          (torch.randn_like(sampled), [f.detach() for f in feats], ref.detach(), lidar2img,
                           list(SMALL_RANGE), image_size, 1e-5))


def test_empty_queries(np_rng):
    feats, ref, lidar2img, _, image_size = random_problem(np_rng, 2, 5, 3, 4, [(6, 8), (3, 4)], True)
    feats = [f.requires_grad_() for f in feats]
    sampled, mask = ops.multi_camera_gather(feats, ref[:, :0], lidar2img, SMALL_RANGE, image_size)
    assert sampled.shape == (2, 0, 3, 2, 4) and mask.shape == (2, 0, 3)
    grads = torch.autograd.grad(sampled.sum(), feats)
    assert all(torch.equal(g, torch.zeros_like(f)) for g, f in zip(grads, feats))


# The sample op's bad-argument cases that concern the shared arguments.
GATHER_BAD = [b for b in BAD if not b[0].startswith(("logits", "weight_mode"))]


def _gather_args(args):
    return {k: v for k, v in args.items() if k not in ("logits", "weight_mode")}


@pytest.mark.parametrize("change, error, match", [b[1:] for b in GATHER_BAD], ids=[b[0] for b in GATHER_BAD])
@pytest.mark.parametrize("fake", [False, True])
def test_bad_arguments(change, error, match, fake):
    from torch._subclasses.fake_tensor import FakeTensorMode

    args = base_args()
    change(args)
    args = _gather_args(args)
    if not fake:
        with pytest.raises(error, match=match):
            ops.multi_camera_gather(**args)
        return
    with FakeTensorMode() as mode:
        fake_args = {}
        for key, value in args.items():
            if isinstance(value, torch.Tensor):
                value = mode.from_tensor(value)
            elif isinstance(value, list) and value and all(isinstance(v, torch.Tensor) for v in value):
                value = [mode.from_tensor(v) for v in value]
            fake_args[key] = value
        with pytest.raises(error, match=match):
            ops.multi_camera_gather(**fake_args)


def test_random_sweep(seed):
    """>= 1000 tiny random problems against the reference gather, float64 and float32."""
    rng = np.random.default_rng(seed)
    for trial in range(1000):
        dtype = torch.float64 if trial % 2 else torch.float32
        levels = [(int(rng.integers(1, 7)), int(rng.integers(1, 7))) for _ in range(int(rng.integers(1, 4)))]
        shape = dict(batch=int(rng.integers(1, 3)), queries=int(rng.integers(1, 7)), cams=int(rng.integers(1, 4)),
                     channels=int(rng.integers(1, 4)), level_sizes=levels, per_camera=bool(rng.integers(0, 2)))
        feats, ref, lidar2img, _, image_size = random_problem(rng, dtype=dtype, **shape)
        sampled, mask = ops.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
        expected, e_mask = reference_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
        assert torch.equal(mask, e_mask), f"trial {trial}, {shape}, {dtype}"
        assert_out_close(sampled, expected, dtype, msg=f"trial {trial}, {shape}, {dtype}")


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("config", [1, 3, 4])
def test_cuda_matches_reference(config, dtype, np_rng):
    feats, ref, lidar2img, _, image_size = problem(np_rng, config, torch.float64)
    feats = [f.to(dtype) for f in feats]
    if dtype != torch.float64:
        ref, lidar2img = ref.float(), lidar2img.float()
    grad = torch.from_numpy(np_rng.normal(size=(ref.shape[0], ref.shape[1], feats[0].shape[1], len(feats),
                                                feats[0].shape[2]))).to(dtype)
    cuda_args = to_cuda([feats, ref, lidar2img, SMALL_RANGE, image_size, grad])
    sampled, mask, got = gather_backward(ops.multi_camera_gather, *cuda_args)
    high = [f.double() if dtype == torch.float64 else f.float() for f in feats]
    expected, e_mask, e_grads = gather_backward(reference_gather, high, ref, lidar2img, SMALL_RANGE, image_size,
                                                grad.to(high[0].dtype))
    assert torch.equal(mask.cpu(), e_mask)
    low = dtype in (torch.float16, torch.bfloat16)
    tol = dict(rtol=1e-2, atol=1e-2) if low else TOL[dtype]
    torch.testing.assert_close(sampled.cpu().to(expected.dtype), expected, **tol)
    grad_tol = dict(rtol=2e-2, atol=2e-2) if low else (GRAD_TOL[dtype] if dtype == torch.float64
                                                       else dict(rtol=1e-4, atol=1e-5))
    assert_all_close([g.cpu().to(e.dtype) for g, e in zip(got, e_grads)], e_grads, grad_tol)
