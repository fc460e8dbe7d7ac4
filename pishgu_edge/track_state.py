"""A `TrackStream`'s per-track state: one structure of per-slot arrays, a table of its fields."""
from __future__ import annotations

from typing import Any, Dict, Hashable, List, Sequence, Tuple

import numpy as np

__all__ = ["TrackSlots", "NO_SAMPLE", "KEPT_DETECTIONS", "pad_short"]

NO_SAMPLE = -(2 ** 62)  # last_k of a track without samples (and of a free slot)
KEPT_DETECTIONS = 16  # recent detections a track keeps for the history fit (one model step of a 30 FPS camera: 13)


class TrackSlots:
    """A stream's per-track state, one row per slot; a free slot holds each field's fill. Tracks map to slots
    through ``ids``; slots are handed out low first and grow by doubling, never beyond ``max_tracks``."""

    def __init__(self, t_in: int, t_out: int, retime: bool, max_tracks: int, fit: bool = False) -> None:
        # field: (shape of one row, dtype, fill of a free slot)
        self.fields: Dict[str, Tuple[Tuple[int, ...], Any, Any]] = {
            "last_u": ((), np.float64, np.inf),  # grid units of the last detection
            "last_p": ((2,), np.float64, 0.0),  # the last detection
            "last_k": ((), np.int64, NO_SAMPLE),  # grid index of the newest sample
            "hlen": ((), np.int64, 0),  # contiguous samples ending at last_k (<= t_in)
            "jumped": ((), bool, False),  # restarted by the speed gate, no plausible step since
            "serial": ((), np.int64, -1),  # changes whenever a slot's history restarts
            "hist": ((t_in, 2), np.float64, 0.0),  # ring: sample k at [k % t_in]
        }
        if retime:  # each slot's last prediction: grid index, serial, observed, window end + path
            self.fields.update({"pred_k": ((), np.int64, NO_SAMPLE), "pred_serial": ((), np.int64, -1),
                                "pred_obs": ((), np.int64, 0), "pred_path": ((t_out + 1, 2), np.float64, 0.0)})
        if fit:  # the newest KEPT_DETECTIONS detections, a ring written at det_next % KEPT_DETECTIONS
            self.fields.update({"det_u": ((KEPT_DETECTIONS,), np.float64, -np.inf),
                                "det_p": ((KEPT_DETECTIONS, 2), np.float64, 0.0),
                                "det_next": ((), np.int64, 0)})
        self.max_tracks = max_tracks
        self.ids: Dict[Hashable, int] = {}  # track id -> slot
        self.slot_id: List[Any] = []
        self.free: List[int] = []
        self.cap = 0
        for name, (shape, dtype, fill) in self.fields.items():
            setattr(self, name, np.full((0,) + shape, fill, dtype))

    def grow(self, need: int) -> None:
        old = self.cap
        new = min(self.max_tracks, max(16, 2 * old, need))
        for name, (shape, dtype, fill) in self.fields.items():
            setattr(self, name, np.concatenate([getattr(self, name), np.full((new - old,) + shape, fill, dtype)]))
        self.slot_id.extend([None] * (new - old))
        self.free.extend(range(new - 1, old - 1, -1))  # pop() hands out low slots first
        self.cap = new

    def evict(self, slots: Sequence[int]) -> None:
        for s in slots:
            s = int(s)
            del self.ids[self.slot_id[s]]
            self.slot_id[s] = None
            self.free.append(s)
        if len(slots):
            idx = np.asarray(slots, dtype=np.intp)
            for name, (_, _, fill) in self.fields.items():
                getattr(self, name)[idx] = fill


def pad_short(windows: np.ndarray, observed: np.ndarray, pad: str) -> None:
    """Complete in place the windows (n, t_in, 2) whose tracks have fewer than t_in samples (`observed` (n,)):
    back-extrapolated at the velocity of their samples (``pad="velocity"``, two or more) or the oldest repeated."""
    t_in = windows.shape[1]
    short = observed < t_in
    if short.any():
        for h in np.unique(observed[short]).tolist():
            rows = np.flatnonzero(observed == h)
            first = windows[rows, t_in - h]
            if pad == "velocity" and h >= 2:
                vel = (windows[rows, t_in - 1] - first) / (h - 1)
            else:
                vel = np.zeros_like(first)
            back = np.arange(t_in - h, 0, -1, dtype=np.float64)
            windows[rows, : t_in - h] = first[:, None, :] - back[None, :, None] * vel[:, None, :]
