"""Checkpoints of `livip3d.train`: model, optimizer, step, configs, arguments and RNG state, and
the model rebuilt from one (`load_model`, used by `livip3d.evaluate` and `livip3d.visualize`)."""
from __future__ import annotations

import dataclasses
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..models import LiViP3D, ModelConfig

__all__ = ["rng_state", "set_rng_state", "save_checkpoint", "read_checkpoint", "model_from_checkpoint",
           "load_model", "CHECKPOINT_VERSION"]

CHECKPOINT_VERSION = 1


def rng_state() -> dict:
    """The RNG states a run may consume: torch CPU (and every CUDA device), numpy's global
    generator and Python's `random`."""
    state = dict(torch=torch.get_rng_state(), numpy=np.random.get_state(), python=random.getstate())
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restores what `rng_state` returned."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, *, model: LiViP3D, optimizer: torch.optim.Optimizer, step: int,
                    config_name: str, scene_config: Any, args: dict, extra: dict | None = None) -> None:
    """Writes a checkpoint atomically (a temporary file renamed over `path`).

    Contents: ``version``, ``step`` (steps done), ``model`` (state_dict, with the gate schedule's
    step), ``optimizer`` (state_dict), ``config`` = {name, model (ModelConfig fields), scene
    (SceneConfig fields), backend}, ``args`` (the resolved training arguments), ``rng``
    (`rng_state`), plus `extra`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(version=CHECKPOINT_VERSION, step=int(step), model=model.state_dict(),
                   optimizer=optimizer.state_dict(),
                   config=dict(name=config_name, model=dataclasses.asdict(model.config),
                               scene=dataclasses.asdict(scene_config), backend=model.backend),
                   args=dict(args), rng=rng_state(), **(extra or {}))
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """The dict `save_checkpoint` wrote (numpy / Python RNG states included, so not
    ``weights_only``: load only checkpoints you trust).

    Raises:
        FileNotFoundError: no such file. ValueError: not a livip3d training checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(payload, dict) or "model" not in payload or "config" not in payload:
        raise ValueError(f"{path} is not a livip3d.train checkpoint (no 'model' / 'config' entries)")
    return payload


def model_from_checkpoint(payload: dict, backend: str | None = None) -> LiViP3D:
    """The `LiViP3D` of a checkpoint dict with its weights (on the CPU, in train mode as built);
    `backend` overrides the saved one."""
    fields = dict(payload["config"]["model"])
    for key, value in fields.items():
        if isinstance(value, list):
            fields[key] = tuple(value)
    model = LiViP3D(ModelConfig(**fields), backend=backend or payload["config"].get("backend", "fused"))
    model.load_state_dict(payload["model"])
    return model


def load_model(path: str | os.PathLike, backend: str | None = None,
               device: str | torch.device = "cpu") -> tuple[LiViP3D, dict]:
    """(model in eval mode on `device`, checkpoint dict) from a checkpoint file."""
    payload = read_checkpoint(path)
    model = model_from_checkpoint(payload, backend).to(device).eval()
    return model, payload
