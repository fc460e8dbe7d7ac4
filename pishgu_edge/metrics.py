"""Displacement metrics (ADE, FDE, RMSE at a horizon) and the constant-velocity baseline.

All metrics take ``pred`` and ``true`` of one shape (N, T, 2) (or (T, 2) for one subject), in
the data's units, and are computed in float64. The one implementation used by eval, training
and the benchmarks.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple, Union

import numpy as np

from .errors import InputError

__all__ = ["ade", "fde", "rmse_at", "displacement", "constant_velocity", "horizon_step"]


def _pair(pred, true) -> Tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise InputError(f"pred shape {p.shape} differs from true shape {t.shape}")
    if p.ndim not in (2, 3) or p.shape[-1] != 2:
        raise InputError(f"expected positions of shape (N, T, 2) or (T, 2), got {p.shape}")
    if p.size == 0:
        raise InputError(f"no samples to score (shape {p.shape})")
    if not np.isfinite(p).all():
        raise InputError("pred holds NaN or infinite values")
    if not np.isfinite(t).all():
        raise InputError("true holds NaN or infinite values")
    return p, t


def displacement(pred, true) -> np.ndarray:
    """L2 error per sample and step: float64 (N, T) (or (T,))."""
    p, t = _pair(pred, true)
    return np.sqrt(((p - t) ** 2).sum(axis=-1))


def ade(pred, true) -> float:
    """Average displacement error: mean L2 error over all steps and samples."""
    return float(displacement(pred, true).mean())


def fde(pred, true) -> float:
    """Final displacement error: mean L2 error at the last step."""
    return float(displacement(pred, true)[..., -1].mean())


def horizon_step(fps: float, seconds: float, t_out: int) -> int:
    """0-based index of the predicted step ``seconds`` after the last observation at ``fps``.

    Step k (0-based) lies (k+1)/fps seconds ahead; ``seconds * fps`` must be a whole number of
    steps in 1..t_out.
    """
    if not (fps > 0) or not np.isfinite(fps):
        raise InputError(f"fps must be a positive number, got {fps!r}")
    steps = float(seconds) * float(fps)
    k = int(round(steps))
    if abs(steps - k) > 1e-6 or not 1 <= k <= t_out:
        raise InputError(f"horizon {seconds} s at {fps} FPS is step {steps:g}; expected a whole "
                         f"step in 1..{t_out} ({t_out / fps:g} s)")
    return k - 1


def rmse_at(pred, true, fps: float, seconds: Union[float, Sequence[float]]):
    """RMSE of the L2 error at ``seconds`` ahead: sqrt(mean over samples of the squared
    displacement at that step), as in the paper's NGSIM table. ``seconds`` a number -> float,
    a sequence -> list of floats."""
    p, t = _pair(pred, true)
    sq = ((p - t) ** 2).sum(axis=-1)  # (N, T) or (T,)
    t_out = sq.shape[-1]
    scalar = np.ndim(seconds) == 0
    secs = [seconds] if scalar else list(seconds)  # type: ignore[arg-type]
    out: List[float] = []
    for s in secs:
        k = horizon_step(fps, s, t_out)
        out.append(float(np.sqrt(sq[..., k].mean())))
    return out[0] if scalar else out


def constant_velocity(obs, t_out: int) -> np.ndarray:
    """Constant-velocity prediction: the last observed step's displacement repeated.

    ``obs`` (N, T_in, 2) (or (T_in, 2)), T_in >= 2 -> (N, t_out, 2) absolute positions, float32
    for float32 (or integer) input, float64 for float64 input.
    """
    o = np.asarray(obs)
    if o.ndim not in (2, 3) or o.shape[-1] != 2 or o.shape[-2] < 2:
        raise InputError(f"expected observed positions of shape (N, T_in, 2) with T_in >= 2, "
                         f"got {o.shape}")
    if isinstance(t_out, bool) or not isinstance(t_out, (int, np.integer)) or t_out < 1:
        raise InputError(f"t_out must be a positive integer, got {t_out!r}")
    dtype = np.float64 if o.dtype == np.float64 else np.float32
    o = o.astype(np.float64)
    last = o[..., -1:, :]
    step = last - o[..., -2:-1, :]
    k = np.arange(1, t_out + 1, dtype=np.float64)[:, None]
    return (last + k * step).astype(dtype)
