"""`StreamResult`: what one `TrackStream` update returns."""
from __future__ import annotations

from typing import Any, Dict, Hashable, Iterator, Optional, Tuple

import numpy as np

from .track_state import NO_SAMPLE

__all__ = ["StreamResult", "retimed"]

_ZEROS: Dict[Any, np.ndarray] = {}


def _zeros(n: int, dtype: Any) -> np.ndarray:
    """A read-only (n,) view of zeros shared by every result (most results' coasting and age: nothing to allocate)."""
    block = _ZEROS.get(dtype)
    if block is None or block.size < n:
        block = np.zeros(max(n, 256, 0 if block is None else 2 * block.size), dtype)
        block.setflags(write=False)
        _ZEROS[dtype] = block
    return block[:n]


class StreamResult:
    """The predictions of one update: a small, read-only struct of arrays.

    Attributes
        time: the grid instant the windows end at (``g_K``, seconds, <= the update's
            timestamp).
        ids: tuple of the n predicted track ids, in no particular order.
        times: float64 ``(t_out,)``, the instants of the predicted points,
            ``time + j / fps`` for j = 1..t_out (shared by all tracks: one grid).
        positions: float32 ``(n, t_out, 2)``, read-only, row i for ``ids[i]``.
        observed: int64 ``(n,)``, real (not padded) samples in each window (``t_in``
            unless ``min_history < t_in``).
        coasting: bool ``(n,)``, True for a track missing from the current model frame whose
            last prediction is carried on (``retime=True`` only, and only within that
            prediction's horizon; all False otherwise).
        age: float64 ``(n,)``, seconds from the instant each track's prediction was made to
            ``time`` (0 unless ``retime=True``).
        restarted: tuple of the track ids this update restarted because a detection implied
            an implausible speed (``max_speed``); usually empty.

    Also a read-only mapping ``track_id -> positions (t_out, 2)``: ``len(r)``,
    ``id in r``, ``r[id]``, ``r.get(id)``, ``iter(r)`` (the ids), ``r.items()``.
    """

    __slots__ = ("time", "ids", "times", "positions", "observed", "coasting", "age", "restarted", "_index")

    def __init__(self, time: float, ids: Tuple[Hashable, ...], times: np.ndarray,
                 positions: np.ndarray, observed: np.ndarray, coasting: Optional[np.ndarray] = None,
                 age: Optional[np.ndarray] = None, restarted: Tuple[Hashable, ...] = ()) -> None:
        n = len(ids)
        coasting = _zeros(n, bool) if coasting is None else coasting
        age = _zeros(n, np.float64) if age is None else age
        put = object.__setattr__  # (the class refuses setattr: read-only)
        put(self, "time", time)
        put(self, "ids", ids)
        put(self, "times", times)
        put(self, "positions", positions)
        put(self, "observed", observed)
        put(self, "coasting", coasting)
        put(self, "age", age)
        put(self, "restarted", restarted)
        put(self, "_index", None)
        for arr in (times, positions, observed, coasting, age):
            if arr.flags.writeable:  # (setflags, not .flags.writeable = ...: that drifts memory in numpy 2.x)
                arr.setflags(write=False)

    def with_restarted(self, restarted: Tuple[Hashable, ...]) -> "StreamResult":
        """The same predictions (shared, read-only arrays) naming this update's restarted tracks."""
        return StreamResult(self.time, self.ids, self.times, self.positions, self.observed, self.coasting,
                            self.age, restarted)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("StreamResult is read-only")

    def _lookup(self) -> Dict[Hashable, int]:
        index = self._index
        if index is None:
            index = {tid: i for i, tid in enumerate(self.ids)}
            object.__setattr__(self, "_index", index)
        return index

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self.ids)

    def __contains__(self, track_id: object) -> bool:
        try:
            return track_id in self._lookup()
        except TypeError:  # unhashable: certainly not an id
            return False

    def __getitem__(self, track_id: Hashable) -> np.ndarray:
        return self.positions[self._lookup()[track_id]]

    def get(self, track_id: Hashable, default: Any = None) -> Any:
        i = self._lookup().get(track_id) if track_id in self else None
        return default if i is None else self.positions[i]

    def items(self) -> Iterator[Tuple[Hashable, np.ndarray]]:
        return zip(self.ids, self.positions)

    def as_dict(self) -> Dict[Hashable, np.ndarray]:
        return dict(self.items())

    def __repr__(self) -> str:
        return "StreamResult(time=%r, n=%d, t_out=%d, coasting=%d, restarted=%d)" % (
            self.time, len(self.ids), self.times.shape[0], int(self.coasting.sum()), len(self.restarted))


def retimed(state: Any, t: float, u: float, K: int, fps: float, t_out: int, max_gap_u: float,
            snap: float) -> StreamResult:
    """Every track's last prediction in a stream's `state` (`TrackSlots` with retime fields) re-timed to the
    update's timestamp ``t`` (grid units u); tracks not predicted at K coast while their last detection is within
    ``max_gap_u`` grid units and u within their prediction's horizon (``snap`` grid units of tolerance); instants
    past the horizon hold the last predicted point (never extrapolated)."""
    cap = state.cap
    steps = np.arange(1, t_out + 1, dtype=np.float64)
    times = t + steps / fps
    sel = (state.pred_k[:cap] != NO_SAMPLE) & (state.pred_serial[:cap] == state.serial[:cap]) \
        & (state.last_u[:cap] >= u - max_gap_u - snap) \
        & (state.pred_k[:cap] >= u - t_out - snap)  # the prediction has not run out
    slots = np.flatnonzero(sel)
    if not slots.size:
        return StreamResult(t, (), times, np.zeros((0, t_out, 2), np.float32), np.zeros(0, np.int64))
    k = state.pred_k[slots]
    q = np.minimum((u - k)[:, None] + steps[None, :], t_out)  # grid steps after each prediction, capped at its horizon
    i = np.minimum(np.floor(q).astype(np.int64), t_out - 1)
    path = state.pred_path[slots]
    rows = np.arange(slots.size)[:, None]
    a, b = path[rows, i], path[rows, i + 1]
    positions = (a + (q - i)[:, :, None] * (b - a)).astype(np.float32)
    ids = tuple([state.slot_id[s] for s in slots.tolist()])
    return StreamResult(t, ids, times, positions, state.pred_obs[slots].copy(), coasting=k != K, age=(u - k) / fps)
