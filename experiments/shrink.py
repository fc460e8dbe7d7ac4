"""Shrinking the learned residual towards constant velocity, chosen by leave-one-data-set-out.

    python experiments/shrink.py runs --prefix ped-local10speed- [--domain pedestrian]

For every run folder `runs/<prefix><held-out>_s<seed>/` (best.pt of a `--split <held-out>` run), predicts the
held-out set with the residual over constant velocity scaled by alpha (0 = CV, 1 = the trained model), and
prints held-out ADE / FDE relative to CV per alpha: mean over seeds per set, and the mean over sets. The alpha
with the best mean is what `python -m export train --residual-scale ALPHA` bakes into an exported model (it
scales the last layer, no inference cost).
"""
import argparse
import dataclasses
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.model import Pishgu, PishguConfig  # noqa: E402
from export.train import load_data, predict_torch  # noqa: E402
from pishgu_edge.evaluate import cv_predict_fn, evaluate, score  # noqa: E402

ALPHAS = (0.0, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path)
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--domain", default="pedestrian", choices=["pedestrian", "vehicle"])
    parser.add_argument("--data-root", type=Path, default=Path("../shared/data"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    pattern = re.compile(re.escape(args.prefix) + r"(?P<set>[a-z0-9]+)_s(?P<seed>\d+)$")
    rel = defaultdict(lambda: defaultdict(list))  # alpha -> set -> [(ade, fde) relative]
    cache = {}
    for run in sorted(args.runs.iterdir()):
        m = pattern.match(run.name)
        if not m or not (run / "result.json").exists() or m["set"] == "all":  # finished runs only
            continue
        held = m["set"]
        if held not in cache:
            dom, sets, _ = load_data(args.domain, held, args.data_root)
            cache[held] = (dom, sets["test"], evaluate(cv_predict_fn(dom.t_out), sets["test"], dom))
        dom, test, cv = cache[held]
        ck = torch.load(run / "best.pt", map_location="cpu", weights_only=True)
        for alpha in ALPHAS:
            config = dataclasses.replace(PishguConfig(**ck["config"]), residual_scale=alpha)
            model = Pishgu(config)
            model.load_state_dict(ck["model"])
            res = score(predict_torch(model, test), test, dom)
            rel[alpha][held].append((res["ade"] / cv["ade"] - 1, res["fde"] / cv["fde"] - 1))
    sets = sorted({s for a in rel.values() for s in a})
    print("| alpha | " + " | ".join(f"{s} ADE / FDE vs CV" for s in sets) + " | mean ADE / FDE | worst ADE |")
    print("|---" * (len(sets) + 3) + "|")
    for alpha in ALPHAS:
        cells = [np.mean(rel[alpha][s], axis=0) for s in sets]
        mean = np.mean(cells, axis=0)
        print(f"| {alpha:g} | " + " | ".join(f"{a * 100:+.1f}% / {f * 100:+.1f}%" for a, f in cells)
              + f" | {mean[0] * 100:+.1f}% / {mean[1] * 100:+.1f}% | {max(c[0] for c in cells) * 100:+.1f}% |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
