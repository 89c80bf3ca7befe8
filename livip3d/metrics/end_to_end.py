"""End-to-end perception-and-prediction metrics of Li-ViP3D++ (docs/design.md §12.8; the paper's table: §14).

Definitions follow docs/design.md §12.8; where it is silent they follow the evaluators published with ViP3D
(``tools/prediction_eval.py``) and Li-ViP3D++ (``tools/prediction_eval_advanced.py``), and
nuScenes detection eval for mAP. The full list is in :func:`end_to_end_metrics`.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

from .assignment import bounded_assignment
from .detection import average_precision, greedy_center_matches
from .inputs import SampleGroundTruth, SamplePredictions, check_inputs

__all__ = ["end_to_end_metrics", "METRIC_NAMES"]

METRIC_NAMES = ("minADE", "minFDE", "MR", "EPA", "precision", "recall", "fp_ratio", "mAP")


@dataclass
class _Counts:
    """Sums over samples of one class (or of all classes)."""

    num_pred: int = 0  # predictions in range with score ≥ score_threshold
    num_gt: int = 0  # ground truths in range
    num_gt_final: int = 0  # ... of which the last future step is valid (EPA denominator)
    tp: int = 0  # matched predictions (= matched ground truths)
    hits: int = 0  # matched, last step valid, minFDE ≤ miss_threshold
    misses: int = 0  # matched, last step valid, minFDE > miss_threshold
    ade_count: int = 0  # matched with at least one valid future step
    ade_sum: float = 0.0
    fde_count: int = 0  # matched with the last step valid (= hits + misses)
    fde_sum: float = 0.0

    def __iadd__(self, other: "_Counts") -> "_Counts":
        for field in fields(self):
            setattr(self, field.name, getattr(self, field.name) + getattr(other, field.name))
        return self

    @property
    def fp(self) -> int:
        return self.num_pred - self.tp

    def as_dict(self) -> dict[str, float]:
        out = {field.name: getattr(self, field.name) for field in fields(self)}
        out["fp"] = self.fp
        return out


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator) / float(denominator) if denominator else float("nan")


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if not np.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _match_class(pred: SamplePredictions, gt: SampleGroundTruth, num_modes: int,
                 match_threshold: float, miss_threshold: float) -> _Counts:
    """Counts of one class in one sample (pred and gt already restricted to that class)."""
    counts = _Counts(num_pred=len(pred.centers), num_gt=len(gt.centers),
                     num_gt_final=int(gt.future_valid[:, -1].sum()) if len(gt.centers) else 0)
    if not len(pred.centers) or not len(gt.centers):
        return counts
    distance = np.linalg.norm(pred.centers[:, None, :] - gt.centers[None, :, :], axis=-1)
    pred_index, gt_index = bounded_assignment(distance, match_threshold)
    counts.tp = len(pred_index)
    if not counts.tp:
        return counts
    # The num_modes most likely modes (equal mode scores: lower mode index first).
    modes = np.argsort(-pred.traj_scores[pred_index], axis=1, kind="stable")[:, :num_modes]
    trajs = np.take_along_axis(pred.trajs[pred_index], modes[:, :, None, None], axis=1)  # (P, K, T, 2)
    future = gt.future[gt_index]  # (P, T, 2)
    valid = gt.future_valid[gt_index]  # (P, T)
    error = np.linalg.norm(trajs - future[:, None], axis=-1)  # (P, K, T)
    num_valid = valid.sum(axis=1)
    with_steps = num_valid > 0
    ade = (error * valid[:, None, :]).sum(axis=-1) / np.maximum(num_valid, 1)[:, None]
    min_ade = ade.min(axis=1)[with_steps]
    final = valid[:, -1]
    min_fde = error[:, :, -1].min(axis=1)[final]
    counts.ade_count = int(with_steps.sum())
    counts.ade_sum = float(min_ade.sum())
    counts.fde_count = int(final.sum())
    counts.fde_sum = float(min_fde.sum())
    counts.hits = int((min_fde <= miss_threshold).sum())
    counts.misses = counts.fde_count - counts.hits
    return counts


def _summary(counts: _Counts, ap: Mapping[float, float], fp_penalty: float, clip_epa: bool) -> dict[str, Any]:
    epa = _ratio(counts.hits - fp_penalty * counts.fp, counts.num_gt_final)
    if clip_epa and not np.isnan(epa):
        epa = max(epa, 0.0)
    return {
        "minADE": _ratio(counts.ade_sum, counts.ade_count),
        "minFDE": _ratio(counts.fde_sum, counts.fde_count),
        "MR": _ratio(counts.misses, counts.fde_count),
        "EPA": epa,
        "precision": _ratio(counts.tp, counts.num_pred),
        "recall": _ratio(counts.tp, counts.num_gt),
        "fp_ratio": _ratio(counts.fp, counts.num_pred),
        "mAP": _nanmean(list(ap.values())),
        "AP": dict(ap),
        "counts": counts.as_dict(),
    }


def _class_names(class_names: Sequence[str] | Mapping[int, str] | None,
                 preds: list[SamplePredictions], gts: list[SampleGroundTruth]) -> dict[int, Any]:
    """label -> key of per_class, in label order."""
    if class_names is None:
        labels = set()
        for sample in (*preds, *gts):
            labels.update(int(label) for label in sample.labels)
        return {label: label for label in sorted(labels)}
    if isinstance(class_names, Mapping):
        names = {int(label): name for label, name in class_names.items()}
    elif isinstance(class_names, Sequence) and not isinstance(class_names, str):
        names = dict(enumerate(class_names))
    else:
        raise TypeError(f"class_names must be a sequence of names (indexed by label) or a dict label -> name, "
                        f"got {type(class_names).__name__}")
    for samples, what in ((preds, "predictions"), (gts, "ground_truth")):
        for i, sample in enumerate(samples):
            unknown = sorted(set(int(label) for label in sample.labels) - set(names))
            if unknown:
                raise ValueError(f"{what}[{i}]['labels'] holds labels {unknown} that class_names does not name "
                                 f"(it names {sorted(names)})")
    return dict(sorted(names.items()))


def end_to_end_metrics(
    predictions: Sequence[Mapping[str, Any]],
    ground_truth: Sequence[Mapping[str, Any]],
    *,
    match_threshold: float = 2.0,
    miss_threshold: float = 2.0,
    fp_penalty: float = 0.5,
    clip_epa: bool = True,
    max_distance: float | None = 50.0,
    score_threshold: float = 0.0,
    num_modes: int = 6,
    num_steps: int = 12,
    ap_thresholds: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
    class_names: Sequence[str] | Mapping[int, str] | None = None,
) -> dict[str, Any]:
    """Trajectory, end-to-end and detection metrics over a set of samples (frames).

    Inputs (per sample; torch tensors on any device or numpy arrays; N predicted agents, M ground
    truths, K ≥ num_modes modes, T = num_steps future steps of 0.5 s; all xy in metres in the
    sample's ego frame, ego at the origin):

    * ``predictions[i]``: ``centers`` (N, 2) current position; ``scores`` (N,) detection
      confidence; ``labels`` (N,) int class; ``trajs`` (N, K, T, 2) absolute future positions;
      ``traj_scores`` (N, K) mode scores (logits or probabilities: only their order is used).
    * ``ground_truth[i]``: ``centers`` (M, 2); ``labels`` (M,) int; ``future`` (M, T, 2) absolute
      future positions; ``future_valid`` (M, T) bool (integers 0/1 accepted). ``future`` may hold
      anything (e.g. NaN) where ``future_valid`` is False; everything else must be finite.
      An empty sample may use zero-size arrays of any shape (e.g. ``torch.zeros(0)``).

    Pipeline (same for every sample):

    1. Range: predictions and ground truths whose centre is farther than ``max_distance`` from the
       ego (the origin) are dropped (§12.8: agents within 50 m; None keeps all).
    2. mAP (nuScenes-style, §12.8): per class and per centre-distance threshold in
       ``ap_thresholds`` (nuScenes' 0.5, 1, 2, 4 m), all in-range predictions (no score
       threshold) are matched greedily by decreasing score to the nearest free ground truth of
       the same class and sample with distance strictly below the threshold; AP is nuScenes'
       ``calc_ap`` (101 recall levels, min recall 0.1, min precision 0.1; see
       :func:`~livip3d.metrics.detection.average_precision`). A class's ``mAP`` is the mean AP
       over the thresholds; the top-level ``mAP`` (and ``AP[t]``) is the mean over classes that
       have at least one ground truth.
    3. Matching at the current step (§12.8): predictions with ``score >= score_threshold`` are
       matched one-to-one to ground truths of the same label by centre distance with an optimal
       (Hungarian) assignment that only pairs agents at most ``match_threshold`` m apart (≤,
       inclusive, as the public evaluators): the largest number of pairs, then the least total
       distance. Scores play no part here. With exactly tied distances the chosen pairs depend on
       the input order. Matched predictions are true positives (TP); the others are false
       positives (FP); unmatched ground truths are misses.
    4. Trajectories of each matched pair, over the ``num_modes`` modes with the highest
       ``traj_scores`` (ties: lower mode index): ADE_k = mean over the valid future steps of the
       L2 error of mode k, minADE = min_k ADE_k (agents with no valid step are skipped); if the
       last step (T − 1) is valid, minFDE = min_k (L2 error at the last step) (min over modes
       separately from minADE), and the agent is a *hit* when minFDE ≤ ``miss_threshold``, a
       *miss* otherwise. Agents whose last step is not valid have no minFDE and are neither.

    Metrics (pooled counts over all samples; each class alone in ``per_class``):

    * ``minADE``, ``minFDE``: means over the matched agents that have them (metres).
    * ``MR``: misses / matched agents with a valid last step.
    * ``EPA`` (ViP3D): (hits − ``fp_penalty`` · FP) / ground truths whose last step is valid,
      clipped at 0 when ``clip_epa`` (as both public evaluators do). FP counts every unmatched
      prediction, also in samples without ground truth (the public evaluators skip those).
    * ``precision`` = TP / predictions, ``fp_ratio`` = FP / predictions = 1 − precision (the
      paper's table satisfies FP ratio + Precision = 1), ``recall`` = TP / ground truths (all
      in-range ground truths, whatever their future; the Li-ViP3D++ evaluator instead reports
      hits / ground truths as "Recall").
    * ``mAP``: as in step 2; ``AP``: {threshold: mean AP over classes}.

    Undefined values: any ratio whose denominator is zero is NaN (never 0, which would read as
    perfect for errors): no predictions → precision and fp_ratio NaN (recall 0 if there are
    ground truths, EPA 0, mAP 0); no ground truth → recall, EPA and mAP NaN (precision 0 and
    fp_ratio 1 if there are predictions); no matched agent with valid future → minADE, minFDE,
    MR NaN. A class with no ground truth has mAP NaN and is left out of the top-level mean.

    Args:
        predictions, ground_truth: lists of the same length, one dict per sample (see above).
        match_threshold: centre distance (m) for a prediction to match a ground truth.
        miss_threshold: minFDE (m) above which a matched agent is a miss.
        fp_penalty: α of EPA.
        clip_epa: clip EPA (overall and per class) at 0.
        max_distance: evaluation radius around the ego (m), or None for no limit.
        score_threshold: predictions scoring below it are dropped before matching (not for mAP);
            0.0 keeps all, since the tracker's outputs are already thresholded (§12.8).
        num_modes: K of minADE_K / minFDE_K (K = 6, §12.8).
        num_steps: T, the future steps expected in ``trajs`` and ``future`` (12, §12.8).
        ap_thresholds: centre-distance thresholds (m) of mAP.
        class_names: names for ``per_class``: a sequence indexed by label or a dict label -> name;
            every label must be named, and every named class is reported (NaN where it has no
            data). Default: the labels that occur, as ints.

    Returns:
        dict with float ``minADE``, ``minFDE``, ``MR``, ``EPA``, ``precision``, ``recall``,
        ``fp_ratio``, ``mAP``; ``AP`` {threshold: float}; ``counts`` (num_pred, num_gt,
        num_gt_final, tp, fp, hits, misses, ade_count, ade_sum, fde_count, fde_sum); and
        ``per_class``: {class name or label: dict of the same keys for that class alone}.

    Raises:
        TypeError, ValueError, KeyError: naming the argument, e.g. ``predictions[2]['trajs']``,
        for lists of different lengths, missing keys, wrong shapes, K of ``traj_scores`` ≠ K of
        ``trajs``, K < num_modes, T ≠ num_steps, NaN or inf, non-integer labels, unknown labels.
    """
    preds, gts = check_inputs(predictions, ground_truth, num_modes, num_steps)
    thresholds = tuple(float(t) for t in ap_thresholds)
    if not thresholds or any(not t > 0 for t in thresholds):
        raise ValueError(f"ap_thresholds must be a non-empty list of positive distances, got {tuple(ap_thresholds)}")
    for value, name in ((match_threshold, "match_threshold"), (miss_threshold, "miss_threshold")):
        if not value >= 0:
            raise ValueError(f"{name} must be a non-negative distance in metres, got {value}")
    if max_distance is not None:
        keep = [np.linalg.norm(p.centers, axis=1) <= max_distance for p in preds]
        preds = [p.subset(k) for p, k in zip(preds, keep)]
        gts = [g.subset(np.linalg.norm(g.centers, axis=1) <= max_distance) for g in gts]
    names = _class_names(class_names, preds, gts)

    total = _Counts()
    per_class: dict[Any, dict[str, Any]] = {}
    class_ap: dict[Any, dict[float, float]] = {}
    for label, name in names.items():
        counts = _Counts()
        ap_scores: dict[float, list[np.ndarray]] = {t: [] for t in thresholds}
        ap_tp: dict[float, list[np.ndarray]] = {t: [] for t in thresholds}
        num_gt = 0
        for pred, gt in zip(preds, gts):
            pred_c = pred.subset(pred.labels == label)
            gt_c = gt.subset(gt.labels == label)
            num_gt += len(gt_c.centers)
            for t in thresholds:
                ap_scores[t].append(pred_c.scores)
                ap_tp[t].append(greedy_center_matches(pred_c.centers, pred_c.scores, gt_c.centers, t))
            confident = pred_c.subset(pred_c.scores >= score_threshold)
            counts += _match_class(confident, gt_c, int(num_modes), match_threshold, miss_threshold)
        ap = {t: average_precision(np.concatenate(ap_scores[t]), np.concatenate(ap_tp[t]), num_gt)
              for t in thresholds}
        class_ap[name] = ap
        per_class[name] = _summary(counts, ap, fp_penalty, clip_epa)
        total += counts

    mean_ap = {t: _nanmean([class_ap[name][t] for name in class_ap]) for t in thresholds}
    # mean over thresholds of the mean over classes = mean over classes of the per-class mAP.
    result = _summary(total, mean_ap, fp_penalty, clip_epa)
    result["per_class"] = per_class
    return result
