"""`Predictor`: one onnxruntime session, strict input checks, one `run` per frame for all subjects."""
from typing import Any, Dict, Hashable, List, Mapping, Optional, Sequence, Union

import numpy as np
import onnxruntime as ort

from . import registry
from .card import INPUT_NAME, NEIGHBOURS_NAME, OFFSETS_NAME, OUTPUT_NAME, ModelSpec
from .domains import DOMAINS
from .errors import InputError, ModelError, PishguError
from .neighbours import neighbour_lists, neighbour_offsets
from .tracks import TrackStream, _show

# Fastest plausible subject speed per (subjects, units), in units per second: a faster median speed
# across a frame means the caller used the wrong units (centimetres into a metres model, say); the
# stream restarts a single track whose detections imply more (an id switch, a glitch).
MAX_SPEED = {("pedestrians", "m"): 15.0, ("vehicles", "m"): 100.0}
# onnxruntime's own log: errors only (warnings of a foreign model would land in the host's output).
LOG_SEVERITY = 3


def _providers(providers: Any) -> List[Any]:
    """The execution providers to ask for: CPU by default; ModelError for any this onnxruntime lacks
    (onnxruntime itself would warn and silently run on CPU)."""
    if not providers:
        return ["CPUExecutionProvider"]
    if isinstance(providers, str):
        providers = [providers]
    available = ort.get_available_providers()
    out = []
    for entry in providers:
        name = entry[0] if isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[1], dict) else entry
        if not isinstance(name, str) or name not in available:
            raise ModelError(f"unknown onnxruntime execution provider {_show(name)}; this onnxruntime has "
                             f"{available} (a name, or a (name, options dict) pair)")
        out.append(entry)
    return out


class _CheckedSession:
    """An onnxruntime session whose `run` failures are ModelErrors naming the model file (a crafted
    graph can ask for terabytes or fail in its own ways); everything else is the session's."""

    def __init__(self, session: ort.InferenceSession, where: str) -> None:
        self._session, self._where = session, where

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)

    def run(self, output_names: Any, feed: Mapping[str, np.ndarray]) -> Any:
        try:
            return self._session.run(output_names, feed)
        except PishguError:
            raise
        except Exception as e:  # onnxruntime's Fail, RuntimeException, ...; MemoryError
            n = len(next(iter(feed.values()))) if feed else 0
            raise ModelError(f"{self._where} failed on a frame of {n} subjects ({type(e).__name__}: "
                             f"{str(e)[:300]})") from None


def session_options(threads: int) -> ort.SessionOptions:
    """The onnxruntime options every `Predictor` session gets: `threads` intra-op threads, sequential
    execution, all graph optimisations (public so that benchmarks can run other graphs alike)."""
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
    names = [INPUT_NAME, NEIGHBOURS_NAME] if spec.neighbour_radius > 0 else [INPUT_NAME]
    if spec.neighbour_radius > 0 and len(inputs) == 3:
        names.append(OFFSETS_NAME)  # models whose neighbour term sees where neighbours are
    if [i.name for i in inputs] != names or OUTPUT_NAME not in [o.name for o in outputs]:
        raise ModelError(f"{where}: expected inputs {names} and an output {OUTPUT_NAME!r}, found inputs "
                         f"{[i.name for i in inputs]} and outputs {[o.name for o in outputs]}")
    if spec.neighbour_radius > 0:
        lists = inputs[1]
        if lists.type != "tensor(int64)" or list(lists.shape)[1:] != [spec.max_neighbours]:
            raise ModelError(f"{where}: {NEIGHBOURS_NAME!r} is {lists.type} {list(lists.shape)}; expected "
                             f"tensor(int64) [n, {spec.max_neighbours}] (max_neighbours in the card)")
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
    exceeds it (units per second; None = the model's domain default, ``float("inf")`` = off); the
    stream restarts single tracks faster than it. ``providers``: onnxruntime execution providers
    (default CPU; ModelError for one this onnxruntime does not have). Every onnxruntime failure, at
    load or run, is a ModelError naming the file.

    ``predict`` is thread-safe: it keeps no state between calls (onnxruntime sessions may be run
    from several threads at once).
    """

    def __init__(self, model: Union[str, Any] = "vehicle", threads: int = 1, max_speed: Optional[float] = None,
                 providers: Optional[Sequence[str]] = None):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ModelError(f"threads must be a positive integer, got {threads!r}")
        path = registry.resolve(model)
        self.path, self.threads = path, threads
        where = f"model file {str(path)!r}"
        chosen = _providers(providers)
        data = registry.read_model(path)  # kind and size checked before anything is read
        options = session_options(threads)
        options.log_severity_level = LOG_SEVERITY
        try:
            # enable_fallback=0: on failure onnxruntime would print an "EP Error" banner to stdout and retry
            session = ort.InferenceSession(data, options, providers=chosen, enable_fallback=0)
            meta = session.get_modelmeta().custom_metadata_map
        except Exception as e:  # onnxruntime raises its own exception types for corrupt files; MemoryError
            raise ModelError(f"{where} is not a loadable ONNX model ({type(e).__name__}: {str(e)[:300]})") from None
        finally:
            del data
        self._raw_session = session
        self._session = _CheckedSession(session, where)
        self.spec = ModelSpec.from_metadata(meta, where)
        _check_signature(self._session, self.spec, where)
        self._wants_offsets = OFFSETS_NAME in [i.name for i in self._session.get_inputs()]
        domain = DOMAINS.get(self.spec.domain)
        kind = domain.subjects if domain is not None else "unknown"
        self.max_speed = MAX_SPEED.get((kind, self.spec.units), float("inf")) if max_speed is None else max_speed
        if not self.max_speed > 0:
            raise ModelError(f"max_speed must be > 0 ({self.spec.units}/s), got {max_speed!r}")
        # The check compares squared travel over the window with this bound.
        self._max_travel_sq = (self.max_speed * (self.spec.t_in - 1) / self.spec.fps) ** 2

    @property
    def session(self) -> ort.InferenceSession:
        """The model's onnxruntime session, without `predict`'s checks (for timing the raw call)."""
        return self._raw_session

    @property
    def provider(self) -> str:
        return self._session.get_providers()[0]

    def __repr__(self) -> str:
        return f"Predictor({self.spec.name!r}, threads={self.threads})"

    def _validate(self, positions: Any, what: str = "positions", single: bool = False) -> np.ndarray:
        """Checked (n, t_in, 2) copy of `positions` ((t_in, 2) when `single`): float64 if given so, else float32."""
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
        # float64 stays float64 (a large origin keeps its precision until _feed subtracts it); the rest is float32.
        dtype = np.float64 if array.dtype == np.float64 else np.float32
        with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf, caught below
            out = np.ascontiguousarray(array, dtype=dtype)  # the caller's array is never changed
            finite = np.isfinite(out.astype(np.float32, copy=False))
        if not finite.all():  # one pass; the details only on failure
            bad = np.flatnonzero(~finite.all(axis=(1, 2)))
            raise InputError(f"{what} holds NaN/inf (or values beyond float32)"
                             + ("" if single else f" for subject(s) at index {bad[:10].tolist()}"
                                + ("..." if len(bad) > 10 else "")))
        return out

    def _check_speed(self, frame: np.ndarray, ids: Optional[Sequence[Hashable]] = None) -> None:
        """InputError when the frame's median speed (a true median: the mean of the middle two for even n)
        exceeds max_speed, naming the subjects (by ``ids``, else by index) that move implausibly fast."""
        n = frame.shape[0]
        if not n or self._max_travel_sq == np.inf:
            return
        travel = frame[:, -1] - frame[:, 0]
        travel_sq = travel[:, 0] * travel[:, 0] + travel[:, 1] * travel[:, 1]
        if float(travel_sq.max()) <= self._max_travel_sq:  # nobody too fast (the usual case): no median needed
            return
        per_second = self.spec.fps / (self.spec.t_in - 1)
        speed = np.sqrt(travel_sq.astype(np.float64)) * per_second
        median = float(np.median(speed))
        if median > self.max_speed:
            fast = np.flatnonzero(travel_sq > self._max_travel_sq)
            names = ", ".join(f"{_show(ids[i]) if ids is not None else i} ({speed[i]:.3g})" for i in fast[:10])
            raise InputError(f"median speed {median:.3g} {self.spec.units}/s exceeds {self.max_speed:g}: model "
                             f"{self.spec.name!r} expects {self.spec.units} at {self.spec.fps:g} Hz (wrong units or "
                             f"frame rate?); {len(fast)} of {n} subjects move implausibly fast, "
                             f"{'' if ids is not None else 'at index '}{names}{', ...' if len(fast) > 10 else ''}; "
                             "Predictor(max_speed=float('inf')) or --max-speed inf on the command line skips this "
                             "check")

    def _origin(self, positions: np.ndarray) -> Optional[np.ndarray]:
        """What a frame is shifted by (float64, added back to the output); None where the model needs the input as is.

        Models with a radius see only relative coordinates: each track is shifted by its own last position.
        Other translation-invariant models: the whole frame by one origin. Either way the shift happens in
        float64 before the float32 cast, so large coordinates (UTM, say) keep their precision.
        """
        if not len(positions):
            return None
        if self.spec.neighbour_radius > 0:
            return positions[:, -1:].astype(np.float64)  # (n, 1, 2)
        if self.spec.translation_invariant:
            return positions[:, -1].mean(0, dtype=np.float64)
        return None

    def _feed(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None):
        """The session's inputs for validated positions, and the origin to add back to its output."""
        spec = self.spec
        origin = self._origin(positions)
        feed = {INPUT_NAME: (positions if origin is None else positions - origin).astype(np.float32, copy=False)}
        if spec.neighbour_radius > 0:  # neighbours from the caller's own precision
            last = positions[:, -1]
            lists = neighbour_lists(last, spec.neighbour_radius, spec.max_neighbours, frame_index)
            feed[NEIGHBOURS_NAME] = lists
            if self._wants_offsets:
                feed[OFFSETS_NAME] = neighbour_offsets(last, lists)
        return feed, origin

    def session_inputs(self, positions: Any) -> Dict[str, np.ndarray]:
        """What `predict` feeds the onnxruntime session for one frame (for timing the raw call; the session's
        output plus each subject's last position, for models with a radius, is `predict`'s result)."""
        return self._feed(self._validate(positions))[0]

    def _infer(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None) -> np.ndarray:
        """One onnxruntime call on validated positions (frames tagged by `frame_index` for models with a radius)."""
        spec = self.spec
        if positions.shape[0] == 0:
            return np.zeros((0, spec.t_out, 2), positions.dtype)
        feed, origin = self._feed(positions, frame_index)
        future = self._session.run([OUTPUT_NAME], feed)[0]
        if not np.isfinite(future).all():
            raise ModelError(f"model file {str(self.path)!r} returned non-finite output for this frame; are the "
                             f"positions in the model's units ({spec.units}) and of a sane magnitude?")
        if origin is None:
            return future.astype(positions.dtype, copy=False)
        return future.astype(positions.dtype) + origin.astype(positions.dtype)

    def _prepare(self, positions: Any, where: str = ""):
        """Validated, speed-checked (n, t_in, 2) array of one frame, and its track ids (None for an array);
        `where` prefixes every message (which frame of several)."""
        if isinstance(positions, Mapping):
            ids = list(positions)
            # labels formatted only for an error message (a key's __repr__ may fail, and costs time)
            arrays = [self._validate(positions[i], _Label(i, where), single=True) for i in ids]
            frame = np.concatenate(arrays) if arrays else np.zeros((0, self.spec.t_in, 2), np.float32)
        else:
            ids, frame = None, self._validate(positions, f"{where}positions")
        try:
            self._check_speed(frame, ids)
        except InputError as e:
            if not where:
                raise
            raise InputError(f"{where}{e}") from None
        return frame, ids

    @staticmethod
    def _by_id(future: np.ndarray, ids: Optional[List[Hashable]]):
        return future if ids is None else {track_id: future[i] for i, track_id in enumerate(ids)}

    def predict(self, positions: Union[np.ndarray, Mapping[Hashable, Any]]):
        """(n, t_in, 2) array -> (n, t_out, 2) array; or {track_id: (t_in, 2)} -> {track_id: (t_out, 2)}.

        All subjects of one call form one frame (one graph): neighbours influence each other.
        """
        frame, ids = self._prepare(positions)
        return self._by_id(self._infer(frame), ids)

    def predict_frames(self, frames: Sequence[Union[np.ndarray, Mapping[Hashable, Any]]]) -> List[Any]:
        """Many independent frames at once: one result per frame, each what `predict(frame)` returns.

        Each frame is validated as `predict` does (an error names the frame). Models with bounded
        neighbourhoods run all frames in one onnxruntime call (the neighbour lists never cross frames).
        """
        if isinstance(frames, (np.ndarray, Mapping)):
            raise InputError("predict_frames takes a sequence of frames (arrays or {track_id: track} mappings); "
                             "for one frame use predict")
        prepared = [self._prepare(frame, f"frame {k}: ") for k, frame in enumerate(frames)]
        if not prepared:
            return []
        arrays = [frame for frame, _ in prepared]
        if self.spec.neighbour_radius > 0:  # neighbour lists never cross frames: one call for all
            futures = self._run_frames(arrays)
        else:  # the whole call is one fully connected graph: one call per frame
            futures = [self._infer(array) for array in arrays]
        return [self._by_id(future, ids) for future, (_, ids) in zip(futures, prepared)]

    def _run_frames(self, prepared: List[np.ndarray]) -> List[np.ndarray]:
        sizes = np.array([len(a) for a in prepared])
        flat = self._infer(np.concatenate(prepared), np.repeat(np.arange(len(prepared)), sizes))
        return [part.astype(array.dtype, copy=False) for part, array in zip(np.split(flat, np.cumsum(sizes)[:-1]),
                                                                              prepared)]

    def stream(self, **options):
        """A streaming front end fed by tracker detections; see `pishgu_edge.tracks.TrackStream`.

        ``max_speed`` defaults to this predictor's (the bound for the model's kind of subject): a track
        whose detections imply more is restarted, the others are predicted as usual."""
        options.setdefault("max_speed", self.max_speed)
        return TrackStream(self.predict, self.spec.t_in, self.spec.t_out, self.spec.fps, **options)


class _Label:
    """``positions[<key>]`` for messages, formatted (with a repr that cannot fail) only when shown."""

    __slots__ = ("key", "prefix")

    def __init__(self, key: Hashable, prefix: str = "") -> None:
        self.key, self.prefix = key, prefix

    def __str__(self) -> str:
        return f"{self.prefix}positions[{_show(self.key)}]"


def load(model: Union[str, Any] = "vehicle", **kwargs) -> Predictor:
    return Predictor(model, **kwargs)


def list_models() -> Dict[str, ModelSpec]:
    """Bundled models and their cards."""
    out = {}
    for name, path in registry.bundled_models().items():
        out[name] = Predictor(path).spec
    return out
