"""History from every camera detection: the stream's least-squares fit against interpolation, behind a noisy tracker.

    python benchmarks/stream_fit.py [--sets dut wildtrack edinburgh citr] [--files 3] [--camera-fps 30]
                                    [--sigmas 0 0.05 0.1] [--corr 0 0.9] [--spans 0 1 2] [--json out.json]

Recorded pedestrian tracks (2.5 Hz, metres; ../shared/data/extra/pedestrian) are replayed as a camera would see
them: at ``--camera-fps`` the true position (linear between the recorded points) plus Gaussian noise of sigma per
coordinate, white or AR(1)-correlated from one camera frame to the next (``--corr``; a tracker's box jitter is
correlated). Each scene goes through ``Predictor("pedestrian").stream(fit_span=...)`` frame by frame, with
``fit_span`` 0 (interpolation between the two detections around each grid point: the stream before this option),
one and two model steps. At every grid point, each track with a full window and a recorded future is scored
(ADE / FDE, metres) against that future, for the model and for the best constant-velocity baseline on the
same stream windows. Prints a table; the same noise (seeded per scene) for every ``fit_span``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.metrics import baseline_names, baseline_predict  # noqa: E402
from pishgu_edge.readers import read_sgan  # noqa: E402
from pishgu_edge.replay import auto_frame_step  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "extra" / "pedestrian"


def camera_frames(rows, camera_fps: float, model_fps: float, sigma: float, corr: float, seed: int):
    """Per camera frame (time, ids, noisy xy) of one recorded scene, and each track's true positions by grid index."""
    step = auto_frame_step(rows.frame, rows.track, rows.source)
    grid = (rows.frame - rows.frame.min()) // step  # grid index of each row (2.5 Hz)
    truth: dict = {}
    present: dict = {}  # grid index -> tracks recorded there
    for g, tid, xy in zip(grid.tolist(), rows.track.tolist(), rows.xy):
        truth.setdefault(tid, {})[g] = xy
        present.setdefault(g, []).append(tid)
    ratio = int(round(camera_fps / model_fps))
    rng = np.random.default_rng(seed)
    noise = {tid: np.zeros(2) for tid in truth}
    frames = []
    for f in (g * ratio + frac for g in sorted(present) for frac in range(ratio)):  # frames seeing nobody: skipped
        g, frac = divmod(f, ratio)
        ids, xy = [], []
        for tid in present.get(g, ()):
            path = truth[tid]
            if frac == 0 or g + 1 in path:
                pos = path[g] if frac == 0 else path[g] + (path[g + 1] - path[g]) * (frac / ratio)
                noise[tid] = corr * noise[tid] + np.sqrt(1 - corr * corr) * rng.normal(0, sigma, 2)
                ids.append(tid)
                xy.append(pos + noise[tid])
        if ids:
            frames.append((f / camera_fps, ids, np.array(xy).reshape(-1, 2)))
    return frames, truth


def score_scene(predictor, frames, truth, fit_span: float, baselines):
    spec = predictor.spec
    stream = predictor.stream(fit_span=fit_span, origin=0.0)
    model_err, base_err = [], {b: [] for b in baselines}
    for time, ids, xy in frames:
        res = stream.update_arrays(time, ids, xy)
        if not len(res) or abs(res.time - time) > 1e-9:  # score once per grid point, when it is reached
            continue
        k = int(round(time * spec.fps))
        for tid, future in zip(res.ids, res.positions):
            path = truth[tid]
            want = [path.get(k + j) for j in range(1, spec.t_out + 1)]
            if any(w is None for w in want):
                continue
            want = np.array(want)
            window = stream.history(tid)[1][None]
            model_err.append(np.linalg.norm(future - want, axis=1))
            for b in baselines:
                base_err[b].append(np.linalg.norm(baseline_predict(b, window, spec.t_out)[0] - want, axis=1))
    return np.array(model_err), {b: np.array(e) for b, e in base_err.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", nargs="+", default=["dut", "wildtrack", "edinburgh", "citr"])
    ap.add_argument("--files", type=int, default=3, help="files per set (evenly spaced)")
    ap.add_argument("--camera-fps", type=float, default=30.0)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    ap.add_argument("--corr", type=float, nargs="+", default=[0.0, 0.9])
    ap.add_argument("--spans", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="fit_span in model steps")
    ap.add_argument("--model", default="pedestrian")
    ap.add_argument("--json")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"needs the recorded pedestrian sets in {DATA}")
    predictor = Predictor(args.model)
    spec = predictor.spec
    baselines = [b for b in baseline_names(spec.t_in) if b.startswith("cv")]
    spans = [steps / spec.fps for steps in args.spans]
    rows_out = []
    print("| set | sigma | corr | fit_span (steps) | windows | model ADE / FDE | best CV ADE / FDE |")
    print("|---|---|---|---|---|---|---|")
    for name in args.sets:
        files = sorted((DATA / name).glob("*.txt"))
        picks = np.unique(np.linspace(0, len(files) - 1, min(args.files, len(files))).round().astype(int))
        files = [files[i] for i in picks]
        for sigma in args.sigmas:
            for corr in (args.corr if sigma > 0 else [0.0]):
                scenes = [camera_frames(read_sgan(f), args.camera_fps, spec.fps, sigma, corr, seed=i)
                          for i, f in enumerate(files)]
                for span in spans:
                    m, b = [], {x: [] for x in baselines}
                    for frames, truth in scenes:
                        me, be = score_scene(predictor, frames, truth, span, baselines)
                        m.append(me.reshape(-1, spec.t_out))
                        for x in baselines:
                            b[x].append(be[x].reshape(-1, spec.t_out))
                    m = np.concatenate(m)
                    b = {x: np.concatenate(v) for x, v in b.items()}
                    best = min(baselines, key=lambda x: b[x].mean())
                    row = dict(set=name, sigma=sigma, corr=corr, fit_steps=span * spec.fps, windows=len(m),
                               ade=float(m.mean()), fde=float(m[:, -1].mean()), best=best,
                               best_ade=float(b[best].mean()), best_fde=float(b[best][:, -1].mean()))
                    rows_out.append(row)
                    print(f"| {name} | {sigma:g} | {corr:g} | {row['fit_steps']:g} | {len(m)} | {row['ade']:.3f} / "
                          f"{row['fde']:.3f} | {best} {row['best_ade']:.3f} / {row['best_fde']:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows_out, indent=1))


if __name__ == "__main__":
    main()
