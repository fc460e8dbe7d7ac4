"""How far across its lane a vehicle model moves cars that drive straight and steady: synthetic platoons.

Per model and speed: `lanes` lanes 3.7 m apart, `cars` per lane 30 m apart (each shifted by N(0, 2) m along, seed 0),
every car at the same constant speed along +x for the 15 observed steps (10 Hz), optionally with noise on the
positions. A model that has learnt nothing arbitrary predicts no lateral move; printed: the mean |lateral move| of
the prediction at the last step (2.5 s) against constant velocity, with the whole scene and for each car alone,
the mean signed move, and each car's move in the first lane.

    python experiments/straight_platoons.py vehicle runs/robust/vBK-us101_s0/vehicle-us101.onnx [--noise 0.03]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402

LANE_WIDTH, GAP, T_IN, FPS = 3.7, 30.0, 15, 10.0


def platoons(speed: float, lanes: int, cars: int, noise: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(T_IN) / FPS
    start = np.arange(cars)[None] * GAP + rng.normal(0, 2, (lanes, cars))
    x = start.reshape(-1, 1) + speed * t
    y = np.repeat(np.arange(lanes) * LANE_WIDTH, cars)[:, None] + 0 * t
    return np.stack([x, y], -1) + rng.normal(0, noise, (lanes * cars, T_IN, 2)) * (noise > 0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", help="ONNX files or bundled model names (vehicle domain)")
    parser.add_argument("--speeds", default="10,20,30", help="m/s")
    parser.add_argument("--lanes", type=int, default=3)
    parser.add_argument("--cars", type=int, default=5, help="per lane")
    parser.add_argument("--noise", type=float, default=0.0, help="sigma per coordinate, metres")
    args = parser.parse_args(argv)
    for model in args.models:
        p = Predictor(model, threads=1)
        label = Path(model).parent.name if Path(model).is_file() else model
        for speed in (float(s) for s in args.speeds.split(",")):
            scene = platoons(speed, args.lanes, args.cars, args.noise)
            lateral = p.predict(scene)[:, -1, 1] - scene[:, -1, 1]  # constant velocity keeps y
            alone = np.array([p.predict(scene[i:i + 1])[0, -1, 1] - scene[i, -1, 1] for i in range(len(scene))])
            first_lane = " ".join(f"{v:+.2f}" for v in lateral[:args.cars])
            print(f"{label[:32]:32s} {speed:4.0f} m/s: |lateral| {np.abs(lateral).mean():.3f} m (alone "
                  f"{np.abs(alone).mean():.3f}), signed {lateral.mean():+.3f}; first lane {first_lane}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
