"""Seeded synthetic LiDAR point clouds standing in for nuScenes data.

:func:`synthetic_lidar` simulates a 32-beam spinning LiDAR in the style of the
Velodyne HDL-32E used by nuScenes: it casts one ray per beam and azimuth step
against a flat ground plane and a set of static boxes (cars, trucks/buses,
pedestrians, walls/buildings along the road), adds range noise, random
dropouts and a surface-dependent intensity, and stacks several past sweeps in
the key-frame ego frame with their time lag, like nuScenes' multi-sweep input.

Simplifications, each chosen to keep generation fast and fully deterministic:

* the ego frame is the sensor frame (no extrinsic offset), the ground is
  exactly flat at ``z = -1.84`` m and the ego never pitches or rolls;
* obstacles are static, yaw-rotated boxes resting on the ground (they may
  overlap each other); there is no sensor self-occlusion;
* a sweep is an instantaneous snapshot taken at one ego pose: motion during
  the revolution (rolling shutter) is ignored, so all points of a sweep share
  one time lag;
* the ego follows a constant-speed, constant-yaw-rate arc;
* intensity is a per-surface mean, dimmed towards grazing incidence, plus
  Gaussian noise and rare retro-reflective returns on vehicles; no range
  attenuation, no multi-echo returns.

:func:`random_points` draws unstructured random points with a controlled
share outside a range, for randomized tests of range cropping.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["synthetic_lidar", "random_points"]

DEFAULT_POINT_CLOUD_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

_SENSOR_HEIGHT = 1.84  # m, nuScenes LIDAR_TOP above the ground
_ELEVATION_DEG = (-30.67, 10.67)  # HDL-32E vertical field of view
_MAX_RANGE = 70.0  # m, HDL-32E nominal range
_RANGE_NOISE_STD = 0.02  # m
_DROPOUT = 0.07  # share of rays lost to absorption, specular reflection, ...
_CLEAR_RADIUS = 3.0  # m kept free of obstacles around every ego pose
_MAX_PLACEMENT_TRIES = 1000

# Surface ids; they index the intensity tables below.
_GROUND, _CAR, _TRUCK, _PEDESTRIAN, _WALL = range(5)
# Intensity at normal incidence and its noise: asphalt is dark, painted
# vehicle bodies bright, masonry in between, clothing fairly dark.
_INTENSITY_MEAN = np.array([14.0, 70.0, 55.0, 30.0, 40.0])
_INTENSITY_STD = np.array([4.0, 20.0, 15.0, 10.0, 12.0])
_RETROREFLECTOR_PROB = 0.01  # licence plates, reflectors, tail lights
_VEHICLE_MIX = ((_CAR, 0.6), (_TRUCK, 0.1), (_PEDESTRIAN, 0.3))
_WALLS_PER_OBSTACLE = 0.1  # a few walls: 4 of the default 40 obstacles


def _check_int(name: str, value: int, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_dtype(dtype: torch.dtype) -> None:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")


def _check_range(point_cloud_range: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    pcr = np.asarray(point_cloud_range, dtype=np.float64)
    if pcr.shape != (6,) or not np.all(np.isfinite(pcr)) or np.any(pcr[:3] >= pcr[3:]):
        raise ValueError(
            "point_cloud_range must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max) "
            f"with each min < max, got {point_cloud_range!r}"
        )
    return pcr[:3], pcr[3:]


def _ego_poses(num_sweeps: int, sweep_interval: float, speed: float, yaw_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Sensor xy (S, 2) and heading (S,) of each sweep in the key-frame ego frame."""
    t = -sweep_interval * np.arange(num_sweeps)  # past sweeps have negative time
    heading = yaw_rate * t
    if abs(yaw_rate) < 1e-9:
        xy = np.stack([speed * t, np.zeros_like(t)], axis=1)
    else:
        radius = speed / yaw_rate
        xy = np.stack([radius * np.sin(heading), radius * (1.0 - np.cos(heading))], axis=1)
    return xy, heading


def _footprint_distance(points_xy: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Distance (m) from points (P, 2) to a yawed rectangle; 0 inside it."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = points_xy - center
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
    return np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=1)


def _sample_obstacle(rng: np.random.Generator, category: int, lo: np.ndarray, hi: np.ndarray):
    """One candidate box: center xy (2,), half extents xy (2,), height, yaw."""
    if category == _WALL:
        # Along the road (the ego's x axis) on either side, so sweeps see facades.
        size = rng.uniform([20.0, 0.5, 2.5], [50.0, 8.0, 10.0])
        side = rng.choice([-1.0, 1.0])
        center = np.array([rng.uniform(lo[0], hi[0]), side * rng.uniform(12.0, 30.0)])
        yaw = rng.normal(0.0, np.deg2rad(3.0))
    else:
        if category == _CAR:
            size = np.array([4.5, 1.9, 1.6]) * rng.uniform(0.9, 1.1, size=3)
        elif category == _TRUCK:
            size = rng.uniform([7.0, 2.4, 2.8], [12.0, 2.9, 3.8])
        else:
            size = np.array([0.7, 0.7, 1.8]) * rng.uniform(0.85, 1.1, size=3)
        center = rng.uniform(lo[:2], hi[:2])
        yaw = rng.uniform(0.0, 2.0 * np.pi)
    return center, size[:2] / 2.0, size[2], yaw


def _make_scene(rng: np.random.Generator, num_obstacles: int, lo: np.ndarray, hi: np.ndarray,
                sensor_xy: np.ndarray) -> dict[str, np.ndarray]:
    """Static boxes clear of every sensor pose; arrays of length B = num_obstacles."""
    num_walls = int(num_obstacles * _WALLS_PER_OBSTACLE)
    kinds, probs = zip(*_VEHICLE_MIX)
    categories = np.concatenate([
        np.full(num_walls, _WALL),
        rng.choice(kinds, size=num_obstacles - num_walls, p=probs),
    ]).astype(np.int64)
    centers, halves, heights, yaws = [], [], [], []
    for category in categories:
        for _ in range(_MAX_PLACEMENT_TRIES):
            center, half, height, yaw = _sample_obstacle(rng, category, lo, hi)
            if _footprint_distance(sensor_xy, center, half, yaw).min() >= _CLEAR_RADIUS:
                break
        else:
            raise ValueError(
                f"could not place an obstacle {_CLEAR_RADIUS} m clear of the ego path; "
                "reduce num_sweeps or ego_speed, or enlarge point_cloud_range"
            )
        centers.append(center)
        halves.append(half)
        heights.append(height)
        yaws.append(yaw)
    return {
        "center": np.array(centers).reshape(-1, 2),
        "half": np.array(halves).reshape(-1, 2),
        "top": -_SENSOR_HEIGHT + np.array(heights, dtype=np.float64),
        "yaw": np.array(yaws, dtype=np.float64),
        "category": categories,
    }


def _nonzero(a: np.ndarray) -> np.ndarray:
    # Slabs need 1/d; a tiny same-signed stand-in for 0 keeps inf*0 NaNs out.
    return np.where(np.abs(a) < 1e-12, np.copysign(1e-12, a), a)


def _cast(origin_xy: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray, scene: dict[str, np.ndarray]):
    """Nearest hit of the rays from (x, y, 0) at every azimuth (A,) and elevation (E,), radians.

    Works in horizontal distance s (range = s / cos(elevation)): all beams of
    one azimuth share their xy slabs, so only the cheap combination step runs
    over all (A, E, B) ray-box pairs.

    Returns range (A * E,) in metres (inf for no hit), surface id (A * E,) and
    the cosine of the incidence angle (A * E,), azimuth-major.
    """
    num_az, num_el = len(azimuth), len(elevation)
    slope = _nonzero(np.tan(elevation))
    # Ground plane; rays pointing up never reach it.
    s_hit = np.broadcast_to(np.where(slope < 0.0, -_SENSOR_HEIGHT / slope, np.inf), (num_az, num_el)).copy()
    surface = np.full((num_az, num_el), _GROUND)
    cos_inc = np.broadcast_to(np.abs(np.sin(elevation)), (num_az, num_el)).copy()

    if len(scene["yaw"]):
        # Horizontal slabs in each box frame, (A, B).
        c, s = np.cos(scene["yaw"]), np.sin(scene["yaw"])
        rel = origin_xy - scene["center"]
        ox = c * rel[:, 0] + s * rel[:, 1]
        oy = -s * rel[:, 0] + c * rel[:, 1]
        ca, sa = np.cos(azimuth)[:, None], np.sin(azimuth)[:, None]
        hdx, hdy = ca * c + sa * s, -ca * s + sa * c
        inv_x, inv_y = 1.0 / _nonzero(hdx), 1.0 / _nonzero(hdy)
        mid_x, mid_y = -ox * inv_x, -oy * inv_y
        half_x, half_y = scene["half"][:, 0] * np.abs(inv_x), scene["half"][:, 1] * np.abs(inv_y)
        near_x, near_y = mid_x - half_x, mid_y - half_y
        xy_near = np.maximum(near_x, near_y)
        xy_far = np.minimum(mid_x + half_x, mid_y + half_y)
        # Vertical slab between ground and box top, (E, B).
        s_bottom = (-_SENSOR_HEIGHT / slope)[:, None]
        s_top = scene["top"] / slope[:, None]
        z_near, z_far = np.minimum(s_bottom, s_top), np.maximum(s_bottom, s_top)

        near = np.maximum(xy_near[:, None, :], z_near[None])
        far = np.minimum(xy_far[:, None, :], z_far[None])
        # The sensor is never inside a box, so a hit always enters at near > 0.
        s_box = np.where((near <= far) & (near > 0.0), near, np.inf)
        box = np.argmin(s_box, axis=2)
        s_box = np.take_along_axis(s_box, box[..., None], axis=2)[..., 0]

        on_box = s_box < s_hit
        a, e = np.nonzero(on_box)
        b = box[a, e]
        s_hit[a, e] = s_box[a, e]
        surface[a, e] = scene["category"][b]
        # A ray enters through a side when its horizontal slab is crossed
        # last, else through the top; the incidence cosine is the ray's
        # component along that face normal.
        side = np.where(near_x[a, b] > near_y[a, b], np.abs(hdx[a, b]), np.abs(hdy[a, b])) * np.cos(elevation[e])
        cos_inc[a, e] = np.where(xy_near[a, b] >= z_near[e, b], side, np.abs(np.sin(elevation[e])))
    return (s_hit / np.cos(elevation)).reshape(-1), surface.reshape(-1), cos_inc.reshape(-1)


def _intensity(rng: np.random.Generator, surface: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
    value = _INTENSITY_MEAN[surface] * (0.4 + 0.6 * cos_inc) + rng.normal(size=len(surface)) * _INTENSITY_STD[surface]
    vehicle = (surface == _CAR) | (surface == _TRUCK)
    reflector = vehicle & (rng.random(len(surface)) < _RETROREFLECTOR_PROB)
    value = np.where(reflector, rng.uniform(200.0, 255.0, size=len(surface)), value)
    return np.round(np.clip(value, 0.0, 255.0))


def synthetic_lidar(
    num_sweeps: int = 10,
    seed: int = 0,
    *,
    num_beams: int = 32,
    azimuth_steps: int = 1090,
    sweep_interval: float = 0.05,
    ego_speed: float = 8.0,
    ego_yaw_rate: float = 0.1,
    num_obstacles: int = 40,
    point_cloud_range: Sequence[float] = DEFAULT_POINT_CLOUD_RANGE,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Simulate a multi-sweep spinning-LiDAR point cloud of a static street scene.

    Each sweep casts ``num_beams * azimuth_steps`` rays (elevations evenly
    spaced over -30.67..+10.67 degrees, azimuths evenly spaced over one
    revolution with a random per-sweep phase) from the sensor 1.84 m above a
    flat ground, against ``num_obstacles`` boxes kept 3 m clear of every
    sweep's ego pose: vehicles and pedestrians with centres uniform over the
    xy extent of ``point_cloud_range``, and walls 12-30 m to either side of
    the road (the key-frame x axis) along its x extent. Returns
    beyond 70 m and about 7 % of the rays are dropped; ranges get 2 cm
    Gaussian noise. The output is not cropped to ``point_cloud_range``.

    Args:
        num_sweeps: number of sweeps S >= 1; sweep k was captured
            ``k * sweep_interval`` seconds before the key frame (k = 0).
        seed: seed of the numpy random generator; equal seeds give bitwise
            equal output.
        num_beams: number of laser beams (elevation angles), >= 1.
        azimuth_steps: rays per beam and revolution, >= 1.
        sweep_interval: time between sweeps in seconds, >= 0.
        ego_speed: ego speed along its heading in m/s.
        ego_yaw_rate: ego yaw rate in rad/s (positive turns left).
        num_obstacles: number of boxes (about a tenth are walls), >= 0.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) in
            metres; only used to place obstacles.
        dtype: floating-point dtype of the result.

    Returns:
        CPU tensor of shape (N, 5) with columns x, y, z (metres, key-frame ego
        frame, ground at z = -1.84), intensity (integers in [0, 255]) and time
        lag dt (seconds, ``k * sweep_interval``). Rows are ordered sweep by
        sweep from the key frame, and within a sweep in firing order: for each
        azimuth step, its beams from lowest to highest.

    Raises:
        ValueError: if an argument is out of range, or obstacles cannot be
            placed clear of the ego path.
    """
    num_sweeps = _check_int("num_sweeps", num_sweeps, 1)
    num_beams = _check_int("num_beams", num_beams, 1)
    azimuth_steps = _check_int("azimuth_steps", azimuth_steps, 1)
    num_obstacles = _check_int("num_obstacles", num_obstacles, 0)
    if not np.isfinite(sweep_interval) or sweep_interval < 0:
        raise ValueError(f"sweep_interval must be a finite number >= 0, got {sweep_interval!r}")
    if not np.isfinite(ego_speed):
        raise ValueError(f"ego_speed must be finite, got {ego_speed!r}")
    if not np.isfinite(ego_yaw_rate):
        raise ValueError(f"ego_yaw_rate must be finite, got {ego_yaw_rate!r}")
    lo, hi = _check_range(point_cloud_range)
    _check_dtype(dtype)

    rng = np.random.default_rng(seed)
    sensor_xy, heading = _ego_poses(num_sweeps, sweep_interval, ego_speed, ego_yaw_rate)
    scene = _make_scene(rng, num_obstacles, lo, hi, sensor_xy)

    elevation = np.deg2rad(np.linspace(*_ELEVATION_DEG, num_beams))
    step = 2.0 * np.pi / azimuth_steps
    sweeps = []
    for k in range(num_sweeps):
        # Azimuth-major grid so rows come out in firing order.
        azimuth = heading[k] + rng.uniform(0.0, step) + step * np.arange(azimuth_steps)
        az, el = np.meshgrid(azimuth, elevation, indexing="ij")
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)

        t_hit, surface, cos_inc = _cast(sensor_xy[k], azimuth, elevation, scene)
        noisy_range = t_hit + rng.normal(0.0, _RANGE_NOISE_STD, size=len(dirs))
        keep = (t_hit <= _MAX_RANGE) & (rng.random(len(dirs)) >= _DROPOUT)
        intensity = _intensity(rng, surface, cos_inc)

        xyz = noisy_range[keep, None] * dirs[keep]
        xyz[:, :2] += sensor_xy[k]
        dt = np.full(len(xyz), k * sweep_interval)
        sweeps.append(np.column_stack([xyz, intensity[keep], dt]))
    return torch.from_numpy(np.concatenate(sweeps)).to(dtype)


def random_points(
    num_points: int,
    point_cloud_range: Sequence[float] = DEFAULT_POINT_CLOUD_RANGE,
    *,
    num_features: int = 5,
    outside_fraction: float = 0.1,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Unstructured random points, a given share of them outside a range.

    ``round(outside_fraction * num_points)`` points, at random rows, lie
    outside ``point_cloud_range``: each beyond a randomly chosen face by 1 % to
    50 % of the range extent on that axis, with its other coordinates uniform
    over the range grown by 50 % on each side. The rest are uniform inside,
    satisfying ``min <= coordinate < max`` after the cast to ``dtype``.

    Args:
        num_points: number of points N >= 0.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        num_features: number of columns F >= 3: x, y, z, then (if F >= 4) an
            integer intensity in [0, 255], then features uniform in [0, 1).
        outside_fraction: share of points outside the range, in [0, 1].
        seed: seed of the numpy random generator.
        dtype: floating-point dtype of the result.

    Returns:
        CPU tensor of shape (N, F).

    Raises:
        ValueError: if an argument is out of range.
    """
    num_points = _check_int("num_points", num_points, 0)
    num_features = _check_int("num_features", num_features, 3)
    if not 0.0 <= outside_fraction <= 1.0:
        raise ValueError(f"outside_fraction must be in [0, 1], got {outside_fraction!r}")
    lo, hi = _check_range(point_cloud_range)
    _check_dtype(dtype)

    rng = np.random.default_rng(seed)
    extent = hi - lo
    num_outside = int(round(outside_fraction * num_points))
    outside = rng.permutation(num_points) < num_outside

    xyz = lo + rng.random((num_points, 3)) * extent
    grown = lo - 0.5 * extent + rng.random((num_points, 3)) * 2.0 * extent
    axis = rng.integers(0, 3, size=num_points)
    beyond_max = rng.random(num_points) < 0.5
    offset = rng.uniform(0.01, 0.5, size=num_points) * extent[axis]
    xyz[outside] = grown[outside]
    rows = np.flatnonzero(outside)
    xyz[rows, axis[rows]] = np.where(beyond_max[rows], hi[axis[rows]] + offset[rows], lo[axis[rows]] - offset[rows])

    features = rng.random((num_points, num_features - 3))
    if num_features >= 4:
        features[:, 0] = rng.integers(0, 256, size=num_points)
    points = torch.from_numpy(np.concatenate([xyz, features], axis=1)).to(dtype)

    # Rounding to dtype can lift a value just below max onto it; push it back
    # so inside points stay strictly below the upper bound.
    upper = torch.from_numpy(hi).to(dtype)
    below = torch.nextafter(upper, torch.from_numpy(lo).to(dtype))
    inside = torch.from_numpy(~outside)
    coords = points[:, :3]
    coords[inside] = torch.where(coords[inside] >= upper, below, coords[inside])
    return points
