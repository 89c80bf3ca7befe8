"""Data sources: the synthetic scenes (tests, benchmarks, CPU training) and nuScenes through the
nuscenes-devkit (`NuScenesClips`; the devkit is imported only when a nuScenes dataset is opened)."""
from .device_prefetch import FramePrefetcher
from .nuscenes import NuScenesClip, NuScenesClips, collate_clips
from .scenes import CAMERA_NAMES, CLASS_NAMES, Clip, Frame, Scene, SceneConfig, clip, make_scene, paper_config, tiny_config
from .synthetic import synthetic_lidar
