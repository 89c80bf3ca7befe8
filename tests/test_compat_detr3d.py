"""livip3d.compat.detr3d against a faithful pure-torch re-implementation of DETR3D (detr3d_original):
same outputs and gradients (inputs and every parameter), checkpoints loading both ways, swapping
DETR3D's modules in a model.

The drop-in module runs on `livip3d.ops.multi_camera_sample`. Every comparison of the module runs
twice: on the fused op ("fused", skipped while the op is not built) and with the op replaced by
its pure-torch reference ("reference"), which checks the compat layer's own math (the num_points
aggregation, the metas, the layout) independently of the kernel. `feature_sampling` runs on the
fused gather `livip3d.ops.multi_camera_gather`.
"""
from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn as nn

import detr3d_original as original
from livip3d import ops
from livip3d.compat import detr3d as compat
from livip3d.reference import multi_camera as reference_op
from helpers import CAMERA_RANGE as SMALL_RANGE, random_camera_problem as random_problem

FUSED = hasattr(ops, "multi_camera_sample")
PC_RANGE = list(SMALL_RANGE)
IMAGE_SIZE = (48, 64)  # random_problem's (H, W) with per_camera=False


@pytest.fixture(params=["fused", "reference"])
def backend(request, monkeypatch):
    if request.param == "fused":
        if not FUSED:
            pytest.skip("livip3d.ops.multi_camera_sample is not built in this tree yet")
    else:
        monkeypatch.setattr(ops, "multi_camera_sample", reference_op.multi_camera_sample, raising=False)
    return request.param


# --------------------------------------------------------------------------------- problems
def img_metas(lidar2img: torch.Tensor, as_tensors: bool = False) -> list[dict]:
    """DETR3D-style metas: per sample Ncam 4x4 numpy arrays (or tensors). Only
    img_metas[0]['img_shape'][0] is meant to be used: the other entries are deliberately wrong."""
    batch, cams = lidar2img.shape[:2]
    metas = []
    for b in range(batch):
        shapes = [(IMAGE_SIZE[0], IMAGE_SIZE[1], 3) if (b, c) == (0, 0) else (7, 5, 3) for c in range(cams)]
        matrices = [lidar2img[b, c].clone() if as_tensors else lidar2img[b, c].numpy() for c in range(cams)]
        metas.append({"lidar2img": matrices, "img_shape": shapes})
    return metas


def problem(rng, batch=2, queries=30, cams=4, channels=8, level_sizes=((6, 8), (3, 4), (2, 2)),
            dtype=torch.float64, finite=True):
    """Features, reference points, lidar2img (float64) and the metas: random rigs, half the queries
    aimed into a random camera, the others anywhere (behind cameras, outside every image), points
    outside [0, 1] (clamped by inverse_sigmoid); non-finite points only when finite=False."""
    feats, ref, lidar2img, _, _ = random_problem(rng, batch, queries, cams, channels, list(level_sizes),
                                                 per_camera=False, dtype=dtype)
    if finite:
        bad = ~torch.isfinite(ref)
        ref[bad] = torch.from_numpy(rng.uniform(-0.3, 1.3, int(bad.sum()))).to(dtype)
    return feats, ref, lidar2img


def randomize(module: nn.Module, rng, saturate: bool = False) -> nn.Module:
    """Random non-trivial weights (DETR3D initializes attention_weights to zero, which would make
    every sigmoid 1/2). With saturate, attention logits at +-40 and -200 (sigmoids 1, ~0 and 0)."""
    def normal(p, scale):
        return torch.from_numpy(rng.normal(size=tuple(p.shape)) * scale).to(p.dtype)

    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.copy_(1 + normal(m.weight, 0.2))
                m.bias.copy_(normal(m.bias, 0.2))
            elif isinstance(m, nn.Linear):
                m.weight.copy_(normal(m.weight, 2 / math.sqrt(m.in_features)))
                m.bias.copy_(normal(m.bias, 1.0))
        attentions = [m for m in module.modules() if hasattr(m, "attention_weights")] if saturate else []
        for m in attentions:
            bias = m.attention_weights.bias.view(m.num_cams, m.num_points, m.num_levels)
            bias.add_(torch.from_numpy(rng.choice([-40.0, 40.0, 0.0], size=tuple(bias.shape))).to(bias.dtype))
            bias[0, :, 0] = 40.0  # every point's sigmoid rounds to 1 in float32: the sum is num_points
            bias[-1, :, -1] = -200.0  # every sigmoid underflows to 0 in float32
    return module


def pair(rng, dtype, num_points, embed_dims=8, num_cams=4, num_levels=3, dropout=0.0, saturate=False):
    """(DETR3D's module with random weights, ours loaded from its state_dict)."""
    theirs = original.Detr3DCrossAtten(embed_dims=embed_dims, num_heads=2, num_levels=num_levels,
                                       num_points=num_points, num_cams=num_cams, pc_range=PC_RANGE,
                                       dropout=dropout).to(dtype)
    randomize(theirs, rng, saturate)
    ours = compat.Detr3DCrossAtten(embed_dims=embed_dims, num_heads=2, num_levels=num_levels,
                                   num_points=num_points, num_cams=num_cams, pc_range=PC_RANGE,
                                   dropout=dropout).to(dtype)
    ours.load_state_dict(theirs.state_dict())
    return theirs, ours


def tolerances(dtype):
    """Rounding level (the drop-in sums in another order than DETR3D); atol is relative to the
    largest magnitude of the compared tensor. Measured: 3e-16 (float64) and 2e-7 (float32) of it."""
    return dict(rtol=1e-11, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-5, atol=2e-6)


def run(module, query, query_pos, feats, ref, metas, grad_out):
    """Output and the gradients of <output, grad_out> to query, query_pos, the reference points,
    every feature level and every parameter (by name)."""
    inputs = [query, query_pos, ref, *feats]
    leaves = [t.detach().clone().requires_grad_(True) for t in inputs]
    query, query_pos, ref, *feats = leaves
    out = module(query, None, feats, query_pos=query_pos, reference_points=ref, img_metas=metas)
    names, params = zip(*module.named_parameters())
    grads = torch.autograd.grad((out * grad_out).sum(), leaves + list(params))
    return out, dict(zip(["query", "query_pos", "reference_points"] + [f"level{i}" for i in range(len(feats))]
                         + list(names), grads))


def assert_same_module_results(theirs, ours, query, query_pos, feats, ref, metas, rng, tol):
    grad_out = torch.from_numpy(rng.normal(size=tuple(query.shape))).to(device=query.device, dtype=query.dtype)
    out_theirs, grads_theirs = run(theirs, query, query_pos, feats, ref, metas, grad_out)
    out_ours, grads_ours = run(ours, query, query_pos, feats, ref, metas, grad_out)
    assert out_ours.shape == out_theirs.shape == query.shape and out_ours.dtype == query.dtype
    torch.testing.assert_close(out_ours, out_theirs, rtol=tol["rtol"],
                               atol=tol["atol"] * max(float(out_theirs.detach().abs().max()), 1.0))
    assert grads_ours.keys() == grads_theirs.keys()
    for name in grads_theirs:
        scale = max(float(grads_theirs[name].abs().max()), 1.0)
        torch.testing.assert_close(grads_ours[name], grads_theirs[name], rtol=tol["rtol"], atol=tol["atol"] * scale,
                                   msg=lambda m, name=name: f"gradient of {name}: {m}")
    return out_ours, grads_ours


def queries_for(rng, feats, queries, dtype):
    batch, channels = feats[0].shape[0], feats[0].shape[2]
    query = torch.from_numpy(rng.normal(size=(queries, batch, channels))).to(dtype)
    query_pos = torch.from_numpy(rng.normal(size=(queries, batch, channels))).to(dtype)
    return query, query_pos


# ------------------------------------------------------------------------- feature_sampling
@pytest.mark.parametrize("as_tensors", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_feature_sampling_matches_detr3d(dtype, as_tensors, np_rng):
    feats, ref, lidar2img = problem(np_rng, dtype=dtype, finite=False)
    metas = img_metas(lidar2img, as_tensors)
    ref3d, sampled, mask = compat.feature_sampling(feats, ref, PC_RANGE, metas)
    ref3d_o, sampled_o, mask_o = original.feature_sampling(feats, ref, PC_RANGE, metas)
    batch, queries, cams, levels = ref.shape[0], ref.shape[1], lidar2img.shape[1], len(feats)
    assert sampled.shape == sampled_o.shape == (batch, feats[0].shape[2], queries, cams, 1, levels)
    assert sampled.dtype == sampled_o.dtype == dtype
    assert mask.shape == mask_o.shape == (batch, 1, queries, cams, 1, 1) and mask.dtype == torch.bool
    assert torch.equal(mask, mask_o)
    assert mask.any() and (~mask).any()
    torch.testing.assert_close(ref3d, ref3d_o, rtol=0, atol=0, equal_nan=True)
    assert ref3d.data_ptr() != ref.data_ptr()  # a copy, as DETR3D's clone
    # Where the mask holds: DETR3D's samples. Elsewhere ours are 0 and DETR3D's are grid_sample at
    # the raw projection (NaN for non-finite points): what DETR3D's caller makes of them agrees.
    valid = mask.expand_as(sampled)
    torch.testing.assert_close(sampled[valid], sampled_o[valid], **tolerances(dtype))
    assert not sampled[~valid].any()
    assert torch.isnan(sampled_o).any() and not torch.isnan(sampled).any()
    torch.testing.assert_close(sampled * mask, torch.nan_to_num(sampled_o) * mask_o, **tolerances(dtype))


def test_feature_sampling_gradients_match_detr3d(np_rng):
    feats, ref, lidar2img = problem(np_rng)
    metas = img_metas(lidar2img)
    weights = torch.from_numpy(np_rng.normal(size=(2, feats[0].shape[2], ref.shape[1], 4, 1, len(feats))))

    def grads(fn):
        leaves = [t.clone().requires_grad_(True) for t in (ref, *feats)]
        _, sampled, mask = fn(list(leaves[1:]), leaves[0], PC_RANGE, metas)
        return torch.autograd.grad((sampled * mask * weights).sum(), leaves)

    for ours, theirs in zip(grads(compat.feature_sampling), grads(original.feature_sampling)):
        torch.testing.assert_close(ours, theirs, rtol=1e-9, atol=1e-10)


# -------------------------------------------------------------------------- cross attention
@pytest.mark.parametrize("mode", ["eval", "train without dropout"])
@pytest.mark.parametrize("num_points", [1, 2, 5])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cross_attention_matches_detr3d(backend, dtype, num_points, mode, np_rng):
    feats, ref, lidar2img = problem(np_rng, dtype=dtype)
    theirs, ours = pair(np_rng, dtype, num_points, dropout=0.0 if mode != "eval" else 0.1)
    for module in (theirs, ours):
        module.train(mode != "eval")
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], dtype)
    _, grads = assert_same_module_results(theirs, ours, query, query_pos, feats, ref, img_metas(lidar2img),
                                          np_rng, tolerances(dtype))
    # The comparison is not vacuous: the attended features and the reference-point gradient matter.
    assert grads["level0"].abs().sum() > 0 and grads["attention_weights.weight"].abs().sum() > 0
    assert grads["reference_points"].abs().sum() > 0


@pytest.mark.parametrize("num_points", [1, 5])
def test_cross_attention_six_cameras_four_levels(backend, num_points, np_rng):
    """DETR3D's default layout (6 cameras, 4 levels) with E = 32, 8 heads, float32."""
    feats, ref, lidar2img = problem(np_rng, batch=1, queries=50, cams=6, channels=32,
                                    level_sizes=((12, 16), (6, 8), (3, 4), (2, 2)), dtype=torch.float32)
    theirs = randomize(original.Detr3DCrossAtten(embed_dims=32, num_points=num_points, pc_range=PC_RANGE), np_rng)
    ours = compat.Detr3DCrossAtten(embed_dims=32, num_points=num_points, pc_range=PC_RANGE)
    ours.load_state_dict(theirs.state_dict())
    theirs.eval(), ours.eval()
    query, query_pos = queries_for(np_rng, feats, 50, torch.float32)
    assert_same_module_results(theirs, ours, query, query_pos, feats, ref, img_metas(lidar2img), np_rng,
                               tolerances(torch.float32))


@pytest.mark.cuda
@pytest.mark.parametrize("num_points", [1, 5])
def test_cross_attention_on_cuda_matches_detr3d(num_points, np_rng):
    """The drop-in on the CUDA kernel against DETR3D's module on the same GPU, float32."""
    feats, ref, lidar2img = problem(np_rng, batch=2, queries=200, cams=6, channels=32,
                                    level_sizes=((24, 40), (12, 20), (6, 10), (3, 5)), dtype=torch.float32)
    theirs = randomize(original.Detr3DCrossAtten(embed_dims=32, num_points=num_points, pc_range=PC_RANGE), np_rng)
    ours = compat.Detr3DCrossAtten.from_module(theirs)
    theirs, ours = theirs.cuda().eval(), ours.cuda().eval()
    query, query_pos = queries_for(np_rng, feats, 200, torch.float32)
    cuda = lambda t: t.cuda()
    # On the GPU both modules' float32 sums run in other orders than on the CPU (cuBLAS, grid_sample's
    # kernel, the fused op's registers): measured on an H200 (2026-12-12), the largest differences were
    # 3.8e-6 and 5.7e-6 of the output's largest magnitude for 1 and 5 points (the CPU test: 2e-7).
    assert_same_module_results(theirs, ours, cuda(query), cuda(query_pos), [cuda(f) for f in feats], cuda(ref),
                               img_metas(lidar2img), np_rng, dict(rtol=2e-5, atol=2e-5))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_saturated_attention_weights(backend, dtype, np_rng):
    """Logits at +-40 and -200: sigmoids of 1 or ~0, sums over the 5 points of exactly 5 (where
    logit(sum / 5) would be infinite) and of exactly 0 in float32 (where log(sum) would be);
    outputs and gradients stay DETR3D's and finite."""
    feats, ref, lidar2img = problem(np_rng, dtype=dtype)
    theirs, ours = pair(np_rng, dtype, num_points=5, saturate=True)
    theirs.eval(), ours.eval()
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], dtype)
    out, grads = assert_same_module_results(theirs, ours, query, query_pos, feats, ref, img_metas(lidar2img),
                                            np_rng, tolerances(dtype))
    assert torch.isfinite(out).all() and all(torch.isfinite(g).all() for g in grads.values())


def test_dropout_in_train_mode_matches_with_the_same_seed(backend, np_rng):
    feats, ref, lidar2img = problem(np_rng)
    theirs, ours = pair(np_rng, torch.float64, num_points=5, dropout=0.5)
    theirs.train(), ours.train()
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], torch.float64)
    metas = img_metas(lidar2img)
    outs = []
    for module in (theirs, ours):
        torch.manual_seed(1234)  # the only random draw of either forward is the dropout mask
        outs.append(module(query, None, feats, query_pos=query_pos, reference_points=ref, img_metas=metas))
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-9, atol=1e-10)
    ours.eval()
    assert not torch.allclose(outs[1], ours(query, None, feats, query_pos=query_pos, reference_points=ref,
                                            img_metas=metas))


def test_num_points_is_a_sum_of_sigmoids(backend, np_rng):
    """DETR3D's num_points axis only broadcasts: with 5 points whose logits are equal per
    (camera, level), the output equals 1 point's with the attention weighted 5 times."""
    feats, ref, lidar2img = problem(np_rng)
    _, one = pair(np_rng, torch.float64, num_points=1)
    five = compat.Detr3DCrossAtten(embed_dims=8, num_heads=2, num_levels=3, num_points=5, num_cams=4,
                                   pc_range=PC_RANGE, dropout=0.0).double()
    state = one.state_dict()
    # (cam, level) -> (cam, point, level): repeat each camera's block 5 times along the point axis.
    for key in ("attention_weights.weight", "attention_weights.bias"):
        value = state[key].reshape(4, 1, 3, -1)
        state[key] = value.expand(4, 5, 3, value.shape[-1]).reshape(4 * 5 * 3, -1).squeeze(-1)
    five.load_state_dict(state)
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], torch.float64)
    metas = img_metas(lidar2img)
    args = dict(query_pos=query_pos, reference_points=ref, img_metas=metas)
    with torch.no_grad():
        base = one(query, None, feats, **args)
        one.output_proj.weight.mul_(5)
        scaled_one = one(query, None, feats, **args)
        got = five(query, None, feats, **args)
    torch.testing.assert_close(got, scaled_one, rtol=1e-9, atol=1e-10)
    assert not torch.allclose(got, base)


def test_residual_and_no_camera(backend, np_rng):
    feats, ref, lidar2img = problem(np_rng)
    _, ours = pair(np_rng, torch.float64, num_points=5)
    ours.eval()
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], torch.float64)
    metas = img_metas(lidar2img)
    residual = torch.randn_like(query)
    args = dict(query_pos=query_pos, reference_points=ref, img_metas=metas)
    with torch.no_grad():
        plain = ours(query, None, feats, **args)
        with_residual = ours(query, None, feats, residual=residual, **args)
        torch.testing.assert_close(with_residual, plain - query + residual, rtol=1e-12, atol=1e-12)
        # A query seen by no camera gets output_proj(0) = its bias, plus residual and position.
        _, _, mask = original.feature_sampling(feats, ref, PC_RANGE, metas)
        unseen = ~mask.reshape(ref.shape[0], ref.shape[1], -1).any(-1)  # (B, Nq)
        assert unseen.any()
        pos = ours.position_encoder(compat.inverse_sigmoid(ref)).permute(1, 0, 2)
        expected = ours.output_proj.bias + query + pos
        torch.testing.assert_close(plain.permute(1, 0, 2)[unseen], expected.permute(1, 0, 2)[unseen],
                                   rtol=1e-12, atol=1e-12)


def test_bad_arguments(backend, np_rng):
    feats, ref, lidar2img = problem(np_rng)
    _, ours = pair(np_rng, torch.float64, num_points=5)
    query, _ = queries_for(np_rng, feats, ref.shape[1], torch.float64)
    metas = img_metas(lidar2img)
    with pytest.raises(TypeError, match="img_metas"):
        ours(query, None, feats, reference_points=ref)
    with pytest.raises(ValueError, match="num_levels"):
        ours(query, None, feats[:2], reference_points=ref, img_metas=metas)
    with pytest.raises(ValueError, match="num_cams"):
        ours(query, None, feats, reference_points=ref, img_metas=img_metas(lidar2img[:, :3]))
    with pytest.raises(ValueError, match="embed_dims"):
        compat.Detr3DCrossAtten(embed_dims=10, num_heads=4)


# ------------------------------------------------------------------------ checkpoints, swap
def test_state_dict_round_trip(backend, np_rng):
    feats, ref, lidar2img = problem(np_rng)
    theirs, _ = pair(np_rng, torch.float64, num_points=5)
    ours = compat.Detr3DCrossAtten(embed_dims=8, num_heads=2, num_levels=3, num_points=5, num_cams=4,
                                   pc_range=PC_RANGE).double()
    assert list(ours.state_dict()) == list(theirs.state_dict())
    assert all(a.shape == b.shape for a, b in zip(ours.state_dict().values(), theirs.state_dict().values()))
    ours.load_state_dict(theirs.state_dict())  # strict: DETR3D's checkpoint loads unchanged
    back = original.Detr3DCrossAtten(embed_dims=8, num_heads=2, num_levels=3, num_points=5, num_cams=4,
                                     pc_range=PC_RANGE).double()
    back.load_state_dict(ours.state_dict())  # and ours loads into DETR3D's
    for key, value in theirs.state_dict().items():
        assert torch.equal(back.state_dict()[key], value)
    for module in (theirs, ours, back):
        module.eval()
    query, query_pos = queries_for(np_rng, feats, ref.shape[1], torch.float64)
    args = dict(query_pos=query_pos, reference_points=ref, img_metas=img_metas(lidar2img))
    with torch.no_grad():
        expected = theirs(query, None, feats, **args)
        torch.testing.assert_close(ours(query, None, feats, **args), expected, rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(back(query, None, feats, **args), expected, rtol=0, atol=0)


def test_initialization_is_detr3ds():
    torch.manual_seed(0)
    theirs = original.Detr3DCrossAtten(embed_dims=16, num_heads=4, num_levels=2, num_points=3, num_cams=2)
    torch.manual_seed(0)
    ours = compat.Detr3DCrossAtten(embed_dims=16, num_heads=4, num_levels=2, num_points=3, num_cams=2)
    for (name, a), b in zip(theirs.state_dict().items(), ours.state_dict().values()):
        assert torch.equal(a, b), name
    assert not ours.attention_weights.weight.any() and ours.output_proj.weight.any()


class TinyDecoder(nn.Module):
    """Two decoder layers in mmcv's style: post-norm cross attention inside ModuleDicts."""

    def __init__(self, embed_dims=8, num_points=5):
        super().__init__()
        self.layers = nn.ModuleList([
            nn.ModuleDict({"attn": original.Detr3DCrossAtten(embed_dims=embed_dims, num_heads=2, num_levels=3,
                                                             num_points=num_points, num_cams=4, pc_range=PC_RANGE,
                                                             dropout=0.0),
                           "norm": nn.LayerNorm(embed_dims)})
            for _ in range(2)])
        self.head = nn.Linear(embed_dims, 3)

    def forward(self, query, feats, reference_points, img_metas):
        for layer in self.layers:
            query = layer["norm"](layer["attn"](query, None, feats, reference_points=reference_points,
                                                img_metas=img_metas))
        return self.head(query)


def test_swap_cross_attention(backend, np_rng):
    feats, ref, lidar2img = problem(np_rng)
    model = randomize(TinyDecoder().double(), np_rng)
    model.layers[1]["attn"].attention_weights.bias.requires_grad_(False)  # a frozen parameter
    model.train()
    swapped = copy.deepcopy(model)
    assert compat.swap_cross_attention(swapped) == 2
    for before, after in zip(model.layers, swapped.layers):
        attn, old = after["attn"], before["attn"]
        assert type(attn) is compat.Detr3DCrossAtten
        for key in ("embed_dims", "num_heads", "num_levels", "num_points", "num_cams", "im2col_step", "pc_range",
                    "norm_cfg", "init_cfg", "batch_first", "training"):
            assert getattr(attn, key) == getattr(old, key), key
        assert attn.dropout.p == old.dropout.p
        assert [p.requires_grad for p in attn.parameters()] == [p.requires_grad for p in old.parameters()]
    assert list(swapped.state_dict()) == list(model.state_dict())
    assert compat.swap_cross_attention(swapped) == 0  # ours are left alone
    metas = img_metas(lidar2img)
    query, _ = queries_for(np_rng, feats, ref.shape[1], torch.float64)

    def result(net):
        leaves = [t.clone().requires_grad_(True) for t in (query, ref, *feats)]
        out = net(leaves[0], leaves[2:], leaves[1], metas)
        params = [p for p in net.parameters() if p.requires_grad]
        return out, torch.autograd.grad(out.square().sum(), leaves + params)

    expected, expected_grads = result(model)
    got, got_grads = result(swapped)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-10)
    assert len(got_grads) == len(expected_grads)
    for a, b in zip(got_grads, expected_grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10 * max(float(b.abs().max()), 1.0))


def test_swap_keeps_shared_modules_shared_and_refuses_the_root(backend):
    attn = original.Detr3DCrossAtten(embed_dims=8, num_heads=2, num_levels=1, num_points=1, num_cams=1)
    model = nn.Sequential(attn, nn.Identity(), attn)
    assert compat.swap_cross_attention(model) == 1
    assert model[0] is model[2] and isinstance(model[0], compat.Detr3DCrossAtten)
    with pytest.raises(ValueError, match="from_module"):
        compat.swap_cross_attention(original.Detr3DCrossAtten(embed_dims=8, num_heads=2))


def test_runs_on_the_multi_camera_sample_op_in_sigmoid_mode(monkeypatch, np_rng):
    """One call of livip3d.ops.multi_camera_sample per forward, in "sigmoid" mode, with one logit
    per (camera, level) and DETR3D's image size and eps; never the (B, C, Nq, Ncam, 1, L) gather."""
    calls = []

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return reference_op.multi_camera_sample(*args, **kwargs)

    monkeypatch.setattr(ops, "multi_camera_sample", spy, raising=False)
    monkeypatch.setattr(ops, "multi_camera_gather", None, raising=False)
    feats, ref, lidar2img = problem(np_rng, batch=2, queries=30, cams=4)
    _, ours = pair(np_rng, torch.float64, num_points=5)
    query, query_pos = queries_for(np_rng, feats, 30, torch.float64)
    ours(query, None, feats, query_pos=query_pos, reference_points=ref, img_metas=img_metas(lidar2img))
    assert len(calls) == 1
    (mlvl_feats, points, matrices, logits, pc_range, image_size), kwargs = calls[0]
    assert kwargs == {"weight_mode": "sigmoid", "eps": 1e-5}
    assert logits.shape == (2, 30, 4 * 3) and points is ref and list(pc_range) == PC_RANGE
    assert image_size == (float(IMAGE_SIZE[0]), float(IMAGE_SIZE[1]))
    assert torch.equal(matrices, lidar2img) and all(a is b for a, b in zip(mlvl_feats, feats))


# ------------------------------------------------------------------- initialization and order
class TinyTransformer(TinyDecoder):
    """TinyDecoder with DETR3D's ``Detr3DTransformer.init_weights`` logic: Xavier on every matrix,
    then ``init_weight()`` on the modules that are instances of DETR3D's class."""

    def init_weights(self):
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for m in self.modules():
            if isinstance(m, original.Detr3DCrossAtten):
                m.init_weight()


def _assert_detr3d_initialized(attn):
    assert not attn.attention_weights.weight.any() and not attn.attention_weights.bias.any()
    assert not attn.output_proj.bias.any()
    w = attn.output_proj.weight
    bound = math.sqrt(6.0 / (w.shape[0] + w.shape[1]))  # xavier_uniform_, gain 1
    assert w.abs().max() <= bound and w.std() > bound / 4


def test_init_weights_is_detr3ds_init_weight():
    torch.manual_seed(0)
    ours = compat.Detr3DCrossAtten(embed_dims=16, num_heads=4, num_levels=2, num_points=3, num_cams=2)
    with torch.no_grad():
        for p in ours.parameters():
            p.normal_()
    torch.manual_seed(1)
    ours.init_weights()
    torch.manual_seed(1)
    theirs = original.Detr3DCrossAtten(embed_dims=16, num_heads=4, num_levels=2, num_points=3, num_cams=2)
    theirs.load_state_dict(ours.state_dict())
    torch.manual_seed(1)
    theirs.init_weight()
    for (name, a), b in zip(theirs.state_dict().items(), ours.state_dict().values()):
        assert torch.equal(a, b), name
    _assert_detr3d_initialized(ours)


def test_swap_then_init_weights():
    """Swapped before the model's init_weights: DETR3D's transformer init misses ours (it tests
    isinstance of its own class); init_cross_attention afterwards gives DETR3D's initialization."""
    model = TinyTransformer()
    assert compat.swap_cross_attention(model) == 2
    model.init_weights()
    assert all(layer["attn"].attention_weights.weight.any() for layer in model.layers)  # the pitfall
    head = model.head.weight.clone()
    assert compat.init_cross_attention(model) == 2
    for layer in model.layers:
        _assert_detr3d_initialized(layer["attn"])
    assert torch.equal(model.head.weight, head)  # nothing else touched


def test_swap_under_an_mmengine_parent_is_initialized_by_its_init_weights():
    mmengine_model = pytest.importorskip("mmengine.model", reason="mmengine is not installed")

    class Parent(mmengine_model.BaseModule):
        def __init__(self):
            super().__init__()
            self.attn = original.Detr3DCrossAtten(embed_dims=8, num_heads=2, num_levels=1, num_points=2, num_cams=1)

    model = Parent()
    assert compat.swap_cross_attention(model) == 1
    with torch.no_grad():
        for p in model.parameters():
            p.normal_()
    model.init_weights()
    _assert_detr3d_initialized(model.attn)


def test_swap_after_checkpoint_load_keeps_the_loaded_weights(np_rng):
    source = randomize(TinyTransformer().double(), np_rng)
    checkpoint = copy.deepcopy(source.state_dict())
    model = TinyTransformer().double()
    model.init_weights()
    model.load_state_dict(checkpoint)
    assert compat.swap_cross_attention(model) == 2
    assert list(model.state_dict()) == list(checkpoint)
    for key, value in model.state_dict().items():
        assert torch.equal(value, checkpoint[key]), key
    # ... and the checkpoint loads strictly into a model swapped first, too.
    swapped_first = TinyTransformer().double()
    compat.swap_cross_attention(swapped_first)
    swapped_first.load_state_dict(checkpoint, strict=True)
    for key, value in swapped_first.state_dict().items():
        assert torch.equal(value, checkpoint[key]), key
