"""Tests of the synthetic LiDAR generator and the random point sampler."""

import math

import numpy as np
import pytest
import torch

from livip3d.data.synthetic import random_points, synthetic_lidar

RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
GROUND_Z = -1.84


def _inside(points: torch.Tensor, point_cloud_range=RANGE) -> torch.Tensor:
    lo = torch.tensor(point_cloud_range[:3], dtype=points.dtype)
    hi = torch.tensor(point_cloud_range[3:], dtype=points.dtype)
    return ((points[:, :3] >= lo) & (points[:, :3] < hi)).all(dim=1)


@pytest.fixture(scope="module")
def cloud() -> torch.Tensor:
    return synthetic_lidar()


@pytest.fixture(scope="module")
def ground_only() -> torch.Tensor:
    return synthetic_lidar(num_obstacles=0)


def test_shape_and_dtype(cloud):
    assert cloud.dtype == torch.float32
    assert cloud.device.type == "cpu"
    assert cloud.ndim == 2 and cloud.shape[1] == 5
    assert torch.isfinite(cloud).all()
    small = synthetic_lidar(2, azimuth_steps=100, dtype=torch.float64)
    assert small.dtype == torch.float64 and small.shape[1] == 5


def test_default_point_count(cloud):
    assert 160_000 <= cloud.shape[0] <= 300_000


def test_deterministic_per_seed(cloud):
    again = synthetic_lidar()
    assert again.shape == cloud.shape
    assert torch.equal(again, cloud)
    other = synthetic_lidar(seed=1)
    assert other.shape != cloud.shape or not torch.equal(other, cloud)


def test_time_lags_are_sweep_multiples(cloud):
    expected = torch.tensor([k * 0.05 for k in range(10)], dtype=torch.float32)
    assert torch.equal(torch.unique(cloud[:, 4]), expected)
    # Key frame first, then ever older sweeps.
    assert (cloud[1:, 4] >= cloud[:-1, 4]).all()
    three = synthetic_lidar(3, sweep_interval=0.1, azimuth_steps=200, dtype=torch.float64)
    assert torch.equal(torch.unique(three[:, 4]), torch.tensor([0.0, 0.1, 0.2], dtype=torch.float64))


def test_intensity_is_integer_in_byte_range(cloud):
    intensity = cloud[:, 3]
    assert torch.equal(intensity, torch.round(intensity))
    assert intensity.min() >= 0 and intensity.max() <= 255
    assert intensity.unique().numel() > 20


def test_mostly_inside_range_but_not_cropped(cloud):
    inside = _inside(cloud).double().mean().item()
    assert inside > 0.85
    assert inside < 0.995


def test_key_frame_ground_height(cloud, ground_only):
    key = ground_only[ground_only[:, 4] == 0]
    assert ((key[:, 2] - GROUND_Z).abs() < 0.15).all()
    # With obstacles the ground still dominates the key frame.
    key = cloud[cloud[:, 4] == 0]
    on_ground = (key[:, 2] - GROUND_Z).abs() < 0.1
    assert on_ground.double().mean() > 0.5
    assert abs(key[on_ground, 2].median().item() - GROUND_Z) < 0.01


def test_key_frame_is_in_firing_order(ground_only):
    key = ground_only[ground_only[:, 4] == 0].double()
    azimuth = np.unwrap(torch.atan2(key[:, 1], key[:, 0]).numpy())
    step = np.diff(azimuth)
    assert (step > -1e-4).all()
    assert (step < 10 * 2 * math.pi / 1090).all()
    assert azimuth[-1] - azimuth[0] < 2 * math.pi
    # Within one azimuth step the beams fire from lowest to highest, so the
    # ground range grows until the next step starts over.
    ground_range = key[:, :2].norm(dim=1).numpy()
    same_step = step < 1e-4
    assert (np.diff(ground_range)[same_step] > 0).all()


def test_past_sweeps_follow_ego_motion(ground_only):
    # Without obstacles a sweep's ground rings centre on the sensor, which was
    # 0.45 s * 8 m/s behind the key frame for the oldest sweep.
    oldest = ground_only[ground_only[:, 4] == ground_only[:, 4].max()].double()
    centroid = oldest[:, :2].mean(dim=0)
    assert abs(centroid[0].item() + 3.6) < 0.3
    assert abs(centroid[1].item()) < 0.3


def test_random_points_outside_fraction():
    points = random_points(20_000, RANGE, outside_fraction=0.1, seed=3)
    assert points.shape == (20_000, 5) and points.dtype == torch.float32
    inside = _inside(points)
    assert abs((~inside).double().mean().item() - 0.1) < 0.01
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    outside = points[~inside, :3]
    for axis in range(3):
        assert (outside[:, axis] < lo[axis]).any() and (outside[:, axis] >= hi[axis]).any()
    intensity = points[:, 3]
    assert torch.equal(intensity, torch.round(intensity))
    assert intensity.min() >= 0 and intensity.max() <= 255
    assert ((points[:, 4] >= 0) & (points[:, 4] < 1)).all()
    assert _inside(random_points(5_000, RANGE, outside_fraction=0.0, dtype=torch.float64)).all()
    assert random_points(10, num_features=3).shape == (10, 3)
    assert torch.equal(random_points(100, seed=4), random_points(100, seed=4))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"num_sweeps": 0}, "num_sweeps"),
        ({"num_beams": 0}, "num_beams"),
        ({"azimuth_steps": 0}, "azimuth_steps"),
        ({"dtype": torch.int32}, "dtype"),
        ({"num_obstacles": -1}, "num_obstacles"),
        ({"sweep_interval": -0.05}, "sweep_interval"),
        ({"point_cloud_range": (0, 0, 0, 1, 1)}, "point_cloud_range"),
    ],
)
def test_synthetic_lidar_rejects_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        synthetic_lidar(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"num_points": -1}, "num_points"),
        ({"num_features": 2}, "num_features"),
        ({"outside_fraction": 1.5}, "outside_fraction"),
        ({"dtype": torch.int64}, "dtype"),
        ({"point_cloud_range": (0, 0, 0, -1, 1, 1)}, "point_cloud_range"),
    ],
)
def test_random_points_rejects_bad_arguments(kwargs, name):
    kwargs = {"num_points": 10, **kwargs}
    with pytest.raises(ValueError, match=name):
        random_points(**kwargs)
