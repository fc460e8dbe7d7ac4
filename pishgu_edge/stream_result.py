"""`StreamResult`: what one `TrackStream` update returns."""
from __future__ import annotations

from typing import Any, Dict, Hashable, Iterator, Optional, Tuple

import numpy as np

__all__ = ["StreamResult"]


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
        coasting = np.zeros(n, dtype=bool) if coasting is None else coasting
        age = np.zeros(n) if age is None else age
        for name, value in (("time", time), ("ids", ids), ("times", times), ("positions", positions),
                            ("observed", observed), ("coasting", coasting), ("age", age),
                            ("restarted", restarted), ("_index", None)):
            object.__setattr__(self, name, value)
        for arr in (times, positions, observed, coasting, age):
            arr.setflags(write=False)  # (not .flags.writeable = ...: that drifts memory in numpy 2.x)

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
