"""Displacement metrics (ADE, FDE, RMSE at a horizon) and the simple kinematic baselines.

All metrics take ``pred`` and ``true`` of one shape (N, T, 2) (or (T, 2) for one subject), in
the data's units, and are computed in float64. The one implementation used by eval, training
and the benchmarks.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple, Union

import numpy as np

from .errors import InputError

__all__ = ["ade", "fde", "rmse_at", "displacement", "constant_velocity", "constant_acceleration", "constant_turn_rate",
           "horizon_step", "baseline_names", "parse_baseline", "baseline_predict", "is_linear", "add_noise"]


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


def _observed(obs, t_out, need: int, what: str) -> np.ndarray:
    o = np.asarray(obs)
    if o.ndim not in (2, 3) or o.shape[-1] != 2 or o.shape[-2] < need:
        raise InputError(f"{what} needs observed positions of shape (N, T_in, 2) with T_in >= {need}, got {o.shape}")
    if isinstance(t_out, bool) or not isinstance(t_out, (int, np.integer)) or t_out < 1:
        raise InputError(f"t_out must be a positive integer, got {t_out!r}")
    return o


def _steps_ahead(t_out: int) -> np.ndarray:
    return np.arange(1, t_out + 1, dtype=np.float64)[:, None]


def _out_dtype(o: np.ndarray):
    return np.float64 if o.dtype == np.float64 else np.float32


def constant_velocity(obs, t_out: int, k: int = 1) -> np.ndarray:
    """Constant velocity from the last observed position, the velocity taken over the last ``k`` steps
    ((p[-1] - p[-1-k]) / k; k = 1 is the last step's displacement repeated, "CV"; a longer k averages out
    a tracker's jitter). ``obs`` (N, T_in, 2) (or (T_in, 2)), T_in > k -> (N, t_out, 2) absolute positions,
    float32 for float32 (or integer) input, float64 for float64 input.
    """
    o = _observed(obs, t_out, k + 1, f"constant velocity over {k} steps")
    p = o.astype(np.float64)
    velocity = (p[..., -1:, :] - p[..., -1 - k:-k, :]) / k
    return (p[..., -1:, :] + _steps_ahead(t_out) * velocity).astype(_out_dtype(o))


def constant_acceleration(obs, t_out: int, k: int = 4) -> np.ndarray:
    """Constant acceleration from the last observed position: the mean velocities over the last ``k`` steps
    and the ``k`` before them give the acceleration; the velocity at the last observation is the recent one
    advanced by half a window. Needs T_in > 2 k. Shapes and dtypes as :func:`constant_velocity`.
    """
    o = _observed(obs, t_out, 2 * k + 1, f"constant acceleration over 2 x {k} steps")
    p = o.astype(np.float64)
    last = p[..., -1:, :]
    recent = (last - p[..., -1 - k:-k, :]) / k
    before = (p[..., -1 - k:-k, :] - p[..., -1 - 2 * k:p.shape[-2] - 2 * k, :]) / k
    accel = (recent - before) / k
    velocity = recent + accel * (k / 2)
    t = _steps_ahead(t_out)
    return (last + t * velocity + 0.5 * t * t * accel).astype(_out_dtype(o))


TURN_TINY = 1e-9  # (data units per step)^2 in the turn angle's denominator: a standing subject turns by 0


def turn_per_step(recent, before, k: int) -> np.ndarray:
    """The angle per step (radians, left positive) from the mean velocity ``before`` to ``recent`` (..., 2), k steps
    apart: atan2(cross, dot) / k, written as the half-angle form 2 atan(cross / (|b||r| + dot)) that the ONNX graph
    computes too (onnx has no atan2)."""
    cross = before[..., 0] * recent[..., 1] - before[..., 1] * recent[..., 0]
    dot = (before * recent).sum(-1)
    norms = np.sqrt((before * before).sum(-1) * (recent * recent).sum(-1))
    return 2.0 * np.arctan(cross / (norms + dot + TURN_TINY)) / k


def turn_steps(t_out: int, k: int) -> np.ndarray:
    """(T,): how many steps' turn separates future step j's displacement from the mean velocity over the last k
    steps: a chord points along the tangent at its middle, k / 2 steps back for the mean, j - 1/2 ahead for step j."""
    return np.arange(1, t_out + 1) - 0.5 + k / 2


def constant_turn_rate(obs, t_out: int, k: int = 4) -> np.ndarray:
    """Constant speed and turn rate from the last observed position: the mean velocities over the last ``k`` steps
    and the ``k`` before them give the turn per step; every future step keeps the recent speed and turns on by the
    same angle (a car on a curve or a roundabout). Needs T_in > 2 k. Shapes and dtypes as :func:`constant_velocity`.
    """
    o = _observed(obs, t_out, 2 * k + 1, f"constant turn rate over 2 x {k} steps")
    p = o.astype(np.float64)
    last = p[..., -1:, :]
    recent = (last[..., 0, :] - p[..., -1 - k, :]) / k
    before = (p[..., -1 - k, :] - p[..., -1 - 2 * k, :]) / k
    omega = turn_per_step(recent, before, k)[..., None]  # (..., 1)
    angle = omega * turn_steps(t_out, k)  # (..., T): each future step's turn from the recent velocity
    along, across = np.cumsum(np.cos(angle), -1)[..., None], np.cumsum(np.sin(angle), -1)[..., None]
    left = np.stack([-recent[..., 1], recent[..., 0]], -1)[..., None, :]
    return (last + along * recent[..., None, :] + across * left).astype(_out_dtype(o))


# A user picks one of these without learning anything: CV-k and constant acceleration over k steps (the reference
# set of `best`), and constant turn rate over k steps (``ct<k>``, by name: a model may weigh it, and eval scores it).
CV_STEPS = (1, 2, 4, 8)
CA_STEPS = (2, 3, 4, 7)
KINDS = ("cv", "ca", "ct")


def baseline_names(t_in: int) -> Tuple[str, ...]:
    """The kinematic baselines that ``t_in`` observed steps allow: ``cv<k>`` (a k of 8 or more becomes the
    longest, ``t_in - 1``) and ``ca<k>`` (needs 2 k < t_in)."""
    cv = sorted({min(k, t_in - 1) for k in CV_STEPS})
    ca = [k for k in CA_STEPS if 2 * k < t_in]
    return tuple(f"cv{k}" for k in cv) + tuple(f"ca{k}" for k in ca)


def parse_baseline(name: str) -> Tuple[str, int]:
    """(``"cv"``, ``"ca"`` or ``"ct"``, k) of a baseline name (``cv`` = ``cv1``, ``cv<k>``, ``ca<k>``, ``ct<k>``,
    k >= 1)."""
    kind, steps = str(name)[:2], str(name)[2:]
    if kind not in KINDS or not (steps.isdigit() or (kind == "cv" and not steps)) \
            or (steps and (not steps.isascii() or int(steps) < 1)):
        raise InputError(f"unknown baseline {name!r}; expected cv, cv<k>, ca<k> or ct<k> with k >= 1, e.g. "
                         f"{', '.join(baseline_names(15))}, ct4")
    return kind, int(steps or 1)


def is_linear(name: str) -> bool:
    """Whether the baseline's prediction is a linear map of the track (CV-k and CA-k; constant turn rate is not)."""
    return parse_baseline(name)[0] != "ct"


def baseline_predict(name: str, obs, t_out: int) -> np.ndarray:
    """Prediction of the baseline ``name`` (see :func:`parse_baseline` and :func:`baseline_names`)."""
    kind, k = parse_baseline(name)
    predict = {"cv": constant_velocity, "ca": constant_acceleration, "ct": constant_turn_rate}[kind]
    return predict(obs, t_out, k)


def add_noise(obs, sigma: float, seed: int = 0) -> np.ndarray:
    """``obs`` plus seeded Gaussian noise of ``sigma`` (data units) on every coordinate, what a tracker's
    jitter does to observed positions; a float32 copy (``obs`` itself when sigma is 0)."""
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"noise sigma must be a finite number >= 0, got {sigma!r}")
    o = np.asarray(obs, dtype=np.float32)
    if sigma == 0:
        return o
    noise = np.random.default_rng(seed).standard_normal(o.shape) * float(sigma)
    return (o + noise).astype(np.float32)
