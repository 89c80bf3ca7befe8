"""Evaluation metrics of Li-ViP3D++ (docs/design.md §12.8): end-to-end prediction (minADE, minFDE, MR, EPA),
detection (precision, recall, FP ratio, nuScenes-style centre-distance mAP), and the optimal
assignment they are built on (also used by the training losses)."""
from .assignment import bounded_assignment, linear_sum_assignment
from .detection import average_precision, greedy_center_matches
from .end_to_end import METRIC_NAMES, end_to_end_metrics

__all__ = ["end_to_end_metrics", "METRIC_NAMES", "linear_sum_assignment", "bounded_assignment",
           "average_precision", "greedy_center_matches"]
