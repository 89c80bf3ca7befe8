"""The model latency benchmark (benchmarks/bench_model.py) runs on CPU in its small configuration,
and `--ops model` is a known op group. Never checks a timing."""
import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import __main__ as bench_main  # noqa: E402
from benchmarks import bench_model  # noqa: E402


def test_ops_model_is_accepted():
    assert bench_main.BENCHMARKS["model"] is bench_model.run
    assert bench_main.parse_args(["--ops", "model", "--quick"]).ops == ["model"]
    with pytest.raises(SystemExit):
        bench_main.parse_args(["--ops", "modle"])


def test_ops_model_quick_runs_on_cpu(monkeypatch, capsys, tmp_path):
    """One `--ops model --quick` run on CPU (the tiny model), checked through its printed table and JSON rows."""
    monkeypatch.setitem(bench_model.STAGE_REPEATS, ("cpu", True), 1)
    torch.manual_seed(0)
    path = tmp_path / "model.json"
    assert bench_main.main(["--device", "cpu", "--ops", "model", "--quick", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "model frame" in out and "QGDF" in out
    rows = json.loads(path.read_text())["rows"]
    timed = [r for r in rows if "median_ms" in r]
    frame = {r["variant"]: r for r in timed if r["op"].startswith("model frame")}
    assert set(frame) == {"reference", "fused, fp32"}
    assert frame["fused, fp32"]["agrees"] is True and frame["fused, fp32"]["speedup"] > 0
    assert any(r["op"].startswith("QGDF") and r["variant"] == "fused, fp32" and r["agrees"] for r in timed)
    stages = {r["stage"] for r in timed if r["op"].startswith("model stage")}
    assert stages >= set(bench_model.STAGES)
    assert any("tiny" in r.get("info", "") and "CPU" in r.get("info", "") for r in rows)
    assert any("bf16" in r.get("variant", "") and "skipped" in r for r in rows)  # CUDA only


def test_model_is_not_in_the_default_run():
    assert "model" not in bench_main.parse_args([]).ops
