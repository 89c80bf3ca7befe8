"""Checking and converting the per-sample prediction / ground-truth dicts of the metrics.

Every error names the offending argument as the caller wrote it, e.g.
``predictions[3]['trajs']``, with the expected and the actual shape.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch

__all__ = ["SamplePredictions", "SampleGroundTruth", "check_inputs"]

PREDICTION_KEYS = ("centers", "scores", "labels", "trajs", "traj_scores")
GROUND_TRUTH_KEYS = ("centers", "labels", "future", "future_valid")


@dataclass(frozen=True)
class SamplePredictions:
    """One sample's predictions as float64 / int64 numpy arrays (N agents, K modes, T steps)."""

    centers: np.ndarray  # (N, 2) m
    scores: np.ndarray  # (N,)
    labels: np.ndarray  # (N,) int64
    trajs: np.ndarray  # (N, K, T, 2) m, absolute
    traj_scores: np.ndarray  # (N, K)

    def subset(self, keep: np.ndarray) -> "SamplePredictions":
        return SamplePredictions(self.centers[keep], self.scores[keep], self.labels[keep],
                                 self.trajs[keep], self.traj_scores[keep])


@dataclass(frozen=True)
class SampleGroundTruth:
    """One sample's ground truth as numpy arrays (M agents, T steps)."""

    centers: np.ndarray  # (M, 2) m
    labels: np.ndarray  # (M,) int64
    future: np.ndarray  # (M, T, 2) m, absolute; 0 where not valid
    future_valid: np.ndarray  # (M, T) bool

    def subset(self, keep: np.ndarray) -> "SampleGroundTruth":
        return SampleGroundTruth(self.centers[keep], self.labels[keep], self.future[keep],
                                 self.future_valid[keep])


def _to_numpy(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name} must be a torch tensor or a numpy array, got {type(value).__name__}") from error


def _shape_text(shape: Sequence[Any]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def _array(value: Any, name: str, expected: Sequence[Any], kind: str) -> np.ndarray:
    """value as a numpy array of `kind` ('float', 'int', 'bool') with shape `expected`.

    `expected` holds ints (that size exactly) or strings (symbolic sizes, any value, for the
    message). An empty array (any shape with zero elements) is accepted when the first expected
    size is 0, so ``torch.zeros(0)`` stands for "no agents".
    """
    array = _to_numpy(value, name)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
        raise TypeError(f"{name} must hold numbers, got dtype {array.dtype}")
    if array.size == 0 and expected and expected[0] == 0 and all(isinstance(s, int) for s in expected):
        array = array.reshape(tuple(expected))
    shape_ok = array.ndim == len(expected) and all(
        not isinstance(want, int) or have == want for have, want in zip(array.shape, expected))
    if not shape_ok:
        raise ValueError(f"{name} must have shape {_shape_text(expected)}, got {_shape_text(array.shape)}")
    if kind == "float":
        if array.dtype == np.bool_:
            raise TypeError(f"{name} must be a float array, got dtype bool")
        return array.astype(np.float64, copy=False)
    if kind == "int":
        if not np.issubdtype(array.dtype, np.integer):
            raise TypeError(f"{name} must be an integer array (class labels), got dtype {array.dtype}")
        return array.astype(np.int64, copy=False)
    if array.dtype != np.bool_:
        if not np.issubdtype(array.dtype, np.integer) or not np.isin(array, (0, 1)).all():
            raise TypeError(f"{name} must be a bool array (or integers 0/1), got dtype {array.dtype}")
    return array.astype(bool, copy=False)


def _finite(array: np.ndarray, name: str, where: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(array)
    if where is not None:
        bad &= where
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} holds NaN or inf (first at index {index})")


def _get(sample: Mapping[str, Any], key: str, name: str) -> Any:
    if key not in sample:
        raise KeyError(f"{name} is missing the key {key!r} (it has {sorted(map(str, sample))})")
    return sample[key]


def check_predictions(sample: Any, name: str, num_modes: int, num_steps: int) -> SamplePredictions:
    if not isinstance(sample, Mapping):
        raise TypeError(f"{name} must be a dict with keys {PREDICTION_KEYS}, got {type(sample).__name__}")
    raw_centers = _to_numpy(_get(sample, "centers", name), f"{name}['centers']")
    num = 0 if raw_centers.size == 0 else (raw_centers.shape[0] if raw_centers.ndim else -1)
    centers = _array(raw_centers, f"{name}['centers']", (num if num >= 0 else "N", 2), "float")
    scores = _array(_get(sample, "scores", name), f"{name}['scores']", (num,), "float")
    labels = _array(_get(sample, "labels", name), f"{name}['labels']", (num,), "int")
    raw_trajs = _to_numpy(_get(sample, "trajs", name), f"{name}['trajs']")
    if num == 0:
        modes = num_modes
    elif raw_trajs.ndim == 4:
        modes = raw_trajs.shape[1]
    else:
        raise ValueError(f"{name}['trajs'] must have shape (N={num}, K, T={num_steps}, 2), "
                         f"got {_shape_text(raw_trajs.shape)}")
    if modes < num_modes:
        raise ValueError(f"{name}['trajs'] has K={modes} modes, fewer than num_modes={num_modes}")
    if num and raw_trajs.shape[2] != num_steps:
        raise ValueError(f"{name}['trajs'] has T={raw_trajs.shape[2]} steps, expected num_steps={num_steps} "
                         f"(the length of ground_truth future)")
    trajs = _array(raw_trajs, f"{name}['trajs']", (num, modes, num_steps, 2), "float")
    traj_scores = _array(_get(sample, "traj_scores", name), f"{name}['traj_scores']", (num, modes), "float")
    for array, key in ((centers, "centers"), (scores, "scores"), (trajs, "trajs"), (traj_scores, "traj_scores")):
        _finite(array, f"{name}[{key!r}]")
    return SamplePredictions(centers, scores, labels, trajs, traj_scores)


def check_ground_truth(sample: Any, name: str, num_steps: int) -> SampleGroundTruth:
    if not isinstance(sample, Mapping):
        raise TypeError(f"{name} must be a dict with keys {GROUND_TRUTH_KEYS}, got {type(sample).__name__}")
    raw_centers = _to_numpy(_get(sample, "centers", name), f"{name}['centers']")
    num = 0 if raw_centers.size == 0 else (raw_centers.shape[0] if raw_centers.ndim else -1)
    centers = _array(raw_centers, f"{name}['centers']", (num if num >= 0 else "M", 2), "float")
    labels = _array(_get(sample, "labels", name), f"{name}['labels']", (num,), "int")
    raw_future = _to_numpy(_get(sample, "future", name), f"{name}['future']")
    if num and raw_future.ndim == 3 and raw_future.shape[1] != num_steps:
        raise ValueError(f"{name}['future'] has T={raw_future.shape[1]} steps, expected num_steps={num_steps}")
    future = _array(raw_future, f"{name}['future']", (num, num_steps, 2), "float")
    future_valid = _array(_get(sample, "future_valid", name), f"{name}['future_valid']", (num, num_steps), "bool")
    _finite(centers, f"{name}['centers']")
    # Invalid steps may hold anything (NaN is a common filler); valid ones must be finite.
    _finite(future, f"{name}['future']", where=future_valid[..., None])
    future = np.where(future_valid[..., None], future, 0.0)
    return SampleGroundTruth(centers, labels, future, future_valid)


def check_inputs(predictions: Any, ground_truth: Any, num_modes: int,
                 num_steps: int) -> tuple[list[SamplePredictions], list[SampleGroundTruth]]:
    """Validate both lists; returns them converted, sample by sample."""
    for value, name in ((predictions, "predictions"), (ground_truth, "ground_truth")):
        if isinstance(value, Mapping) or not isinstance(value, Sequence):
            raise TypeError(f"{name} must be a list over samples of dicts, got {type(value).__name__}")
    if len(predictions) != len(ground_truth):
        raise ValueError(f"predictions has {len(predictions)} samples but ground_truth has {len(ground_truth)}")
    if int(num_modes) != num_modes or num_modes < 1:
        raise ValueError(f"num_modes must be a positive integer, got {num_modes}")
    if int(num_steps) != num_steps or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps}")
    preds = [check_predictions(p, f"predictions[{i}]", int(num_modes), int(num_steps))
             for i, p in enumerate(predictions)]
    gts = [check_ground_truth(g, f"ground_truth[{i}]", int(num_steps)) for i, g in enumerate(ground_truth)]
    return preds, gts
