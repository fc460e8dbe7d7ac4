"""Where a vehicle model's held-out error lies: along the lane or across it, by speed, against the baselines.

Each window's frame is its 4-step velocity (the model's own heading frame): "along" is the error along it, "across"
the error to its left. Per model file (an ONNX file or a bundled name) on one held-out source's windows (clean
inputs, one `Predictor.predict` call per scene), at the last future step: mean |along| and |across| error, the mean
signed across drift of the prediction, and by speed bin (the 4-step speed) |across| error and |along| error, beside
the same figures of each baseline. `all` scores the US-101 test scenarios (what a model trained on all sources is
tested on).

    python experiments/error_parts.py us101 runs/robust/vAZ-us101_s0/vehicle-us101.onnx [--baselines cv1,ca4]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.train import load_data  # noqa: E402
from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.evaluate import predict_windows  # noqa: E402
from pishgu_edge.metrics import baseline_predict  # noqa: E402

SPEED_BINS = ((0, 2), (2, 6), (6, 10), (10, 15), (15, 60))  # m/s


def parts(pred: np.ndarray, obs: np.ndarray, fut: np.ndarray, fps: float) -> dict:
    """Along / across errors at the last step, in each window's 4-step velocity frame, and the speeds."""
    v4 = (obs[:, -1] - obs[:, -5]) / 4
    u = v4 / np.maximum(np.linalg.norm(v4, axis=1, keepdims=True), 1e-9)
    left = np.stack([-u[:, 1], u[:, 0]], 1)
    error, moved = pred[:, -1] - fut[:, -1], pred[:, -1] - obs[:, -1]
    return {"ade": np.linalg.norm(pred - fut, axis=-1).mean(1), "along": np.abs((error * u).sum(1)),
            "across": np.abs((error * left).sum(1)), "drift": (moved * left).sum(1),
            "speed": np.linalg.norm(v4, axis=1) * fps}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("held_out", choices=["us101", "lankershim", "peachtree", "openacc", "all"],
                        help="the source held out (its windows are scored), or all: the US-101 test scenarios")
    parser.add_argument("models", nargs="+", help="ONNX files or bundled model names")
    parser.add_argument("--baselines", default="cv1,cv4,ca4,ca7")
    parser.add_argument("--average", action="store_true", help="add a row for the mean of the models' predictions")
    parser.add_argument("--data-root", default="../shared/data")
    args = parser.parse_args(argv)
    dom, sets, _ = load_data("vehicle", args.held_out, Path(args.data_root))
    w = sets["test"]
    obs, fut = w.obs.astype(np.float64), w.fut.astype(np.float64)
    rows = {}
    for model in args.models:
        rows[model] = predict_windows(Predictor(model, threads=1).predict, w)
    if args.average:
        rows["average of the models"] = np.mean([rows[m] for m in args.models], axis=0)
    for name in args.baselines.split(","):
        rows[name] = baseline_predict(name, obs, dom.t_out)
    print(f"{args.held_out}: {len(obs)} windows, errors at the last step ({dom.t_out / dom.fps:g} s), metres")
    print(f"{'':40s} {'ADE':>6s} {'|along|':>8s} {'|across|':>8s} {'drift':>7s}  |across| / |along| by speed (m/s)")
    print(f"{'':40s} {'':31s}  " + "  ".join(f"{lo}-{hi}" for lo, hi in SPEED_BINS))
    for name, pred in rows.items():
        f = parts(np.asarray(pred, np.float64), obs, fut, dom.fps)
        by_speed = []
        for lo, hi in SPEED_BINS:
            m = (f["speed"] >= lo) & (f["speed"] < hi)
            by_speed.append(f"{f['across'][m].mean():.3f}/{f['along'][m].mean():.3f} (n {m.sum()})" if m.any() else "-")
        label = Path(name).parent.name if Path(name).is_file() else name  # a run folder's name, or the model's
        print(f"{label[:40]:40s} {f['ade'].mean():6.3f} {f['along'].mean():8.3f} {f['across'].mean():8.3f} "
              f"{f['drift'].mean():+7.3f}  " + "  ".join(by_speed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
