"""Which synthetic scene each training step and each evaluation index reads.

Training and evaluation seeds are disjoint by construction: training scenes use seeds in
``[0, EVAL_SEED_BASE)``, held-out (evaluation / visualization) scenes use ``EVAL_SEED_BASE + i``.
"""
from __future__ import annotations

from ..data.scenes import SceneConfig, paper_config, tiny_config

__all__ = ["EVAL_SEED_BASE", "train_scene_seed", "eval_scene_seed", "scene_config"]

#: First seed of the held-out scenes; every training seed is below it.
EVAL_SEED_BASE = 1_000_000_000
_STRIDE = 1_000_003  # a prime: different run seeds walk through different scenes


def train_scene_seed(run_seed: int, step: int, rank: int = 0, world_size: int = 1) -> int:
    """Seed of the training scene that `rank` of `world_size` reads at `step` (0-based) of a run
    seeded with `run_seed`: scene index ``step * world_size + rank`` (so ranks shard the scenes
    and the whole run reads the same scenes whatever the number of processes per step index),
    always in ``[0, EVAL_SEED_BASE)``."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
    index = step * world_size + rank
    return (run_seed * _STRIDE + index) % EVAL_SEED_BASE


def eval_scene_seed(index: int) -> int:
    """Seed of held-out scene `index` (>= 0): ``EVAL_SEED_BASE + index``, never a training seed."""
    if index < 0:
        raise ValueError(f"held-out scene index must be >= 0, got {index}")
    return EVAL_SEED_BASE + index


def scene_config(name: str) -> SceneConfig:
    """The synthetic scene config that goes with model config `name` ("tiny" or "paper")."""
    configs = {"tiny": tiny_config, "paper": paper_config}
    if name not in configs:
        raise ValueError(f"config must be one of {tuple(configs)}, got {name!r}")
    return configs[name]()
