"""Bounded neighbourhoods: each subject's nearest same-frame neighbours within a radius, in O(n).

One implementation for training (export/model.py) and runtime (`Predictor`), so the two cannot
drift: a model with `neighbour_radius` R > 0 in its card sees, for every subject, at most K other
subjects of its frame whose last observed positions lie closer than R (the K nearest where more do).
Anything farther has exactly no influence on it.

Small frames compare all pairs (in float32 after centring the frame in float64, redone in float64
where float32 could decide wrongly); large ones bucket subjects into R x R cells and compare each
with the 3 x 3 cells around it, so time and memory grow with n (times the local density), never
n x n.
"""
from typing import Optional

import numpy as np

DENSE_MAX = 256  # below this many subjects all pairs are cheaper than the cell grid
_NO_KEY = np.int32(np.iinfo(np.int32).max)  # the sort key of a pair that is not a candidate
_KEY_INDEX_LIMIT = 256  # the dense path's sort keys hold a neighbour's index in their low 8 bits


def _dense_lists(xy: np.ndarray, frame: Optional[np.ndarray], r2: float, k: int, out: np.ndarray) -> None:
    """All pairs, in float32 on coordinates centred in float64 first (the n x n buffers stay small enough not to
    page-fault), exact where float32 could decide wrongly: pairs within its error of the radius, and rows whose
    k-th and (k+1)-th nearest are within that error (or within 2^-15) of each other, are redone in float64.

    Each pair's sort key is its squared distance's bit pattern (monotonic for non-negative floats) with the low
    8 bits replaced by the neighbour's index (n <= 256), so one vectorised partition of int32 keys yields the
    k nearest and who they are.
    """
    n = len(xy)
    centred = xy - xy.mean(0)
    x, y = centred[:, 0].astype(np.float32), centred[:, 1].astype(np.float32)
    # float32 rounding of the centred coordinates moves a squared distance by at most ~ this fraction of it
    error = 1e-6 * max(1.0, float(np.abs(centred).max()) / np.sqrt(r2))
    d2 = x[:, None] - x
    d2 *= d2
    dy = y[:, None] - y
    dy *= dy
    d2 += dy
    far = d2 >= r2
    edge = np.abs(d2 - np.float32(r2)) <= np.float32(r2 * error)
    if edge.any():  # on the radius to float32 precision: decide in float64
        i, j = np.nonzero(edge)
        far[i, j] = np.square(xy[i] - xy[j]).sum(-1) >= r2
    if frame is not None:
        far |= frame[:, None] != frame[None]
    np.fill_diagonal(far, True)
    key = d2.view(np.int32) & np.int32(~0xFF)
    key |= np.arange(n, dtype=np.int32)
    key |= far.astype(np.int32) * _NO_KEY  # all bits: no candidate (an arithmetic mask beats a masked store here)
    if n <= k:
        out[:, :n] = np.where(key == _NO_KEY, -1, key & 0xFF)
        return
    key = np.partition(key, k, axis=1)  # [:, :k] the k smallest keys, [:, k] the next one
    nearest, following = key[:, :k], key[:, k]
    out[:] = np.where(nearest == _NO_KEY, -1, nearest & 0xFF)
    kth = (nearest.max(1) & np.int32(~0xFF)).view(np.float32)
    after = (following & np.int32(~0xFF)).view(np.float32)
    unsure = np.flatnonzero((following != _NO_KEY) & (after - kth <= after * max(error, 2.0 ** -14)))
    for i in unsure:  # a near tie at the k-th distance: the k nearest by exact distances
        candidates = np.flatnonzero(~far[i])
        exact = np.square(xy[candidates] - xy[i]).sum(-1)
        out[i] = candidates[np.argpartition(exact, k - 1)[:k]]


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
    sizes = None if frame is None else np.bincount(frame - frame.min())
    # all pairs of the frame, unless it is several frames whose own pairs are far fewer (predict_frames)
    if n <= min(DENSE_MAX, _KEY_INDEX_LIMIT) and (sizes is None or 2 * int(np.square(sizes).sum()) > n * n):
        _dense_lists(xy, frame, r2, k, out)
        return out
    if sizes is not None and sizes.max() <= DENSE_MAX:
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
    own = np.arange(len(xy))[:, None]
    offsets = np.take(xy, np.where(lists < 0, own, lists), axis=0)  # padding points at the subject itself: offset 0
    offsets -= xy[:, None, :]
    return offsets.astype(np.float32)
