"""The fused operators: thin wrappers over torch.ops.livip3d with argument checks and docs."""
from .._extension import cuda_available, cuda_compiled
from .bev_deformable_attention import bev_deformable_attention
from .bev_sample import bev_sample
from .hard_voxelize import hard_voxelize, hard_voxelize_static
from .multi_camera_gather import multi_camera_gather
from .multi_camera_sample import multi_camera_sample
from .pillar_encode import pillar_encode
from .pillar_features import pillar_features
from .pillar_scatter import pillar_scatter

__all__ = [
    "bev_deformable_attention",
    "bev_sample",
    "cuda_available",
    "cuda_compiled",
    "hard_voxelize",
    "hard_voxelize_static",
    "multi_camera_gather",
    "multi_camera_sample",
    "pillar_encode",
    "pillar_features",
    "pillar_scatter",
]
