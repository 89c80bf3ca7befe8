"""A small nuScenes-format dataset made of synthetic scenes, for testing the nuScenes path without
the real dataset: ``write(dataroot)`` then ``NuScenes(version="v1.0-livip3d", dataroot=dataroot)``.

`write` simulates scenes with `livip3d.data.scenes.make_scene` and stores them in the layout and
v1.0 table schema of the nuScenes devkit (``nuscenes.nuscenes.NuScenes`` reads them unmodified):

* ``<dataroot>/<version>/*.json``: the 13 tables (category, attribute, visibility, instance,
  sensor, calibrated_sensor, ego_pose, log, scene, sample, sample_data, sample_annotation, map)
  plus ``splits.json`` (the devkit's custom-split file: ``livip3d_train``, ``livip3d_val``,
  ``livip3d_all``, names the devkit's evaluation accepts as ``eval_set``);
* ``samples/LIDAR_TOP/*.pcd.bin`` (key sweeps) and ``sweeps/LIDAR_TOP/*.pcd.bin`` (the sweeps in
  between), float32 x 5 per point: x, y, z (m, in the LiDAR frame of that sweep), intensity
  (0..255), ring index (beam 0..num_beams-1, from the point's elevation);
* ``samples/CAM_*/*.jpg``: the six camera images of every key frame (JPEG, Pillow);
* ``maps/*.png``: a placeholder map raster per log (the devkit's map table needs a file name).

Frames: the generator's LiDAR frame is the sensor frame of LIDAR_TOP. Its pose in the global frame
(metres, z up; the ground is z = 0) is ``Frame.ego_pose``; the ego frame is derived from it through a
fixed ``lidar2ego`` (by default rotated -90 degrees about z and 0.94 m ahead of the ego origin, 1.84 m
above the ground, like nuScenes' LIDAR_TOP), so ``ego2global = lidar2global @ inv(lidar2ego)`` is
a planar pose at z = 0. Cameras: ``cam2ego = lidar2ego @ inv(lidar2cam)`` with the rig of
`livip3d.data.camera_rig` and ``camera_intrinsic`` its K at the scene's image size. Timestamps are
integer microseconds; every simulation step (sweep) is ``config.sweep_interval`` apart, the cameras
fire at the key LiDAR instant (each camera sample_data still has its own ego_pose record).

Annotations (global frame): every agent alive at a key frame (not only those inside the point
cloud range), translation = box centre (m), size = (w, l, h) m, rotation = the yaw quaternion
(w, x, y, z); category from `CLASS_NAMES` (car -> vehicle.car, bus -> vehicle.bus.rigid,
pedestrian -> human.pedestrian.adult, ...), and the static barriers of the clutter as
``movable_object.barrier`` (not a livip3d class: a loader must drop them; walls and poles are not
annotated). ``num_lidar_pts`` counts key-sweep points in the box (the generator's
``num_lidar_points``), ``num_radar_pts`` is 0 (no radar), visibility is a proxy (``4`` when the
box has LiDAR points, else ``1``), the attribute follows the agent's speed (> 0.2 m/s: moving, or a cycle with rider).
Velocities are not stored (nuScenes has none): the devkit's ``box_velocity`` differences the
annotated centres.

Not like nuScenes: no radar, no camera sweeps, no CAN bus, no HD map (the map file is a blank
image), flat ground, cameras synchronous with the LiDAR.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera_rig import CAMERA_NAMES, camera_rig
from .scenes import CLASS_NAMES, Scene, SceneConfig, make_scene, tiny_config
from .synthetic import _ELEVATION_DEG

__all__ = ["write", "FixtureInfo", "CATEGORY_OF_CLASS", "NUSCENES_CATEGORIES", "NUSCENES_ATTRIBUTES",
           "LIDAR2EGO_YAW_DEG", "LIDAR2EGO_TRANSLATION"]

#: The 23 categories of nuScenes v1.0 (category.json), in the devkit's order.
NUSCENES_CATEGORIES = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility", "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker", "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.truck", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack")
#: The 8 attributes of nuScenes v1.0.
NUSCENES_ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider",
                       "cycle.without_rider", "pedestrian.sitting_lying_down", "pedestrian.standing",
                       "pedestrian.moving")
_VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
#: nuScenes category written for each livip3d class.
CATEGORY_OF_CLASS = {"car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
                     "trailer": "vehicle.trailer", "motorcycle": "vehicle.motorcycle",
                     "bicycle": "vehicle.bicycle", "pedestrian": "human.pedestrian.adult"}
_BARRIER = "movable_object.barrier"
#: Default LIDAR_TOP mounting in the ego frame: yaw (deg, about z) and translation (m).
LIDAR2EGO_YAW_DEG = -90.0
LIDAR2EGO_TRANSLATION = (0.94, 0.0, 1.84)
_SENSOR_HEIGHT = 1.84  # m, the synthetic LiDAR above the ground
_TIME_ORIGIN_US = 1_533_000_000_000_000  # µs, the first scene's step 0
_SCENE_TIME_GAP_US = 3_600_000_000  # µs between the step 0 of consecutive scenes
_MOVING_SPEED = 0.2  # m/s


@dataclass
class FixtureInfo:
    """What `write` wrote, for tests: the generator's scenes and how they map onto the tables.

    Attributes:
        dataroot, version: where the dataset is (``NuScenes(version, dataroot)``).
        scenes: the `Scene` s written, in scene-table order.
        scene_names: their ``scene.name``.
        sample_tokens: per scene, the sample tokens of its key frames in order.
        instance_tokens: per scene, {agent index (the generator's track id): instance token}.
        lidar2ego: (4, 4) float64 LIDAR_TOP in the ego frame.
        time_origin_us: per scene, the timestamp (µs) of simulation step 0.
    """

    dataroot: str
    version: str
    scenes: list = field(default_factory=list)
    scene_names: list = field(default_factory=list)
    sample_tokens: list = field(default_factory=list)
    instance_tokens: list = field(default_factory=list)
    lidar2ego: np.ndarray | None = None
    time_origin_us: list = field(default_factory=list)


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _quaternion(rotation: np.ndarray) -> list[float]:
    """(w, x, y, z) of a 3x3 rotation matrix (pyquaternion, as the devkit reads it)."""
    from pyquaternion import Quaternion

    return [float(v) for v in Quaternion(matrix=rotation, atol=1e-6, rtol=1e-6).elements]


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _lidar2global(state: np.ndarray) -> np.ndarray:
    """(4, 4) the synthetic LiDAR frame at simulation state (x, y, yaw, ...) in the global frame."""
    matrix = np.eye(4)
    matrix[:3, :3] = _yaw_matrix(float(state[2]))
    matrix[:3, 3] = [state[0], state[1], _SENSOR_HEIGHT]
    return matrix


def _pose_record(token: str, timestamp: int, matrix: np.ndarray) -> dict:
    return dict(token=token, timestamp=int(timestamp), rotation=_quaternion(matrix[:3, :3]),
                translation=[float(v) for v in matrix[:3, 3]])


def _ring(points: np.ndarray, num_beams: int) -> np.ndarray:
    """Beam index of sensor-frame points (N, >=3) from their elevation."""
    elevation = np.rad2deg(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    low, high = _ELEVATION_DEG
    step = (high - low) / max(num_beams - 1, 1)
    return np.clip(np.round((elevation - low) / step), 0, num_beams - 1)


def _save_jpeg(path: Path, image: np.ndarray, quality: int) -> None:
    from PIL import Image

    pixels = np.clip(np.round(np.transpose(image, (1, 2, 0)) * 255.0), 0, 255).astype(np.uint8)
    Image.fromarray(pixels, "RGB").save(path, format="JPEG", quality=quality)


def _barriers(scene: Scene) -> np.ndarray:
    """Indices of the clutter boxes that are barriers (0.5 m wide, 1 m high; see scenes._place_clutter)."""
    sizes = scene.static_boxes[:, 3:6]
    return np.flatnonzero(np.isclose(sizes[:, 0], 0.5) & np.isclose(sizes[:, 2], 1.0) & (sizes[:, 1] > 1.0))


def write(dataroot: str | os.PathLike, version: str = "v1.0-livip3d", scenes: int = 2,
          config: SceneConfig | None = None, seed: int = 0, *, jpeg_quality: int = 95,
          lidar2ego_yaw_deg: float = LIDAR2EGO_YAW_DEG,
          lidar2ego_translation: tuple[float, float, float] = LIDAR2EGO_TRANSLATION,
          camera_lag_steps: int = 0) -> FixtureInfo:
    """Write `scenes` synthetic scenes (seeds ``seed, seed + 1, ...``) as a nuScenes dataset.

    Args:
        dataroot: folder to write into (created; existing files of the same names are replaced).
        version: the version folder name (``NuScenes(version=...)``).
        scenes: number of scenes.
        config: the scenes' `SceneConfig` (default ``tiny_config(num_frames=6)``: 96 x 160 images,
            10 sweeps of 32 x 200 rays).
        seed: seed of the first scene.
        jpeg_quality: Pillow JPEG quality of the camera images.
        lidar2ego_yaw_deg, lidar2ego_translation: LIDAR_TOP's mounting in the ego frame (deg, m).
        camera_lag_steps: for tests of the camera timestamps only: the camera sample_data get the
            timestamp and ego pose of this many simulation steps before the key LiDAR sweep (as
            nuScenes' cameras fire at other instants than the LiDAR), while the images stay those
            rendered at the key instant (so they no longer match that pose).

    Returns:
        A `FixtureInfo` (the generated scenes and their tokens).
    """
    if scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    config = tiny_config(num_frames=6) if config is None else config
    first_key = max(config.num_past * config.steps_per_frame, config.num_sweeps - 1)
    if not 0 <= camera_lag_steps <= first_key:
        raise ValueError(f"camera_lag_steps must be in [0, {first_key}], got {camera_lag_steps}")
    root = Path(dataroot)
    table_dir = root / version
    for sub in [table_dir, root / "maps", root / "samples" / "LIDAR_TOP", root / "sweeps" / "LIDAR_TOP",
                *(root / "samples" / cam for cam in CAMERA_NAMES)]:
        sub.mkdir(parents=True, exist_ok=True)

    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = _yaw_matrix(np.deg2rad(lidar2ego_yaw_deg))
    lidar2ego[:3, 3] = lidar2ego_translation
    ego2lidar = np.linalg.inv(lidar2ego)
    intrinsics, lidar2cam, _ = camera_rig(config.image_size)
    height, width = config.image_size

    tables: dict[str, list] = {name: [] for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map")}
    category_token = {name: _token("category", name) for name in NUSCENES_CATEGORIES}
    tables["category"] = [dict(token=category_token[name], name=name, description=f"nuScenes category {name}")
                          for name in NUSCENES_CATEGORIES]
    attribute_token = {name: _token("attribute", name) for name in NUSCENES_ATTRIBUTES}
    tables["attribute"] = [dict(token=attribute_token[name], name=name, description=f"nuScenes attribute {name}")
                           for name in NUSCENES_ATTRIBUTES]
    tables["visibility"] = [dict(token=tok, level=level, description=f"visibility of the box {level} %")
                            for tok, level in _VISIBILITY]
    channels = ("LIDAR_TOP",) + CAMERA_NAMES
    sensor_token = {ch: _token("sensor", ch) for ch in channels}
    tables["sensor"] = [dict(token=sensor_token[ch], channel=ch, modality="lidar" if ch == "LIDAR_TOP" else "camera")
                        for ch in channels]
    info = FixtureInfo(dataroot=str(root), version=version, lidar2ego=lidar2ego)

    for index in range(scenes):
        scene = make_scene(config, seed=seed + index)
        name = f"scene-livip3d-{index:04d}"
        log_token, map_token = _token("log", version, index), _token("map", version, index)
        map_file = f"maps/{map_token}.png"
        from PIL import Image
        Image.new("L", (8, 8)).save(root / map_file)
        tables["log"].append(dict(token=log_token, logfile=f"livip3d-synthetic-{index:04d}", vehicle="livip3d",
                                  date_captured="2018-08-01", location="synthetic"))
        tables["map"].append(dict(token=map_token, log_tokens=[log_token], category="semantic_prior",
                                  filename=map_file))
        calib = {ch: _token("calibrated_sensor", version, index, ch) for ch in channels}
        tables["calibrated_sensor"].append(dict(
            token=calib["LIDAR_TOP"], sensor_token=sensor_token["LIDAR_TOP"],
            translation=[float(v) for v in lidar2ego[:3, 3]], rotation=_quaternion(lidar2ego[:3, :3]),
            camera_intrinsic=[]))
        for cam, channel in enumerate(CAMERA_NAMES):
            cam2ego = lidar2ego @ np.linalg.inv(lidar2cam[cam])
            tables["calibrated_sensor"].append(dict(
                token=calib[channel], sensor_token=sensor_token[channel],
                translation=[float(v) for v in cam2ego[:3, 3]], rotation=_quaternion(cam2ego[:3, :3]),
                camera_intrinsic=intrinsics[cam].tolist()))

        t0 = _TIME_ORIGIN_US + index * _SCENE_TIME_GAP_US
        step_us = int(round(config.sweep_interval * 1e6))
        stamp = lambda step: t0 + int(step) * step_us  # noqa: E731
        key_steps = scene.key_steps.tolist()
        sample_tokens = [_token("sample", version, index, k) for k in range(len(key_steps))]
        for k, token in enumerate(sample_tokens):
            tables["sample"].append(dict(token=token, timestamp=stamp(key_steps[k]), scene_token=_token("scene", version, index),
                                         prev=sample_tokens[k - 1] if k else "",
                                         next=sample_tokens[k + 1] if k + 1 < len(sample_tokens) else ""))
        tables["scene"].append(dict(token=_token("scene", version, index), log_token=log_token,
                                    nbr_samples=len(sample_tokens), first_sample_token=sample_tokens[0],
                                    last_sample_token=sample_tokens[-1], name=name,
                                    description=f"livip3d synthetic scene, seed {seed + index}"))

        # LiDAR: every sweep of every key frame, a chain ordered by time.
        lidar_records = []
        for k, (key_step, frame) in enumerate(zip(key_steps, scene.frames)):
            points = frame.points.numpy().astype(np.float64)
            key_pose = _lidar2global(scene.ego_states[key_step])
            lags = np.round(points[:, 4] / config.sweep_interval).astype(np.int64)
            for lag in range(config.num_sweeps):
                step = key_step - lag
                sweep = points[lags == lag]
                to_sweep = np.linalg.inv(_lidar2global(scene.ego_states[step])) @ key_pose
                xyz = sweep[:, :3] @ to_sweep[:3, :3].T + to_sweep[:3, 3]
                data = np.column_stack([xyz, sweep[:, 3], _ring(xyz, config.num_beams)]).astype(np.float32)
                folder = "samples" if lag == 0 else "sweeps"
                filename = f"{folder}/LIDAR_TOP/livip3d-{index:04d}__LIDAR_TOP__{stamp(step)}.pcd.bin"
                data.tofile(root / filename)
                lidar_records.append((stamp(step), step, k, lag == 0, filename))
        lidar_records.sort()
        sd_tokens = [_token("sample_data", version, index, "LIDAR_TOP", rec[0]) for rec in lidar_records]
        for i, (timestamp, step, k, key, filename) in enumerate(lidar_records):
            pose_token = _token("ego_pose", version, index, "LIDAR_TOP", timestamp)
            ego2global = _lidar2global(scene.ego_states[step]) @ ego2lidar
            tables["ego_pose"].append(_pose_record(pose_token, timestamp, ego2global))
            tables["sample_data"].append(dict(
                token=sd_tokens[i], sample_token=sample_tokens[k], ego_pose_token=pose_token,
                calibrated_sensor_token=calib["LIDAR_TOP"], timestamp=timestamp, fileformat="pcd",
                is_key_frame=bool(key), height=0, width=0, filename=filename,
                prev=sd_tokens[i - 1] if i else "", next=sd_tokens[i + 1] if i + 1 < len(sd_tokens) else ""))

        # Cameras: one image per key frame and camera, a chain per camera.
        for cam, channel in enumerate(CAMERA_NAMES):
            tokens = [_token("sample_data", version, index, channel, k) for k in range(len(key_steps))]
            for k, (key_step, frame) in enumerate(zip(key_steps, scene.frames)):
                camera_step = key_step - camera_lag_steps
                timestamp = stamp(camera_step)
                filename = f"samples/{channel}/livip3d-{index:04d}__{channel}__{timestamp}.jpg"
                _save_jpeg(root / filename, frame.images[cam].numpy(), jpeg_quality)
                pose_token = _token("ego_pose", version, index, channel, timestamp)
                ego2global = _lidar2global(scene.ego_states[camera_step]) @ ego2lidar
                tables["ego_pose"].append(_pose_record(pose_token, timestamp, ego2global))
                tables["sample_data"].append(dict(
                    token=tokens[k], sample_token=sample_tokens[k], ego_pose_token=pose_token,
                    calibrated_sensor_token=calib[channel], timestamp=timestamp, fileformat="jpg",
                    is_key_frame=True, height=height, width=width, filename=filename,
                    prev=tokens[k - 1] if k else "", next=tokens[k + 1] if k + 1 < len(tokens) else ""))

        # Annotations: agents alive at a key frame, and the barriers.
        instance_tokens: dict[int, str] = {}
        barrier_rows = _barriers(scene)
        num_agents = len(scene.agent_labels)
        objects = [("agent", a) for a in range(num_agents)] + [("barrier", int(b)) for b in barrier_rows]
        for kind, obj in objects:
            anns = []
            for k, (key_step, frame) in enumerate(zip(key_steps, scene.frames)):
                if kind == "agent":
                    if not scene.agent_alive[obj, key_step]:
                        continue
                    x, y, yaw, speed = scene.agent_states[obj, key_step]
                    w, l, h = scene.agent_sizes[obj]
                    category = CATEGORY_OF_CLASS[CLASS_NAMES[int(scene.agent_labels[obj])]]
                else:
                    x, y, _, w, l, h, yaw = scene.static_boxes[obj]
                    speed, category = 0.0, _BARRIER
                anns.append((k, float(x), float(y), float(h) / 2.0, (float(w), float(l), float(h)), float(yaw),
                             float(speed), category, frame, key_step))
            if not anns:
                continue
            inst_token = _token("instance", version, index, kind, obj)
            ann_tokens = [_token("sample_annotation", version, index, kind, obj, a[0]) for a in anns]
            if kind == "agent":
                instance_tokens[obj] = inst_token
            tables["instance"].append(dict(token=inst_token, category_token=category_token[anns[0][7]],
                                           nbr_annotations=len(anns), first_annotation_token=ann_tokens[0],
                                           last_annotation_token=ann_tokens[-1]))
            for i, (k, x, y, z, size, yaw, speed, category, frame, key_step) in enumerate(anns):
                count = _num_lidar_points(frame, scene.ego_states[key_step], kind, obj, (x, y, z), size, yaw)
                tables["sample_annotation"].append(dict(
                    token=ann_tokens[i], sample_token=sample_tokens[k], instance_token=inst_token,
                    visibility_token="4" if count > 0 else "1",
                    attribute_tokens=[attribute_token[a] for a in _attributes(category, speed)],
                    translation=[x, y, z], size=list(size), rotation=_quaternion(_yaw_matrix(yaw)),
                    prev=ann_tokens[i - 1] if i else "", next=ann_tokens[i + 1] if i + 1 < len(ann_tokens) else "",
                    num_lidar_pts=int(count), num_radar_pts=0))
        info.scenes.append(scene)
        info.scene_names.append(name)
        info.sample_tokens.append(sample_tokens)
        info.instance_tokens.append(instance_tokens)
        info.time_origin_us.append(t0)

    for table, records in tables.items():
        with open(table_dir / f"{table}.json", "w") as handle:
            json.dump(records, handle)
    names = info.scene_names
    splits = {"livip3d_train": names[:-1] or names, "livip3d_val": names[-1:], "livip3d_all": names}
    with open(table_dir / "splits.json", "w") as handle:
        json.dump(splits, handle, indent=1)
    return info


def _attributes(category: str, speed: float) -> list[str]:
    moving = speed > _MOVING_SPEED
    if category.startswith("human.pedestrian"):
        return ["pedestrian.moving" if moving else "pedestrian.standing"]
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return ["cycle.with_rider" if moving else "cycle.without_rider"]
    if category.startswith("vehicle."):
        return ["vehicle.moving" if moving else "vehicle.parked"]
    return []


def _num_lidar_points(frame, lidar_state: np.ndarray, kind: str, obj: int, centre, size, yaw) -> int:
    """Key-sweep points of `frame` in the box (global centre, size w l h, yaw): the generator's
    ``num_lidar_points`` where it annotated the agent, else the same count (scenes._points_in_boxes)."""
    from .scenes import _points_in_boxes, _to_local, _wrap

    if kind == "agent":
        hit = np.flatnonzero(frame.track_ids.numpy() == obj)
        if len(hit):
            return int(frame.num_lidar_points[hit[0]])
    xy = _to_local(np.array(centre[:2]), lidar_state)
    box = np.array([[xy[0], xy[1], centre[2] - _SENSOR_HEIGHT, *size, float(_wrap(yaw - lidar_state[2]))]])
    points = frame.points.numpy().astype(np.float64)
    return int(_points_in_boxes(points[points[:, 4] == 0], box)[0])
