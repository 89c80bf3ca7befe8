"""The three CLIs on the nuScenes fixture: a tiny model trains a few steps, is evaluated (both tables,
--json, the submission file) and drawn; bad input gives its message and writes nothing."""
import io
import json

import pytest

pytest.importorskip("nuscenes")

from livip3d import evaluate as evaluate_cli  # noqa: E402
from livip3d import train as train_cli  # noqa: E402
from livip3d import visualize as visualize_cli  # noqa: E402
from livip3d.data import nuscenes_fixture  # noqa: E402
from livip3d.data.scenes import tiny_config  # noqa: E402

FAST = ["--config", "tiny", "--device", "cpu", "--threads", "1", "--set", "num_queries=6",
        "--scene-set", "azimuth_steps=48", "--scene-set", "num_sweeps=2", "--scene-set", "image_size=(48, 80)"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    info = nuscenes_fixture.write(root, scenes=2, config=tiny_config(num_frames=4, azimuth_steps=40, num_sweeps=2,
                                                                      image_size=(48, 80)))
    out = tmp_path_factory.mktemp("run")
    data = ["--dataset", "nuscenes", "--dataroot", str(root), "--version", info.version]
    result = train_cli.train(data + FAST + ["--steps", "2", "--out", str(out), "--quiet", "--workers", "1"])
    return info, data, out, result


def test_train_reads_the_training_split(run):
    info, _, out, result = run
    assert result.step == 2 and (out / "last.pt").is_file()
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(r["total"] > 0 and r["data_seconds"] >= 0 for r in records)
    saved = train_cli.read_checkpoint(str(out / "last.pt"))["args"]
    assert saved["dataset"] == "nuscenes" and saved["split"] == "livip3d_train"
    assert train_cli.nuscenes_clip_order(3, 0, 0, 6) == train_cli.nuscenes_clip_order(3, 0, 0, 3) + \
        train_cli.nuscenes_clip_order(3, 0, 3, 6)  # resume-exact order
    assert sorted(train_cli.nuscenes_clip_order(3, 0, 0, 3)) == [0, 1, 2]  # an epoch is a permutation


def test_evaluate_prints_and_writes_both_tables(run, tmp_path):
    info, data, out, _ = run
    stream = io.StringIO()
    metrics = evaluate_cli.evaluate(data + ["--checkpoint", str(out / "last.pt"), "--threads", "1", "--workers", "0",
                                            "--set", "birth_score=0.0", "--json", str(tmp_path / "eval.json"),
                                            "--submission", str(tmp_path / "sub.json")], stream=stream)
    text = stream.getvalue()
    assert "EPA" in text and "DetectionEval" in text and "NDS" in text and "official 10 classes" in text
    assert "EPA are empty" in text  # 4-sample scenes have no 6 s future: said, not silent
    assert metrics["split"] == "livip3d_val" and metrics["num_frames"] == 4
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert "EPA" in saved and "mean_ap" in saved["nuscenes_detection"]["official"]
    assert "mAP" in saved["nuscenes_detection"]["livip3d"]
    submission = json.loads((tmp_path / "sub.json").read_text())
    assert set(submission["results"]) == set(info.sample_tokens[-1])
    # the devkit table skipped, with the reason: part of a split; no detection at all
    part = io.StringIO()
    evaluate_cli.evaluate(data + ["--checkpoint", str(out / "last.pt"), "--threads", "1", "--workers", "0",
                                  "--split", "livip3d_all", "--scenes", "1"], stream=part)
    assert "Not computed: --scenes" in part.getvalue()
    none = io.StringIO()
    skipped = evaluate_cli.evaluate(data + ["--checkpoint", str(out / "last.pt"), "--threads", "1", "--workers", "0",
                                            "--set", "birth_score=1.5"], stream=none)
    assert "Not computed: the model gave no detection" in none.getvalue() and skipped["counts"]["num_pred"] == 0


def test_visualize_draws_a_nuscenes_frame(run, tmp_path):
    info, data, out, _ = run
    result = visualize_cli.visualize(data + ["--checkpoint", str(out / "last.pt"), "--out", str(tmp_path / "f.png"),
                                             "--size", "128", "--scene", info.scene_names[-1]])
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG" and result["num_truth"] > 0
    with pytest.raises(ValueError, match="not in split"):
        visualize_cli.visualize(data + ["--untrained", "--out", str(tmp_path / "g.png"), "--scene", "scene-0001"])
    assert not (tmp_path / "g.png").exists()


def test_bad_input_writes_nothing(run, tmp_path, capsys):
    info, data, out, _ = run
    existing = tmp_path / "eval.json"
    existing.write_text("keep")
    bad_root = ["--dataset", "nuscenes", "--dataroot", str(tmp_path / "nope"), "--checkpoint", str(out / "last.pt"),
                "--json", str(existing)]
    assert evaluate_cli.main(bad_root) == 2
    assert "is not a folder" in capsys.readouterr().err and existing.read_text() == "keep"
    bad_version = data[:4] + ["--version", "v1.0-mini", "--checkpoint", str(out / "last.pt"), "--json", str(existing)]
    assert evaluate_cli.main(bad_version) == 2
    assert "v1.0-mini" in capsys.readouterr().err and existing.read_text() == "keep"
    assert evaluate_cli.main(["--dataset", "nuscenes", "--untrained"]) == 2
    assert "needs --dataroot" in capsys.readouterr().err
    assert evaluate_cli.main(["--untrained", "--split", "val"]) == 2  # synthetic: heldout | train
    assert "heldout or train" in capsys.readouterr().err
    fresh = tmp_path / "fresh"
    assert train_cli.main(data[:2] + ["--dataroot", str(tmp_path / "nope"), "--out", str(fresh)] + FAST) == 2
    assert "is not a folder" in capsys.readouterr().err and not fresh.exists()
