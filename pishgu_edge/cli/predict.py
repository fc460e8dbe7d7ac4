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
import math
import sys
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from ..errors import InputError, PishguError
from ..geometry import Homography
from ..predictor import Predictor
from ..replay import FORMATS, Emission, read_tracks, rows_between, stream_predictions, time_map, to_ground, write_csv
from .args import add_max_speed, add_threads, positive_float, positive_int
from .plots import plot_predictions, pyplot

__all__ = ["add_cli", "run"]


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
        rows = to_ground(rows, homography, args.homography)
    times = time_map(fmt, rows, args.fps_in, args.frame_step)
    rows = rows_between(rows, times, args.start, args.stop)
    predictor = Predictor(args.model, threads=args.threads,
                          **({} if args.max_speed is None else {"max_speed": args.max_speed}))
    spec = predictor.spec
    if args.min_history is not None and args.min_history > spec.t_in:
        raise InputError(f"--min-history {args.min_history} exceeds the model's T_in = {spec.t_in}")
    options = {key: value for key, value in (("pad", args.pad), ("min_history", args.min_history),
                                             ("max_gap", args.max_gap)) if value is not None}
    stream = predictor.stream(**options)
    emissions = stream_predictions(stream, rows, times, emit=args.emit, every=args.every, scale=args.scale)
    keep: Optional[List[Emission]] = [] if args.plot else None
    log = sys.stderr if args.out == "-" else sys.stdout
    n_rows, n_em = _write(emissions, args.out, args.scale, keep)
    n_tracks = int(np.unique(rows.track).size)
    print(f"read {len(rows)} rows, {int(np.unique(rows.frame).size)} frames, {n_tracks} tracks from {args.input} "
          f"({fmt}, {times.describe()})", file=log)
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
        t_lo, t_hi = float(times.seconds(rows.frame.min())), float(times.seconds(rows.frame.max()))
        title = f"{spec.name} on {Path(args.input).name}, {t_lo:.6g}-{t_hi:.6g} s, {n_tracks} tracks"
        out = plot_predictions(rows, times, keep or [], args.plot, scale=args.scale,
                               units=spec.units if args.scale == 1.0 else ("px" if image else ""), image_coords=image,
                               title=title)
        print(f"plot written to {out}", file=log)
    return 0


def _write(emissions, out: str, scale: float, keep: Optional[List[Emission]]) -> Tuple[int, int]:
    """The CSV to ``out`` ('-': stdout); (rows, predictions) written."""
    if out == "-":
        return write_csv(emissions, sys.stdout, scale, keep)
    try:
        fh = open(out, "w", encoding="utf-8", newline="")
    except OSError as e:
        raise PishguError(f"{out}: cannot write CSV: {e.strerror or e}") from None
    with fh:
        return write_csv(emissions, fh, scale, keep)
