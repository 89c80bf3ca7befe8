"""The fused operators: thin wrappers over torch.ops.livip3d with argument checks and docs.

Importing this package loads the compiled library (`livip3d._extension.try_load`). Without it (not
built, or built for another torch) the package still imports and every op below raises, on its
first call, the ImportError that says why (as torchvision's ops do), so the pure-torch
`livip3d.reference` works without the compiled library; `cuda_compiled()` is then False.
"""
from .._extension import assert_has_ops, cuda_available, cuda_compiled, try_load

__all__ = [
    "bev_deformable_attention",
    "bev_sample",
    "cuda_available",
    "cuda_compiled",
    "dynamic_voxelize",
    "hard_voxelize",
    "hard_voxelize_static",
    "multi_camera_gather",
    "multi_camera_sample",
    "pillar_encode",
    "pillar_features",
    "pillar_pfn",
    "pillar_scatter",
]

if try_load():  # the op modules register fake kernels and autograd on the compiled schemas
    from .bev_deformable_attention import bev_deformable_attention
    from .bev_sample import bev_sample
    from .dynamic_voxelize import dynamic_voxelize
    from .hard_voxelize import hard_voxelize, hard_voxelize_static
    from .multi_camera_gather import multi_camera_gather
    from .multi_camera_sample import multi_camera_sample
    from .pillar_encode import pillar_encode
    from .pillar_features import pillar_features
    from .pillar_pfn import pillar_pfn
    from .pillar_scatter import pillar_scatter
else:
    def _missing(name: str):
        def op(*args, **kwargs):
            assert_has_ops()

        op.__name__ = op.__qualname__ = name
        op.__doc__ = f"livip3d.ops.{name}: the compiled library is not loaded; a call raises its ImportError."
        return op

    bev_deformable_attention = _missing("bev_deformable_attention")
    bev_sample = _missing("bev_sample")
    dynamic_voxelize = _missing("dynamic_voxelize")
    hard_voxelize = _missing("hard_voxelize")
    hard_voxelize_static = _missing("hard_voxelize_static")
    multi_camera_gather = _missing("multi_camera_gather")
    multi_camera_sample = _missing("multi_camera_sample")
    pillar_encode = _missing("pillar_encode")
    pillar_features = _missing("pillar_features")
    pillar_pfn = _missing("pillar_pfn")
    pillar_scatter = _missing("pillar_scatter")
