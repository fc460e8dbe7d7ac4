"""Bounded neighbourhoods: each subject's nearest same-frame neighbours within a radius, in O(n).

One implementation for training (export/model.py) and runtime (`Predictor`), so the two cannot
drift: a model with `neighbour_radius` R > 0 in its card sees, for every subject, at most K other
subjects of its frame whose last observed positions lie closer than R (the K nearest where more do).
Anything farther has exactly no influence on it.

Small frames compare all pairs; large ones bucket subjects into R x R cells and compare each with
the 3 x 3 cells around it, so time and memory grow with n (times the local density), never n x n.
"""
from typing import Optional

import numpy as np

DENSE_MAX = 256  # below this many subjects all pairs are cheaper than the cell grid


def _dense_lists(xy: np.ndarray, frame: Optional[np.ndarray], r2: float, k: int, out: np.ndarray) -> None:
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])  # strided columns broadcast slowly
    d2 = np.square(x[:, None] - x[None]) + np.square(y[:, None] - y[None])
    near = d2 < r2
    if frame is not None:
        near &= frame[:, None] == frame[None]
    np.fill_diagonal(near, False)
    full = np.count_nonzero(near, axis=1) > k
    if 2 * np.count_nonzero(full) > len(x):  # a crowd: the k nearest of every row by one partial sort
        masked = np.where(near, d2, np.inf).astype(np.float32)  # float32 orders as well and sorts faster
        nearest = np.argpartition(masked, k - 1, axis=1)[:, :k]
        nearest[np.take_along_axis(masked, nearest, 1) == np.inf] = -1
        out[:] = nearest
        return
    if full.any():  # a few rows with more than k: the k nearest, by a partial sort of just those rows
        rows = np.flatnonzero(full)
        nearest = np.argpartition(np.where(near[rows], d2[rows], np.inf), k - 1, axis=1)[:, :k]
        near[rows] = False
        near[rows[:, None], nearest] = True
    i, j = np.nonzero(near)  # row-major: grouped by subject, at most k each
    _scatter(i, j, out)


def _scatter(i: np.ndarray, j: np.ndarray, out: np.ndarray) -> None:
    """out[i, 0..] = j for pairs sorted by i, each i with at most out.shape[1] pairs."""
    counts = np.bincount(i, minlength=out.shape[0])
    rank = np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts)
    out[i, rank] = j


def _grid_pairs(xy: np.ndarray, frame: np.ndarray, radius: float):
    """(i, j, squared distance) of the pairs i != j of one frame closer than radius, grouped by i (ascending).

    Subjects are bucketed into radius x radius cells, sorted by (frame, cell column, cell row); a neighbour
    closer than radius lies in the 3 x 3 cells around a subject's own, i.e. in three runs of consecutive
    keys (rows -1..+1 of columns -1, 0, +1), three contiguous ranges of the sorted order.
    """
    n = xy.shape[0]
    cell = np.floor(xy / radius)
    # Dense ranks per axis (of the cells and their +-1 neighbours) keep the combined key small and exact.
    rank_x = np.unique(np.concatenate([cell[:, 0] - 1, cell[:, 0], cell[:, 0] + 1]))
    rank_y = np.unique(np.concatenate([cell[:, 1] - 1, cell[:, 1], cell[:, 1] + 1]))
    cx = np.searchsorted(rank_x, cell[:, 0]).astype(np.int64)
    cy = np.searchsorted(rank_y, cell[:, 1]).astype(np.int64)
    cf = np.searchsorted(np.unique(frame), frame).astype(np.int64)
    nx, ny = len(rank_x), len(rank_y)
    key = (cf * nx + cx) * ny + cy
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    columns = (cf * nx + cx)[:, None] + np.array([-1, 0, 1])  # never wraps: the ranks include cell +- 1
    lo = np.searchsorted(sorted_key, columns * ny + (cy - 1)[:, None], "left")  # (n, 3)
    count = np.searchsorted(sorted_key, columns * ny + (cy + 1)[:, None], "right") - lo
    count, lo = count.reshape(-1), lo.reshape(-1)
    total = int(count.sum())
    slot = np.repeat(lo - (np.cumsum(count) - count), count) + np.arange(total)  # position in sorted order
    i = np.repeat(np.arange(n), count.reshape(n, 3).sum(1))
    j = order[slot]
    d2 = np.square(xy[i] - xy[j]).sum(-1)
    keep = (i != j) & (d2 < radius * radius)
    return i[keep], j[keep], d2[keep]


def _frame_pairs(xy: np.ndarray, frame: np.ndarray, r2: float):
    """(i, j, squared distance) of the pairs i != j of a frame closer than sqrt(r2), grouped by i (ascending):
    every pair within each frame, for many frames of at most DENSE_MAX subjects."""
    n = xy.shape[0]
    order = np.argsort(frame, kind="stable")
    sorted_frame = frame[order]
    starts = np.flatnonzero(np.r_[True, sorted_frame[1:] != sorted_frame[:-1]])
    sizes = np.diff(np.r_[starts, n])
    first = np.empty(n, np.int64)  # each subject's frame: where it starts in sorted order, and its size
    size = np.empty(n, np.int64)
    first[order], size[order] = np.repeat(starts, sizes), np.repeat(sizes, sizes)
    i = np.repeat(np.arange(n), size)
    slot = np.repeat(first, size) + np.arange(len(i)) - np.repeat(np.cumsum(size) - size, size)
    j = order[slot]
    d2 = np.square(xy[i] - xy[j]).sum(-1)
    keep = (i != j) & (d2 < r2)
    return i[keep], j[keep], d2[keep]


def neighbour_lists(last_xy, radius: float, k: int, frame_index: Optional[np.ndarray] = None) -> np.ndarray:
    """(n, k) int64: each subject's up to k nearest other same-frame subjects closer than `radius`, -1 padded.

    `last_xy` (n, 2) are the subjects' last observed positions; `frame_index` (n,) ints (default: one
    frame). The order within a row is not meaningful (the model sums over it). Where more than k are
    closer than `radius`, the k nearest are kept (ties at the k-th distance broken arbitrarily).
    """
    xy = np.asarray(last_xy, dtype=np.float64).reshape(-1, 2)
    n = xy.shape[0]
    out = np.full((n, k), -1, dtype=np.int64)
    if n < 2 or k < 1:
        return out
    frame = None if frame_index is None else np.asarray(frame_index, np.int64).reshape(n)
    r2 = float(radius) ** 2
    if n <= DENSE_MAX:
        _dense_lists(xy, frame, r2, k, out)
        return out
    if frame is not None and np.bincount(frame - frame.min()).max() <= DENSE_MAX:
        i, j, d2 = _frame_pairs(xy, frame, r2)  # many small frames (predict_frames): all pairs within each
    else:
        i, j, d2 = _grid_pairs(xy, np.zeros(n, np.int64) if frame is None else frame, float(radius))
    counts = np.bincount(i, minlength=n)
    full = counts > k
    if full.any():  # keep the k nearest of the subjects with more: reorder just their pairs by distance
        mine = full[i]
        sub = np.flatnonzero(mine)
        sub = sub[np.lexsort((d2[sub], i[sub]))]
        i = np.concatenate([i[~mine], i[sub]])
        j = np.concatenate([j[~mine], j[sub]])
        order = np.argsort(i, kind="stable")  # grouped by subject again, nearest first where it matters
        i, j = i[order], j[order]
    rank = np.arange(len(i)) - (np.cumsum(counts) - counts)[i]
    keep = rank < k
    out[i[keep], rank[keep]] = j[keep]
    return out


def neighbour_offsets(last_xy, lists: np.ndarray) -> np.ndarray:
    """(n, K, 2) float32: each listed neighbour's last position minus the subject's, taken in float64 (0 padding)."""
    xy = np.asarray(last_xy, dtype=np.float64).reshape(-1, 2)
    offsets = xy[np.maximum(lists, 0)] - xy[:, None, :]
    offsets[lists < 0] = 0.0
    return offsets.astype(np.float32)
