"""Frames per second: many frames per `Predictor.predict_frames` call against one `predict` call per frame.

    python benchmarks/throughput.py [--model eth] [--subjects 8] [--calls 1 8 64 512] [--threads 1] [--json out.json]

ETH-sized frames (8 pedestrians each, `pishgu_edge.timing.synthetic_frames`), one process,
`Predictor(threads=)` (default 1; with more, a fully connected model deals the frames of one
predict_frames call round the threads). For each count k of frames, `predict_frames(k frames)` and k
`predict` calls on the same frames are timed in interleaved rounds (`pishgu_edge.timing.interleaved`:
a short burst of each per round, so that machine noise hits both alike); the figures are medians over
rounds, the ratio the median of per-round ratios. CPU: the calling thread's CPU time (what other
processes on a shared machine do not inflate).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COUNTS = (1, 8, 64, 512)


def measure(model: str = "eth", subjects: int = 8, counts=COUNTS, rounds: int = 7, budget_s: float = 0.05,
            seed: int = 0, threads: int = 1) -> dict:
    from pishgu_edge import Predictor
    from pishgu_edge.domains import model_domain
    from pishgu_edge.timing import cpu_model, interleaved, synthetic_frames, time_calls

    predictor = Predictor(model, threads=threads)
    frames = synthetic_frames(model_domain(predictor.spec), [subjects] * max(counts), np.random.default_rng(seed))
    rows = []
    for k in counts:
        chunk = frames[:k]
        fns = {"frames": lambda chunk=chunk: predictor.predict_frames(chunk),
               "loop": lambda chunk=chunk: [predictor.predict(f) for f in chunk]}
        calls = {}
        for name, fn in fns.items():  # calls per burst from a first timing
            first = float(time_calls(fn, calls=1, warmup=1).wall[0])
            calls[name] = int(np.clip(budget_s / max(first, 1e-6), 2, 200))
        t = interleaved(fns, rounds, calls)
        ratio = t["loop"].wall / t["frames"].wall
        rows.append({
            "frames_per_call": k,
            "predict_frames_fps": k / float(np.median(t["frames"].wall)),
            "predict_loop_fps": k / float(np.median(t["loop"].wall)),
            "predict_frames_cpu_fps": k / float(np.median(t["frames"].cpu)),
            "predict_loop_cpu_fps": k / float(np.median(t["loop"].cpu)),
            "ratio": float(np.median(ratio)),
        })
    return {"model": predictor.spec.name, "subjects": subjects, "threads": threads, "rounds": rounds,
            "neighbour_radius": predictor.spec.neighbour_radius, "cpu": cpu_model(), "rows": rows}


def markdown(res: dict) -> str:
    one_call = "one onnxruntime call per predict_frames" if res["neighbour_radius"] > 0 else \
        "this model has no locality radius: predict_frames runs one onnxruntime call per frame"
    lines = [f"Model {res['model']}, {res['subjects']} subjects per frame, {res['threads']} thread(s), medians of "
             f"{res['rounds']} interleaved rounds; {one_call}. CPU: the calling thread's CPU time.", "",
             "| frames per call | predict_frames frames/s | one predict per frame, frames/s | ratio "
             "| CPU frames/s (frames / loop) |", "|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['frames_per_call']} | {r['predict_frames_fps']:,.0f} | {r['predict_loop_fps']:,.0f} "
                     f"| {r['ratio']:.2f}x | {r['predict_frames_cpu_fps']:,.0f} / {r['predict_loop_cpu_fps']:,.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="eth")
    parser.add_argument("--subjects", type=int, default=8)
    parser.add_argument("--calls", type=int, nargs="+", default=list(COUNTS), metavar="K",
                        help="frames per predict_frames call (default 1 8 64 512)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON ('-': stdout)")
    args = parser.parse_args(argv)
    res = measure(args.model, args.subjects, args.calls, args.rounds, threads=args.threads)
    print(markdown(res))
    if args.json is not None:
        text = json.dumps(res, indent=2) + "\n"
        if str(args.json) == "-":
            print(text)
        else:
            args.json.write_text(text)
            print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
