"""Soak test of the streaming layer: many updates with constant track churn.

Feeds ``--updates`` frames (default 100k) to a :class:`pishgu_edge.tracks.TrackStream`,
with about ``--live`` tracks alive at any time whose ids are constantly replaced (tracks
live ``--lifetime`` seconds on average; a fresh id takes an ended track's place at once),
missed detections (``--miss``) and a jittery camera clock. Reports memory (tracemalloc's
traced bytes and the process RSS, sampled at intervals; the target is flat after warm-up)
and per-update latency percentiles (timed around ``update_arrays`` alone, predict_fn
included). Memory is sampled right after ``gc.collect()``, which also empties CPython's
object free lists (up to 2000 spare tuples per size), so what is left is what the stream
really holds. tracemalloc slows every allocation: take latencies with ``--no-tracemalloc``.

The predictor is the real model (``Predictor(--model)``) when it can be loaded, else --
or with ``--stub`` -- a numpy constant-velocity stand-in of the same shapes.

    python benchmarks/soak.py                       # 100k updates, real model if available
    python benchmarks/soak.py --stub --updates 20000
    python benchmarks/soak.py --camera-fps 30       # 30 FPS camera into the model's rate
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pishgu_edge.tracks import TrackStream  # noqa: E402


def stub_predictor(t_in: int, t_out: int):
    steps = np.arange(1, t_out + 1, dtype=np.float32)[None, :, None]

    def predict(windows: np.ndarray) -> np.ndarray:
        vel = windows[:, -1] - windows[:, -2]
        return windows[:, -1:, :] + steps * vel[:, None, :]

    return predict


def load_predictor(args):
    """(predict_fn, t_in, t_out, fps, description)."""
    if not args.stub:
        try:
            from pishgu_edge import Predictor  # the real runtime, when built

            model = Predictor(args.model)
            spec = model.spec
            return model.predict, int(spec.t_in), int(spec.t_out), float(spec.fps), "Predictor(%r)" % args.model
        except Exception as exc:  # not available here: say so, use the stand-in
            print("note: real model unavailable (%s: %s); using the numpy stub" % (type(exc).__name__, exc),
                  file=sys.stderr)
    return stub_predictor(8, 12), 8, 12, 2.5, "numpy constant-velocity stub (8 -> 12 @ 2.5 FPS)"


def rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # peak, Linux units


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=100_000, help="frames to feed (default 100000)")
    ap.add_argument("--live", type=int, default=20, help="tracks alive at any time (default 20)")
    ap.add_argument("--lifetime", type=float, default=20.0,
                    help="mean track lifetime in seconds; an ended track's id is replaced by a new one at "
                         "once (default 20: at 2.5 FPS a track ends with probability 0.02 per frame)")
    ap.add_argument("--miss", type=float, default=0.05, help="per-detection miss probability (default 0.05)")
    ap.add_argument("--camera-fps", type=float, default=None,
                    help="camera frame rate (default: the model's, so every frame is a model frame)")
    ap.add_argument("--model", default="eth-paper", help="Predictor name (default eth-paper)")
    ap.add_argument("--stub", action="store_true", help="use the numpy stand-in, not the real model")
    ap.add_argument("--samples", type=int, default=20, help="memory samples over the run (default 20)")
    ap.add_argument("--warmup", type=float, default=0.1, help="fraction of the run counted as warm-up")
    ap.add_argument("--no-tracemalloc", action="store_true",
                    help="RSS only (tracemalloc slows every allocation, inflating latencies)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    args = ap.parse_args(argv)
    if args.updates < 10 or args.live < 1 or not args.lifetime > 0:
        ap.error("--updates must be >= 10, --live >= 1 and --lifetime > 0")

    predict, t_in, t_out, fps, desc = load_predictor(args)
    cam = args.camera_fps or fps
    churn = min(1.0, 1.0 / (args.lifetime * cam))  # per-frame end probability
    calls = [0]

    def counted(windows):
        calls[0] += 1
        return predict(windows)

    stream = TrackStream(counted, t_in, t_out, fps, max_tracks=1024)
    rng = np.random.default_rng(args.seed)
    n = args.updates
    pos = rng.normal(size=(args.live, 2)) * 5.0
    vel = rng.normal(size=(args.live, 2)) * 1.2
    ids = np.arange(args.live, dtype=np.int64)
    next_id = args.live
    lat = np.empty(n, dtype=np.int64)
    lat.fill(0)  # touch every page now, or RSS grows by 8 bytes an update as the buffer fills
    every = max(1, n // args.samples)
    marks = []  # (update index, traced bytes, rss bytes)
    predicted = 0

    gc.collect()
    if not args.no_tracemalloc:
        tracemalloc.start()
    t_wall = time.perf_counter()
    for i in range(n):
        ended = rng.random(args.live) < churn
        if ended.any():
            k = int(ended.sum())
            ids[ended] = np.arange(next_id, next_id + k)
            next_id += k
            pos[ended] = rng.normal(size=(k, 2)) * 5.0
            vel[ended] = rng.normal(size=(k, 2)) * 1.2
        vel += rng.normal(size=vel.shape) * 0.05
        pos += vel / cam
        seen = rng.random(args.live) >= args.miss
        t = i / cam + rng.uniform(-0.1, 0.1) / cam  # jittered, still increasing
        xy = pos[seen] + rng.normal(size=(int(seen.sum()), 2)) * 0.01
        frame_ids = ids[seen]
        t0 = time.perf_counter_ns()
        res = stream.update_arrays(t, frame_ids, xy)
        lat[i] = time.perf_counter_ns() - t0
        predicted += len(res)
        if i % every == 0 or i == n - 1:
            gc.collect()  # also empties CPython's free lists, which otherwise drift (bounded) upwards
            traced = tracemalloc.get_traced_memory()[0] if not args.no_tracemalloc else 0
            marks.append((i, traced, rss_bytes()))
    wall = time.perf_counter() - t_wall
    if not args.no_tracemalloc:
        tracemalloc.stop()

    warm = int(n * args.warmup)
    after = [m for m in marks if m[0] >= warm]
    us = lat / 1e3
    figures = {
        "predictor": desc, "updates": n, "camera_fps": cam, "model_fps": fps, "live": args.live,
        "ids_seen": int(next_id), "final_live_tracks": len(stream), "buffer_rows": stream.capacity,
        "predict_calls": calls[0], "predictions_returned": int(predicted), "wall_s": round(wall, 2),
        "latency_us": {q: round(float(np.percentile(us, p)), 1)
                       for q, p in (("p50", 50), ("p90", 90), ("p99", 99), ("p99.9", 99.9))},
        "latency_us_max": round(float(us.max()), 1),
        "tracemalloc": not args.no_tracemalloc,
    }
    if not args.no_tracemalloc:
        tr = [m[1] for m in after]
        figures["traced_bytes_after_warmup"] = {"first": tr[0], "last": tr[-1], "min": min(tr), "max": max(tr),
                                                "growth": tr[-1] - tr[0]}
    rss = [m[2] for m in after]
    figures["rss_bytes_after_warmup"] = {"first": rss[0], "last": rss[-1], "growth": rss[-1] - rss[0]}

    print("soak: %s" % desc)
    print("  %d updates (camera %.3g FPS -> model %.3g FPS, %.0f s of video), ~%d live tracks (mean life %.3g s), "
          "%d ids seen, %d live at end, %d buffer rows"
          % (n, cam, fps, n / cam, args.live, args.lifetime, next_id, len(stream), stream.capacity))
    print("  predict_fn calls %d, predictions returned %d, wall %.1f s" % (calls[0], predicted, wall))
    print("  latency per update (us): p50 %(p50).1f  p90 %(p90).1f  p99 %(p99).1f  p99.9 %(p99.9).1f"
          % figures["latency_us"] + "  max %.1f" % figures["latency_us_max"]
          + ("  [tracemalloc on]" if not args.no_tracemalloc else ""))
    print("  memory samples (update, traced KiB, RSS MiB):")
    for i, traced, r in marks:
        flag = "" if i >= warm else "  (warm-up)"
        shown = "-" if args.no_tracemalloc else "%.1f" % (traced / 1024)
        print("    %7d  %9s  %8.2f%s" % (i, shown, r / 2 ** 20, flag))
    if not args.no_tracemalloc:
        g = figures["traced_bytes_after_warmup"]
        print("  traced after warm-up: first %.1f KiB, last %.1f KiB, range %.1f..%.1f KiB, growth %+.1f KiB"
              % (g["first"] / 1024, g["last"] / 1024, g["min"] / 1024, g["max"] / 1024, g["growth"] / 1024))
    g = figures["rss_bytes_after_warmup"]
    print("  RSS after warm-up: first %.2f MiB, last %.2f MiB, growth %+.2f MiB"
          % (g["first"] / 2 ** 20, g["last"] / 2 ** 20, g["growth"] / 2 ** 20))
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
