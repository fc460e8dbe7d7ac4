"""Mixing a trained model's output with a simple baseline, chosen by leave-one-data-set-out.

    python experiments/blend.py grid --prefix pA- [--domain pedestrian] [--json benchmarks/results/blend_pA.json]
    python experiments/blend.py export --prefix pA- --to pM- --blend cv7:0.2

``grid``: for every run folder `runs/robust/<prefix><held-out>_s<seed>/` (as `robust_lodo.py` writes them), predicts
its held-out set once per noise level (the same seeded noise as `robust_lodo.py table`), mixes the prediction with
each baseline of `--bases` at each weight of `--weights`, (1 - w) model + w baseline, and prints ADE / FDE relative
to the best baseline at that noise level (mean over seeds). The choice rule is the protocol's (benchmarks/ablation.md,
amendment 9): a mix qualifies when it is below the best baseline in ADE and FDE on every held-out set at every sigma;
among those the lowest mean relative ADE wins.

``export``: the same folders' weights (best.pt) exported with ``--blend`` into `runs/robust/<to><held-out>_s<seed>/`
(card, result.json and best.pt alongside), so that `robust_lodo.py table --prefix <to>` scores the real files and
`python -m export bundle` can ship one of them.
"""
import argparse
import dataclasses
import json
import shutil
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import onnx
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.robust_lodo import RUNS, fold_runs  # noqa: E402
from export.model import Pishgu, PishguConfig  # noqa: E402
from export.train import blend_option, export_model, exported_config, load_data  # noqa: E402
from pishgu_edge.card import ModelSpec  # noqa: E402
from pishgu_edge.evaluate import noisy_windows, predict_windows, score, score_baselines  # noqa: E402
from pishgu_edge.metrics import baseline_predict  # noqa: E402
from pishgu_edge.predictor import Predictor  # noqa: E402

SIGMAS = {"pedestrian": (0.0, 0.05, 0.1), "vehicle": (0.0, 0.03, 0.1)}


def onnx_of(run_dir: Path) -> Path:
    out = Path(json.loads((run_dir / "result.json").read_text())["out"])
    return out if out.is_absolute() else ROOT / out


def grid(args) -> int:
    bases = args.bases.split(",")
    rel = {}  # (base, weight) -> held -> sigma -> (ade, fde) relative to the best baseline, mean over seeds
    for held, runs in sorted(fold_runs(args.prefix).items()):
        dom, sets, _ = load_data(args.domain, held, args.data_root)
        for sigma in SIGMAS[args.domain]:
            windows = noisy_windows(sets["test"], sigma, seed=0)
            best, baselines = score_baselines(windows, dom)
            reference = baselines[best]
            mixes = {b: baseline_predict(b, windows.obs, windows.fut.shape[1]) for b in bases}
            scores = defaultdict(list)
            for _, run_dir in runs:
                model = predict_windows(Predictor(onnx_of(run_dir)).predict, windows)
                for b in bases:
                    for w in args.weights:
                        s = score((1 - w) * model + w * mixes[b], windows, dom)
                        scores[(b, w)].append((s["ade"], s["fde"]))
            for key, values in scores.items():
                ade, fde = np.mean(values, 0)
                rel.setdefault(key, {}).setdefault(held, {})[str(sigma)] = (
                    ade / reference["ade"] - 1, fde / reference["fde"] - 1)
            print(f"{held} sigma {sigma:g}: best baseline {best}", file=sys.stderr, flush=True)
    rows, qualified = [], []
    for (b, w), cells in sorted(rel.items()):
        values = [v for per in cells.values() for v in per.values()]
        mean_ade = float(np.mean([a for a, _ in values]))
        ok = all(a < 0 and f < 0 for a, f in values)
        rows.append({"baseline": b, "weight": w, "mean_ade": mean_ade, "qualifies": ok, "cells": cells})
        if ok:
            qualified.append((mean_ade, b, w))
    print("| mix | " + " | ".join(f"{h} {s}" for h in sorted(rows[0]["cells"]) for s in rows[0]["cells"][h])
          + " | mean ADE | qualifies |")
    for r in rows:
        cells = " | ".join(f"{100 * a:+.1f} / {100 * f:+.1f}" for h in sorted(r["cells"])
                           for a, f in r["cells"][h].values())
        print(f"| {r['baseline']} x {r['weight']:g} | {cells} | {100 * r['mean_ade']:+.1f} % | "
              f"{'yes' if r['qualifies'] else 'no'} |")
    chosen = min(qualified) if qualified else None
    print(f"chosen: {chosen[1]}:{chosen[2]:g} ({100 * chosen[0]:+.1f} % mean ADE)" if chosen else "none qualifies")
    if args.json:
        args.json.write_text(json.dumps({"prefix": args.prefix, "domain": args.domain, "rows": rows,
                                         "chosen": chosen and {"baseline": chosen[1], "weight": chosen[2]}},
                                        indent=1) + "\n")
    return 0


def export_blended(args) -> int:
    blend = blend_option(args.blend)
    data = {}
    for run_dir in sorted(RUNS.glob(f"{args.prefix}*_s*")):
        if not (run_dir / "result.json").exists():
            continue
        source = onnx_of(run_dir)
        target_dir = RUNS / (args.to + run_dir.name[len(args.prefix):])
        target_dir.mkdir(parents=True, exist_ok=True)
        proto = onnx.load(str(source))
        spec = ModelSpec.from_metadata({p.key: p.value for p in proto.metadata_props}, str(source))
        spec = dataclasses.replace(spec, train_command=f"{spec.train_command} --blend {blend[0]}:{blend[1]:g}")
        state = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=True)
        model = Pishgu(exported_config(PishguConfig(**state["config"]), blend=blend))
        model.load_state_dict(state["model"])
        if spec.split not in data:
            dom, sets, _ = load_data(args.domain, spec.split, args.data_root)
            data[spec.split] = dom, {"val": sets["val"]}  # the held-out part is robust_lodo.py table's to score
        dom, sets = data[spec.split]
        kept = {k: v for k, v in spec.metrics.items() if k not in ("val", "cv_val", "test", "cv_test", "measured_with")}
        out = target_dir / source.name
        spec = export_model(model.eval(), spec, out, sets, dom, kept)  # val re-scored through the blended file
        shutil.copy(run_dir / "best.pt", target_dir / "best.pt")
        result = json.loads((run_dir / "result.json").read_text())
        result.update(out=str(out.relative_to(ROOT)), command=spec.train_command, blended_from=run_dir.name,
                      val=spec.metrics["val"], cv_val=spec.metrics["cv_val"])
        (target_dir / "result.json").write_text(json.dumps(result, indent=2) + "\n")
        print(f"{run_dir.name} -> {out.relative_to(ROOT)}: val ADE {spec.metrics['val']['ade']:.4f}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("grid")
    g.add_argument("--prefix", required=True)
    g.add_argument("--domain", default="pedestrian", choices=sorted(SIGMAS))
    g.add_argument("--bases", default="cv4,cv7")
    g.add_argument("--weights", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5])
    g.add_argument("--data-root", type=Path, default=ROOT.parent / "shared" / "data")
    g.add_argument("--json", type=Path)
    e = sub.add_parser("export")
    e.add_argument("--prefix", required=True)
    e.add_argument("--to", required=True)
    e.add_argument("--blend", required=True, metavar="BASELINE:W")
    e.add_argument("--domain", default="pedestrian", choices=sorted(SIGMAS))
    e.add_argument("--data-root", type=Path, default=ROOT.parent / "shared" / "data")
    args = parser.parse_args()
    torch.set_num_threads(1)
    return grid(args) if args.command == "grid" else export_blended(args)


if __name__ == "__main__":
    sys.exit(main())
