"""`python -m livip3d.train`: options, checkpoints, exact resume, the schedule, the progress bar,
and DDP with 2 CPU processes on gloo (tiny model, tiny scenes, a few steps)."""
import io
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from livip3d import train as train_cli
from livip3d.training.checkpoint import read_checkpoint
from livip3d.training.prefetch import prefetched
from livip3d.training.progress import ProgressBar, format_duration
from livip3d.training.schedule import learning_rate
from livip3d.training.seeds import EVAL_SEED_BASE, eval_scene_seed, train_scene_seed

# Small enough for seconds per step on 2 CPU cores.
FAST = ["--config", "tiny", "--device", "cpu", "--threads", "1", "--set", "num_queries=6",
        "--scene-set", "azimuth_steps=48", "--scene-set", "num_sweeps=2", "--scene-set", "image_size=(48, 80)",
        "--quiet"]


def _state(path):
    return read_checkpoint(path)


def _assert_bitwise(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for key in a:
        assert torch.equal(a[key], b[key]), f"{what}: {key} differs"


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--config", "--backend", "--steps", "--lr", "--seed", "--out", "--save-every", "--resume",
                   "--device", "--schedule-steps", "--warmup-steps", "--grad-clip", "--weight-decay",
                   "--train-scenes", "--clip-length", "--prefetch", "--prefetch-in", "--set", "--scene-set"):
        assert option in text, option
    for action in train_cli.build_parser()._actions:
        assert action.help, action.option_strings


def test_seeds_and_schedule():
    seeds = {train_scene_seed(s, step, r, 2) for s in (0, 7) for step in range(50) for r in range(2)}
    assert len(seeds) == 200 and max(seeds) < EVAL_SEED_BASE <= eval_scene_seed(0)
    # two ranks read the scenes one process would read at twice the steps
    assert [train_scene_seed(3, 1, r, 2) for r in range(2)] == [train_scene_seed(3, s) for s in (2, 3)]
    lrs = [learning_rate(s, 1.0, 100, 10) for s in range(120)]
    assert lrs[0] == pytest.approx(1 / 3) and lrs[10] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:])) and lrs[119] == pytest.approx(1e-3)
    assert format_duration(3725) == "1:02:05" and format_duration(65) == "1:05"
    stream = io.StringIO()
    bar = ProgressBar(4, stream=stream, every=2)
    for step in range(1, 5):
        bar.update(step, loss=1.5)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[-1].startswith("step 4/4") and "it/s" in lines[-1] and "ETA" in lines[-1]


def test_checkpoints_and_bitwise_resume(tmp_path, capsys):
    straight = train_cli.train(FAST + ["--steps", "4", "--save-every", "2", "--out", str(tmp_path / "a"),
                                       "--lr", "2e-3"])
    assert straight.step == 4 and len(straight.history) == 4
    for name in ("last.pt", "step_2.pt", "step_4.pt", "log.jsonl"):
        assert (tmp_path / "a" / name).is_file(), name
    assert len((tmp_path / "a" / "log.jsonl").read_text().splitlines()) == 4
    first = train_cli.train(FAST + ["--steps", "2", "--schedule-steps", "4", "--out", str(tmp_path / "b"),
                                    "--lr", "2e-3"])
    assert first.step == 2
    ckpt = _state(tmp_path / "b" / "last.pt")
    assert ckpt["step"] == 2 and ckpt["config"]["name"] == "tiny" and {"torch", "numpy", "python"} <= ckpt["rng"].keys()
    assert ckpt["model"]["gate_schedule.step"] == 1  # the schedule read the last step done
    resumed = train_cli.train(["--resume", str(tmp_path / "b" / "last.pt"), "--steps", "4", "--quiet",
                               "--threads", "1", "--device", "cpu"])
    assert resumed.step == 4 and [h["seed"] for h in resumed.history] == [h["seed"] for h in straight.history[2:]]
    assert [h["lr"] for h in resumed.history] == [h["lr"] for h in straight.history[2:]]
    a, b = _state(tmp_path / "a" / "last.pt"), _state(tmp_path / "b" / "last.pt")
    _assert_bitwise(a["model"], b["model"], "model after 2 + 2 steps vs 4")
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        _assert_bitwise(sa, sb, "optimizer state")
    assert [h["total"] for h in resumed.history] == [h["total"] for h in straight.history[2:]]
    assert b["step"] == 4 and resumed.mean_step_time > 0


def test_progress_and_summary_on_stderr(tmp_path, capsys):
    args = [a for a in FAST if a != "--quiet"]
    assert train_cli.main(args + ["--steps", "1", "--out", str(tmp_path), "--log-every", "1",
                                  "--train-scenes", "1", "--backend", "reference"]) == 0
    err = capsys.readouterr().err
    assert "step 1/1" in err and "loss" in err and "it/s" in err and "ETA" in err
    assert "s/step" in err and "reference" in err
    assert train_cli.main(["--steps", "1", "--resume", str(tmp_path / "missing.pt")]) == 2


def test_clip_length_is_saved_and_resumed(tmp_path, monkeypatch):
    lengths = []
    real = train_cli.first_frames

    def spy(scenes, length, seed):
        lengths.append(length)
        return real(scenes, length, seed)

    monkeypatch.setattr(train_cli, "first_frames", spy)
    first = train_cli.train(FAST + ["--steps", "1", "--clip-length", "2", "--out", str(tmp_path), "--prefetch", "0"])
    assert first.step == 1 and lengths == [2]
    assert _state(tmp_path / "last.pt")["args"]["clip_length"] == 2
    train_cli.train(["--resume", str(tmp_path / "last.pt"), "--steps", "2", "--quiet", "--threads", "1",
                     "--device", "cpu", "--prefetch", "0"])
    assert lengths == [2, 2]  # the resumed run keeps the checkpoint's clip length
    train_cli.train(FAST + ["--steps", "1", "--out", str(tmp_path / "default"), "--prefetch", "0"])
    assert lengths == [2, 2, 3]  # the 3-frame clip of docs/design.md §12 by default
    with pytest.raises(ValueError, match="clip-length"):
        train_cli.train(FAST + ["--steps", "1", "--clip-length", "0", "--out", str(tmp_path / "bad")])


def _square(key: int) -> int:
    if key == 3:
        raise KeyError("no scene 3")
    return key * key


@pytest.mark.parametrize("process", [False, True])
def test_prefetch_keeps_order_and_hands_errors_on(process):
    assert list(prefetched(_square, [0, 1, 2], 2, process=process)) == [0, 1, 4]
    items = prefetched(_square, range(6), 2, process=process)
    assert [next(items), next(items), next(items)] == [0, 1, 4]
    with pytest.raises(KeyError, match="no scene 3"):
        next(items)
    early = prefetched(_square, [5, 6, 7, 8], 2, process=process)
    assert next(early) == 25
    early.close()  # stops the worker


def test_process_and_thread_prefetch_train_the_same(tmp_path):
    runs = [train_cli.train(FAST + ["--steps", "2", "--save-every", "0", "--out", str(tmp_path / where),
                                    "--prefetch-in", where]) for where in ("process", "thread")]
    assert [h["total"] for h in runs[0].history] == [h["total"] for h in runs[1].history]
    assert [h["seed"] for h in runs[0].history] == [h["seed"] for h in runs[1].history]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                      LOCAL_RANK=str(rank))
    result = train_cli.train(FAST + ["--steps", "3", "--out", os.path.join(out, "run"), "--save-every", "0"])
    torch.save(dict(params={k: v.detach().clone() for k, v in result.model.named_parameters()},
                    seeds=[h["seed"] for h in result.history], in_sync=result.in_sync),
               os.path.join(out, f"rank{rank}.pt"))


@pytest.mark.skipif(not (dist.is_available() and dist.is_gloo_available()), reason="torch.distributed gloo unavailable")
def test_ddp_two_cpu_processes_stay_in_sync(tmp_path):
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    # the workers' own torch.save files (not checkpoints of livip3d.train)
    r0, r1 = (torch.load(tmp_path / f"rank{rank}.pt", weights_only=True) for rank in (0, 1))
    assert r0["in_sync"] and r1["in_sync"]
    assert not set(r0["seeds"]) & set(r1["seeds"])  # the ranks read different scenes
    _assert_bitwise(r0["params"], r1["params"], "rank 0 vs rank 1 parameters")
    # only rank 0 writes; the checkpoint holds the synchronized weights
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["last.pt", "log.jsonl"]
    saved = _state(tmp_path / "run" / "last.pt")["model"]
    _assert_bitwise({k: saved[k] for k in r0["params"]}, r0["params"], "checkpoint")
