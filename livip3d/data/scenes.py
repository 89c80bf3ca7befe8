"""Seeded synthetic multi-frame driving scenes: the data the Li-ViP3D++ model trains and is tested on.

A scene is an ego vehicle with a 32-beam spinning LiDAR and a ring of 6 cameras driving among
agents of the 7 classes of docs/design.md §12.4 (`CLASS_NAMES`: car, truck, bus, trailer, motorcycle,
bicycle, pedestrian) and static clutter (walls, poles, barriers). Agents move with per-class
kinematics (`livip3d.data.kinematics`: a kinematic bicycle model with turns, stops and speed
changes for vehicles and two-wheelers, a noisy walk for pedestrians), simulated at the LiDAR
sweep rate (20 Hz) and sampled at 2 Hz key frames. Every key frame carries what a nuScenes
sample gives an end-to-end model: a 10-sweep LiDAR cloud compensated into the key frame,
6 camera images with their calibration, the ego pose, and the ground truth (boxes, classes,
track ids, 6 s of future and 2 s of past positions).

Usage::

    scene = make_scene(tiny_config(), seed=3)        # tiny_config().num_frames == 3
    frames = clip(scene, start=0, length=3).frames   # one training clip (docs/design.md §12)
    frames[0].points, frames[0].images, frames[0].lidar2img, frames[0].boxes, frames[0].future

Adding a real dataset
---------------------
The model may read only the fields of `Frame`; they are the contract a nuScenes (or other)
loader fills, one `Frame` per key frame, grouped into `Clip` s of consecutive key frames:

* ``points`` (N, 5): the key frame's LIDAR_TOP sweep plus its 9 previous sweeps, each moved
  into the key frame's LiDAR frame through the global frame (ego motion compensation, as
  ``LoadPointsFromMultiSweeps`` does), columns x, y, z (m), intensity (0..255), Δt (s, key
  frame time minus sweep time, >= 0); not cropped to any range.
* ``images`` (6, 3, H, W) RGB in [0, 1] in `CAMERA_NAMES` order, unpadded (padding to a
  multiple of 32 is the model's business); ``image_size`` (H, W) of these images;
  ``camera_valid`` (6,) bool, False where a camera's image is missing (its slot may hold
  anything: the model never reads it), or None when all six are present.
* ``intrinsics`` (6, 3, 3) pinhole K; ``lidar2cam`` (6, 4, 4) = inv(cam2ego) @ lidar2ego
  (through the global frame when the camera and LiDAR timestamps differ); ``lidar2img`` =
  K4 @ lidar2cam (see `livip3d.data.camera_rig`). Images resized by a factor scale K's first
  two rows by it.
* ``ego_pose`` (4, 4) float64: the LiDAR frame in the global frame (ego2global @ lidar2ego).
* ``timestamp``: seconds (any origin, increasing within a scene).
* ground truth, in the key frame's LiDAR frame: ``boxes`` (M, 9) x, y, z (box centre, m),
  w, l, h (m; l along the heading), yaw (rad, from the x axis, counter-clockwise, in
  [-pi, pi)), vx, vy (the agent's velocity over ground in m/s, rotated into the LiDAR frame);
  ``labels`` (M,) indices into `CLASS_NAMES` (map nuScenes' detection classes; others dropped);
  ``track_ids`` (M,) the instance token, mapped to integers consistent across the scene;
  ``future`` (M, 12, 2) the annotated centres at the next 12 key frames (6 s, 2 Hz) in THIS
  frame's LiDAR frame and ``future_valid`` (M, 12) where an annotation exists; ``past``
  (M, 4, 2) / ``past_valid`` (M, 4) likewise for the 4 previous key frames (most recent first);
  ``num_lidar_points`` (M,) points of the key sweep inside each box (nuScenes' num_lidar_pts).

Synthetic-only information (global agent states, clutter) lives on `Scene`, never on `Frame`.

Simplified with respect to nuScenes
-----------------------------------
Flat ground (z = 0 globally, the LiDAR 1.84 m above it), no pitch or roll, LiDAR frame = ego
frame; agents do not interact: they are drawn (and re-drawn) until their bounding circles keep
clear of the ego, the clutter and each other over the sensed key frames, but their futures may
still overlap; vehicles are mostly aligned with the ego's street, without lanes or a road
network; agents may appear and
vanish mid-scene (like tracks starting or ending behind occluders) and are otherwise always
annotated, occluded or not; boxes rest on the ground; sweeps are instantaneous snapshots (no
rolling shutter); cameras and LiDAR fire at the same instants; images are flat-shaded boxes
(class colour, face shade, class texture) over a sky/road gradient, without lighting, noise or
distortion; no radar, no HD map.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from .camera_rig import CAMERA_NAMES, camera_rig
from .kinematics import CLASS_KINEMATICS, CLASS_NAMES, simulate
from .render import CLASS_COLOURS, CLUTTER_COLOURS, CLUTTER_TEXTURE, background, render_boxes
from .synthetic import (
    _CAR,
    _DROPOUT,
    _ELEVATION_DEG,
    _MAX_RANGE,
    _PEDESTRIAN,
    _RANGE_NOISE_STD,
    _SENSOR_HEIGHT,
    _TRUCK,
    _WALL,
    DEFAULT_POINT_CLOUD_RANGE,
    _cast,
    _footprint_distance,
    _intensity,
)

__all__ = [
    "CLASS_NAMES",
    "CAMERA_NAMES",
    "SceneConfig",
    "Frame",
    "Scene",
    "Clip",
    "make_scene",
    "clip",
    "tiny_config",
    "paper_config",
]

# LiDAR surface (intensity table of `synthetic`) of each class.
_CLASS_SURFACE = np.array([_CAR, _TRUCK, _TRUCK, _TRUCK, _CAR, _CAR, _PEDESTRIAN])
_VEHICLE = np.array([name != "pedestrian" for name in CLASS_NAMES])
_GLOBAL_OFFSET = 500.0  # m, the scene starts anywhere in a 1 km square of the global frame
_EGO_RADIUS = 3.0  # m, what agents' bounding circles and clutter keep from the ego's centre
# Agents keep their bounding circles, shrunk by this factor, apart from each other and the
# clutter (a whole circle would forbid cars passing side by side).
_OVERLAP_SCALE = 0.7
_PLACEMENT_ROUNDS = 10  # re-draws of agents in conflict; those still in conflict are dropped
# The street: agents start within this lateral distance of the ego's heading line, walls
# (buildings) stand beyond it.
_STREET_HALF_WIDTH = 20.0  # m
_WALL_OFFSET = (22.0, 35.0)  # m, lateral distance of walls
_PLACEMENT_TRIES = 200  # draws of a clear start (agents) or position (clutter, else dropped)
_BOX_MARGIN = 0.05  # m, tolerance of num_lidar_points for range noise
_LIDAR_CULL = _MAX_RANGE + 15.0  # m, boxes farther than this from the sensor cannot be hit
# Streams of the scene's random generators: changing one part of a config (say the LiDAR
# resolution) leaves the others (say the trajectories) as they were.
_EGO, _AGENTS, _MOTION, _CLUTTER, _LIDAR = range(5)


@dataclass(frozen=True)
class SceneConfig:
    """What a synthetic scene contains and how it is sensed.

    Attributes:
        image_size: (H, W) pixels of every camera image.
        agents_per_class: per class in `CLASS_NAMES` order, the (min, max) number of agents
            (inclusive; fewer when they cannot be placed apart).
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) m, LiDAR frame: ground
            truth boxes have their centre inside it, futures/pasts outside it are invalid.
        spawn_range: m, agents start with |x| <= spawn_range and |y| <= min(spawn_range, 20)
            about the ego at the middle key frame (a street; walls stand 22-35 m to the sides).
        num_clutter: static clutter boxes (walls, poles, barriers), not ground truth.
        num_sweeps: LiDAR sweeps per key frame (the key sweep and its predecessors).
        sweep_interval: s between sweeps, also the simulation step.
        num_beams: LiDAR beams (elevations over -30.67..+10.67 degrees).
        azimuth_steps: rays per beam and revolution.
        num_frames: key frames in the scene.
        frame_interval: s between key frames (a multiple of `sweep_interval`).
        num_future: future steps of the ground truth (at `frame_interval`).
        num_past: past steps of the ground truth.
        seed: default seed of `make_scene`.
    """

    image_size: tuple[int, int] = (900, 1600)
    agents_per_class: tuple[tuple[int, int], ...] = ((8, 16), (1, 4), (0, 2), (0, 2), (0, 3), (0, 3), (4, 12))
    point_cloud_range: tuple[float, ...] = DEFAULT_POINT_CLOUD_RANGE
    spawn_range: float = 45.0
    num_clutter: int = 16
    num_sweeps: int = 10
    sweep_interval: float = 0.05
    num_beams: int = 32
    azimuth_steps: int = 1090
    num_frames: int = 3
    frame_interval: float = 0.5
    num_future: int = 12
    num_past: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) positive, got {self.image_size!r}")
        if len(self.agents_per_class) != len(CLASS_NAMES) or any(
                len(pair) != 2 or not 0 <= pair[0] <= pair[1] for pair in self.agents_per_class):
            raise ValueError(f"agents_per_class must be {len(CLASS_NAMES)} (min, max) pairs with 0 <= min <= max, "
                             f"got {self.agents_per_class!r}")
        pcr = self.point_cloud_range
        if len(pcr) != 6 or any(pcr[i] >= pcr[i + 3] for i in range(3)):
            raise ValueError(f"point_cloud_range must be 6 numbers with min < max, got {pcr!r}")
        for name in ("num_sweeps", "num_beams", "azimuth_steps", "num_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("num_clutter", "num_future", "num_past"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.sweep_interval > 0 and self.spawn_range > 0):
            raise ValueError("sweep_interval and spawn_range must be positive")
        ratio = self.frame_interval / self.sweep_interval
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"frame_interval ({self.frame_interval}) must be a positive multiple of "
                             f"sweep_interval ({self.sweep_interval})")

    @property
    def steps_per_frame(self) -> int:
        """Simulation (sweep) steps between key frames."""
        return int(round(self.frame_interval / self.sweep_interval))


def tiny_config(**overrides) -> SceneConfig:
    """Small scenes for CPU training and tests: 96 x 160 images, 3 frames, 3-12 agents starting
    within 30 m, 10 sweeps of 32 x 200 rays (about 48k points per frame). `overrides` replace fields."""
    base = SceneConfig(image_size=(96, 160),
                       agents_per_class=((2, 4), (0, 1), (0, 1), (0, 1), (0, 1), (0, 1), (1, 3)),
                       spawn_range=30.0, num_clutter=6, azimuth_steps=200)
    return dataclasses.replace(base, **overrides)


def paper_config(**overrides) -> SceneConfig:
    """The paper-scale shapes of docs/design.md §1: 6 images of 900 x 1600, 10 sweeps of 32 x 1090
    rays (about 250k points per frame), 13-42 agents, 3 frames. `overrides` replace fields."""
    return dataclasses.replace(SceneConfig(), **overrides)


@dataclass
class Frame:
    """One key frame: sensor data, calibration, pose and ground truth (see the module docstring,
    "Adding a real dataset", for the exact meaning of every field). M = ground-truth agents.

    Attributes:
        points: (N, 5) float32 x, y, z (m, LiDAR frame), intensity (0..255), Δt (s).
        images: (6, 3, H, W) float32 RGB in [0, 1], cameras in `CAMERA_NAMES` order.
        image_size: (2,) int64 (H, W) pixels, on the CPU (`Frame.to` leaves it there).
        intrinsics: (6, 3, 3) float32 pinhole K per camera.
        lidar2cam: (6, 4, 4) float32 extrinsics, LiDAR to camera frame (x right, y down, z forward).
        lidar2img: (6, 4, 4) float32 intrinsics @ lidar2cam.
        ego_pose: (4, 4) float64 LiDAR frame to global frame.
        timestamp: s.
        boxes: (M, 9) float32 x, y, z, w, l, h, yaw, vx, vy (m, rad, m/s; LiDAR frame).
        labels: (M,) int64 class indices into `CLASS_NAMES`.
        track_ids: (M,) int64, the same agent has the same id in every frame of a scene.
        future: (M, T, 2) float32 xy (m, this frame's LiDAR frame) at the next T = 12 key frames.
        future_valid: (M, T) bool.
        past: (M, P, 2) float32 xy at the P = 4 previous key frames, most recent first.
        past_valid: (M, P) bool.
        num_lidar_points: (M,) int64 key-sweep points inside each box.
        camera_valid: (6,) bool, False for a camera whose image is missing (a dropped frame, a
            failed sensor), or None (the default) when all six are present. The model then
            neither reads that image nor projects into that camera (see `LiViP3D.sensors`).
    """

    points: torch.Tensor
    images: torch.Tensor
    image_size: torch.Tensor
    intrinsics: torch.Tensor
    lidar2cam: torch.Tensor
    lidar2img: torch.Tensor
    ego_pose: torch.Tensor
    timestamp: float
    boxes: torch.Tensor
    labels: torch.Tensor
    track_ids: torch.Tensor
    future: torch.Tensor
    future_valid: torch.Tensor
    past: torch.Tensor
    past_valid: torch.Tensor
    num_lidar_points: torch.Tensor
    camera_valid: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "Frame":
        """A copy with every tensor on `device` but `image_size`, which stays where it is (the
        CPU): it is two numbers the model reads on the host, so on a GPU it would cost a
        device-to-host copy, and a synchronization, every frame."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device)
                                            for f in dataclasses.fields(self)
                                            if isinstance(getattr(self, f.name), torch.Tensor)
                                            and f.name != "image_size"})


@dataclass
class Clip:
    """Consecutive key frames of one scene, the model's input unit (docs/design.md §12: 3 frames)."""

    frames: list[Frame]
    class_names: tuple[str, ...] = CLASS_NAMES


@dataclass
class Scene:
    """A synthetic scene: its frames, plus the synthetic-only truth behind them.

    Attributes:
        config: the `SceneConfig` it was made with; seed: its seed.
        frames: `config.num_frames` key `Frame` s, 2 Hz.
        class_names: `CLASS_NAMES`.
        agent_labels: (A,) int64 class of every agent (track id = row index).
        agent_sizes: (A, 3) float64 (w, l, h) m.
        agent_states: (A, S, 4) float64 global x, y (m), yaw (rad), speed (m/s) at every
            simulation step (`config.sweep_interval` apart); key frame k is step `key_steps[k]`.
        agent_alive: (A, S) bool, whether the agent exists (is sensed and annotated).
        ego_states: (S, 4) float64 global x, y, yaw, speed of the LiDAR.
        key_steps: (num_frames,) int64 simulation step of every key frame.
        static_boxes: (C, 7) float64 global clutter boxes x, y, z, w, l, h, yaw (centre, m, rad).
    """

    config: SceneConfig
    seed: int
    frames: list[Frame]
    agent_labels: np.ndarray
    agent_sizes: np.ndarray
    agent_states: np.ndarray
    agent_alive: np.ndarray
    ego_states: np.ndarray
    key_steps: np.ndarray
    static_boxes: np.ndarray
    class_names: tuple[str, ...] = field(default=CLASS_NAMES)


def clip(scene: Scene, start: int = 0, length: int = 3) -> Clip:
    """Frames ``start .. start + length - 1`` of `scene` as a `Clip`.

    Raises:
        ValueError: when the scene has fewer frames.
    """
    if start < 0 or length < 1 or start + length > len(scene.frames):
        raise ValueError(f"clip [{start}, {start + length}) is outside the scene's {len(scene.frames)} frames")
    return Clip(frames=list(scene.frames[start:start + length]), class_names=scene.class_names)


# --------------------------------------------------------------------------------- geometry
def _wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _to_local(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Global xy (..., 2) into the frame of pose (x, y, yaw, ...)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rel = xy - pose[:2]
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], axis=-1)


def _pose_matrix(pose: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    matrix = np.eye(4)
    matrix[:2, :2] = [[c, -s], [s, c]]
    matrix[:3, 3] = [pose[0], pose[1], _SENSOR_HEIGHT]
    return matrix


def _in_range(xy: np.ndarray, pcr: tuple[float, ...]) -> np.ndarray:
    return (xy[..., 0] >= pcr[0]) & (xy[..., 0] < pcr[3]) & (xy[..., 1] >= pcr[1]) & (xy[..., 1] < pcr[4])


# ------------------------------------------------------------------------------- placement
def _spawn(rng: np.random.Generator, config: SceneConfig, label: int, centre_pose: np.ndarray):
    """A candidate start of one agent of class `label`: global x, y, yaw (3,) and parked flag."""
    lateral = min(config.spawn_range, _STREET_HALF_WIDTH)
    local = rng.uniform([-config.spawn_range, -lateral], [config.spawn_range, lateral])
    c, s = np.cos(centre_pose[2]), np.sin(centre_pose[2])
    xy = centre_pose[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
    direction = rng.random()
    if _VEHICLE[label] and direction < 0.85:  # mostly along the ego's street, some crossing it
        turn = rng.choice([0.0, np.pi]) if direction < 0.7 else rng.choice([0.5 * np.pi, -0.5 * np.pi])
        yaw = centre_pose[2] + turn + rng.normal(0.0, 0.05)
    else:
        yaw = rng.uniform(-np.pi, np.pi)
    return np.array([xy[0], xy[1], yaw]), bool(rng.random() < CLASS_KINEMATICS[CLASS_NAMES[label]].parked_prob)


def _start_is_clear(start: np.ndarray, radius: float, others: np.ndarray, other_radii: np.ndarray,
                    ego_path: np.ndarray, static_boxes: np.ndarray) -> bool:
    """Whether an agent starting at `start` (x, y, yaw) is clear of the ego's path (W, 2), the
    static boxes and the other agents' starts (K, 3) (see `_conflicts`)."""
    if np.min(np.linalg.norm(ego_path - start[:2], axis=1)) < radius + _EGO_RADIUS:
        return False
    for x, y, _, w, l, _, yaw in static_boxes:
        if _footprint_distance(start[None, :2], np.array([x, y]), np.array([l, w]) / 2.0, yaw)[0] < _OVERLAP_SCALE * radius:
            return False
    gaps = np.linalg.norm(others[:, :2] - start[:2], axis=1)
    return bool((gaps >= _OVERLAP_SCALE * (radius + other_radii)).all())


def _conflicts(paths: np.ndarray, radii: np.ndarray, ego_path: np.ndarray, static_boxes: np.ndarray) -> np.ndarray:
    """(A,) bool: agents whose centre paths (A, W, 2) come too close to the ego path (W, 2) (their
    bounding circle within `_EGO_RADIUS` of the ego's centre), to a static box or to an earlier
    agent that is not itself in conflict (bounding circles shrunk by `_OVERLAP_SCALE` overlap)."""
    conflict = (np.linalg.norm(paths - ego_path, axis=-1) < radii[:, None] + _EGO_RADIUS).any(axis=1)
    for x, y, _, w, l, _, yaw in static_boxes:
        distance = _footprint_distance(paths.reshape(-1, 2), np.array([x, y]), np.array([l, w]) / 2.0, yaw)
        conflict |= (distance.reshape(paths.shape[:2]) < _OVERLAP_SCALE * radii[:, None]).any(axis=1)
    gap = np.linalg.norm(paths[:, None] - paths[None], axis=-1).min(axis=-1)  # (A, A)
    close = gap < _OVERLAP_SCALE * (radii[:, None] + radii[None])
    for i in range(len(radii)):
        conflict[i] |= (close[i, :i] & ~conflict[:i]).any()
    return conflict


def _place_agents(rng: np.random.Generator, motion_rng: np.random.Generator, config: SceneConfig,
                  centre_pose: np.ndarray, ego_states: np.ndarray, window: int, static_boxes: np.ndarray):
    """Agents that keep clear of the ego, the clutter and each other over the first `window`
    simulation steps (the sensed ones): labels (A,), sizes (A, 3), states (A, S, 4)."""
    labels = np.concatenate([np.full(int(rng.integers(low, high + 1)), label, dtype=np.int64)
                             for label, (low, high) in enumerate(config.agents_per_class)])
    labels = labels[rng.permutation(len(labels))]  # track ids do not give the class away
    sizes = np.array([CLASS_KINEMATICS[CLASS_NAMES[label]].size for label in labels]).reshape(-1, 3)
    sizes = sizes * rng.uniform(0.9, 1.1, size=sizes.shape)
    radii = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])
    ego_path = ego_states[:window, :2]
    starts, parked = np.zeros((len(labels), 3)), np.zeros(len(labels), dtype=bool)
    states = np.zeros((len(labels), len(ego_states), 4))
    redo = np.ones(len(labels), dtype=bool)
    for _ in range(_PLACEMENT_ROUNDS):
        todo = np.flatnonzero(redo)
        for i in todo:
            for _ in range(_PLACEMENT_TRIES):  # a start that is clear; the simulation then checks the motion
                starts[i], parked[i] = _spawn(rng, config, int(labels[i]), centre_pose)
                if _start_is_clear(starts[i], radii[i], starts[~redo], radii[~redo], ego_path, static_boxes):
                    break
            redo[i] = False
        states[todo] = simulate(motion_rng, labels[todo], starts[todo], parked[todo], len(ego_states),
                                config.sweep_interval)
        redo = _conflicts(states[:, :window, :2], radii, ego_path, static_boxes)
        if not redo.any():
            break
    keep = ~redo
    return labels[keep], sizes[keep], states[keep]


def _place_clutter(rng: np.random.Generator, config: SceneConfig, centre_pose: np.ndarray,
                   ego_path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Static boxes (C, 7) global x, y, z, w, l, h, yaw and their kinds (C,): 0 wall, 1 pole, 2 barrier."""
    boxes, kinds = [], []
    c, s = np.cos(centre_pose[2]), np.sin(centre_pose[2])
    for _ in range(config.num_clutter):
        kind = int(rng.choice(3, p=[0.4, 0.3, 0.3]))
        for _ in range(_PLACEMENT_TRIES):
            if kind == 0:
                size = rng.uniform([1.0, 10.0, 3.0], [6.0, 30.0, 10.0])
                local = np.array([rng.uniform(-config.spawn_range, config.spawn_range),
                                  rng.choice([-1.0, 1.0]) * (rng.uniform(*_WALL_OFFSET) + size[0] / 2.0)])
                yaw = centre_pose[2] + rng.normal(0.0, np.deg2rad(3.0))
            else:
                size = np.array([0.3, 0.3, rng.uniform(3.0, 6.0)]) if kind == 1 else \
                    np.array([0.5, rng.uniform(1.5, 3.0), 1.0])
                local = rng.uniform(-config.spawn_range, config.spawn_range, size=2)
                yaw = centre_pose[2] + rng.choice([0.0, 0.5 * np.pi])
            xy = centre_pose[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
            half = size[[1, 0]] / 2.0
            if _footprint_distance(ego_path, xy, half, yaw).min() >= _EGO_RADIUS:
                boxes.append([xy[0], xy[1], size[2] / 2.0, size[0], size[1], size[2], yaw])
                kinds.append(kind)
                break
    return np.array(boxes, dtype=np.float64).reshape(-1, 7), np.array(kinds, dtype=np.int64)


def _alive(rng: np.random.Generator, count: int, num_steps: int) -> np.ndarray:
    """(A, S) bool: most agents exist throughout, some appear or vanish mid-scene."""
    birth = np.where(rng.random(count) < 0.15, rng.integers(0, max(num_steps // 2, 1), size=count), 0)
    death = np.where(rng.random(count) < 0.15, rng.integers(num_steps // 2, num_steps, size=count), num_steps - 1)
    steps = np.arange(num_steps)
    return (steps >= birth[:, None]) & (steps <= death[:, None])


# ----------------------------------------------------------------------------------- LiDAR
def _sweep(rng: np.random.Generator, config: SceneConfig, elevation: np.ndarray, boxes: dict[str, np.ndarray]):
    """One revolution from the sensor at the origin of its own frame: (P, 4) x, y, z, intensity."""
    step = 2.0 * np.pi / config.azimuth_steps
    azimuth = rng.uniform(0.0, step) + step * np.arange(config.azimuth_steps)
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    hit_range, surface, cos_inc = _cast(np.zeros(2), azimuth, elevation, boxes)
    noisy_range = hit_range + rng.normal(0.0, _RANGE_NOISE_STD, size=len(dirs))
    keep = (hit_range <= _MAX_RANGE) & (rng.random(len(dirs)) >= _DROPOUT)
    intensity = _intensity(rng, surface, cos_inc)
    return np.column_stack([noisy_range[keep, None] * dirs[keep], intensity[keep]])


def _frame_lidar(rng: np.random.Generator, config: SceneConfig, scene_boxes, key_step: int,
                 ego_states: np.ndarray) -> np.ndarray:
    """(N, 5) x, y, z, intensity, Δt of the key frame's sweeps in the key LiDAR frame."""
    sizes, surfaces, states, alive = scene_boxes
    elevation = np.deg2rad(np.linspace(*_ELEVATION_DEG, config.num_beams))
    key_pose = ego_states[key_step]
    sweeps = []
    for lag in range(config.num_sweeps):
        step = key_step - lag
        pose = ego_states[step]
        xy = _to_local(states[:, step, :2], pose)
        near = alive[:, step] & (np.linalg.norm(xy, axis=1) < _LIDAR_CULL + 0.5 * sizes[:, 1])
        boxes = {"center": xy[near], "half": sizes[near][:, [1, 0]] / 2.0,
                 "top": -_SENSOR_HEIGHT + sizes[near, 2], "yaw": states[near, step, 2] - pose[2],
                 "category": surfaces[near]}
        points = _sweep(rng, config, elevation, boxes)
        # Ego motion compensation: sweep frame -> global -> key frame (planar: z unchanged).
        rotation = pose[2] - key_pose[2]
        offset = _to_local(pose[:2], key_pose)
        c, s = np.cos(rotation), np.sin(rotation)
        x, y = points[:, 0].copy(), points[:, 1].copy()
        points[:, 0] = c * x - s * y + offset[0]
        points[:, 1] = s * x + c * y + offset[1]
        sweeps.append(np.column_stack([points, np.full(len(points), lag * config.sweep_interval)]))
    return np.concatenate(sweeps)


def _points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) number of points (N, >=3) inside boxes (M, >=7: x, y, z, w, l, h, yaw), within
    `_BOX_MARGIN`, not counting the ground under a box."""
    counts = np.zeros(len(boxes), dtype=np.int64)
    for i, (x, y, z, w, l, h, yaw) in enumerate(boxes[:, :7]):
        local = _to_local(points[:, :2], np.array([x, y, yaw]))
        counts[i] = np.count_nonzero((np.abs(local[:, 0]) <= l / 2 + _BOX_MARGIN) &
                                     (np.abs(local[:, 1]) <= w / 2 + _BOX_MARGIN) &
                                     (points[:, 2] >= z - h / 2 + 2 * _BOX_MARGIN) &
                                     (points[:, 2] <= z + h / 2 + _BOX_MARGIN))
    return counts


# ---------------------------------------------------------------------------------- scenes
def make_scene(config: SceneConfig | None = None, seed: int | None = None) -> Scene:
    """Simulate and sense one synthetic scene.

    Args:
        config: what to make (default `SceneConfig()`, the paper shapes).
        seed: overrides `config.seed`. Equal (config, seed) give bitwise equal scenes.

    Returns:
        A `Scene` with `config.num_frames` frames.
    """
    config = SceneConfig() if config is None else config
    seed = config.seed if seed is None else int(seed)
    rngs = [np.random.default_rng([seed, stream]) for stream in range(5)]
    sub = config.steps_per_frame
    first_key = max(config.num_past * sub, config.num_sweeps - 1)
    key_steps = first_key + sub * np.arange(config.num_frames)
    num_steps = int(key_steps[-1]) + config.num_future * sub + 1

    ego_start = np.array([*rngs[_EGO].uniform(-_GLOBAL_OFFSET, _GLOBAL_OFFSET, size=2),
                          rngs[_EGO].uniform(-np.pi, np.pi)])
    ego_parked = np.array([rngs[_EGO].random() < 0.1])
    ego_states = simulate(rngs[_EGO], np.array([CLASS_NAMES.index("car")]), ego_start[None], ego_parked,
                          num_steps, config.sweep_interval)[0]
    centre_pose = ego_states[int(key_steps[len(key_steps) // 2])]

    window = int(key_steps[-1]) + 1  # the sensed simulation steps
    static_boxes, clutter_kinds = _place_clutter(rngs[_CLUTTER], config, centre_pose, ego_states[:window, :2])
    labels, sizes, agent_states = _place_agents(rngs[_AGENTS], rngs[_MOTION], config, centre_pose, ego_states,
                                                window, static_boxes)
    agent_alive = _alive(rngs[_MOTION], len(labels), num_steps)

    # Clutter joins the agents as boxes that never move, for the LiDAR and the cameras.
    num_agents, num_clutter = len(labels), len(static_boxes)
    all_sizes = np.concatenate([sizes, static_boxes[:, 3:6]])
    clutter_states = np.zeros((num_clutter, num_steps, 4))
    clutter_states[:, :, :2] = static_boxes[:, None, :2]
    clutter_states[:, :, 2] = static_boxes[:, None, 6]
    all_states = np.concatenate([agent_states, clutter_states])
    all_alive = np.concatenate([agent_alive, np.ones((num_clutter, num_steps), dtype=bool)])
    surfaces = np.concatenate([_CLASS_SURFACE[labels], np.full(num_clutter, _WALL)])
    colours = np.concatenate([CLASS_COLOURS[labels], CLUTTER_COLOURS[clutter_kinds]])
    textures = np.concatenate([labels, np.full(num_clutter, CLUTTER_TEXTURE)])

    intrinsics, lidar2cam, lidar2img = camera_rig(config.image_size)
    # Optical centres -R^T t in the LiDAR frame; their height above the ground.
    camera_height = _SENSOR_HEIGHT - np.einsum("cji,cj->ci", lidar2cam[:, :3, :3], lidar2cam[:, :3, 3])[:, 2]
    backgrounds = [background(config.image_size, intrinsics[cam], float(camera_height[cam]))
                   for cam in range(len(CAMERA_NAMES))]
    calibration = {name: torch.from_numpy(value).float()
                   for name, value in (("intrinsics", intrinsics), ("lidar2cam", lidar2cam), ("lidar2img", lidar2img))}

    pcr = config.point_cloud_range
    frames = []
    for key_step in key_steps.tolist():
        pose = ego_states[key_step]
        points = _frame_lidar(rngs[_LIDAR], config, (all_sizes, surfaces, all_states, all_alive), key_step, ego_states)

        xy = _to_local(all_states[:, key_step, :2], pose)
        yaw = _wrap(all_states[:, key_step, 2] - pose[2])
        z = all_sizes[:, 2] / 2.0 - _SENSOR_HEIGHT
        centers = np.column_stack([xy, z])
        shown = np.flatnonzero(all_alive[:, key_step])
        images = np.empty((len(CAMERA_NAMES), 3, *config.image_size), dtype=np.float32)
        for cam in range(len(CAMERA_NAMES)):
            images[cam] = backgrounds[cam]
            render_boxes(images[cam], intrinsics[cam], lidar2cam[cam], centers[shown], all_sizes[shown],
                         yaw[shown], colours[shown], textures[shown])

        agent_xy = xy[:num_agents]
        gt = np.flatnonzero(agent_alive[:, key_step] & _in_range(agent_xy, pcr) & (z[:num_agents] >= pcr[2]) &
                            (z[:num_agents] < pcr[5]))
        speed, heading = agent_states[gt, key_step, 3], yaw[gt]
        boxes = np.column_stack([centers[gt], sizes[gt], heading, speed * np.cos(heading), speed * np.sin(heading)])
        future_steps = key_step + sub * np.arange(1, config.num_future + 1)
        past_steps = key_step - sub * np.arange(1, config.num_past + 1)
        future = _to_local(agent_states[gt][:, future_steps, :2], pose)
        past = _to_local(agent_states[gt][:, past_steps, :2], pose)
        frames.append(Frame(
            points=torch.from_numpy(points).float(),
            images=torch.from_numpy(images),
            image_size=torch.tensor(config.image_size, dtype=torch.int64),
            ego_pose=torch.from_numpy(_pose_matrix(pose)),
            timestamp=key_step * config.sweep_interval,
            boxes=torch.from_numpy(boxes.reshape(len(gt), 9)).float(),
            labels=torch.from_numpy(labels[gt]),
            track_ids=torch.from_numpy(gt.astype(np.int64)),
            future=torch.from_numpy(future.reshape(len(gt), config.num_future, 2)).float(),
            future_valid=torch.from_numpy(agent_alive[gt][:, future_steps] & _in_range(future, pcr)),
            past=torch.from_numpy(past.reshape(len(gt), config.num_past, 2)).float(),
            past_valid=torch.from_numpy(agent_alive[gt][:, past_steps] & _in_range(past, pcr)),
            num_lidar_points=torch.from_numpy(_points_in_boxes(points[points[:, 4] == 0], boxes)),
            camera_valid=torch.ones(len(CAMERA_NAMES), dtype=torch.bool),  # every synthetic camera works
            **{name: value.clone() for name, value in calibration.items()},
        ))
    return Scene(config=config, seed=seed, frames=frames, agent_labels=labels, agent_sizes=sizes,
                 agent_states=agent_states, agent_alive=agent_alive, ego_states=ego_states,
                 key_steps=key_steps.astype(np.int64), static_boxes=static_boxes)
