"""Optimal assignment for the metrics and the training losses: `scipy.optimize.linear_sum_assignment`
(a shortest-augmenting-path Hungarian method in C++) behind livip3d's input checks, and a bounded
matching built on it.

scipy is imported on the first call, so importing `livip3d.metrics` does not load it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["linear_sum_assignment", "bounded_assignment"]


def _check_cost(cost, name: str = "cost") -> np.ndarray:
    array = np.asarray(cost, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {tuple(array.shape)}")
    return array


def linear_sum_assignment(cost) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment of a rectangular cost matrix (same contract as scipy's).

    Args:
        cost: (n, m) finite real matrix (numpy array, torch tensor or nested lists).
    Returns:
        (row_ind, col_ind): int64 arrays of length min(n, m), row_ind increasing; every row (if
        n ≤ m) or every column (if n > m) is assigned once and the sum of cost[row_ind, col_ind]
        is minimal. Among optimal assignments the one found is deterministic for a given matrix
        (scipy's choice) but may change if rows or columns are permuted.
    Raises:
        ValueError: cost is not 2-D, or holds NaN or ±inf (forbid pairs with
            :func:`bounded_assignment` instead).
    """
    array = _check_cost(cost)
    if not np.isfinite(array).all():
        raise ValueError("cost holds NaN or inf; use bounded_assignment(cost, max_cost) to forbid pairs")
    rows, cols = array.shape
    if rows == 0 or cols == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy()
    from scipy.optimize import linear_sum_assignment as scipy_assignment

    row_ind, col_ind = scipy_assignment(array)
    return row_ind.astype(np.int64), col_ind.astype(np.int64)


def bounded_assignment(cost, max_cost: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching that only uses pairs with cost ≤ max_cost.

    The matching has the largest possible number of pairs and, among those, the least total cost
    (a matching of two pairs at 1.9 m beats one pair at 0.1 m). NaN entries are never used.

    Args:
        cost: (n, m) real matrix; entries > max_cost, +inf and NaN are forbidden.
        max_cost: the largest cost a pair may have (inclusive).
    Returns:
        (row_ind, col_ind): int64 arrays of equal length k ≤ min(n, m), row_ind increasing.
    """
    array = _check_cost(cost)
    allowed = np.isfinite(array) & (array <= max_cost)
    empty = np.zeros(0, dtype=np.int64)
    if not allowed.any():
        return empty, empty.copy()
    # Only rows and columns with some allowed pair can take part.
    row_keep = np.flatnonzero(allowed.any(axis=1))
    col_keep = np.flatnonzero(allowed.any(axis=0))
    sub_allowed = allowed[np.ix_(row_keep, col_keep)]
    sub = array[np.ix_(row_keep, col_keep)]
    low = sub[sub_allowed].min()
    shifted = np.where(sub_allowed, sub - low, 0.0)
    spread = shifted.max()
    size = min(sub.shape)
    # A forbidden pair costs more than any `size` allowed pairs together, so one more allowed pair
    # always lowers the total: the optimum has maximum cardinality, then minimum allowed cost.
    forbidden = size * spread + 1.0
    shifted = np.where(sub_allowed, shifted, forbidden)
    rows, cols = linear_sum_assignment(shifted)
    keep = sub_allowed[rows, cols]
    return row_keep[rows[keep]], col_keep[cols[keep]]
