"""The livip3d-bench command line (benchmarks/__main__.py): rows printed as each group finishes
with a progress count, at most 120 columns, a legend line per column, the modes in --help, JSON.
Runs a stand-in benchmark of trivial functions, so it never times a real op."""
import json
import sys
import time
import types
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import __main__ as bench_main  # noqa: E402
from benchmarks import timing  # noqa: E402


def _fake_module(monkeypatch, printed_before: list):
    module = types.ModuleType("fake_bench")

    def run(device, quick):
        rows = [timing.report([dict(info="tiny input: 3 numbers")])[0]]
        for op in ("first op", "second op"):
            bench = timing.OpBench(op, dict(cloud="tiny", points=3), device, quick, bytes_moved=12)
            x = torch.arange(3.0)
            bench.add("reference", lambda: x * 2, None)
            bench.add("fused", lambda: x + x, True)
            bench.skip("a peer library", "not installed")
            rows += bench.finish()
            printed_before.append(op)
        return rows

    module.run = run
    module.groups = lambda device: 2
    run.__module__ = "fake_bench"
    monkeypatch.setitem(sys.modules, "fake_bench", module)
    monkeypatch.setitem(bench_main.BENCHMARKS, "fake", run)
    return module


def test_rows_stream_with_progress_and_fit_120_columns(monkeypatch, capsys, tmp_path):
    done: list = []
    _fake_module(monkeypatch, done)
    path = tmp_path / "out.json"
    assert bench_main.main(["--device", "cpu", "--quick", "--ops", "fake", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 120, max(lines, key=len)
    # The progress count and the heading of each group, in order, before the summary.
    first = next(i for i, line in enumerate(lines) if line.startswith("[1/2") and "first op" in line)
    second = next(i for i, line in enumerate(lines) if line.startswith("[2/2") and "second op" in line)
    total = next(i for i, line in enumerate(lines) if line.startswith("total benchmark time"))
    assert first < second < total
    assert "fused" in lines[first + 2] and "ok" in lines[first + 2].split()
    # A legend line for every column of the table header, and no unexplained headers.
    header = next(line for line in lines if line.strip().startswith("variant") and "median ms" in line)
    legend = [line for line in lines if line.startswith("columns:") or line.startswith(" " * 9)]
    for _, name, _, _, _ in bench_main.COLUMNS:
        assert name in header
        assert any(line[9:].startswith(name) for line in legend), name
    assert "min MB" not in out and "agrees" not in out
    rows = json.loads(path.read_text())["rows"]
    assert {r["variant"] for r in rows if "median_ms" in r} == {"reference", "fused"}
    assert sum("skipped" in r for r in rows) == 2
    assert json.loads(path.read_text())["meta"]["quick"] is True


def test_help_states_what_each_mode_costs(capsys):
    with pytest.raises(SystemExit):
        bench_main.parse_args(["--help"])
    text = capsys.readouterr().out
    assert "--full" in text and "--quick" in text and "min" in text
    assert max(len(line) for line in text.splitlines()) <= 120


def test_default_run_is_the_short_one():
    args = bench_main.parse_args([])
    assert not args.full and not args.quick
    assert bench_main.parse_args(["--full"]).full
    with pytest.raises(SystemExit):
        bench_main.parse_args(["--full", "--quick"])


def test_cpu_default_mode_caps_a_fast_variants_block_per_round():
    # The default CPU mode runs a fast variant for about burst_s per round, not as long as one call
    # of the slowest: with a 0.2 s "reference" and a 2 ms "fused" that is ~30 calls a round against
    # the 40 (max_repeats // repeats) it would get otherwise.
    settings = timing.defaults("cpu", quick=False)
    assert settings["burst_s"] is not None and settings["burst_s"] < 0.2
    stats = timing.measure_interleaved({"slow": lambda: time.sleep(0.2), "fast": lambda: time.sleep(0.002)},
                                       device="cpu")
    rounds = stats["slow"]["repeats"]
    assert rounds == settings["repeats"]
    assert stats["fast"]["repeats"] / rounds <= 1.5 * settings["burst_s"] / 0.002
    assert stats["fast"]["repeats"] / rounds < settings["max_repeats"] // settings["repeats"]
