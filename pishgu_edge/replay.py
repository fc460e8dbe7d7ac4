"""A tracker file replayed through a `TrackStream`: its rows grouped by frame and fed in order, exactly as a
live tracker would feed them, and the predictions written as CSV (``pishgu-edge predict`` wires these).

A row's timestamp is ``frame / (frame_step * fps_in)`` seconds (`TimeMap`); ``frame_step="auto"`` reads the
step from each track's own frame differences (`auto_frame_step`).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from .errors import DataError, InputError, PishguError
from .formats import KIND_NAMES, TRACK_KINDS, detect_kind
from .geometry import Homography
from .readers import TrackRows, read_mot, read_sgan

__all__ = ["FORMATS", "FORMAT_DEFAULTS", "CSV_HEADER", "read_tracks", "auto_frame_step", "TimeMap", "time_map",
           "to_ground", "rows_between", "Emission", "frames_of", "stream_predictions", "write_csv"]

FORMATS = ("auto",) + TRACK_KINDS
#: per format: (fps_in, frame_step) defaults; "auto" frame step = most common id difference
FORMAT_DEFAULTS: Dict[str, Tuple[float, Union[int, str]]] = {"mot": (30.0, 1), "sgan": (2.5, "auto")}
CSV_HEADER = ("time", "frame", "track_id", "step", "t_pred", "x", "y", "observed")


def read_tracks(path: Union[str, Path], fmt: str = "auto", anchor: str = "bottom") -> Tuple[TrackRows, str]:
    """Read ``path`` as ``fmt`` ('auto', 'mot' or 'sgan'); returns (rows, the format used)."""
    if fmt not in FORMATS:
        raise DataError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_kind(path, TRACK_KINDS)
    rows = read_mot(path, anchor=anchor) if fmt == "mot" else read_sgan(path)
    if len(rows) == 0:
        raise DataError(f"{path}: no rows; expected {KIND_NAMES[fmt]}")
    return rows, fmt


def _most_common(values: np.ndarray) -> int:
    v, counts = np.unique(values, return_counts=True)
    return int(v[np.argmax(counts)])  # argmax takes the first maximum: the smallest value


def auto_frame_step(frames: np.ndarray, tracks: Optional[np.ndarray] = None, source: str = "") -> int:
    """The frame-id step of one input frame.

    With ``tracks`` (one id per row): from each track's own frame differences. A track's step is the
    smallest difference between its consecutive frame ids; the result is the most common track step
    (the smallest on a tie); DataError (naming ``source``) when some track's frames differ by no
    multiple of it: the tracks disagree. Without tracks, or when no track has two rows: the most
    common difference between consecutive distinct frame ids (1 for a single frame).
    """
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if tracks is not None:
        tracks = np.asarray(tracks, dtype=np.int64).reshape(-1)
        order = np.lexsort((frames, tracks))
        f, t = frames[order], tracks[order]
        within = (t[1:] == t[:-1]) & (f[1:] != f[:-1])
        d, tid, before = (f[1:] - f[:-1])[within], t[1:][within], f[:-1][within]
        if d.size:
            starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
            step = _most_common(np.minimum.reduceat(d, starts))
            odd = np.flatnonzero(d % step)
            if odd.size:
                i = int(odd[0])
                raise DataError(f"{source}: --frame-step auto: track {int(tid[i])} steps by {int(d[i])} frame ids "
                                f"(frame {int(before[i])} -> {int(before[i] + d[i])}), no multiple of {step}, the step "
                                "of most tracks: the tracks disagree on the frame step; give --frame-step")
            return step
    uniq = np.unique(frames)
    if uniq.size < 2:
        return 1
    return _most_common(np.diff(uniq))


class TimeMap(NamedTuple):
    """timestamp = frame / (frame_step * fps_in) seconds."""

    fps_in: float
    frame_step: int

    def seconds(self, frame: Union[int, np.ndarray]) -> Union[float, np.ndarray]:
        return np.asarray(frame, dtype=np.float64) / (self.frame_step * self.fps_in)

    def describe(self) -> str:
        return (f"frame ids step by {self.frame_step} at {self.fps_in:g} FPS "
                f"({1.0 / (self.frame_step * self.fps_in):.6g} s per frame id)")


def time_map(fmt: str, rows: TrackRows, fps_in: Optional[float], frame_step: Union[None, int, str]) -> TimeMap:
    d_fps, d_step = FORMAT_DEFAULTS[fmt]
    fps = d_fps if fps_in is None else fps_in
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps-in must be a positive number (input frames per second), got {fps!r}")
    step: Union[int, str] = d_step if frame_step is None else frame_step
    if step == "auto":
        step = auto_frame_step(rows.frame, rows.track, rows.source)
    elif isinstance(step, str):
        try:
            step = int(step)
        except ValueError:
            raise InputError(f"--frame-step must be a positive integer or 'auto', got {step!r}") from None
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise InputError(f"--frame-step must be a positive integer or 'auto', got {step!r}")
    return TimeMap(float(fps), int(step))


def to_ground(rows: TrackRows, homography: Homography, where: str) -> TrackRows:
    """``rows`` with image positions mapped to the ground plane; DataError at the input's file:line for a
    point the homography cannot map (on or beyond the horizon)."""
    if not len(rows):
        return rows
    problem = homography.first_invalid(rows.xy)
    if problem is not None:
        i, why = problem
        raise DataError(f"{rows.source}:{int(rows.line[i])}: image point {rows.xy[i].tolist()} {why} "
                        f"(homography {where})")
    return TrackRows(rows.frame, rows.track, homography.to_ground(rows.xy), rows.line, rows.source)


def rows_between(rows: TrackRows, times: TimeMap, start: Optional[float], stop: Optional[float]) -> TrackRows:
    """The rows with ``start <= timestamp <= stop`` (either may be None: unbounded); DataError for none."""
    if start is None and stop is None:
        return rows
    t = times.seconds(rows.frame)
    m = (t >= (-math.inf if start is None else start)) & (t <= (math.inf if stop is None else stop))
    if not m.any():
        raise DataError(f"{rows.source}: no rows between --start {start} and --stop {stop} s "
                        f"(the file spans {t.min():.6g} .. {t.max():.6g} s with {times.describe()})")
    return TrackRows(rows.frame[m], rows.track[m], rows.xy[m], rows.line[m], rows.source)


class Emission(NamedTuple):
    """One written prediction: the stream's result and the input frame whose update produced it."""

    frame: int
    result: Any  # pishgu_edge.tracks.StreamResult


def frames_of(rows: TrackRows) -> Iterator[Tuple[int, np.ndarray, np.ndarray]]:
    """(frame id, track ids (n,), xy (n, 2)) per distinct frame id, in increasing order."""
    order = np.lexsort((rows.line, rows.frame))
    f = rows.frame[order]
    cuts = np.flatnonzero(np.diff(f)) + 1
    for sl in np.split(np.arange(f.size), cuts):
        idx = order[sl]
        yield int(rows.frame[idx[0]]), rows.track[idx], rows.xy[idx]


def stream_predictions(stream, rows: TrackRows, time_map: TimeMap, emit: str = "step", every: int = 1,
                       scale: float = 1.0) -> Iterator[Emission]:
    """Feed ``rows`` frame by frame into ``stream`` (a TrackStream) and yield what to write.

    ``emit="step"``: one Emission per model step with predictions (the stream's last result for
    that step), keeping steps whose grid index from the first timestamp is a multiple of
    ``every``. ``emit="frame"``: the current result at every input frame with predictions,
    keeping input frames whose index is a multiple of ``every``. Positions are multiplied by
    ``scale`` before they enter the stream (predictions stay in the stream's units).
    Errors of an update are re-raised naming the frame.
    """
    if emit not in ("step", "frame"):
        raise InputError(f"emit must be 'step' or 'frame', got {emit!r}")
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise InputError(f"--every must be a positive integer, got {every!r}")
    origin: Optional[float] = None
    pending: Optional[Emission] = None
    pending_k = 0
    for i, (frame, ids, xy) in enumerate(frames_of(rows)):
        t = float(time_map.seconds(frame))
        if origin is None:
            origin = t
        try:
            result = stream.update_arrays(t, ids, xy * scale if scale != 1.0 else xy)
        except PishguError as e:
            raise type(e)(f"{rows.source}: frame {frame} (t = {t:.6g} s): {e}") from None
        if emit == "frame":
            if i % every == 0 and len(result):
                yield Emission(frame, result)
            continue
        k = int(round((result.time - origin) * stream.fps))
        if pending is not None and k != pending_k:
            if pending_k % every == 0 and len(pending.result):
                yield pending
            pending = None
        if pending is None or pending.result is not result:
            pending, pending_k = Emission(frame, result), k
    if pending is not None and pending_k % every == 0 and len(pending.result):
        yield pending


def _fmt(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return s[1:] if s.startswith("-") and float(s) == 0.0 else s


def _fmt_time(v: float) -> str:
    """Seconds to 6 decimals, trailing zeros dropped (2.8, 0.033333)."""
    s = _fmt(v, 6).rstrip("0")
    return s[:-1] if s.endswith(".") else s


def _rows_of(em: Emission, scale: float) -> Iterator[List[str]]:
    r = em.result
    order = sorted(range(len(r.ids)), key=lambda i: (str(type(r.ids[i])), r.ids[i]))
    time = _fmt_time(r.time)
    t_pred = [_fmt_time(t) for t in r.times]
    pos = r.positions.astype(np.float64) / scale if scale != 1.0 else r.positions
    for i in order:
        tid, obs = str(r.ids[i]), str(int(r.observed[i]))
        for j in range(pos.shape[1]):
            yield [time, str(em.frame), tid, str(j + 1), t_pred[j], _fmt(float(pos[i, j, 0]), 4),
                   _fmt(float(pos[i, j, 1]), 4), obs]


def write_csv(emissions, out, scale: float = 1.0, keep: Optional[List[Emission]] = None) -> Tuple[int, int]:
    """Write ``emissions`` as CSV to ``out`` (a text file object); returns (rows, emissions).
    Appends each emission to ``keep`` when given (for a plot)."""
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_HEADER)
    n_rows = n_em = 0
    for em in emissions:
        for row in _rows_of(em, scale):
            w.writerow(row)
            n_rows += 1
        n_em += 1
        if keep is not None:
            keep.append(em)
    return n_rows, n_em
