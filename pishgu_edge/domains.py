"""The one place that knows each domain's horizons, frame rate and units."""
from dataclasses import dataclass
from typing import Dict, Tuple

from .errors import PishguError


@dataclass(frozen=True)
class Domain:
    name: str
    t_in: int
    t_out: int
    fps: float
    units: str  # "m" or "px"
    view: str  # "birds-eye" or "high-angle"
    subjects: str  # what is predicted: "pedestrians" or "vehicles"
    # Subjects per frame for benchmarks (the paper's Tables 1 and 4): mean, max.
    frame_subjects: Tuple[int, int]
    # Seconds at which vehicle metrics report RMSE; empty for pedestrians.
    rmse_seconds: Tuple[float, ...] = ()

    @property
    def horizon_s(self) -> float:
        return self.t_out / self.fps


_PED = dict(t_in=8, t_out=12, fps=2.5, subjects="pedestrians")
_VEH = dict(t_in=15, t_out=25, fps=10.0, units="m", view="birds-eye", subjects="vehicles",
            frame_subjects=(158, 248), rmse_seconds=(0.5, 1.0, 1.5, 2.0, 2.5))

DOMAINS: Dict[str, Domain] = {
    # The authors' NGSIM checkpoint: 10 Hz, in the CS-LSTM coordinate frame it was trained in.
    "ngsim": Domain("ngsim", **_VEH),
    # NGSIM US-101 as converted by CommonRoad (metres, local frame rotated against the road).
    "us101": Domain("us101", **_VEH),
    "virat": Domain("virat", units="px", view="high-angle", frame_subjects=(5, 12), **_PED),
    "eth": Domain("eth", units="m", view="birds-eye", frame_subjects=(3, 8), **_PED),
    "hotel": Domain("hotel", units="m", view="birds-eye", frame_subjects=(3, 8), **_PED),
    "univ": Domain("univ", units="m", view="birds-eye", frame_subjects=(8, 57), **_PED),
    "zara1": Domain("zara1", units="m", view="birds-eye", frame_subjects=(8, 14), **_PED),
    "zara2": Domain("zara2", units="m", view="birds-eye", frame_subjects=(8, 14), **_PED),
}
ETH_UCY_SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")


def get_domain(name: str) -> Domain:
    try:
        return DOMAINS[name]
    except KeyError:
        raise PishguError(f"unknown domain {name!r}; expected one of {sorted(DOMAINS)}") from None
