"""Evaluate a Li-ViP3D++ checkpoint on held-out synthetic scenes: ``python -m livip3d.evaluate``.

The model runs in inference mode (tracks born and killed by the score thresholds, not the ground
truth) on ``--scenes`` held-out scenes (`livip3d.training.seeds.eval_scene_seed`: never a
training scene), one 3-frame clip per scene, tracking state carried across the clip's frames.
Every frame is a sample of `livip3d.metrics.end_to_end_metrics` (docs/design.md §12.8: 2 m thresholds, K = 6,
12 steps, agents within 50 m). The table has the layout of the paper's main table (docs/design.md §14):
minADE, minFDE, MR, EPA, FP ratio, Recall, Precision, mAP, beside the paper's Li-ViP3D++ figures
on nuScenes val (a different data set: a reference for the layout and scale, not a target), then
one line per class, the mean LiDAR weight of the modality gate and the inference time per frame.

Examples::

    python -m livip3d.evaluate --checkpoint runs/tiny/last.pt --scenes 20
    python -m livip3d.evaluate --untrained --config tiny --scenes 20      # the untrained baseline
    python -m livip3d.evaluate --checkpoint runs/tiny/last.pt --json runs/tiny/eval.json
    python -m livip3d.evaluate --checkpoint runs/tiny/last.pt --split train --scenes 5  # fit check
    python -m livip3d.evaluate --checkpoint runs/tiny/last.pt --drop lidar --drop camera  # blind

``--split train`` reads the first scenes of the checkpoint's training sequence instead (how well
the model fits what it was trained on; with ``--train-scenes N`` those are the N scenes it cycled).

nuScenes (``--dataset nuscenes``, read with the nuscenes-devkit)::

    python -m livip3d.evaluate --dataset nuscenes --dataroot /data/nuscenes --version v1.0-mini \
        --checkpoint runs/mini/last.pt --json runs/mini/eval.json

evaluates every sample of the split (``--split``, default mini_val for v1.0-mini, val for
v1.0-trainval) in consecutive 3-frame clips (a shorter last clip where a scene's length is not a
multiple of 3), and prints two tables: the end-to-end table above, and the devkit's own
``DetectionEval`` (mAP, NDS, TP errors) of the tracks exported as the official detection-submission
JSON (``--submission PATH`` keeps the file), over livip3d's classes and over the devkit's 10.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from typing import Sequence

import numpy as np
import torch

from .data.scenes import CLASS_NAMES, Frame, SceneConfig, clip, make_scene
from .metrics import end_to_end_metrics
from .models import LiViP3D, ModelConfig, build_model, detections, mean_lidar_weight
from .training.checkpoint import load_model
from .training.cli_help import HelpFormatter, field_names
from .training.seeds import eval_scene_seed, scene_config, train_scene_seed

__all__ = ["PAPER_RESULTS", "TABLE_ROWS", "build_parser", "ground_truth", "run_scenes", "format_table", "evaluate",
           "main", "to_json", "format_devkit_table"]

#: (metric key, label in the table, unit) in the paper's row order (Table "performance comparison").
TABLE_ROWS = (("minADE", "minADE_k (m)", "m"), ("minFDE", "minFDE_k (m)", "m"), ("MR", "MR", ""),
              ("EPA", "EPA", ""), ("fp_ratio", "FP ratio", ""), ("recall", "Recall", ""),
              ("precision", "Precision", ""), ("mAP", "mAP", ""))
#: Li-ViP3D++ on nuScenes val, as the paper reports it (docs/design.md §14).
#: ModelConfig fields `--set` may change on a trained checkpoint: the track life cycle at inference.
TRACKER_FIELDS = ("birth_score", "death_score", "max_misses", "birth_nms_radius", "birth_nms_class_aware")
INFERENCE_FIELDS = (*TRACKER_FIELDS, "track_capacity")
PAPER_RESULTS = dict(minADE=1.11, minFDE=1.80, MR=0.209, EPA=0.505, fp_ratio=0.069, recall=0.571, precision=0.931,
                     mAP=0.616)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m livip3d.evaluate`` (every option documented in --help)."""
    p = argparse.ArgumentParser(prog="python -m livip3d.evaluate", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", metavar="PATH", help="a checkpoint of livip3d.train (e.g. runs/tiny/last.pt)")
    source.add_argument("--untrained", action="store_true",
                        help="evaluate a freshly initialized model of --config instead (the baseline)")
    p.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                   help="with --untrained: the model and scene config (a checkpoint carries its own)")
    p.add_argument("--seed", type=int, default=0, help="with --untrained: the weight-init seed")
    p.add_argument("--set", dest="model_set", action="append", default=None, metavar="FIELD=VALUE",
                   help="override a ModelConfig field (as in livip3d.train; repeatable), e.g. --set birth_score=0.4: "
                        f"with --checkpoint only the inference-time tracking fields {', '.join(INFERENCE_FIELDS)}; "
                        "with --untrained any of " + field_names(ModelConfig))
    p.add_argument("--scenes", type=int, default=None,
                   help="number of held-out scenes (one 3-frame clip each; default 20); nuscenes: only the first N scenes "
                        "of the split (default all; the devkit table then needs all and is skipped)")
    p.add_argument("--first-scene", type=int, default=0, help="index of the first held-out scene")
    p.add_argument("--split", default=None,
                   help="synthetic: heldout (default; the evaluation scenes, never trained on) or train (the first "
                        "--scenes scenes of the checkpoint's training sequence, to check how well the model fits what "
                        "it saw); nuscenes: a devkit split (val, mini_val, ... or one of <version>/splits.json), "
                        "default mini_val for v1.0-mini, val for v1.0-trainval")
    p.add_argument("--dataset", choices=("synthetic", "nuscenes"), default="synthetic",
                   help="evaluation data: held-out synthetic scenes, or nuScenes read with the nuscenes-devkit")
    p.add_argument("--dataroot", default=None, help="with --dataset nuscenes: the nuScenes folder (samples/, sweeps/, v1.0-*/)")
    p.add_argument("--version", default="v1.0-mini", help="with --dataset nuscenes: the table version")
    p.add_argument("--workers", type=int, default=2, help="with --dataset nuscenes: DataLoader worker processes (0: inline)")
    p.add_argument("--submission", metavar="PATH", default=None,
                   help="with --dataset nuscenes: also keep the nuScenes detection-submission JSON the devkit scored here")
    p.add_argument("--backend", choices=("fused", "reference"), default=None,
                   help="ops backend (default: the checkpoint's, or fused)")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default cuda when available, else cpu)")
    p.add_argument("--scene-set", dest="scene_set", action="append", default=None, metavar="FIELD=VALUE",
                   help="override a SceneConfig field of the held-out scenes (default: the checkpoint's scene config; "
                        "repeatable); fields: " + field_names(SceneConfig))
    p.add_argument("--score-threshold", type=float, default=0.0,
                   help="drop tracks scoring below this before matching (mAP uses all); 0 keeps the tracker's output")
    p.add_argument("--drop", action="append", choices=("camera", "lidar"), default=None,
                   help="run without this sensor (its QGDF feature is zero; repeatable): the single-modality "
                        "ablations, and with both a check that the model's outputs depend on its sensors")
    p.add_argument("--all-queries", action="store_true",
                   help="evaluate every decoder query, not only the live tracks")
    p.add_argument("--json", metavar="PATH", help="also write the metrics (and per-class results) as JSON here")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--cuda-graphs", action="store_true",
                   help="on CUDA, replay the decoder from CUDA graphs; with --set track_capacity=K and births by "
                        "score alone (birth_nms_radius=0), the decoder to the tracker's update as one graph "
                        "(LiViP3D.use_cuda_graphs(scope='frame'), the backbones too); same metrics. Without a "
                        "capacity the decoder's graphs are per track count, which changes from frame to frame")
    return p


def ground_truth(frame: Frame) -> dict:
    """A frame's ground truth in the input format of `end_to_end_metrics` (numpy): centers (M, 2),
    labels (M,), future (M, 12, 2), future_valid (M, 12)."""
    return dict(centers=frame.boxes[:, :2].cpu().numpy(), labels=frame.labels.cpu().numpy(),
                future=frame.future.cpu().numpy(), future_valid=frame.future_valid.cpu().numpy())


@torch.no_grad()
def run_scenes(model: LiViP3D, scenes: SceneConfig, seeds: Sequence[int], device: str | torch.device = "cpu",
               tracks_only: bool = True, modalities: Sequence[str] = ("camera", "lidar")) -> dict:
    """Runs `model` (eval mode, inference tracking) on the scenes of `seeds` (one clip each), with
    the sensors in `modalities` (a dropped one feeds zeros to QGDF).

    Returns a dict: predictions and ground_truth (lists over frames, `end_to_end_metrics` inputs),
    lidar_weight (mean LiDAR gate weight over the tracks), seconds_per_frame (model time only).
    """
    model.eval()
    predictions, truths, outputs, seconds, frames_run = [], [], [], 0.0, 0
    for seed in seeds:
        frames = [f.to(device) for f in clip(make_scene(scenes, seed=seed), 0,
                                             min(3, scenes.num_frames)).frames]
        began = time.perf_counter()
        result = model(frames, use_ground_truth=False, modalities=modalities)
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize(device)
        seconds += time.perf_counter() - began
        frames_run += len(frames)
        for out, frame in zip(result, frames):
            predictions.append(detections(out, tracks_only=tracks_only))
            truths.append(ground_truth(frame))
            outputs.append(out)
    return dict(predictions=predictions, ground_truth=truths, lidar_weight=mean_lidar_weight(outputs, tracks_only),
                seconds_per_frame=seconds / max(frames_run, 1))


def _fmt(value, width: int = 10) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-".rjust(width)
    return f"{value:{width}.3f}"


def format_table(metrics: dict, title: str = "this model", paper: bool = True, data: str = "synthetic scenes") -> str:
    """The metrics in the paper's table layout (rows minADE ... mAP; the paper's Li-ViP3D++ column
    beside), then one line per class with counts and the same metrics."""
    head = f"{'Metric':<16}{title:>22}" + (f"{'paper Li-ViP3D++':>20}" if paper else "")
    lines = [head, "-" * len(head)]
    for key, label, _ in TABLE_ROWS:
        line = f"{label:<16}{_fmt(metrics.get(key), 22)}"
        if paper:
            line += _fmt(PAPER_RESULTS[key], 20)
        lines.append(line)
    if paper:
        lines.append(f"(paper: nuScenes val, full model with HD map; these: {data})")
    cols = [label.replace(" (m)", "") for _, label, _ in TABLE_ROWS]
    header = f"{'class':<12}{'GT':>6}{'pred':>6}" + "".join(f"{c:>11}" for c in cols)
    lines += ["", "per class:", header, "-" * len(header)]
    for name, values in metrics.get("per_class", {}).items():
        counts = values.get("counts", {})
        lines.append(f"{str(name):<12}{counts.get('num_gt', 0):>6}{counts.get('num_pred', 0):>6}"
                     + "".join(_fmt(values.get(key), 11) for key, _, _ in TABLE_ROWS))
    return "\n".join(lines)


def to_json(value):
    """`value` with numpy scalars / arrays as Python numbers / lists, NaN as None, dict keys as str."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(float(value)) else float(value)
    return value


def evaluate(argv: Sequence[str] | None = None, stream=None) -> dict:
    """Runs ``python -m livip3d.evaluate`` with `argv`, prints the table to `stream` (stdout) and
    returns the metrics dict of `end_to_end_metrics` plus lidar_weight, seconds_per_frame,
    num_frames, scene_seeds, checkpoint and step."""
    from .train import parse_overrides  # the same FIELD=VALUE syntax

    args = build_parser().parse_args(argv)
    stream = stream or sys.stdout
    if (args.scenes is not None and args.scenes < 1) or args.first_scene < 0:
        raise ValueError("--scenes must be >= 1 and --first-scene >= 0")
    if args.dataset == "synthetic":
        if args.split not in (None, "heldout", "train"):
            raise ValueError(f"--split for synthetic scenes is heldout or train, got {args.split!r}")
        if args.dataroot or args.submission:
            raise ValueError("--dataroot and --submission are for --dataset nuscenes")
    elif not args.dataroot:
        raise ValueError("--dataset nuscenes needs --dataroot (the nuScenes folder)")
    if args.workers < 0:
        raise ValueError("--workers must be >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.checkpoint:
        model, payload = load_model(args.checkpoint, args.backend, device)
        overrides = parse_overrides(args.model_set)
        if set(overrides) - set(INFERENCE_FIELDS):
            raise ValueError(f"--set with --checkpoint may only change {INFERENCE_FIELDS}, got "
                             f"{sorted(set(overrides) - set(INFERENCE_FIELDS))}")
        if "track_capacity" in overrides:
            capacity = overrides["track_capacity"]
            if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
                raise ValueError(f"--set track_capacity must be an int >= 0, got {capacity!r}")
        for key, value in overrides.items():
            if key in TRACKER_FIELDS:  # the thresholds the tracker reads; track_capacity is the config's
                setattr(model.tracker, key, value)
        model.config = dataclasses.replace(model.config, **overrides)
        scenes = SceneConfig(**payload["config"]["scene"])
        name, step = payload["config"]["name"], int(payload["step"])
        run_seed = int(payload["args"].get("seed", 0))
        title = f"step {step}"
    else:
        torch.manual_seed(args.seed)
        model = build_model(args.config, backend=args.backend or "fused",
                            **parse_overrides(args.model_set)).to(device).eval()
        scenes, name, step, title = scene_config(args.config), args.config, 0, "untrained"
        run_seed = 0
    scenes = dataclasses.replace(scenes, **parse_overrides(args.scene_set))
    if args.cuda_graphs:
        if torch.device(device).type != "cuda":
            raise ValueError(f"--cuda-graphs needs a CUDA --device, got {device!r}")
        model.use_cuda_graphs(scope="frame")
        if model.config.track_capacity == 0:
            print("--cuda-graphs without --set track_capacity=K: a graph per track count, captured as counts "
                  "recur (at most 4 kept), so the first frames run eagerly", file=sys.stderr)
    dropped = sorted(set(args.drop or ()))
    modalities = tuple(m for m in ("camera", "lidar") if m not in dropped)
    if args.dataset == "nuscenes":
        return _evaluate_nuscenes(args, model, scenes, modalities, device, stream,
                                  dict(checkpoint=args.checkpoint, step=step, config=name, backend=model.backend,
                                       dropped_sensors=dropped), title)
    args.split = args.split or "heldout"
    indices = list(range(args.first_scene, args.first_scene + (args.scenes or 20)))
    if args.split == "train":
        seeds = [train_scene_seed(run_seed, i) for i in indices]
    else:
        seeds = [eval_scene_seed(i) for i in indices]
    run = run_scenes(model, scenes, seeds, device, tracks_only=not args.all_queries, modalities=modalities)
    metrics = end_to_end_metrics(run["predictions"], run["ground_truth"], score_threshold=args.score_threshold,
                                 num_modes=model.config.num_modes, num_steps=model.config.num_steps,
                                 class_names=CLASS_NAMES)
    metrics.update(lidar_weight=run["lidar_weight"], seconds_per_frame=run["seconds_per_frame"],
                   num_frames=len(run["predictions"]), scene_seeds=seeds, split=args.split,
                   checkpoint=args.checkpoint, step=step, config=name, backend=model.backend,
                   dropped_sensors=dropped)
    source = args.checkpoint or f"untrained {name} model (seed {args.seed})"
    kind = "held-out" if args.split == "heldout" else "TRAINING"
    print(f"{source}: {name} config, {model.backend} backend, {len(indices)} {kind} scenes "
          f"(seeds {seeds[0]}..{seeds[-1]}), "
          f"{metrics['num_frames']} frames" + (f", WITHOUT {' and '.join(dropped)}" if dropped else ""), file=stream)
    print(format_table(metrics, title), file=stream)
    counts = metrics["counts"]
    print(f"\nground truths {counts['num_gt']}, predictions {counts['num_pred']}, TP {counts['tp']}, "
          f"FP {counts['fp']}; mean LiDAR gate weight {run['lidar_weight']:.3f} (paper ~0.46); "
          f"{1000 * run['seconds_per_frame']:.1f} ms/frame on {device}", file=stream)
    if args.json:
        _write_json(args.json, metrics)
    return metrics


def _write_json(path: str, value: dict) -> None:
    """`value` as JSON at `path`, through a temporary file: an existing `path` is replaced only
    once the whole file is written."""
    import os

    temporary = f"{path}.partial"
    try:
        with open(temporary, "w") as handle:
            json.dump(to_json(value), handle, indent=2)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


#: (key of the devkit's tp_errors, label) of the nuScenes detection table.
DEVKIT_ROWS = (("trans_err", "mATE (m)"), ("scale_err", "mASE"), ("orient_err", "mAOE (rad)"),
               ("vel_err", "mAVE (m/s)"), ("attr_err", "mAAE"))


def format_devkit_table(result: dict) -> str:
    """The devkit's detection metrics: mAP, NDS and the mean TP errors over livip3d's classes (those
    with ground truth in the split) and over the devkit's 10 classes (the official figures)."""
    ours, official = result["livip3d"], result["official"]
    head = f"{'Metric':<16}{'livip3d classes':>22}{'official 10 classes':>22}"
    lines = [head, "-" * len(head), f"{'mAP':<16}{_fmt(ours['mAP'], 22)}{_fmt(official['mean_ap'], 22)}",
             f"{'NDS':<16}{_fmt(ours['NDS'], 22)}{_fmt(official['nd_score'], 22)}"]
    for key, label in DEVKIT_ROWS:
        lines.append(f"{label:<16}{_fmt(ours['tp_errors'].get(key), 22)}{_fmt(official['tp_errors'].get(key), 22)}")
    lines.append(f"(livip3d classes with ground truth: {', '.join(ours['classes']) or 'none'}; the official mean counts "
                 "the classes livip3d does not predict (barrier, traffic_cone, construction_vehicle) as AP 0)")
    return "\n".join(lines)


@torch.no_grad()
def _evaluate_nuscenes(args, model: LiViP3D, scenes: SceneConfig, modalities, device, stream, info: dict,
                       title: str) -> dict:
    """``--dataset nuscenes``: every sample of the split, both tables (see the module docstring)."""
    import os
    import tempfile

    from tqdm import tqdm

    from .data.nuscenes import (NuScenesClips, collate_clips, default_split, detection_eval, devkit_split,
                                write_submission)

    split = args.split or default_split(args.dataroot, args.version, train=False)
    clips = NuScenesClips(args.dataroot, args.version, split=split, clip_length=3, num_sweeps=scenes.num_sweeps,
                          image_size=scenes.image_size, point_cloud_range=scenes.point_cloud_range, stride=3,
                          partial_last=True)
    subset = args.scenes is not None or args.first_scene > 0
    if subset:
        chosen = set(range(args.first_scene, args.first_scene + (args.scenes or len(clips.scene_names))))
        clips.items = [item for item in clips.items if item[0] in chosen]
    if not clips.items:
        raise ValueError(f"no nuScenes sample to evaluate in split {split!r} of {args.version!r}")
    model.eval()
    loader = torch.utils.data.DataLoader(clips, batch_size=1, shuffle=False, num_workers=args.workers,
                                         collate_fn=collate_clips)
    predictions, truths, outputs, samples, seconds = [], [], [], [], 0.0
    for clip in tqdm(loader, total=len(clips.items), desc="nuScenes clips", unit="clip", file=sys.stderr,
                     dynamic_ncols=True):
        frames = [f.to(device) for f in clip.frames]
        began = time.perf_counter()
        result = model(frames, use_ground_truth=False, modalities=modalities)
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize(device)
        seconds += time.perf_counter() - began
        for out, frame, token in zip(result, frames, clip.sample_tokens):
            keep = out["track_ids"] >= 0 if not args.all_queries else out["query_valid"]  # not a track capacity's empty slots
            predictions.append(detections(out, tracks_only=not args.all_queries))
            truths.append(ground_truth(frame))
            outputs.append(out)
            samples.append(dict(sample_token=token, ego_pose=frame.ego_pose, boxes=out["boxes"][keep],
                                scores=out["scores"][keep], labels=out["labels"][keep]))
    metrics = end_to_end_metrics(predictions, truths, score_threshold=args.score_threshold,
                                 num_modes=model.config.num_modes, num_steps=model.config.num_steps,
                                 class_names=CLASS_NAMES)
    scene_names = sorted({clips.scene_names[item[0]] for item in clips.items})
    metrics.update(lidar_weight=mean_lidar_weight(outputs, not args.all_queries),
                   seconds_per_frame=seconds / max(len(samples), 1), num_frames=len(samples), dataset="nuscenes",
                   dataroot=str(args.dataroot), version=args.version, split=split, scenes=scene_names, **info)

    devkit, skipped = None, None
    if subset:
        skipped = "--scenes / --first-scene chose a part of the split, and the devkit scores every sample of a split"
    elif not devkit_split(args.dataroot, args.version, split):
        skipped = (f"the devkit's DetectionEval needs a split of {args.version!r} (--split NAME: a devkit split or one of "
                   f"{args.version}/splits.json); every scene was read instead")
    if skipped is None and not any(len(sample["boxes"]) for sample in samples):
        skipped = ("the model gave no detection in any sample, and the devkit's DetectionEval cannot score an empty "
                   "submission (its mAP and NDS would be 0)")
    target = args.submission
    with tempfile.TemporaryDirectory() as scratch:
        partial = os.path.join(scratch, "submission.json")
        if skipped is None or target:
            write_submission(partial, samples)
        if skipped is None:
            devkit = detection_eval(args.dataroot, args.version, partial, split)
            metrics["nuscenes_detection"] = devkit
        else:
            metrics["nuscenes_detection_skipped"] = skipped

        where = f"split {split}" if split else "every scene"
        print(f"{args.checkpoint or 'untrained model'}: {info['config']} config, {model.backend} backend, nuScenes "
              f"{args.version} {where}: {len(scene_names)} scenes, {len(samples)} samples"
              + (f", WITHOUT {' and '.join(info['dropped_sensors'])}" if info["dropped_sensors"] else ""), file=stream)
        print(format_table(metrics, title, data=f"nuScenes {args.version} {where}"), file=stream)
        counts = metrics["counts"]
        print(f"\nground truths {counts['num_gt']}, predictions {counts['num_pred']}, TP {counts['tp']}, "
              f"FP {counts['fp']}; mean LiDAR gate weight {metrics['lidar_weight']:.3f} (paper ~0.46); "
              f"{1000 * metrics['seconds_per_frame']:.1f} ms/frame on {device}", file=stream)
        if counts["num_gt"] == 0:
            print("The end-to-end table is empty: no ground-truth agent of livip3d's classes lies within 50 m in "
                  "the evaluated samples.", file=stream)
        elif counts["num_gt_final"] == 0:
            print("minFDE, MR and EPA are empty: no ground-truth agent is annotated 12 samples (6 s) later in its "
                  "scene (scenes shorter than 13 samples have none).", file=stream)
        print(f"\nnuScenes detection, the devkit's DetectionEval (detection_cvpr_2019), {where}:", file=stream)
        if devkit is None:
            print(f"Not computed: {skipped}.", file=stream)
        else:
            print(format_devkit_table(devkit), file=stream)
            if not devkit["livip3d"]["classes"]:
                print("The livip3d column is empty: no ground-truth box of livip3d's classes passes the devkit's "
                      "filters (class range 40-50 m, at least one LiDAR or radar point).", file=stream)
        if target:
            _copy_into_place(partial, target)
        if args.json:
            _write_json(args.json, metrics)
    return metrics


def _copy_into_place(source: str, target: str) -> None:
    """Copies `source` to `target` through a temporary file beside `target` (atomic replace)."""
    import os
    import shutil

    temporary = f"{target}.partial"
    try:
        shutil.copyfile(source, temporary)
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m livip3d.evaluate``; returns the exit status."""
    try:
        evaluate(argv)
    except (ValueError, FileNotFoundError) as error:
        print(f"livip3d.evaluate: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
