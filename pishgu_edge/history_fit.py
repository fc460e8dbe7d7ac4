"""A stream's history samples fitted to every detection of the last model step, not just the two around a grid point.

A camera faster than the model sees many detections per model step; interpolating between the two around a grid
point keeps their jitter whole. `fit_correction` gives what the least-squares line through the recent ones adds to
that interpolation, computed on the residuals from it: the two detections that define the interpolation have
residual exactly 0, so a window holding only them (detections on the grid) changes nothing, bit for bit, and
linear motion, which the interpolation already reproduces, is never moved.
"""
import numpy as np


def fit_correction(det_u: np.ndarray, det_p: np.ndarray, K: int, luc: np.ndarray, lpc: np.ndarray, u: float,
                   pc: np.ndarray, span: float, snap: float) -> np.ndarray:
    """(m, 2) correction at grid point K for m tracks whose kept detections are at grid units det_u (m, kept;
    -inf where unused) and positions det_p (m, kept, 2), whose last detection before K is lpc at luc and whose
    current one is pc at u (> K or on it). The window is (K - span, u], `snap` grid units of tolerance."""
    m = len(luc)
    du = np.concatenate([det_u, np.full((m, 1), u)], axis=1)  # the current detection joins the kept ones
    dp = np.concatenate([det_p, pc[:, None]], axis=1)
    t = du - K  # grid steps from the grid point
    inside = t > snap - span
    t = np.where(inside, t, 0.0)
    along = (np.where(inside, du, 0.0) - luc[:, None]) / (u - luc)[:, None]
    line = (1.0 - along)[..., None] * lpc[:, None] + along[..., None] * pc[:, None]  # exact at both ends
    r = np.where(inside[..., None], dp - line, 0.0)
    count = inside.sum(1)[:, None]
    t_mean = t.sum(1, keepdims=True) / count
    dt = np.where(inside, t - t_mean, 0.0)
    spread = np.square(dt).sum(1)[:, None]
    slope = np.einsum("mj,mjc->mc", dt, r) / np.where(spread > 0, spread, 1.0)
    return r.sum(1) / count - slope * t_mean  # the residual line at t = 0
