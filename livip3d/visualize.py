"""A bird's-eye-view PNG of one held-out synthetic scene: ``python -m livip3d.visualize``.

The model (a checkpoint of ``livip3d.train``, or an untrained one) runs in inference mode on the
3-frame clip of held-out scene ``--seed``; one frame (default the last, when tracks have a
history) is drawn in its LiDAR frame, x (forward) up, y (left) to the left, 1 pixel =
2 * extent / size m. Colours (no legend is drawn in the picture):

* LiDAR points: grey dots (brighter = higher); range rings every 10 m: dark blue-grey.
* ego: a white box with a heading tick, at the centre.
* ground truth: green box outlines, their future centres as dark-green dots.
* detections (the live tracks): box outlines coloured by the modality gate of the last decoder
  layer, blue (camera-reliant, LiDAR weight 0) through violet to orange (LiDAR-reliant, weight 1).
* predicted trajectories: all K modes of each detection as thin lines in its colour, dimmed; the
  most probable mode as a thick yellow line with a dot at its end.

Examples::

    python -m livip3d.visualize --checkpoint runs/tiny/last.pt --out scene.png --seed 3
    python -m livip3d.visualize --untrained --config tiny --out untrained.png
    python -m livip3d.visualize --dataset nuscenes --dataroot /data/nuscenes --version v1.0-mini \
        --checkpoint runs/mini/last.pt --out frame.png

With ``--dataset nuscenes`` the clip is the first 3 samples of scene ``--seed`` (an index into the
split's scenes; ``--split``, default mini_val / val) or of ``--scene NAME``, read with the devkit
(`livip3d.data.nuscenes.NuScenesClips`, images at the model's scene-config size).
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

import numpy as np
import torch

from .data.scenes import Frame, SceneConfig, clip, make_scene
from .models import build_model
from .training.checkpoint import load_model
from .training.png import write_png
from .training.raster import Canvas
from .training.seeds import eval_scene_seed, scene_config

__all__ = ["build_parser", "gate_colour", "draw_frame", "visualize", "main", "COLOURS"]

#: The picture's colours (r, g, b).
COLOURS = dict(background=(18, 18, 24), rings=(40, 46, 64), ego=(255, 255, 255), truth=(60, 220, 90),
               truth_future=(30, 120, 50), camera=(70, 130, 255), lidar=(255, 150, 40), best_mode=(255, 235, 60))


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m livip3d.visualize`` (every option documented in --help)."""
    p = argparse.ArgumentParser(prog="python -m livip3d.visualize", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", metavar="PATH", help="a checkpoint of livip3d.train")
    source.add_argument("--untrained", action="store_true", help="draw a freshly initialized model of --config")
    p.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                   help="with --untrained: the model and scene config (a checkpoint carries its own)")
    p.add_argument("--out", default="scene.png", help="the PNG file to write")
    p.add_argument("--seed", type=int, default=0,
                   help="held-out scene index (scene seed = 1e9 + index, the scenes livip3d.evaluate reads)")
    p.add_argument("--frame", type=int, default=-1, help="which frame of the 3-frame clip to draw (-1: the last)")
    p.add_argument("--size", type=int, default=800, help="picture width and height in pixels")
    p.add_argument("--extent", type=float, default=None,
                   help="half width of the drawn square in metres (default: the point-cloud range's x extent)")
    p.add_argument("--all-queries", action="store_true",
                   help="draw every decoder query scoring >= --score-threshold, not only the live tracks")
    p.add_argument("--score-threshold", type=float, default=0.0, help="with --all-queries: the least score drawn")
    p.add_argument("--backend", choices=("fused", "reference"), default=None, help="ops backend (default: the checkpoint's)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--dataset", choices=("synthetic", "nuscenes"), default="synthetic",
                   help="draw a held-out synthetic scene, or a nuScenes scene read with the nuscenes-devkit")
    p.add_argument("--dataroot", default=None, help="with --dataset nuscenes: the nuScenes folder (samples/, sweeps/, v1.0-*/)")
    p.add_argument("--version", default="v1.0-mini", help="with --dataset nuscenes: the table version")
    p.add_argument("--split", default=None,
                   help="with --dataset nuscenes: the devkit split whose scenes --seed indexes (default mini_val for "
                        "v1.0-mini, val for v1.0-trainval, else every scene)")
    p.add_argument("--scene", default=None, help="with --dataset nuscenes: a scene name (e.g. scene-0103) instead of --seed")
    return p


def gate_colour(lidar_weight: float) -> tuple[int, int, int]:
    """The detection colour for a LiDAR gate weight in [0, 1]: blue (camera) to orange (LiDAR)."""
    w = float(np.clip(lidar_weight, 0.0, 1.0))
    a, b = np.array(COLOURS["camera"], float), np.array(COLOURS["lidar"], float)
    return tuple(int(round(v)) for v in a + (b - a) * w)


def draw_frame(frame: Frame, output: dict | None, size: int = 800, extent: float = 51.2,
               keep: torch.Tensor | None = None) -> np.ndarray:
    """The BEV picture (size, size, 3) uint8 of one frame and the model's output for it (None:
    ground truth only). `keep`: (Nq,) bool, the queries to draw (default: the live tracks)."""
    canvas = Canvas(size, extent, COLOURS["background"])
    for radius in range(10, int(extent * 1.5) + 1, 10):
        angles = np.linspace(0, 2 * np.pi, 16 * radius)
        canvas.points(np.stack([radius * np.cos(angles), radius * np.sin(angles)], 1), COLOURS["rings"])
    points = frame.points.cpu().numpy()
    if len(points):
        points = points[(np.abs(points[:, 0]) < extent) & (np.abs(points[:, 1]) < extent)]
        z = np.clip((points[:, 2] + 2.0) / 4.0, 0.0, 1.0)
        for level in range(4):  # four grey levels by height
            sel = (z >= level / 4) & (z < (level + 1) / 4 + (level == 3))
            grey = int(70 + 40 * level)
            canvas.points(points[sel, :2], (grey, grey, grey))
    canvas.box(0.0, 0.0, 1.9, 4.6, 0.0, COLOURS["ego"], width=3)
    future, valid = frame.future.cpu().numpy(), frame.future_valid.cpu().numpy()
    for row, box in enumerate(frame.boxes.cpu().numpy()):
        canvas.points(future[row][valid[row]], COLOURS["truth_future"], radius=1)
        canvas.box(box[0], box[1], box[3], box[4], box[6], COLOURS["truth"], width=2)
    if output is None:
        return canvas.image
    keep = output["track_ids"] >= 0 if keep is None else keep
    boxes = output["boxes"][keep].detach().cpu().numpy()
    trajectories = output["trajectories"][keep].detach().cpu().numpy()
    probs = output["trajectory_probs"][keep].detach().cpu().numpy()
    lidar = output["gates"][-1, :, 1][keep].detach().cpu().numpy()
    for box, modes, prob, weight in zip(boxes, trajectories, probs, lidar):
        colour = gate_colour(weight)
        dim = tuple(int(c * 0.55) for c in colour)
        start = box[None, :2]
        for mode in modes:
            canvas.polyline(np.concatenate([start, mode]), dim, width=1)
        best = modes[int(np.argmax(prob))]
        canvas.polyline(np.concatenate([start, best]), COLOURS["best_mode"], width=3)
        canvas.points(best[-1:], COLOURS["best_mode"], radius=2)
        canvas.box(box[0], box[1], box[3], box[4], box[6], colour, width=2)
    return canvas.image


def visualize(argv: Sequence[str] | None = None) -> dict:
    """Runs ``python -m livip3d.visualize`` with `argv`; returns dict(path, image, num_truth,
    num_detections, scene_seed, frame)."""
    args = build_parser().parse_args(argv)
    if args.size < 8:
        raise ValueError("--size must be >= 8")
    if args.checkpoint:
        model, payload = load_model(args.checkpoint, args.backend, args.device)
        scenes = SceneConfig(**payload["config"]["scene"])
    else:
        torch.manual_seed(0)
        model = build_model(args.config, backend=args.backend or "fused").to(args.device).eval()
        scenes = scene_config(args.config)
    if args.dataset == "nuscenes":
        frames, seed, where = _nuscenes_frames(args, scenes)
    else:
        if args.dataroot or args.split or args.scene:
            raise ValueError("--dataroot, --split and --scene are for --dataset nuscenes")
        seed = eval_scene_seed(args.seed)
        frames = clip(make_scene(scenes, seed=seed), 0, min(3, scenes.num_frames)).frames
        where = f"held-out scene {args.seed} (seed {seed})"
    frames = [f.to(args.device) for f in frames]
    with torch.no_grad():
        outputs = model(frames, use_ground_truth=False)
    index = args.frame if args.frame >= 0 else len(frames) + args.frame
    if not 0 <= index < len(frames):
        raise ValueError(f"--frame must be in [-{len(frames)}, {len(frames)}), got {args.frame}")
    output = outputs[index]
    keep = (output["scores"] >= args.score_threshold) if args.all_queries else output["track_ids"] >= 0
    extent = args.extent or (model.pc_range[3] - model.pc_range[0]) / 2
    image = draw_frame(frames[index], output, args.size, extent, keep)
    write_png(args.out, image)
    result = dict(path=args.out, image=image, num_truth=int(frames[index].boxes.shape[0]),
                  num_detections=int(keep.sum()), scene_seed=seed, frame=index)
    print(f"wrote {args.out}: {where} frame {index}, "
          f"{result['num_truth']} ground-truth agents (green), {result['num_detections']} detections "
          f"(blue = camera .. orange = LiDAR gate), most likely trajectory in yellow")
    return result


def _nuscenes_frames(args, scenes: SceneConfig):
    """The first 3 samples of the chosen nuScenes scene: (frames, scene name, description)."""
    from .data.nuscenes import NuScenesClips, default_split

    if not args.dataroot:
        raise ValueError("--dataset nuscenes needs --dataroot (the nuScenes folder)")
    split = args.split or default_split(args.dataroot, args.version, train=False)
    clips = NuScenesClips(args.dataroot, args.version, split=split, clip_length=3, num_sweeps=scenes.num_sweeps,
                          image_size=scenes.image_size, point_cloud_range=scenes.point_cloud_range, stride=3,
                          partial_last=True)
    if args.scene is not None:
        if args.scene not in clips.scene_names:
            raise ValueError(f"scene {args.scene!r} is not in split {split!r} of {args.version!r} "
                             f"(its scenes: {', '.join(clips.scene_names[:10])}{' ...' if len(clips.scene_names) > 10 else ''})")
        index = clips.scene_names.index(args.scene)
    else:
        if not 0 <= args.seed < len(clips.scene_names):
            raise ValueError(f"--seed must index the {len(clips.scene_names)} scenes of split {split!r}, got {args.seed}")
        index = args.seed
    first = next(i for i, item in enumerate(clips.items) if item[0] == index)
    item = clips[first]
    return item.frames, item.scene_name, f"nuScenes {args.version} {item.scene_name} (samples {item.sample_tokens[0][:8]}...)"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m livip3d.visualize``; returns the exit status."""
    try:
        visualize(argv)
    except (ValueError, FileNotFoundError) as error:
        print(f"livip3d.visualize: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
