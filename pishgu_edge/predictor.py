"""`Predictor`: one onnxruntime session, strict input checks, one `run` per frame for all subjects."""
from typing import Any, Dict, Hashable, Mapping, Optional, Sequence, Union

import numpy as np
import onnxruntime as ort

from . import registry
from .card import INPUT_NAME, OUTPUT_NAME, ModelSpec
from .errors import InputError, ModelError

# Fastest plausible subject speed per (subjects, units), in units per second: a faster median speed
# across a frame means the caller used the wrong units (centimetres into a metres model, say).
MAX_SPEED = {("pedestrians", "m"): 15.0, ("vehicles", "m"): 100.0}
_PEDESTRIAN_DOMAINS = ("eth", "hotel", "univ", "zara1", "zara2", "virat")


def _session_options(threads: int) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Not "session.set_denormal_as_zero": it flips the calling thread's FTZ/DAZ flags, changing the
    # embedding application's own float arithmetic. The exporter flushes subnormal weights instead.
    return options


def _check_signature(session: ort.InferenceSession, spec: ModelSpec, where: str) -> None:
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if [i.name for i in inputs] != [INPUT_NAME] or OUTPUT_NAME not in [o.name for o in outputs]:
        raise ModelError(f"{where}: expected one input {INPUT_NAME!r} and an output {OUTPUT_NAME!r}, found inputs "
                         f"{[i.name for i in inputs]} and outputs {[o.name for o in outputs]}")
    for arg, t in ((inputs[0], spec.t_in), (next(o for o in outputs if o.name == OUTPUT_NAME), spec.t_out)):
        shape = list(arg.shape)
        if arg.type != "tensor(float)" or len(shape) != 3 or shape[1:] != [t, 2]:
            raise ModelError(f"{where}: {arg.name!r} is {arg.type} {shape}; expected tensor(float) [n, {t}, 2]")


class Predictor:
    """Predicts the next ``t_out`` positions of every subject of a frame from its last ``t_in``.

    ``model``: a bundled model name (``pishgu-edge info`` lists them), a domain name (its default
    model) or a path to an ``.onnx`` file following the contract (input ``positions`` float32
    (n, t_in, 2) absolute, oldest first; output ``future`` float32 (n, t_out, 2) absolute).
    ``threads``: onnxruntime intra-op threads. ``max_speed``: reject frames whose median speed
    exceeds it (units per second; None = the model's domain default, ``float("inf")`` = off).

    ``predict`` is thread-safe: it keeps no state between calls (onnxruntime sessions may be run
    from several threads at once).
    """

    def __init__(self, model: Union[str, Any] = "ngsim", threads: int = 1, max_speed: Optional[float] = None,
                 providers: Optional[Sequence[str]] = None):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ModelError(f"threads must be a positive integer, got {threads!r}")
        path = registry.resolve(model)
        self.path, self.threads = path, threads
        where = f"model file {str(path)!r}"
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ModelError(f"{where} cannot be read: {e}") from None
        try:
            self._session = ort.InferenceSession(data, _session_options(threads),
                                                 providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as e:  # onnxruntime raises its own exception types for corrupt files
            raise ModelError(f"{where} is not a loadable ONNX model ({type(e).__name__}: {str(e)[:300]})") from None
        self.spec = ModelSpec.from_metadata(self._session.get_modelmeta().custom_metadata_map, where)
        _check_signature(self._session, self.spec, where)
        kind = "pedestrians" if self.spec.domain in _PEDESTRIAN_DOMAINS else "vehicles"
        self.max_speed = MAX_SPEED.get((kind, self.spec.units), float("inf")) if max_speed is None else max_speed
        if not self.max_speed > 0:
            raise ModelError(f"max_speed must be > 0 ({self.spec.units}/s), got {max_speed!r}")
        # The check compares squared travel over the window with this bound.
        self._max_travel_sq = (self.max_speed * (self.spec.t_in - 1) / self.spec.fps) ** 2

    @property
    def provider(self) -> str:
        return self._session.get_providers()[0]

    def __repr__(self) -> str:
        return f"Predictor({self.spec.name!r}, threads={self.threads})"

    def _validate(self, positions: Any, what: str = "positions", single: bool = False) -> np.ndarray:
        """Checked float32 (n, t_in, 2) copy of `positions` ((t_in, 2) when `single`)."""
        t_in = self.spec.t_in
        expected = f"({t_in}, 2)" if single else f"(n, {t_in}, 2)"
        try:
            array = np.asarray(positions)
        except Exception as e:  # ragged nested lists and the like
            raise InputError(f"{what} cannot be read as an array ({e}); expected {expected} numbers") from None
        if array.dtype.kind not in "iuf":
            raise InputError(f"{what} has dtype {array.dtype}; expected real numbers (float32 ideally)")
        if single:
            array = array[None]
        if array.ndim != 3 or array.shape[1:] != (t_in, 2):
            raise InputError(f"{what} has shape {array.shape[1:] if single else array.shape}; expected {expected}: "
                             f"the last {t_in} positions at {self.spec.fps:g} Hz, oldest first")
        with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf, caught below
            out = np.ascontiguousarray(array, dtype=np.float32)  # the caller's array is never changed
        if not np.isfinite(out).all():  # one pass; the details only on failure
            bad = np.flatnonzero(~np.isfinite(out).all(axis=(1, 2)))
            raise InputError(f"{what} holds NaN/inf (or values beyond float32)"
                             + ("" if single else f" for subject(s) at index {bad[:10].tolist()}"
                                + ("..." if len(bad) > 10 else "")))
        return out

    def _check_speed(self, frame: np.ndarray) -> None:
        n = frame.shape[0]
        if not n or self._max_travel_sq == np.inf:
            return
        travel = frame[:, -1] - frame[:, 0]
        travel_sq = travel[:, 0] * travel[:, 0] + travel[:, 1] * travel[:, 1]
        median_sq = float(np.partition(travel_sq, n // 2)[n // 2]) if n > 1 else float(travel_sq[0])
        if median_sq > self._max_travel_sq:  # squared distances: no sqrt on the hot path
            speed = median_sq ** 0.5 * self.spec.fps / (self.spec.t_in - 1)
            raise InputError(f"median speed {speed:.3g} {self.spec.units}/s exceeds {self.max_speed:g}: model "
                             f"{self.spec.name!r} expects {self.spec.units} at {self.spec.fps:g} Hz (wrong units or "
                             "frame rate?); pass max_speed=float('inf') to Predictor to skip this check")

    def _run(self, positions: np.ndarray) -> np.ndarray:
        if positions.shape[0] == 0:
            return np.zeros((0, self.spec.t_out, 2), np.float32)
        future = self._session.run([OUTPUT_NAME], {INPUT_NAME: positions})[0]
        if not np.isfinite(future).all():
            raise InputError("the model's output is not finite for this frame; are the positions in the "
                             f"model's units ({self.spec.units}) and of a sane magnitude?")
        return future

    def predict(self, positions: Union[np.ndarray, Mapping[Hashable, Any]]):
        """(n, t_in, 2) array -> (n, t_out, 2) array; or {track_id: (t_in, 2)} -> {track_id: (t_out, 2)}.

        All subjects of one call form one frame (one graph): neighbours influence each other.
        """
        if isinstance(positions, Mapping):
            ids = list(positions)
            if not ids:
                return {}
            frame = np.concatenate([self._validate(positions[i], f"positions[{i!r}]", single=True) for i in ids])
            self._check_speed(frame)
            future = self._run(frame)
            return {track_id: future[i] for i, track_id in enumerate(ids)}
        frame = self._validate(positions)
        self._check_speed(frame)
        return self._run(frame)

    def stream(self, **options):
        """A streaming front end fed by tracker detections; see `pishgu_edge.tracks.TrackStream`."""
        from .tracks import TrackStream

        return TrackStream(self.predict, self.spec.t_in, self.spec.t_out, self.spec.fps, **options)


def load(model: Union[str, Any] = "ngsim", **kwargs) -> Predictor:
    return Predictor(model, **kwargs)


def list_models() -> Dict[str, ModelSpec]:
    """Bundled models and their cards."""
    out = {}
    for name, path in registry.bundled_models().items():
        out[name] = Predictor(path).spec
    return out
