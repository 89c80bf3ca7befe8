"""nuScenes-style centre-distance average precision (nuScenes detection eval, `accumulate` and
`calc_ap`), for one class, on numpy arrays."""
from __future__ import annotations

import numpy as np

__all__ = ["greedy_center_matches", "average_precision"]


def greedy_center_matches(centers: np.ndarray, scores: np.ndarray, gt_centers: np.ndarray,
                          threshold: float) -> np.ndarray:
    """True-positive flags of one sample's predictions of one class, nuScenes rule.

    Predictions are visited by decreasing score (equal scores: lower index first); each takes the
    nearest ground truth not yet taken (equal distances: lower index first) if its centre
    distance is strictly below `threshold` metres.

    Args:
        centers: (N, 2) predicted xy, metres. scores: (N,). gt_centers: (M, 2) metres.
    Returns:
        (N,) bool, in the input order.
    """
    tp = np.zeros(len(centers), dtype=bool)
    if len(centers) == 0 or len(gt_centers) == 0:
        return tp
    distance = np.linalg.norm(centers[:, None, :] - gt_centers[None, :, :], axis=-1)
    taken = np.zeros(len(gt_centers), dtype=bool)
    for index in np.argsort(-scores, kind="stable"):
        candidates = np.where(taken, np.inf, distance[index])
        nearest = int(np.argmin(candidates))
        if candidates[nearest] < threshold:
            tp[index] = True
            taken[nearest] = True
    return tp


def average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int,
                      min_recall: float = 0.1, min_precision: float = 0.1) -> float:
    """nuScenes AP of one class at one distance threshold.

    Predictions (pooled over samples) are ranked by decreasing score (stable: equal scores keep
    the given order); cumulative precision is linearly interpolated at the 101 recall levels
    0, 0.01, ..., 1 with ``np.interp`` (0 past the highest recall reached; no monotone envelope,
    as in nuScenes, so a false positive ranked after the last true positive still lowers the
    r = 1 level when full recall is reached); levels with recall ≤ min_recall are dropped, and
    AP = mean(max(precision − min_precision, 0)) / (1 − min_precision).

    Returns:
        AP in [0, 1]; 0.0 when there are ground truths but no predictions; NaN when num_gt == 0.
    """
    if num_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    hits = np.asarray(tp, dtype=np.float64)[order]
    cum_tp = np.cumsum(hits)
    cum_fp = np.cumsum(1.0 - hits)
    precision = cum_tp / np.maximum(cum_tp + cum_fp, np.finfo(np.float64).eps)
    recall = cum_tp / float(num_gt)
    levels = np.linspace(0.0, 1.0, 101)
    precision = np.interp(levels, recall, precision, right=0.0)
    precision = precision[round(100 * min_recall) + 1:] - min_precision
    precision[precision < 0] = 0.0
    return float(np.mean(precision)) / (1.0 - min_precision)
