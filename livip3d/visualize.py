"""A bird's-eye-view picture of one held-out synthetic scene: ``python -m livip3d.visualize``.

The model (a checkpoint of ``livip3d.train``, or an untrained one) runs in inference mode on the
3-frame clip of held-out scene ``--seed``; one frame (default the last, when tracks have a
history) is drawn with matplotlib in its LiDAR frame, x (forward) up, y (left) to the left, axes
in metres, with a legend, a 10 m scale bar and the ego's heading. ``--cameras`` adds the six
camera images below, with the ground-truth and detected boxes projected into them. Colours:

* LiDAR points: grey dots (brighter = higher); range rings every 10 m.
* ego: a white box with its heading arrow, at the centre.
* ground truth: green box outlines (a tick marks the heading), their future centres as dark-green
  dots.
* detections (the live tracks): box outlines coloured by the modality gate of the last decoder
  layer, blue (camera-reliant, LiDAR weight 0) through violet to orange (LiDAR-reliant, weight 1),
  with a colour bar.
* predicted trajectories: all K modes of each detection as thin lines in its colour, dimmed; the
  most probable mode as a thick yellow line with a dot at its end.

Examples::

    python -m livip3d.visualize --checkpoint runs/tiny/last.pt --out scene.png --seed 3
    python -m livip3d.visualize --checkpoint runs/tiny/last.pt --out scene.png --cameras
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
from .training.cli_help import HelpFormatter
from .training.seeds import eval_scene_seed, scene_config

__all__ = ["build_parser", "gate_colour", "draw_frame", "frame_figure", "write_png", "visualize", "main", "COLOURS"]

#: The picture's colours (r, g, b).
COLOURS = dict(background=(18, 18, 24), rings=(40, 46, 64), ego=(255, 255, 255), truth=(60, 220, 90),
               truth_future=(30, 120, 50), camera=(70, 130, 255), lidar=(255, 150, 40), best_mode=(255, 235, 60))


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``python -m livip3d.visualize`` (every option documented in --help)."""
    p = argparse.ArgumentParser(prog="python -m livip3d.visualize", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", metavar="PATH", help="a checkpoint of livip3d.train")
    source.add_argument("--untrained", action="store_true", help="draw a freshly initialized model of --config")
    p.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                   help="with --untrained: the model and scene config (a checkpoint carries its own)")
    p.add_argument("--out", default="scene.png", help="the PNG file to write")
    p.add_argument("--seed", type=int, default=0,
                   help="held-out scene index (scene seed = 1e9 + index, the scenes livip3d.evaluate reads)")
    p.add_argument("--frame", type=int, default=-1, help="which frame of the 3-frame clip to draw (-1: the last)")
    p.add_argument("--size", type=int, default=800, help="picture width in pixels (square; --cameras adds rows)")
    p.add_argument("--extent", type=float, default=None,
                   help="half width of the drawn square in metres (default: the point-cloud range's x extent)")
    p.add_argument("--all-queries", action="store_true",
                   help="draw every decoder query scoring >= --score-threshold, not only the live tracks")
    p.add_argument("--score-threshold", type=float, default=0.0, help="with --all-queries: the least score drawn")
    p.add_argument("--backend", choices=("fused", "reference"), default=None,
                   help="ops backend (default: the checkpoint's; fused with --untrained)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--cameras", action="store_true",
                   help="add the six camera images below, with the boxes projected into them")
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


# Corners of a box in its own frame, in units of (l/2, w/2, h/2): x along the heading; the first
# four on the bottom face, the last four above them.
_CORNERS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                     [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=np.float64)
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
# The camera panels, as a driver sees them: front row left to right, back row as if looking back.
_CAMERA_GRID = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT"))


def _rgb(colour, scale: float = 1.0) -> tuple[float, float, float]:
    return tuple(min(c * scale / 255.0, 1.0) for c in colour)


def _footprint(box: np.ndarray) -> np.ndarray:
    """(4, 2) xy corners of a (9,) box x, y, z, w, l, h, yaw, ... on the ground."""
    c, s = np.cos(box[6]), np.sin(box[6])
    local = _CORNERS[:4, :2] * np.array([box[4] / 2, box[3] / 2])
    return local @ np.array([[c, s], [-s, c]]) + box[:2]


def _corners_3d(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a (9,) box (centre x, y, z; w, l, h; yaw) in the LiDAR frame."""
    c, s = np.cos(box[6]), np.sin(box[6])
    local = _CORNERS * np.array([box[4] / 2, box[3] / 2, box[5] / 2])
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ rotation.T + box[:3]


def _project_edges(corners: np.ndarray, lidar2img: np.ndarray, near: float = 0.1) -> list[np.ndarray]:
    """The box edges in pixels, each (2, 2) (u, v), clipped to the part at depth > `near`."""
    homogeneous = np.concatenate([corners, np.ones((8, 1))], axis=1) @ lidar2img[:3].T  # (8, 3) u', v', d
    segments = []
    for a, b in _EDGES:
        pa, pb = homogeneous[a], homogeneous[b]
        if pa[2] <= near and pb[2] <= near:
            continue
        if pa[2] <= near or pb[2] <= near:  # clip at the near plane (projective coordinates are linear)
            t = (near - pa[2]) / (pb[2] - pa[2])
            cut = pa + t * (pb - pa)
            pa, pb = (cut, pb) if pa[2] <= near else (pa, cut)
        segments.append(np.stack([pa[:2] / pa[2], pb[:2] / pb[2]]))
    return segments


def _detections(output: dict | None, keep: torch.Tensor | None) -> dict:
    if output is None:
        return dict(boxes=np.zeros((0, 9)), trajectories=np.zeros((0, 0, 0, 2)), probs=np.zeros((0, 0)),
                    lidar=np.zeros(0))
    keep = output["track_ids"] >= 0 if keep is None else keep
    return dict(boxes=output["boxes"][keep].detach().cpu().double().numpy(),
                trajectories=output["trajectories"][keep].detach().cpu().double().numpy(),
                probs=output["trajectory_probs"][keep].detach().cpu().numpy(),
                lidar=output["gates"][-1, :, 1][keep].detach().cpu().numpy())


def frame_figure(frame: Frame, output: dict | None, size: int = 800, extent: float = 51.2,
                 keep: torch.Tensor | None = None, cameras: bool = False, title: str | None = None):
    """The matplotlib Figure (no pyplot state) of one frame and the model's output for it (None:
    ground truth only): the BEV panel, `size` pixels wide and high, and with `cameras` the six
    camera images below it (two rows of three, projected boxes drawn in). `keep`: (Nq,) bool,
    the queries to draw (default: the live tracks)."""
    from matplotlib.colors import LinearSegmentedColormap
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, FancyArrow, Polygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    dpi = size / 8.0  # the figure is 8 inches wide at every --size: the same layout, scaled
    # outlines at least 2.5 pixels wide, so that small pictures keep solid-coloured lines
    box_lw = max(2.2, 2.5 * 72 / dpi)
    image_hw = [int(v) for v in frame.image_size.tolist()] if cameras else [0, 0]
    camera_height = 8.0 / 3 * image_hw[0] / max(image_hw[1], 1) * 2 + 0.5 if cameras else 0.0
    figure = Figure(figsize=(8.0, 8.0 + camera_height), dpi=dpi, facecolor="white")
    bev_bottom = camera_height / (8.0 + camera_height)
    ax = figure.add_axes((0.085, bev_bottom + 0.06 * 8 / (8 + camera_height), 0.89, 0.88 * 8 / (8 + camera_height)))
    ax.set_facecolor(_rgb(COLOURS["background"]))
    ax.set_aspect("equal")
    ax.set_xlim(extent, -extent)  # y (left) to the left
    ax.set_ylim(-extent, extent)
    ax.set_xlabel("y (left), m")
    ax.set_ylabel("x (forward), m")
    ax.tick_params(labelsize=9)
    if title:
        ax.set_title(title, fontsize=11)
    for radius in range(10, int(extent * 1.5) + 1, 10):
        ax.add_patch(Circle((0, 0), radius, fill=False, ec=_rgb(COLOURS["rings"]), lw=0.8, zorder=1))

    points = frame.points.cpu().numpy()
    if len(points):
        points = points[(np.abs(points[:, 0]) < extent) & (np.abs(points[:, 1]) < extent)]
        height = np.clip((points[:, 2] + 2.0) / 4.0, 0.0, 1.0)
        ax.scatter(points[:, 1], points[:, 0], s=(1.5 * 72 / dpi) ** 2, c=0.3 + 0.6 * height, cmap="gray", vmin=0.0,
                   vmax=1.0, marker="o", linewidths=0, zorder=2, rasterized=True)

    ego_box = np.array([0, 0, 0, 1.9, 4.6, 1.5, 0.0, 0, 0])
    ax.add_patch(Polygon(_footprint(ego_box)[:, ::-1], closed=True, fill=False, ec=_rgb(COLOURS["ego"]), lw=2,
                         zorder=6))
    ax.add_patch(FancyArrow(0, 0, 0, 5.0, width=0.35, head_width=1.6, head_length=1.6, length_includes_head=True,
                            color=_rgb(COLOURS["ego"]), zorder=6))

    future, valid = frame.future.cpu().numpy(), frame.future_valid.cpu().numpy()
    truth = frame.boxes.cpu().double().numpy()
    for row, box in enumerate(truth):
        steps = future[row][valid[row]]
        ax.scatter(steps[:, 1], steps[:, 0], s=9, color=_rgb(COLOURS["truth_future"]), linewidths=0, zorder=3)
        ax.add_patch(Polygon(_footprint(box)[:, ::-1], closed=True, fill=False, ec=_rgb(COLOURS["truth"]), lw=box_lw,
                             zorder=4))
        front = box[:2] + 0.5 * box[4] * np.array([np.cos(box[6]), np.sin(box[6])])
        ax.plot([box[1], front[1]], [box[0], front[0]], color=_rgb(COLOURS["truth"]), lw=box_lw, zorder=4)

    detections = _detections(output, keep)
    colours = [_rgb(gate_colour(w)) for w in detections["lidar"]]
    for box, modes, prob, colour in zip(detections["boxes"], detections["trajectories"], detections["probs"], colours):
        start = box[None, :2]
        for mode in modes:
            path = np.concatenate([start, mode])
            ax.plot(path[:, 1], path[:, 0], color=colour, alpha=0.45, lw=1.0, zorder=5)
        best = np.concatenate([start, modes[int(np.argmax(prob))]])
        ax.plot(best[:, 1], best[:, 0], color=_rgb(COLOURS["best_mode"]), lw=max(3.0, 3 * 72 / dpi), zorder=7,
                solid_capstyle="round")
        ax.scatter(best[-1:, 1], best[-1:, 0], s=30, color=_rgb(COLOURS["best_mode"]), zorder=7)
        ax.add_patch(Polygon(_footprint(box)[:, ::-1], closed=True, fill=False, ec=colour, lw=box_lw, zorder=8))
        front = box[:2] + 0.5 * box[4] * np.array([np.cos(box[6]), np.sin(box[6])])
        ax.plot([box[1], front[1]], [box[0], front[0]], color=colour, lw=box_lw, zorder=8)

    ax.add_artist(AnchoredSizeBar(ax.transData, 10, "10 m", loc="lower right", color="white", frameon=False,
                                  size_vertical=extent / 150, pad=0.6, fontproperties=dict(size=10)))
    handles = [
        Line2D([], [], ls="", marker="s", ms=5, mfc=_rgb((150, 150, 150)), mec="none", label="LiDAR points"),
        Line2D([], [], color=_rgb(COLOURS["ego"]), lw=2, label="ego, heading arrow"),
        Line2D([], [], color=_rgb(COLOURS["truth"]), lw=2.2, label="ground truth"),
        Line2D([], [], ls="", marker="o", ms=4, color=_rgb(COLOURS["truth_future"]), label="true future centres"),
        Line2D([], [], color=_rgb(gate_colour(0.0)), lw=2.2, label="detection, camera-reliant"),
        Line2D([], [], color=_rgb(gate_colour(1.0)), lw=2.2, label="detection, LiDAR-reliant"),
        Line2D([], [], color=_rgb(gate_colour(0.5)), alpha=0.45, lw=1.0, label="predicted modes"),
        Line2D([], [], color=_rgb(COLOURS["best_mode"]), lw=3, marker="o", ms=5, label="most likely trajectory"),
    ]
    legend = ax.legend(handles=handles, loc="upper left", fontsize=8.5, framealpha=0.75, facecolor="black",
                       edgecolor="none", labelcolor="white", borderaxespad=0.6)
    legend.set_zorder(10)
    gate_map = LinearSegmentedColormap.from_list("gate", [_rgb(gate_colour(w)) for w in np.linspace(0, 1, 9)])
    bar_ax = ax.inset_axes((0.70, 0.955, 0.27, 0.022))
    bar_ax.imshow(np.linspace(0, 1, 256)[None], cmap=gate_map, aspect="auto", extent=(0, 1, 0, 1))
    bar_ax.set_yticks([])
    bar_ax.set_xticks([0, 0.5, 1])
    bar_ax.tick_params(labelsize=7.5, colors="white", length=2, pad=1)
    bar_ax.set_title("LiDAR gate weight", fontsize=8, color="white", pad=2)

    if cameras:
        _camera_panels(figure, frame, truth, detections["boxes"], colours, bev_bottom)
    return figure


def _camera_panels(figure, frame: Frame, truth: np.ndarray, boxes: np.ndarray, colours: list, top: float) -> None:
    """Two rows of three camera images under the BEV panel, boxes projected with lidar2img."""
    from .data.camera_rig import CAMERA_NAMES

    height, width = (int(v) for v in frame.image_size.tolist())
    images = frame.images.detach().cpu().permute(0, 2, 3, 1).clamp(0, 1).numpy()
    lidar2img = frame.lidar2img.detach().cpu().double().numpy()
    valid = frame.camera_valid.cpu().numpy() if frame.camera_valid is not None else np.ones(len(images), bool)
    row_height = (top - 0.01) / 2
    for row, names in enumerate(_CAMERA_GRID):
        for col, name in enumerate(names):
            cam = CAMERA_NAMES.index(name)
            ax = figure.add_axes((0.005 + col / 3, top - (row + 1) * row_height, 1 / 3 - 0.01, row_height - 0.012))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(name, fontsize=8, pad=2)
            if not valid[cam]:
                ax.set_facecolor((0.5, 0.5, 0.5))
                ax.text(0.5, 0.5, "missing", transform=ax.transAxes, ha="center", va="center", fontsize=9)
                ax.set_xlim(0, width)
                ax.set_ylim(height, 0)
                continue
            ax.imshow(images[cam], extent=(0, width, height, 0), interpolation="bilinear")
            for box_set, box_colours in ((truth, [_rgb(COLOURS["truth"])] * len(truth)), (boxes, colours)):
                for box, colour in zip(box_set, box_colours):
                    for segment in _project_edges(_corners_3d(box), lidar2img[cam]):
                        ax.plot(segment[:, 0], segment[:, 1], color=colour, lw=1.2)
            ax.set_xlim(0, width)
            ax.set_ylim(height, 0)


def draw_frame(frame: Frame, output: dict | None, size: int = 800, extent: float = 51.2,
               keep: torch.Tensor | None = None, cameras: bool = False, title: str | None = None) -> np.ndarray:
    """The picture of `frame_figure`, rendered: (H, W, 3) uint8 RGB, W = `size` (H = `size`
    without cameras)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    figure = frame_figure(frame, output, size, extent, keep, cameras, title)
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def write_png(path, image: np.ndarray) -> None:
    """Writes an (H, W, 3) uint8 RGB image as a PNG file (Pillow)."""
    from PIL import Image

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
        raise ValueError(f"image must be (H, W, 3) uint8 with H, W >= 1, got {image.shape} {image.dtype}")
    Image.fromarray(np.ascontiguousarray(image)).save(path, format="PNG")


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
    keep = (output["scores"] >= args.score_threshold) & output["query_valid"] if args.all_queries else output["track_ids"] >= 0
    extent = args.extent or (model.pc_range[3] - model.pc_range[0]) / 2
    title = (f"{where}, frame {index}: {int(frames[index].boxes.shape[0])} agents, "
             f"{int(keep.sum())} detections")
    image = draw_frame(frames[index], output, args.size, extent, keep, cameras=args.cameras, title=title)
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
