"""Where a model's frame time goes, as ratios to `ngsim-paper`'s `predict` timed in the same rounds.

    python benchmarks/frame_parts.py [vehicle us101] [--subjects 158] [--rounds 11]

Per model, on one synthetic frame of its domain (`pishgu_edge.timing.synthetic_frames`), one thread: the whole
`Predictor.predict`, its feed (`session_inputs`: checks, the shift, neighbour lists and offsets) and the raw
onnxruntime session on that feed. Interleaved rounds (`pishgu_edge.timing.interleaved`), medians of the per-round
ratios, so machine noise hits every part alike.
"""
from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.domains import model_domain  # noqa: E402
from pishgu_edge.registry import resolve  # noqa: E402
from pishgu_edge.timing import interleaved, synthetic_frames  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="*", default=["vehicle", "us101"])
    parser.add_argument("--subjects", type=int, default=158)
    parser.add_argument("--rounds", type=int, default=11)
    args = parser.parse_args(argv)
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    paper = Predictor("ngsim-paper", threads=1)
    fns = {"ngsim-paper predict": functools.partial(
        paper.predict, synthetic_frames(model_domain(paper.spec), [args.subjects], rng)[0])}
    for name in args.models:
        p = Predictor(name, threads=1)
        frame = synthetic_frames(model_domain(p.spec), [args.subjects], rng)[0]
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(resolve(name)), options, providers=["CPUExecutionProvider"])
        fns[f"{name} predict"] = functools.partial(p.predict, frame)
        fns[f"{name} feed"] = functools.partial(p.session_inputs, frame)
        fns[f"{name} session"] = functools.partial(session.run, None, p.session_inputs(frame))
    times = interleaved(fns, args.rounds, 30, warmup=3)
    base = np.asarray(times["ngsim-paper predict"].wall)
    print(f"{args.subjects} subjects, one thread, {args.rounds} interleaved rounds; ratio to ngsim-paper predict:")
    for part, t in times.items():
        print(f"  {part:28s} {float(np.median(np.asarray(t.wall) / base)):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
