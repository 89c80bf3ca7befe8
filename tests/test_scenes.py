"""Synthetic multi-frame scenes (livip3d.data.scenes): determinism, the Frame contract's shapes,
kinematics, track ids, LiDAR hits, camera rendering and calibration, futures."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import assert_same

from livip3d.data import CLASS_NAMES, Frame, SceneConfig, clip, make_scene, paper_config, tiny_config
from livip3d.data.camera_rig import CAMERA_NAMES, camera_rig
from livip3d.data.kinematics import CLASS_KINEMATICS, simulate
from livip3d.data.render import CLASS_COLOURS
from livip3d.reference.multi_camera import project_reference_points

SENSOR_HEIGHT = 1.84
TENSOR_FIELDS = [f.name for f in dataclasses.fields(Frame) if f.name != "timestamp"]


@pytest.fixture(scope="module")
def scene():
    return make_scene(tiny_config(), seed=3)


@pytest.fixture(scope="module")
def busy_scenes():
    """A few small-image scenes with many agents and coarse LiDAR, for statistics."""
    config = tiny_config(agents_per_class=((3, 5),) * 7, azimuth_steps=360, num_clutter=8)
    return [make_scene(config, seed=seed) for seed in (11, 12, 13)]


def _frame_agents_global(scene, frame_index):
    """Global xy (M, 2) of the frame's boxes through its ego pose."""
    frame = scene.frames[frame_index]
    pose = frame.ego_pose.numpy()
    xy = frame.boxes[:, :2].double().numpy()
    return xy @ pose[:2, :2].T + pose[:2, 3]


def _to_frame(xy_global, frame):
    pose = frame.ego_pose.numpy()
    return (xy_global - pose[:2, 3]) @ pose[:2, :2]


# ------------------------------------------------------------------------- determinism
def test_same_seed_is_bitwise_equal(scene):
    again = make_scene(tiny_config(), seed=3)
    assert len(again.frames) == len(scene.frames) == 3
    for k, (a, b) in enumerate(zip(scene.frames, again.frames)):
        for name in TENSOR_FIELDS:
            assert_same(getattr(a, name), getattr(b, name), name, f"frame {k}")
        assert a.timestamp == b.timestamp
    np.testing.assert_array_equal(scene.agent_states, again.agent_states)


def test_config_seed_is_the_default_and_seeds_differ(scene):
    assert torch.equal(make_scene(tiny_config(seed=3)).frames[0].points, scene.frames[0].points)
    other = make_scene(tiny_config(), seed=4)
    assert not torch.equal(other.frames[0].ego_pose, scene.frames[0].ego_pose)
    assert other.frames[0].points.shape != scene.frames[0].points.shape or \
        not torch.equal(other.frames[0].points, scene.frames[0].points)
    assert not torch.equal(other.frames[0].images, scene.frames[0].images)


# ------------------------------------------------------------------------------ shapes
def _check_frame(frame, config: SceneConfig):
    height, width = config.image_size
    m = frame.boxes.shape[0]
    expected = {
        "points": ((frame.points.shape[0], 5), torch.float32),
        "images": ((6, 3, height, width), torch.float32),
        "image_size": ((2,), torch.int64),
        "intrinsics": ((6, 3, 3), torch.float32),
        "lidar2cam": ((6, 4, 4), torch.float32),
        "lidar2img": ((6, 4, 4), torch.float32),
        "ego_pose": ((4, 4), torch.float64),
        "boxes": ((m, 9), torch.float32),
        "labels": ((m,), torch.int64),
        "track_ids": ((m,), torch.int64),
        "future": ((m, config.num_future, 2), torch.float32),
        "future_valid": ((m, config.num_future), torch.bool),
        "past": ((m, config.num_past, 2), torch.float32),
        "past_valid": ((m, config.num_past), torch.bool),
        "num_lidar_points": ((m,), torch.int64),
        "camera_valid": ((6,), torch.bool),
    }
    assert set(expected) == set(TENSOR_FIELDS)
    for name, (shape, dtype) in expected.items():
        value = getattr(frame, name)
        assert tuple(value.shape) == shape and value.dtype == dtype, f"{name}: {tuple(value.shape)} {value.dtype}"
    assert frame.image_size.tolist() == [height, width]
    moved = frame.to("meta")  # every tensor moves but the image size, which the model reads on the host
    assert all(getattr(moved, n).device.type == "meta" for n in TENSOR_FIELDS if n != "image_size")
    assert moved.image_size.device.type == "cpu" and torch.equal(moved.image_size, frame.image_size)
    assert frame.camera_valid.all()  # synthetic cameras never fail
    assert frame.images.min() >= 0 and frame.images.max() <= 1
    assert torch.isfinite(frame.points).all() and torch.isfinite(frame.boxes).all()
    assert isinstance(frame.timestamp, float)


def test_tiny_frame_fields(scene):
    assert scene.class_names == CLASS_NAMES == ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
    assert CAMERA_NAMES[0] == "CAM_FRONT" and len(CAMERA_NAMES) == 6
    for frame in scene.frames:
        _check_frame(frame, scene.config)
        assert 20_000 < frame.points.shape[0] < 70_000
        assert frame.boxes.shape[0] > 0
    times = [frame.timestamp for frame in scene.frames]
    np.testing.assert_allclose(np.diff(times), 0.5)


def test_paper_config_shapes():
    config = paper_config()
    assert config.image_size == (900, 1600) and config.num_sweeps == 10 and config.num_beams == 32
    assert config.num_frames == 3 and config.num_future == 12 and config.frame_interval == 0.5
    # Paper-size images, but a coarse LiDAR and one frame to keep the test fast.
    light = make_scene(paper_config(num_frames=1, azimuth_steps=32, num_clutter=4,
                                    agents_per_class=((2, 2),) + ((0, 1),) * 6), seed=1)
    _check_frame(light.frames[0], light.config)


def test_paper_point_count_per_sweep():
    # 32 x 1090 rays a sweep as the paper's LiDAR: 10 sweeps make 160k-300k points (docs/design.md §1).
    small = make_scene(paper_config(num_frames=1, image_size=(8, 16), num_clutter=4,
                                    agents_per_class=((2, 2),) + ((0, 1),) * 6), seed=1)
    assert 160_000 <= small.frames[0].points.shape[0] <= 300_000


def test_empty_scene():
    config = tiny_config(agents_per_class=((0, 0),) * 7, num_clutter=0, num_past=0, num_future=0, num_frames=1)
    frame = make_scene(config, seed=1).frames[0]
    _check_frame(frame, config)
    assert frame.boxes.shape == (0, 9) and frame.future.shape == (0, 0, 2) and frame.past.shape == (0, 0, 2)
    # Nothing but ground (and the sky, which returns nothing).
    assert (frame.points[:, 2] + SENSOR_HEIGHT).abs().max() < 0.15


def test_clip_and_to(scene):
    frames = clip(scene, 0, 3).frames
    assert len(frames) == 3 and frames[0] is scene.frames[0]
    assert clip(scene, 1, 2).frames[0] is scene.frames[1]
    for start, length in ((2, 2), (-1, 1), (0, 0)):
        with pytest.raises(ValueError, match="clip"):
            clip(scene, start, length)
    moved = scene.frames[0].to("cpu")
    assert torch.equal(moved.boxes, scene.frames[0].boxes)


@pytest.mark.parametrize(("overrides", "name"), [
    ({"image_size": (0, 10)}, "image_size"),
    ({"agents_per_class": ((1, 2),)}, "agents_per_class"),
    ({"agents_per_class": ((3, 2),) * 7}, "agents_per_class"),
    ({"point_cloud_range": (0, 0, 0, -1, 1, 1)}, "point_cloud_range"),
    ({"num_sweeps": 0}, "num_sweeps"),
    ({"num_future": -1}, "num_future"),
    ({"frame_interval": 0.47}, "frame_interval"),
])
def test_config_rejects_bad_values(overrides, name):
    with pytest.raises(ValueError, match=name):
        tiny_config(**overrides)


# -------------------------------------------------------------------------- kinematics
def test_simulated_motion_respects_class_limits():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(7), 40)
    initial = np.column_stack([rng.uniform(-20, 20, (len(labels), 2)), rng.uniform(-np.pi, np.pi, len(labels))])
    parked = rng.random(len(labels)) < 0.2
    dt = 0.05
    states = simulate(np.random.default_rng(1), labels, initial, parked, 400, dt)
    speed, yaw = states[..., 3], states[..., 2]
    for label, name in enumerate(CLASS_NAMES):
        kin = CLASS_KINEMATICS[name]
        mine = labels == label
        assert speed[mine].min() >= 0 and speed[mine].max() <= kin.max_speed + 1e-9, name
        accel = np.diff(speed[mine], axis=1) / dt
        assert accel.max() <= kin.max_accel + 1e-6 and accel.min() >= -kin.max_decel - 1e-6, name
        yaw_rate = np.abs(np.diff(yaw[mine], axis=1)) / dt
        assert yaw_rate.max() <= kin.max_yaw_rate + 1e-9, name
        # Plausible, not frozen: moving agents cruise and some of them turn.
        moving = mine & ~parked
        assert np.median(speed[moving]) > 0.3 * kin.cruise_speed[0], name
        assert (np.abs(yaw[moving, -1] - yaw[moving, 0]) > 0.3).any(), name
        # Parked agents never move.
        still = mine & parked
        np.testing.assert_array_equal(states[still, :, :3], np.repeat(states[still, :1, :3], 400, axis=1))
    # Position steps follow speed and heading.
    step = np.linalg.norm(np.diff(states[..., :2], axis=1), axis=-1)
    mean_speed = 0.5 * (speed[:, 1:] + speed[:, :-1])
    np.testing.assert_allclose(step, mean_speed * dt, atol=1e-9)


def test_ground_truth_futures_follow_class_kinematics(busy_scenes):
    checked = 0
    for scene in busy_scenes:
        for frame in scene.frames:
            boxes = frame.boxes.double().numpy()
            speed = np.hypot(boxes[:, 7], boxes[:, 8])
            for i, label in enumerate(frame.labels.tolist()):
                kin = CLASS_KINEMATICS[CLASS_NAMES[label]]
                assert speed[i] <= kin.max_speed + 1e-4
                if speed[i] > 1.0:  # moving along the heading
                    assert abs(math.remainder(math.atan2(boxes[i, 8], boxes[i, 7]) - boxes[i, 6], 2 * math.pi)) < 1e-3
                valid = frame.future_valid[i].numpy()
                track = np.concatenate([boxes[i:i + 1, :2], frame.future[i].double().numpy()])
                ok = np.concatenate([[True], valid])
                pair = ok[1:] & ok[:-1]
                steps = track[1:] - track[:-1]
                length = np.linalg.norm(steps, axis=1)
                assert (length[pair] <= kin.max_speed * 0.5 + 1e-3).all(), CLASS_NAMES[label]
                # Chord headings of consecutive 0.5 s steps turn by at most the yaw-rate limit.
                heading = np.arctan2(steps[:, 1], steps[:, 0])
                both = pair[1:] & pair[:-1] & (length[1:] > 0.5) & (length[:-1] > 0.5)
                turn = np.abs(np.remainder(np.diff(heading) + np.pi, 2 * np.pi) - np.pi)
                assert (turn[both] <= kin.max_yaw_rate * 0.5 + 0.02).all(), CLASS_NAMES[label]
                checked += int(both.sum())
    assert checked > 100


# --------------------------------------------------------------------- ids, futures, past
def test_track_ids_persist_across_frames(busy_scenes):
    matched = 0
    for scene in busy_scenes:
        for k in range(len(scene.frames) - 1):
            now, nxt = scene.frames[k], scene.frames[k + 1]
            assert len(set(now.track_ids.tolist())) == len(now.track_ids)
            now_global = _frame_agents_global(scene, k)
            nxt_global = _frame_agents_global(scene, k + 1)
            nxt_index = {t: j for j, t in enumerate(nxt.track_ids.tolist())}
            future_global = now.future[:, 0].double().numpy() @ now.ego_pose.numpy()[:2, :2].T + now.ego_pose.numpy()[:2, 3]
            for i, track in enumerate(now.track_ids.tolist()):
                if track not in nxt_index:
                    continue
                j = nxt_index[track]
                assert nxt.labels[j] == now.labels[i]
                assert torch.equal(nxt.boxes[j, 3:6], now.boxes[i, 3:6])  # same size
                # The next frame's box is where this frame's first future step said it would be.
                np.testing.assert_allclose(nxt_global[j], future_global[i], atol=2e-3)
                assert np.linalg.norm(nxt_global[j] - now_global[i]) <= 0.5 * 16.0 + 1e-3
                matched += 1
    assert matched > 30


def test_futures_and_past_match_the_simulation(busy_scenes):
    invalid = 0
    for scene in busy_scenes:
        config = scene.config
        pcr = config.point_cloud_range
        sub = config.steps_per_frame
        for frame, key in zip(scene.frames, scene.key_steps.tolist()):
            tracks = frame.track_ids.numpy()
            for name, steps in (("future", key + sub * np.arange(1, config.num_future + 1)),
                                ("past", key - sub * np.arange(1, config.num_past + 1))):
                expected = _to_frame(scene.agent_states[tracks][:, steps, :2], frame)
                np.testing.assert_allclose(getattr(frame, name).double().numpy(), expected, atol=2e-3)
                in_range = ((expected[..., 0] >= pcr[0]) & (expected[..., 0] < pcr[3]) &
                            (expected[..., 1] >= pcr[1]) & (expected[..., 1] < pcr[4]))
                valid = scene.agent_alive[tracks][:, steps] & in_range
                np.testing.assert_array_equal(getattr(frame, f"{name}_valid").numpy(), valid)
                invalid += int((~valid).sum())
            # Ground truth = the alive agents whose centre is in range.
            alive = np.flatnonzero(scene.agent_alive[:, key])
            xy = _to_frame(scene.agent_states[alive, key, :2], frame)
            in_range = (xy[:, 0] >= pcr[0]) & (xy[:, 0] < pcr[3]) & (xy[:, 1] >= pcr[1]) & (xy[:, 1] < pcr[4])
            assert tracks.tolist() == alive[in_range].tolist()
            boxes = frame.boxes.double().numpy()
            assert (boxes[:, 6] >= -math.pi).all() and (boxes[:, 6] < math.pi).all()
            np.testing.assert_allclose(boxes[:, 2], boxes[:, 5] / 2 - SENSOR_HEIGHT, atol=1e-5)
    assert invalid > 0  # some agents leave the range or the scene


# ------------------------------------------------------------------------------- LiDAR
def _inside(points, box, margin):
    x, y, z, w, l, h, yaw = box[:7]
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = points[:, 0] - x, points[:, 1] - y
    along, across = c * dx + s * dy, -s * dx + c * dy
    return ((np.abs(along) <= l / 2 + margin) & (np.abs(across) <= w / 2 + margin) &
            (points[:, 2] > z - h / 2 + 0.1) & (points[:, 2] <= z + h / 2 + margin))


def test_lidar_points_hit_the_boxes(busy_scenes):
    near_boxes = near_hit = 0
    for scene in busy_scenes:
        for frame in scene.frames:
            points = frame.points.double().numpy()
            key = points[points[:, 4] == 0]
            boxes = frame.boxes.double().numpy()
            on_agents = np.zeros(len(key), dtype=bool)
            for i, box in enumerate(boxes):
                inside = _inside(key, box, 0.05)
                assert inside.sum() == frame.num_lidar_points[i]
                on_agents |= inside
                if np.hypot(box[0], box[1]) < 20:
                    near_boxes += 1
                    near_hit += frame.num_lidar_points[i].item() >= 3
            assert 0.003 < on_agents.mean() < 0.5
            # Nothing reaches a box far outside the range (beyond the 70 m the LiDAR sees).
            assert not _inside(points, np.array([150.0, 20.0, -1.0, 2.0, 5.0, 1.7, 0.3]), 0.0).any()
            assert np.hypot(points[:, 0], points[:, 1]).max() < 75.0
            # The ground is flat at -1.84 m under the sensor.
            ground = key[np.hypot(key[:, 0], key[:, 1]) < 8]
            assert abs(np.median(ground[:, 2]) + SENSOR_HEIGHT) < 0.02
    assert near_hit >= 0.8 * near_boxes and near_boxes > 10


def test_sweeps_are_compensated_into_the_key_frame(busy_scenes):
    scene = max(busy_scenes, key=lambda s: s.ego_states[:, 3].mean())
    assert scene.ego_states[:, 3].mean() > 3.0
    frame = scene.frames[1]
    points = frame.points.double().numpy()
    lags = np.unique(points[:, 4])
    np.testing.assert_allclose(lags, 0.05 * np.arange(10), atol=1e-6)
    # Static clutter seen by the oldest sweep lands on the clutter where the key frame sees it.
    pose = frame.ego_pose.numpy()
    static = scene.static_boxes.copy()
    static[:, :2] = _to_frame(static[:, :2], frame)
    static[:, 2] -= SENSOR_HEIGHT
    static[:, 6] -= math.atan2(pose[1, 0], pose[0, 0])
    for lag in (0.0, 0.45):
        sweep = points[np.isclose(points[:, 4], lag) & (points[:, 2] > -1.5)]
        on_static = np.zeros(len(sweep), dtype=bool)
        for box in static:
            on_static |= _inside(sweep, box, 0.1)
        assert on_static.sum() > 50, lag


# ----------------------------------------------------------------------------- cameras
def test_calibration_is_consistent():
    intrinsics, lidar2cam, lidar2img = camera_rig((96, 160))
    k4 = np.zeros((6, 4, 4))
    k4[:, :3, :3], k4[:, 3, 3] = intrinsics, 1.0
    np.testing.assert_allclose(lidar2img, k4 @ lidar2cam)
    np.testing.assert_allclose(lidar2cam[:, :3, :3] @ lidar2cam[:, :3, :3].transpose(0, 2, 1), np.eye(3)[None].repeat(6, 0),
                               atol=1e-12)
    # A point 10 m straight ahead of the front camera, at its height, is its principal point.
    point = np.array([10.76, 0.0, -0.3, 1.0])
    pixel = lidar2img[0] @ point
    np.testing.assert_allclose(pixel[:2] / pixel[2], [80.0, 48.0])
    assert abs(pixel[2] - 10.0) < 1e-12
    # Intrinsics scale with the image: the same fields of view at the paper size.
    paper = camera_rig((900, 1600))[0]
    np.testing.assert_allclose(paper[:, 0, 0], intrinsics[:, 0, 0] * 10)


def _segment_hits_box(start, end, box):
    """Whether the segment start -> end (3,) crosses the box (x, y, z, w, l, h, yaw) before end."""
    x, y, z, w, l, h, yaw = box[:7]
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    p, d = rot @ (start - [x, y, z]), rot @ (end - start)
    half = np.array([l, w, h]) / 2
    lo, hi = 0.0, 1.0
    for axis in range(3):
        if abs(d[axis]) < 1e-12:
            if abs(p[axis]) > half[axis]:
                return False
            continue
        t0, t1 = sorted(((-half[axis] - p[axis]) / d[axis], (half[axis] - p[axis]) / d[axis]))
        lo, hi = max(lo, t0), min(hi, t1)
    return lo <= hi


def _chroma(rgb):
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / np.linalg.norm(rgb)


def test_agents_are_seen_in_their_class_colour(busy_scenes):
    checked = set()
    for scene in busy_scenes:
        config = scene.config
        pcr = config.point_cloud_range
        lo, extent = np.array(pcr[:3]), np.array(pcr[3:]) - np.array(pcr[:3])
        for frame, key in zip(scene.frames, scene.key_steps.tolist()):
            boxes = frame.boxes.double().numpy()
            # Every box the scene shows (alive agents, clutter) in this LiDAR frame.
            alive = np.flatnonzero(scene.agent_alive[:, key])
            heading = math.atan2(frame.ego_pose[1, 0].item(), frame.ego_pose[0, 0].item())
            others = [np.concatenate([_to_frame(scene.agent_states[a, key, :2], frame),
                                      [scene.agent_sizes[a, 2] / 2 - SENSOR_HEIGHT], scene.agent_sizes[a],
                                      [scene.agent_states[a, key, 2] - heading]]) for a in alive]
            for box in scene.static_boxes:
                others.append(np.concatenate([_to_frame(box[:2], frame), [box[2] - SENSOR_HEIGHT], box[3:6],
                                              [box[6] - heading]]))
            ids = alive.tolist() + [-1] * len(scene.static_boxes)

            reference = torch.from_numpy((boxes[:, :3] - lo) / extent)[None]
            grid, depth, valid = project_reference_points(reference, frame.lidar2img.double()[None], pcr,
                                                          tuple(frame.image_size.tolist()))
            grid, depth, valid = grid[0].numpy(), depth[0].numpy(), valid[0].numpy()
            lidar2cam = frame.lidar2cam.double().numpy()
            camera_centres = -np.einsum("cji,cj->ci", lidar2cam[:, :3, :3], lidar2cam[:, :3, 3])
            height, width = config.image_size
            for i, track in enumerate(frame.track_ids.tolist()):
                # The ring sees every direction from 10 m on (a small blind wedge nearer, behind).
                if np.hypot(boxes[i, 0], boxes[i, 1]) >= 10.0:
                    assert valid[:, i].any(), f"agent {track} at {boxes[i, :2]} is in no camera"
                for cam in np.flatnonzero(valid[:, i]):
                    # Clearly visible: near, big enough, nothing between the camera and its centre.
                    focal = frame.intrinsics[cam, 0, 0].item()
                    if depth[cam, i] > 25 or focal * min(boxes[i, 3], boxes[i, 5]) / depth[cam, i] < 4:
                        continue
                    if any(_segment_hits_box(camera_centres[cam], boxes[i, :3], other)
                           for other, other_id in zip(others, ids) if other_id != track):
                        continue
                    col = int((grid[cam, i, 0] + 1) / 2 * width)
                    row = int((grid[cam, i, 1] + 1) / 2 * height)
                    pixel = frame.images[cam, :, row, col].double().numpy()
                    expected = _chroma(CLASS_COLOURS[frame.labels[i]])
                    assert _chroma(pixel) @ expected > 0.999, (track, CAMERA_NAMES[cam], pixel)
                    for other_label in range(7):
                        if other_label != frame.labels[i]:
                            assert _chroma(pixel) @ _chroma(CLASS_COLOURS[other_label]) < 0.98
                    checked.add((scene.seed, int(frame.labels[i])))
    assert len({label for _, label in checked}) >= 5  # most classes seen clearly at least once


def test_images_show_sky_above_and_road_below(scene):
    images = scene.frames[0].images
    top, bottom = images[:, :, 0].mean(dim=(0, 2)), images[:, :, -1].mean(dim=(0, 2))
    assert top[2] > top[0] + 0.2  # blue sky
    assert (bottom - bottom.mean()).abs().max() < 0.05  # grey road
