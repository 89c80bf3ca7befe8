"""Pure-torch references: slow, obviously right; the tests compare every fused op to them."""
from .pillars import hard_voxelize, pillar_encode, pillar_features, pillar_scatter, voxel_cells

__all__ = ["hard_voxelize", "pillar_encode", "pillar_features", "pillar_scatter", "voxel_cells"]
