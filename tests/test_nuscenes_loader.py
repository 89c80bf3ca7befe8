"""`livip3d.data.nuscenes.NuScenesClips` on the nuScenes fixture: the round trip synthetic scene ->
nuScenes files -> loader gives back the generator's frames; box centres project onto the pixels
the renderer drew them at; DataLoader workers; splits; bad input."""
import os
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("nuscenes")

from nuscenes.nuscenes import NuScenes  # noqa: E402

from livip3d.data import nuscenes_fixture  # noqa: E402
from livip3d.data.camera_rig import CAMERA_NAMES, camera_rig  # noqa: E402
from livip3d.data.nuscenes import NuScenesClip, NuScenesClips, collate_clips  # noqa: E402
from livip3d.data.render import render_boxes  # noqa: E402
from livip3d.data.scenes import Clip, tiny_config  # noqa: E402

CONFIG = tiny_config(num_frames=4, azimuth_steps=120)


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    info = nuscenes_fixture.write(root, scenes=2, config=CONFIG, seed=5)
    clips = NuScenesClips(root, info.version, clip_length=1, num_sweeps=CONFIG.num_sweeps,
                          point_cloud_range=CONFIG.point_cloud_range)
    return info, clips


@pytest.fixture
def small(tmp_path):
    """A one-scene fixture of 2 frames and 3 sweeps, for the tests that break files."""
    info = nuscenes_fixture.write(tmp_path, scenes=1, config=tiny_config(num_frames=2, azimuth_steps=40, num_sweeps=3))
    return info


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _expected_velocity(scene, agent: int, k: int) -> np.ndarray:
    """The devkit's box_velocity of agent `agent` at key frame k: the centred (or one-sided)
    difference of its annotated centres, in the LiDAR frame of key frame k."""
    steps = scene.key_steps
    alive = lambda j: 0 <= j < len(steps) and scene.agent_alive[agent, steps[j]]  # noqa: E731
    first = k - 1 if alive(k - 1) else k
    last = k + 1 if alive(k + 1) else k
    if first == last:
        return np.zeros(2)
    diff = scene.agent_states[agent, steps[last], :2] - scene.agent_states[agent, steps[first], :2]
    velocity = diff / ((steps[last] - steps[first]) * scene.config.sweep_interval)
    yaw = scene.ego_states[steps[k], 2]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]])


def test_round_trip_equals_the_generator(fixture):
    info, clips = fixture
    nusc = NuScenes(version=info.version, dataroot=info.dataroot, verbose=False)
    velocity_errors = []
    for s, scene in enumerate(info.scenes):
        count = len(scene.frames)
        instance_index = {agent: nusc.getind("instance", token) for agent, token in info.instance_tokens[s].items()}
        for k, want in enumerate(scene.frames):
            got = clips.frame(s, k)
            # points after the sweep transform, in the generator's order (key sweep first)
            assert got.points.shape == want.points.shape and got.points.dtype == torch.float32
            torch.testing.assert_close(got.points, want.points, atol=1e-4, rtol=0)
            # calibration, pose, time
            torch.testing.assert_close(got.intrinsics, want.intrinsics)
            torch.testing.assert_close(got.lidar2cam, want.lidar2cam, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(got.lidar2img, want.lidar2img, atol=1e-3, rtol=1e-5)
            torch.testing.assert_close(got.ego_pose, want.ego_pose, atol=1e-9, rtol=0)
            assert got.timestamp - want.timestamp == pytest.approx(info.time_origin_us[s] * 1e-6, abs=1e-5)
            assert got.image_size.tolist() == list(CONFIG.image_size)
            assert bool(got.camera_valid.all())
            assert (got.images - want.images).abs().mean() < 0.02  # JPEG
            # ground truth
            assert len(got.boxes) == len(want.boxes)
            torch.testing.assert_close(got.boxes[:, :6], want.boxes[:, :6], atol=1e-4, rtol=0)
            assert np.abs(_wrap(got.boxes[:, 6].numpy() - want.boxes[:, 6].numpy())).max(initial=0) < 1e-5
            assert torch.equal(got.labels, want.labels)
            assert torch.equal(got.num_lidar_points, want.num_lidar_points)
            assert got.track_ids.tolist() == [instance_index[a] for a in want.track_ids.tolist()]
            for row, agent in enumerate(want.track_ids.tolist()):
                np.testing.assert_allclose(got.boxes[row, 7:9].numpy(), _expected_velocity(scene, agent, k), atol=1e-4)
            velocity_errors += (got.boxes[:, 7:9] - want.boxes[:, 7:9]).norm(dim=1).tolist()
            # futures / pasts: the generator's where the fixture has the sample
            future_exists = torch.arange(1, 13) + k < count
            past_exists = k - torch.arange(1, 5) >= 0
            assert torch.equal(got.future_valid, want.future_valid & future_exists)
            assert torch.equal(got.past_valid, want.past_valid & past_exists)
            torch.testing.assert_close(got.future[got.future_valid], want.future[got.future_valid], atol=1e-4, rtol=0)
            torch.testing.assert_close(got.past[got.past_valid], want.past[got.past_valid], atol=1e-4, rtol=0)
    # the finite difference stays close to the generator's instantaneous velocity
    assert np.median(velocity_errors) < 0.3


def test_box_centres_project_onto_the_rendered_pixel(fixture):
    info, clips = fixture
    half = NuScenesClips(info.dataroot, info.version, clip_length=1, num_sweeps=1, image_size=(48, 80),
                         point_cloud_range=CONFIG.point_cloud_range)
    height, width = CONFIG.image_size
    intrinsics, lidar2cam, _ = camera_rig(CONFIG.image_size)
    checked = 0
    for s, scene in enumerate(info.scenes):
        for k, want in enumerate(scene.frames):
            got, small = clips.frame(s, k), half.frame(s, k)
            assert small.images.shape[-2:] == (48, 80) and small.image_size.tolist() == [48, 80]
            centres = torch.cat([got.boxes[:, :3], torch.ones(len(got.boxes), 1)], dim=1).double()
            for cam in range(len(CAMERA_NAMES)):
                projected = centres @ got.lidar2img[cam].double().T
                projected_half = centres @ small.lidar2img[cam].double().T
                in_cam = centres[:, :3] @ torch.from_numpy(lidar2cam[cam, :3, :3]).T + torch.from_numpy(lidar2cam[cam, :3, 3])
                for b in range(len(got.boxes)):
                    depth = float(in_cam[b, 2])
                    if depth < 0.5:
                        continue
                    # where the renderer put the centre: its pinhole projection with the rig it drew with
                    ur = intrinsics[cam, 0, 0] * float(in_cam[b, 0]) / depth + intrinsics[cam, 0, 2]
                    vr = intrinsics[cam, 1, 1] * float(in_cam[b, 1]) / depth + intrinsics[cam, 1, 2]
                    if not (0 <= ur < width and 0 <= vr < height):
                        continue
                    u, v = (projected[b, :2] / projected[b, 2]).tolist()
                    assert abs(u - ur) <= 1 and abs(v - vr) <= 1
                    uh, vh = (projected_half[b, :2] / projected_half[b, 2]).tolist()
                    assert abs(uh - ur / 2) <= 1 and abs(vh - vr / 2) <= 1
                    # ... and the renderer drew that box at that pixel
                    alone = np.zeros((3, height, width), dtype=np.float32)
                    render_boxes(alone, intrinsics[cam], lidar2cam[cam], got.boxes[b:b + 1, :3].double().numpy(),
                                 got.boxes[b:b + 1, 3:6].double().numpy(), got.boxes[b:b + 1, 6].double().numpy(),
                                 np.ones((1, 3)), np.array([7]))
                    assert alone[:, int(v), int(u)].max() > 0
                    checked += 1
    assert checked >= 10


def test_clips_and_dataloader_workers(fixture):
    info, _ = fixture
    clips = NuScenesClips(info.dataroot, info.version, clip_length=3, num_sweeps=2)
    assert len(clips) == 4  # 2 scenes x 2 windows of 3 of 4 samples
    item = clips[1]
    assert isinstance(item, NuScenesClip) and isinstance(item, Clip) and len(item.frames) == 3
    assert item.scene_name == info.scene_names[0] and item.sample_tokens == tuple(info.sample_tokens[0][1:4])
    np.testing.assert_allclose(np.unique(item.frames[0].points[:, 4].numpy()), [0.0, 0.05], atol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pin_memory without an accelerator: a warning, no pinning
        loader = torch.utils.data.DataLoader(clips, batch_size=1, num_workers=2, pin_memory=True,
                                             collate_fn=collate_clips)
        batches = list(loader)
    assert len(batches) == 4 and all(isinstance(b, NuScenesClip) for b in batches)
    torch.testing.assert_close(batches[1].frames[2].points, item.frames[2].points)
    assert batches[1].sample_tokens == item.sample_tokens
    assert len(collate_clips([item, item])) == 2
    covering = NuScenesClips(info.dataroot, info.version, clip_length=3, num_sweeps=1, stride=3, partial_last=True)
    assert [(s, start, length) for s, start, length in covering.items] == [(0, 0, 3), (0, 3, 1), (1, 0, 3), (1, 3, 1)]
    spaced = NuScenesClips(info.dataroot, info.version, clip_length=2, num_sweeps=1, stride=3, partial_last=True)
    assert spaced.items == [(0, 0, 2), (0, 3, 1), (1, 0, 2), (1, 3, 1)]
    assert NuScenesClips(info.dataroot, info.version, clip_length=2, num_sweeps=1, partial_last=True).items == \
        [(s, k, 2) for s in range(2) for k in range(3)]  # stride 1 covers everything: no extra clip
    longer = NuScenesClips(info.dataroot, info.version, clip_length=5, num_sweeps=1, partial_last=True)
    assert longer.items == [(0, 0, 4), (1, 0, 4)]
    assert len(NuScenesClips(info.dataroot, info.version, clip_length=5, num_sweeps=1)) == 0


@pytest.mark.cuda  # pinned memory needs a CUDA device
def test_pin_memory(fixture):
    info, clips = fixture
    pinned = clips[0].pin_memory()
    assert isinstance(pinned, NuScenesClip) and pinned.frames[0].points.is_pinned()


def test_splits(fixture):
    info, _ = fixture
    val = NuScenesClips(info.dataroot, info.version, split="livip3d_val", clip_length=1, num_sweeps=1)
    assert val.scene_names == info.scene_names[-1:] and len(val) == 4
    assert NuScenesClips(info.dataroot, info.version, clip_length=1, num_sweeps=1).scene_names == info.scene_names
    with pytest.raises(ValueError, match="belongs to v1.0-mini"):
        NuScenesClips(info.dataroot, info.version, split="mini_val")
    with pytest.raises(ValueError, match="unknown nuScenes split 'nope'.*livip3d_val"):
        NuScenesClips(info.dataroot, info.version, split="nope")


def test_bad_dataroot_and_version(tmp_path, small):
    with pytest.raises(FileNotFoundError, match="dataroot .*missing_folder.* is not a folder"):
        NuScenesClips(tmp_path / "missing_folder")
    with pytest.raises(FileNotFoundError, match="version folder .*v1.0-mini.*versions found .*v1.0-livip3d"):
        NuScenesClips(small.dataroot, "v1.0-mini")


def test_missing_sweep_and_image(small):
    clips = NuScenesClips(small.dataroot, small.version, clip_length=2, num_sweeps=3)
    nusc = NuScenes(version=small.version, dataroot=small.dataroot, verbose=False)
    sample = nusc.get("sample", small.sample_tokens[0][1])
    image = os.path.join(small.dataroot, nusc.get("sample_data", sample["data"]["CAM_BACK"])["filename"])
    os.remove(image)
    frame = clips[0].frames[1]
    assert frame.camera_valid.tolist() == [name != "CAM_BACK" for name in CAMERA_NAMES]
    assert float(frame.images[CAMERA_NAMES.index("CAM_BACK")].abs().sum()) == 0.0
    assert bool(clips[0].frames[0].camera_valid.all())
    sweep = nusc.get("sample_data", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["prev"])
    assert not sweep["is_key_frame"]
    os.remove(os.path.join(small.dataroot, sweep["filename"]))
    with pytest.raises(FileNotFoundError, match=os.path.basename(sweep["filename"])):
        clips[0]


def test_lidar2img_goes_through_the_global_frame_at_the_camera_time(tmp_path):
    """Cameras firing 2 sweeps (0.1 s) before the LiDAR: lidar2cam = cam <- ego(t_cam) <- global <-
    ego(t_lidar) <- LiDAR, i.e. the rig's extrinsics composed with the ego motion in between."""
    from livip3d.data.nuscenes_fixture import _lidar2global

    config = tiny_config(num_frames=2, azimuth_steps=40, num_sweeps=2)
    info = nuscenes_fixture.write(tmp_path, scenes=1, config=config, seed=1, camera_lag_steps=2)  # a moving ego
    clips = NuScenesClips(tmp_path, info.version, clip_length=2, num_sweeps=1)
    scene = info.scenes[0]
    _, rig, _ = camera_rig(config.image_size)
    moved = 0.0
    for k, frame in enumerate(clips[0].frames):
        step = int(scene.key_steps[k])
        motion = np.linalg.inv(_lidar2global(scene.ego_states[step - 2])) @ _lidar2global(scene.ego_states[step])
        moved = max(moved, float(np.abs(motion[:2, 3]).max()))
        for cam in range(len(CAMERA_NAMES)):
            np.testing.assert_allclose(frame.lidar2cam[cam].double().numpy(), rig[cam] @ motion, atol=1e-5)
    assert moved > 0.05  # the ego moved between the two instants: the test sees the difference
