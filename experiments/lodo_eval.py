"""Leave-one-data-set-out figures of a recipe, measured through exported ONNX files as `pishgu-edge eval` measures.

    python experiments/lodo_eval.py runs --prefix ped-local10speed- --shrink 0.8 \\
        --json benchmarks/results/lodo_pedestrian.json --readme docs/results.md

For every finished run `runs/<prefix><held-out>_s<seed>/`, rebuilds the graph from `best.pt` with the residual scaled
by `--shrink`, exports it, and scores the held-out set with `Predictor` + `pishgu_edge.evaluate` (one call per scene),
beside constant velocity on the same windows. Prints (and with `--readme` writes between the `lodo` markers) a table:
per held-out set the mean and spread over seeds, and the mean over sets.
"""
import argparse
import dataclasses
import json
import re
import statistics
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.model import Pishgu, PishguConfig  # noqa: E402
from export.onnx_export import export  # noqa: E402
from export.train import load_data  # noqa: E402
from pishgu_edge.card import ModelSpec  # noqa: E402
from pishgu_edge.evaluate import cv_predict_fn, evaluate  # noqa: E402
from pishgu_edge.predictor import Predictor  # noqa: E402

BEGIN, END = "<!-- lodo:begin -->", "<!-- lodo:end -->"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path)
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--domain", default="pedestrian", choices=["pedestrian", "vehicle"])
    parser.add_argument("--shrink", type=float, default=1.0)
    parser.add_argument("--data-root", type=Path, default=Path("../shared/data"))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--readme", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    pattern = re.compile(re.escape(args.prefix) + r"(?P<set>[a-z0-9]+)_s(?P<seed>\d+)$")
    rows = defaultdict(list)
    cvs, data = {}, {}
    for run in sorted(args.runs.iterdir()):
        m = pattern.match(run.name)
        if not m or m["set"] == "all" or not (run / "result.json").exists():
            continue
        held = m["set"]
        if held not in data:
            dom, sets, _ = load_data(args.domain, held, args.data_root)
            data[held] = (dom, sets["test"])
            cvs[held] = evaluate(cv_predict_fn(dom.t_out), sets["test"], dom)
        dom, test = data[held]
        state = torch.load(run / "best.pt", map_location="cpu", weights_only=True)
        model = Pishgu(dataclasses.replace(PishguConfig(**state["config"]), residual_scale=args.shrink))
        model.load_state_dict(state["model"])
        spec = ModelSpec(name=run.name, domain=dom.name, t_in=dom.t_in, t_out=dom.t_out, fps=dom.fps,
                         units=dom.units, coordinates="any", source=str(run), licence="Apache-2.0", parameters=0)
        with tempfile.TemporaryDirectory() as tmp:
            export(model.eval(), spec, Path(tmp) / "m.onnx", check_sizes=(1, 17))
            res = evaluate(Predictor(Path(tmp) / "m.onnx").predict, test, dom)
        rows[held].append({"seed": int(m["seed"]), "ade": res["ade"], "fde": res["fde"], "samples": res["samples"]})
        print(f"{run.name}: {res['ade']:.4f} / {res['fde']:.4f} (CV {cvs[held]['ade']:.4f} / {cvs[held]['fde']:.4f})")
    out = {"prefix": args.prefix, "shrink": args.shrink, "sets": {}}
    seeds = ", ".join(sorted({str(r["seed"]) for v in rows.values() for r in v}))
    lines = [f"Held-out ADE / FDE in metres (mean over seeds {seeds}; +- the spread of ADE), measured through "
             f"exported ONNX files by `Predictor` (`python experiments/lodo_eval.py runs --prefix {args.prefix} "
             f"--shrink {args.shrink:g}`):", "",
             "| held-out set | windows | general recipe | constant velocity | vs CV (ADE / FDE) |",
             "|---|---|---|---|---|"]
    rel_a, rel_f = [], []
    for held in sorted(rows):
        a = [r["ade"] for r in rows[held]]
        f = [r["fde"] for r in rows[held]]
        cv = cvs[held]
        ra, rf = statistics.mean(a) / cv["ade"] - 1, statistics.mean(f) / cv["fde"] - 1
        rel_a.append(ra)
        rel_f.append(rf)
        spread = f" +- {statistics.pstdev(a):.3f}" if len(a) > 1 else ""
        lines.append(f"| {held} | {rows[held][0]['samples']:,} | {statistics.mean(a):.3f}{spread} / "
                     f"{statistics.mean(f):.3f} | {cv['ade']:.3f} / {cv['fde']:.3f} | "
                     f"{ra * 100:+.1f}% / {rf * 100:+.1f}% |")
        out["sets"][held] = {"runs": rows[held], "cv": {"ade": cv["ade"], "fde": cv["fde"]}}
    lines.append(f"| mean | | | | {statistics.mean(rel_a) * 100:+.1f}% / {statistics.mean(rel_f) * 100:+.1f}% |")
    text = "\n".join(lines)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    if args.readme:
        args.readme.write_text(_between(args.readme.read_text(), text))
    return 0


def _between(text: str, body: str) -> str:
    i, j = text.index(BEGIN), text.index(END)
    return text[: i + len(BEGIN)] + "\n" + body + "\n" + text[j:]


if __name__ == "__main__":
    raise SystemExit(main())
