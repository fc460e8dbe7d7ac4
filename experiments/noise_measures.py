"""Can a track's noise measure tell a clean window from one behind a 3 cm tracker? Per vehicle source (its windows
as the LODO tables score them; openacc every 10th), for `noise_context`'s two measures (`export.model.
noise_measure_map`: RMS residual about the least-squares line, or RMS third difference / sqrt(20)): the median on
clean windows, the median with 3 cm of noise (seed 0), and the share of clean windows that read noisier than that.

    python experiments/noise_measures.py [--data-root ../shared/data]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.model import NOISE_MEASURES, noise_measure_map  # noqa: E402
from export.train import load_data  # noqa: E402
from pishgu_edge.metrics import add_noise  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", default="../shared/data")
    args = parser.parse_args(argv)
    for held in ("us101", "lankershim", "peachtree", "openacc"):
        obs = load_data("vehicle", held, Path(args.data_root))[1]["test"].obs.astype(np.float64)
        obs = obs[::10] if held == "openacc" else obs
        noisy = add_noise(obs, 0.03, seed=0).astype(np.float64)
        for measure in NOISE_MEASURES:
            m = noise_measure_map(obs.shape[1], measure)
            clean, behind = (np.sqrt(np.mean(np.square(w.reshape(len(w), -1) @ m), 1)) for w in (obs, noisy))
            print(f"{held:10s} {measure}: clean median {np.median(clean) * 100:.2f} cm, with 3 cm of noise "
                  f"{np.median(behind) * 100:.2f} cm; clean windows above that: "
                  f"{np.mean(clean > np.median(behind)) * 100:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
