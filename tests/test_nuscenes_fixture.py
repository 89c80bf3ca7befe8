"""`livip3d.data.nuscenes_fixture`: synthetic scenes written as a nuScenes v1.0 dataset that the
unmodified nuscenes-devkit reads, with the devkit's own geometry agreeing with the generator."""
import json
import os

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402

from livip3d.data import nuscenes_fixture  # noqa: E402
from livip3d.data.camera_rig import CAMERA_NAMES  # noqa: E402
from livip3d.data.scenes import tiny_config  # noqa: E402

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    info = nuscenes_fixture.write(root, scenes=2, config=tiny_config(num_frames=4, azimuth_steps=120))
    return info, NuScenes(version=info.version, dataroot=str(root), verbose=False)


def test_devkit_opens_every_table(fixture):
    info, nusc = fixture
    for table in TABLES:
        assert len(getattr(nusc, table)) > 0, table
    assert len(nusc.scene) == 2 and len(nusc.sample) == 8
    assert len(nusc.category) == 23 and len(nusc.attribute) == 8 and len(nusc.visibility) == 4
    assert [s["name"] for s in nusc.scene] == info.scene_names
    for sample in nusc.sample:
        assert set(sample["data"]) == {"LIDAR_TOP", *CAMERA_NAMES}
        assert sample["anns"]
    for sd in nusc.sample_data:
        assert os.path.isfile(os.path.join(nusc.dataroot, sd["filename"])), sd["filename"]
    # the devkit's custom-split file
    with open(os.path.join(nusc.dataroot, info.version, "splits.json")) as handle:
        splits = json.load(handle)
    assert splits["livip3d_all"] == info.scene_names and splits["livip3d_val"] == info.scene_names[-1:]
    # barriers are annotated, as a category livip3d does not predict
    assert any(a["category_name"] == "movable_object.barrier" for a in nusc.sample_annotation)


def test_chains_and_sweeps(fixture):
    info, nusc = fixture
    config = info.scenes[0].config
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        assert len(tokens) == scene["nbr_samples"] and tokens[-1] == scene["last_sample_token"]
        sd = nusc.get("sample_data", nusc.get("sample", tokens[-1])["data"]["LIDAR_TOP"])
        chain = 0
        while sd["prev"]:
            previous = nusc.get("sample_data", sd["prev"])
            assert sd["timestamp"] - previous["timestamp"] == round(config.sweep_interval * 1e6)
            sd, chain = previous, chain + 1
        assert chain + 1 == len(tokens) * config.num_sweeps  # every sweep of every key frame
    for instance in nusc.instance:
        ann, count = nusc.get("sample_annotation", instance["first_annotation_token"]), 1
        while ann["next"]:
            ann, count = nusc.get("sample_annotation", ann["next"]), count + 1
        assert count == instance["nbr_annotations"] and ann["token"] == instance["last_annotation_token"]


def test_devkit_geometry_matches_the_generator(fixture):
    """The devkit's own readers (LidarPointCloud, get_sample_data's box transform) see the generator's
    key sweep and boxes in the LIDAR_TOP frame."""
    info, nusc = fixture
    for s, scene in enumerate(info.scenes):
        for k, frame in enumerate(scene.frames):
            sample = nusc.get("sample", info.sample_tokens[s][k])
            path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
            cloud = LidarPointCloud.from_file(path).points.T  # (N, 4)
            key = frame.points[frame.points[:, 4] == 0].numpy()
            np.testing.assert_allclose(cloud[:, :4], key[:, :4], atol=1e-4)
            by_token = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in boxes}
            for row, track in zip(frame.boxes.numpy(), frame.track_ids.tolist()):
                box = by_token[info.instance_tokens[s][track]]
                np.testing.assert_allclose(box.center, row[:3], atol=1e-4)
                np.testing.assert_allclose(box.wlh, row[3:6], atol=1e-6)
                yaw = box.orientation.yaw_pitch_roll[0]
                assert abs((yaw - row[6] + np.pi) % (2 * np.pi) - np.pi) < 1e-5


def test_bad_scene_count(tmp_path):
    with pytest.raises(ValueError, match="scenes must be >= 1"):
        nuscenes_fixture.write(tmp_path, scenes=0)


def test_devkit_listing_and_renderers_run(fixture, tmp_path, capsys):
    """The devkit's own listing and rendering code runs on the fixture (camera with boxes, LiDAR sweeps)."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    info, nusc = fixture
    nusc.list_scenes()
    nusc.list_categories()
    assert "scene-livip3d-0000" in capsys.readouterr().out
    sample = nusc.get("sample", info.sample_tokens[0][1])
    nusc.render_sample_data(sample["data"]["CAM_FRONT"], out_path=str(tmp_path / "cam.png"), verbose=False)
    nusc.render_sample_data(sample["data"]["LIDAR_TOP"], nsweeps=3, out_path=str(tmp_path / "lidar.png"), verbose=False)
    import matplotlib.pyplot as plt

    plt.close("all")
    assert (tmp_path / "cam.png").stat().st_size > 0 and (tmp_path / "lidar.png").stat().st_size > 0
