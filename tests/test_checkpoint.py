"""Checkpoint files: weights_only loading (no code from a file), the payload checksum, one-line
errors for empty / truncated / corrupted / foreign files, durable saving, stale temporaries, and
the RNG state round trip a bitwise resume relies on."""
import io
import os
import pickle
import random
import struct
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from livip3d.models import build_model
from livip3d.training import checkpoint as ckpt
from livip3d.training.checkpoint import (CheckpointError, load_model, read_checkpoint, remove_stale_temporaries,
                                         rng_state, save_checkpoint, set_rng_state)
from livip3d.training.seeds import scene_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(0)
    model = build_model("tiny", backend="reference", num_queries=6)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    save_checkpoint(path, model=model, optimizer=optimizer, step=3, config_name="tiny",
                    scene_config=scene_config("tiny"), args=dict(config="tiny", lr=1e-3, model_set=["num_queries=6"]))
    return path, model


def _header(data: bytes):
    return ckpt._HEADER.unpack_from(data)


def _one_line(error) -> str:
    text = str(error.value)
    assert "\n" not in text, text
    return text


def test_round_trip_is_exact_and_weights_only(saved, monkeypatch):
    path, model = saved
    data = path.read_bytes()
    magic, version, length, digest = _header(data)
    assert magic == b"LVP3DCKP" and version == ckpt.CHECKPOINT_VERSION == 2
    assert length == len(data) - ckpt._HEADER.size and digest == hashlib.sha256(data[ckpt._HEADER.size:]).digest()
    calls = []
    real = torch.load

    def spy(*args, **kwargs):
        calls.append(kwargs.get("weights_only"))
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    loaded, payload = load_model(path)
    assert calls == [True]
    assert payload["step"] == 3 and payload["config"]["name"] == "tiny"
    for key, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    assert not path.with_name(path.name + ".tmp").exists()


def test_rng_state_round_trips_bitwise():
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    np.random.standard_normal()  # leaves a cached gaussian in numpy's state
    random.gauss(0, 1)  # and one in Python's
    state = rng_state()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    restored = torch.load(buffer, weights_only=True)  # plain types and tensors only
    expect = (torch.rand(4), np.random.standard_normal(3), np.random.randint(0, 1 << 30, 3), random.random(),
              random.gauss(0, 1))
    set_rng_state(restored)
    again = (torch.rand(4), np.random.standard_normal(3), np.random.randint(0, 1 << 30, 3), random.random(),
             random.gauss(0, 1))
    assert torch.equal(expect[0], again[0]) and np.array_equal(expect[1], again[1])
    assert np.array_equal(expect[2], again[2]) and expect[3:] == again[3:]


def _craft_body(marker: Path) -> bytes:
    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    buffer = io.BytesIO()
    torch.save({"version": 2, "model": {}, "config": {}, "evil": Evil()}, buffer)
    return buffer.getvalue()


def _with_header(body: bytes) -> bytes:
    return ckpt._HEADER.pack(b"LVP3DCKP", 2, len(body), hashlib.sha256(body).digest()) + body


def test_crafted_pickle_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    body = _craft_body(marker)
    raw_zip, raw_pickle, framed = tmp_path / "zip.pt", tmp_path / "pickle.pt", tmp_path / "framed.pt"
    raw_zip.write_bytes(body)
    raw_pickle.write_bytes(pickle.dumps({"model": {}, "config": {}, "x": _craft_body.__globals__["os"].system}))
    with open(tmp_path / "reduce.pkl", "wb") as handle:
        class Evil:
            def __reduce__(self):
                return (os.system, (f"touch {marker}",))
        pickle.dump({"model": Evil()}, handle)
    framed.write_bytes(_with_header(body))  # a valid checksum: the checksum is no defence, weights_only is
    for path in (raw_zip, raw_pickle, tmp_path / "reduce.pkl"):
        with pytest.raises(CheckpointError, match="no livip3d checksum header") as error:
            read_checkpoint(path)
        assert str(path) in _one_line(error)
    with pytest.raises(CheckpointError, match="objects other than tensors and plain Python values") as error:
        read_checkpoint(framed)
    assert "could run code" in _one_line(error) and str(framed) in str(error.value)
    assert not marker.exists()
    # and through the CLIs: exit status 2, one line on stderr, no traceback, nothing run
    for module, args in (("livip3d.evaluate", ["--checkpoint", str(framed)]),
                         ("livip3d.train", ["--resume", str(framed), "--steps", "1"]),
                         ("livip3d.visualize", ["--checkpoint", str(framed), "--out", str(tmp_path / "v.png")])):
        run = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=300)
        assert run.returncode == 2, (module, run.stderr)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and "refusing to load" in lines[0] and "Traceback" not in run.stderr, run.stderr
    assert not marker.exists()


def test_flipped_bytes_are_detected(saved, tmp_path):
    path, _ = saved
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    body = len(data) - ckpt._HEADER.size
    for trial, start in enumerate((ckpt._HEADER.size, ckpt._HEADER.size + body // 2, len(data) - 4096)):
        bad = bytearray(data)
        for i in range(start, start + 4096):  # 4096 flipped bytes
            bad[i] ^= 0xFF
        target = tmp_path / f"flip{trial}.pt"
        target.write_bytes(bad)
        with pytest.raises(CheckpointError, match="corrupted") as error:
            load_model(target)
        assert str(target) in _one_line(error)
    for trial in range(3):  # 4096 bytes flipped at random places, and a single flipped bit
        bad = bytearray(data)
        for i in rng.choice(np.arange(ckpt._HEADER.size, len(data)), 4096, replace=False):
            bad[i] ^= int(rng.integers(1, 256))
        target = tmp_path / f"scatter{trial}.pt"
        target.write_bytes(bad)
        with pytest.raises(CheckpointError, match="corrupted"):
            read_checkpoint(target)
    bad = bytearray(data)
    bad[len(data) // 2] ^= 1
    (tmp_path / "bit.pt").write_bytes(bad)
    with pytest.raises(CheckpointError, match="corrupted"):
        read_checkpoint(tmp_path / "bit.pt")
    bad = bytearray(data)
    bad[20] ^= 0xFF  # the checksum itself
    (tmp_path / "digest.pt").write_bytes(bad)
    with pytest.raises(CheckpointError, match="corrupted|truncated|trailing"):
        read_checkpoint(tmp_path / "digest.pt")


@pytest.mark.parametrize("case", ["empty", "header_only", "short_header", "truncated", "trailing", "garbage",
                                  "version", "directory"])
def test_empty_truncated_garbage_give_one_line(saved, tmp_path, case):
    path, _ = saved
    data = path.read_bytes()
    target = tmp_path / f"{case}.pt"
    expect = {"empty": "is empty", "header_only": "truncated", "short_header": "truncated",
              "truncated": "truncated", "trailing": "trailing bytes", "garbage": "not a livip3d checkpoint",
              "version": "format version 7", "directory": "no checkpoint at"}[case]
    if case == "directory":
        target.mkdir()
    else:
        content = {"empty": b"", "header_only": data[:ckpt._HEADER.size], "short_header": data[:20],
                   "truncated": data[:len(data) // 2], "trailing": data + b"x", "garbage": os.urandom(5000),
                   "version": data[:8] + struct.pack("<I", 7) + data[12:]}[case]
        target.write_bytes(content)
    kind = FileNotFoundError if case == "directory" else CheckpointError
    with pytest.raises(kind, match=expect) as error:
        load_model(target)
    assert str(target) in _one_line(error)
    assert issubclass(CheckpointError, ValueError)  # what the CLIs report as one line


def test_cli_reports_a_truncated_file_in_one_line(saved, tmp_path, capsys):
    from livip3d import evaluate as evaluate_cli
    from livip3d import train as train_cli
    from livip3d import visualize as visualize_cli
    path, _ = saved
    target = tmp_path / "cut.pt"
    target.write_bytes(path.read_bytes()[:1000])
    capsys.readouterr()
    assert evaluate_cli.main(["--checkpoint", str(target)]) == 2
    assert train_cli.main(["--resume", str(target), "--steps", "5"]) == 2
    assert visualize_cli.main(["--checkpoint", str(target), "--out", str(tmp_path / "v.png")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(str(target) in line and "truncated" in line for line in lines), lines


def test_foreign_payload_is_refused(tmp_path):
    for name, payload in (("list", [1, 2]), ("nomodel", {"config": {}}), ("old", {"version": 1, "model": {},
                                                                                     "config": {}})):
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        target = tmp_path / f"{name}.pt"
        target.write_bytes(_with_header(buffer.getvalue()))
        with pytest.raises(CheckpointError, match="not a livip3d.train checkpoint|payload version"):
            read_checkpoint(target)
    target = tmp_path / "badzip.pt"
    target.write_bytes(_with_header(b"PK\x03\x04" + b"\0" * 100))
    with pytest.raises(CheckpointError, match="unreadable checkpoint payload") as error:
        read_checkpoint(target)
    _one_line(error)


def test_save_fsyncs_file_and_folder_then_replaces(saved, tmp_path, monkeypatch):
    _, model = saved
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.path.isdir(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else None))
        return real_fsync(fd)

    def replace(a, b):
        events.append(("replace", Path(a).name, Path(b).name))
        return real_replace(a, b)

    monkeypatch.setattr(ckpt.os, "fsync", fsync)
    monkeypatch.setattr(ckpt.os, "replace", replace)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    save_checkpoint(tmp_path / "a.pt", model=model, optimizer=optimizer, step=1, config_name="tiny",
                    scene_config=scene_config("tiny"), args={})
    assert events == [("fsync", False), ("replace", "a.pt.tmp", "a.pt"), ("fsync", True)], events
    assert read_checkpoint(tmp_path / "a.pt")["step"] == 1


def test_interrupted_save_keeps_old_checkpoint_and_tmp_is_removed_on_next_start(saved, tmp_path, monkeypatch):
    path, model = saved
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.pt").write_bytes(path.read_bytes())
    monkeypatch.setattr(ckpt.os, "replace", lambda a, b: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(out / "last.pt", model=model, optimizer=torch.optim.AdamW(model.parameters()), step=9,
                        config_name="tiny", scene_config=scene_config("tiny"), args={})
    monkeypatch.undo()
    assert (out / "last.pt.tmp").is_file() and read_checkpoint(out / "last.pt")["step"] == 3
    (out / "notes.tmp").write_text("not ours")
    assert remove_stale_temporaries(out) == [out / "last.pt.tmp"]
    assert not (out / "last.pt.tmp").exists() and (out / "notes.tmp").exists()
    assert remove_stale_temporaries(tmp_path / "missing") == []


def test_train_removes_stale_tmp_on_start(tmp_path):
    from livip3d import train as train_cli
    out = tmp_path / "run"
    out.mkdir()
    (out / "step_2.pt.tmp").write_bytes(b"half a checkpoint")
    train_cli.train(["--config", "tiny", "--device", "cpu", "--threads", "1", "--set", "num_queries=6",
                     "--steps", "0", "--out", str(out), "--quiet"])
    assert not (out / "step_2.pt.tmp").exists()
