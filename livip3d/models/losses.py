"""Training targets and losses (docs/design.md §12.7): Hungarian matching of the learned queries, persistent
assignments of the track queries, focal classification, L1 box and min-over-K trajectory losses
on every decoder layer."""
from __future__ import annotations

import functools
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..metrics.assignment import linear_sum_assignment
from .decoder import encode_boxes, range_corner_extent
from .tracking import from_host

__all__ = ["assign_queries", "sigmoid_focal_loss", "trajectory_loss", "LossWeights", "frame_loss", "clip_loss",
           "metric_box_code"]

#: Per-entry weights of the L1 box loss on the 10-number box code (DETR3D: velocities 0.2).
BOX_CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
#: Entries of the box code that are centres (cx, cy, cz), normalized to [0, 1] over the range.
_CENTRE_ENTRIES = (0, 1, 4)


def metric_box_code(code: torch.Tensor, pc_range: Sequence[float]) -> torch.Tensor:
    """(..., 10) box code with its centres (cx, cy, cz) in metres instead of [0, 1] over the range:
    the space of the L1 box loss and of the matching cost (DETR3D regresses centres in metres).

    On the normalized code a 1 m centre error costs 1 / 102.4 of what a 1 m velocity error or a
    doubled box length costs, so neither the loss nor the Hungarian matching would care where a
    box is; in metres the centre terms dominate the box loss, as they must for detection."""
    scale, offset = _metric_scale_offset(tuple(float(v) for v in pc_range), code.shape[-1], code.dtype, code.device)
    return code * scale + offset


@functools.lru_cache(maxsize=64)
def _metric_scale_offset(pc_range: tuple[float, ...], width: int, dtype: torch.dtype,
                         device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """`metric_box_code`'s per-entry scale (the range's extent on the centres, else 1) and offset
    (its low corner on the centres, else 0), made once per range, width, dtype and device: a
    host-to-device copy per call would be a host sync per call on a GPU."""
    low, extent = range_corner_extent(pc_range, dtype, torch.device("cpu"))
    scale = torch.ones(width, dtype=dtype)
    offset = torch.zeros(width, dtype=dtype)
    scale[list(_CENTRE_ENTRIES)] = extent
    offset[list(_CENTRE_ENTRIES)] = low
    return scale.to(device), offset.to(device)


@functools.lru_cache(maxsize=16)
def _box_code_weights(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """`BOX_CODE_WEIGHTS` as a tensor, made once per dtype and device (no copy per call)."""
    return torch.tensor(BOX_CODE_WEIGHTS, dtype=dtype).to(device)


def assign_queries(cls_logits: torch.Tensor, box_code: torch.Tensor, track_gt_ids: torch.Tensor,
                   gt_boxes: torch.Tensor, gt_labels: torch.Tensor, gt_track_ids: torch.Tensor,
                   pc_range: Sequence[float], box_weight: float = 0.25) -> torch.Tensor:
    """The ground-truth agent of each decoder query in one frame.

    The first T queries are tracks: each keeps its ground-truth track id (MOTR) and gets that
    agent's row if it is annotated in this frame. The learned queries are matched one to one to the
    remaining agents by the Hungarian method, cost = -p(gt class) + box_weight * L1(box code), the
    L1 over the box code with centres in metres (`metric_box_code`), weighted as the box loss;
    box_weight 0.25 is DETR3D's (its box loss weight).

    Args:
        cls_logits: (Nq, C), box_code: (Nq, 10): the last decoder layer's outputs.
        track_gt_ids: (T,) the tracks' assigned ground-truth ids (-1: none).
        gt_boxes (M, 9), gt_labels (M,), gt_track_ids (M,): the frame's ground truth.
    Returns: (Nq,) int64 row of the matched agent in the ground truth, -1 for none.
    """
    num_query, num_tracks = cls_logits.shape[0], track_gt_ids.shape[0]
    device = cls_logits.device
    gt_index = torch.full((num_query,), -1, dtype=torch.int64, device=device)
    num_gt = gt_boxes.shape[0]
    if num_gt == 0:
        return gt_index
    # Tracks, all at once (no host sync): each keeps the first ground-truth row with its id.
    same = (track_gt_ids[:, None] == gt_track_ids[None, :]) & (track_gt_ids[:, None] >= 0)  # (T, M)
    first = same.to(torch.uint8).argmax(dim=1)  # the first hit (argmax returns the first maximum)
    gt_index[:num_tracks] = torch.where(same.any(dim=1), first, -1)
    taken = (same & (torch.arange(num_gt, device=device)[None, :] == first[:, None])).any(dim=0)
    free = (~taken).nonzero().squeeze(1)  # a host sync: the matching below runs on the host anyway
    if free.numel() == 0 or num_query == num_tracks:
        return gt_index
    with torch.no_grad():
        probs = torch.sigmoid(cls_logits[num_tracks:].float())  # (Nl, C)
        target = metric_box_code(encode_boxes(gt_boxes[free].float(), pc_range), pc_range)  # (F, 10)
        predicted = metric_box_code(box_code[num_tracks:].float(), pc_range)
        l1 = (torch.abs(predicted[:, None] - target[None]) * _box_code_weights(target.dtype, device)).sum(-1)
        cost = -probs[:, gt_labels[free]] + box_weight * l1
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    pairs = from_host(torch.from_numpy(np.stack([np.asarray(rows, dtype=np.int64),
                                                 np.asarray(cols, dtype=np.int64)])), device)  # one copy for both
    gt_index[num_tracks + pairs[0]] = free[pairs[1]]
    return gt_index


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Sum over all entries of the sigmoid focal loss (RetinaNet); logits and 0/1 targets of one
    shape ((N, C), or (layers, N, C))."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * (1 - p_t) ** gamma * ce).sum()


def trajectory_loss(trajectories: torch.Tensor, mode_logits: torch.Tensor, future: torch.Tensor,
                    future_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Min-over-K trajectory loss: the mode of least mean L2 to the ground truth over the valid steps
    gets an L1 loss (mean over valid steps and xy), and the mode logits a cross entropy toward it.

    Args: trajectories (A, K, T, 2) m, mode_logits (A, K), future (A, T, 2) m, future_valid (A, T)
    bool, all in one frame. Agents without a valid step add nothing (their rows are masked, not
    selected: no host sync; whatever they hold, NaN included, reaches neither loss nor gradient).
    Returns: (regression sum over agents, classification sum over agents).
    """
    has_future = future_valid.any(dim=1)  # (A,)
    trajectories = torch.where(has_future[:, None, None, None], trajectories, 0)
    mode_logits = torch.where(has_future[:, None], mode_logits, 0)
    future = torch.where(future_valid[..., None], future, 0)  # an invalid step's value is never read
    valid = future_valid.to(trajectories.dtype)
    steps = valid.sum(dim=1).clamp(min=1)
    l2 = torch.linalg.vector_norm(trajectories - future[:, None], dim=-1)  # (A, K, T)
    ade = (l2 * valid[:, None]).sum(-1) / steps[:, None]
    best = ade.detach().argmin(dim=1)
    chosen = trajectories[torch.arange(best.shape[0], device=best.device), best]  # (A, T, 2)
    regression = ((chosen - future).abs().sum(-1) * valid).sum(-1) / (2 * steps)  # 0 without a valid step
    mode = torch.where(has_future, F.cross_entropy(mode_logits, best, reduction="none"), 0)
    return regression.sum(), mode.sum()


class LossWeights:
    """Weights of the loss terms (DETR3D: classification 2, box 0.25)."""

    def __init__(self, classification: float = 2.0, box: float = 0.25, trajectory: float = 0.5,
                 mode: float = 0.5) -> None:
        self.classification, self.box, self.trajectory, self.mode = classification, box, trajectory, mode


def frame_loss(output: dict, frame, pc_range: Sequence[float], weights: LossWeights | None = None) -> dict:
    """Losses of one frame from `LiViP3D`'s output dict (with ``gt_index``) and its `Frame`.

    Classification and box losses on every decoder layer (auxiliary losses; the box L1 on the code
    with centres in metres, `metric_box_code`), normalized by the
    number of matched queries; the trajectory losses on the matched queries' predicted trajectories
    relative to the predicted centre against the ground-truth future relative to the true centre.
    Returns a dict of scalar tensors: classification, box, trajectory, mode, total.
    """
    weights = weights or LossWeights()
    gt_index = output["gt_index"]
    matched = (gt_index >= 0).nonzero().squeeze(1)  # the one host sync: integer indexing below
    rows = gt_index[matched]
    num_matched = max(matched.numel(), 1)
    cls_logits, box_code = output["cls_logits"], output["box_code"]  # (layers, Nq, C), (layers, Nq, 10)
    targets = torch.zeros_like(cls_logits[0])
    targets.index_put_((matched, frame.labels[rows]), targets.new_ones(()))  # a device 1: no copy from the host
    box_target = metric_box_code(encode_boxes(frame.boxes[rows].to(box_code.dtype), pc_range), pc_range)
    code_weights = _box_code_weights(box_code.dtype, box_code.device)
    # every layer at once (one set of kernels, not one per layer: the step is bound by its launches)
    classification = sigmoid_focal_loss(cls_logits, targets.expand_as(cls_logits)) / num_matched
    box = (torch.abs(metric_box_code(box_code[:, matched], pc_range) - box_target) * code_weights).sum() / num_matched
    # relative to the agent (prediction: the detected centre; truth: the annotated one), so that
    # trajectory errors are not box errors
    future = frame.future[rows].to(box_code.dtype) - frame.boxes[rows, None, :2].to(box_code.dtype)
    regression, mode = trajectory_loss(output["relative_trajectories"][matched], output["mode_logits"][matched],
                                       future, frame.future_valid[rows])
    regression, mode = regression / num_matched, mode / num_matched
    total = (weights.classification * classification + weights.box * box + weights.trajectory * regression
             + weights.mode * mode)
    return dict(classification=classification, box=box, trajectory=regression, mode=mode, total=total)


def clip_loss(outputs: Sequence[dict], frames: Sequence, pc_range: Sequence[float],
              weights: LossWeights | None = None) -> dict:
    """Mean over the frames of a clip of `frame_loss` (each term and the total)."""
    per_frame = [frame_loss(o, f, pc_range, weights) for o, f in zip(outputs, frames)]
    return {key: sum(p[key] for p in per_frame) / len(per_frame) for key in per_frame[0]}
