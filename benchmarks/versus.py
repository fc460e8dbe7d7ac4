"""This checkout's `Predictor.predict` against another commit's, in one process (the runtime's own overhead).

    python benchmarks/versus.py [--rev b762404] [--models ngsim-paper us101] [--sizes 1 158 2048] [--threads 1 2]

The other commit's `pishgu_edge` is taken with `git archive` into a temporary folder and imported under another name,
so both run in the same process on the same inputs (`pishgu_edge.timing.synthetic_frames`), checked equal first.
Prints, per model, threads and frame size, the median over interleaved rounds of the per-round time ratio
(this / other; below 1 is faster).
"""
from __future__ import annotations

import argparse
import importlib
import io
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.domains import model_domain  # noqa: E402
from pishgu_edge.timing import synthetic_frames  # noqa: E402


def import_other(rev: str, into: Path):
    """The package `pishgu_edge` of commit `rev`, importable as `pishgu_edge_<rev>` (relative imports inside)."""
    name = f"pishgu_edge_{rev}"
    data = subprocess.run(["git", "archive", rev, "pishgu_edge"], cwd=ROOT, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    (into / "pishgu_edge").rename(into / name)
    sys.path.insert(0, str(into))
    return importlib.import_module(name)


def ratio(ours, other, frame: np.ndarray, rounds: int) -> float:
    calls = max(5, min(2000, 20000 // len(frame)))
    ratios = []
    for r in range(rounds):
        times = {}
        for key, p in (("ours", ours), ("other", other)) if r % 2 else (("other", other), ("ours", ours)):
            t0 = time.perf_counter()
            for _ in range(calls):
                p.predict(frame)
            times[key] = time.perf_counter() - t0
        ratios.append(times["ours"] / times["other"])
    return float(np.median(ratios))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", default="b762404")
    ap.add_argument("--models", nargs="+", default=["ngsim-paper", "us101"])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 158, 2048])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--rounds", type=int, default=21)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        other_pkg = import_other(args.rev, Path(tmp))
        print(f"| model | threads | {' | '.join(str(n) for n in args.sizes)} |")
        print(f"|---|---:|{'---:|' * len(args.sizes)}")
        for model in args.models:
            for threads in args.threads:
                ours, other = Predictor(model, threads=threads), other_pkg.Predictor(model, threads=threads)
                frames = synthetic_frames(model_domain(ours.spec), args.sizes, np.random.default_rng(0))
                cells = []
                for frame in frames:
                    np.testing.assert_allclose(ours.predict(frame), other.predict(frame), rtol=1e-5, atol=1e-5)
                    cells.append(f"{ratio(ours, other, frame, args.rounds):.3f}")
                print(f"| `{model}` | {threads} | {' | '.join(cells)} |", flush=True)


if __name__ == "__main__":
    main()
