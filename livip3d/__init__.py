"""livip3d: fused torch operators and the Li-ViP3D++ perception-and-prediction model.

`livip3d.ops` holds the operators (CPU and CUDA kernels behind torch.ops.livip3d), and
`livip3d.reference` their pure-torch references.
"""
from . import ops, reference  # noqa: E402

__version__ = "0.1.0"
__all__ = ["ops", "reference", "__version__"]
