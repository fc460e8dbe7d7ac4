"""``pishgu-edge bench``: latency of a model on frames of realistic size, through the public `Predictor`.

Frames
------
By default :func:`pishgu_edge.timing.synthetic_frames`: each frame's subject count drawn from a
Poisson distribution with the domain's mean subjects per frame, clipped to [1, the domain's
maximum] (NGSIM 158, at most 248), filled with random walks at plausible speeds.
``--subjects N`` fixes the count; ``--data PATH`` replays the scenes of a data file instead
(Social-GAN text or the US-101 CSV).

Timing
------
By :func:`pishgu_edge.timing.time_calls`: warm-up frames first, then frames are timed one
`predict` call each until ``--frames`` are done or ``--seconds`` have passed (whichever first;
default 3 s). Reported: frame latency percentiles,
per-sample latency (total time / total subjects), frames per second, and the raw onnxruntime
session time of the same frames (what `Predictor`'s checks add is the difference) and the calling
thread's CPU time per frame (with ``--threads 1``, the frame's cost without the time other processes
held the core: compare it with wall time on a shared machine).
``--per-sample`` also times the paper's protocol, one subject per call, on the same frames.
"""
import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any, Dict

import numpy as np
import onnxruntime as ort

from ..domains import DOMAINS, Domain, model_domain
from ..errors import DataError, InputError, PishguError
from ..predictor import Predictor
from ..registry import default_model
from ..timing import cpu_model, data_frames, frame_sizes, measure_predictor, peak_rss_mb, synthetic_frames
from .args import add_threads, positive_float, positive_int

__all__ = ["PAPER_TABLE4", "TABLE4_ROW", "add_cli", "run"]

# The paper's Table 4 (Jetson Xavier NX and Nano CPUs, one subject per call): samples per frame,
# ms per sample and FPS on each board.
PAPER_TABLE4 = {
    "NGSIM": {"samples_per_frame": 158, "xavier_nx_ms_per_sample": 2.69, "xavier_nx_fps": 2.35,
              "nano_ms_per_sample": 3.50, "nano_fps": 1.81},
    "UCY": {"samples_per_frame": 8, "xavier_nx_ms_per_sample": 1.44, "xavier_nx_fps": 86.81,
            "nano_ms_per_sample": 2.41, "nano_fps": 51.81},
    "ETH": {"samples_per_frame": 3, "xavier_nx_ms_per_sample": 1.75, "xavier_nx_fps": 190.48,
            "nano_ms_per_sample": 2.06, "nano_fps": 161.81},
    "ActEV_VIRAT": {"samples_per_frame": 5, "xavier_nx_ms_per_sample": 2.83, "xavier_nx_fps": 70.67,
                    "nano_ms_per_sample": 3.40, "nano_fps": 58.82},
}
TABLE4_ROW = {"ngsim": "NGSIM", "us101": "NGSIM", "eth": "ETH", "hotel": "ETH", "univ": "UCY", "zara1": "UCY",
              "zara2": "UCY", "virat": "ActEV_VIRAT"}

POOL = 64  # distinct frames generated and cycled through


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``bench`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "bench", help="time a model on frames of realistic size",
        description="Time a model through the public Predictor, one call per frame (all subjects of a frame "
                    "at once). Frames: Poisson(domain mean) subjects clipped to [1, domain max] by default "
                    "(NGSIM 158 / 248, UCY 8, ETH 3, VIRAT 5), --subjects N, or the scenes of --data.")
    p.add_argument("--domain", choices=sorted(DOMAINS),
                   help="domain to benchmark (its default model and frame statistics; default ngsim)")
    p.add_argument("--model", help="bundled model name or path to an .onnx file (default: the domain's)")
    p.add_argument("--subjects", type=positive_int, metavar="N", help="fixed number of subjects per frame")
    p.add_argument("--data", metavar="PATH", help="replay the scenes of a data file (Social-GAN text, US-101 CSV)")
    p.add_argument("--frames", type=positive_int, metavar="N",
                   help="timed frames (default: as many as --seconds allow)")
    p.add_argument("--seconds", type=positive_float, metavar="S",
                   help="time budget of the timed phase (default 3 s, or none when --frames is given)")
    p.add_argument("--warmup", type=int, default=20, metavar="N", help="untimed frames first (default 20)")
    add_threads(p)
    p.add_argument("--per-sample", action="store_true",
                   help="also time the paper's protocol: one subject per call, on the same frames")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic frames (default 0)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON to PATH")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (shown on long runs if tqdm is installed)")
    p.set_defaults(func=run)
    return p


def _resolve(args: argparse.Namespace):
    model = args.model if args.model is not None else default_model(args.domain or "ngsim")
    predictor = Predictor(model, threads=args.threads)
    domain = model_domain(predictor.spec, args.domain)
    return predictor, domain


def _table4_line(domain: Domain) -> str:
    row = TABLE4_ROW.get(domain.name)
    if row is None:
        return "paper Table 4: no row for this domain"
    r = PAPER_TABLE4[row]
    return (f"paper Table 4, {row} (Jetson CPUs, other hardware; one subject per call, "
            f"{r['samples_per_frame']} samples/frame): Xavier NX {r['xavier_nx_ms_per_sample']:.2f} ms/sample, "
            f"{r['xavier_nx_fps']:.2f} FPS; Nano {r['nano_ms_per_sample']:.2f} ms/sample, {r['nano_fps']:.2f} FPS")


def run(args: argparse.Namespace) -> int:
    if args.warmup < 0:
        raise PishguError(f"--warmup must be >= 0, got {args.warmup}")
    if args.data is not None and args.subjects is not None:
        raise PishguError("--subjects and --data exclude each other (--data replays the file's scenes)")
    if args.data is not None and not os.path.exists(args.data):
        raise DataError(f"--data {args.data!r} does not exist")
    predictor, domain = _resolve(args)
    spec = predictor.spec
    rng = np.random.default_rng(args.seed)
    if args.data is not None:
        frames = data_frames(args.data, domain)
        source = {"mode": "data", "path": str(args.data)}
    else:
        frames = synthetic_frames(domain, frame_sizes(domain, POOL, rng, args.subjects), rng)
        source = ({"mode": "fixed"} if args.subjects is not None else
                  {"mode": "poisson", "mean": domain.frame_subjects[0], "clip": [1, domain.frame_subjects[1]]})
    try:
        predictor.predict(frames[0])
    except InputError as e:
        raise PishguError(f"the benchmark frames are rejected by model {spec.name!r}: {e}") from None
    max_frames = args.frames
    seconds = args.seconds if args.seconds is not None else (None if args.frames is not None else 3.0)
    long_run = (seconds or 0) > 5 or (max_frames or 0) > 20_000
    progress = long_run and not args.no_progress and sys.stderr.isatty()

    timed = measure_predictor(predictor, frames, max_frames, seconds, args.warmup, progress, args.per_sample)
    result = {
        "domain": domain.name, "model": spec.name, "model_path": str(predictor.path),
        "subjects_per_frame": timed["subjects_per_frame"], "subjects_min": timed["subjects_min"],
        "subjects_max": timed["subjects_max"], "frames_source": source,
        "frames": timed["frames"], "threads": args.threads, "provider": predictor.provider,
        "frame_ms": timed["frame_ms"], "per_sample_ms": timed["per_sample_ms"], "fps": timed["fps"],
        "session_frame_ms": timed["session_frame_ms"], "frame_cpu_ms": timed["frame_cpu_ms"],
        "onnxruntime": ort.__version__, "cpu": cpu_model(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "t_in": spec.t_in, "t_out": spec.t_out,
    }
    if "per_sample_protocol" in timed:
        result["per_sample_protocol"] = timed["per_sample_protocol"]
    row = TABLE4_ROW.get(domain.name)
    if row is not None:
        result["paper_table4"] = dict(PAPER_TABLE4[row], row=row, hardware="Jetson Xavier NX / Nano CPU")
    result["peak_rss_mb"] = peak_rss_mb()
    _print(result, domain)
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        except OSError as e:
            raise PishguError(f"--json {args.json!r} cannot be written: {e}") from None
    return 0


def _print(res: Dict[str, Any], domain: Domain) -> None:
    src = res["frames_source"]
    how = {"poisson": f"Poisson({src.get('mean')}) clipped to {src.get('clip')}", "fixed": "fixed",
           "data": f"scenes of {src.get('path')}"}[src["mode"]]
    fm, sm = res["frame_ms"], res["session_frame_ms"]
    lines = [
        f"pishgu-edge bench: model {res['model']} (domain {res['domain']}, {res['t_in']} -> {res['t_out']} steps)",
        f"  frames: {res['frames']} timed, subjects per frame {how}: mean {res['subjects_per_frame']:.1f}, "
        f"min {res['subjects_min']}, max {res['subjects_max']}",
        f"  onnxruntime {res['onnxruntime']}, {res['provider']}, {res['threads']} thread(s); "
        f"CPU {res['cpu']} ({res['cpu_count']} logical)",
        f"  frame latency ms: p50 {fm['p50']:.3f}  p90 {fm['p90']:.3f}  p99 {fm['p99']:.3f}  mean {fm['mean']:.3f}"
        f"  (raw session p50 {sm['p50']:.3f}; calling thread's CPU time p50 {res['frame_cpu_ms']['p50']:.3f})",
        f"  per-sample latency {res['per_sample_ms'] * 1e3:.2f} us (frame time / subjects), {res['fps']:.1f} FPS",
    ]
    if "per_sample_protocol" in res:
        ps = res["per_sample_protocol"]
        lines.append(f"  one subject per call (paper protocol): {ps['per_sample_ms']:.4f} ms/sample, frame "
                     f"{ps['frame_ms']['mean']:.3f} ms, {ps['fps']:.1f} FPS: batched is "
                     f"{ps['batched_speedup']:.1f}x faster")
    lines.append("  " + _table4_line(domain))
    if res.get("peak_rss_mb") is not None:
        lines.append(f"  peak RSS {res['peak_rss_mb']:.0f} MB")
    print("\n".join(lines))
