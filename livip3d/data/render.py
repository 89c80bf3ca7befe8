"""Camera images of the synthetic scenes: oriented 3-D boxes rasterized over a sky/road background.

Each box face that faces the camera is clipped against the near plane, projected with the
pinhole intrinsics and filled pixel by pixel (pixel centres at ``(i + 0.5, j + 0.5)``, see
`camera_rig`); a z-buffer on the exact per-pixel depth of the face plane resolves occlusions,
so the nearest surface wins everywhere (boxes are drawn near to far so that hidden pixels
are rejected before they are shaded). A pixel's colour is its box's base colour times a
per-face shade (front brightest, back darkest: heading is visible) times a class texture
evaluated in box coordinates (windows, ribs, wheels, legs...), so the texture moves with the box.
Shades and textures only scale the brightness: the chromaticity of every box pixel is its base
colour's, which is what tells classes apart.

Simplifications: no lighting model, shadows, anti-aliasing, lens distortion, motion blur or
noise; the ground is flat and the cameras have zero pitch, so the horizon is the middle row.
"""
from __future__ import annotations

import numpy as np

__all__ = ["CLASS_COLOURS", "CLUTTER_COLOURS", "background", "render_boxes"]

# Base RGB per class (CLASS_NAMES order), saturated and pairwise far apart in chromaticity.
CLASS_COLOURS = np.array([
    [0.85, 0.12, 0.12],  # car: red
    [0.12, 0.25, 0.90],  # truck: blue
    [0.95, 0.85, 0.10],  # bus: yellow
    [0.60, 0.15, 0.80],  # trailer: purple
    [1.00, 0.50, 0.00],  # motorcycle: orange
    [0.10, 0.85, 0.85],  # bicycle: cyan
    [0.15, 0.80, 0.15],  # pedestrian: green
])
# Static clutter (walls, poles, barriers): nearly grey, so it never looks like an agent.
CLUTTER_COLOURS = np.array([[0.55, 0.52, 0.48], [0.45, 0.45, 0.47], [0.78, 0.78, 0.76]])
CLUTTER_TEXTURE = len(CLASS_COLOURS)  # texture id of clutter (plain)

_NEAR = 0.1  # m, near clipping plane
_SKY_TOP, _SKY_HORIZON = np.array([0.45, 0.62, 0.85]), np.array([0.78, 0.84, 0.90])
_ROAD_NEAR, _ROAD_FAR = np.array([0.30, 0.30, 0.32]), np.array([0.52, 0.52, 0.54])

# Corner c of a box has local coordinates (sx * l/2, sy * w/2, sz * h/2): x along the heading.
_CORNER_SIGNS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                          [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=np.float64)
# Faces as cyclic corner lists, their outward normals (local) and shades.
_FACES = np.array([[0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5], [4, 5, 6, 7], [0, 3, 2, 1]])
_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
_SHADES = np.array([1.0, 0.65, 0.82, 0.82, 0.92, 0.5])


def background(image_size: tuple[int, int], intrinsics: np.ndarray, camera_height: float) -> np.ndarray:
    """Sky above the horizon, road below it, darker towards the camera.

    Args:
        image_size: (H, W) pixels.
        intrinsics: (3, 3) pinhole K of a zero-pitch camera.
        camera_height: m above the ground.

    Returns:
        (3, H, W) float32 in [0, 1].
    """
    height, width = image_size
    rows = np.arange(height) + 0.5
    below = (rows - intrinsics[1, 2]) / intrinsics[1, 1]  # tan of the angle below the horizon
    ground_distance = camera_height / np.maximum(below, 1e-6)
    far = np.clip(ground_distance / 60.0, 0.0, 1.0)[:, None]
    sky = np.clip(-below / 0.6, 0.0, 1.0)[:, None]
    colour = np.where(below[:, None] > 0, _ROAD_NEAR + (_ROAD_FAR - _ROAD_NEAR) * far,
                      _SKY_HORIZON + (_SKY_TOP - _SKY_HORIZON) * sky)  # (H, 3)
    image = np.empty((3, height, width), dtype=np.float32)
    image[:] = colour.T.astype(np.float32)[:, :, None]
    return image


def _texture(texture: int, along: np.ndarray, up: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Brightness factor in [0.55, 1] at box coordinates `along` (the heading axis) and `up`
    (arrays of one shape, m, from the box centre); size = (w, l, h)."""
    height_fraction = (up + size[2] / 2.0) / size[2]
    factor = np.ones(along.shape, dtype=np.float32)
    if texture == 0:  # car: window band
        factor[(height_fraction > 0.55) & (height_fraction < 0.85)] = 0.6
    elif texture == 1:  # truck: vertical ribs every metre
        factor[np.mod(along, 1.0) < 0.15] = 0.75
    elif texture == 2:  # bus: a row of windows
        factor[(height_fraction > 0.45) & (height_fraction < 0.8) & (np.mod(along, 1.5) < 1.1)] = 0.55
    elif texture == 3:  # trailer: horizontal ribs
        factor[np.mod(up, 0.5) < 0.1] = 0.75
    elif texture == 4:  # motorcycle: dark wheels and engine
        factor[height_fraction < 0.4] = 0.6
    elif texture == 5:  # bicycle: checker
        factor[(np.floor(along / 0.25) + np.floor(up / 0.25)) % 2 == 1] = 0.65
    elif texture == 6:  # pedestrian: dark legs, lighter head
        factor[height_fraction < 0.45] = 0.6
        factor[height_fraction > 0.85] = 0.85
    return factor


def _clip_near(polygon: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a (V, 3) camera-frame polygon to z >= _NEAR."""
    out = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        a_in, b_in = a[2] >= _NEAR, b[2] >= _NEAR
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (b - a) * ((_NEAR - a[2]) / (b[2] - a[2])))
    return np.array(out).reshape(-1, 3)


def _row_spans(u: np.ndarray, v: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right u where the horizontal lines v = rows (R,) cross a convex polygon (V,);
    (inf, -inf) for lines that miss it."""
    u0, v0, u1, v1 = u, v, np.roll(u, -1), np.roll(v, -1)
    crosses = ((v0 <= rows[:, None]) & (rows[:, None] <= v1)) | ((v1 <= rows[:, None]) & (rows[:, None] <= v0))
    crosses &= v0 != v1
    with np.errstate(divide="ignore", invalid="ignore"):
        at = u0 + (rows[:, None] - v0) * (u1 - u0) / (v1 - v0)
    left = np.where(crosses, at, np.inf).min(axis=1)
    right = np.where(crosses, at, -np.inf).max(axis=1)
    return left, right


def render_boxes(
    image: np.ndarray,
    intrinsics: np.ndarray,
    lidar2cam: np.ndarray,
    centers: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    colours: np.ndarray,
    textures: np.ndarray,
) -> np.ndarray:
    """Rasterize boxes into one camera image, in place.

    Args:
        image: (3, H, W) float32 background, overwritten where boxes are seen.
        intrinsics: (3, 3) pinhole K.
        lidar2cam: (4, 4) LiDAR to camera frame.
        centers: (B, 3) box centres in the LiDAR frame, m.
        sizes: (B, 3) box (w, l, h), m; l along the heading.
        yaws: (B,) heading in the LiDAR frame, rad.
        colours: (B, 3) base RGB in [0, 1].
        textures: (B,) int texture ids (the class index; `CLUTTER_TEXTURE` for plain).

    Returns:
        `image`.
    """
    _, height, width = image.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rotation, translation = lidar2cam[:3, :3], lidar2cam[:3, 3]
    # Inverse depth buffer (0: nothing yet); 1 / depth is affine in the pixel coordinates on a plane.
    inverse_depth = np.zeros((height, width), dtype=np.float32)
    origins = centers @ rotation.T + translation
    # Near boxes first: the z test then rejects most hidden pixels before they are shaded.
    for box in np.argsort(np.linalg.norm(origins, axis=1), kind="stable"):
        c, s = np.cos(yaws[box]), np.sin(yaws[box])
        box_rotation = rotation @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # local -> camera
        origin = origins[box]
        half = np.array([sizes[box, 1], sizes[box, 0], sizes[box, 2]]) / 2.0
        corners = (_CORNER_SIGNS * half) @ box_rotation.T + origin  # (8, 3) camera frame
        if (corners[:, 2] < _NEAR).all():
            continue
        for face, normal_local, shade in zip(_FACES, _NORMALS, _SHADES):
            normal = box_rotation @ normal_local
            plane_offset = normal @ corners[face[0]]
            if plane_offset >= 0.0:  # faces away from the camera (which sits at the origin)
                continue
            polygon = _clip_near(corners[face])
            if len(polygon) < 3:
                continue
            u = fx * polygon[:, 0] / polygon[:, 2] + cx
            v = fy * polygon[:, 1] / polygon[:, 2] + cy
            col0, col1 = max(int(np.ceil(u.min() - 0.5)), 0), min(int(np.floor(u.max() - 0.5)), width - 1)
            row0, row1 = max(int(np.ceil(v.min() - 0.5)), 0), min(int(np.floor(v.max() - 0.5)), height - 1)
            if col0 > col1 or row0 > row1:
                continue
            pu = (np.arange(col0, col1 + 1) + 0.5).astype(np.float32)
            pv = np.arange(row0, row1 + 1) + 0.5
            left, right = _row_spans(u, v, pv)
            pv = pv.astype(np.float32)
            plane = np.array([normal[0] / fx, normal[1] / fy,
                              normal[2] - normal[0] * cx / fx - normal[1] * cy / fy]) / plane_offset
            face_inverse_depth = (np.float32(plane[0]) * pu[None, :] + np.float32(plane[1]) * pv[:, None]
                                  + np.float32(plane[2]))
            region = (slice(row0, row1 + 1), slice(col0, col1 + 1))
            draw = ((pu[None, :] >= left[:, None].astype(np.float32)) & (pu[None, :] <= right[:, None].astype(np.float32))
                    & (face_inverse_depth > inverse_depth[region]))
            if not draw.any():
                continue
            if textures[box] == CLUTTER_TEXTURE:
                brightness = np.float32(shade)
            else:
                # Box coordinates of the face point seen at each pixel, for the texture.
                with np.errstate(divide="ignore"):  # only pixels off the face have 1 / depth <= 0
                    z = 1.0 / face_inverse_depth
                point = ((pu[None, :] - np.float32(cx)) * np.float32(1.0 / fx) * z - np.float32(origin[0]),
                         (pv[:, None] - np.float32(cy)) * np.float32(1.0 / fy) * z - np.float32(origin[1]),
                         z - np.float32(origin[2]))
                along = sum(point[j] * np.float32(box_rotation[j, 0]) for j in range(3))
                up = sum(point[j] * np.float32(box_rotation[j, 2]) for j in range(3))
                brightness = np.float32(shade) * _texture(int(textures[box]), along, up, sizes[box])
            for channel in range(3):
                np.copyto(image[channel][region], np.float32(colours[box, channel]) * brightness, where=draw)
            np.copyto(inverse_depth[region], face_inverse_depth, where=draw)
    return image
