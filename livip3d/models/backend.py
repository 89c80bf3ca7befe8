"""The backend switch: which implementation of the model-facing ops the model calls.

An `OpSet` holds the ops of one backend, all with the signatures of `livip3d.reference`:
``OpSet("fused")`` the compiled ops of `livip3d.ops`, ``OpSet("reference")`` the pure-torch
references of `livip3d.reference` (same semantics, docs/design.md §12). A model builds one `OpSet`
and hands that object to every module that calls an op (`PillarEncoder`, each decoder layer's
`QGDF`); `OpSet.select` switches all of them at once (`LiViP3D.set_backend`).
"""
from __future__ import annotations

from .. import ops, reference

__all__ = ["BACKENDS", "OpSet", "as_opset", "check_backend"]

BACKENDS = ("fused", "reference")


def check_backend(backend: str) -> str:
    """`backend` if it is one of `BACKENDS`, else a ValueError naming the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend


class OpSet:
    """The ops the model calls, for one backend, shared by every module of a model that calls one.

    Attributes:
        name: "fused" or "reference".
        hard_voxelize, pillar_features, pillar_scatter, pillar_encode: the pillar path
            (docs/design.md §3-§6), called by `PillarEncoder`.
        multi_camera_sample: ``(mlvl_feats, reference_points, lidar2img, logits, pc_range,
            image_size, weight_mode, eps) -> (out (B, Nq, C), mask (B, Nq, Ncam))`` (docs/design.md §7).
        bev_deformable_attention: ``(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads,
            offset_scale, temperature) -> (centre, context)``, each (B, Nq, E) (docs/design.md §9).

    The object is switched in place (`select`), so the modules holding it follow; a copy or a
    pickle of it is ``OpSet(name)``.
    """

    def __init__(self, backend: str = "fused") -> None:
        self.select(backend)

    def select(self, backend: str) -> None:
        """Switches every op to `backend` ("fused" or "reference")."""
        impl = ops if check_backend(backend) == "fused" else reference
        self.name = backend
        self.hard_voxelize = impl.hard_voxelize
        self.pillar_features = impl.pillar_features
        self.pillar_scatter = impl.pillar_scatter
        self.pillar_encode = impl.pillar_encode
        self.multi_camera_sample = impl.multi_camera_sample
        self.bev_deformable_attention = impl.bev_deformable_attention

    @property
    def fused(self) -> bool:
        """True for the compiled ops."""
        return self.name == "fused"

    def __reduce__(self):
        return OpSet, (self.name,)

    def __repr__(self) -> str:
        return f"OpSet({self.name!r})"


def as_opset(backend: str | OpSet) -> OpSet:
    """`backend` itself when it is an `OpSet` (the model's shared one), else a new ``OpSet(backend)``."""
    return backend if isinstance(backend, OpSet) else OpSet(backend)
