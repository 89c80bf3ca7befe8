"""A nuScenes-like ring of 6 cameras around the LiDAR, and its calibration matrices.

Frames and conventions (those of `livip3d.reference.multi_camera.project_reference_points`):

* LiDAR frame: x forward, y left, z up, metres; the sensor 1.84 m above a flat ground.
* Camera frame (OpenCV): x right, y down, z along the optical axis.
* ``lidar2cam`` (4, 4) maps homogeneous LiDAR points to the camera frame (the extrinsics);
  ``intrinsics`` (3, 3) is the pinhole K; ``lidar2img = K4 @ lidar2cam`` with K4 the 4x4
  embedding of K (1 at [3, 3]). Projecting ``lidar2img @ [x, y, z, 1]`` gives
  ``(u d, v d, d, 1)`` with d the depth in metres and (u, v) continuous pixel coordinates whose
  origin is the top-left corner of the image: pixel (column i, row j) covers
  ``[i, i + 1) x [j, j + 1)``, its centre is ``(i + 0.5, j + 0.5)`` (the convention of
  ``F.grid_sample(align_corners=False)`` after normalizing by the image size).

The rig copies the layout of nuScenes (yaw of each optical axis, front focal length 1266 px and
back 809 px at 1600 x 900, mounting positions, cameras about 1.5 m above the ground) with zero pitch and roll and
the principal point at the image centre; intrinsics scale with the image size so the fields of
view stay those of nuScenes at any resolution.
"""
from __future__ import annotations

import numpy as np

__all__ = ["CAMERA_NAMES", "CAMERA_YAWS_DEG", "camera_rig"]

CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
# Optical axis azimuth in the LiDAR frame, degrees, counter-clockwise from x (forward).
CAMERA_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
# Focal length in pixels at the nuScenes resolution 1600 x 900.
_FOCAL_1600 = (1266.0, 1266.0, 1266.0, 809.0, 1266.0, 1266.0)
_NUSCENES_SIZE = (900, 1600)  # (H, W)
# Optical centres in the LiDAR frame (m): nuScenes' mounting positions relative to LIDAR_TOP,
# 0.3 m below it. The offsets leave a small blind wedge near the car between CAM_BACK and the
# back side cameras (as on the real rig): every direction is seen from 10 m on.
_POSITIONS = ((0.76, 0.0, -0.3), (0.58, -0.49, -0.3), (0.58, 0.49, -0.3),
              (-0.92, 0.0, -0.3), (0.09, 0.49, -0.3), (0.09, -0.49, -0.3))


def camera_rig(image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Calibration of the 6-camera ring for images of `image_size`.

    Args:
        image_size: (H, W) in pixels, both >= 1.

    Returns:
        intrinsics (6, 3, 3), lidar2cam (6, 4, 4) and lidar2img (6, 4, 4), float64, cameras in
        `CAMERA_NAMES` order.
    """
    height, width = (int(v) for v in image_size)
    if height < 1 or width < 1:
        raise ValueError(f"image_size must be two positive integers (H, W), got {image_size!r}")
    intrinsics = np.zeros((6, 3, 3))
    lidar2cam = np.zeros((6, 4, 4))
    for cam, (yaw_deg, focal, position) in enumerate(zip(CAMERA_YAWS_DEG, _FOCAL_1600, _POSITIONS)):
        yaw = np.deg2rad(yaw_deg)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        rotation = np.stack([right, down, forward])  # rows: camera axes in LiDAR coordinates
        lidar2cam[cam, :3, :3] = rotation
        lidar2cam[cam, :3, 3] = -rotation @ np.array(position)
        lidar2cam[cam, 3, 3] = 1.0
        intrinsics[cam] = [[focal * width / _NUSCENES_SIZE[1], 0.0, width / 2.0],
                           [0.0, focal * height / _NUSCENES_SIZE[0], height / 2.0],
                           [0.0, 0.0, 1.0]]
    k4 = np.zeros((6, 4, 4))
    k4[:, :3, :3] = intrinsics
    k4[:, 3, 3] = 1.0
    return intrinsics, lidar2cam, k4 @ lidar2cam
