"""Pure-torch references: slow, obviously right; the tests compare every fused op to them. Every
op of `livip3d.ops` has its reference here, under the same name and with the same arguments."""
from .bev_deformable import bev_attention_weights, bev_deformable_attention, bev_deformable_grid, bev_sample
from .dynamic_voxelize import dynamic_voxelize
from .hard_voxelize_static import hard_voxelize_static
from .multi_camera import detr3d_feature_sampling, multi_camera_sample, project_reference_points
from .multi_camera_gather import multi_camera_gather
from .pillars import hard_voxelize, pillar_encode, pillar_features, pillar_pfn, pillar_scatter, voxel_cells

__all__ = [
    "bev_attention_weights",
    "bev_deformable_attention",
    "bev_deformable_grid",
    "bev_sample",
    "detr3d_feature_sampling",
    "dynamic_voxelize",
    "hard_voxelize",
    "hard_voxelize_static",
    "multi_camera_gather",
    "multi_camera_sample",
    "pillar_encode",
    "pillar_features",
    "pillar_pfn",
    "pillar_scatter",
    "project_reference_points",
    "voxel_cells",
]
