"""Which implementation a module of `livip3d.nn` calls."""
from __future__ import annotations

from types import ModuleType

from .. import ops, reference

BACKENDS = ("fused", "reference")


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def implementation(backend: str) -> ModuleType:
    """`livip3d.ops` for "fused", `livip3d.reference` for "reference" (same names and signatures)."""
    return ops if check_backend(backend) == "fused" else reference
