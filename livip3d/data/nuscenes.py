"""nuScenes through the official nuscenes-devkit: `NuScenesClips`, a torch Dataset of `Clip` s that
fill the `Frame` contract of `livip3d.data.scenes` ("Adding a real dataset"), and the export of
detections to the nuScenes detection-submission JSON scored by the devkit's `DetectionEval`.

Usage::

    clips = NuScenesClips("/data/nuscenes", version="v1.0-mini", split="mini_val", clip_length=3)
    loader = torch.utils.data.DataLoader(clips, batch_size=1, num_workers=2, pin_memory=True,
                                         collate_fn=collate_clips)
    for clip in loader:  # a NuScenesClip (a Clip with its sample tokens)
        clip.frames[0].points, clip.frames[0].lidar2img, clip.sample_tokens

Coordinate frames (all right-handed, metres, radians):

* global: the devkit's map frame, z up (``ego_pose`` records are ego -> global).
* ego: the vehicle frame of an ``ego_pose`` record at that sample_data's timestamp.
* LiDAR frame: the LIDAR_TOP sensor frame of the key frame's LIDAR_TOP sample_data
  (``calibrated_sensor`` lidar -> ego). Every `Frame` tensor not said otherwise is in it.
* camera frame: each camera's sensor frame at its own sample_data timestamp (OpenCV: x right,
  y down, z along the optical axis); pixels: continuous (u, v) with the origin at the image's
  top-left corner (the convention of `livip3d.data.camera_rig`).

What a `Frame` holds, from the devkit's tables:

* ``points`` (N, 5): the key LIDAR_TOP sweep then up to ``num_sweeps - 1`` previous sweeps (the
  ``prev`` chain of sample_data, key or not, as mmdet3d's ``LoadPointsFromMultiSweeps`` reads
  them), each moved sweep LiDAR -> sweep ego -> global -> key ego -> key LiDAR; columns x, y, z (m),
  intensity (the file's, 0..255), Δt = key timestamp - sweep timestamp (s, >= 0). Fewer sweeps
  where the chain ends. Not cropped, and (unlike mmdet3d) the points within 1 m of the sensor are kept.
* ``images`` (6, 3, H, W) RGB in [0, 1], `CAMERA_NAMES` order, each camera's key-frame JPEG
  (Pillow), resized to ``image_size`` (H, W) when given (``intrinsics`` rows 0 and 1 scaled by
  W'/W and H'/H); ``camera_valid`` False where the camera has no sample_data or its file is missing
  (that slot then holds zeros and identity calibration).
* ``lidar2cam`` = inv(cam2ego) @ inv(ego2global at the camera's timestamp) @ ego2global at the
  LiDAR's timestamp @ lidar2ego; ``lidar2img`` = K4 @ lidar2cam.
* ``ego_pose`` (4, 4) float64: ego2global @ lidar2ego at the key LiDAR timestamp (LiDAR -> global).
* ``timestamp``: the key LIDAR_TOP timestamp in seconds (devkit µs / 1e6).
* ``boxes`` (M, 9): annotations of the nuScenes detection classes that are in `CLASS_NAMES`
  (``category_to_detection_name``; barrier, traffic cone, construction vehicle and the others are
  dropped), centre x, y, z (m), size w, l, h (m, the annotation's ``size``), yaw (rad, of the
  box's x axis about the LiDAR z axis, counter-clockwise from x, in [-pi, pi)), vx, vy (m/s, the
  devkit's ``box_velocity``, a difference of annotated centres, rotated into the LiDAR frame; 0
  where it is undefined); kept when the centre is inside ``point_cloud_range`` (None: all) and the
  box has at least ``min_lidar_points`` LiDAR points.
* ``track_ids``: the index of the annotation's instance token in the devkit's instance table
  (the same agent has the same id in every frame, and ids are unique across scenes).
* ``future`` (M, 12, 2) / ``past`` (M, 4, 2): the instance's annotated centre xy at the next 12 /
  previous 4 samples of the scene (most recent first), in THIS frame's LiDAR frame; valid where
  the instance is annotated at that sample and the point lies inside ``point_cloud_range``'s xy.
* ``num_lidar_points``: the annotation's ``num_lidar_pts``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .camera_rig import CAMERA_NAMES
from .scenes import CLASS_NAMES, Clip, Frame
from .synthetic import DEFAULT_POINT_CLOUD_RANGE

__all__ = ["NuScenesClips", "NuScenesClip", "collate_clips", "DETECTION_NAME_OF_CLASS", "OFFICIAL_SPLITS",
           "submission", "write_submission", "detection_eval", "check_dataroot", "default_split", "devkit_split",
           "SUBMISSION_META"]

#: nuScenes detection class of each livip3d class (the names coincide).
DETECTION_NAME_OF_CLASS = {name: name for name in CLASS_NAMES}
#: The devkit's predefined splits and the version each belongs to.
OFFICIAL_SPLITS = {"train": "trainval", "val": "trainval", "train_detect": "trainval", "train_track": "trainval",
                   "test": "test", "mini_train": "mini", "mini_val": "mini"}
_CHANNEL = "LIDAR_TOP"


@dataclass
class NuScenesClip(Clip):
    """A `Clip` of nuScenes key frames, with where they come from.

    Attributes:
        sample_tokens: the devkit sample token of every frame.
        scene_name: the scene's ``name`` (e.g. ``scene-0061``).
    """

    sample_tokens: tuple = ()
    scene_name: str = ""

    def pin_memory(self) -> "NuScenesClip":
        """A copy with every tensor in pinned memory (``DataLoader(pin_memory=True)`` calls this)."""
        frames = [dataclasses.replace(f, **{k.name: getattr(f, k.name).pin_memory() for k in dataclasses.fields(f)
                                            if isinstance(getattr(f, k.name), torch.Tensor)}) for f in self.frames]
        return dataclasses.replace(self, frames=frames)


def collate_clips(batch: list) -> NuScenesClip | list:
    """DataLoader ``collate_fn``: the clip itself for batches of one, else the list of clips."""
    return batch[0] if len(batch) == 1 else list(batch)


def check_dataroot(dataroot: str | os.PathLike, version: str) -> Path:
    """The version folder ``dataroot/version``, or a FileNotFoundError that says what is wrong."""
    root = Path(dataroot)
    if not root.is_dir():
        raise FileNotFoundError(f"nuScenes dataroot {str(root)!r} is not a folder (pass --dataroot the folder "
                                f"holding samples/, sweeps/ and the version folders such as v1.0-mini/)")
    folder = root / version
    if not (folder / "sample.json").is_file():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample.json").is_file())
        raise FileNotFoundError(f"nuScenes version folder {str(folder)!r} is missing or has no sample.json "
                                f"(versions found in {str(root)!r}: {', '.join(found) or 'none'})")
    return folder


def default_split(dataroot: str | os.PathLike, version: str, train: bool) -> str | None:
    """The split a CLI reads when none is given: mini_train / mini_val for ``v1.0-mini``, train / val
    for ``v1.0-trainval``; for another version the one split of ``<version>/splits.json`` whose name
    ends in ``train`` / ``val`` (the fixture's livip3d_train / livip3d_val), else None (every scene)."""
    kind = version.rsplit("-", 1)[-1]
    if kind == "mini":
        return "mini_train" if train else "mini_val"
    if kind == "trainval":
        return "train" if train else "val"
    custom = Path(dataroot) / version / "splits.json"
    if custom.is_file():
        names = [n for n in json.loads(custom.read_text()) if n.endswith("train" if train else "val")]
        if len(names) == 1:
            return names[0]
    return None


def devkit_split(dataroot: str | os.PathLike, version: str, split: str | None) -> bool:
    """Whether the devkit's evaluation can select `split` (a predefined split, or one of
    ``<version>/splits.json``); False for None (every scene of the version)."""
    if split is None:
        return False
    if split in OFFICIAL_SPLITS:
        return True
    custom = Path(dataroot) / version / "splits.json"
    return custom.is_file() and split in json.loads(custom.read_text())


def _quat_matrix(rotation: Sequence[float]) -> np.ndarray:
    """3x3 rotation of a unit quaternion (w, x, y, z) as the devkit stores it (normalized first,
    as pyquaternion does)."""
    w, x, y, z = np.asarray(rotation, dtype=np.float64) / np.linalg.norm(rotation)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _transform(record: dict) -> np.ndarray:
    """(4, 4) of a calibrated_sensor (sensor -> ego) or ego_pose (ego -> global) record."""
    matrix = np.eye(4)
    matrix[:3, :3] = _quat_matrix(record["rotation"])
    matrix[:3, 3] = record["translation"]
    return matrix


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _in_range_xy(xy: np.ndarray, pcr) -> np.ndarray:
    if pcr is None:
        return np.ones(xy.shape[:-1], dtype=bool)
    return (xy[..., 0] >= pcr[0]) & (xy[..., 0] < pcr[3]) & (xy[..., 1] >= pcr[1]) & (xy[..., 1] < pcr[4])


class NuScenesClips(torch.utils.data.Dataset):
    """Clips of consecutive key frames (samples) of nuScenes scenes, read with the nuscenes-devkit.

    Args:
        dataroot: the nuScenes folder (holding ``samples/``, ``sweeps/`` and ``<version>/``).
        version: the table version, e.g. ``v1.0-mini`` or ``v1.0-trainval``.
        split: None for every scene of the version; else a split name of the devkit
            (``nuscenes.utils.splits``: train, val, mini_train, mini_val, ... or a custom split of
            ``<version>/splits.json``).
        clip_length: key frames per clip.
        num_sweeps: LiDAR sweeps per frame (the key sweep and its predecessors).
        image_size: (H, W) to resize every camera image to (intrinsics scaled), or None.
        point_cloud_range: (x0, y0, z0, x1, y1, z1) m, LiDAR frame: boxes with centres outside
            are dropped, futures / pasts outside are invalid (the synthetic scenes' rule); None: keep all.
        stride: first frames of consecutive clips of a scene are this many samples apart.
        partial_last: also a shorter last clip of a scene at the next stride when the clips leave
            its last samples out (or the scene is shorter than ``clip_length``): with ``stride <=
            clip_length`` every sample is then in a clip.
        num_future, num_past: ground-truth steps (2 Hz samples).
        min_lidar_points: drop boxes with fewer LiDAR points (nuScenes' num_lidar_pts).
        verbose: let the devkit print while loading its tables.

    Items are `NuScenesClip` s. The devkit's tables are read once here and reduced to what the
    frames need (so the dataset pickles small for DataLoader workers); files are read per item.

    Raises:
        FileNotFoundError: a missing dataroot or version folder (``__getitem__``: a missing sweep file, named).
        ValueError: an unknown split, a split of another version, or bad sizes.
    """

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-mini", split: str | None = None,
                 clip_length: int = 3, num_sweeps: int = 10, image_size: tuple[int, int] | None = None, *,
                 point_cloud_range: Sequence[float] | None = DEFAULT_POINT_CLOUD_RANGE, stride: int = 1,
                 partial_last: bool = False, num_future: int = 12, num_past: int = 4, min_lidar_points: int = 0,
                 verbose: bool = False):
        if clip_length < 1 or num_sweeps < 1 or stride < 1 or num_future < 0 or num_past < 0:
            raise ValueError("clip_length, num_sweeps and stride must be >= 1, num_future and num_past >= 0")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"image_size must be (H, W) positive, got {image_size!r}")
        check_dataroot(dataroot, version)
        from nuscenes.nuscenes import NuScenes

        self.dataroot, self.version, self.split = str(dataroot), version, split
        self.clip_length, self.num_sweeps = int(clip_length), int(num_sweeps)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.point_cloud_range = None if point_cloud_range is None else tuple(float(v) for v in point_cloud_range)
        self.num_future, self.num_past, self.min_lidar_points = int(num_future), int(num_past), int(min_lidar_points)
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
        scenes = self._select_scenes(nusc, split)
        self.scene_names = [s["name"] for s in scenes]
        self.scenes = [self._read_scene(nusc, s) for s in scenes]  # per scene: list of sample dicts
        self.__dict__.pop("_calib_cache", None)
        self.items: list[tuple[int, int, int]] = []
        for index, samples in enumerate(self.scenes):
            count = len(samples)
            starts = list(range(0, count - self.clip_length + 1, stride))
            for start in starts:
                self.items.append((index, start, self.clip_length))
            covered = starts[-1] + self.clip_length if starts else 0
            start = starts[-1] + stride if starts else 0
            if partial_last and covered < count and start < count:
                self.items.append((index, start, min(self.clip_length, count - start)))

    # ------------------------------------------------------------------------------ tables
    def _select_scenes(self, nusc, split: str | None) -> list[dict]:
        if split is None:
            return list(nusc.scene)
        from nuscenes.utils.splits import get_scenes_of_split, is_predefined_split

        if is_predefined_split(split):
            kind = OFFICIAL_SPLITS.get(split)
            if kind is not None and not self.version.endswith(kind):
                raise ValueError(f"split {split!r} belongs to v1.0-{kind}, not to {self.version!r}")
        else:
            custom = Path(self.dataroot) / self.version / "splits.json"
            names = sorted(json.loads(custom.read_text())) if custom.is_file() else []
            raise_unknown = split not in names
            if raise_unknown:
                raise ValueError(f"unknown nuScenes split {split!r}: the devkit's are "
                                 f"{sorted(OFFICIAL_SPLITS)}" + (f", {custom} adds {names}" if names else ""))
        wanted = set(get_scenes_of_split(split, nusc))
        chosen = [s for s in nusc.scene if s["name"] in wanted]
        if not chosen:
            raise ValueError(f"split {split!r} has no scene in {self.version!r} at {self.dataroot!r}")
        return chosen

    def _read_scene(self, nusc, scene: dict) -> list[dict]:
        """The scene's samples as plain dicts (paths, transforms, annotations in the global frame)."""
        from nuscenes.eval.detection.utils import category_to_detection_name

        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        samples = []
        for token in tokens:
            sample = nusc.get("sample", token)
            lidar_sd = nusc.get("sample_data", sample["data"][_CHANNEL])
            lidar2global = self._sensor2global(nusc, lidar_sd)
            global2lidar = np.linalg.inv(lidar2global)
            sweeps, sd = [], lidar_sd
            while len(sweeps) < self.num_sweeps:
                to_key = global2lidar @ self._sensor2global(nusc, sd)
                sweeps.append((os.path.join(self.dataroot, sd["filename"]), to_key,
                               (lidar_sd["timestamp"] - sd["timestamp"]) * 1e-6))
                if not sd["prev"]:
                    break
                sd = nusc.get("sample_data", sd["prev"])
            cameras = []
            for channel in CAMERA_NAMES:
                if channel not in sample["data"]:
                    cameras.append(None)
                    continue
                cam_sd = nusc.get("sample_data", sample["data"][channel])
                calib = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
                cam2global = self._sensor2global(nusc, cam_sd)
                cameras.append(dict(path=os.path.join(self.dataroot, cam_sd["filename"]),
                                    size=(int(cam_sd["height"]), int(cam_sd["width"])),
                                    intrinsics=np.array(calib["camera_intrinsic"], dtype=np.float64),
                                    lidar2cam=np.linalg.inv(cam2global) @ lidar2global))
            anns = []
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                name = category_to_detection_name(ann["category_name"])
                if name not in CLASS_NAMES:
                    continue
                velocity = nusc.box_velocity(ann_token)
                anns.append(dict(translation=np.array(ann["translation"], dtype=np.float64),
                                 size=np.array(ann["size"], dtype=np.float64),
                                 rotation=_quat_matrix(ann["rotation"]),
                                 velocity=np.nan_to_num(np.asarray(velocity, dtype=np.float64), nan=0.0),
                                 label=CLASS_NAMES.index(name),
                                 track_id=nusc.getind("instance", ann["instance_token"]),
                                 num_lidar_pts=int(ann["num_lidar_pts"])))
            samples.append(dict(token=token, timestamp=lidar_sd["timestamp"] * 1e-6, lidar2global=lidar2global,
                                sweeps=sweeps, cameras=cameras, anns=anns))
        return samples

    def _sensor2global(self, nusc, sd: dict) -> np.ndarray:
        """(4, 4) sensor -> global of a sample_data record: ego2global (its timestamp) @ sensor2ego."""
        cache = self.__dict__.setdefault("_calib_cache", {})
        token = sd["calibrated_sensor_token"]
        if token not in cache:
            cache[token] = _transform(nusc.get("calibrated_sensor", token))
        return _transform(nusc.get("ego_pose", sd["ego_pose_token"])) @ cache[token]

    # ------------------------------------------------------------------------------- items
    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> NuScenesClip:
        scene, start, length = self.items[index]
        samples = self.scenes[scene]
        frames = [self.frame(scene, k) for k in range(start, start + length)]
        return NuScenesClip(frames=frames, class_names=CLASS_NAMES,
                            sample_tokens=tuple(samples[k]["token"] for k in range(start, start + length)),
                            scene_name=self.scene_names[scene])

    def frame(self, scene: int, index: int) -> Frame:
        """The `Frame` of sample `index` (0-based) of scene `scene` (index into ``scene_names``)."""
        sample = self.scenes[scene][index]
        points = self._points(sample)
        images, intrinsics, lidar2cam, valid, size = self._cameras(sample)
        k4 = np.zeros((6, 4, 4))
        k4[:, :3, :3] = intrinsics
        k4[:, 3, 3] = 1.0
        truth = self._ground_truth(scene, index)
        return Frame(
            points=torch.from_numpy(points),
            images=images,
            image_size=torch.tensor(size, dtype=torch.int64),
            intrinsics=torch.from_numpy(intrinsics).float(),
            lidar2cam=torch.from_numpy(lidar2cam).float(),
            lidar2img=torch.from_numpy(k4 @ lidar2cam).float(),
            ego_pose=torch.from_numpy(sample["lidar2global"].copy()),
            timestamp=float(sample["timestamp"]),
            camera_valid=torch.from_numpy(valid),
            **truth)

    def _points(self, sample: dict) -> np.ndarray:
        clouds = []
        for path, to_key, dt in sample["sweeps"]:
            if not os.path.isfile(path):
                raise FileNotFoundError(f"nuScenes LiDAR sweep file {path!r} is missing (sample {sample['token']}; "
                                        f"with the key frames only on disk, read 1 sweep: num_sweeps=1, or "
                                        f"--scene-set num_sweeps=1 on the command line)")
            raw = np.fromfile(path, dtype=np.float32)
            if raw.size % 5:
                raise ValueError(f"nuScenes LiDAR file {path!r} is not float32 x 5 per point ({raw.size} values)")
            raw = raw.reshape(-1, 5)
            cloud = np.empty((len(raw), 5), dtype=np.float32)
            cloud[:, :3] = raw[:, :3].astype(np.float64) @ to_key[:3, :3].T + to_key[:3, 3]
            cloud[:, 3] = raw[:, 3]
            cloud[:, 4] = dt
            clouds.append(cloud)
        return np.concatenate(clouds)

    def _cameras(self, sample: dict):
        cams = sample["cameras"]
        native = [c["size"] for c in cams if c is not None]
        if self.image_size is not None:
            size = self.image_size
        elif native:
            size = native[0]
            if any(s != size for s in native):
                raise ValueError(f"cameras of sample {sample['token']} have different sizes {native}: pass image_size")
        else:
            raise ValueError(f"sample {sample['token']} has no camera: pass image_size")
        height, width = size
        images = torch.zeros((6, 3, height, width), dtype=torch.float32)
        intrinsics = np.tile(np.eye(3), (6, 1, 1))
        lidar2cam = np.tile(np.eye(4), (6, 1, 1))
        valid = np.zeros(6, dtype=bool)
        for i, cam in enumerate(cams):
            if cam is None:
                continue
            pixels = self._read_image(cam["path"], size)
            scale = np.array([width / cam["size"][1], height / cam["size"][0], 1.0])
            intrinsics[i] = cam["intrinsics"] * scale[:, None]
            lidar2cam[i] = cam["lidar2cam"]
            if pixels is None:
                continue
            images[i].copy_(torch.from_numpy(pixels).permute(2, 0, 1))  # uint8 HWC -> float CHW in one pass
            valid[i] = True
        images.div_(255.0)
        return images, intrinsics, lidar2cam, valid, size

    @staticmethod
    def _read_image(path: str, size: tuple[int, int]) -> np.ndarray | None:
        """(H, W, 3) uint8 of the JPEG at `path` resized to `size` (H, W); None when the file is missing."""
        from PIL import Image

        if not os.path.isfile(path):
            return None
        height, width = size
        with Image.open(path) as image:
            if (image.height, image.width) != (height, width):
                # JPEG DCT scaling by 1/2, 1/4 or 1/8 before the resize (faster decoding); the scaled
                # image may end in a partial pixel (ceil), so the resize reads exactly the region of
                # the original image (box), keeping the mapping of the corners (and so K's scaling) exact
                full_width, full_height = image.width, image.height
                image.draft("RGB", (width, height))
                scale = next((s for s in (1.0, 0.5, 0.25, 0.125) if math.ceil(full_width * s) == image.width
                              and math.ceil(full_height * s) == image.height), None)
                box = (0.0, 0.0, full_width * scale, full_height * scale) if scale else None
                image = image.convert("RGB").resize((width, height), Image.BILINEAR, box=box)
            elif image.mode != "RGB":
                image = image.convert("RGB")
            return np.array(image)

    def _ground_truth(self, scene: int, index: int) -> dict:
        samples = self.scenes[scene]
        sample = samples[index]
        global2lidar = np.linalg.inv(sample["lidar2global"])
        rot, shift = global2lidar[:3, :3], global2lidar[:3, 3]
        pcr = self.point_cloud_range
        rows, keep = [], []
        for ann in sample["anns"]:
            centre = rot @ ann["translation"] + shift
            if pcr is not None and not (pcr[0] <= centre[0] < pcr[3] and pcr[1] <= centre[1] < pcr[4]
                                        and pcr[2] <= centre[2] < pcr[5]):
                continue
            if ann["num_lidar_pts"] < self.min_lidar_points:
                continue
            heading = rot @ ann["rotation"][:, 0]
            yaw = float(_wrap(math.atan2(heading[1], heading[0])))
            velocity = rot @ ann["velocity"]
            rows.append([*centre, *ann["size"], yaw, velocity[0], velocity[1]])
            keep.append(ann)
        m = len(keep)
        track_ids = np.array([a["track_id"] for a in keep], dtype=np.int64)
        future = np.zeros((m, self.num_future, 2))
        future_valid = np.zeros((m, self.num_future), dtype=bool)
        past = np.zeros((m, self.num_past, 2))
        past_valid = np.zeros((m, self.num_past), dtype=bool)
        for steps, out, out_valid, sign in ((self.num_future, future, future_valid, 1),
                                            (self.num_past, past, past_valid, -1)):
            for j in range(steps):
                other = index + sign * (j + 1)
                if not 0 <= other < len(samples):
                    break
                where = self._centres(scene, other)
                for i, track in enumerate(track_ids):
                    if track in where:
                        out[i, j] = (rot @ where[track] + shift)[:2]
                        out_valid[i, j] = True
            out_valid &= _in_range_xy(out, pcr)
        return dict(
            boxes=torch.tensor(np.array(rows, dtype=np.float64).reshape(m, 9), dtype=torch.float32),
            labels=torch.tensor([a["label"] for a in keep], dtype=torch.int64),
            track_ids=torch.from_numpy(track_ids),
            future=torch.from_numpy(future).float(), future_valid=torch.from_numpy(future_valid),
            past=torch.from_numpy(past).float(), past_valid=torch.from_numpy(past_valid),
            num_lidar_points=torch.tensor([a["num_lidar_pts"] for a in keep], dtype=torch.int64))

    def _centres(self, scene: int, index: int) -> dict:
        """{track id: global centre (3,)} of the annotations of a sample (every class kept)."""
        return {a["track_id"]: a["translation"] for a in self.scenes[scene][index]["anns"]}


# ------------------------------------------------------------------------ detection export
_MOVING_SPEED = 0.2  # m/s, above it an agent gets the "moving" attribute
_ATTRIBUTES = {  # (moving, still) attribute of each class
    "car": ("vehicle.moving", "vehicle.parked"), "truck": ("vehicle.moving", "vehicle.parked"),
    "trailer": ("vehicle.moving", "vehicle.parked"), "bus": ("vehicle.moving", "vehicle.stopped"),
    "motorcycle": ("cycle.with_rider", "cycle.without_rider"), "bicycle": ("cycle.with_rider", "cycle.without_rider"),
    "pedestrian": ("pedestrian.moving", "pedestrian.standing")}
#: ``meta`` of the submission: the sensors Li-ViP3D++ uses.
SUBMISSION_META = dict(use_camera=True, use_lidar=True, use_radar=False, use_map=False, use_external=False)


def _submission_boxes(sample_token: str, lidar2global: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
                      labels: np.ndarray, class_names: Sequence[str], max_boxes: int) -> list[dict]:
    from pyquaternion import Quaternion

    order = np.argsort(-scores, kind="stable")[:max_boxes]
    rot, shift = lidar2global[:3, :3], lidar2global[:3, 3]
    out = []
    for i in order:
        x, y, z, w, l, h, yaw, vx, vy = (float(v) for v in boxes[i])
        name = class_names[int(labels[i])]
        if name not in DETECTION_NAME_OF_CLASS:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        box_rotation = rot @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        velocity = rot @ np.array([vx, vy, 0.0])
        moving, still = _ATTRIBUTES[name]
        out.append(dict(sample_token=sample_token,
                        translation=[float(v) for v in rot @ np.array([x, y, z]) + shift],
                        size=[w, l, h],
                        rotation=[float(v) for v in Quaternion(matrix=box_rotation, atol=1e-5, rtol=1e-5).elements],
                        velocity=[float(velocity[0]), float(velocity[1])],
                        detection_name=DETECTION_NAME_OF_CLASS[name], detection_score=float(scores[i]),
                        attribute_name=moving if math.hypot(vx, vy) > _MOVING_SPEED else still))
    return out


def submission(samples: Sequence[dict], class_names: Sequence[str] = CLASS_NAMES, max_boxes_per_sample: int = 500,
               meta: dict | None = None) -> dict:
    """Detections as the official nuScenes detection-submission dict (``{"meta", "results"}``).

    Args:
        samples: one dict per sample: ``sample_token``, ``ego_pose`` (4, 4) the frame's LiDAR ->
            global transform (`Frame.ego_pose`), ``boxes`` (N, 9) x, y, z, w, l, h, yaw, vx, vy in
            that LiDAR frame (m, rad, m/s; the model's output layout), ``scores`` (N,), ``labels``
            (N,) indices into `class_names`. Tensors or numpy arrays.
        class_names: the label names (livip3d's `CLASS_NAMES`, which are nuScenes detection names).
        max_boxes_per_sample: the devkit's limit (500): the highest scores are kept.
        meta: the submission's meta (default `SUBMISSION_META`).

    Returns:
        ``{"meta": ..., "results": {sample_token: [box, ...]}}`` with boxes in the global frame:
        translation (m), size [w, l, h] (m), rotation quaternion [w, x, y, z], velocity [vx, vy]
        (m/s), detection_name, detection_score, attribute_name (moving / still by speed > 0.2 m/s).
    """
    results = {}
    for sample in samples:
        arrays = {k: (v.detach().cpu().double().numpy() if isinstance(v, torch.Tensor) else np.asarray(v, dtype=np.float64))
                  for k, v in sample.items() if k in ("ego_pose", "boxes", "scores", "labels")}
        boxes = arrays["boxes"].reshape(-1, 9)
        results[sample["sample_token"]] = _submission_boxes(
            sample["sample_token"], arrays["ego_pose"], boxes, arrays["scores"].reshape(-1),
            arrays["labels"].reshape(-1).astype(np.int64), class_names, max_boxes_per_sample)
    return dict(meta=dict(SUBMISSION_META if meta is None else meta), results=results)


def write_submission(path: str | os.PathLike, samples: Sequence[dict], **kwargs) -> dict:
    """`submission` written as JSON to `path` (through a temporary file: an existing `path` is only
    replaced once the whole file is written). Returns the dict."""
    data = submission(samples, **kwargs)
    path = Path(path)
    temporary = path.with_name(path.name + ".partial")
    with open(temporary, "w") as handle:
        json.dump(data, handle)
    os.replace(temporary, path)
    return data


def detection_eval(dataroot: str | os.PathLike, version: str, result_path: str | os.PathLike, eval_set: str,
                   output_dir: str | os.PathLike | None = None, class_names: Sequence[str] = CLASS_NAMES,
                   nusc: Any = None) -> dict:
    """Scores a submission file with the devkit's own ``DetectionEval`` (config
    ``detection_cvpr_2019``: centre-distance matching at 0.5, 1, 2, 4 m, per-class range filters,
    boxes without LiDAR/radar points dropped).

    Args:
        dataroot, version: the nuScenes dataset (or pass an open ``NuScenes`` as `nusc`).
        result_path: the submission JSON (`write_submission`); it must list every sample of `eval_set`
            and hold at least one box (the devkit raises on an empty one; a ValueError here).
        eval_set: a devkit split (val, mini_val, ...) or a custom split of ``<version>/splits.json``.
        output_dir: where the devkit may write (its plots folder); default a temporary folder.
        class_names: the classes the model predicts: the ``livip3d`` figures average over those of
            them that have ground truth in `eval_set` (after the devkit's filters).

    Returns:
        dict with ``official``: the devkit's metrics over its 10 classes (``DetectionMetrics.serialize()``:
        mean_ap, nd_score, tp_errors, label_aps, ...; classes livip3d does not predict count as AP 0),
        ``livip3d``: mAP, NDS and the mean TP errors recomputed by the devkit's `DetectionMetrics`
        over those classes only (NaN when none has ground truth), ``gt_count``: ground-truth boxes
        per class after the devkit's filters, ``num_samples``, ``eval_set``.
    """
    import contextlib
    import io
    import tempfile

    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionMetrics
    from nuscenes.eval.detection.evaluate import DetectionEval

    if nusc is None:
        check_dataroot(dataroot, version)
        from nuscenes.nuscenes import NuScenes

        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    with open(result_path) as handle:
        if not any(json.load(handle).get("results", {}).values()):
            raise ValueError(f"the submission {str(result_path)!r} holds no box: the devkit's DetectionEval cannot "
                             "score it (mAP and NDS would be 0)")
    cfg = config_factory("detection_cvpr_2019")
    quiet = io.StringIO()  # the devkit's progress bars and prints
    with tempfile.TemporaryDirectory() as scratch, contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
        evaluator = DetectionEval(nusc, cfg, str(result_path), eval_set=eval_set,
                                  output_dir=str(output_dir or scratch), verbose=False)
        metrics, _ = evaluator.evaluate()
    gt_count = {name: 0 for name in cfg.class_names}
    for token in evaluator.gt_boxes.sample_tokens:
        for box in evaluator.gt_boxes[token]:
            gt_count[box.detection_name] = gt_count.get(box.detection_name, 0) + 1
    ours = [c for c in cfg.class_names if c in {DETECTION_NAME_OF_CLASS.get(n) for n in class_names} and gt_count[c]]
    subset_cfg = config_factory("detection_cvpr_2019")
    subset_cfg.class_names = ours
    subset = DetectionMetrics(subset_cfg)
    for name in ours:
        for dist_th in cfg.dist_ths:
            subset.add_label_ap(name, dist_th, metrics.get_label_ap(name, dist_th))
        for metric in TP_METRICS:
            subset.add_label_tp(name, metric, metrics.get_label_tp(name, metric))
    official = metrics.serialize()
    if not ours:
        return dict(official=official, livip3d=dict(classes=[], mAP=float("nan"), NDS=float("nan"), tp_errors={},
                                                    label_aps={}),
                    gt_count=gt_count, num_samples=len(evaluator.sample_tokens), eval_set=eval_set)
    return dict(official=official, gt_count=gt_count,
                livip3d=dict(classes=ours, mAP=float(subset.mean_ap), NDS=float(subset.nd_score),
                             tp_errors={k: float(v) for k, v in subset.tp_errors.items()},
                             label_aps={k: float(v) for k, v in subset.mean_dist_aps.items()}),
                num_samples=len(evaluator.sample_tokens), eval_set=eval_set)
