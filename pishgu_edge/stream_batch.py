"""The usual updates of pooled streams in one pass of array operations (`stream_group.update_together`'s fast lane).

Streams that share a `SlotPool` keep their tracks in one set of arrays. The usual update of a camera at the model's
rate lies on the grid, names only live tracks, each one grid step after its last detection, and has nothing to
evict, fit, restart or re-time: then what `TrackStream._update` does to each stream's rows is the same dozen array
operations, and this module does them for all such updates at once (a camera update cost its stream about 0.2 ms
of Python and numpy calls, most of it per call, not per track). Any other update, and any input a check might
refuse, goes through `TrackStream.updating`, which words the errors. Both lanes leave the same state and give the
same results, bit for bit (tests/test_stream_group.py).

This module is `TrackStream`'s friend: it reads and writes the stream's private state, under the pool's lock,
which the caller holds.
"""
import itertools
import math
from typing import Any, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .checks import COORD_LIMIT
from .track_state import KEPT_DETECTIONS, MAX_STEPS, SNAP, pad_short

__all__ = ["usual_updates", "accept_together", "or_error", "Waiting"]

_TIMES = (float, int, np.float64)  # timestamp types whose check is float(t); others take TrackStream's own
_NUMBERS = frozenset((float, int))


class Waiting(NamedTuple):
    """A usual update applied to its stream, waiting for the predictions of its windows (`frame`)."""
    position: int
    stream: Any
    K: int
    ready: np.ndarray  # the stream's slots (not the pool's rows)
    serials: np.ndarray
    windows: np.ndarray
    observed: np.ndarray
    time: float
    times: np.ndarray
    frame: np.ndarray  # float32 (r, t_in, 2)

    def accept(self, out: Any) -> Any:
        return self.stream._accept(self.K, self.ready, self.serials, self.windows, self.observed, out, self.time,
                                   self.times)


def accept_together(waiting: Sequence[Waiting], futures: Sequence[Any]) -> List[Any]:
    """Per `Waiting`, what ``w.accept(future)`` returns (or the ModelError it raises), with the checks and the
    copy of the well-formed float32 predictions made once for all of them (a dozen numpy calls a camera saved);
    any other prediction goes through its stream's own checks, which word the problem."""
    out: List[Any] = [None] * len(waiting)
    fast = [i for i, (w, f) in enumerate(zip(waiting, futures))
            if type(f) is np.ndarray and f.dtype == np.float32 and f.shape == (w.ready.size, w.stream.t_out, 2)]
    if fast:
        flat = np.concatenate([futures[i] for i in fast])
        finite = np.logical_and.reduce(np.isfinite(flat), axis=(1, 2))
        offset = 0
        for i in fast:
            w = waiting[i]
            r = w.ready.size
            if finite[offset:offset + r].all():
                # each result its own copy: a view would keep every camera's predictions alive while one is cached
                out[i] = w.stream._accepted(w.K, w.ready, w.serials, w.windows, w.observed,
                                            flat[offset:offset + r].copy(), w.time, w.times)
            offset += r
    for i, w in enumerate(waiting):
        if out[i] is None:
            out[i] = or_error(w.accept, futures[i])
    return out


def or_error(fn: Any, value: Any) -> Any:
    """``fn(value)``, or the exception it raises: one stream's failure answers that stream alone."""
    try:
        return fn(value)
    except Exception as e:  # noqa: BLE001 - that stream's update answers it
        return e


class _Candidate(NamedTuple):
    """An update that may be usual, as far as the stream's scalars and its ids tell."""
    position: int
    stream: Any
    t: float
    u: float  # grid units, snapped
    K: int
    slots: List[int]  # of its ids, in order
    values: List[Any]  # its positions, as given


def _candidate(position: int, stream: Any, timestamp: Any, detections: Any) -> Optional[_Candidate]:
    """The update as a `_Candidate`, or None when the stream's scalars or its ids already rule the usual pass out."""
    if (type(timestamp) not in _TIMES or type(detections) is not dict or not detections or stream.retime
            or stream._origin is None or stream._last_t is None):
        return None
    t = float(timestamp)
    if not t > stream._last_t or len(detections) > stream.max_tracks:
        return None
    u = (t - stream._origin) * stream.fps
    if not (abs(u) <= MAX_STEPS and abs(u - round(u)) <= SNAP):  # off the grid: nothing to predict yet
        return None
    u = float(round(u))
    K = math.floor(u)
    if stream._cache is not None and stream._cache[0] == K:
        return None
    if stream._fit_u > 0 and stream._ring_u - K > SNAP - stream._fit_u:  # a kept detection lies in the fit window
        return None
    ids = list(detections)
    if not set(map(type, ids)) <= {str, int}:
        return None
    get = stream._state.ids.get
    slots = [get(track_id, -1) for track_id in ids]
    if -1 in slots:  # a new track
        return None
    return _Candidate(position, stream, t, u, K, slots, list(detections.values()))


def _plain_numbers(values: List[Any]) -> bool:
    """Whether every value is a sequence of Python ints and floats (no bool, which numpy would read as 1.0; no
    nesting): one C-level pass over the elements' types. Anything else goes the streams' own way."""
    try:
        return set(map(type, itertools.chain.from_iterable(values))) <= _NUMBERS
    except TypeError:  # a value that is not a sequence
        return False


def _segments(lengths: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(owner of each element, start of each segment) of consecutive segments of `lengths` (each >= 1)."""
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.intp)
    return np.repeat(np.arange(lengths.size), lengths), starts


def usual_updates(pool: Any, entries: Sequence[Tuple[int, Any, Any, Any]]) -> Tuple[List[Tuple[int, Any]],
                                                                                     List[Waiting], List[int]]:
    """Of ``entries`` [(position, stream, timestamp, detections)] of distinct streams of `pool` (its lock held):
    applies the usual ones; returns ([(position, result)] of those with nothing ready to predict, [Waiting] of
    the others, [positions] left to `TrackStream.updating`)."""
    rest: List[int] = []
    found: List[_Candidate] = []
    for position, stream, timestamp, detections in entries:
        c = _candidate(position, stream, timestamp, detections)
        if c is None:
            rest.append(position)
        else:
            found.append(c)
    if not found:
        return [], [], rest
    flat = list(itertools.chain.from_iterable(f.values for f in found))
    arr = None
    if _plain_numbers(flat):
        try:
            arr = np.asarray(flat)
        except Exception:  # ragged or unreadable: the streams' own checks say what
            arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 2 or arr.dtype.kind not in "iuf":
        return [], [], rest + [f.position for f in found]
    P_all = arr.astype(np.float64, copy=False)
    st = pool.arrays
    t_in = st["hist"].shape[1]
    n_c = np.array([len(f.slots) for f in found], dtype=np.intp)
    cam, starts = _segments(n_c)
    base_c = np.array([f.stream._state.base for f in found], dtype=np.intp)
    rows = np.fromiter(itertools.chain.from_iterable(f.slots for f in found), np.intp, int(n_c.sum())) + base_c[cam]
    u_c = np.array([f.u for f in found])
    K_c = np.array([f.K for f in found], dtype=np.int64)
    u_r, K_r = u_c[cam], K_c[cam]
    # row by row, the tests TrackStream's own path would take another branch on
    good = np.isfinite(P_all).all(1) & (np.abs(P_all) <= COORD_LIMIT).all(1)
    lu = st["last_u"][rows]
    good &= ~((u_r - lu) > np.array([f.stream.max_gap * f.stream.fps + SNAP for f in found])[cam])  # not a restart
    good &= (K_r - np.floor(lu).astype(np.int64)) == 1  # one grid point crossed
    lp = st["last_p"][rows]
    with np.errstate(divide="ignore", invalid="ignore"):  # u == lu only where no grid point is crossed (not usual)
        first = lp + ((K_r - lu) / (u_r - lu))[:, None] * (P_all - lp)  # the speed gate's sample, as _ingest's
    has_prev = (st["hlen"][rows] > 0) & (st["last_k"][rows] == K_r - 1)
    link = np.sqrt(np.square(first - st["hist"][rows, (K_r - 1) % t_in]).sum(1))
    gated_c = np.array([f.stream._max_step is not None for f in found])
    max_step_c = np.array([math.inf if f.stream._max_step is None else f.stream._max_step for f in found])
    good &= ~(has_prev & (link > max_step_c[cam]))
    ok_c = np.logical_and.reduceat(good, starts)
    # nothing to evict: every slot of the stream seen within its timeout
    cap_c = np.array([f.stream._state.cap for f in found], dtype=np.intp)
    owner, cap_starts = _segments(cap_c)
    every = np.arange(owner.size) - cap_starts[owner] + base_c[owner]
    stale_c = np.array([f.u - f.stream.timeout * f.stream.fps - SNAP for f in found])
    ok_c &= ~np.logical_or.reduceat(st["last_u"][every] < stale_c[owner], cap_starts)
    rest += [f.position for f, ok in zip(found, ok_c.tolist()) if not ok]
    if not ok_c.any():
        return [], [], rest
    # -------- mutation, as TrackStream._update / _ingest for these updates
    keep = ok_c[cam]
    R, P, u_r, K_r, lu, lp = rows[keep], P_all[keep], u_r[keep], K_r[keep], lu[keep], lp[keep]
    st["jumped"][R[has_prev[keep] & gated_c[cam][keep]]] = False  # a plausible step since any restart
    denom = u_r - lu
    denom[denom <= 0] = 1.0
    w = ((K_r - lu) / denom)[:, None]
    st["hist"][R, K_r % t_in] = (1.0 - w) * lp + w * P
    st["hlen"][R] = np.minimum(t_in, st["hlen"][R] + 1)
    st["last_k"][R] = K_r
    st["last_u"][R] = u_r
    st["last_p"][R] = P
    fit = "det_u" in st
    if fit:
        at = st["det_next"][R] % KEPT_DETECTIONS
        st["det_u"][R, at] = u_r
        st["det_p"][R, at] = P
        st["det_next"][R] += 1
    chosen = [f for f, ok in zip(found, ok_c.tolist()) if ok]
    for f in chosen:
        stream = f.stream
        stream._last_t = f.t
        if fit:
            stream._ring_u = f.u
    # -------- the windows to predict, as TrackStream._predict
    keep_owner = ok_c[owner]
    every, owner = every[keep_owner], owner[keep_owner]
    need_c = np.array([f.stream.min_history for f in found])
    mask = (st["last_k"][every] == K_c[owner]) & (st["hlen"][every] >= need_c[owner])
    ready, ready_owner = every[mask], owner[mask]
    count_c = np.bincount(ready_owner, minlength=len(found))
    serials = st["serial"][ready]
    Kr = K_c[ready_owner]
    windows = st["hist"][ready[:, None], (Kr[:, None] - t_in + 1 + np.arange(t_in)[None, :]) % t_in]
    observed = st["hlen"][ready].copy()
    for pad in {f.stream.pad for f in chosen}:
        of_pad = np.array([f.stream.pad == pad for f in found])[ready_owner]
        if of_pad.all():
            pad_short(windows, observed, pad)
        elif of_pad.any():
            part, seen = windows[of_pad], observed[of_pad]
            pad_short(part, seen, pad)
            windows[of_pad] = part
    frames = np.ascontiguousarray(windows, dtype=np.float32)
    # each stream's grid instants, as _predict computes them (the same operations, elementwise)
    origin_c = np.array([f.stream._origin for f in found])
    fps_c = np.array([f.stream.fps for f in found])
    time_c = (origin_c + K_c / fps_c).tolist()
    times_c = origin_c[:, None] + (K_c[:, None] + found[0][1]._steps[None, :]) / fps_c[:, None]
    done: List[Tuple[int, Any]] = []
    waiting: List[Waiting] = []
    offset = 0
    for c, f in enumerate(found):
        if not ok_c[c]:
            continue
        stream, K = f.stream, f.K
        r = int(count_c[c])
        part = slice(offset, offset + r)
        offset += r
        stream._cache = None
        time, times = time_c[c], times_c[c]
        if r == 0:
            done.append((f.position, stream._nothing_ready(K, serials[part], time, times)))
        else:
            waiting.append(Waiting(f.position, stream, K, ready[part] - stream._state.base, serials[part],
                                   windows[part], observed[part], time, times, frames[part]))
    return done, waiting, rest
