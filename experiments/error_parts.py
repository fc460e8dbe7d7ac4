"""Where a vehicle model's held-out error lies: along the lane or across it, by speed, against the baselines.

Each window's frame is its 4-step velocity (the model's own heading frame): "along" is the error along it, "across"
the error to its left. Per model file (an ONNX file or a bundled name) on one held-out source's windows (clean
inputs, one `Predictor.predict` call per scene), at the last future step: mean |along| and |across| error, the mean
signed across drift of the prediction, the mean signed along error ("lag": below 0 the prediction falls behind the
car, as a baseline does when traffic speeds up), and by speed bin (the 4-step speed) |across| error, |along| error
and lag, beside the same figures of each baseline. `all` scores the US-101 test scenarios (what a model trained on
all sources is tested on).

    python experiments/error_parts.py us101 runs/robust/vAZ-us101_s0/vehicle-us101.onnx [--baselines cv1,ca4]

`--base RUN/best.pt` adds, for a checkpoint with a residual, the prediction of its kinematic base alone (the
weighted mix of baselines, without the residual; `Pishgu.forward(with_base=True)`), beside the full one.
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
            "across": np.abs((error * left).sum(1)), "drift": (moved * left).sum(1), "lag": (error * u).sum(1),
            "speed": np.linalg.norm(v4, axis=1) * fps}


def full_and_base(checkpoint: str, windows):
    """A checkpoint's predictions on the windows (per scene) with and without its residual."""
    import torch

    from export.model import Pishgu, PishguConfig

    saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
    model = Pishgu(PishguConfig(**saved["config"])).eval()
    model.load_state_dict(saved["model"])
    full, base = np.empty(windows.fut.shape), np.empty(windows.fut.shape)
    with torch.no_grad():
        for scene in windows.scenes():
            f, b = model(torch.from_numpy(scene.obs.astype(np.float32)), with_base=True)
            full[windows.scene_slice(scene.index)], base[windows.scene_slice(scene.index)] = f.numpy(), b.numpy()
    return full, base


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("held_out", choices=["us101", "lankershim", "peachtree", "openacc", "all"],
                        help="the source held out (its windows are scored), or all: the US-101 test scenarios")
    parser.add_argument("models", nargs="+", help="ONNX files or bundled model names")
    parser.add_argument("--baselines", default="cv1,cv4,ca4,ca7")
    parser.add_argument("--average", action="store_true", help="add a row for the mean of the models' predictions")
    parser.add_argument("--base", action="append", default=[], metavar="CHECKPOINT",
                        help="a training checkpoint (best.pt): rows for its prediction and its kinematic base alone")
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
    for checkpoint in args.base:
        rows[f"{checkpoint} (full)"], rows[f"{checkpoint} (base)"] = full_and_base(checkpoint, w)
    for name in args.baselines.split(","):
        rows[name] = baseline_predict(name, obs, dom.t_out)
    print(f"{args.held_out}: {len(obs)} windows, errors at the last step ({dom.t_out / dom.fps:g} s), metres")
    print(f"{'':40s} {'ADE':>6s} {'|along|':>8s} {'|across|':>8s} {'drift':>7s} {'lag':>7s}  "
          "|across| / |along| / lag by speed (m/s)")
    print(f"{'':40s} {'':39s}  " + "  ".join(f"{lo}-{hi}" for lo, hi in SPEED_BINS))
    for name, pred in rows.items():
        f = parts(np.asarray(pred, np.float64), obs, fut, dom.fps)
        by_speed = []
        for lo, hi in SPEED_BINS:
            m = (f["speed"] >= lo) & (f["speed"] < hi)
            by_speed.append(f"{f['across'][m].mean():.3f}/{f['along'][m].mean():.3f}/{f['lag'][m].mean():+.2f} "
                            f"(n {m.sum()})" if m.any() else "-")
        path, _, part = name.partition(" (")
        label = Path(path).parent.name + (f" ({part}" if part else "") if Path(path).is_file() else name
        print(f"{label[:40]:40s} {f['ade'].mean():6.3f} {f['along'].mean():8.3f} {f['across'].mean():8.3f} "
              f"{f['drift'].mean():+7.3f} {f['lag'].mean():+7.3f}  " + "  ".join(by_speed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
