"""One reader per data format, numpy only: Social-GAN text, MOTChallenge tracker output, the US-101 CSV and
the NGSIM vehicle CSVs.

Every reader takes UTF-8 text (a byte order mark is skipped) and raises :class:`DataError` with
``file:line`` for anything it cannot use: bytes that are not UTF-8, missing or malformed fields,
non-integer ids, NaN/inf or coordinates beyond +-:data:`~pishgu_edge.checks.COORD_LIMIT`, a track
twice at one instant.
"""
from __future__ import annotations

import codecs
import csv
import functools
import math
import os
import stat
from dataclasses import dataclass
from typing import Callable, Dict, Iterator, List, Sequence, Tuple, Union

import numpy as np

from .checks import COORD_LIMIT
from .errors import DataError

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["TrackRows", "ScenarioRows", "read_sgan", "read_mot", "read_us101", "read_vehicle_csv", "read_text_lines",
           "check_duplicates", "US101_COLUMNS", "VEHICLE_COLUMNS", "MAX_INTEGER"]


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
    check_duplicates(out)
    return out


def check_duplicates(rows: TrackRows) -> None:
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


US101_COLUMNS = ("scenario", "obstacle_id", "time_step", "x_m", "y_m")
#: ``../shared/data/extra/vehicle/<set>/<scene>.csv``: one row per vehicle and 0.1 s frame, metres.
VEHICLE_COLUMNS = ("scenario", "frame", "id", "x", "y")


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
