"""livip3d: fused torch operators and the Li-ViP3D++ perception-and-prediction model.

`livip3d.ops` holds the operators (CPU and CUDA kernels behind torch.ops.livip3d), `livip3d.nn`
their module forms, and `livip3d.reference` their pure-torch references. The other subpackages
(`models`, `data`, `metrics`, `training`, `compat`) and the command lines (`train`, `evaluate`,
`visualize`) are imported on first use: ``import livip3d`` then ``livip3d.models.build_model(...)``
works without importing them up front.
"""
from __future__ import annotations

import importlib

from . import ops, reference

__version__ = "0.1.0"

# Imported when first read as an attribute (PEP 562), so `import livip3d` stays as fast as the
# extension load and no subpackage is imported in a cycle with this one.
_LAZY = ("nn", "models", "data", "metrics", "training", "compat", "train", "evaluate", "visualize")

__all__ = ["ops", "reference", "nn", "models", "data", "metrics", "training", "compat", "__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
