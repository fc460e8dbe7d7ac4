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
from typing import Any, List, Optional, Tuple, Union

import numpy as np

from .errors import DataError, InputError
from .readers import read_text_lines

__all__ = ["Homography"]

PathLike = Union[str, "os.PathLike[str]"]
_SEPARATORS = re.compile(r"[\s,;]+")
_MAX_CONDITION = 1e12  # beyond this the matrix is singular to float64 precision
_AT_INFINITY = 1e-12  # |w| below this (relative to the scale of H (u, v, 1)) maps to infinity


def _points(value: Any, what: str) -> np.ndarray:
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
    scale). :meth:`to_ground` and :meth:`to_image` map ``(n, 2)`` point arrays either way.
    """

    def __init__(self, matrix: Any) -> None:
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
        ``H.txt`` layout). DataError with file:line for anything else."""
        path = str(path)
        rows: List[List[float]] = []
        last = 0
        for lineno, text in read_text_lines(path, "homography"):
            body = text.split("#", 1)[0].strip()
            if not body:
                continue
            last = lineno
            fields = [f for f in _SEPARATORS.split(body) if f]
            try:
                values = [float(f) for f in fields]
            except ValueError:
                raise DataError(f"{path}:{lineno}: expected three numbers, got {body[:80]!r}") from None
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
    def from_points(cls, image: Any, ground: Any) -> "Homography":
        """The homography taking ``image`` points (n, 2) to ``ground`` points (n, 2), n >= 4, no three of
        the first four on a line: exact for 4 points, least squares (normalised DLT) for more."""
        src, dst = _points(image, "image points"), _points(ground, "ground points")
        if src.shape != dst.shape or len(src) < 4:
            raise InputError(f"need the same number (>= 4) of image and ground points, got {len(src)} and {len(dst)}")

        def normaliser(p: np.ndarray) -> np.ndarray:
            c = p.mean(0)
            d = np.sqrt(((p - c) ** 2).sum(1)).mean()
            s = np.sqrt(2.0) / d if d > 0 else 1.0
            return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])

        ts, td = normaliser(src), normaliser(dst)
        a = np.c_[src, np.ones(len(src))] @ ts.T
        b = np.c_[dst, np.ones(len(dst))] @ td.T
        rows = []
        for (u, v, _), (x, y, _) in zip(a, b):
            rows.append([-u, -v, -1.0, 0.0, 0.0, 0.0, x * u, x * v, x])
            rows.append([0.0, 0.0, 0.0, -u, -v, -1.0, y * u, y * v, y])
        _, sv, vt = np.linalg.svd(np.asarray(rows))
        # 4 points: 8 equations, the solution spans the null space; more: the smallest singular value is
        # the residual and the next one must stay clear of zero
        if sv[-1 if len(sv) < 9 else -2] < 1e-9 * sv[0]:
            raise InputError("the points do not determine a homography (three or more on one line?)")
        h = np.linalg.inv(td) @ vt[-1].reshape(3, 3) @ ts
        return cls(h)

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
