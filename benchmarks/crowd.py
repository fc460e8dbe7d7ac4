"""Cost of bounded neighbourhoods: large crowds in linear time and memory, own models against ngsim-paper.

    python benchmarks/crowd.py [--model pedestrian] [--json out.json]

Prints, measured in this process (interleaved rounds, median):
- time per subject of a 5,000-pedestrian frame spread over 300 m x 300 m against a 158-subject frame at the
  same density (target <= 2x), and peak RSS of a fresh process that predicts the 5,000 frame (target <= 300 MB);
- worst cases (issue 18): 40,000 co-located subjects (`np.zeros((40000, t_in, 2))`: time, target < 2 s, and peak
  RSS of a fresh process, target < 300 MB) and 140,000 pedestrians over 300 m x 300 m (time per subject against
  the 5,000 frame's, target <= 2x, and peak RSS of a fresh process, target <= 1 GB);
- each own model's 158-subject frame time against `ngsim-paper`'s (target <= 1.3x), frames from
  `pishgu_edge.timing.synthetic_frames`.
"""
from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

def walkers(rng: np.random.Generator, n: int, side: float, t_in: int, fps: float) -> np.ndarray:
    """Pedestrians at about 1.3 m/s in random directions, uniformly over a side x side square."""
    heading = rng.uniform(-np.pi, np.pi, n)
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * (1.3 / fps)
    start = rng.uniform(0, side, (n, 1, 2))
    return (start + step[:, None] * np.arange(t_in)[None, :, None]
            + rng.normal(0, 0.02, (n, t_in, 2))).astype(np.float32)


def crowd(case: str, spec) -> np.ndarray:
    """A worst-case frame: "colocated" (40,000 subjects at one spot) or n walkers over 300 m x 300 m."""
    if case == "colocated":
        return np.zeros((40000, spec.t_in, 2), np.float32)
    return walkers(np.random.default_rng(0), int(case), 300.0, spec.t_in, spec.fps)


def _child(model: str, case: str):
    """(peak RSS MB after loading, after predicting, seconds of the one predict) in a fresh process."""
    out = subprocess.run([sys.executable, __file__, "--model", model, "--peak-rss-child", case],
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1]), float(out[2])


def worst_cases(model: str, us_per_subject_5000: float) -> dict:
    """The worst-case rows, each in a fresh process (its first call: the time includes one-off warm-up)."""
    rows = {}
    for case, n, rss_target in (("colocated", 40000, 300.0), ("140000", 140000, 1024.0)):
        loaded, peak, seconds = _child(model, case)
        rows[case] = {"subjects": n, "seconds": seconds, "us_per_subject": seconds / n * 1e6,
                      "peak_rss_mb": peak, "peak_rss_mb_loaded": loaded}
        label = "40,000 co-located" if case == "colocated" else "140,000 over 300 m x 300 m"
        extra = ("target < 2 s" if case == "colocated" else
                 f"{seconds / n * 1e6 / us_per_subject_5000:.2f}x the 5,000 frame per subject, target <= 2")
        print(f"worst case, {label}: {seconds:.2f} s ({extra}); peak RSS {peak:.0f} MB (target < {rss_target:.0f})")
    return rows


def main(argv=None) -> int:
    from pishgu_edge import Predictor
    from pishgu_edge.domains import model_domain
    from pishgu_edge.timing import interleaved, synthetic_frames

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="pedestrian", help="pedestrian model for the crowd (default pedestrian)")
    parser.add_argument("--compare", nargs="*", default=None, help="own models to time against ngsim-paper at 158 "
                        "(default: every bundled own model)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json")
    parser.add_argument("--peak-rss-child", nargs="?", const="5000", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--no-worst", action="store_true", help="skip the worst-case rows (40,000 co-located, "
                        "140,000 over 300 m x 300 m)")
    args = parser.parse_args(argv)
    if args.peak_rss_child:  # print the peak RSS after loading, then after predicting the frame, and its time
        from pishgu_edge.timing import peak_rss_mb

        predictor = Predictor(args.model)
        loaded = peak_rss_mb()
        frame = crowd(args.peak_rss_child, predictor.spec)
        start = time.perf_counter()
        predictor.predict(frame)
        print(loaded, peak_rss_mb(), time.perf_counter() - start)
        return 0
    out = {}

    predictor = Predictor(args.model)
    spec = predictor.spec
    rng = np.random.default_rng(0)
    side_158 = 300.0 * np.sqrt(158 / 5000)  # same density as 5,000 over 300 m x 300 m
    frames = {n: walkers(rng, n, side, spec.t_in, spec.fps) for n, side in ((158, side_158), (5000, 300.0))}
    fns = {n: functools.partial(predictor.predict, x) for n, x in frames.items()}
    t = interleaved(fns, args.rounds, {158: 20, 5000: 2}, warmup=1)
    per = {n: float(np.median(t[n].wall)) / n * 1e6 for n in frames}
    # Peak memory in a fresh process of its own (this one holds the other frames and models).
    rss = _child(args.model, "5000")
    if not args.no_worst:
        out["worst"] = worst_cases(args.model, per[5000])
    out["crowd"] = {"model": spec.name, "us_per_subject_158": per[158], "us_per_subject_5000": per[5000],
                    "ratio_5000_to_158": per[5000] / per[158], "peak_rss_mb_before": float(rss[0]),
                    "peak_rss_mb_after_5000": float(rss[1])}
    print(f"{spec.name}: {per[158]:.2f} us/subject at 158, {per[5000]:.2f} at 5,000 over 300 m x 300 m "
          f"(ratio {per[5000] / per[158]:.2f}, target <= 2); peak RSS of a fresh process {float(rss[1]):.0f} MB "
          f"({float(rss[0]):.0f} MB after loading; target <= 300)")

    from pishgu_edge.registry import bundled_models

    own = args.compare if args.compare is not None else [m for m in bundled_models() if not m.endswith("-paper")]
    paper = Predictor("ngsim-paper")
    fns = {"ngsim-paper": functools.partial(paper.predict, synthetic_frames(model_domain(paper.spec), [158], rng)[0])}
    for name in own:
        p = Predictor(name)
        fns[name] = functools.partial(p.predict, synthetic_frames(model_domain(p.spec), [158], rng)[0])
    t = interleaved(fns, args.rounds, 20, warmup=2)
    base = np.asarray(t["ngsim-paper"].wall)
    out["vs_ngsim_paper_158"] = {}
    for name in own:
        ratio = float(np.median(np.asarray(t[name].wall) / base))  # round by round
        out["vs_ngsim_paper_158"][name] = ratio
        print(f"{name} at 158 subjects: {ratio:.2f}x ngsim-paper (target <= 1.3)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
