"""Checkpoints of `livip3d.train`: model, optimizer, step, configs, arguments and RNG state, and
the model rebuilt from one (`load_model`, used by `livip3d.evaluate` and `livip3d.visualize`).

File format (version 2): a 52-byte header, then the payload as written by `torch.save`:

    magic b"LVP3DCKP" | format version (uint32, little endian) | payload length in bytes (uint64)
    | SHA-256 of the payload (32 bytes) | payload

The payload holds only tensors and plain Python values (dict, list, tuple, str, int, float, bool,
None): the RNG states of numpy and Python's `random` are stored as tensors (`rng_state`). It is
read with ``torch.load(weights_only=True)``, which never runs code from the file; a file that needs
anything else is refused. The checksum is checked before anything is unpickled, so a corrupted,
truncated or empty file is refused with a one-line `CheckpointError` (a `ValueError`) naming the file.
Saving writes ``<name>.tmp``, flushes it to disk (fsync), renames it over the checkpoint and fsyncs
the folder, so a power loss leaves either the old or the new checkpoint, never a renamed-but-empty
one; `remove_stale_temporaries` deletes the ``.tmp`` an interrupted save left behind.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import pickle
import random
import struct
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..models import LiViP3D, ModelConfig

__all__ = ["rng_state", "set_rng_state", "save_checkpoint", "read_checkpoint", "model_from_checkpoint",
           "load_model", "remove_stale_temporaries", "CheckpointError", "CHECKPOINT_VERSION"]

#: Version of the payload layout (and of the file format around it).
CHECKPOINT_VERSION = 2
_MAGIC = b"LVP3DCKP"
_HEADER = struct.Struct("<8sIQ32s")  # magic, format version, payload length, sha256 of the payload
_TMP_SUFFIX = ".tmp"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: empty, truncated, corrupted, not a livip3d checkpoint,
    or holding objects other than tensors and plain values. The message is one line naming the file."""


def rng_state() -> dict:
    """The RNG states a run may consume: torch CPU (and every CUDA device), numpy's global
    generator and Python's `random`, as tensors and plain values (loadable with
    ``torch.load(weights_only=True)``)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = dict(torch=torch.get_rng_state(),
                 numpy=dict(kind=str(kind), keys=torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                            pos=int(pos), has_gauss=int(has_gauss), cached_gaussian=float(cached)),
                 python=dict(version=int(version), state=torch.tensor(internal, dtype=torch.int64),
                             gauss_next=None if gauss_next is None else float(gauss_next)))
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restores what `rng_state` returned."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform without directory handles (Windows): the rename is what it offers
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(path: str | os.PathLike, *, model: LiViP3D, optimizer: torch.optim.Optimizer, step: int,
                    config_name: str, scene_config: Any, args: dict, extra: dict | None = None) -> None:
    """Writes a checkpoint atomically and durably: ``<path>.tmp`` written and fsynced, renamed over
    `path` (`os.replace`), then the folder fsynced.

    Contents: ``version``, ``step`` (steps done), ``model`` (state_dict, with the gate schedule's
    step), ``optimizer`` (state_dict), ``config`` = {name, model (ModelConfig fields), scene
    (SceneConfig fields), backend}, ``args`` (the resolved training arguments), ``rng``
    (`rng_state`), plus `extra` (tensors and plain values only).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(version=CHECKPOINT_VERSION, step=int(step), model=model.state_dict(),
                   optimizer=optimizer.state_dict(),
                   config=dict(name=config_name, model=dataclasses.asdict(model.config),
                               scene=dataclasses.asdict(scene_config), backend=model.backend),
                   args=dict(args), rng=rng_state(), **(extra or {}))
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    body = buffer.getbuffer()
    header = _HEADER.pack(_MAGIC, CHECKPOINT_VERSION, len(body), hashlib.sha256(body).digest())
    tmp = path.with_name(path.name + _TMP_SUFFIX)
    with open(tmp, "wb") as handle:
        handle.write(header)
        handle.write(body)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Deletes the ``*.pt.tmp`` files an interrupted `save_checkpoint` left in `folder` (a run
    calls this when it starts); returns the paths removed."""
    folder = Path(folder)
    removed = []
    if folder.is_dir():
        for tmp in sorted(folder.glob("*.pt" + _TMP_SUFFIX)):
            if tmp.is_file():
                tmp.unlink(missing_ok=True)
                removed.append(tmp)
    return removed


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return (text.splitlines()[0] if text else type(error).__name__)[:300]


def _payload_bytes(path: Path) -> memoryview:
    """The verified payload of a checkpoint file (header, length and checksum checked)."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CheckpointError(f"cannot read checkpoint {path}: {error.strerror or error}") from None
    if not data:
        raise CheckpointError(f"{path} is empty (an interrupted save?), not a livip3d checkpoint")
    if len(data) < _HEADER.size or not data.startswith(_MAGIC):
        if data.startswith(_MAGIC):
            raise CheckpointError(f"{path} is truncated: {len(data)} bytes, shorter than the checkpoint header")
        if data[:4] == b"PK\x03\x04" or data[:1] == b"\x80":
            raise CheckpointError(f"{path} has no livip3d checksum header (a checkpoint of an older livip3d, "
                                  "or a plain torch.save file): refusing to load an unverified file")
        raise CheckpointError(f"{path} is not a livip3d checkpoint (unknown header)")
    _, version, length, digest = _HEADER.unpack_from(data)
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {version}; this livip3d reads "
                              f"version {CHECKPOINT_VERSION} only")
    body = memoryview(data)[_HEADER.size:]
    if len(body) != length:
        what = "truncated" if len(body) < length else "has trailing bytes"
        raise CheckpointError(f"{path} is {what}: {len(body)} payload bytes, the header says {length}")
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is corrupted: the SHA-256 of its payload does not match the one "
                              "in its header")
    return body


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """The dict `save_checkpoint` wrote, read with ``torch.load(weights_only=True)`` after its
    checksum is verified.

    Raises:
        FileNotFoundError: no such file. CheckpointError (a ValueError, one line naming the file): an
        empty, truncated, corrupted or foreign file, one holding objects other than tensors and plain
        values (refused, never unpickled), or not a livip3d.train checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    body = _payload_bytes(path)
    try:
        payload = torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(f"refusing to load {path}: it holds objects other than tensors and plain Python "
                              f"values, which could run code when unpickled ({_first_line(error)})") from None
    except Exception as error:  # noqa: BLE001 - a malformed payload: any error of the reader
        raise CheckpointError(f"{path}: unreadable checkpoint payload ({type(error).__name__}: "
                              f"{_first_line(error)})") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("model"), dict) \
            or not isinstance(payload.get("config"), dict):
        raise CheckpointError(f"{path} is not a livip3d.train checkpoint (no 'model' / 'config' entries)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} holds payload version {payload.get('version')!r}, "
                              f"expected {CHECKPOINT_VERSION}")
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
    """(model in eval mode on `device`, checkpoint dict) from a checkpoint file (`read_checkpoint`)."""
    payload = read_checkpoint(path)
    try:
        model = model_from_checkpoint(payload, backend)
    except (TypeError, RuntimeError, KeyError) as error:
        raise CheckpointError(f"{path}: its weights do not fit its model config ({type(error).__name__}: "
                              f"{_first_line(error)})") from None
    return model.to(device).eval(), payload
