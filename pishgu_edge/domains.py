"""The one place that knows each domain's horizons, frame rate and units."""
import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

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
    # General models, trained on every data set of their kind (leave-one-data-set-out validated).
    "pedestrian": Domain("pedestrian", units="m", view="birds-eye", frame_subjects=(8, 57), **_PED),
    "vehicle": Domain("vehicle", **_VEH),
}
EXTRA_PEDESTRIAN_SETS = ("dut", "wildtrack", "edinburgh", "citr")  # ../shared/data/extra/pedestrian/<set>
EXTRA_VEHICLE_SETS = ("lankershim", "peachtree", "openacc")  # ../shared/data/extra/vehicle/<set>
ETH_UCY_SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")


def get_domain(name: str) -> Domain:
    try:
        return DOMAINS[name]
    except KeyError:
        raise PishguError(f"unknown domain {name!r}; expected one of {sorted(DOMAINS)}") from None


def model_domain(spec: Any, override: Optional[str] = None) -> Domain:
    """The Domain to score or time a model with, from its card (a ``ModelSpec``): the card's
    horizons, rate and units, its domain's RMSE horizons and frame statistics. ``override``
    names a domain that must agree with the model's horizons and rate (PishguError otherwise)."""
    name = spec.domain if isinstance(spec.domain, str) else getattr(spec.domain, "name", str(spec.domain))
    if override is not None:
        dom = get_domain(override)
        if (dom.t_in, dom.t_out) != (int(spec.t_in), int(spec.t_out)) or dom.fps != float(spec.fps):
            raise PishguError(f"domain {override} ({dom.t_in} -> {dom.t_out} at {dom.fps:g} FPS) "
                              f"does not match model {spec.name} ({spec.t_in} -> {spec.t_out} at "
                              f"{float(spec.fps):g} FPS)")
        return dom
    base = DOMAINS.get(name)
    if base is not None:
        return dataclasses.replace(base, t_in=int(spec.t_in), t_out=int(spec.t_out),
                                   fps=float(spec.fps), units=str(spec.units))
    return Domain(name=name, t_in=int(spec.t_in), t_out=int(spec.t_out), fps=float(spec.fps),
                  units=str(spec.units), view="unknown", subjects="unknown", frame_subjects=(0, 0))
