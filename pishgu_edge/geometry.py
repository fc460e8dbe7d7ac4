"""Image pixels to ground-plane coordinates: a planar homography (numpy only).

A tracker on a perspective camera reports pixels, while the models predict on a bird's-eye ground
plane in metres. A 3x3 homography ``H`` maps an image point ``(u, v)`` to the ground point
``(x, y)`` with ``(x w, y w, w) = H (u, v, 1)``. It maps the ground plane exactly (a uniform scale
only does for a camera looking straight down), so a track's speed no longer depends on how far
from the camera it walks.

Get ``H`` from the camera calibration (the ETH/UCY releases ship theirs as ``H.txt``), or from four
or more image points whose ground positions you measured: :meth:`Homography.from_points`.
"""
from __future__ import annotations

import os
import re
from typing import Any, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from .errors import DataError, InputError
from .readers import read_text_lines

__all__ = ["Homography", "Fit"]

PathLike = Union[str, "os.PathLike[str]"]
_SEPARATORS = re.compile(r"[\s,;]+")
_MAX_CONDITION = 1e12  # beyond this the matrix is singular to float64 precision
_AT_INFINITY = 1e-12  # |w| below this (relative to the scale of H (u, v, 1)) maps to infinity
_CONFIDENCE = 0.995  # from_points: RANSAC stops once an all-inlier sample is this likely to have been drawn
_MAX_SAMPLES = 2000  # from_points: the most RANSAC samples (OpenCV's default)
# Plain decimal notation, ASCII digits only: what float() accepts beyond it (1_0, full-width digits, inf, nan,
# hex via float.fromhex is not float() but stays out too) is not a number in a homography file.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z", re.ASCII)


def _real(value: Any, what: str) -> None:
    """InputError for complex or bool input, which a float64 conversion would quietly turn into reals."""
    try:
        kind = np.asarray(value).dtype.kind
    except Exception:  # ragged and the like: the float64 conversion reports it
        return
    if kind in "cb":
        raise InputError(f"{what} must be real numbers, got {'complex' if kind == 'c' else 'bool'} values")


def _points(value: Any, what: str) -> np.ndarray:
    _real(value, what)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{what} must be an (n, 2) array of real numbers ({e})") from None
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{what} has shape {arr.shape}; expected (n, 2) points")
    if not np.isfinite(arr).all():
        raise InputError(f"{what} holds NaN/inf")
    return arr


class Homography:
    """A planar homography from image pixels to ground coordinates.

    ``matrix``: 3x3 real, finite and invertible (InputError otherwise), image -> ground. The
    matrix is scaled so that its largest entry is 1 in magnitude (a homography is defined up to
    scale). :meth:`to_ground` and :meth:`to_image` map ``(n, 2)`` point arrays either way. ``fit``: how
    :meth:`from_points` fitted it (`Fit`: inliers, residuals), None otherwise.
    """

    def __init__(self, matrix: Any) -> None:
        self.fit: Optional[Fit] = None
        _real(matrix, "homography")
        try:
            h = np.array(matrix, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(f"homography must be a 3x3 matrix of real numbers ({e})") from None
        if h.shape != (3, 3):
            raise InputError(f"homography has shape {h.shape}; expected 3x3")
        if not np.isfinite(h).all():
            raise InputError("homography holds NaN/inf")
        scale = np.abs(h).max()
        if scale == 0 or not np.linalg.cond(h / scale) < _MAX_CONDITION:
            raise InputError("homography is singular (not invertible): it maps the image onto a line or a point")
        self.matrix = h / scale
        self.inverse = np.linalg.inv(self.matrix)
        self.inverse /= np.abs(self.inverse).max()
        for m in (self.matrix, self.inverse):
            m.setflags(write=False)

    def __repr__(self) -> str:
        return f"Homography({self.matrix.tolist()!r})"

    @classmethod
    def from_file(cls, path: PathLike) -> "Homography":
        """Read a 3x3 matrix (image -> ground) from a text file: three rows of three numbers separated
        by spaces, tabs, commas or semicolons; blank lines and ``#`` comments are ignored (the ETH/UCY
        ``H.txt`` layout). Numbers are plain decimals (``-4.669``, ``2.5e-3``): no ``1_0``, non-ASCII digits,
        ``inf``/``nan`` or hex, which Python's ``float`` would take. DataError with file:line for anything else."""
        path = str(path)
        rows: List[List[float]] = []
        last = 0
        for lineno, text in read_text_lines(path, "homography"):
            body = text.split("#", 1)[0].strip()
            if not body:
                continue
            last = lineno
            fields = [f for f in _SEPARATORS.split(body) if f]
            odd = [f for f in fields if not _DECIMAL.match(f)]
            if odd:
                raise DataError(f"{path}:{lineno}: expected three numbers, got {body[:80]!r}: {odd[0][:40]!r} is not "
                                "a number in plain decimal notation (digits 0-9, optional sign, point and exponent)")
            values = [float(f) for f in fields]
            if len(values) != 3:
                raise DataError(f"{path}:{lineno}: expected three numbers per row of the 3x3 homography, "
                                f"got {len(values)}: {body[:80]!r}")
            if len(rows) == 3:
                raise DataError(f"{path}:{lineno}: more than three rows; expected a 3x3 homography")
            rows.append(values)
        if len(rows) != 3:
            raise DataError(f"{path}:{last or 1}: {len(rows)} row(s); expected a 3x3 homography (three rows of "
                            "three numbers, image -> ground)")
        try:
            return cls(rows)
        except InputError as e:
            raise DataError(f"{path}: {e}") from None

    @classmethod
    def from_points(cls, image: Any, ground: Any, threshold: float = 0.1, seed: int = 0) -> "Homography":
        """The homography taking ``image`` points (n, 2) to ``ground`` points (n, 2), n >= 4, no three of
        the first four on a line: exact for 4 points; for more, robust to outliers (mismatched or mis-measured
        pairs), as OpenCV's ``findHomography(..., RANSAC)``.

        RANSAC: homographies of random 4-point samples (numpy's generator seeded with ``seed``: the same
        points, the same answer) until one is, with 99.5% confidence, fitted to inliers only; a pair is an
        inlier when the homography maps its image point within ``threshold`` (ground units; 0.1 = 10 cm in
        metres) of its ground point. The best sample's inliers are then fitted by least squares (normalised
        DLT), and the inliers recomputed, until they no longer change. The result's ``fit`` says which pairs
        are inliers and how far each lands (`Fit`); InputError when half of the pairs or more disagree with
        every candidate (wrong correspondences, or a threshold too strict for the measurements).
        """
        src, dst = _points(image, "image points"), _points(ground, "ground points")
        if src.shape != dst.shape or len(src) < 4:
            raise InputError(f"need the same number (>= 4) of image and ground points, got {len(src)} and {len(dst)}")
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold < np.inf:
            raise InputError(f"threshold must be a positive number of ground units, got {threshold!r}")
        n = len(src)
        if n == 4:
            h = _dlt(src, dst)
            if h is None:
                raise InputError("the points do not determine a homography (three or more on one line?)")
            out = cls(h)
            out.fit = Fit(np.ones(4, bool), _residuals(out.matrix, src, dst), float(threshold))
            return out
        best, best_count = None, 0
        rng = np.random.default_rng(seed)
        needed, tried = _MAX_SAMPLES, 0
        while tried < needed:
            tried += 1
            sample = rng.choice(n, 4, replace=False)
            if _collinear(src[sample]) or _collinear(dst[sample]):
                continue
            h = _dlt(src[sample], dst[sample])
            if h is None:
                continue
            inliers = _residuals(h, src, dst) <= threshold
            count = int(inliers.sum())
            if count > best_count:
                best, best_count = inliers, count
                # samples for 99.5% confidence of one all-inlier sample at this inlier fraction
                miss = 1.0 - (count / n) ** 4
                needed = _MAX_SAMPLES if miss >= 1 else min(_MAX_SAMPLES, int(np.ceil(
                    np.log(1 - _CONFIDENCE) / np.log(max(miss, 1e-12)))))
        if best is None:
            raise InputError("the points do not determine a homography (three or more on one line?)")
        h = None
        for _ in range(10):  # least squares on the inliers until they settle
            refit = _dlt(src[best], dst[best])
            if refit is None:
                break
            h = refit
            inliers = _residuals(h, src, dst) <= threshold
            if np.array_equal(inliers, best) or inliers.sum() < 4:
                break
            best = inliers
        if h is None:
            raise InputError("the points do not determine a homography (three or more on one line?)")
        residuals = _residuals(h, src, dst)
        inliers = residuals <= threshold
        if 2 * int(inliers.sum()) <= n:
            raise InputError(f"no homography fits most of the points: at best {int(inliers.sum())} of {n} pairs map "
                             f"within {threshold:g} of their ground points (wrong correspondences, or a threshold "
                             "too strict for the measurements?)")
        out = cls(h)
        out.fit = Fit(inliers, residuals, float(threshold))
        return out

    @staticmethod
    def _problem(m: np.ndarray, pts: np.ndarray) -> Tuple[np.ndarray, Optional[Tuple[int, str]]]:
        """(homogeneous images of pts (n, 3), None or (index, why) of the first point without an image)."""
        p = pts @ m[:, :2].T + m[:, 2]
        w = p[:, 2]
        tiny = np.abs(w) <= _AT_INFINITY * np.abs(p).max(axis=1, initial=0.0)
        if tiny.any():
            return p, (int(np.flatnonzero(tiny)[0]), "lies on the horizon line: it maps to infinity")
        if len(w) > 1 and (w > 0).any() and (w < 0).any():
            minority = w > 0 if (w > 0).sum() < (w < 0).sum() else w < 0
            return p, (int(np.flatnonzero(minority)[0]),
                       "lies beyond the horizon line, on the other side from the rest: no point of the plane maps "
                       "there (wrong homography, or ground -> image given for image -> ground?)")
        return p, None

    def first_invalid(self, image_points: Any) -> Optional[Tuple[int, str]]:
        """None when :meth:`to_ground` maps every point, else (index, why) of the first one it cannot."""
        return self._problem(self.matrix, _points(image_points, "image points"))[1]

    def _apply(self, m: np.ndarray, pts: np.ndarray, what: str) -> np.ndarray:
        p, problem = self._problem(m, pts)
        if problem is not None:
            i, why = problem
            raise InputError(f"{what} {pts[i].tolist()} (index {i}) {why}")
        with np.errstate(over="ignore", invalid="ignore"):
            out = p[:, :2] / p[:, 2:]
        if not np.isfinite(out).all():
            raise InputError(f"{what}s: the homography maps some of them beyond float range")
        return out

    def to_ground(self, image_points: Any) -> np.ndarray:
        """Ground coordinates float64 (n, 2) of image points (n, 2) (or one point (2,) -> (1, 2)).
        InputError for points on the horizon line, or on both sides of it."""
        return self._apply(self.matrix, _points(image_points, "image points"), "image point")

    def to_image(self, ground_points: Any) -> np.ndarray:
        """Image coordinates float64 (n, 2) of ground points (n, 2): the inverse mapping."""
        return self._apply(self.inverse, _points(ground_points, "ground points"), "ground point")


class Fit(NamedTuple):
    """How `Homography.from_points` fitted: per pair, whether it is an inlier and the distance (ground units)
    from where the homography maps its image point to its ground point (inf where it maps to infinity or
    beyond the horizon)."""

    inliers: np.ndarray
    residuals: np.ndarray
    threshold: float


def _dlt(src: np.ndarray, dst: np.ndarray) -> Optional[np.ndarray]:
    """The normalised DLT homography of src -> dst (exact for 4 points, least squares for more); None when the
    points do not determine one."""

    def normaliser(p: np.ndarray) -> np.ndarray:
        c = p.mean(0)
        d = np.sqrt(((p - c) ** 2).sum(1)).mean()
        s = np.sqrt(2.0) / d if d > 0 else 1.0
        return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])

    ts, td = normaliser(src), normaliser(dst)
    a = np.c_[src, np.ones(len(src))] @ ts.T
    b = np.c_[dst, np.ones(len(dst))] @ td.T
    u, v, x, y = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    zero, one = np.zeros(len(a)), np.ones(len(a))
    rows = np.empty((2 * len(a), 9))
    rows[0::2] = np.stack([-u, -v, -one, zero, zero, zero, x * u, x * v, x], 1)
    rows[1::2] = np.stack([zero, zero, zero, -u, -v, -one, y * u, y * v, y], 1)
    _, sv, vt = np.linalg.svd(rows, full_matrices=len(rows) < 9)  # V in full; U only as far as needed
    # 4 points: 8 equations, the solution spans the null space; more: the smallest singular value is
    # the residual and the next one must stay clear of zero
    if sv[-1 if len(sv) < 9 else -2] < 1e-9 * sv[0]:
        return None
    h = np.linalg.inv(td) @ vt[-1].reshape(3, 3) @ ts
    scale = np.abs(h).max()
    if not scale > 0 or not np.linalg.cond(h / scale) < _MAX_CONDITION:
        return None
    return h / scale


def _residuals(h: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distance from H(src) to dst per pair; inf for points H maps to infinity or beyond the horizon (w of the
    other sign from the majority's)."""
    p = src @ h[:, :2].T + h[:, 2]
    w = p[:, 2]
    sign = 1.0 if (w > 0).sum() >= (w < 0).sum() else -1.0
    ok = w * sign > _AT_INFINITY * np.abs(p).max(axis=1, initial=0.0)
    out = np.full(len(src), np.inf)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        mapped = p[ok, :2] / w[ok, None]
        out[ok] = np.sqrt(np.square(mapped - dst[ok]).sum(1))
    out[~np.isfinite(out)] = np.inf
    return out


def _collinear(p: np.ndarray) -> bool:
    """Whether any three of four points are (nearly) on one line."""
    scale = max(float(np.abs(p - p.mean(0)).max()), 1e-300) ** 2
    for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        (ax, ay), (bx, by) = p[j] - p[i], p[k] - p[i]
        if abs(ax * by - ay * bx) <= 1e-9 * scale:
            return True
    return False
