"""Module forms of the ops (as torchvision's ``RoIAlign``, mmcv's ``Voxelization`` and spconv's
``PointToVoxel`` wrap theirs): each holds its settings and the parameters the op reads, and runs
the fused op (``backend="fused"``) or its pure-torch reference (``backend="reference"``).

* `Voxelization`: hard voxelization with mmcv's ``max_voxels=(train, test)`` pair.
* `PillarEncoder`: the PointPillars front end, points -> (B, F, ny, nx) canvas.
* `MultiCameraSampling`: `multi_camera_sample` with its learned per-(camera, level) logits.
* `BEVDeformableAttention`: `bev_deformable_attention` with its offset layer and attention MLP.
"""
from .bev_attention import BEVDeformableAttention
from .multi_camera import MultiCameraSampling
from .pillars import PillarEncoder
from .voxelization import Voxelization

__all__ = ["Voxelization", "PillarEncoder", "MultiCameraSampling", "BEVDeformableAttention"]
