"""`python -m livip3d.evaluate`: the paper's table for a 1-step checkpoint and the untrained model."""
import io
import json

import pytest

from livip3d import evaluate as evaluate_cli
from livip3d import train as train_cli
from livip3d.data.scenes import CLASS_NAMES

FAST_SCENES = ["--scene-set", "azimuth_steps=48", "--scene-set", "num_sweeps=2", "--scene-set", "image_size=(48, 80)"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train_cli.train(["--config", "tiny", "--device", "cpu", "--threads", "1", "--set", "num_queries=6", "--steps", "1",
                     "--out", str(out), "--quiet"] + FAST_SCENES)
    return out / "last.pt"


def test_table_for_one_step_checkpoint(checkpoint, tmp_path):
    stream = io.StringIO()
    metrics = evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--scenes", "1", "--threads", "1",
                                     "--json", str(tmp_path / "m.json")], stream=stream)
    text = stream.getvalue()
    for _, label, _ in evaluate_cli.TABLE_ROWS:  # every column of the paper's table
        assert label in text, label
    assert "paper Li-ViP3D++" in text and "step 1" in text and "ms/frame" in text
    for name in CLASS_NAMES:  # a line per class
        assert any(line.startswith(name) for line in text.splitlines()), name
    assert metrics["num_frames"] == 3 and metrics["step"] == 1
    assert all(seed >= 1_000_000_000 for seed in metrics["scene_seeds"])  # held-out scenes
    fit = evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--scenes", "1", "--split", "train", "--threads", "1"],
                                stream=io.StringIO())
    assert fit["scene_seeds"] == [0] and fit["split"] == "train"  # the run's first training scene
    # the tracking thresholds of a checkpoint may be changed at inference, nothing else
    every = evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--scenes", "1", "--threads", "1",
                                   "--set", "birth_score=0.0"], stream=io.StringIO())
    assert every["counts"]["num_pred"] > 0
    # ... including the birth NMS (the tiny config's 3 m): turning it off never gives fewer tracks
    no_nms = evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--scenes", "1", "--threads", "1",
                                    "--set", "birth_score=0.0", "--set", "birth_nms_radius=0.0"], stream=io.StringIO())
    assert no_nms["counts"]["num_pred"] >= every["counts"]["num_pred"]
    assert evaluate_cli.main(["--checkpoint", str(checkpoint), "--set", "embed_dims=8"]) == 2
    # a fixed track capacity at inference: the same tracks while the slots suffice
    slots = evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--scenes", "1", "--threads", "1",
                                   "--set", "birth_score=0.0", "--set", "track_capacity=64"], stream=io.StringIO())
    for key in ("mAP", "EPA", "minADE", "recall", "precision"):
        assert slots[key] == pytest.approx(every[key], rel=1e-5, abs=1e-6, nan_ok=True), key
    for key, value in every["counts"].items():  # the integer counts equal, the sums to float32 rounding
        assert slots["counts"][key] == pytest.approx(value, rel=1e-5), key
    with pytest.raises(ValueError, match="--cuda-graphs needs a CUDA"):
        evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--cuda-graphs", "--device", "cpu"])
    with pytest.raises(ValueError, match="track_capacity"):
        evaluate_cli.evaluate(["--checkpoint", str(checkpoint), "--set", "track_capacity=-1", "--scenes", "1"])
    saved = json.loads((tmp_path / "m.json").read_text())
    for key in ("minADE", "minFDE", "MR", "EPA", "precision", "recall", "fp_ratio", "mAP", "per_class"):
        assert key in saved, key


def test_untrained_baseline_and_errors(capsys):
    stream = io.StringIO()
    metrics = evaluate_cli.evaluate(["--untrained", "--config", "tiny", "--set", "num_queries=6", "--scenes", "1",
                                     "--all-queries", "--threads", "1"] + FAST_SCENES, stream=stream)
    assert "untrained" in stream.getvalue() and metrics["counts"]["num_pred"] > 0
    assert metrics["scene_seeds"] == [1_000_000_000]
    blind = evaluate_cli.evaluate(["--untrained", "--config", "tiny", "--set", "num_queries=6", "--scenes", "1",
                                   "--all-queries", "--threads", "1", "--drop", "lidar", "--drop", "camera"]
                                  + FAST_SCENES, stream=stream)
    assert blind["dropped_sensors"] == ["camera", "lidar"] and "WITHOUT camera and lidar" in stream.getvalue()
    assert evaluate_cli.main(["--checkpoint", "no/such.pt"]) == 2
    with pytest.raises(SystemExit):
        evaluate_cli.main(["--help"])
    assert "--checkpoint" in capsys.readouterr().out
    for action in evaluate_cli.build_parser()._actions:
        assert action.help, action.option_strings
