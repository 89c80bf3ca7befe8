"""Optimal assignment (Kuhn–Munkres with potentials, shortest augmenting paths) in numpy.

Written here so that neither the metrics nor the training losses need scipy. The algorithm is the
classic O(n² m) Hungarian method with row/column potentials (one shortest augmenting path per
row, Dijkstra-like over the columns with reduced costs), the inner loop over columns vectorized.
"""
from __future__ import annotations

import numpy as np

__all__ = ["linear_sum_assignment", "bounded_assignment"]


def _check_cost(cost, name: str = "cost") -> np.ndarray:
    array = np.asarray(cost, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {tuple(array.shape)}")
    return array


def _assign_rows_to_columns(cost: np.ndarray) -> np.ndarray:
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


def linear_sum_assignment(cost) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment of a rectangular cost matrix (same contract as scipy's).

    Args:
        cost: (n, m) finite real matrix (numpy array, torch tensor or nested lists).
    Returns:
        (row_ind, col_ind): int64 arrays of length min(n, m), row_ind increasing; every row (if
        n ≤ m) or every column (if n > m) is assigned once and the sum of cost[row_ind, col_ind]
        is minimal. Among optimal assignments the one found is deterministic for a given matrix
        (argmin ties go to the lowest index) but may change if rows or columns are permuted.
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
    if rows <= cols:
        return np.arange(rows, dtype=np.int64), _assign_rows_to_columns(array)
    row_of_col = _assign_rows_to_columns(array.T)
    order = np.argsort(row_of_col)
    return row_of_col[order], order.astype(np.int64)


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
