"""Train Li-ViP3D++ on synthetic scenes generated on the fly: ``python -m livip3d.train``.

Every step reads one clip per process: the first ``--clip-length`` key frames (default 3) of a
synthetic scene made from a seed that depends only on the run seed, the step and the rank
(`livip3d.training.seeds`: training seeds never collide with the held-out scenes of
``livip3d.evaluate``). It runs the model with ground-truth
track assignment, and takes an AdamW step on the losses of docs/design.md §12.7 (`livip3d.models.clip_loss`)
after gradient clipping. The learning rate warms up linearly and then follows a cosine
(`livip3d.training.schedule`; the paper: AdamW, 1e-4, cosine annealing). The modality gate's
temperature / floor schedule reads the step (``model.set_training_step``).

Examples::

    python -m livip3d.train --config tiny --steps 300 --out runs/tiny            # CPU, minutes
    python -m livip3d.train --resume runs/tiny/last.pt --steps 600 --schedule-steps 600
    torchrun --nproc_per_node 8 -m livip3d.train --config paper --steps 20000 --out runs/paper
    python -m livip3d.train --dataset nuscenes --dataroot /data/nuscenes --version v1.0-mini --config tiny --out runs/mini

With ``--dataset nuscenes`` every step reads one clip of ``--clip-length`` consecutive key frames
of the nuScenes split (`livip3d.data.nuscenes.NuScenesClips`, the images resized to the config's
synthetic image size, its number of sweeps), in a shuffled order that depends only on the run seed
and the step (an epoch is one pass over the split's clips), loaded by ``--workers`` DataLoader
worker processes.

Checkpoints (rank 0 only): ``OUT/last.pt`` after every save and at the end, ``OUT/step_N.pt``
every ``--save-every`` steps; with model, optimizer, step, configs, arguments and RNG state, so
``--resume`` continues exactly (bitwise on the CPU) where the run stopped. ``OUT/log.jsonl`` has
one line of losses, learning rate, gradient norm, seconds per step and the seconds the loop waited
for the step's clip (``data_seconds``; the first step's includes starting the loader).

Under ``torchrun`` (RANK / WORLD_SIZE set) the processes form a process group (NCCL on CUDA with
``NCCL_NVLS_ENABLE=0`` unless set, gloo on the CPU), the model is wrapped in
DistributedDataParallel, every rank reads its own scenes (the effective batch is the world size),
and at the end the ranks check that their parameters are bitwise the same.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch

from .data.scenes import SceneConfig
from .models import LiViP3D, ModelConfig, build_model, clip_loss
from .training import distributed
from .training.checkpoint import (model_from_checkpoint, read_checkpoint, remove_stale_temporaries, save_checkpoint,
                                  set_rng_state)
from .training.cli_help import HelpFormatter, field_names
from .training.prefetch import first_frames, prefetched
from .training.progress import ProgressBar
from .training.schedule import learning_rate
from .training.seeds import scene_config, train_scene_seed

__all__ = ["build_parser", "parse_overrides", "train", "main", "TrainResult", "DEFAULT_LR"]

#: Default peak learning rate per config: the paper's 1e-4 at paper scale; the tiny model, with
#: minutes of CPU training, takes a larger one.
DEFAULT_LR = {"tiny": 1e-3, "paper": 1e-4}

# Settings a resumed run takes from its checkpoint unless given again on the command line.
_RESUMED = ("config", "backend", "lr", "weight_decay", "warmup_steps", "schedule_steps", "grad_clip", "seed",
            "model_set", "scene_set", "train_scenes", "clip_length", "dataset", "dataroot", "version", "split")
_DEFAULTS = dict(config="tiny", backend="fused", weight_decay=0.01, grad_clip=35.0, seed=0, model_set=(),
                 scene_set=(), train_scenes=0, clip_length=3, dataset="synthetic", version="v1.0-mini")


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m livip3d.train`` (every option documented in --help)."""
    p = argparse.ArgumentParser(prog="python -m livip3d.train", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--config", choices=("tiny", "paper"), default=None,
                   help="model and synthetic-scene config: 'tiny' (CPU, minutes) or 'paper' (the paper's shapes, GPU); "
                        "default tiny, or the checkpoint's with --resume")
    p.add_argument("--backend", choices=("fused", "reference"), default=None,
                   help="ops: livip3d's fused kernels or the pure-torch references (default fused, or the checkpoint's)")
    p.add_argument("--steps", type=int, default=100,
                   help="train until this many steps are done in total (a resumed run counts the earlier ones)")
    p.add_argument("--lr", type=float, default=None,
                   help="peak AdamW learning rate (default per config: "
                        + ", ".join(f"{name} {lr:g}" for name, lr in DEFAULT_LR.items()) + "; or the checkpoint's)")
    p.add_argument("--weight-decay", type=float, default=None, help="AdamW weight decay (default 0.01, or the checkpoint's)")
    p.add_argument("--warmup-steps", type=int, default=None,
                   help="linear warm-up steps from lr/3 (default min(500, schedule-steps // 10))")
    p.add_argument("--schedule-steps", type=int, default=None,
                   help="length of the cosine schedule (default --steps); set it to the final length when a "
                        "run will be continued with --resume, so that the interrupted run follows the same "
                        "learning rates; past it the rate stays at lr * 1e-3")
    p.add_argument("--grad-clip", type=float, default=None,
                   help="max L2 norm of all gradients (default 35, as ViP3D/DETR3D, or the checkpoint's; 0 disables)")
    p.add_argument("--seed", type=int, default=None,
                   help="run seed: weight init and which training scenes are read (default 0, or the checkpoint's)")
    p.add_argument("--out", default=None, help="output folder for checkpoints and log.jsonl "
                                               "(default runs/<config>; with --resume, the checkpoint's folder)")
    p.add_argument("--save-every", type=int, default=100,
                   help="also write OUT/step_N.pt (and OUT/last.pt) every this many steps; 0: only at the end")
    p.add_argument("--resume", default=None, metavar="PATH",
                   help="continue from this checkpoint (model, optimizer, step, RNG state, settings)")
    p.add_argument("--device", default=None,
                   help="cpu, cuda or cuda:N (default cuda when available, else cpu; under torchrun with CUDA "
                        "each process takes cuda:LOCAL_RANK)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--train-scenes", type=int, default=None,
                   help="cycle through this many training scenes (kept in memory) instead of a new scene every "
                        "step (default 0, or the checkpoint's); the scenes are the first N of the run seed's training sequence")
    p.add_argument("--clip-length", type=int, default=None,
                   help="key frames per training clip, the first ones of each scene (default 3, the paper's clip, or the "
                        "checkpoint's); evaluation always reads 3-frame clips")
    p.add_argument("--prefetch", type=int, default=2,
                   help="synthetic scenes generated ahead of the training loop (0: generate inline; where: --prefetch-in)")
    p.add_argument("--prefetch-in", choices=("process", "thread"), default="process",
                   help="where --prefetch generates scenes: one DataLoader worker process, or a thread (which shares "
                        "the GIL with the training loop: a tiny step ran 2.4x slower beside a thread generating scenes non-stop); the scenes, "
                        "and so the training, are the same either way (with --train-scenes: a thread)")
    p.add_argument("--log-every", type=int, default=10,
                   help="steps between progress lines when stderr is not a terminal (on a terminal the bar "
                        "is redrawn every step)")
    p.add_argument("--set", dest="model_set", action="append", default=None, metavar="FIELD=VALUE",
                   help="override a ModelConfig field, e.g. --set num_queries=12 (repeatable; Python literals); fields: "
                        + field_names(ModelConfig))
    p.add_argument("--scene-set", dest="scene_set", action="append", default=None, metavar="FIELD=VALUE",
                   help="override a SceneConfig field of the synthetic scenes, e.g. --scene-set azimuth_steps=100 "
                        "(repeatable); fields: " + field_names(SceneConfig))
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.add_argument("--dataset", choices=("synthetic", "nuscenes"), default=None,
                   help="training data: synthetic scenes made on the fly, or nuScenes read with the nuscenes-devkit "
                        "(default synthetic, or the checkpoint's)")
    p.add_argument("--dataroot", default=None, help="with --dataset nuscenes: the nuScenes folder (samples/, sweeps/, v1.0-*/)")
    p.add_argument("--version", default=None, help="with --dataset nuscenes: the table version (default v1.0-mini)")
    p.add_argument("--split", default=None,
                   help="with --dataset nuscenes: a devkit split (train, mini_train, ... or one of <version>/splits.json); "
                        "default mini_train for v1.0-mini, train for v1.0-trainval, else every scene")
    p.add_argument("--workers", type=int, default=2, help="with --dataset nuscenes: DataLoader worker processes (0: inline)")
    return p


def parse_overrides(items: Sequence[str]) -> dict:
    """``["a=1", "b=(1, 2)"]`` -> ``{"a": 1, "b": (1, 2)}`` (values as Python literals, else strings)."""
    out = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"expected FIELD=VALUE, got {item!r}")
        try:
            out[key.strip()] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key.strip()] = text
    return out


@dataclass
class TrainResult:
    """What `train` returns: the trained (unwrapped) model, the step reached, the per-step log
    records of this process (losses, lr, grad_norm, seconds), and the seconds of every step."""

    model: LiViP3D
    step: int
    history: list = field(default_factory=list)
    step_times: list = field(default_factory=list)
    in_sync: bool = True

    @property
    def mean_step_time(self) -> float:
        """Mean seconds per step of this run, the first step (warm-up) left out when there are more."""
        times = self.step_times[1:] if len(self.step_times) > 1 else self.step_times
        return sum(times) / len(times) if times else float("nan")


def _resolve(args: argparse.Namespace, checkpoint: dict | None) -> dict:
    """The run's settings: the command line, else the checkpoint's, else the defaults."""
    saved = checkpoint["args"] if checkpoint else {}
    settings = {}
    for key in _RESUMED:
        given = getattr(args, key)
        if given is not None:
            settings[key] = list(given) if isinstance(given, (list, tuple)) else given
        elif key in saved:
            settings[key] = saved[key]
        else:
            settings[key] = _DEFAULTS.get(key)
    if settings["lr"] is None:
        settings["lr"] = DEFAULT_LR[settings["config"]]
    if settings["schedule_steps"] is None:
        settings["schedule_steps"] = args.steps
    if settings["warmup_steps"] is None:
        settings["warmup_steps"] = min(500, settings["schedule_steps"] // 10)
    settings["model_set"], settings["scene_set"] = list(settings["model_set"]), list(settings["scene_set"])
    return settings


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """The training's AdamW. On CUDA its fused form: every parameter's update in a few kernels
    (the paper model has 722 parameter tensors; the multi-tensor form launches a few kernels per
    operation and chunk of them, and a training step is bound by the host's launches)."""
    cuda = all(p.is_cuda for p in model.parameters())
    return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, fused=cuda or None)


def _build(settings: dict, device: torch.device) -> tuple[LiViP3D, torch.optim.Optimizer]:
    model = build_model(settings["config"], backend=settings["backend"], **parse_overrides(settings["model_set"]))
    model = model.to(device).train()
    return model, make_optimizer(model, settings["lr"], settings["weight_decay"])


def train(argv: Sequence[str] | None = None) -> TrainResult:
    """Runs ``python -m livip3d.train`` with `argv` (see `build_parser`) and returns a `TrainResult`.

    Raises:
        ValueError: bad arguments; FloatingPointError: a non-finite loss (naming the step and scene seed).
    """
    args = build_parser().parse_args(argv)
    if args.steps < 0 or args.save_every < 0 or (args.train_scenes or 0) < 0:
        raise ValueError("--steps, --save-every and --train-scenes must be >= 0")
    if args.clip_length is not None and args.clip_length < 1:
        raise ValueError("--clip-length must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.workers < 0:
        raise ValueError("--workers must be >= 0")
    checkpoint = read_checkpoint(args.resume) if args.resume else None
    settings = _resolve(args, checkpoint)
    if settings["dataset"] == "nuscenes" and not settings["dataroot"]:
        raise ValueError("--dataset nuscenes needs --dataroot (the nuScenes folder)")
    if settings["dataset"] == "synthetic" and (args.dataroot or args.split):
        raise ValueError("--dataroot and --split are for --dataset nuscenes")
    info = distributed.setup(args.device)
    try:
        return _run(args, settings, checkpoint, info)
    finally:
        distributed.teardown(info)


def _run(args, settings: dict, checkpoint: dict | None, info: distributed.DistInfo) -> TrainResult:
    out = Path(args.out) if args.out else (Path(args.resume).parent if args.resume else Path("runs") / settings["config"])
    scenes = dataclasses.replace(scene_config(settings["config"]), **parse_overrides(settings["scene_set"]))
    if info.is_main:
        remove_stale_temporaries(out)  # the .tmp of a save that was interrupted
    clips = _nuscenes_clips(settings, scenes) if settings["dataset"] == "nuscenes" else None
    torch.manual_seed(settings["seed"])
    if checkpoint is None:
        model, optimizer = _build(settings, info.device)
        start = 0
    else:
        model = model_from_checkpoint(checkpoint, settings["backend"]).to(info.device).train()
        optimizer = make_optimizer(model, settings["lr"], settings["weight_decay"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        start = int(checkpoint["step"])
        set_rng_state(checkpoint["rng"])
    net = model
    if info.distributed:
        # the tracker's query update is unused on frames without tracks: find_unused_parameters
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[info.local_rank] if info.device.type == "cuda" else None, find_unused_parameters=True)
    saved_args = dict(settings, steps=args.steps, save_every=args.save_every)
    pool = settings["train_scenes"]
    if clips is not None:  # the nuScenes clip index of every step (logged as "seed")
        seeds = nuscenes_clip_order(len(clips), settings["seed"], start, args.steps, info.rank, info.world_size)
    else:
        seeds = [train_scene_seed(settings["seed"], (step * info.world_size + info.rank) % pool, 0, 1)
                 if pool else train_scene_seed(settings["seed"], step, info.rank, info.world_size)
                 for step in range(start, args.steps)]
    show = info.is_main and not args.quiet
    bar = ProgressBar(args.steps, start=start, every=args.log_every, enabled=show)
    log = open(out / "log.jsonl", "a") if info.is_main and args.steps > start and _mkdir(out) else None
    result = TrainResult(model=model, step=start)

    def save(step: int) -> None:
        if not info.is_main:
            return
        kwargs = dict(model=model, optimizer=optimizer, step=step, config_name=settings["config"],
                      scene_config=scenes, args=saved_args)
        if args.save_every and step % args.save_every == 0:
            save_checkpoint(out / f"step_{step}.pt", **kwargs)
        save_checkpoint(out / "last.pt", **kwargs)

    batches = None
    try:
        cache: dict = {}

        def make(seed: int):
            if seed in cache:
                return cache[seed]
            frames = first_frames(scenes, settings["clip_length"], seed)
            if pool:
                cache[seed] = frames
            return frames

        # a pool's scenes are made once, then cached: the thread; --prefetch 0: inline
        in_process = args.prefetch > 0 and args.prefetch_in == "process" and not pool
        source = functools.partial(first_frames, scenes, settings["clip_length"]) if in_process else make
        if clips is not None:
            batches = _nuscenes_batches(clips, seeds, args.workers, info.device)
        else:
            batches = prefetched(source, seeds, args.prefetch, process=in_process)
        ready = time.perf_counter()
        for step, seed, frames in zip(range(start, args.steps), seeds, batches):
            began = time.perf_counter()
            waited = began - ready  # the loop waited this long for the clip (data_seconds in the log)
            frames = [f.to(info.device) for f in frames]
            model.set_training_step(step)
            lr = learning_rate(step, settings["lr"], settings["schedule_steps"], settings["warmup_steps"])
            for group in optimizer.param_groups:
                group["lr"] = lr
            losses = clip_loss(net(frames), frames, model.pc_range)
            if not torch.isfinite(losses["total"]):
                raise FloatingPointError(f"non-finite loss at step {step} (scene seed {seed}): "
                                         f"{ {k: float(v) for k, v in losses.items()} }")
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            if settings["grad_clip"]:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), settings["grad_clip"]))
            else:
                grad_norm = float(torch.linalg.vector_norm(torch.stack(
                    [p.grad.norm() for p in model.parameters() if p.grad is not None])))
            optimizer.step()
            if info.device.type == "cuda":
                torch.cuda.synchronize(info.device)
            seconds = time.perf_counter() - began
            values = {k: float(distributed.all_mean(v.detach(), info)) for k, v in losses.items()}
            record = dict(step=step + 1, seed=seed, lr=lr, grad_norm=grad_norm, seconds=seconds, data_seconds=waited,
                          **values)
            result.history.append(record)
            result.step_times.append(seconds)
            result.step = step + 1
            if log:
                log.write(json.dumps(record) + "\n")
                log.flush()
            bar.update(step + 1, loss=values["total"], lr=lr)
            if args.save_every and (step + 1) % args.save_every == 0:
                save(step + 1)
            ready = time.perf_counter()
        bar.close()
        if args.steps > start and not (args.save_every and args.steps % args.save_every == 0):
            save(args.steps)
        result.in_sync = distributed.parameters_in_sync(model, info)
        if not result.in_sync:
            raise RuntimeError("DistributedDataParallel ranks hold different parameters after training")
    finally:
        if batches is not None:
            batches.close()  # stops the prefetch worker
        if log:
            log.close()
    if show and result.step_times:
        where = f"{info.device}" + (f", {info.world_size} processes (DDP)" if info.distributed else "")
        print(f"trained {settings['config']} ({settings['backend']}) steps {start}->{result.step} on {where}: "
              f"mean {result.mean_step_time:.3f} s/step (first step {result.step_times[0]:.3f} s, "
              f"{len(result.step_times)} steps){'; ranks in sync' if info.distributed else ''}; "
              f"last loss {result.history[-1]['total']:.4f}; checkpoint {out / 'last.pt'}", file=sys.stderr)
    return result


def _nuscenes_clips(settings: dict, scenes):
    """The training clips of a nuScenes run (images at the scene config's size, its sweeps and range)."""
    from .data.nuscenes import NuScenesClips, default_split

    split = settings["split"] or default_split(settings["dataroot"], settings["version"], train=True)
    clips = NuScenesClips(settings["dataroot"], settings["version"], split=split, clip_length=settings["clip_length"],
                          num_sweeps=scenes.num_sweeps, image_size=scenes.image_size,
                          point_cloud_range=scenes.point_cloud_range)
    if not len(clips):
        raise ValueError(f"nuScenes split {split!r} of {settings['version']!r} has no scene with "
                         f"{settings['clip_length']} samples (--clip-length)")
    settings["split"] = split
    return clips


def nuscenes_clip_order(count: int, seed: int, start: int, stop: int, rank: int = 0, world_size: int = 1) -> list[int]:
    """The clip index read at every step in [start, stop) by `rank`: step * world_size + rank walks
    epochs of `count` clips, each epoch a permutation drawn from (seed, epoch) (resume-exact)."""
    order, perms = [], {}
    for step in range(start, stop):
        epoch, position = divmod(step * world_size + rank, count)
        if epoch not in perms:
            perms[epoch] = torch.randperm(count, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
        order.append(int(perms[epoch][position]))
    return order


def _nuscenes_batches(clips, order: list[int], workers: int, device: torch.device):
    """The frames of clips[order[i]] in order, loaded by a DataLoader with `workers` processes."""
    from .data.nuscenes import collate_clips

    loader = torch.utils.data.DataLoader(clips, batch_size=1, sampler=order, num_workers=workers,
                                         collate_fn=collate_clips, pin_memory=device.type == "cuda")
    for clip in loader:
        yield clip.frames


def _mkdir(path: Path) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return True


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m livip3d.train``; returns the exit status."""
    try:
        train(argv)
    except (ValueError, FileNotFoundError) as error:
        print(f"livip3d.train: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
