"""``pishgu-edge predict``: tracker output in, predicted paths out (CSV, optionally a PNG).

The input file is read whole, its rows grouped by frame, and the frames fed in order into a
:class:`~pishgu_edge.tracks.TrackStream` (``Predictor.stream``), exactly as a live tracker would
feed it: the stream resamples every track by time onto the model's grid and predicts all ready
tracks of a model step in one call.

Input formats
-------------
``mot``
    MOTChallenge tracker output, ``frame, id, left, top, width, height, ...`` (comma
    separated); a track's position is its box's bottom centre (``--anchor bottom``, the ground
    contact point) or centre (``--anchor center``), in pixels.
``sgan``
    Social-GAN text (ETH/UCY): ``frame id x y``, whitespace separated.
``auto`` (default)
    Picked from the first non-blank line by :func:`pishgu_edge.datasets.detect_kind`, the sniffer
    ``eval`` uses too (>= 6 comma-separated numbers: mot; 4 numbers: sgan).

Time
----
A row's timestamp is ``frame / (frame_step * fps_in)`` seconds: frame ids advance by
``frame_step`` per input frame, input frames come at ``fps_in`` per second.
Defaults: mot ``--fps-in 30 --frame-step 1`` (video frame numbers); sgan ``--fps-in 2.5
--frame-step auto``: each track's own step is the smallest difference between its consecutive
frame ids, the file's step the most common of those (10 in the ETH/UCY release, whose frame ids
step by 10 at 2.5 FPS; 2 for PETS-style files whose tracks step by 2 from odd and even frames);
a track with a frame difference that is no multiple of it is an error (the tracks disagree: give
``--frame-step``). ``--start`` / ``--stop`` keep the rows with ``start <= timestamp <= stop``.

Coordinates
-----------
``--scale S`` multiplies the input by S (metres per pixel of a camera looking straight down);
predictions are written back in the input's units. ``--homography H.txt`` maps image pixels to
the ground plane with a 3x3 homography (:class:`pishgu_edge.geometry.Homography`; a perspective
camera): tracks are streamed, and predictions written, in ground coordinates (the model's units).

Output
------
CSV with header ``time,frame,track_id,step,t_pred,x,y,observed``: one row per written
prediction instant, track and predicted step. ``time`` is the model-grid instant the prediction
is made at (seconds, the stream's ``StreamResult.time``), ``frame`` the input frame id whose
update produced it, ``step`` 1..T_out, ``t_pred`` the instant of that predicted point
(``time + step / model fps``), ``x, y`` the predicted position in the input's units, ``observed``
how many real (not padded) samples the track's window held. Rows are ordered by time, track id,
step.

``--emit step`` (default) writes each model step's prediction once (the last one the stream
produced for that step); ``--emit frame`` writes the current prediction at every input frame
(repeating it between model steps). ``--every K`` keeps every K-th model step (or input frame)
counted from the first.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import DataError, InputError, PishguError
from ..formats import KIND_NAMES, TRACK_KINDS, detect_kind
from ..geometry import Homography
from ..predictor import Predictor
from ..readers import TrackRows, read_mot, read_sgan
from .args import add_max_speed, add_threads, positive_float, positive_int
from .plots import pyplot

__all__ = ["FORMATS", "read_tracks", "auto_frame_step", "TimeMap", "Emission",
           "stream_predictions", "write_csv", "plot_predictions", "add_cli", "run"]

FORMATS = ("auto",) + TRACK_KINDS
#: per format: (fps_in, frame_step) defaults; "auto" frame step = most common id difference
FORMAT_DEFAULTS: Dict[str, Tuple[float, Union[int, str]]] = {"mot": (30.0, 1), "sgan": (2.5, "auto")}
CSV_HEADER = ("time", "frame", "track_id", "step", "t_pred", "x", "y", "observed")


# --------------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------------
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


def _time_map(fmt: str, rows: TrackRows, fps_in: Optional[float], frame_step: Union[None, int, str]) -> TimeMap:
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


def _to_ground(rows: TrackRows, homography: Homography, where: str) -> TrackRows:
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


# --------------------------------------------------------------------------------------------
# Streaming
# --------------------------------------------------------------------------------------------
class Emission(NamedTuple):
    """One written prediction: the stream's result and the input frame whose update produced it."""

    frame: int
    result: Any  # pishgu_edge.tracks.StreamResult


def _frames(rows: TrackRows) -> Iterator[Tuple[int, np.ndarray, np.ndarray]]:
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
    for i, (frame, ids, xy) in enumerate(_frames(rows)):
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


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------
def plot_predictions(rows: TrackRows, time_map: TimeMap, emissions: Sequence[Emission], out: Union[str, Path],
                     scale: float = 1.0, units: str = "", image_coords: bool = False, title: str = "") -> Path:
    """Draw every track of ``rows`` (solid, one colour per track, a dot at its end) and every
    prediction of ``emissions`` (dashed, from the track's position at the prediction instant) to
    ``out`` (PNG). ``image_coords`` flips the y axis (pixels, y down)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 6.0))
    cmap = plt.get_cmap("tab10")
    t_all = time_map.seconds(rows.frame)
    tracks = np.unique(rows.track)
    colour = {int(tid): cmap(i % 10) for i, tid in enumerate(tracks)}
    paths: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
    for tid in tracks.tolist():
        m = rows.track == tid
        o = np.argsort(t_all[m], kind="stable")
        t, xy = t_all[m][o], rows.xy[m][o]
        paths[tid] = (t, xy)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour[tid], lw=1.6, alpha=0.9)
        if len(xy) >= 2 and np.any(xy[-1] != xy[-2]):  # an arrow head shows the direction
            ax.annotate("", xy=tuple(xy[-1]), xytext=tuple(xy[-2]),
                        arrowprops=dict(arrowstyle="-|>", color=colour[tid], lw=1.2, mutation_scale=12))
    for em in emissions:
        r = em.result
        pos = r.positions.astype(np.float64) / scale
        for i, tid in enumerate(r.ids):
            c = colour.get(tid, "k")
            path = paths.get(tid)
            if path is not None and path[0][0] <= r.time <= path[0][-1]:
                x0 = [np.interp(r.time, path[0], path[1][:, 0]), np.interp(r.time, path[0], path[1][:, 1])]
                line = np.vstack([x0, pos[i]])
                ax.plot(x0[0], x0[1], "o", color=c, ms=3.5, mfc="white", mew=1.0)
            else:
                line = pos[i]
            ax.plot(line[:, 0], line[:, 1], "--", color=c, lw=1.1, alpha=0.8)
    ax.plot([], [], "-", color="0.3", label="track (input)")
    if emissions:
        ax.plot([], [], "--", color="0.3", lw=1.1, label="predicted")
        ax.plot([], [], "o", color="0.3", ms=3.5, mfc="white", mew=1.0, label="prediction made")
    ax.set_aspect("equal", adjustable="datalim")
    if image_coords:
        ax.invert_yaxis()
    if units:
        ax.set_xlabel(f"x [{units}]")
        ax.set_ylabel(f"y [{units}]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    try:
        fig.savefig(out, dpi=100)
    except OSError as e:
        raise PishguError(f"{out}: cannot write plot: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def _frame_step(text: str) -> Union[int, str]:
    return "auto" if text == "auto" else positive_int(text)


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``predict`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "predict", help="predict the paths in a tracker output file (MOT or Social-GAN) -> CSV",
        description="Feed tracker output (MOTChallenge 'frame, id, left, top, width, height, ...' or "
                    "Social-GAN 'frame id x y') frame by frame into a model's streaming front end and "
                    "write the predicted paths as CSV: time, frame, track_id, step, t_pred, x, y, observed. "
                    "Timestamps are frame / (frame_step * fps_in) seconds.",
        epilog="example: pishgu-edge predict --model zara1-paper --input crowds_zara01.txt --format sgan "
               "--start 80 --stop 100 --every 5 --out predictions.csv --plot predictions.png")
    p.add_argument("--model", required=True, help="bundled model name (see `pishgu-edge info`), domain, or .onnx path")
    p.add_argument("--input", required=True, help="tracker output file")
    p.add_argument("--out", required=True, help="CSV to write ('-' for stdout)")
    p.add_argument("--format", choices=FORMATS, default="auto",
                   help="input format (default auto: picked from the first line)")
    p.add_argument("--fps-in", type=positive_float, default=None,
                   help="input frames per second (default: mot 30, sgan 2.5)")
    p.add_argument("--frame-step", type=_frame_step, default=None,
                   help="frame-id increment per input frame, or 'auto' (from each track's own frame differences; "
                        "an error when the tracks disagree) (default: mot 1, sgan auto = 10 for ETH/UCY)")
    p.add_argument("--anchor", choices=("bottom", "center"), default="bottom",
                   help="MOT box point tracked: bottom centre (ground contact, default) or centre")
    coords = p.add_mutually_exclusive_group()
    coords.add_argument("--scale", type=positive_float, default=1.0,
                        help="multiply input coordinates by this to get the model's units (e.g. metres per pixel "
                             "of a camera looking straight down); predictions are written back in the input's "
                             "units (default 1)")
    coords.add_argument("--homography", metavar="H.txt",
                        help="3x3 homography (three rows of three numbers) mapping image pixels to the ground "
                             "plane in the model's units, for perspective cameras; predictions are written in "
                             "ground coordinates")
    p.add_argument("--start", type=float, default=None, metavar="SECONDS",
                   help="ignore rows before this timestamp")
    p.add_argument("--stop", type=float, default=None, metavar="SECONDS",
                   help="ignore rows after this timestamp")
    p.add_argument("--emit", choices=("step", "frame"), default="step",
                   help="write each model step's prediction once (step) or the current prediction at every "
                        "input frame (frame) (default step)")
    p.add_argument("--every", type=positive_int, default=1, metavar="K",
                   help="write only every K-th model step (--emit step) or input frame (--emit frame), counted "
                        "from the first (default 1)")
    p.add_argument("--min-history", type=positive_int, default=None, metavar="N",
                   help="samples a track needs before it is predicted, 1..T_in (default T_in: a full window)")
    p.add_argument("--pad", choices=("velocity", "repeat"), default="velocity",
                   help="how windows shorter than T_in are completed, with --min-history (default velocity: "
                        "constant-velocity back-extrapolation)")
    p.add_argument("--max-gap", type=positive_float, default=None, metavar="SECONDS",
                   help="longest gap in a track that is interpolated; longer restarts it (default 3 model steps)")
    p.add_argument("--plot", metavar="OUT.png", help="draw tracks and predictions (needs matplotlib)")
    add_max_speed(p)
    add_threads(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """``pishgu-edge predict``; raises PishguError on bad input (the CLI prints it, exit 2)."""
    if args.plot:
        pyplot()  # fail before the work
    for name in ("start", "stop"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise InputError(f"--{name} must be a finite number of seconds, got {v!r}")
    if args.start is not None and args.stop is not None and args.start > args.stop:
        raise InputError(f"--start {args.start:g} is after --stop {args.stop:g}")
    homography = None if args.homography is None else Homography.from_file(args.homography)
    rows, fmt = read_tracks(args.input, args.format, args.anchor)
    if homography is not None:
        rows = _to_ground(rows, homography, args.homography)
    time_map = _time_map(fmt, rows, args.fps_in, args.frame_step)
    t = time_map.seconds(rows.frame)
    if args.start is not None or args.stop is not None:
        lo = -math.inf if args.start is None else args.start
        hi = math.inf if args.stop is None else args.stop
        m = (t >= lo) & (t <= hi)
        if not m.any():
            raise DataError(f"{args.input}: no rows between --start {args.start} and --stop {args.stop} s "
                            f"(the file spans {t.min():.6g} .. {t.max():.6g} s with {time_map.describe()})")
        rows = TrackRows(rows.frame[m], rows.track[m], rows.xy[m], rows.line[m], rows.source)
    predictor = Predictor(args.model, threads=args.threads,
                          **({} if args.max_speed is None else {"max_speed": args.max_speed}))
    spec = predictor.spec
    if args.min_history is not None and args.min_history > spec.t_in:
        raise InputError(f"--min-history {args.min_history} exceeds the model's T_in = {spec.t_in}")
    options: Dict[str, Any] = {"pad": args.pad}
    if args.min_history is not None:
        options["min_history"] = args.min_history
    if args.max_gap is not None:
        options["max_gap"] = args.max_gap
    stream = predictor.stream(**options)
    emissions = stream_predictions(stream, rows, time_map, emit=args.emit, every=args.every, scale=args.scale)
    keep: Optional[List[Emission]] = [] if args.plot else None
    to_stdout = args.out == "-"
    log = sys.stderr if to_stdout else sys.stdout
    if to_stdout:
        n_rows, n_em = write_csv(emissions, sys.stdout, args.scale, keep)
    else:
        try:
            fh = open(args.out, "w", encoding="utf-8", newline="")
        except OSError as e:
            raise PishguError(f"{args.out}: cannot write CSV: {e.strerror or e}") from None
        with fh:
            n_rows, n_em = write_csv(emissions, fh, args.scale, keep)
    t_lo, t_hi = float(time_map.seconds(rows.frame.min())), float(time_map.seconds(rows.frame.max()))
    n_frames = int(np.unique(rows.frame).size)
    n_tracks = int(np.unique(rows.track).size)
    print(f"read {len(rows)} rows, {n_frames} frames, {n_tracks} tracks from {args.input} ({fmt}, "
          f"{time_map.describe()})", file=log)
    print(f"model {spec.name}: {spec.t_in} -> {spec.t_out} steps at {spec.fps:g} Hz ({spec.units}); "
          f"wrote {n_rows} rows ({n_em} predictions) to {args.out}", file=log)
    if n_em == 0:
        print(f"note: no track had {options.get('min_history', spec.t_in)} samples at {spec.fps:g} Hz; "
              "nothing predicted (try --min-history or check --fps-in / --frame-step)", file=log)
    if stream.speed_restarts:
        print(f"note: {stream.speed_restarts} track restart(s): a detection implied more than "
              f"{stream.max_speed:g} {spec.units}/s (an id switch or a jump; --max-speed sets the bound)", file=log)
    if args.plot:
        image = fmt == "mot" and homography is None
        units = spec.units if args.scale == 1.0 else ("px" if image else "")
        out = plot_predictions(rows, time_map, keep or [], args.plot, scale=args.scale, units=units,
                               image_coords=image,
                               title=f"{spec.name} on {Path(args.input).name}, "
                                     f"{t_lo:.6g}-{t_hi:.6g} s, {n_tracks} tracks")
        print(f"plot written to {out}", file=log)
    return 0
