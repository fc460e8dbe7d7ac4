"""Leave-one-data-set-out sweeps judged against the best simple baseline at several input-noise levels.

    python experiments/robust_lodo.py train veh-noise --domain vehicle --seeds 0 1 2 -- --aug-noise-max 0.15
    python experiments/robust_lodo.py table --prefix veh-noise- --domain vehicle --json benchmarks/results/x.json

`train` runs `python -m export train` for every held-out set and seed (two jobs at a time, one thread each) into
`runs/robust/<recipe>-<held-out>_s<seed>/`, skipping runs whose folder exists (done, or being run by another
sweep: delete the folder of a run that was stopped). `table` scores each
run's exported ONNX file on its held-out set with `Predictor` (one call per scene, as `pishgu-edge eval` does) at
every sigma of `--sigmas`, with the same seeded noise (`pishgu_edge.evaluate.noisy_windows`, seed 0) for the model
and for every kinematic baseline; the reference is the best baseline on that set at that sigma.
"""
import argparse
import json
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.train import load_data  # noqa: E402
from pishgu_edge.domains import EXTRA_PEDESTRIAN_SETS  # noqa: E402
from pishgu_edge.evaluate import evaluate, noisy_windows, score_baselines  # noqa: E402
from pishgu_edge.predictor import Predictor  # noqa: E402

RUNS = ROOT / "runs" / "robust"
HELD_OUT = {"vehicle": ("us101", "lankershim", "peachtree", "openacc"), "pedestrian": EXTRA_PEDESTRIAN_SETS}
SIGMAS = {"vehicle": (0.0, 0.03, 0.1), "pedestrian": (0.0, 0.05, 0.1)}


def train(args) -> int:
    jobs = []
    for held in args.held_out or HELD_OUT[args.domain]:
        for seed in args.seeds:
            run_dir = RUNS / f"{args.recipe}-{held}_s{seed}"
            if (run_dir / "result.json").exists():
                continue
            cmd = [sys.executable, "-m", "export", "train", "--domain", args.domain, "--split", held,
                   "--seed", str(seed), "--threads", "1", "--no-progress", "--run-dir", str(run_dir), *args.flags]
            jobs.append((run_dir, cmd))

    def one(job):
        run_dir, cmd = job
        try:  # claimed by whoever makes the folder, so several sweeps can share one queue
            run_dir.mkdir(parents=True)
        except FileExistsError:
            return 0
        t0 = time.time()
        with open(run_dir / "train.log", "w") as log:
            rc = subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        print(f"{run_dir.name}: rc {rc}, {time.time() - t0:.0f} s", flush=True)
        return rc

    with ThreadPoolExecutor(args.jobs) as pool:
        codes = list(pool.map(one, jobs))
    return int(any(codes))


def fold_runs(prefix: str) -> dict:
    """{held-out set: [(seed, run folder)]} of the finished runs of `prefix`; the all-sets run (``all``, the one
    that ships) has no held-out set and is left out."""
    runs = defaultdict(list)
    for run_dir in sorted(RUNS.glob(f"{prefix}*_s*")):
        held, seed = run_dir.name[len(prefix):].rsplit("_s", 1)
        if held != "all" and (run_dir / "result.json").exists():
            runs[held].append((int(seed), run_dir))
    return runs


def table(args) -> int:
    sigmas = args.sigmas or SIGMAS[args.domain]
    runs = fold_runs(args.prefix)
    earlier = json.loads(args.earlier.read_text())["sets"] if args.earlier else {}
    out = {"prefix": args.prefix, "domain": args.domain, "sigmas": list(sigmas), "sets": {}}
    for held in sorted(runs):
        dom, sets, _ = load_data(args.domain, held, args.data_root)
        entry = out["sets"][held] = {"samples": sets["test"].n_samples, "sigma": {}}
        for sigma in sigmas:
            w = noisy_windows(sets["test"], sigma, seed=0)
            best, baselines = score_baselines(w, dom)
            # rows of runs scored before whose folders are gone (the noise and the baselines are seeded, so
            # their figures stand as they were)
            before = earlier.get(held, {}).get("sigma", {}).get(str(sigma), {})
            if before and abs(before["baselines"][best]["ade"] - baselines[best]["ade"]) > 1e-9:
                raise SystemExit(f"{args.earlier}: {held} at sigma {sigma:g} was scored on other windows "
                                 f"({best} {before['baselines'][best]['ade']:.6f}, now {baselines[best]['ade']:.6f})")
            kept = [r for r in before.get("runs", []) if r["seed"] not in {seed for seed, _ in runs[held]}]
            rows = sorted(kept, key=lambda r: r["seed"])
            for seed, run_dir in sorted(runs[held]):
                onnx = json.loads((run_dir / "result.json").read_text())["out"]
                res = evaluate(Predictor(ROOT / onnx if not Path(onnx).is_absolute() else onnx).predict, w, dom)
                val = json.loads((run_dir / "result.json").read_text())["val"]
                rows.append({"seed": seed, "ade": res["ade"], "fde": res["fde"], "val_ade": val["ade"]})
                print(f"{run_dir.name} sigma {sigma:g}: {res['ade']:.4f} / {res['fde']:.4f} "
                      f"(best {best} {baselines[best]['ade']:.4f} / {baselines[best]['fde']:.4f})", flush=True)
            entry["sigma"][str(sigma)] = {"runs": rows, "best": best,
                                          "baselines": {k: {"ade": v["ade"], "fde": v["fde"]}
                                                        for k, v in baselines.items()}}
    text = markdown(out)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


def markdown(out: dict) -> str:
    """Per held-out set and sigma: mean over seeds (+- spread of ADE), the best baseline, the change against it
    (ADE / FDE) and the worst seed's ADE change; last row per sigma: the mean change over sets."""
    lines = ["| held-out | sigma | model ADE / FDE (seeds) | best baseline ADE / FDE | vs best (ADE / FDE) "
             "| worst seed |",
             "|---|---|---|---|---|---|"]
    means = defaultdict(list)
    for held, entry in out["sets"].items():
        for sigma, cell in entry["sigma"].items():
            a = [r["ade"] for r in cell["runs"]]
            f = [r["fde"] for r in cell["runs"]]
            b = cell["baselines"][cell["best"]]
            ra, rf = statistics.mean(a) / b["ade"] - 1, statistics.mean(f) / b["fde"] - 1
            worst = max(a) / b["ade"] - 1
            means[sigma].append((ra, rf))
            spread = f" +- {statistics.pstdev(a):.3f}" if len(a) > 1 else ""
            lines.append(f"| {held} | {sigma} | {statistics.mean(a):.3f}{spread} / {statistics.mean(f):.3f} "
                         f"({len(a)}) | {cell['best']} {b['ade']:.3f} / {b['fde']:.3f} | "
                         f"{ra * 100:+.1f}% / {rf * 100:+.1f}% | {worst * 100:+.1f}% |")
    for sigma, rel in means.items():
        lines.append(f"| **mean** | {sigma} | | | {statistics.mean(r[0] for r in rel) * 100:+.1f}% / "
                     f"{statistics.mean(r[1] for r in rel) * 100:+.1f}% | |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(required=True)
    p = sub.add_parser("train")
    p.add_argument("recipe")
    p.add_argument("--domain", required=True, choices=sorted(HELD_OUT))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--held-out", nargs="+")
    p.add_argument("--jobs", type=int, default=2)
    p.set_defaults(func=train)
    p = sub.add_parser("table")
    p.add_argument("--prefix", required=True)
    p.add_argument("--domain", required=True, choices=sorted(HELD_OUT))
    p.add_argument("--sigmas", type=float, nargs="+")
    p.add_argument("--data-root", type=Path, default=Path("../shared/data"))
    p.add_argument("--json", type=Path)
    p.add_argument("--earlier", type=Path, metavar="JSON",
                   help="a table's JSON whose per-seed rows stand in for runs whose folders are gone")
    p.set_defaults(func=table)
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:cut])
    args.flags = argv[cut + 1:]  # options of python -m export train
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
