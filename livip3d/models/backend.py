"""The backend switch: which implementation of the model-facing ops a module calls.

``ops_for("fused")`` gives the compiled ops of `livip3d.ops` and ``ops_for("reference")`` the
pure-torch references of `livip3d.reference` (same signatures, same semantics). The fused
``multi_camera_sample`` lives on another branch; until `livip3d.ops` exports it, the fused backend
uses the reference for that one op (``OpSet.fused_multi_camera`` says which one is in use).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .. import ops, reference

__all__ = ["BACKENDS", "OpSet", "ops_for", "check_backend"]

BACKENDS = ("fused", "reference")


@dataclass(frozen=True)
class OpSet:
    """The ops the model calls, all with the signatures of `livip3d.reference`.

    Attributes:
        name: "fused" or "reference".
        hard_voxelize, pillar_features, pillar_scatter, pillar_encode: the pillar path (SPEC §3);
            `PillarEncoder` picks between them by its own ``backend`` string.
        multi_camera_sample: op B (SPEC §4), ``(mlvl_feats, reference_points, lidar2img, logits,
            pc_range, image_size, weight_mode, eps) -> (out (B, Nq, C), mask (B, Nq, Ncam))``.
        bev_deformable_attention: op C (SPEC §5), ``(value, reference_xy, offsets, query, w1, b1,
            w2, b2, num_heads, offset_scale, temperature) -> (centre, context)``, each (B, Nq, E).
        fused_multi_camera: True when ``multi_camera_sample`` is the compiled op.
    """

    name: str
    hard_voxelize: Callable
    pillar_features: Callable
    pillar_scatter: Callable
    pillar_encode: Callable
    multi_camera_sample: Callable
    bev_deformable_attention: Callable
    fused_multi_camera: bool


def check_backend(backend: str) -> str:
    """`backend` if it is one of `BACKENDS`, else a ValueError naming the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def ops_for(backend: str) -> OpSet:
    """The `OpSet` of `backend` ("fused" or "reference").

    The fused set takes ``livip3d.ops.multi_camera_sample`` when that op exists, else the reference
    (looked up at every call, so a later merge of the op needs no change here)."""
    check_backend(backend)
    if backend == "reference":
        impl, fused_camera = reference, False
    else:
        impl = ops
        fused_camera = hasattr(ops, "multi_camera_sample")
    return OpSet(
        name=backend,
        hard_voxelize=impl.hard_voxelize,
        pillar_features=impl.pillar_features,
        pillar_scatter=impl.pillar_scatter,
        pillar_encode=impl.pillar_encode,
        multi_camera_sample=ops.multi_camera_sample if fused_camera else reference.multi_camera_sample,
        bev_deformable_attention=impl.bev_deformable_attention,
        fused_multi_camera=fused_camera,
    )
