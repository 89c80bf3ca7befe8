"""Training targets and losses (docs/design.md §12.7): Hungarian matching of the learned queries, persistent
assignments of the track queries, focal classification, L1 box and min-over-K trajectory losses
on every decoder layer."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from ..metrics.assignment import linear_sum_assignment
from .decoder import encode_boxes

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
    low = code.new_tensor(pc_range[:3])
    extent = code.new_tensor(pc_range[3:]) - low
    scale = torch.ones(code.shape[-1], dtype=code.dtype, device=code.device)
    offset = torch.zeros_like(scale)
    scale[list(_CENTRE_ENTRIES)] = extent
    offset[list(_CENTRE_ENTRIES)] = low
    return code * scale + offset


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
    gt_index = torch.full((num_query,), -1, dtype=torch.int64, device=cls_logits.device)
    taken = torch.zeros(gt_boxes.shape[0], dtype=torch.bool, device=cls_logits.device)
    if gt_boxes.shape[0] == 0:
        return gt_index
    for row, gt_id in enumerate(track_gt_ids.tolist()):
        hits = (gt_track_ids == gt_id).nonzero()
        if gt_id >= 0 and hits.numel():
            gt_index[row] = hits[0, 0]
            taken[hits[0, 0]] = True
    free = (~taken).nonzero().squeeze(1)
    if free.numel() == 0 or num_query == num_tracks:
        return gt_index
    with torch.no_grad():
        probs = torch.sigmoid(cls_logits[num_tracks:].float())  # (Nl, C)
        target = metric_box_code(encode_boxes(gt_boxes[free].float(), pc_range), pc_range)  # (F, 10)
        predicted = metric_box_code(box_code[num_tracks:].float(), pc_range)
        weights = target.new_tensor(BOX_CODE_WEIGHTS)
        l1 = (torch.abs(predicted[:, None] - target[None]) * weights).sum(-1)
        cost = -probs[:, gt_labels[free]] + box_weight * l1
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    gt_index[num_tracks + torch.as_tensor(rows, device=gt_index.device)] = free[torch.as_tensor(cols, device=free.device)]
    return gt_index


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Sum over all entries of the sigmoid focal loss (RetinaNet); logits and 0/1 targets (N, C)."""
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
    bool, all in one frame. Agents without a valid step are skipped.
    Returns: (regression sum over agents, classification sum over agents).
    """
    has_future = future_valid.any(dim=1)
    if not bool(has_future.any()):
        zero = trajectories.sum() * 0
        return zero, zero
    trajectories, mode_logits = trajectories[has_future], mode_logits[has_future]
    future, valid = future[has_future], future_valid[has_future].to(trajectories.dtype)
    steps = valid.sum(dim=1).clamp(min=1)
    l2 = torch.linalg.vector_norm(trajectories - future[:, None], dim=-1)  # (A, K, T)
    ade = (l2 * valid[:, None]).sum(-1) / steps[:, None]
    best = ade.detach().argmin(dim=1)
    chosen = trajectories[torch.arange(best.shape[0]), best]  # (A, T, 2)
    regression = ((chosen - future).abs().sum(-1) * valid).sum(-1) / (2 * steps)
    return regression.sum(), F.cross_entropy(mode_logits, best, reduction="sum")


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
    matched = gt_index >= 0
    rows = gt_index[matched]
    num_matched = max(int(matched.sum()), 1)
    cls_logits, box_code = output["cls_logits"], output["box_code"]  # (layers, Nq, C), (layers, Nq, 10)
    targets = torch.zeros_like(cls_logits[0])
    targets[matched.nonzero().squeeze(1), frame.labels[rows]] = 1
    box_target = metric_box_code(encode_boxes(frame.boxes[rows].to(box_code.dtype), pc_range), pc_range)
    code_weights = box_code.new_tensor(BOX_CODE_WEIGHTS)
    classification = sum(sigmoid_focal_loss(layer, targets) for layer in cls_logits) / num_matched
    box = sum((torch.abs(metric_box_code(layer[matched], pc_range) - box_target) * code_weights).sum()
              for layer in box_code) / num_matched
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
