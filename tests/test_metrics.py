"""livip3d.metrics: the optimal assignment, nuScenes-style AP and end_to_end_metrics.

Hand-built cases with every expected number derived in a comment, then property tests on random
scenes. Units are metres; T = 12 future steps, K = 6 modes unless a test says otherwise.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from livip3d.metrics import (average_precision, bounded_assignment, end_to_end_metrics,
                             greedy_center_matches, linear_sum_assignment)

T, K = 12, 6
STEPS = np.arange(1, T + 1, dtype=np.float64)[:, None]  # (T, 1): 1, 2, ..., 12
NAN = float("nan")


def straight(center, velocity=(1.0, 0.0)) -> np.ndarray:
    """(T, 2) future of an agent moving at `velocity` metres per step from `center`."""
    return np.asarray(center, np.float64) + STEPS * np.asarray(velocity, np.float64)


def gt_sample(centers, labels, futures=None, valid=None) -> dict:
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    futures = np.stack([straight(c) for c in centers]) if futures is None else np.asarray(futures, np.float64)
    futures = futures.reshape(len(centers), T, 2)
    valid = np.ones((len(centers), T), bool) if valid is None else np.asarray(valid, bool)
    return dict(centers=centers, labels=np.asarray(labels, np.int64).reshape(-1), future=futures,
                future_valid=valid)


def pred_sample(centers, labels, scores, trajs=None, traj_scores=None) -> dict:
    """Predictions; default trajs: K identical copies of straight(center)."""
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    if trajs is None:
        trajs = (np.stack([np.repeat(straight(c)[None], K, axis=0) for c in centers]) if len(centers)
                 else np.zeros((0, K, T, 2)))
    trajs = np.asarray(trajs, np.float64)
    if traj_scores is None:
        traj_scores = np.tile(np.linspace(1.0, 0.5, trajs.shape[1]), (len(centers), 1))
    return dict(centers=centers, scores=np.asarray(scores, np.float64).reshape(-1),
                labels=np.asarray(labels, np.int64).reshape(-1), trajs=trajs,
                traj_scores=np.asarray(traj_scores, np.float64))


def empty_pred() -> dict:
    return dict(centers=torch.zeros(0), scores=torch.zeros(0), labels=torch.zeros(0, dtype=torch.long),
                trajs=torch.zeros(0), traj_scores=torch.zeros(0))


def empty_gt() -> dict:
    return dict(centers=np.zeros((0, 2)), labels=np.zeros(0, np.int64), future=np.zeros((0, T, 2)),
                future_valid=np.zeros((0, T), bool))


def lateral_modes(center, final_offsets) -> np.ndarray:
    """(len(final_offsets), T, 2): straight(center) plus a lateral (y) offset growing linearly
    from offset/12 at step 1 to `offset` at step 12, one mode per offset."""
    ramp = STEPS[:, 0] / T
    return np.stack([straight(center) + np.stack([0 * ramp, off * ramp], axis=1) for off in final_offsets])


def assert_metrics(result: dict, **expected) -> None:
    for key, value in expected.items():
        got = result[key]
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(got), f"{key}: expected NaN, got {got}"
        else:
            assert got == pytest.approx(value, abs=1e-12), f"{key}: expected {value}, got {got}"


# ------------------------------------------------------------------------------ assignment
def _brute_force_min(cost: np.ndarray) -> float:
    n, m = cost.shape
    if n <= m:
        return min((sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(m), n)), default=0.0)
    return min((sum(cost[p[j], j] for j in range(m)) for p in itertools.permutations(range(n), m)), default=0.0)


def test_linear_sum_assignment_matches_brute_force(np_rng):
    for trial in range(300):
        n, m = (int(v) for v in np_rng.integers(0, 6, size=2))
        # Integer costs produce many ties; normal ones none; offsets test negative costs.
        cost = np_rng.integers(0, 4, size=(n, m)).astype(float) if trial % 2 else np_rng.normal(size=(n, m)) * 10 - 3
        rows, cols = linear_sum_assignment(cost)
        assert rows.dtype == cols.dtype == np.int64
        assert len(rows) == len(cols) == min(n, m)
        assert len(set(rows.tolist())) == len(rows) and len(set(cols.tolist())) == len(cols)
        assert np.all(np.diff(rows) > 0)
        assert cost[rows, cols].sum() == pytest.approx(_brute_force_min(cost), abs=1e-9), cost


def test_linear_sum_assignment_known_and_inputs():
    # Rows 0,1,2 → cols 1,0,2: 1 + 2 + 2 = 5 beats the diagonal 4 + 3 + 2 = 9 and every other permutation.
    cost = [[4.0, 1.0, 3.0], [2.0, 3.0, 2.0], [3.0, 2.0, 2.0]]
    rows, cols = linear_sum_assignment(torch.tensor(cost))
    assert rows.tolist() == [0, 1, 2] and cols.tolist() == [1, 0, 2]
    # 3 rows, 2 columns: rows 2 and 0 take columns 0 and 1 (0 + 1 = 1).
    rows, cols = linear_sum_assignment(np.array([[5.0, 1.0], [5.0, 5.0], [0.0, 5.0]]))
    assert rows.tolist() == [0, 2] and cols.tolist() == [1, 0]
    for shape in ((0, 3), (3, 0), (0, 0)):
        rows, cols = linear_sum_assignment(np.zeros(shape))
        assert rows.shape == cols.shape == (0,)
    with pytest.raises(ValueError, match="cost holds NaN or inf"):
        linear_sum_assignment([[0.0, np.inf]])
    with pytest.raises(ValueError, match="cost must be a 2-D"):
        linear_sum_assignment(np.zeros(3))


# The hand-written Kuhn-Munkres that livip3d.metrics.assignment used before it called scipy, kept
# here verbatim (rows <= columns) to show that scipy's assignments are the same ones.
def _previous_assign_rows_to_columns(cost: np.ndarray) -> np.ndarray:
    """For rows ≤ columns: the column of each row in a minimum-cost assignment, shape (rows,).

    Works 1-based with a virtual column 0 (the row being inserted) as in the textbook version.
    """
    rows, cols = cost.shape
    padded = np.zeros((rows + 1, cols + 1))
    padded[1:, 1:] = cost
    u = np.zeros(rows + 1)
    v = np.zeros(cols + 1)
    owner = np.zeros(cols + 1, dtype=np.int64)  # owner[j]: the row (1-based) holding column j, 0 = free
    way = np.zeros(cols + 1, dtype=np.int64)  # previous column on the shortest path to column j
    for row in range(1, rows + 1):
        owner[0] = row
        j0 = 0
        min_reduced = np.full(cols + 1, np.inf)
        used = np.zeros(cols + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = owner[j0]
            free = ~used
            free[0] = False
            reduced = padded[i0] - u[i0] - v
            better = free & (reduced < min_reduced)
            min_reduced[better] = reduced[better]
            way[better] = j0
            candidates = np.where(free, min_reduced, np.inf)
            j1 = int(np.argmin(candidates))  # ties: the lowest column index
            delta = candidates[j1]
            u[owner[used]] += delta
            v[used] -= delta
            min_reduced[free] -= delta
            j0 = j1
            if owner[j0] == 0:
                break
        while j0 != 0:  # flip the augmenting path
            j1 = way[j0]
            owner[j0] = owner[j1]
            j0 = j1
    column_of_row = np.empty(rows, dtype=np.int64)
    taken = np.flatnonzero(owner[1:])
    column_of_row[owner[1:][taken] - 1] = taken
    return column_of_row


def _previous_linear_sum_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = cost.shape
    if rows <= cols:
        return np.arange(rows, dtype=np.int64), _previous_assign_rows_to_columns(cost)
    row_of_col = _previous_assign_rows_to_columns(cost.T)
    order = np.argsort(row_of_col)
    return row_of_col[order], order.astype(np.int64)


def test_linear_sum_assignment_agrees_with_the_previous_implementation(np_rng):
    for trial in range(400):
        n, m = (int(v) for v in np_rng.integers(1, 40, size=2))
        ties = trial % 4 == 3
        # continuous costs: a unique optimum, so both must return the very same pairs; integer
        # costs (many optima): the same least total, the pairs may differ
        cost = np_rng.integers(0, 5, size=(n, m)).astype(float) if ties else np_rng.normal(size=(n, m)) * 7 - 2
        rows, cols = linear_sum_assignment(cost)
        old_rows, old_cols = _previous_linear_sum_assignment(cost)
        assert rows.dtype == cols.dtype == np.int64 and len(rows) == len(old_rows) == min(n, m)
        if ties:
            assert cost[rows, cols].sum() == cost[old_rows, old_cols].sum(), cost
        else:
            assert np.array_equal(rows, old_rows) and np.array_equal(cols, old_cols), cost
    # the training losses' matching: queries x ground truths of one frame
    cost = np_rng.uniform(0, 60, size=(300, 40))
    assert all(np.array_equal(a, b) for a, b in zip(linear_sum_assignment(cost), _previous_linear_sum_assignment(cost)))


def _brute_force_bounded(cost: np.ndarray, max_cost: float) -> tuple[int, float]:
    """(largest number of allowed pairs, least total cost among those) over all partial matchings."""
    n, m = cost.shape
    allowed = [(i, j) for i in range(n) for j in range(m) if cost[i, j] <= max_cost]
    best = (0, 0.0)
    for size in range(1, min(n, m) + 1):
        totals = [sum(cost[i, j] for i, j in pairs) for pairs in itertools.combinations(allowed, size)
                  if len({i for i, _ in pairs}) == size and len({j for _, j in pairs}) == size]
        if totals:
            best = (size, min(totals))
    return best


def test_bounded_assignment_matches_brute_force(np_rng):
    for _ in range(200):
        n, m = (int(v) for v in np_rng.integers(0, 5, size=2))
        cost = np_rng.uniform(0.0, 4.0, size=(n, m))
        rows, cols = bounded_assignment(cost, 2.0)
        size, total = _brute_force_bounded(cost, 2.0)
        assert len(rows) == size
        assert np.all(cost[rows, cols] <= 2.0)
        assert cost[rows, cols].sum() == pytest.approx(total, abs=1e-9)


def test_bounded_assignment_prefers_more_pairs_and_forbids_nan():
    # Pairs (0,0) 0.1 alone, or (0,1) 1.9 + (1,0) 1.9: two pairs win although 3.8 > 0.1.
    rows, cols = bounded_assignment(np.array([[0.1, 1.9], [1.9, 5.0]]), 2.0)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]
    # NaN and inf are never used; 2.0 itself is allowed (inclusive).
    rows, cols = bounded_assignment(np.array([[np.nan, 2.0], [np.inf, 3.0]]), 2.0)
    assert rows.tolist() == [0] and cols.tolist() == [1]
    rows, cols = bounded_assignment(np.full((2, 2), 9.0), 2.0)
    assert rows.shape == (0,)


# ---------------------------------------------------------------------------------- AP
def test_average_precision_hand_computed():
    # Perfect: one TP, recall 1 at precision 1 → every kept level is 1 → (1 - 0.1) / 0.9 = 1.
    assert average_precision(np.array([0.9]), np.array([True]), 1) == pytest.approx(1.0)
    # A false positive ranked first, 2 GT: ranked tp = [0, 1, 1]; cumulative precision [0, 1/2, 2/3],
    # recall [0, 1/2, 1]. Interpolated: p(r) = r on [0, 0.5], p(r) = 1/2 + (r - 1/2)/3 on [0.5, 1].
    # Levels r = 0.11..1.00 (90 of them), each minus 0.1:
    #   r = i/100, i = 11..50: i/100 - 0.1, sum_{j=1}^{40} j/100 = 8.2
    #   i = 51..100: 0.4 + (i - 50)/300, sum = 50 * 0.4 + (1 + ... + 50)/300 = 20 + 4.25 = 24.25
    # AP = (8.2 + 24.25) / 90 / 0.9 = 0.4006172839...
    ap = average_precision(np.array([0.95, 0.9, 0.8]), np.array([False, True, True]), 2)
    assert ap == pytest.approx(32.45 / 90 / 0.9, abs=1e-12)
    # A trailing false positive after full recall (nuScenes has no precision envelope): ranked tp
    # [1, 1, 0], recall [1/2, 1, 1], precision [1, 1, 2/3]; np.interp at r = 1 takes the last
    # entry, 2/3. 89 levels at 1 - 0.1 = 0.9 and one at 2/3 - 0.1 → (89 * 0.9 + 17/30) / 81.
    ap = average_precision(np.array([0.9, 0.8, 0.1]), np.array([True, True, False]), 2)
    assert ap == pytest.approx((89 * 0.9 + 17 / 30) / 81, abs=1e-12)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert math.isnan(average_precision(np.array([0.5]), np.array([False]), 0))


def _devkit_ap(samples, class_name: str, threshold: float) -> float:
    """nuscenes-devkit's own AP (``accumulate`` then ``calc_ap``, min recall = min precision = 0.1)
    of `samples`: a list of (gt centres (M, 2), gt classes, pred centres (N, 2), pred classes, scores)."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap
    from nuscenes.eval.detection.data_classes import DetectionBox

    def box(token, xy, name, score=-1.0):
        return DetectionBox(sample_token=token, translation=(float(xy[0]), float(xy[1]), 0.0), size=(1.9, 4.5, 1.6),
                            rotation=(1.0, 0.0, 0.0, 0.0), detection_name=name, detection_score=float(score),
                            attribute_name="")
    gt_boxes, pred_boxes = EvalBoxes(), EvalBoxes()
    for index, (gt_xy, gt_names, xy, names, scores) in enumerate(samples):
        token = f"sample{index}"
        gt_boxes.add_boxes(token, [box(token, c, n) for c, n in zip(gt_xy, gt_names)])
        pred_boxes.add_boxes(token, [box(token, c, n, s) for c, n, s in zip(xy, names, scores)])
    return calc_ap(accumulate(gt_boxes, pred_boxes, class_name, center_distance, threshold), 0.1, 0.1)


def test_average_precision_equals_nuscenes_devkit(np_rng):
    pytest.importorskip("nuscenes.eval.detection.algo")
    names = ("car", "pedestrian")
    for trial in range(6):
        samples, preds, gts = [], [], []
        for _ in range(int(np_rng.integers(1, 12))):
            m = int(np_rng.integers(0, 9))
            gt_xy = np_rng.uniform(-40, 40, size=(m, 2))
            gt_label = np_rng.integers(0, 2, size=m)
            # detections near some ground truths (errors up to a few metres, so every threshold
            # matters), duplicates, and false positives anywhere
            near = gt_xy[np_rng.random(m) < 0.8] if m else np.zeros((0, 2))
            near = np.concatenate([near, near[: int(np_rng.integers(0, len(near) + 1))]]) if len(near) else near
            error = np_rng.normal(size=near.shape) * np_rng.choice([0.15, 0.6, 2.0], size=(len(near), 1))
            xy = np.concatenate([near + error,
                                 np_rng.uniform(-40, 40, size=(int(np_rng.integers(0, 4)), 2))])
            label = np.where(np_rng.random(len(xy)) < 0.9, 0, 1) if trial % 2 else np_rng.integers(0, 2, size=len(xy))
            scores = np_rng.random(len(xy))  # distinct: the devkit breaks score ties by list order
            samples.append((gt_xy, np.array(names)[gt_label], xy, np.array(names)[label], scores))
            gts.append(gt_sample(gt_xy, gt_label) if m else empty_gt())
            preds.append(pred_sample(xy, label, scores))
        result = end_to_end_metrics(preds, gts, max_distance=None, class_names=names)
        for label, name in enumerate(names):
            for t in (0.5, 1.0, 2.0, 4.0):
                expected = _devkit_ap(samples, name, t)
                got = result["per_class"][name]["AP"][t]
                if any(name in s[1] for s in samples):
                    assert got == pytest.approx(expected, abs=1e-12), (trial, name, t)
                else:  # no ground truth of the class: livip3d says NaN, the devkit 0
                    assert math.isnan(got) and expected == 0.0
                # the same through the single-class functions
                hits = [greedy_center_matches(s[2][s[3] == name], s[4][s[3] == name], s[0][s[1] == name], t)
                        for s in samples]
                scores = np.concatenate([s[4][s[3] == name] for s in samples])
                num_gt = sum(int((s[1] == name).sum()) for s in samples)
                if num_gt:
                    assert average_precision(scores, np.concatenate(hits), num_gt) == pytest.approx(expected, abs=1e-12)


def test_greedy_center_matches_by_score_then_nearest():
    gt = np.array([[0.0, 0.0], [3.0, 0.0]])
    # Prediction 1 (score 0.9) at 1.4 m from gt 0 takes it first; prediction 0 (score 0.5), 0.5 m
    # from gt 0 and 3.5 m from gt 1, finds nothing free within 2 m.
    tp = greedy_center_matches(np.array([[-0.5, 0.0], [1.4, 0.0]]), np.array([0.5, 0.9]), gt, 2.0)
    assert tp.tolist() == [False, True]
    # Strictly below the threshold: exactly 2.0 m is no match for AP.
    assert greedy_center_matches(np.array([[2.0, 0.0]]), np.array([1.0]), gt[:1], 2.0).tolist() == [False]


# --------------------------------------------------------------------- end_to_end: known cases
def test_perfect_prediction():
    gt = gt_sample([[1, 2], [10, -5], [-20, 3]], [0, 0, 6])
    pred = pred_sample(gt["centers"], [0, 0, 6], [0.9, 0.8, 0.7])
    result = end_to_end_metrics([pred], [gt])
    # Every prediction on its ground truth, every mode exact: no error, no FP, EPA = 3/3.
    assert_metrics(result, minADE=0.0, minFDE=0.0, MR=0.0, EPA=1.0, precision=1.0, recall=1.0, fp_ratio=0.0)
    assert result["mAP"] == pytest.approx(1.0)
    assert all(v == pytest.approx(1.0) for v in result["AP"].values())
    assert set(result["AP"]) == {0.5, 1.0, 2.0, 4.0}
    assert result["counts"]["tp"] == 3 and result["counts"]["hits"] == 3
    assert set(result["per_class"]) == {0, 6}


def test_known_miss_three_metres_at_the_end():
    # Agent A exact. Agent B: its 6 modes drift sideways linearly, reaching 3, 4, ..., 8 m at step 12.
    gt = gt_sample([[0, 0], [0, 10]], [0, 0])
    trajs = np.stack([np.repeat(straight([0, 0])[None], K, 0), lateral_modes([0, 10], [3, 4, 5, 6, 7, 8])])
    result = end_to_end_metrics([pred_sample(gt["centers"], [0, 0], [0.9, 0.8], trajs)], [gt])
    # B: best mode is offset 3: errors 3 * t / 12 for t = 1..12 → ADE = 3 * 78 / 144 = 1.625,
    # FDE = 3 > 2 → a miss. Means over A and B: minADE = 1.625 / 2 = 0.8125, minFDE = 3 / 2 = 1.5,
    # MR = 1 / 2. Hits 1 (A), FP 0: EPA = 1 / 2. Detection perfect.
    assert_metrics(result, minADE=0.8125, minFDE=1.5, MR=0.5, EPA=0.5, precision=1.0, recall=1.0, fp_ratio=0.0)
    assert result["counts"]["misses"] == 1 and result["counts"]["hits"] == 1


def test_min_ade_and_min_fde_take_their_own_best_mode():
    gt = gt_sample([[0, 0]], [1])
    truth = straight([0, 0])
    constant = truth + np.array([0.0, 1.0])  # 1 m off everywhere: ADE 1, FDE 1
    late = truth.copy()
    late[-1, 1] += 1.5  # exact until the last step: ADE 1.5 / 12 = 0.125, FDE 1.5
    trajs = np.stack([constant, late] + [truth + 9.0] * 4)[None]  # the other 4 modes far off
    result = end_to_end_metrics([pred_sample([[0, 0]], [1], [0.9], trajs)], [gt])
    # minADE from mode 1 (0.125), minFDE from mode 0 (1.0): each minimised on its own.
    assert_metrics(result, minADE=0.125, minFDE=1.0, MR=0.0, EPA=1.0)


def test_thresholds_are_inclusive():
    # Prediction exactly 2 m from the ground truth, final error exactly 2 m: matched and a hit.
    gt = gt_sample([[0, 0]], [0])
    trajs = np.repeat(straight([0, 0])[None, None], K, axis=1)
    trajs[0, :, -1, 1] += 2.0
    result = end_to_end_metrics([pred_sample([[2, 0]], [0], [0.9], trajs)], [gt])
    assert_metrics(result, precision=1.0, recall=1.0, minFDE=2.0, MR=0.0, EPA=1.0)
    # Just past 2 m: no match. The prediction is a FP and the GT a miss: EPA = max(0, (0 - 0.5) / 1) = 0.
    result = end_to_end_metrics([pred_sample([[2.001, 0]], [0], [0.9], trajs)], [gt])
    assert_metrics(result, precision=0.0, recall=0.0, EPA=0.0, minADE=NAN)
    assert end_to_end_metrics([pred_sample([[2.001, 0]], [0], [0.9], trajs)], [gt], clip_epa=False)["EPA"] == -0.5


def test_known_false_positives():
    gt = gt_sample([[0, 0], [10, 0]], [0, 0])
    # Two exact predictions (scores 0.9, 0.8) and two far-away ones (0.7, 0.6).
    pred = pred_sample([[0, 0], [10, 0], [30, 30], [-30, 5]], [0, 0, 0, 0], [0.9, 0.8, 0.7, 0.6])
    result = end_to_end_metrics([pred], [gt])
    # TP 2, FP 2 of 4 predictions: precision 1/2, fp_ratio 1/2, recall 2/2.
    # EPA = (2 hits - 0.5 * 2 FP) / 2 = 0.5.
    # AP (every threshold): ranked tp [1, 1, 0, 0], recall [1/2, 1, 1, 1], precision [1, 1, 2/3, 1/2];
    # 89 levels at 0.9 and r = 1 at 1/2 - 0.1 = 0.4 → (89 * 0.9 + 0.4) / 81 = 80.5 / 81.
    assert_metrics(result, precision=0.5, fp_ratio=0.5, recall=1.0, EPA=0.5, minADE=0.0, MR=0.0,
                   mAP=80.5 / 81)
    # The same FPs scored above the true positives: AP of the 2-GT case with FPs ranked first, at
    # one threshold: ranked tp [0, 0, 1, 1], precision [0, 0, 1/3, 1/2], recall [0, 0, 1/2, 1].
    # p(r) = (2/3) r on (0, 1/2] (from (0, 0) to (1/2, 1/3)), 1/3 + (r - 1/2)/3 on [1/2, 1].
    #   i = 11..50: (2/3)(i/100) - 0.1 ≥ 0 for i ≥ 15: sum_{i=15}^{50} (2i/300 - 0.1)
    #             = (2/300)(1275 - 105) - 3.6 = 7.8 - 3.6 = 4.2
    #   i = 51..100: 1/3 + (i - 50)/300 - 0.1, sum = 50 * (7/30) + 1275/300 = 11.6667 + 4.25 = 15.91667
    # AP = (4.2 + 15.916667) / 90 / 0.9.
    pred_high = pred_sample([[0, 0], [10, 0], [30, 30], [-30, 5]], [0, 0, 0, 0], [0.5, 0.4, 0.9, 0.8])
    result = end_to_end_metrics([pred_high], [gt], ap_thresholds=(2.0,))
    assert result["mAP"] == pytest.approx((4.2 + 50 * 7 / 30 + 4.25) / 90 / 0.9, abs=1e-12)
    assert_metrics(result, precision=0.5, EPA=0.5)  # matching ignores scores


def test_hungarian_matching_beats_greedy():
    # GTs at x = 0 and x = 3. Prediction P (score 0.9) at x = 1.4 (1.4 m from g0, 1.6 m from g1),
    # Q (0.5) at x = -0.5 (0.5 m from g0, 3.5 m from g1). Greedy nearest-first would give P→g0 and
    # leave Q unmatched; the assignment pairs P→g1 and Q→g0: 2 TP, no FP.
    gt = gt_sample([[0, 0], [3, 0]], [0, 0])
    pred = pred_sample([[1.4, 0], [-0.5, 0]], [0, 0], [0.9, 0.5])
    result = end_to_end_metrics([pred], [gt])
    assert_metrics(result, precision=1.0, recall=1.0)
    # Each prediction's trajectory is straight from its own centre; P matched to g1 is 1.6 m off at
    # every step, Q matched to g0 is 0.5 m off: minADE = minFDE = (1.6 + 0.5) / 2 = 1.05, no miss.
    assert_metrics(result, minADE=1.05, minFDE=1.05, MR=0.0, EPA=1.0)


def test_class_mismatch():
    # The right place and the right future, the wrong class.
    gt = gt_sample([[5, 5]], [0])
    result = end_to_end_metrics([pred_sample([[5, 5]], [1], [0.9])], [gt])
    # No TP: precision 0/1, recall 0/1, fp_ratio 1; EPA = max(0, (0 - 0.5) / 1) = 0; no matched
    # agent → minADE, minFDE, MR NaN. mAP: class 0 has GT but no prediction → AP 0; class 1 has no
    # GT → NaN, left out → mAP 0.
    assert_metrics(result, precision=0.0, recall=0.0, fp_ratio=1.0, EPA=0.0, minADE=NAN, minFDE=NAN, MR=NAN, mAP=0.0)
    car, truck = result["per_class"][0], result["per_class"][1]
    # Class 0: 1 GT, no prediction: recall 0, precision NaN, EPA (0 - 0) / 1 = 0.
    assert_metrics(car, recall=0.0, precision=NAN, EPA=0.0, mAP=0.0)
    # Class 1: one FP and no GT: precision 0, fp_ratio 1, recall NaN, EPA NaN, mAP NaN.
    assert_metrics(truck, precision=0.0, fp_ratio=1.0, recall=NAN, EPA=NAN, mAP=NAN)


def test_invalid_future_steps_are_excluded():
    centers = [[0, 0], [0, 10], [0, -10]]
    valid = np.ones((3, T), bool)
    valid[0, 8:] = False  # A: last 4 steps unknown (the GT holds NaN there)
    valid[2, :] = False  # C: no future at all
    futures = np.stack([straight(c) for c in centers])
    futures[0, 8:] = np.nan
    futures[2] = np.nan
    gt = gt_sample(centers, [0, 0, 0], futures, valid)
    trajs = np.stack([np.repeat(straight(c)[None], K, 0) for c in centers])
    trajs[0, :, 8:] += 100.0  # A: wildly wrong, but only where the GT is invalid
    trajs[1, :, 0, 0] += 1.0  # B: 1 m error at step 1 only
    result = end_to_end_metrics([pred_sample(centers, [0, 0, 0], [0.9, 0.8, 0.7], trajs)], [gt])
    # A: ADE over its 8 valid steps = 0, no FDE (last step invalid), not in EPA's denominator.
    # B: ADE = 1/12, FDE 0 → hit. C: a TP without any trajectory error.
    # minADE = (0 + 1/12) / 2 = 1/24; minFDE = 0 (B only); MR = 0/1; EPA = 1 hit / 1 GT with a last step.
    assert_metrics(result, minADE=1 / 24, minFDE=0.0, MR=0.0, EPA=1.0, precision=1.0, recall=1.0)
    counts = result["counts"]
    assert (counts["ade_count"], counts["fde_count"], counts["num_gt_final"], counts["tp"]) == (2, 1, 1, 3)


def test_no_agent_with_a_final_step_gives_nan_epa():
    valid = np.ones((1, T), bool)
    valid[0, -1] = False
    gt = gt_sample([[0, 0]], [0], valid=valid)
    result = end_to_end_metrics([pred_sample([[0, 0]], [0], [0.9])], [gt])
    # EPA's denominator (GTs with a valid last step) is 0: NaN; minFDE and MR have no agent: NaN.
    assert_metrics(result, EPA=NAN, minFDE=NAN, MR=NAN, minADE=0.0, recall=1.0)


def test_multi_sample_aggregation_pools_counts():
    # Sample 0: one exact agent. Sample 1: an agent whose best mode ends 3 m off (the miss of
    # test_known_miss: ADE 1.625, FDE 3) and a GT nobody predicted. Sample 2: no GT, one prediction.
    s0 = (pred_sample([[0, 0]], [0], [0.9]), gt_sample([[0, 0]], [0]))
    s1 = (pred_sample([[0, 10]], [0], [0.8], lateral_modes([0, 10], [3, 4, 5, 6, 7, 8])[None]),
          gt_sample([[0, 10], [20, 20]], [0, 0]))
    s2 = (pred_sample([[-5, -5]], [0], [0.7]), empty_gt())
    result = end_to_end_metrics([s0[0], s1[0], s2[0]], [s0[1], s1[1], s2[1]])
    # Pooled: 3 GT (all with a final step), 3 predictions, 2 TP, 1 FP (sample 2), hits 1, misses 1.
    # precision 2/3, fp_ratio 1/3, recall 2/3, minADE (0 + 1.625)/2 = 0.8125, minFDE (0 + 3)/2 = 1.5,
    # MR 1/2, EPA = (1 - 0.5 * 1) / 3 = 1/6. (The mean of per-sample EPAs would differ: 1, 0 and NaN.)
    assert_metrics(result, precision=2 / 3, fp_ratio=1 / 3, recall=2 / 3, minADE=0.8125, minFDE=1.5,
                   MR=0.5, EPA=1 / 6)
    # AP (every threshold): sample 1's prediction at (0, 10) is exact at t = 0 → ranked tp
    # [1, 1, 0] over 3 GT: recall [1/3, 2/3, 2/3], precision [1, 1, 2/3]. Levels up to 2/3 → 1,
    # above → 0 (right=0): i = 11..66 → 56 levels at 0.9, the rest 0 → 56 * 0.9 / 81 = 0.6222.
    assert result["mAP"] == pytest.approx(56 * 0.9 / 81, abs=1e-12)


def test_per_class_results_with_names():
    # car (0): two exact agents. truck (1): its GT is not predicted and a truck FP sits far away.
    gt = gt_sample([[0, 0], [10, 0], [0, 20]], [0, 0, 1])
    pred = pred_sample([[0, 0], [10, 0], [-30, -30]], [0, 0, 1], [0.9, 0.8, 0.7])
    result = end_to_end_metrics([pred], [gt], class_names=["car", "truck", "bus"])
    assert set(result["per_class"]) == {"car", "truck", "bus"}
    car, truck, bus = (result["per_class"][name] for name in ("car", "truck", "bus"))
    assert_metrics(car, EPA=1.0, precision=1.0, recall=1.0, minADE=0.0, mAP=1.0)
    # truck: 0 TP of 1 prediction and 1 GT; EPA = max(0, (0 - 0.5) / 1) = 0; AP 0 (no TP at all).
    assert_metrics(truck, EPA=0.0, precision=0.0, recall=0.0, fp_ratio=1.0, mAP=0.0, minADE=NAN)
    # bus: nothing at all.
    assert_metrics(bus, EPA=NAN, precision=NAN, recall=NAN, mAP=NAN)
    # Overall: TP 2 of 3 predictions and 3 GT: precision = recall = 2/3; EPA = (2 - 0.5) / 3 = 0.5;
    # mAP = mean(1, 0) over the classes with GT = 0.5.
    assert_metrics(result, precision=2 / 3, recall=2 / 3, EPA=0.5, mAP=0.5)
    # Dict names work too, and the per-class counts add up to the totals.
    by_dict = end_to_end_metrics([pred], [gt], class_names={0: "car", 1: "truck"})
    assert set(by_dict["per_class"]) == {"car", "truck"}
    for key, value in result["counts"].items():
        assert sum(c["counts"][key] for c in result["per_class"].values()) == pytest.approx(value)


def test_empty_inputs():
    nan_keys = dict(minADE=NAN, minFDE=NAN, MR=NAN, EPA=NAN, precision=NAN, recall=NAN, fp_ratio=NAN, mAP=NAN)
    result = end_to_end_metrics([], [])
    assert_metrics(result, **nan_keys)
    assert result["per_class"] == {}
    assert_metrics(end_to_end_metrics([empty_pred()], [empty_gt()]), **nan_keys)
    # GT but no predictions (torch.zeros(0) stands for every empty array): recall 0/2, EPA 0/2,
    # mAP 0; precision and fp_ratio 0/0 → NaN; no matched agent → NaN errors.
    result = end_to_end_metrics([empty_pred()], [gt_sample([[0, 0], [5, 5]], [0, 2])])
    assert_metrics(result, recall=0.0, EPA=0.0, mAP=0.0, precision=NAN, fp_ratio=NAN, minADE=NAN, MR=NAN)
    # Predictions but no GT: precision 0/1, fp_ratio 1/1; recall, EPA, mAP NaN.
    result = end_to_end_metrics([pred_sample([[1, 1]], [3], [0.5])], [empty_gt()])
    assert_metrics(result, precision=0.0, fp_ratio=1.0, recall=NAN, EPA=NAN, mAP=NAN, minADE=NAN)


def test_range_filter():
    # An exact agent at 60 m and a FP at 55 m: outside the 50 m radius, both ignored.
    gt = gt_sample([[0, 0], [60, 0]], [0, 0])
    pred = pred_sample([[0, 0], [60, 0], [0, 55]], [0, 0, 0], [0.9, 0.8, 0.7])
    assert_metrics(end_to_end_metrics([pred], [gt]), precision=1.0, recall=1.0, EPA=1.0)
    # Without the limit: 2 TP of 3 predictions, EPA = (2 - 0.5) / 2 = 0.75.
    assert_metrics(end_to_end_metrics([pred], [gt], max_distance=None), precision=2 / 3, recall=1.0, EPA=0.75)


def test_score_threshold_drops_predictions_before_matching_but_not_for_ap():
    gt = gt_sample([[0, 0]], [0])
    pred = pred_sample([[0, 0], [20, 20]], [0, 0], [0.9, 0.3])
    everything = end_to_end_metrics([pred], [gt])
    confident = end_to_end_metrics([pred], [gt], score_threshold=0.5)
    # All kept: precision 1/2, EPA (1 - 0.5) / 1 = 0.5. Threshold 0.5 drops the FP: 1/1 and 1.
    assert_metrics(everything, precision=0.5, EPA=0.5)
    assert_metrics(confident, precision=1.0, EPA=1.0)
    assert confident["mAP"] == everything["mAP"]


def test_only_the_top_num_modes_modes_count():
    gt = gt_sample([[0, 0]], [0])
    truth = straight([0, 0])
    # 8 modes: the exact one has the lowest mode score; the others end 3 m off (a miss).
    trajs = np.stack([truth + np.array([0.0, 3.0])] * 7 + [truth])[None]
    traj_scores = np.array([[0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.1]])
    pred = pred_sample([[0, 0]], [0], [0.9], trajs, traj_scores)
    # K = 6 keeps modes 0..5, all 3 m off: minADE = minFDE = 3, a miss. K = 8 finds the exact mode.
    assert_metrics(end_to_end_metrics([pred], [gt]), minADE=3.0, minFDE=3.0, MR=1.0, EPA=0.0)
    assert_metrics(end_to_end_metrics([pred], [gt], num_modes=8), minADE=0.0, MR=0.0, EPA=1.0)


def test_torch_and_numpy_inputs_agree(np_rng):
    preds, gts = random_scenes(np_rng, 3)
    reference = end_to_end_metrics(preds, gts)
    converted = end_to_end_metrics([{k: torch.from_numpy(v) for k, v in p.items()} for p in preds],
                                   [{k: torch.from_numpy(v) for k, v in g.items()} for g in gts])
    assert_same_results(reference, converted)


# ------------------------------------------------------------------------------------ errors
def _case():
    return [pred_sample([[0, 0], [5, 5]], [0, 1], [0.9, 0.8])], [gt_sample([[0, 0]], [0])]


def _set(target: dict, key: str, value) -> None:
    target[key] = value


BAD_INPUTS = {
    "list lengths": (lambda p, g: g.append(g[0]), ValueError, "predictions has 1 samples but ground_truth has 2"),
    "not a list": (lambda p, g: p.__setitem__(0, "x"), TypeError, r"predictions\[0\] must be a dict"),
    "missing key": (lambda p, g: p[0].pop("traj_scores"), KeyError,
                    r"predictions\[0\] is missing the key 'traj_scores'"),
    "centers shape": (lambda p, g: _set(p[0], "centers", np.zeros((2, 3))), ValueError,
                      r"predictions\[0\]\['centers'\] must have shape \(2, 2\), got \(2, 3\)"),
    "scores length": (lambda p, g: _set(p[0], "scores", np.zeros(3)), ValueError,
                      r"predictions\[0\]\['scores'\] must have shape \(2,\), got \(3,\)"),
    "labels float": (lambda p, g: _set(p[0], "labels", np.zeros(2)), TypeError,
                     r"predictions\[0\]\['labels'\] must be an integer"),
    "K mismatch": (lambda p, g: _set(p[0], "traj_scores", np.zeros((2, 5))), ValueError,
                   r"predictions\[0\]\['traj_scores'\] must have shape \(2, 6\), got \(2, 5\)"),
    "K too small": (lambda p, g: _set(p[0], "trajs", p[0]["trajs"][:, :4]), ValueError,
                    r"predictions\[0\]\['trajs'\] has K=4 modes, fewer than num_modes=6"),
    "T of trajs": (lambda p, g: _set(p[0], "trajs", p[0]["trajs"][:, :, :6]), ValueError,
                   r"predictions\[0\]\['trajs'\] has T=6 steps, expected num_steps=12"),
    "T of future": (lambda p, g: _set(g[0], "future", g[0]["future"][:, :6]), ValueError,
                    r"ground_truth\[0\]\['future'\] has T=6 steps, expected num_steps=12"),
    "trajs ndim": (lambda p, g: _set(p[0], "trajs", np.zeros((2, 6, 24))), ValueError,
                   r"predictions\[0\]\['trajs'\] must have shape"),
    "NaN trajs": (lambda p, g: p[0]["trajs"].__setitem__((1, 2, 3, 0), np.nan), ValueError,
                  r"predictions\[0\]\['trajs'\] holds NaN or inf \(first at index \(1, 2, 3, 0\)\)"),
    "inf score": (lambda p, g: p[0]["scores"].__setitem__(0, np.inf), ValueError,
                  r"predictions\[0\]\['scores'\] holds NaN"),
    "NaN gt center": (lambda p, g: g[0]["centers"].__setitem__((0, 1), np.nan), ValueError,
                      r"ground_truth\[0\]\['centers'\] holds NaN"),
    "NaN valid future": (lambda p, g: g[0]["future"].__setitem__((0, 4, 1), np.nan), ValueError,
                         r"ground_truth\[0\]\['future'\] holds NaN"),
    "valid as floats": (lambda p, g: _set(g[0], "future_valid", np.full((1, T), 0.5)), TypeError,
                        r"ground_truth\[0\]\['future_valid'\] must be a bool array"),
    "gt labels shape": (lambda p, g: _set(g[0], "labels", np.zeros((1, 1), np.int64)), ValueError,
                        r"ground_truth\[0\]\['labels'\] must have shape \(1,\), got \(1, 1\)"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_names_the_argument(case):
    preds, gts = _case()
    mutate, error, message = BAD_INPUTS[case]
    mutate(preds, gts)
    with pytest.raises(error, match=message):
        end_to_end_metrics(preds, gts)


def test_bad_options_and_unknown_labels():
    preds, gts = _case()
    unnamed = r"predictions\[0\]\['labels'\] holds labels \[1\] that class_names does not name"
    with pytest.raises(ValueError, match=unnamed):
        end_to_end_metrics(preds, gts, class_names=["car"])
    with pytest.raises(ValueError, match="ap_thresholds must be"):
        end_to_end_metrics(preds, gts, ap_thresholds=())
    with pytest.raises(ValueError, match="match_threshold must be"):
        end_to_end_metrics(preds, gts, match_threshold=-1.0)
    with pytest.raises(TypeError, match="ground_truth must be a list"):
        end_to_end_metrics(preds, gts[0])
    # NaN where the future is not valid is fine.
    gts[0]["future_valid"][0, 5:] = False
    gts[0]["future"][0, 5:] = np.nan
    assert end_to_end_metrics(preds, gts)["minADE"] == 0.0


# ------------------------------------------------------------------------- random properties
def random_scenes(rng: np.random.Generator, num_samples: int, num_classes: int = 3):
    """Random samples: GT agents on random walks with some invalid steps; predictions are noisy
    copies of most GT agents (sometimes with the wrong class) plus random false positives."""
    preds, gts = [], []
    for _ in range(num_samples):
        m = int(rng.integers(0, 9))
        centers = rng.uniform(-45, 45, size=(m, 2))
        velocity = rng.normal(0, 1.0, size=(m, 1, 2))
        future = centers[:, None] + np.cumsum(velocity + rng.normal(0, 0.2, size=(m, T, 2)), axis=1)
        valid = rng.random((m, T)) > 0.15
        labels = rng.integers(0, num_classes, size=m)
        seen = rng.random(m) < 0.8
        n_fp = int(rng.integers(0, 4))
        pred_centers = np.concatenate([centers[seen] + rng.normal(0, 0.8, size=(int(seen.sum()), 2)),
                                       rng.uniform(-45, 45, size=(n_fp, 2))])
        pred_labels = np.concatenate([np.where(rng.random(int(seen.sum())) < 0.9, labels[seen],
                                               rng.integers(0, num_classes, size=int(seen.sum()))),
                                      rng.integers(0, num_classes, size=n_fp)])
        n = len(pred_centers)
        base = np.concatenate([future[seen], pred_centers[int(seen.sum()):, None] + np.zeros((n_fp, T, 2))])
        drift = rng.uniform(0.1, 0.8, size=(n, 1, 1, 1))  # some modes far enough off to miss
        trajs = base[:, None] + rng.normal(0, 1.0, size=(n, K, T, 2)).cumsum(axis=2) * drift
        preds.append(dict(centers=pred_centers, scores=rng.random(n), labels=pred_labels.astype(np.int64),
                          trajs=trajs, traj_scores=rng.normal(size=(n, K))))
        gts.append(dict(centers=centers, labels=labels.astype(np.int64), future=future, future_valid=valid))
    return preds, gts


def assert_same_results(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "per_class":
            assert a[key].keys() == b[key].keys()
            for name in a[key]:
                assert_same_results(a[key][name], b[key][name])
        elif isinstance(a[key], dict):
            assert a[key].keys() == b[key].keys()
            for sub in a[key]:
                assert a[key][sub] == pytest.approx(b[key][sub], rel=1e-12, abs=1e-12, nan_ok=True), (key, sub)
        else:
            assert a[key] == pytest.approx(b[key], rel=1e-12, abs=1e-12, nan_ok=True), key


def _permute(sample: dict, order: np.ndarray) -> dict:
    return {k: np.asarray(v)[order] for k, v in sample.items()}


@pytest.mark.parametrize("trial", range(4))
def test_permutations_do_not_change_the_result(np_rng, trial):
    preds, gts = random_scenes(np_rng, 5)
    reference = end_to_end_metrics(preds, gts)
    shuffled_preds = [_permute(p, np_rng.permutation(len(p["scores"]))) for p in preds]
    shuffled_gts = [_permute(g, np_rng.permutation(len(g["labels"]))) for g in gts]
    assert_same_results(reference, end_to_end_metrics(shuffled_preds, shuffled_gts))
    samples = np_rng.permutation(len(preds))
    assert_same_results(reference, end_to_end_metrics([preds[i] for i in samples], [gts[i] for i in samples]))


@pytest.mark.parametrize("trial", range(4))
def test_a_far_low_score_false_positive_lowers_precision(np_rng, trial):
    preds, gts = random_scenes(np_rng, 4)
    before = end_to_end_metrics(preds, gts, max_distance=None)
    extra = dict(preds[0])
    # 1 km from everything, below every other score, its own copy of a mode.
    extra["centers"] = np.concatenate([preds[0]["centers"], [[1000.0, 1000.0]]])
    lowest = min([1.0] + [float(p["scores"].min()) for p in preds if len(p["scores"])])
    extra["scores"] = np.concatenate([preds[0]["scores"], [lowest / 2]])  # kept: score_threshold is 0
    extra["labels"] = np.concatenate([preds[0]["labels"], [0]])
    extra["trajs"] = np.concatenate([preds[0]["trajs"], np.full((1, K, T, 2), 1000.0)])
    extra["traj_scores"] = np.concatenate([preds[0]["traj_scores"], np.zeros((1, K))])
    after = end_to_end_metrics([extra] + preds[1:], gts, max_distance=None)
    assert after["counts"]["fp"] == before["counts"]["fp"] + 1
    if before["counts"]["tp"] > 0:
        assert after["precision"] < before["precision"]
    assert after["fp_ratio"] > before["fp_ratio"] or before["fp_ratio"] == 1.0
    for key in ("recall", "minADE", "minFDE", "MR"):
        assert after[key] == pytest.approx(before[key], nan_ok=True), key
    if not math.isnan(before["EPA"]):
        assert after["EPA"] <= before["EPA"]
    # Within the 50 m default radius nothing changes at all: the new prediction is out of range.
    assert_same_results(end_to_end_metrics(preds, gts), end_to_end_metrics([extra] + preds[1:], gts))


@pytest.mark.parametrize("trial", range(3))
def test_random_invariants(np_rng, trial):
    preds, gts = random_scenes(np_rng, 6)
    result = end_to_end_metrics(preds, gts, clip_epa=False)
    counts = result["counts"]
    assert result["precision"] + result["fp_ratio"] == pytest.approx(1.0)
    assert counts["hits"] + counts["misses"] == counts["fde_count"] <= counts["ade_count"] <= counts["tp"]
    assert counts["tp"] <= min(counts["num_pred"], counts["num_gt"])
    assert result["EPA"] == pytest.approx((counts["hits"] - 0.5 * counts["fp"]) / counts["num_gt_final"])
    for per in result["per_class"].values():
        assert per["counts"]["tp"] <= per["counts"]["num_gt"]
    for key, value in counts.items():
        assert sum(c["counts"][key] for c in result["per_class"].values()) == pytest.approx(value)
    # Perfect predictions of the same ground truth score perfectly.
    perfect = [dict(centers=g["centers"], scores=np.linspace(1, 0.5, len(g["labels"])), labels=g["labels"],
                    trajs=np.repeat(np.nan_to_num(g["future"])[:, None], K, axis=1),
                    traj_scores=np.zeros((len(g["labels"]), K))) for g in gts]
    best = end_to_end_metrics(perfect, gts)
    assert_metrics(best, precision=1.0, recall=1.0, minADE=0.0, minFDE=0.0, MR=0.0, EPA=1.0)
    assert best["mAP"] == pytest.approx(1.0)
