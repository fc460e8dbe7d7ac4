"""The model card: everything a caller needs to know about a model, stored as ONNX metadata.

The ONNX file is the contract between training and runtime: input ``positions`` float32
(n, t_in, 2) absolute, oldest first; output ``future`` float32 (n, t_out, 2) absolute. The card
travels inside the file (``metadata_props``), one string per field, prefixed ``pishgu.``.
"""
import json
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any, Dict, Mapping

from .errors import ModelError

INPUT_NAME = "positions"
OUTPUT_NAME = "future"
# Further inputs of models with bounded neighbourhoods (pishgu_edge.neighbours): int64 (n, K) lists,
# -1 padded, and float32 (n, K, 2) offsets of each listed neighbour's last position from the subject's.
NEIGHBOURS_NAME = "neighbours"
OFFSETS_NAME = "neighbour_offsets"
# Optional input of fully connected models: float32 (m, t_in, 2) further subjects of the same frame, which
# every subject's sum over the frame sees but which are not predicted (m may be 0): the runtime predicts a
# frame in row blocks on several threads, each block with the rest of the frame as its context.
CONTEXT_NAME = "context"
PREFIX = "pishgu."


@dataclass(frozen=True)
class ModelSpec:
    name: str
    domain: str
    t_in: int
    t_out: int
    fps: float
    units: str  # "m" or "px"
    coordinates: str  # the frame the model was trained in, in words
    source: str  # provenance: who trained it, on what, how it got here
    licence: str
    parameters: int
    variant: str = "paper"  # "paper" (authors' recipe) or the project's own
    data: str = ""
    split: str = ""
    train_command: str = ""
    # Measured metrics, e.g. {"test": {"ade": .., "fde": .., "samples": ..}}; free-form JSON.
    metrics: Dict[str, Any] = field(default_factory=dict)
    notes: str = ""
    # Locality: each subject sees at most `max_neighbours` others closer than this (model units), fed as
    # the `neighbours` and `neighbour_offsets` inputs; 0 = the whole frame is one fully connected graph
    # (the paper's). Such a model sees only relative coordinates: each track may be shifted by its own
    # last position (the runtime does, in float64), so precision never depends on where the frame is.
    neighbour_radius: float = 0.0
    max_neighbours: int = 0
    # The model's output moves with its input (it sees only relative coordinates), so the runtime may
    # subtract a per-frame origin in float64 before the float32 cast and add it back after.
    translation_invariant: bool = False

    @property
    def horizon_s(self) -> float:
        return self.t_out / self.fps

    def to_metadata(self) -> Dict[str, str]:
        out = {}
        for key, value in asdict(self).items():
            out[PREFIX + key] = json.dumps(value, sort_keys=True) if key == "metrics" else str(value)
        return out

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str], where: str = "model") -> "ModelSpec":
        values = {}
        for f in fields(cls):
            key = PREFIX + f.name
            if key not in meta:
                if f.default is not MISSING or f.default_factory is not MISSING:
                    continue  # optional field
                raise ModelError(f"{where}: metadata lacks {key!r}; not a pishgu-edge model file")
            raw = meta[key]
            try:
                if f.name == "metrics":
                    values[f.name] = json.loads(raw)
                elif f.type in ("int", int):
                    values[f.name] = int(raw)
                elif f.type in ("float", float):
                    values[f.name] = float(raw)
                elif f.type in ("bool", bool):
                    if raw not in ("True", "False"):
                        raise ValueError("expected True or False")
                    values[f.name] = raw == "True"
                else:
                    values[f.name] = raw
            except ValueError as e:
                raise ModelError(f"{where}: metadata {key!r}={raw!r} is malformed ({e})") from None
        spec = cls(**values)
        if spec.t_in < 1 or spec.t_out < 1 or not spec.fps > 0:
            raise ModelError(f"{where}: metadata gives t_in={spec.t_in}, t_out={spec.t_out}, fps={spec.fps}")
        return spec

    def summary(self) -> str:
        return (f"{self.name}: {self.domain}, {self.t_in} -> {self.t_out} steps at {self.fps:g} Hz "
                f"({self.t_in / self.fps:g} s -> {self.horizon_s:g} s), {self.units}, "
                f"{self.parameters:,} parameters, {self.variant}")
