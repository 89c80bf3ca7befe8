"""nuScenes evaluation on the fixture: the submission JSON passes the devkit's `load_prediction`,
its `DetectionEval` scores ground truth given as detections mAP 1, and livip3d's end-to-end
metrics give it EPA 1."""
import json

import numpy as np
import pytest
import torch

pytest.importorskip("nuscenes")

from nuscenes.eval.common.loaders import load_prediction  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402

from livip3d.data import nuscenes_fixture  # noqa: E402
from livip3d.data.nuscenes import NuScenesClips, detection_eval, submission, write_submission  # noqa: E402
from livip3d.data.scenes import tiny_config  # noqa: E402
from livip3d.evaluate import ground_truth  # noqa: E402
from livip3d.metrics import end_to_end_metrics  # noqa: E402

# 14 key frames: the 12-step (6 s) future of the first frames is inside the scene (EPA needs it)
LONG = tiny_config(num_frames=14, azimuth_steps=40, num_sweeps=2, image_size=(48, 80))


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    return nuscenes_fixture.write(root, scenes=2, config=LONG, seed=11)


def _perfect(info, split):
    """Ground truth as detections: the boxes the devkit counts (with LiDAR points), score 1."""
    clips = NuScenesClips(info.dataroot, info.version, split=split, clip_length=3, num_sweeps=1, stride=3,
                          partial_last=True, min_lidar_points=1)
    samples, predictions, truths = [], [], []
    for clip in clips:
        for token, frame in zip(clip.sample_tokens, clip.frames):
            m = len(frame.boxes)
            samples.append(dict(sample_token=token, ego_pose=frame.ego_pose, boxes=frame.boxes,
                                scores=torch.ones(m), labels=frame.labels))
            predictions.append(dict(centers=frame.boxes[:, :2], scores=torch.ones(m), labels=frame.labels,
                                    trajs=frame.future[:, None].repeat(1, 6, 1, 1), traj_scores=torch.zeros(m, 6)))
            truths.append(ground_truth(frame))
    return samples, predictions, truths


def test_perfect_detections_score_one(fixture, tmp_path):
    samples, predictions, truths = _perfect(fixture, "livip3d_val")
    assert len(samples) == len(fixture.scenes[-1].frames)  # every sample of the split, once
    path = tmp_path / "submission.json"
    write_submission(path, samples)
    boxes, meta = load_prediction(str(path), 500, DetectionBox)  # the devkit's own reader
    assert set(boxes.sample_tokens) == set(fixture.sample_tokens[-1]) and meta["use_lidar"]
    assert sum(len(boxes[t]) for t in boxes.sample_tokens) == sum(len(s["boxes"]) for s in samples)
    # boxes are back in the global frame: they equal the annotations the devkit holds
    nusc = NuScenes(version=fixture.version, dataroot=fixture.dataroot, verbose=False)
    first = boxes[samples[0]["sample_token"]][0]
    anns = [nusc.get("sample_annotation", a) for a in nusc.get("sample", samples[0]["sample_token"])["anns"]]
    nearest = min(anns, key=lambda a: np.linalg.norm(np.subtract(a["translation"], first.translation)))
    np.testing.assert_allclose(first.translation, nearest["translation"], atol=1e-4)
    np.testing.assert_allclose(first.size, nearest["size"], atol=1e-5)
    assert abs(abs(np.dot(first.rotation, nearest["rotation"])) - 1) < 1e-6
    result = detection_eval(fixture.dataroot, fixture.version, path, "livip3d_val", nusc=nusc)
    assert result["livip3d"]["mAP"] == pytest.approx(1.0, abs=1e-9)
    assert result["livip3d"]["tp_errors"]["trans_err"] < 1e-4 and result["livip3d"]["tp_errors"]["vel_err"] < 1e-4
    assert result["livip3d"]["NDS"] > 0.95
    present = len(result["livip3d"]["classes"])
    assert 0 < present <= 7 and result["official"]["mean_ap"] == pytest.approx(present / 10, abs=1e-9)
    metrics = end_to_end_metrics(predictions, truths, class_names=None)
    assert metrics["counts"]["num_gt_final"] > 0
    assert metrics["EPA"] == pytest.approx(1.0) and metrics["mAP"] == pytest.approx(1.0)
    assert metrics["minADE"] == pytest.approx(0.0) and metrics["MR"] == 0.0


def test_submission_format():
    pose = np.eye(4)
    pose[:3, 3] = [10.0, 20.0, 1.5]
    c, s = np.cos(0.3), np.sin(0.3)
    pose[:2, :2] = [[c, -s], [s, c]]
    box = torch.tensor([[1.0, 2.0, -1.0, 2.0, 4.5, 1.6, 0.2, 3.0, 0.0]])
    data = submission([dict(sample_token="t", ego_pose=pose, boxes=box, scores=torch.tensor([0.7]),
                            labels=torch.tensor([0]))])
    (entry,) = data["results"]["t"]
    np.testing.assert_allclose(entry["translation"], pose[:3, :3] @ [1.0, 2.0, -1.0] + pose[:3, 3])
    np.testing.assert_allclose(entry["size"], [2.0, 4.5, 1.6], rtol=1e-6)
    assert entry["detection_name"] == "car"
    assert entry["attribute_name"] == "vehicle.moving" and entry["detection_score"] == pytest.approx(0.7)
    w, x, y, z = entry["rotation"]
    assert abs(2 * np.arctan2(z, w) - 0.5) < 1e-6 and x == pytest.approx(0) and y == pytest.approx(0)
    np.testing.assert_allclose(entry["velocity"], [3 * c, 3 * s], atol=1e-6)
    json.dumps(data)
