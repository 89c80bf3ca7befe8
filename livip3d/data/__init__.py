"""Synthetic data sources for tests and benchmarks."""
from .scenes import CAMERA_NAMES, CLASS_NAMES, Clip, Frame, Scene, SceneConfig, clip, make_scene, paper_config, tiny_config
from .synthetic import synthetic_lidar
