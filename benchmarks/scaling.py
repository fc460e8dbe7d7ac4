"""Frame latency and per-sample latency against subjects per frame (1 to 4096), one model.

    python benchmarks/scaling.py [--model ngsim-paper] [--threads 1] [--out benchmarks/results]

Writes ``scaling_<model>_t<threads>.md`` (a markdown table) and ``.png`` (log-log plot of frame
and per-sample latency against subjects; needs matplotlib) under ``--out``. Each size is timed in
interleaved rounds (every size once per round, a short burst each), median over rounds; frames are
``pishgu_edge.timing`` synthetic random walks for the model's domain, timed through ``Predictor``.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SIZES = (1, 2, 4, 8, 16, 32, 64, 128, 158, 256, 512, 1024, 2048, 4096)


def measure(model: str, threads: int, sizes=SIZES, rounds: int = 7, budget_ms: float = 40.0, seed: int = 0):
    from pishgu_edge import Predictor
    from pishgu_edge.domains import model_domain
    from pishgu_edge.timing import interleaved, synthetic_frames, time_calls

    predictor = Predictor(model, threads=threads)
    domain = model_domain(predictor.spec)
    rng = np.random.default_rng(seed)
    frames = {n: synthetic_frames(domain, [n], rng)[0] for n in sizes}
    fns = {n: functools.partial(predictor.predict, x) for n, x in frames.items()}
    calls = {}
    for n, fn in fns.items():  # warm-up, and calls per burst from a first timing
        first = float(time_calls(fn, calls=1, warmup=1).wall[0])
        calls[n] = int(np.clip(budget_ms / 1e3 / max(first, 1e-6), 3, 200))
    per_round = interleaved(fns, rounds, calls)
    rows = []
    for n in sizes:
        ms = float(np.median(per_round[n].wall)) * 1e3
        rows.append({"subjects": n, "frame_ms": ms, "per_sample_us": ms * 1e3 / n, "fps": 1e3 / ms,
                     "frame_cpu_ms": float(np.median(per_round[n].cpu)) * 1e3})
    return {"model": predictor.spec.name, "threads": threads, "rounds": rounds, "rows": rows}


def markdown(res) -> str:
    by_n = {r["subjects"]: r for r in res["rows"]}
    lines = [f"Model {res['model']}, {res['threads']} intra-op thread(s), through `Predictor`, median of "
             f"{res['rounds']} interleaved rounds. CPU ms: the calling thread's CPU time per frame (with one "
             "thread, the frame's cost without the time other processes held the core).", "",
             "| subjects | frame ms | per-sample us | frames/s | CPU ms |", "|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['subjects']} | {r['frame_ms']:.4f} | {r['per_sample_us']:.2f} | {r['fps']:.0f} "
                     f"| {r['frame_cpu_ms']:.4f} |")
    if 256 in by_n and 2048 in by_n:
        wall = by_n[2048]["frame_ms"] / by_n[256]["frame_ms"]
        cpu = by_n[2048]["frame_cpu_ms"] / by_n[256]["frame_cpu_ms"]
        lines += ["", f"frame time at 2048 / at 256 subjects: {wall:.2f} wall, {cpu:.2f} CPU time (8 = linear)"]
    return "\n".join(lines) + "\n"


def plot(res, path: Path) -> bool:
    from pishgu_edge.cli.plots import pyplot
    from pishgu_edge.errors import PishguError

    try:
        plt = pyplot()
    except PishguError as e:
        print(f"{e}: no plot", file=sys.stderr)
        return False
    n = np.array([r["subjects"] for r in res["rows"]])
    frame = np.array([r["frame_ms"] for r in res["rows"]])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.loglog(n, frame, "o-", label="frame latency (ms)")
    ax.loglog(n, frame * 1e3 / n, "s-", label="per-sample latency (us)")
    cpu = np.array([r["frame_cpu_ms"] for r in res["rows"]])
    ax.loglog(n, cpu, ".--", alpha=0.6, label="frame CPU time (ms)")
    ax.set_xlabel("subjects per frame")
    ax.set_title(f"{res['model']}, {res['threads']} thread(s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="ngsim-paper")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--max-subjects", type=int, default=4096)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    res = measure(args.model, args.threads, [n for n in SIZES if n <= args.max_subjects], args.rounds)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"scaling_{res['model']}_t{args.threads}"
    text = markdown(res)
    stem.with_suffix(".md").write_text(text)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    print(text)
    if plot(res, stem.with_suffix(".png")):
        print(f"wrote {stem}.md, .json and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
