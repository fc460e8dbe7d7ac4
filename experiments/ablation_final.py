"""Re-measure the shipped models (pishgu_edge/models/{split}.onnx, us101.onnx) through the
public Predictor, one call per scene, against constant velocity and the paper; prints markdown."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.datasets import sgan_windows, us101_windows  # noqa: E402
from pishgu_edge.domains import get_domain  # noqa: E402
from pishgu_edge.evaluate import cv_predict_fn, evaluate  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
MODELS = ROOT / "pishgu_edge" / "models"
PAPER = {"eth": (1.100, 2.242), "hotel": (1.175, 2.175), "univ": (0.674, 1.370),
         "zara1": (0.453, 0.917), "zara2": (0.369, 0.733)}


def main() -> int:
    print("| split | model ADE / FDE | CV ADE / FDE | paper ADE / FDE | vs CV (ADE) |")
    print("|---|---|---|---|---|")
    tot = [0.0] * 6
    for s, (pa, pf) in PAPER.items():
        w = sgan_windows(DATA / "eth_ucy" / s / "test")
        m = evaluate(Predictor(MODELS / f"{s}.onnx").predict, w, s)
        c = evaluate(cv_predict_fn(12), w, s)
        for i, v in enumerate((m["ade"], m["fde"], c["ade"], c["fde"], pa, pf)):
            tot[i] += v / 5
        print(f"| {s} | {m['ade']:.3f} / {m['fde']:.3f} | {c['ade']:.3f} / {c['fde']:.3f} | {pa:.3f} / {pf:.3f} "
              f"| {100 * (m['ade'] / c['ade'] - 1):+.1f} % |")
    print(f"| avg | {tot[0]:.3f} / {tot[1]:.3f} | {tot[2]:.3f} / {tot[3]:.3f} | {tot[4]:.3f} / {tot[5]:.3f} "
          f"| {100 * (tot[0] / tot[2] - 1):+.1f} % |")
    dom = get_domain("us101")
    w = us101_windows(DATA / "ngsim_us101_commonroad" / "us101_scenarios.csv", split="test")
    m = evaluate(Predictor(MODELS / "us101.onnx").predict, w, dom)
    c = evaluate(cv_predict_fn(25), w, dom)
    print()
    print("| US-101 test | ADE | FDE | " + " | ".join(f"RMSE {s:g} s" for s in m["rmse_seconds"]) + " |")
    print("|---" * (3 + len(m["rmse"])) + "|")
    for name, r in (("model", m), ("constant velocity", c)):
        print(f"| {name} | {r['ade']:.3f} | {r['fde']:.3f} | " + " | ".join(f"{v:.3f}" for v in r["rmse"]) + " |")
    print(f"| model vs CV | {100 * (m['ade'] / c['ade'] - 1):+.1f} % | {100 * (m['fde'] / c['fde'] - 1):+.1f} % | "
          + " | ".join(f"{100 * (a / b - 1):+.1f} %" for a, b in zip(m["rmse"], c["rmse"])) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
