"""`Predictor`: one onnxruntime session, strict input checks, one `run` per frame for all subjects."""
from typing import Any, Callable, Dict, Hashable, List, Mapping, Optional, Sequence, Union

import numpy as np
import onnxruntime as ort

from . import registry
from .card import CONTEXT_NAME, INPUT_NAME, NEIGHBOURS_NAME, OFFSETS_NAME, OUTPUT_NAME, ModelSpec
from .checks import MAX_SUBJECTS, FrameChecks
from .errors import ModelError, PishguError, show
from .neighbours import neighbour_lists, neighbour_offsets
from .parallel import Threads
from .tracks import TrackStream

# A model with a radius runs frames larger than this in blocks of as many subjects (plus their neighbours), so
# that peak memory does not grow with the frame (40,000 co-located subjects: 303 -> ~200 MB); smaller frames,
# every frame of the measured tables, run in one call.
BLOCK_ROWS = 8192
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
            raise ModelError(f"unknown onnxruntime execution provider {show(name)}; this onnxruntime has "
                             f"{available} (a name, or a (name, options dict) pair)")
        out.append(entry)
    return out


class _CheckedSession:
    """An onnxruntime session whose `run` failures are ModelErrors naming the model file (a crafted
    graph can ask for terabytes or fail in its own ways); everything else is the session's."""

    def __init__(self, session: ort.InferenceSession, where: str) -> None:
        self._session, self._where = session, where
        # onnxruntime's Python `run` re-checks the feed's names and the graph-capture options on every call, a
        # few us (as much as our whole input screen at one subject). Our feeds are built from the signature
        # checked at load, so a CPU session calls the binding underneath directly; where that is missing, or
        # another provider could fall back to CPU inside `run`, the public call.
        binding = getattr(session, "_sess", None)
        cpu_only = session.get_providers() == ["CPUExecutionProvider"]
        self._binding_run = binding.run if binding is not None and cpu_only else None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)

    def run(self, output_names: Any, feed: Mapping[str, np.ndarray]) -> Any:
        try:
            if self._binding_run is not None:
                return self._binding_run(output_names, feed, None)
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
    if spec.neighbour_radius <= 0 and len(inputs) == 2:
        names.append(CONTEXT_NAME)  # fully connected models that take context subjects
    if [i.name for i in inputs] != names or OUTPUT_NAME not in [o.name for o in outputs]:
        raise ModelError(f"{where}: expected inputs {names} and an output {OUTPUT_NAME!r}, found inputs "
                         f"{[i.name for i in inputs]} and outputs {[o.name for o in outputs]}")
    if spec.neighbour_radius > 0:
        lists = inputs[1]
        if lists.type != "tensor(int64)" or list(lists.shape)[1:] != [spec.max_neighbours]:
            raise ModelError(f"{where}: {NEIGHBOURS_NAME!r} is {lists.type} {list(lists.shape)}; expected "
                             f"tensor(int64) [n, {spec.max_neighbours}] (max_neighbours in the card)")
    tracks = [(inputs[0], spec.t_in), (next(o for o in outputs if o.name == OUTPUT_NAME), spec.t_out)]
    if CONTEXT_NAME in names:
        tracks.append((inputs[1], spec.t_in))
    for arg, t in tracks:
        shape = list(arg.shape)
        if arg.type != "tensor(float)" or len(shape) != 3 or shape[1:] != [t, 2]:
            raise ModelError(f"{where}: {arg.name!r} is {arg.type} {shape}; expected tensor(float) [n, {t}, 2]")


def _open(data: bytes, threads: int, providers: List[Any], where: str) -> ort.InferenceSession:
    """A session on the model bytes with `threads` intra-op threads; ModelError when it cannot be made or read."""
    options = session_options(threads)
    options.log_severity_level = LOG_SEVERITY
    try:
        # enable_fallback=0: on failure onnxruntime would print an "EP Error" banner to stdout and retry
        session = ort.InferenceSession(data, options, providers=providers, enable_fallback=0)
        session.get_modelmeta()
        return session
    except Exception as e:  # onnxruntime raises its own exception types for corrupt files; MemoryError
        raise ModelError(f"{where} is not a loadable ONNX model ({type(e).__name__}: {str(e)[:300]})") from None


class Predictor:
    """Predicts the next ``t_out`` positions of every subject of a frame from its last ``t_in``.

    ``model``: a bundled model name (``pishgu-edge info`` lists them), a domain name (its default
    model) or a path to an ``.onnx`` file following the contract (input ``positions`` float32
    (n, t_in, 2) absolute, oldest first; output ``future`` float32 (n, t_out, 2) absolute).
    ``threads``: cores one call may use (see `pishgu_edge.parallel`). ``max_speed``: reject frames whose
    median speed exceeds it (units per second; None = the model's domain default, ``float("inf")`` = off).
    ``max_subjects``: the most subjects one call takes (``predict``: the frame; ``predict_frames``: all its
    frames together, they run as one), an InputError beyond it (default MAX_SUBJECTS, 200,000).
    ``providers``: onnxruntime execution providers (default CPU). Every onnxruntime failure, at load or
    run, is a ModelError naming the file. ``predict`` is thread-safe: it keeps no state between calls.
    """

    def __init__(self, model: Union[str, Any] = "vehicle", threads: int = 1, max_speed: Optional[float] = None,
                 providers: Optional[Sequence[str]] = None, max_subjects: int = MAX_SUBJECTS):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ModelError(f"threads must be a positive integer, got {threads!r}")
        path = registry.resolve(model)
        self.path, self.threads = path, threads
        where = f"model file {str(path)!r}"
        chosen = _providers(providers)
        data = registry.read_model(path)  # kind and size checked before anything is read
        session = _open(data, 1, chosen, where)
        self.spec = ModelSpec.from_metadata(session.get_modelmeta().custom_metadata_map, where)
        _check_signature(session, self.spec, where)
        names = [i.name for i in session.get_inputs()]
        self._wants_offsets, self._takes_context = OFFSETS_NAME in names, CONTEXT_NAME in names
        # Graphs that can be split run one single-threaded session per thread; the others get onnxruntime's
        # intra-op threads (which gain little on frames this small).
        splits = threads > 1 and (self._takes_context or self.spec.neighbour_radius > 0)
        if threads > 1 and not splits:
            session = _open(data, threads, chosen, where)
        self._raw_session = session
        self._session = _CheckedSession(session, where)
        more = [_CheckedSession(_open(data, 1, chosen, where), where) for _ in range(threads - 1)] if splits else []
        self._threads = Threads([self._session] + more, self._takes_context) if splits else None
        del data
        self._no_context = np.zeros((0, self.spec.t_in, 2), np.float32)
        self._checks = FrameChecks(self.spec, max_speed, max_subjects)
        self.max_speed, self.max_subjects = self._checks.max_speed, self._checks.max_subjects

    @property
    def session(self) -> ort.InferenceSession:
        """The model's onnxruntime session, without `predict`'s checks (for timing the raw call)."""
        return self._raw_session

    @property
    def provider(self) -> str:
        return self._session.get_providers()[0]

    def __repr__(self) -> str:
        return f"Predictor({self.spec.name!r}, threads={self.threads})"

    def predict(self, positions: Union[np.ndarray, Mapping[Hashable, Any]]):
        """(n, t_in, 2) array -> (n, t_out, 2) array; or {track_id: (t_in, 2)} -> {track_id: (t_out, 2)}.

        All subjects of one call form one frame (one graph): neighbours influence each other.
        """
        frame, ids = self._checks.frame(positions)
        self._checks.count(len(frame))
        return _by_id(self._infer(frame), ids)

    def predict_frames(self, frames: Sequence[Union[np.ndarray, Mapping[Hashable, Any]]],
                       errors: str = "raise") -> List[Any]:
        """Many independent frames at once: one result per frame, each equal to what `predict(frame)` returns to
        float32 rounding (not bit for bit: the frames share one onnxruntime call, whose kernels may group rows
        differently; measured up to ~1e-6 m, and ~4e-6 m for `vehicle`, the deepest graph).

        Each frame is checked as `predict` checks it (an error names the frame). ``errors="return"``: a frame
        that fails gets in its place the PishguError `predict(frame)` raises, the others are still predicted
        together. Models with bounded neighbourhoods run all frames in one onnxruntime call.
        """
        checked = self._checks.frames(frames, errors)
        good = [c for c in checked if not isinstance(c, PishguError)]
        self._checks.count(sum(len(frame) for frame, _ in good))
        try:
            futures = self._infer_all([frame for frame, _ in good]) if good else []
        except ModelError:
            if errors == "raise":
                raise
            futures = [_or_error(self._infer, frame) for frame, _ in good]  # each alone: only the failing one fails
        done = iter(futures)
        return [c if isinstance(c, PishguError) else _by_id(next(done), c[1]) for c in checked]

    def stream(self, **options):
        """A streaming front end fed by tracker detections; see `pishgu_edge.tracks.TrackStream`.

        ``max_speed`` defaults to this predictor's (the bound for the model's kind of subject): a track
        whose detections imply more is restarted, the others are predicted as usual."""
        options.setdefault("max_speed", self.max_speed)

        def predict_windows(windows: np.ndarray) -> np.ndarray:
            # The stream hands float32 (n, t_in, 2) windows of checked, finite detections; only the speed screen
            # is left, and only where the stream's own gate is looser than this predictor's bound.
            if stream.max_speed is None or stream.max_speed > self.max_speed:
                self._checks.speed(windows)
            return self._infer(windows)

        stream = TrackStream(predict_windows, self.spec.t_in, self.spec.t_out, self.spec.fps, **options)
        return stream

    def session_inputs(self, positions: Any) -> Dict[str, np.ndarray]:
        """What `predict` feeds the onnxruntime session for one frame (for timing the raw call; the session's
        output plus each subject's last position, for models with a radius, is `predict`'s result)."""
        return self._feed(self._checks.frame(positions)[0])[0]

    def _feed(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None):
        """The session's inputs for checked positions, and the origin to add back to its output: each track's own
        last position (models with a radius), the frame's mean (other translation-invariant models), subtracted in
        the input's own precision so that large coordinates (UTM, say) keep theirs."""
        spec, origin = self.spec, None
        if spec.neighbour_radius > 0:
            origin = positions[:, -1:]  # (n, 1, 2)
        elif spec.translation_invariant:
            # the mean's own sum and division, without np.mean's Python-level wrapper (a few us a call)
            last_sum = np.add.reduce(positions[:, -1], axis=0, dtype=np.float64)
            origin = (last_sum / len(positions)).astype(positions.dtype)
        shifted = (positions if origin is None else positions - origin).astype(np.float32, copy=False)
        last = positions[:, -1] if spec.neighbour_radius > 0 else None  # lists from the caller's own precision
        feed = graph_feed(shifted, spec.neighbour_radius, spec.max_neighbours, self._wants_offsets,
                          self._no_context if self._takes_context else None, frame_index, last)
        return feed, origin

    def _infer(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None,
               session: Optional[_CheckedSession] = None) -> np.ndarray:
        """One call on checked positions (frames tagged by `frame_index` for models with a radius), split across
        the threads where they allow it; on `session`, whole, where given."""
        if positions.shape[0] == 0:
            return np.zeros((0, self.spec.t_out, 2), positions.dtype)
        feed, origin = self._feed(positions, frame_index)
        future = self._threads.run(feed, frame_index) if session is None and self._threads is not None else None
        if future is None and NEIGHBOURS_NAME in feed and len(positions) > BLOCK_ROWS:
            future = _run_in_row_blocks(session or self._session, feed, BLOCK_ROWS,
                                        _spatial_order(positions[:, -1], self.spec.neighbour_radius, frame_index))
        if future is None:
            future = (session or self._session).run([OUTPUT_NAME], feed)[0]
        if not np.logical_and.reduce(np.isfinite(future), axis=None):  # (not .all(): its Python wrapper costs)
            raise ModelError(f"model file {str(self.path)!r} returned non-finite output for this frame; are the "
                             f"positions in the model's units ({self.spec.units}) and of a sane magnitude?")
        if positions.dtype != future.dtype:
            future = future.astype(positions.dtype)
        if origin is not None:
            future += origin  # the output is ours: shifted back in place
        return future

    def _infer_all(self, arrays: List[np.ndarray]) -> List[np.ndarray]:
        """Checked frames: one call for all where the model has a radius (its neighbour lists never cross
        frames), else one call per frame (dealt round the threads, if any)."""
        if self.spec.neighbour_radius > 0:
            sizes = np.array([len(a) for a in arrays])
            flat = self._infer(np.concatenate(arrays), np.repeat(np.arange(len(arrays)), sizes))
            return [part.astype(a.dtype, copy=False) for part, a in zip(np.split(flat, np.cumsum(sizes)[:-1]), arrays)]
        if self._threads is None or len(arrays) < 2:
            return [self._infer(array) for array in arrays]
        return self._threads.each(lambda array, session: self._infer(array, session=session), arrays)


def graph_feed(positions: np.ndarray, radius: float, max_neighbours: int, wants_offsets: bool,
               context: Optional[np.ndarray] = None, frame_index: Optional[np.ndarray] = None,
               last: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """A graph's inputs for float32 ``positions``: the context subjects where the graph takes them (``context``
    not None), the neighbour lists (and offsets, ``wants_offsets``) of a model with a radius, computed from
    ``last`` (each subject's last position, default ``positions[:, -1]``). The one feed builder of the runtime
    and of the exporter's checks."""
    feed = {INPUT_NAME: positions}
    if context is not None:
        feed[CONTEXT_NAME] = context
    if radius > 0:
        last = positions[:, -1] if last is None else last
        lists = neighbour_lists(last, radius, max_neighbours, frame_index)
        feed[NEIGHBOURS_NAME] = lists
        if wants_offsets:
            feed[OFFSETS_NAME] = neighbour_offsets(last, lists)
    return feed


def _spatial_order(last: np.ndarray, radius: float, frame_index: Optional[np.ndarray]) -> np.ndarray:
    """Subjects ordered frame by frame along a Z-curve of radius-sized cells, so that a run of them is a compact
    patch whose neighbours mostly lie inside it."""
    cells = np.floor((last - last.min(0)) / radius)
    cells = np.clip(cells, 0, 0xFFFF).astype(np.uint64)  # beyond 65,536 cells a side: coarser, still correct

    def spread(v):  # 16 bits -> every other bit of 32
        v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF)
        v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        v = (v | (v << np.uint64(2))) & np.uint64(0x33333333)
        return (v | (v << np.uint64(1))) & np.uint64(0x55555555)

    z = spread(cells[:, 0]) | (spread(cells[:, 1]) << np.uint64(1))
    return np.lexsort((z,) if frame_index is None else (z, frame_index))


def _run_in_row_blocks(session: "_CheckedSession", feed: Dict[str, np.ndarray], rows: int,
                       order: np.ndarray) -> np.ndarray:
    """A model with a radius run on blocks of ``rows`` subjects (consecutive in ``order``, a spatial order), each
    with just the neighbours its lists name: the run's intermediate tensors grow with the block, not the frame, so
    peak memory stays bounded for any frame.

    A subject's prediction reads only its own track and its listed neighbours' tracks (one GIN layer over the
    lists), so each block's rows get what the whole frame gives them, to float32 rounding. The neighbours ride
    along as extra rows without lists of their own; their outputs are dropped."""
    positions, lists = feed[INPUT_NAME], feed[NEIGHBOURS_NAME]
    n = len(positions)
    future = None
    local = np.full(n, -1, np.int64)
    for start in range(0, n, rows):
        block = order[start:start + rows]
        listed = lists[block]
        extra = np.setdiff1d(listed[listed >= 0], block)  # sorted, unique, outside the block
        take = np.concatenate([block, extra])
        local[take] = np.arange(len(take))
        sub = {INPUT_NAME: positions[take],
               NEIGHBOURS_NAME: np.concatenate([np.where(listed >= 0, local[listed], -1),
                                                np.full((len(extra), lists.shape[1]), -1, lists.dtype)])}
        local[take] = -1
        if OFFSETS_NAME in feed:
            sub[OFFSETS_NAME] = np.concatenate([feed[OFFSETS_NAME][block],
                                                np.zeros((len(extra),) + feed[OFFSETS_NAME].shape[1:], np.float32)])
        for name, value in feed.items():  # anything else (a context input) as given
            sub.setdefault(name, value)
        part = session.run([OUTPUT_NAME], sub)[0][:len(block)]
        if future is None:
            future = np.empty((n,) + part.shape[1:], part.dtype)
        future[block] = part
    return future


def _by_id(future: Any, ids: Optional[List[Hashable]]):
    """An array's rows by track id where the frame came by id (an error stays itself)."""
    if ids is None or isinstance(future, PishguError):
        return future
    return {track_id: future[i] for i, track_id in enumerate(ids)}


def _or_error(infer: Callable[[np.ndarray], np.ndarray], frame: np.ndarray) -> Any:
    try:
        return infer(frame)
    except ModelError as e:
        return e


def load(model: Union[str, Any] = "vehicle", **kwargs) -> Predictor:
    return Predictor(model, **kwargs)


def list_models() -> Dict[str, ModelSpec]:
    """Bundled models and their cards."""
    out = {}
    for name, path in registry.bundled_models().items():
        out[name] = Predictor(path).spec
    return out
