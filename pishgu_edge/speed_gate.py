"""The speed gate of a `TrackStream`: which continuing tracks would step implausibly far at their new grid samples."""
from typing import Optional, Tuple

import numpy as np

from .track_state import TrackSlots

__all__ = ["implausible"]


def implausible(state: TrackSlots, C: np.ndarray, lu: np.ndarray, P: np.ndarray, u: float, K: int,
                fit: Optional[np.ndarray], max_step: float) -> Tuple[np.ndarray, np.ndarray]:
    """Per continuing track (slots C, last detections at grid units lu, new positions P): whether its
    new grid samples would step farther than max_speed / fps (from its previous sample, or along the
    segment from its previous detection), and the step it implies (NaN where nothing was measured)."""
    ncross = K - np.floor(lu).astype(np.int64)
    if C.size and ncross.min() == 1 == ncross.max():  # the usual frame that crosses: one grid point each
        lp = state.last_p[C]
        first = lp + ((K - lu) / (u - lu))[:, None] * (P - lp)  # as below with nc = 1, bit for bit
        if fit is not None:
            first += fit
        has_prev = (state.hlen[C] > 0) & (state.last_k[C] == K - 1)
        link = np.sqrt(np.square(first - state.hist[C, (K - 1) % state.hist.shape[1]]).sum(1))
        return has_prev & (link > max_step), np.where(has_prev, link, np.nan)
    out = np.zeros(C.size, dtype=bool)
    step = np.full(C.size, np.nan)
    idx = np.flatnonzero(ncross > 0)  # no new sample yet: checked when the grid is crossed
    if not idx.size:
        return out, step
    C, lu, P, nc = C[idx], lu[idx], P[idx], ncross[idx]
    lp = state.last_p[C]
    denom = u - lu  # > 0: a grid point lies in (lu, u]
    seg = np.sqrt(np.square(P - lp).sum(1)) / denom  # distance per grid step along the segment
    bad = (nc >= 2) & (seg > max_step)
    first = lp + ((K - nc + 1 - lu) / denom)[:, None] * (P - lp)  # the first new sample
    if fit is not None:  # the sample as _ingest will write it (`fit`: its corrections, 0 across gaps)
        first += fit[idx]
    prev_k = K - nc
    has_prev = (state.hlen[C] > 0) & (state.last_k[C] == prev_k)
    link = np.sqrt(np.square(first - state.hist[C, prev_k % state.hist.shape[1]]).sum(1))
    bad |= has_prev & (link > max_step)
    out[idx] = bad
    measured = has_prev | (nc >= 2)
    step[idx[measured]] = np.maximum(np.where(has_prev, link, 0.0), np.where(nc >= 2, seg, 0.0))[measured]
    return out, step
