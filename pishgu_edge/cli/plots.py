"""The commands' plots, and the one way they get matplotlib (an optional dependency:
``pip install 'pishgu-edge[plot]'``)."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Sequence, Tuple, Union

import numpy as np

from ..errors import PishguError
from ..readers import TrackRows
from ..replay import Emission, TimeMap


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend; PishguError when matplotlib is not
    installed. Call it before long work, so that ``--plot`` fails early."""
    try:
        import matplotlib  # optional: only --plot needs it
    except ImportError:
        raise PishguError("--plot needs matplotlib, an optional dependency: pip install matplotlib") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_predictions(rows: TrackRows, time_map: TimeMap, emissions: Sequence[Emission], out: Union[str, Path],
                     scale: float = 1.0, units: str = "", image_coords: bool = False, title: str = "") -> Path:
    """Draw every track of ``rows`` (solid, one colour per track, a dot at its end) and every
    prediction of ``emissions`` (dashed, from the track's position at the prediction instant) to
    ``out`` (PNG). ``image_coords`` flips the y axis (pixels, y down)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 6.0))
    cmap = plt.get_cmap("tab10")
    t_all = time_map.seconds(rows.frame)
    tracks = np.unique(rows.track)
    colour = {int(tid): cmap(i % 10) for i, tid in enumerate(tracks)}
    paths: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
    for tid in tracks.tolist():
        m = rows.track == tid
        o = np.argsort(t_all[m], kind="stable")
        t, xy = t_all[m][o], rows.xy[m][o]
        paths[tid] = (t, xy)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colour[tid], lw=1.6, alpha=0.9)
        if len(xy) >= 2 and np.any(xy[-1] != xy[-2]):  # an arrow head shows the direction
            ax.annotate("", xy=tuple(xy[-1]), xytext=tuple(xy[-2]),
                        arrowprops=dict(arrowstyle="-|>", color=colour[tid], lw=1.2, mutation_scale=12))
    for em in emissions:
        r = em.result
        pos = r.positions.astype(np.float64) / scale
        for i, tid in enumerate(r.ids):
            c = colour.get(tid, "k")
            path = paths.get(tid)
            if path is not None and path[0][0] <= r.time <= path[0][-1]:
                x0 = [np.interp(r.time, path[0], path[1][:, 0]), np.interp(r.time, path[0], path[1][:, 1])]
                line = np.vstack([x0, pos[i]])
                ax.plot(x0[0], x0[1], "o", color=c, ms=3.5, mfc="white", mew=1.0)
            else:
                line = pos[i]
            ax.plot(line[:, 0], line[:, 1], "--", color=c, lw=1.1, alpha=0.8)
    ax.plot([], [], "-", color="0.3", label="track (input)")
    if emissions:
        ax.plot([], [], "--", color="0.3", lw=1.1, label="predicted")
        ax.plot([], [], "o", color="0.3", ms=3.5, mfc="white", mew=1.0, label="prediction made")
    ax.set_aspect("equal", adjustable="datalim")
    if image_coords:
        ax.invert_yaxis()
    if units:
        ax.set_xlabel(f"x [{units}]")
        ax.set_ylabel(f"y [{units}]")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    try:
        fig.savefig(out, dpi=100)
    except OSError as e:
        raise PishguError(f"{out}: cannot write plot: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return out
