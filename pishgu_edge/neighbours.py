"""Bounded neighbourhoods: each subject's nearest same-frame neighbours within a radius, in O(n K).

One implementation for training (export/model.py) and runtime (`Predictor`), so the two cannot
drift: a model with `neighbour_radius` R > 0 in its card sees, for every subject, at most K other
subjects of its frame whose last observed positions lie closer than R (the K nearest where more do).
Anything farther has exactly no influence on it.

The rule, exactly: distances are compared as float64 squared distances ``dx * dx + dy * dy`` of the
float64 positions; a subject's list holds the K smallest (squared distance, index) pairs among the
others of its frame with squared distance < R * R, so of equally distant subjects the lower index
comes first (subjects at one spot included). Small frames compare all pairs (in float32 after centring
the frame in float64, redone in float64 where float32 could decide wrongly), many frames of at most FRAME_MAX
subjects all pairs within each frame (in float64, frames of like size side by side); larger inputs query a
k-d tree (scipy's cKDTree) of the distinct positions, so time and memory grow as n K for any input:
co-located subjects, grids and dense crowds alike, never n x n.
"""
from typing import Optional

import numpy as np

from .errors import InputError

DENSE_MAX = 256  # up to this many subjects all pairs are cheaper than the tree
FRAME_MAX = 32  # many frames of at most this many subjects (camera frames predicted together): all pairs per frame
_BLOCK_PAIRS = 1 << 18  # pairs of the per-frame path computed at once
_NO_KEY = np.int32(np.iinfo(np.int32).max)  # the sort key of a pair that is not a candidate
_KEY_INDEX_LIMIT = 256  # the dense path's sort keys hold a neighbour's index in their low 8 bits
_CHUNK = 8192  # spots the tree path queries at once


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
        out[i] = candidates[np.lexsort((candidates, exact))[:k]]  # ties: the lower index


def _frame_lists(xy: np.ndarray, frame: np.ndarray, r2: float, k: int, out: np.ndarray) -> None:
    """All pairs within each frame, in float64. Frames are grouped by size class (up to 2, 4, ..., FRAME_MAX
    subjects: a frame's pairs are padded at most 4x) and laid side by side in blocks of (frames, m, m) squared
    distances of at most _BLOCK_PAIRS pairs; each row sorted by (distance, index)."""
    n = len(xy)
    order = np.argsort(frame, kind="stable")  # grouped by frame, by index within each
    grouped = frame[order]
    starts = np.flatnonzero(np.r_[True, grouped[1:] != grouped[:-1]])
    sizes = np.diff(np.r_[starts, n])
    size_class = np.ceil(np.log2(np.maximum(sizes, 2))).astype(np.int64)
    for c in np.unique(size_class).tolist():
        frames = np.flatnonzero(size_class == c)
        m = int(sizes[frames].max())
        members = np.full((len(frames), m), -1, np.int64)  # each frame's subjects, by index, -1 padded
        count = sizes[frames]
        rows = np.repeat(np.arange(len(frames)), count)
        slot = np.arange(len(rows)) - np.repeat(np.cumsum(count) - count, count)
        members[rows, slot] = order[np.repeat(starts[frames], count) + slot]
        width, outside = min(k, m), ~np.eye(m, dtype=bool)
        step = max(1, _BLOCK_PAIRS // (m * m))
        for first in range(0, len(frames), step):
            block = members[first:first + step]
            valid = block >= 0
            p = xy[np.maximum(block, 0)]  # (frames, m, 2)
            d2 = np.square(p[:, :, None, :] - p[:, None, :, :]).sum(-1)  # the rule's float64 dx * dx + dy * dy
            d2[~(valid[:, :, None] & valid[:, None, :] & outside) | (d2 >= r2)] = np.inf
            by = np.argsort(d2, axis=2, kind="stable")[:, :, :width]  # ties: the lower slot, i.e. the lower index
            near = np.take_along_axis(np.broadcast_to(block[:, None, :], d2.shape), by, 2)
            near[np.isinf(np.take_along_axis(d2, by, 2))] = -1
            out[block[valid], :width] = near[valid]


def _spots(xy: np.ndarray, frame: Optional[np.ndarray], width: int):
    """Subjects grouped by spot (equal frame and float64 position), spots numbered in the order of their
    lowest-index subject: each subject's spot (n,), each spot's subject count (m,) and its first `width`
    subjects by index (m, width), -1 padded; None where no two subjects share a spot."""
    n = len(xy)
    order = np.lexsort((xy[:, 1], xy[:, 0]) if frame is None else (xy[:, 1], xy[:, 0], frame))  # stable
    moved = (np.diff(xy[order], axis=0) != 0).any(1)
    if frame is not None:
        moved |= np.diff(frame[order]) != 0
    starts = np.flatnonzero(np.r_[True, moved])
    if len(starts) == n:  # the usual case: every subject on a spot of its own (spot i is subject i)
        return None
    counts = np.diff(np.r_[starts, n])
    renumber = np.empty(len(starts), np.int64)  # lexsort's spot -> spot in order of its first subject
    renumber[np.argsort(order[starts], kind="stable")] = np.arange(len(starts))
    spot = np.empty(n, np.int64)
    spot[order] = renumber[np.repeat(np.arange(len(starts)), counts)]
    rank = np.arange(n) - np.repeat(starts, counts)  # within its spot, by index
    keep = rank < width
    members = np.full((len(starts), width), -1, np.int64)
    members[spot[order[keep]], rank[keep]] = order[keep]
    return spot, counts[np.argsort(renumber)], members


def _tree_lists(xy: np.ndarray, frame: Optional[np.ndarray], radius: float, k: int, out: np.ndarray) -> None:
    """The lists by a k-d tree of the distinct spots; see the module notes for the rule.

    Each spot needs its k1 = k + 1 smallest (squared distance, index) subjects (its own, at distance 0, first);
    each of its subjects takes those minus itself. The tree gives a spot's `width` nearest spots, enough where the
    k1-th subject is strictly nearer than the last of them, or where the tree found fewer (all within the radius).
    Rows where neither holds (ties or near ties across the cut) ask again for twice as many, so every row is exact
    and the work is n K plus, for those few rows, the size of their ties.
    """
    from scipy.spatial import cKDTree  # imported here: small frames never need it

    n, k1 = len(xy), k + 1
    r2 = radius * radius
    spots = _spots(xy, frame, k1)
    single = spots is None
    spot, counts, members = (None, None, None) if single else spots
    m = n if single else len(counts)
    where = xy if single else xy[members[:, 0]]
    if frame is None:
        points = where
    else:  # frames 4 R apart along a third axis: never within the radius of each other
        rank = np.unique(frame, return_inverse=True)[1].reshape(-1)
        points = np.column_stack([where, (rank if single else rank[members[:, 0]]) * (4.0 * radius)])
    tree = cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=False)
    bound = radius * (1 + 1e-9)  # the tree's own rounding never hides one within the radius
    padded = np.vstack([where, np.full((1, 2), np.inf)])  # "not found" (index m) lies at infinity
    nearest = np.full((m, k1), -1, np.int64)
    for start in range(0, m, _CHUNK):  # in chunks: the temporaries stay small; in the tree's order: ~30% faster
        rows = tree.indices[start:start + _CHUNK]
        width = min(m, k1 + 1)  # one spare spot settles most rows; the others ask again
        while rows.size:
            dist, found = tree.query(points[rows], k=width, distance_upper_bound=bound)
            dist, found = dist.reshape(len(rows), width), found.reshape(len(rows), width)
            complete = (found[:, -1] == m) | (width == m)  # every spot within the radius is here
            found.sort(axis=1)  # by index, so that the stable sort by distance below breaks ties by index
            d2 = np.square(padded[found] - where[rows][:, None]).sum(-1)
            d2[d2 >= r2] = np.inf
            by = np.argsort(d2, axis=1, kind="stable")
            found, d2 = np.take_along_axis(found, by, 1), np.take_along_axis(d2, by, 1)
            if single:
                chosen = np.where(np.isinf(d2[:, :k1]), -1, found[:, :k1])
                reach = d2[:, k1 - 1] if width >= k1 else np.full(len(rows), np.inf)
            else:
                chosen, reach = _expand(found, d2, counts, members, k1)
            reach = np.where(np.isinf(reach), r2, reach)  # fewer than k1: the answer reaches the radius
            done = complete | (reach < dist[:, -1] ** 2 * (1 - 1e-9))  # nothing unseen can be as near
            nearest[rows[done], :chosen.shape[1]] = chosen[done]
            rows = rows[~done]
            width = min(m, 2 * width)
    lists = nearest if single else nearest[spot]  # (n, k1): the subject itself among them, unless k1 others share
    small = np.int8 if k < 127 else np.int64  # small index arrays where they fit
    skip = np.cumsum(lists[:, :k] == np.arange(n)[:, None], axis=1, dtype=small)  # 1 from its own column on
    skip += np.arange(k, dtype=small)
    out[:] = np.take_along_axis(lists, skip, 1)


def _expand(found: np.ndarray, d2: np.ndarray, counts: np.ndarray, members: np.ndarray, k1: int):
    """Spots (rows sorted by distance) to subjects: each row's k1 smallest (squared distance, index) subjects,
    -1 padded, and the squared distance of the k1-th (inf where fewer)."""
    rows, width = found.shape
    take = np.where(np.isinf(d2), 0, np.minimum(counts[np.minimum(found, len(counts) - 1)], k1))
    total = np.cumsum(take, axis=1)
    cut = np.minimum((total < k1).sum(1), width - 1)  # the column holding the k1-th subject
    level = d2[np.arange(rows), cut]
    take[d2 > level[:, None]] = 0  # beyond the k1-th subject's distance: not needed (its ties are)
    r, c = np.nonzero(take)
    counts_rc = take[r, c]
    row = np.repeat(r, counts_rc)
    slot = np.arange(len(row)) - np.repeat(np.cumsum(counts_rc) - counts_rc, counts_rc)
    subject = members[np.repeat(found[r, c], counts_rc), slot]
    dist = np.repeat(d2[r, c], counts_rc)
    order = np.lexsort((subject, dist, row))
    row, subject, dist = row[order], subject[order], dist[order]
    first = np.searchsorted(row, np.arange(rows))
    place = np.arange(len(row)) - first[row]
    keep = place < k1
    chosen = np.full((rows, k1), -1, np.int64)
    chosen[row[keep], place[keep]] = subject[keep]
    reach = np.full(rows, np.inf)
    full = place == k1 - 1
    reach[row[full]] = dist[full]
    return chosen, reach


def neighbour_lists(last_xy, radius: float, k: int, frame_index: Optional[np.ndarray] = None) -> np.ndarray:
    """(n, k) int64: each subject's up to k nearest other same-frame subjects closer than `radius`, -1 padded.

    `last_xy` (n, 2) are the subjects' last observed positions (finite); `frame_index` (n,) ints (default: one
    frame). The order within a row is not meaningful (the model sums over it). Where more than k are closer
    than `radius`, the k nearest are kept; of equally distant ones the lower index (see the module notes for
    the exact rule). Time and memory O(n k) whatever the positions.
    """
    xy = np.asarray(last_xy, dtype=np.float64).reshape(-1, 2)
    n = xy.shape[0]
    out = np.full((n, k), -1, dtype=np.int64)
    if n < 2 or k < 1:
        return out
    if not np.isfinite(xy).all():
        raise InputError("neighbour positions must be finite numbers")
    frame = None if frame_index is None else np.asarray(frame_index, np.int64).reshape(n)
    sizes = None if frame is None else np.unique(frame, return_counts=True)[1]  # (any ids: not bincount's range)
    # all pairs of the frame, unless it is several frames whose own pairs are far fewer (predict_frames)
    if n <= min(DENSE_MAX, _KEY_INDEX_LIMIT) and (sizes is None or 2 * int(np.square(sizes).sum()) > n * n):
        _dense_lists(xy, frame, float(radius) ** 2, k, out)
    elif sizes is not None and int(sizes.max()) <= FRAME_MAX:
        _frame_lists(xy, frame, float(radius) ** 2, k, out)
    else:
        _tree_lists(xy, frame, float(radius), k, out)
    return out


def neighbour_offsets(last_xy, lists: np.ndarray) -> np.ndarray:
    """(n, K, 2) float32: each listed neighbour's last position minus the subject's, taken in float64 (0 padding)."""
    xy = np.asarray(last_xy, dtype=np.float64).reshape(-1, 2)
    own = np.arange(len(xy))[:, None]
    offsets = np.take(xy, np.where(lists < 0, own, lists), axis=0)  # padding points at the subject itself: offset 0
    offsets -= xy[:, None, :]
    return offsets.astype(np.float32)
