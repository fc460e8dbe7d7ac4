"""Numpy readers for trajectory data and the scene windows built from them.

Shared by training (``export``), ``pishgu-edge eval`` and ``pishgu-edge predict``, so that every
part of the project counts samples the same way.

Formats
-------
* Social-GAN text (ETH/UCY): ``frame id x y`` per line, tab or any whitespace -> :func:`read_sgan`,
  windows by :func:`sgan_windows` (the Social-GAN loader's construction, see there).
* MOTChallenge tracker output: ``frame, id, left, top, width, height, conf, ...`` -> :func:`read_mot`.
* NGSIM US-101 as converted by CommonRoad (one CSV, 27 scenarios) -> :func:`us101_windows`.
* NGSIM urban-arterial vehicle CSVs (``scenario,frame,id,x,y``, one file per scene) ->
  :func:`read_vehicle_csv`, :func:`vehicle_windows` (the US-101 window rule).

Every reader takes UTF-8 text (a byte order mark is skipped) and raises :class:`DataError` with
``file:line`` for anything it cannot use: bytes that are not UTF-8, missing or malformed fields,
non-integer ids, NaN/inf or coordinates beyond +-:data:`~pishgu_edge.tracks.COORD_LIMIT`, a track
twice at one instant.

:func:`detect_kind` tells the formats apart from a path's content; :func:`load_windows` picks the
reader with it.

A *scene* is one graph: every subject kept in one window of one file (or scenario). The samples of
one scene are contiguous in a :class:`Windows`, scenes in reading order.
"""
from __future__ import annotations

import codecs
import csv
import functools
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .domains import ETH_UCY_SPLITS, Domain, get_domain
from .errors import DataError
from .tracks import COORD_LIMIT

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "TrackRows", "Windows", "Scene", "read_sgan", "read_mot", "windows_from_rows", "sgan_windows",
    "read_us101", "us101_windows", "US101_SPLITS", "US101_VAL", "US101_TEST", "us101_split_of",
    "ScenarioRows", "read_vehicle_csv", "vehicle_windows", "VEHICLE_COLUMNS",
    "KINDS", "KIND_NAMES", "KIND_LAYOUTS", "KIND_RATES", "LABELLED_KINDS", "TRACK_KINDS", "detect_kind",
    "default_domain", "check_rate_units", "load_windows", "concat_windows", "read_text_lines", "MAX_INTEGER",
    "data_files", "FOLDER_SUFFIX",
]


# --------------------------------------------------------------------------------------------
# Result types
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TrackRows:
    """Per-row tracks as read from a file, in file order.

    ``frame`` int64 (R,), ``track`` int64 (R,), ``xy`` float64 (R, 2), ``line`` int64 (R,) the
    1-based line number of each row in ``source`` (for error messages).
    """

    frame: np.ndarray
    track: np.ndarray
    xy: np.ndarray
    line: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return int(self.frame.shape[0])


class Scene(NamedTuple):
    """One scene (one graph) of a :class:`Windows`."""

    index: int
    source: str
    first_frame: int
    track: np.ndarray  # int64 (n,)
    obs: np.ndarray  # float32 (n, T_in, 2)
    fut: np.ndarray  # float32 (n, T_out, 2)


@dataclass(frozen=True, eq=False)
class Windows:
    """Samples grouped into scenes.

    ``obs`` float32 (N, T_in, 2) observed positions, oldest first; ``fut`` float32 (N, T_out, 2)
    true future positions; ``scene`` int64 (N,) scene index of each sample (non-decreasing);
    ``scene_starts`` int64 (S+1,) so that scene ``s`` is ``scene_starts[s]:scene_starts[s+1]``;
    ``track`` int64 (N,) track id of each sample; ``scene_source`` (S,) the file or scenario each
    scene comes from and ``scene_frame`` int64 (S,) the frame id (or time step) of its first
    observed step.
    """

    obs: np.ndarray
    fut: np.ndarray
    scene: np.ndarray
    scene_starts: np.ndarray
    track: np.ndarray
    scene_source: Tuple[str, ...]
    scene_frame: np.ndarray

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        if self.obs.ndim != 3 or self.obs.shape[2] != 2 or self.fut.ndim != 3 \
                or self.fut.shape[2] != 2 or self.fut.shape[0] != n:
            raise DataError(f"Windows: obs {self.obs.shape} / fut {self.fut.shape} are not "
                            "(N, T_in, 2) / (N, T_out, 2)")
        s = len(self.scene_source)
        if self.scene.shape != (n,) or self.track.shape != (n,) \
                or self.scene_starts.shape != (s + 1,) or self.scene_frame.shape != (s,):
            raise DataError(f"Windows: inconsistent scene arrays for {n} samples / {s} scenes")
        if s and (self.scene_starts[0] != 0 or self.scene_starts[-1] != n
                  or np.any(np.diff(self.scene_starts) <= 0)):
            raise DataError("Windows: scene_starts must rise strictly from 0 to N")
        if not s and n:
            raise DataError("Windows: samples without scenes")

    # ---- sizes ----
    @property
    def n_samples(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_scenes(self) -> int:
        return len(self.scene_source)

    @property
    def t_in(self) -> int:
        return int(self.obs.shape[1])

    @property
    def t_out(self) -> int:
        return int(self.fut.shape[1])

    def __len__(self) -> int:
        return self.n_samples

    def scene_sizes(self) -> np.ndarray:
        """Subjects per scene, int64 (S,)."""
        return np.diff(self.scene_starts)

    # ---- access ----
    def scene_slice(self, i: int) -> slice:
        if not -self.n_scenes <= i < self.n_scenes:
            raise IndexError(f"scene {i} out of range for {self.n_scenes} scenes")
        i %= self.n_scenes
        return slice(int(self.scene_starts[i]), int(self.scene_starts[i + 1]))

    def get_scene(self, i: int) -> Scene:
        sl = self.scene_slice(i)
        i %= self.n_scenes
        return Scene(i, self.scene_source[i], int(self.scene_frame[i]), self.track[sl],
                     self.obs[sl], self.fut[sl])

    def scenes(self) -> Iterator[Scene]:
        """Iterate over the scenes in order."""
        for i in range(self.n_scenes):
            yield self.get_scene(i)

    def __iter__(self) -> Iterator[Scene]:
        return self.scenes()

    def take_scenes(self, indices: Sequence[int]) -> "Windows":
        """A new Windows holding the given scenes (in the given order), re-indexed from 0."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_scenes):
            raise IndexError(f"scene indices out of range for {self.n_scenes} scenes")
        sizes = self.scene_sizes()[idx]
        rows = _ranges(self.scene_starts[idx], sizes)
        return Windows(
            obs=self.obs[rows], fut=self.fut[rows],
            scene=np.repeat(np.arange(idx.size, dtype=np.int64), sizes),
            scene_starts=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            track=self.track[rows],
            scene_source=tuple(self.scene_source[i] for i in idx),
            scene_frame=self.scene_frame[idx])

    @staticmethod
    def empty(t_in: int, t_out: int) -> "Windows":
        return Windows(obs=np.zeros((0, t_in, 2), np.float32), fut=np.zeros((0, t_out, 2), np.float32),
                       scene=np.zeros(0, np.int64), scene_starts=np.zeros(1, np.int64),
                       track=np.zeros(0, np.int64), scene_source=(),
                       scene_frame=np.zeros(0, np.int64))

    @staticmethod
    def concat(parts: Sequence["Windows"]) -> "Windows":
        """Concatenate several Windows; scenes are re-indexed in order."""
        return concat_windows(parts)


def concat_windows(parts: Sequence[Windows]) -> Windows:
    """Concatenate several :class:`Windows` (same T_in / T_out); scenes are re-indexed in order."""
    parts = list(parts)
    if not parts:
        raise DataError("concat_windows: nothing to concatenate")
    t_in, t_out = parts[0].t_in, parts[0].t_out
    for w in parts[1:]:
        if (w.t_in, w.t_out) != (t_in, t_out):
            raise DataError(f"concat_windows: horizons differ ({t_in}/{t_out} vs {w.t_in}/{w.t_out})")
    if len(parts) == 1:
        return parts[0]
    scene_off = np.cumsum([0] + [w.n_scenes for w in parts[:-1]])
    sample_off = np.cumsum([0] + [w.n_samples for w in parts[:-1]])
    return Windows(
        obs=np.concatenate([w.obs for w in parts]),
        fut=np.concatenate([w.fut for w in parts]),
        scene=np.concatenate([w.scene + o for w, o in zip(parts, scene_off)]).astype(np.int64),
        scene_starts=np.concatenate(
            [[0]] + [w.scene_starts[1:] + o for w, o in zip(parts, sample_off)]).astype(np.int64),
        track=np.concatenate([w.track for w in parts]).astype(np.int64),
        scene_source=tuple(s for w in parts for s in w.scene_source),
        scene_frame=np.concatenate([w.scene_frame for w in parts]).astype(np.int64))


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + l) for each (s, l), vectorised."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.cumsum(lengths) - lengths
    return np.repeat(np.asarray(starts, np.int64) - offs, lengths) + np.arange(total, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------
#: Largest accepted ``|frame|`` or ``|id|``: every integer up to it is exact in a float64.
MAX_INTEGER = 2 ** 53


def _integral(value: float, what: str, path: str, lineno: int) -> int:
    if not value.is_integer():
        raise DataError(f"{path}:{lineno}: {what} {value!r} is not an integer")
    if abs(value) > MAX_INTEGER:
        raise DataError(f"{path}:{lineno}: {what} {value:g} is beyond +-2**53; expected an integer id")
    return int(value)


def _check_coordinates(values: Sequence[float], text: str, path: str, lineno: int) -> None:
    """Finite coordinates within +-COORD_LIMIT (the stream's bound), else DataError at path:line."""
    for v in values:
        if not math.isfinite(v):
            raise DataError(f"{path}:{lineno}: non-finite value in {text.strip()[:80]!r}")
        if abs(v) > COORD_LIMIT:
            raise DataError(f"{path}:{lineno}: coordinate {v:g} is beyond +-{COORD_LIMIT:g}; expected "
                            f"positions in metres or pixels, got {text.strip()[:80]!r}")


def read_text_lines(path: str, what: str) -> Iterator[Tuple[int, str]]:
    """(1-based line number, text) of every line of a UTF-8 text file; a UTF-8 byte order mark at its
    start is skipped. DataError naming the file when it cannot be read, and file:line at the first
    byte that is not UTF-8."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a folder, device or pipe (which could block open)
            raise DataError(f"{path}: cannot open {what} file: not a regular file")
        fh = open(path, "rb")
    except OSError as e:
        raise DataError(f"{path}: cannot open {what} file: {e.strerror or e}") from None
    with fh:
        lineno = 0
        try:
            for lineno, raw in enumerate(fh, 1):
                if lineno == 1 and raw.startswith(codecs.BOM_UTF8):
                    raw = raw[len(codecs.BOM_UTF8):]
                try:
                    text = raw.decode("utf-8")
                except UnicodeDecodeError as e:
                    raise DataError(f"{path}:{lineno}: byte 0x{raw[e.start]:02x} at column {e.start + 1} is not "
                                    f"UTF-8; expected a UTF-8 (or ASCII) text {what} file") from None
                yield lineno, text
        except OSError as e:
            raise DataError(f"{path}:{lineno + 1}: cannot read {what} file: {e.strerror or e}") from None


Row = Tuple[int, int, float, float]  # frame, track, x, y


def _read_rows(path: PathLike, what: str, parse: Callable[[str, str, int], Row]) -> TrackRows:
    """One row per non-blank line of the text file ``path``, by ``parse(text, path, lineno)``;
    DataError naming the file as ``what`` when it cannot be read, for a track twice in a frame,
    and file:line for text that is not UTF-8 or coordinates that are not finite or beyond
    +-COORD_LIMIT."""
    path = str(path)
    rows: List[Row] = []
    lines: List[int] = []
    for lineno, text in read_text_lines(path, what):
        if text.strip():
            row = parse(text, path, lineno)
            _check_coordinates(row[2:], text, path, lineno)
            rows.append(row)
            lines.append(lineno)
    out = TrackRows(frame=np.asarray([r[0] for r in rows], dtype=np.int64).reshape(-1),
                    track=np.asarray([r[1] for r in rows], dtype=np.int64).reshape(-1),
                    xy=np.asarray([r[2:] for r in rows], dtype=np.float64).reshape(-1, 2),
                    line=np.asarray(lines, dtype=np.int64).reshape(-1), source=path)
    _check_duplicates(out)
    return out


def _check_duplicates(rows: TrackRows) -> None:
    """A track may appear at most once per frame: DataError naming both lines otherwise."""
    if len(rows) < 2:
        return
    order = np.lexsort((rows.line, rows.frame, rows.track))
    f, t = rows.frame[order], rows.track[order]
    dup = np.flatnonzero((f[1:] == f[:-1]) & (t[1:] == t[:-1]))
    if dup.size:
        a, b = order[dup[0]], order[dup[0] + 1]
        la, lb = sorted((int(rows.line[a]), int(rows.line[b])))
        raise DataError(f"{rows.source}:{lb}: track {int(rows.track[a])} appears twice in frame "
                        f"{int(rows.frame[a])} (also line {la}); expected one row per track and frame")


def read_sgan(path: PathLike) -> TrackRows:
    """Read a Social-GAN text file: ``frame id x y`` per line (tab or any whitespace).

    Frame and track ids must be integers (``780`` or ``780.0``); x, y finite numbers. Blank lines
    are skipped. A track appearing twice in one frame is a :class:`DataError` (Social-GAN's own
    loader crashes or mixes the rows up there).
    """
    return _read_rows(path, "Social-GAN", _sgan_row)


def _sgan_row(text: str, path: str, lineno: int) -> Row:
    parts = text.split()
    if len(parts) != 4:
        raise DataError(f"{path}:{lineno}: expected 4 fields 'frame id x y', "
                        f"got {len(parts)}: {text.strip()[:80]!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise DataError(f"{path}:{lineno}: expected numbers 'frame id x y', "
                        f"got {text.strip()[:80]!r}") from None
    if not all(math.isfinite(v) for v in vals[:2]):
        raise DataError(f"{path}:{lineno}: non-finite value in {text.strip()[:80]!r}")
    return (_integral(vals[0], "frame id", path, lineno), _integral(vals[1], "pedestrian id", path, lineno),
            vals[2], vals[3])


def read_mot(path: PathLike, anchor: str = "bottom") -> TrackRows:
    """Read MOTChallenge tracker output: ``frame, id, left, top, width, height, conf, ...``.

    Comma separated (spaces around commas allowed), at least 6 columns; columns after ``height``
    are ignored. Returns one row per line with (x, y) the box's bottom centre
    (``anchor="bottom"``: left + w/2, top + h, the ground contact point) or centre
    (``anchor="center"``: left + w/2, top + h/2), in pixels. Frame and track ids must be integers
    and track ids >= 0 (a MOT *detection* file, with id -1, has no tracks: DataError); width and
    height must be >= 0; a track twice in one frame is a DataError.
    """
    if anchor not in ("bottom", "center"):
        raise DataError(f"read_mot: anchor must be 'bottom' or 'center', got {anchor!r}")
    return _read_rows(path, "MOT", functools.partial(_mot_row, anchor=anchor))


def _mot_row(text: str, path: str, lineno: int, anchor: str) -> Row:
    parts = text.split(",")
    if len(parts) < 6:
        raise DataError(f"{path}:{lineno}: expected at least 6 comma-separated fields "
                        f"'frame, id, left, top, width, height, ...', got {len(parts)}: "
                        f"{text.strip()[:80]!r}")
    try:
        f, i, left, top, w, h = (float(p) for p in parts[:6])
    except ValueError:
        raise DataError(f"{path}:{lineno}: expected numbers in the first 6 fields "
                        f"'frame, id, left, top, width, height', got {text.strip()[:80]!r}") from None
    if not all(math.isfinite(v) for v in (f, i, left, top, w, h)):
        raise DataError(f"{path}:{lineno}: non-finite value in {text.strip()[:80]!r}")
    frame = _integral(f, "frame", path, lineno)
    track = _integral(i, "track id", path, lineno)
    if track < 0:
        raise DataError(f"{path}:{lineno}: track id {track}: expected tracker output with "
                        "ids >= 0 (id -1 marks untracked detections)")
    if w < 0 or h < 0:
        raise DataError(f"{path}:{lineno}: negative box size {w} x {h}")
    return frame, track, left + w / 2.0, top + (h if anchor == "bottom" else h / 2.0)


# --------------------------------------------------------------------------------------------
# Window construction
# --------------------------------------------------------------------------------------------
def _window_core(fidx: np.ndarray, track: np.ndarray, xy: np.ndarray, length: int, stride: int,
                 min_subjects: int):
    """Windows over integer frame indices ``fidx`` (consecutive = differ by 1).

    A window starts at every index ``s`` with ``s % stride == 0``; a track is a subject of it when
    it has a row at every index ``s .. s+length-1``; a window is kept when it has at least
    ``min_subjects`` subjects. Returns (starts (S,), scene sizes (S,), track (N,), xy (N, length, 2))
    with subjects of one window contiguous and ordered by track id. Rows must be unique per
    (track, fidx).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
             np.zeros((0, length, 2), np.float64))
    if fidx.size == 0:
        return empty
    order = np.lexsort((fidx, track))
    f, t = fidx[order], track[order]
    # runs of rows with the same track at consecutive frame indices
    brk = np.flatnonzero((t[1:] != t[:-1]) | (f[1:] != f[:-1] + 1)) + 1
    run_row = np.concatenate([[0], brk]).astype(np.int64)
    run_len = np.diff(np.concatenate([run_row, [f.size]])).astype(np.int64)
    run_f0 = f[run_row]
    # first aligned start >= run_f0, last possible start = run_f0 + run_len - length
    first = -(-run_f0 // stride) * stride
    last = run_f0 + run_len - length
    n_starts = np.where(last >= first, (last - first) // stride + 1, 0)
    keep = n_starts > 0
    if not keep.any():
        return empty
    run_row, run_f0, first, n_starts = run_row[keep], run_f0[keep], first[keep], n_starts[keep]
    k = _ranges(np.zeros(n_starts.size, np.int64), n_starts)  # 0..n-1 within each run
    start = np.repeat(first, n_starts) + k * stride
    row0 = np.repeat(run_row, n_starts) + (start - np.repeat(run_f0, n_starts))
    tid = t[row0]
    o = np.lexsort((tid, start))
    start, row0, tid = start[o], row0[o], tid[o]
    uniq, first_i, counts = np.unique(start, return_index=True, return_counts=True)
    ok = counts >= min_subjects
    sel = _ranges(first_i[ok], counts[ok])
    rows = order[row0[sel][:, None] + np.arange(length)]
    return uniq[ok], counts[ok], tid[sel], xy[rows]


def _make_windows(parts, t_in: int, t_out: int) -> Windows:
    """parts: iterable of (source, scene first frames (S,), sizes (S,), track (N,), xy (N, L, 2))."""
    obs, fut, track, sizes, sources, frames = [], [], [], [], [], []
    for source, first_frames, counts, tid, xy in parts:
        if counts.size == 0:
            continue
        xy = xy.astype(np.float32)
        obs.append(xy[:, :t_in])
        fut.append(xy[:, t_in:])
        track.append(tid)
        sizes.append(counts)
        frames.append(first_frames)
        sources.extend([source] * counts.size)
    if not sizes:
        return Windows.empty(t_in, t_out)
    sz = np.concatenate(sizes).astype(np.int64)
    return Windows(
        obs=np.ascontiguousarray(np.concatenate(obs)), fut=np.ascontiguousarray(np.concatenate(fut)),
        scene=np.repeat(np.arange(sz.size, dtype=np.int64), sz),
        scene_starts=np.concatenate([[0], np.cumsum(sz)]).astype(np.int64),
        track=np.concatenate(track).astype(np.int64), scene_source=tuple(sources),
        scene_frame=np.concatenate(frames).astype(np.int64))


def _check_horizons(t_in: int, t_out: int, stride: int, min_subjects: int) -> None:
    for name, v in (("t_in", t_in), ("t_out", t_out), ("stride", stride),
                    ("min_subjects", min_subjects)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise DataError(f"{name} must be a positive integer, got {v!r}")


def windows_from_rows(rows: TrackRows, t_in: int = 8, t_out: int = 12, stride: int = 1,
                      min_subjects: int = 2, decimals: Optional[int] = None) -> Windows:
    """Scene windows from per-row tracks, the Social-GAN way.

    Frames are the distinct frame ids of ``rows`` in sorted order (consecutive = neighbours in
    that order, never arithmetic on ids); windows of ``t_in + t_out`` consecutive frames start at
    every ``stride``-th of them from the first; a track is kept if it has a row in every frame of
    the window; a window is kept if it keeps at least ``min_subjects`` tracks (ordered by id).
    ``decimals`` rounds coordinates (Social-GAN: 4) before the float32 cast.
    """
    _check_horizons(t_in, t_out, stride, min_subjects)
    _check_duplicates(rows)
    uniq_frames = np.unique(rows.frame)
    fidx = np.searchsorted(uniq_frames, rows.frame).astype(np.int64)
    xy = rows.xy if decimals is None else np.round(rows.xy, decimals)
    starts, counts, tid, wxy = _window_core(fidx, rows.track, xy, t_in + t_out, stride, min_subjects)
    return _make_windows([(rows.source, uniq_frames[starts], counts, tid, wxy)], t_in, t_out)


#: The file suffix of each kind that comes as a folder of files.
FOLDER_SUFFIX = {"sgan": ".txt", "vehicle": ".csv"}


def data_files(path: PathLike, kind: str) -> List[Path]:
    """The files a reader of ``kind`` ('sgan' or 'vehicle') takes from ``path``: ``[path]`` for a file,
    the folder's ``*.txt`` / ``*.csv`` files in sorted name order for a folder (DataError for none)."""
    return _data_files(path, FOLDER_SUFFIX[kind], KIND_NAMES[kind])


def _data_files(path: PathLike, suffix: str, what: str) -> List[Path]:
    """``[path]`` for a file, the regular ``*<suffix>`` files of a folder in sorted name order."""
    p = Path(path)
    if p.is_dir():
        files = sorted(q for q in p.iterdir() if q.suffix == suffix and q.is_file())
        if not files:
            raise DataError(f"{p}: folder holds no *{suffix} {what} files")
        return files
    if p.is_file():
        return [p]
    if p.exists():
        raise DataError(f"{p}: not a regular file or folder")
    raise DataError(f"{p}: no such file or folder")


def sgan_windows(path: PathLike, t_in: int = 8, t_out: int = 12) -> Windows:
    """Windows of a Social-GAN text file, or of every ``*.txt`` of a folder in sorted name order.

    The paper's construction (Social-GAN's ``TrajectoryDataset``, skip 1, min_ped 1), per file:
    windows of ``t_in + t_out`` consecutive distinct frame ids (sorted), stride 1 frame; a
    pedestrian is kept only if present in all frames of the window; a window is kept only if it
    keeps more than one pedestrian; coordinates rounded to 4 decimals. Pedestrians of a window
    are ordered by id and form one scene.

    Social-GAN tests presence by a pedestrian's first and last frame in the window only (a gap
    inside would crash its loader); here a gap simply drops the pedestrian from that window. A
    pedestrian twice in one frame is a DataError. The standard ETH/UCY files have neither.
    """
    parts = []
    for f in _data_files(path, ".txt", "Social-GAN"):
        rows = read_sgan(f)
        w = windows_from_rows(rows, t_in, t_out, stride=1, min_subjects=2, decimals=4)
        parts.append(w)
    return concat_windows(parts) if parts else Windows.empty(t_in, t_out)


# --------------------------------------------------------------------------------------------
# Vehicle CSVs: NGSIM US-101 (CommonRoad, one file) and the NGSIM urban-arterial scenes
# --------------------------------------------------------------------------------------------
US101_COLUMNS = ("scenario", "obstacle_id", "time_step", "x_m", "y_m")
#: ``../shared/data/extra/vehicle/<set>/<scene>.csv``: one row per vehicle and 0.1 s frame, metres.
VEHICLE_COLUMNS = ("scenario", "frame", "id", "x", "y")

# Split by scenario (never by window). Fixed lists, spread over the recording; every other
# scenario is train. With the default windows (15 -> 25 steps, stride 5) they hold 1208 test
# (19.7 %), 615 val (10.0 %) and 4313 train (70.3 %) of the 6,136 samples.
US101_TEST: Tuple[str, ...] = (
    "USA_US101-4_1_T-1", "USA_US101-10_1_T-1", "USA_US101-13_1_T-1", "USA_US101-21_1_T-1",
    "USA_US101-27_1_T-1",
)
US101_VAL: Tuple[str, ...] = (
    "USA_US101-6_1_T-1", "USA_US101-18_1_T-1", "USA_US101-25_1_T-1", "USA_US101-29_1_T-1",
)
US101_SPLITS = ("train", "val", "test", "all")
US101_FPS = 10.0  # time_step is 0.1 s
VEHICLE_FPS = 10.0  # frame is 0.1 s


def us101_split_of(scenario: str) -> str:
    """'test', 'val' or 'train' for a scenario name (unknown scenarios are train)."""
    if scenario in US101_TEST:
        return "test"
    if scenario in US101_VAL:
        return "val"
    return "train"


@dataclass(frozen=True, eq=False)
class ScenarioRows:
    """A vehicle CSV's rows sorted by (scenario, vehicle id, time step); ``scenarios`` the sorted
    names, ``scenario`` int64 index into them; ``obstacle`` the vehicle ids, ``time_step`` the
    frames (0.1 s each), ``line`` each row's line in ``source``."""

    scenarios: Tuple[str, ...]
    scenario: np.ndarray
    obstacle: np.ndarray
    time_step: np.ndarray
    xy: np.ndarray
    line: np.ndarray
    source: str


US101Rows = ScenarioRows  # the name of earlier releases


def _read_scenario_csv(csv_path: PathLike, what: str, columns: Sequence[str]) -> ScenarioRows:
    """Rows of a CSV with a header naming at least ``columns``, the names of (scenario, vehicle id,
    time step, x, y) in this order (the header may order them otherwise; other columns are ignored;
    rows may come in any order); DataError with file:line for everything wrong."""
    path = str(csv_path)
    cols = ", ".join(columns)
    sc_col, id_col, step_col = columns[:3]
    names: Dict[str, int] = {}
    sc_idx: List[int] = []
    obs_id: List[int] = []
    steps: List[int] = []
    xy: List[Tuple[float, float]] = []
    lines: List[int] = []
    reader = csv.reader(text for _, text in read_text_lines(path, what))
    try:
        header = next(reader, None)
        if header is None:
            raise DataError(f"{path}: empty file, expected a CSV header with {cols}")
        header = [h.strip() for h in header]
        missing = [c for c in columns if c not in header]
        if missing:
            raise DataError(f"{path}:{reader.line_num}: missing column(s) {', '.join(missing)}; expected a "
                            f"header with {cols}")
        ci = [header.index(c) for c in columns]
        need = max(ci) + 1
        for row in reader:
            lineno = reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            if len(row) < need:
                raise DataError(f"{path}:{lineno}: expected {len(header)} fields, got {len(row)}")
            name = row[ci[0]].strip()
            if not name:
                raise DataError(f"{path}:{lineno}: empty {sc_col} name")
            fields = [row[i] for i in ci[1:]]
            try:
                o, ts, x, y = (float(v) for v in fields)
            except ValueError:
                raise DataError(f"{path}:{lineno}: expected numbers in {', '.join(columns[1:])}, "
                                f"got {str(fields)[:120]}") from None
            if not (math.isfinite(o) and math.isfinite(ts)):
                raise DataError(f"{path}:{lineno}: non-finite value in {fields}")
            _check_coordinates((x, y), str(fields), path, lineno)
            sc_idx.append(names.setdefault(name, len(names)))
            obs_id.append(_integral(o, id_col, path, lineno))
            steps.append(_integral(ts, step_col, path, lineno))
            xy.append((x, y))
            lines.append(lineno)
    except csv.Error as e:
        raise DataError(f"{path}:{reader.line_num}: not a readable CSV row ({e})") from None
    # re-index scenarios by sorted name
    order_names = sorted(names)
    remap = np.empty(len(names), np.int64)
    for new, n in enumerate(order_names):
        remap[names[n]] = new
    sc = remap[np.asarray(sc_idx, np.int64)] if sc_idx else np.zeros(0, np.int64)
    ob = np.asarray(obs_id, np.int64)
    ts_arr = np.asarray(steps, np.int64)
    ln = np.asarray(lines, np.int64)
    order = np.lexsort((ts_arr, ob, sc))
    sc, ob, ts_arr, ln = sc[order], ob[order], ts_arr[order], ln[order]
    xy_arr = np.asarray(xy, np.float64).reshape(-1, 2)[order]
    dup = np.flatnonzero((sc[1:] == sc[:-1]) & (ob[1:] == ob[:-1]) & (ts_arr[1:] == ts_arr[:-1]))
    if dup.size:
        a, b = sorted((int(ln[dup[0]]), int(ln[dup[0] + 1])))
        raise DataError(f"{path}:{b}: duplicate row for {sc_col} {order_names[sc[dup[0]]]}, {id_col} "
                        f"{int(ob[dup[0]])}, {step_col} {int(ts_arr[dup[0]])} (also line {a}); expected one row "
                        f"per ({sc_col}, {id_col}, {step_col})")
    return ScenarioRows(tuple(order_names), sc, ob, ts_arr, xy_arr, ln, path)


def read_us101(csv_path: PathLike) -> ScenarioRows:
    """Read the CommonRoad US-101 CSV (header with at least ``scenario, obstacle_id, time_step,
    x_m, y_m``; other columns ignored).

    Rows may come in any order (they are sorted by scenario, obstacle, time step); a repeated
    (scenario, obstacle_id, time_step) is a DataError, as are missing columns, non-integer ids or
    time steps, non-finite or absurd (beyond +-COORD_LIMIT) coordinates and bytes that are not
    UTF-8 (a byte order mark is accepted), each with file:line.
    """
    return _read_scenario_csv(csv_path, "US-101 CSV", US101_COLUMNS)


def read_vehicle_csv(csv_path: PathLike) -> ScenarioRows:
    """Read one vehicle CSV of ``../shared/data/extra/vehicle/<set>/`` (NGSIM Lankershim and Peachtree
    via CommonRoad): header with at least ``scenario, frame, id, x, y`` (frame = 0.1 s, x/y metres);
    the same checks as :func:`read_us101` (here per (scenario, id, frame))."""
    return _read_scenario_csv(csv_path, "vehicle CSV", ("scenario", "id", "frame", "x", "y"))


def _scenario_parts(rows: ScenarioRows, length: int, stride: int, source: Optional[str] = None,
                    keep: Callable[[str], bool] = lambda name: True) -> list:
    """The vehicle window rule, per scenario (in sorted name order): windows of ``length``
    consecutive time steps (consecutive = step + 1, a missing step is a gap) starting at the
    scenario's first time step and every ``stride`` steps after; vehicles present at all steps of a
    window are its subjects (ordered by id); windows with >= 2 vehicles are kept. Parts for
    :func:`_make_windows`, named ``source`` (default: the scenario name)."""
    parts = []
    bounds = np.searchsorted(rows.scenario, np.arange(len(rows.scenarios) + 1))
    for i, name in enumerate(rows.scenarios):
        if not keep(name):
            continue
        sl = slice(int(bounds[i]), int(bounds[i + 1]))
        ts = rows.time_step[sl]
        t0 = int(ts.min())
        starts, counts, tid, wxy = _window_core(ts - t0, rows.obstacle[sl], rows.xy[sl], length, stride, 2)
        parts.append((name if source is None else source, starts + t0, counts, tid, wxy))
    return parts


def us101_windows(csv_path: PathLike, split: str = "all", t_in: int = 15, t_out: int = 25,
                  stride: int = 5) -> Windows:
    """Windows of the CommonRoad NGSIM US-101 CSV (10 Hz ``time_step``, metres).

    Per scenario (in sorted name order): windows of ``t_in + t_out`` consecutive time steps
    (consecutive = time_step + 1, a missing step is a gap) starting at the scenario's first time
    step and every ``stride`` steps after; vehicles present at all steps of a window are its
    subjects (ordered by obstacle_id); windows with >= 2 vehicles are kept. ``scene_source`` is the
    scenario name, ``scene_frame`` the window's first time step.

    ``split`` selects scenarios (names ``USA_US101-<k>_1_T-1``): "test" = :data:`US101_TEST`
    (k = 4, 10, 13, 21, 27), "val" = :data:`US101_VAL` (k = 6, 18, 25, 29), "train" = the other
    18, "all" = all 27. With the default horizons and stride that is 4313 train / 615 val /
    1208 test of 6,136 samples (70.3 / 10.0 / 19.7 %).
    """
    if split not in US101_SPLITS:
        raise DataError(f"us101_windows: split must be one of {', '.join(US101_SPLITS)}, got {split!r}")
    _check_horizons(t_in, t_out, stride, 1)
    rows = read_us101(csv_path)
    parts = _scenario_parts(rows, t_in + t_out, stride,
                            keep=lambda name: split == "all" or us101_split_of(name) == split)
    return _make_windows(parts, t_in, t_out)


def vehicle_windows(path: PathLike, t_in: int = 15, t_out: int = 25, stride: int = 5) -> Windows:
    """Windows of a vehicle CSV (:func:`read_vehicle_csv`) or of every ``*.csv`` of a folder (sorted by
    name), by the rule of :func:`us101_windows` (per scenario, stride 5 from its first frame, every
    vehicle present in all ``t_in + t_out`` frames, >= 2 vehicles). ``scene_source`` is the file."""
    _check_horizons(t_in, t_out, stride, 1)
    parts = []
    for f in _data_files(path, ".csv", "vehicle CSV"):
        parts.extend(_scenario_parts(read_vehicle_csv(f), t_in + t_out, stride, source=str(f)))
    return _make_windows(parts, t_in, t_out)


# --------------------------------------------------------------------------------------------
# Dispatch
# --------------------------------------------------------------------------------------------
#: What :func:`detect_kind` tells apart, and each kind's name and layout for messages.
KINDS = ("sgan", "mot", "us101", "vehicle")
KIND_NAMES = {"sgan": "Social-GAN text", "mot": "MOTChallenge tracker output", "us101": "the US-101 CSV",
              "vehicle": "a vehicle CSV"}
KIND_LAYOUTS = {"sgan": "Social-GAN text 'frame id x y'",
                "mot": "MOTChallenge 'frame, id, left, top, width, height, ...'",
                "us101": "a US-101 CSV with header " + ", ".join(US101_COLUMNS),
                "vehicle": "a vehicle CSV with header " + ", ".join(VEHICLE_COLUMNS)}
#: Each kind's sampling rate (Hz; None: the tracker's camera rate) and units, for checking data
#: against a model's card: the Social-GAN files of ../shared (ETH/UCY and the extra pedestrian sets)
#: are 2.5 FPS metres, the vehicle CSVs 10 Hz metres, MOT tracker output pixels.
KIND_RATES: Dict[str, Tuple[Optional[float], str]] = {"sgan": (2.5, "m"), "mot": (None, "px"),
                                                     "us101": (US101_FPS, "m"), "vehicle": (VEHICLE_FPS, "m")}
#: Data with ground truth at a model's rate (eval, training) and tracker output (predict).
LABELLED_KINDS = ("sgan", "us101", "vehicle")
TRACK_KINDS = ("mot", "sgan")
_SNIFF_BYTES = 1 << 16  # the sniffer reads at most this much of a line


def _first_line(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            for _ in range(1000):  # blank lines before the first row
                raw = fh.readline(_SNIFF_BYTES)
                if not raw:
                    break
                text = raw.decode("utf-8", errors="replace").lstrip("\ufeff").strip()
                if text:
                    return text
    except OSError as e:
        raise DataError(f"{path}: cannot open: {e.strerror or e}") from None
    return ""


def _numbers(fields: Sequence[str]) -> bool:
    try:
        for v in fields:
            float(v)
    except ValueError:
        return False
    return True


def _folder_kind(p: Path) -> str:
    """'sgan' for a folder of *.txt files, 'vehicle' for one of vehicle *.csv files."""
    txt = [q for q in sorted(p.iterdir()) if q.suffix == ".txt" and q.is_file()]
    csvs = [q for q in sorted(p.iterdir()) if q.suffix == ".csv" and q.is_file()]
    if txt and csvs:
        raise DataError(f"{p}: folder holds both *.txt and *.csv files; expected one kind of data "
                        "(Social-GAN *.txt or vehicle *.csv)")
    if txt:
        return "sgan"
    if csvs:
        kind = _file_kind(csvs[0], [])
        if kind != "vehicle":
            raise DataError(f"{csvs[0]}: looks like {KIND_NAMES[kind]}; a folder of CSV files must hold "
                            f"{KIND_LAYOUTS['vehicle']}")
        return kind
    raise DataError(f"{p}: folder holds no *.txt Social-GAN files and no *.csv vehicle files")


def _file_kind(p: Path, expect: Sequence[str]) -> str:
    wanted = " or ".join(KIND_LAYOUTS[k] for k in expect or KINDS)
    first = _first_line(p)
    if not first:
        raise DataError(f"{p}: empty file; expected {wanted}")
    fields = [s.strip() for s in first.split(",")]
    ws = first.split()
    if all(c in fields for c in ("scenario", "obstacle_id", "time_step")):
        return "us101"
    if all(c in fields for c in VEHICLE_COLUMNS):
        return "vehicle"
    if len(fields) >= 6 and _numbers(fields[:6]):
        return "mot"
    if len(ws) == 4 and "," not in first and _numbers(ws):
        return "sgan"
    raise DataError(f"{p}:1: unknown format; expected {wanted}, got {first[:80]!r}")


def detect_kind(path: PathLike, expect: Sequence[str] = KINDS) -> str:
    """The kind of data at ``path``, from its content: 'sgan' (a Social-GAN text file, or a folder
    of them), 'mot' (MOTChallenge tracker output: >= 6 comma-separated numbers), 'us101' (the
    CommonRoad US-101 CSV, by its header) or 'vehicle' (a vehicle CSV, by its header, or a folder
    of them). The one format sniffer of ``eval``, ``predict`` and :func:`load_windows`. A UTF-8
    byte order mark is ignored. DataError for a missing or empty file, an unknown format, or a kind
    not in ``expect`` (the kinds the caller can use, e.g. :data:`LABELLED_KINDS`)."""
    p = Path(path)
    wanted = " or ".join(KIND_LAYOUTS[k] for k in expect)
    if p.is_dir():
        kind, where = _folder_kind(p), f"{p}"
    elif p.is_file():
        kind, where = _file_kind(p, expect), f"{p}:1"
    elif p.exists():
        raise DataError(f"{p}: not a regular file or folder; expected {wanted}")
    else:
        raise DataError(f"{p}: no such file or folder")
    if kind not in expect:
        raise DataError(f"{where}: looks like {KIND_NAMES[kind]}; expected {wanted}")
    return kind


def default_domain(path: PathLike) -> Domain:
    """The domain data at ``path`` belongs to when no model says otherwise: 'us101' for the US-101
    CSV, 'vehicle' for vehicle CSVs; for Social-GAN text the ETH/UCY split named in the path (e.g.
    ``eth_ucy/zara1/test``), else 'eth' (all pedestrian domains share 8 -> 12 at 2.5 FPS)."""
    kind = detect_kind(path, LABELLED_KINDS)
    if kind in ("us101", "vehicle"):
        return get_domain(kind)
    for part in reversed(Path(path).resolve().parts):
        if part in ETH_UCY_SPLITS:
            return get_domain(part)
    return get_domain("eth")


def check_rate_units(path: PathLike, kind: str, domain: Domain) -> None:
    """DataError when data of ``kind`` (its :data:`KIND_RATES`) cannot match ``domain``'s rate and
    units: windows of 2.5 FPS data scored by a 10 Hz model span four times the time it assumes,
    metres scored in pixels mean nothing."""
    fps, units = KIND_RATES[kind]
    if (fps is not None and fps != domain.fps) or units != domain.units:
        rate = "the camera's rate" if fps is None else f"{fps:g} Hz"
        raise DataError(f"{path}: {KIND_NAMES[kind]} is sampled at {rate} in {units}; {domain.name!r} expects "
                        f"{domain.fps:g} Hz in {domain.units}, so its windows would not match the model's card "
                        "(eval --allow-mismatch, or load_windows(check=False), scores it anyway)")


def load_windows(path: PathLike, domain: Optional[Union[Domain, str]] = None,
                 split: str = "test", check: bool = True) -> Windows:
    """Windows of ``path`` for ``domain`` (a Domain or its name; default :func:`default_domain`).

    Social-GAN text file or folder -> :func:`sgan_windows` with the domain's T_in / T_out;
    US-101 CSV -> :func:`us101_windows` with the domain's T_in / T_out, stride 5 and ``split``
    (default "test"; "all" for every scenario); vehicle CSV or folder of them ->
    :func:`vehicle_windows`. ``split`` is ignored for all but the US-101 CSV (the folder is the
    split). ``check``: DataError when the data's rate or units (:data:`KIND_RATES`) differ from the
    domain's (:func:`check_rate_units`); False builds the windows anyway.
    """
    kind = detect_kind(path, LABELLED_KINDS)  # tracker output (MOT) has no ground truth at a model's rate
    if domain is None:
        domain = default_domain(path)
    elif isinstance(domain, str):
        domain = get_domain(domain)
    if check:
        check_rate_units(path, kind, domain)
    if kind == "us101":
        return us101_windows(path, split=split, t_in=domain.t_in, t_out=domain.t_out)
    if kind == "vehicle":
        return vehicle_windows(path, t_in=domain.t_in, t_out=domain.t_out)
    return sgan_windows(path, t_in=domain.t_in, t_out=domain.t_out)
