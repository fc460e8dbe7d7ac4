"""`Predictor`: one onnxruntime session, strict input checks, one `run` per frame for all subjects."""
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Dict, Hashable, List, Mapping, Optional, Sequence, Union

import numpy as np
import onnxruntime as ort

from . import registry
from .card import CONTEXT_NAME, INPUT_NAME, NEIGHBOURS_NAME, OFFSETS_NAME, OUTPUT_NAME, ModelSpec
from .checks import check_real_positions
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
FLOAT32_MAX = float(np.finfo(np.float32).max)
SMALL_FRAME = 4  # up to this many subjects, _screen checks them in plain Python
# With threads > 1, frames of at least this many subjects are predicted in row blocks, one per thread
# (benchmarks/floor.py: below it one call on one core is as fast).
SPLIT_MIN = 128
# Rows the calling thread's first block leads by: about a pool thread's wake-up latency here (~65 us) at 158
# subjects, the best of 0 to 32 measured.
BLOCK_LEAD = 16
# Default bound on the subjects of one call: above the densest plausible frame (140,000 pedestrians over
# 300 m x 300 m, ~1 GB peak RSS, a few seconds), below what exhausts a small machine (1M: 4.6 GB, 19 s).
MAX_SUBJECTS = 200_000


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
    ``threads``: cores one call may use. Models that take context subjects (the fully connected
    ones) predict frames of at least ``SPLIT_MIN`` subjects in that many row blocks at once, each a
    single-threaded onnxruntime run with the rest of the frame as context (the whole frame's result,
    to float32 rounding), and ``predict_frames`` deals its frames round the threads; models with a
    radius use the threads in ``predict_frames`` only (groups of frames), a single frame runs on one
    core; other models get onnxruntime intra-op threads. ``max_speed``: reject frames whose median speed
    exceeds it (units per second; None = the model's domain default, ``float("inf")`` = off); the
    stream restarts single tracks faster than it. ``max_subjects``: the most subjects one call takes
    (``predict``: the frame; ``predict_frames``: all its frames together, they run as one), an InputError
    beyond it (default MAX_SUBJECTS, 200,000). ``providers``: onnxruntime execution providers
    (default CPU; ModelError for one this onnxruntime does not have). Every onnxruntime failure, at
    load or run, is a ModelError naming the file.

    ``predict`` is thread-safe: it keeps no state between calls (onnxruntime sessions may be run
    from several threads at once).
    """

    def __init__(self, model: Union[str, Any] = "vehicle", threads: int = 1, max_speed: Optional[float] = None,
                 providers: Optional[Sequence[str]] = None, max_subjects: int = MAX_SUBJECTS):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ModelError(f"threads must be a positive integer, got {threads!r}")
        if isinstance(max_subjects, bool) or not isinstance(max_subjects, int) or max_subjects < 1:
            raise ModelError(f"max_subjects must be a positive integer, got {max_subjects!r}")
        self.max_subjects = max_subjects
        path = registry.resolve(model)
        self.path, self.threads = path, threads
        where = f"model file {str(path)!r}"
        chosen = _providers(providers)
        data = registry.read_model(path)  # kind and size checked before anything is read
        # More threads split a frame into row blocks (one single-threaded run each) where the graph allows it;
        # otherwise they are onnxruntime's intra-op threads (which gain little on frames this small).
        session = _open(data, 1, chosen, where)
        self.spec = ModelSpec.from_metadata(session.get_modelmeta().custom_metadata_map, where)
        _check_signature(session, self.spec, where)
        names = [i.name for i in session.get_inputs()]
        self._wants_offsets, self._takes_context = OFFSETS_NAME in names, CONTEXT_NAME in names
        # Fully connected models split a frame into row blocks; models with a radius split only predict_frames,
        # by frames (a frame in blocks would need its neighbours' rows, and its lists are built first, on one core:
        # 0.8x at 158 subjects; their onnxruntime intra-op threads: 0.95-1.05x). Other models: intra-op threads.
        splits = threads > 1 and (self._takes_context or self.spec.neighbour_radius > 0)
        if threads > 1 and not splits:
            session = _open(data, threads, chosen, where)
        self._blocks = threads if splits else 1
        self._pool = ThreadPoolExecutor(threads - 1, "pishgu-block") if splits else None
        # One session per further block: concurrent runs of one session contend for its allocator.
        self._block_sessions = [_CheckedSession(_open(data, 1, chosen, where), where) for _ in range(self._blocks - 1)]
        del data
        self._no_context = np.zeros((0, self.spec.t_in, 2), np.float32)
        self._raw_session = session
        self._session = _CheckedSession(session, where)
        domain = DOMAINS.get(self.spec.domain)
        kind = domain.subjects if domain is not None else "unknown"
        self.max_speed = MAX_SPEED.get((kind, self.spec.units), float("inf")) if max_speed is None else max_speed
        if not self.max_speed > 0:
            raise ModelError(f"max_speed must be > 0 ({self.spec.units}/s), got {max_speed!r}")
        # The check compares squared travel over the window with this bound.
        self._max_travel_sq = (self.max_speed * (self.spec.t_in - 1) / self.spec.fps) ** 2
        # _screen's product: per subject, travel x and y over the window, and their negatives.
        t_in = self.spec.t_in
        travel = np.zeros((2 * t_in, 4))
        travel[2 * (t_in - 1), 0] = travel[2 * t_in - 1, 1] = 1.0
        travel[0, 0] = travel[1, 1] = -1.0
        travel[:, 2:] = -travel[:, :2]
        self._travel = (travel.astype(np.float32), travel)

    @property
    def session(self) -> ort.InferenceSession:
        """The model's onnxruntime session, without `predict`'s checks (for timing the raw call)."""
        return self._raw_session

    @property
    def provider(self) -> str:
        return self._session.get_providers()[0]

    def __repr__(self) -> str:
        return f"Predictor({self.spec.name!r}, threads={self.threads})"

    def _validate(self, positions: Any, what: Any = "positions", single: bool = False) -> np.ndarray:
        """Shape- and dtype-checked (n, t_in, 2) array of `positions` ((t_in, 2) when `single`): float64 if
        given so, else float32. A C-contiguous array of that dtype is used as is (never written to), anything
        else is converted; `_screen` checks the values."""
        t_in = self.spec.t_in
        if type(positions) is np.ndarray:  # the usual case: no conversion, no try
            array = positions
        else:
            expected = f"({t_in}, 2)" if single else f"(n, {t_in}, 2)"
            check_real_positions(positions, what)  # bools inside lists, complex, beyond +-COORD_LIMIT
            try:
                array = np.asarray(positions)
            except Exception as e:  # ragged nested lists and the like
                raise InputError(f"{what} cannot be read as an array ({e}); expected {expected} numbers") from None
        if array.dtype.kind not in "iuf":
            raise InputError(f"{what} has dtype {array.dtype}; expected real numbers (float32 ideally)")
        if single:
            array = array[None]
        if array.ndim != 3 or array.shape[1:] != (t_in, 2):
            expected = f"({t_in}, 2)" if single else f"(n, {t_in}, 2)"
            raise InputError(f"{what} has shape {array.shape[1:] if single else array.shape}; expected {expected}: "
                             f"the last {t_in} positions at {self.spec.fps:g} Hz, oldest first")
        # float64 stays float64 (a large origin keeps its precision until _feed subtracts it); the rest is float32.
        dtype = np.float64 if array.dtype == np.float64 else np.float32
        if array.dtype == dtype and array.flags.c_contiguous:
            return array
        with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf, caught by _screen
            return np.ascontiguousarray(array, dtype=dtype)

    def _screen(self, frame: np.ndarray, ids: Optional[Sequence[Hashable]] = None, what: str = "positions") -> None:
        """InputError for NaN/inf (or values beyond float32) and for an implausible median speed.

        A frame of more than SMALL_FRAME subjects costs two reductions and one small product: the largest
        magnitude in the frame (NaN propagates through it, so it is also the finiteness test), then per
        subject the travel over the window (x, y and their negatives, so that one maximum bounds the
        fastest subject). Only a frame failing either test takes the exact checks (`_check_finite`,
        `_check_speed`).
        """
        n = frame.shape[0]
        if not n:
            return
        flat = frame.reshape(n, -1)
        if n <= SMALL_FRAME and frame.dtype == np.float32:  # a few tracks: plain floats beat numpy's call costs
            fastest = 0.0
            for row in flat.tolist():
                if not math.isfinite(sum(row)):  # a float64 sum of float32 values: only NaN/inf make it non-finite
                    self._check_finite(frame, ids, what)
                dx, dy = row[-2] - row[0], row[-1] - row[1]
                fastest = max(fastest, dx * dx + dy * dy)
            if fastest > self._max_travel_sq:
                self._check_speed(frame, ids)
            return
        largest = float(np.maximum.reduce(np.abs(flat), axis=None))
        if not largest <= FLOAT32_MAX:  # NaN, inf, or beyond float32
            self._check_finite(frame, ids, what)
        if largest > 1e18 or 2.0 * float(np.maximum.reduce(flat @ self._travel[frame.dtype.itemsize == 8],
                                                           axis=None)) ** 2 > self._max_travel_sq:
            self._check_speed(frame, ids)

    def _check_finite(self, frame: np.ndarray, ids: Optional[Sequence[Hashable]], what: str) -> None:
        with np.errstate(over="ignore", invalid="ignore"):
            finite = np.isfinite(frame.astype(np.float32, copy=False)).all(axis=(1, 2))
        if finite.all():
            return
        bad = np.flatnonzero(~finite)
        more = "..." if len(bad) > 10 else ""
        if ids is not None:
            names = ", ".join(f"{what}[{_show(ids[i])}]" for i in bad[:10])
            raise InputError(f"{names}{more} {'holds' if len(bad) == 1 else 'hold'} NaN/inf (or values beyond float32)")
        raise InputError(f"{what} holds NaN/inf (or values beyond float32) for subject(s) at index "
                         f"{bad[:10].tolist()}{more}")

    def _check_speed(self, frame: np.ndarray, ids: Optional[Sequence[Hashable]] = None) -> None:
        """InputError when the frame's median speed (a true median: the mean of the middle two for even n)
        exceeds max_speed, naming the subjects (by ``ids``, else by index) that move implausibly fast."""
        n = frame.shape[0]
        if not n or self._max_travel_sq == np.inf:
            return
        with np.errstate(over="ignore"):  # absurd magnitudes give inf travel, which fails the test below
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
        """What a frame is shifted by (added back to the output); None where the model needs the input as is.

        Models with a radius see only relative coordinates: each track is shifted by its own last position.
        Other translation-invariant models: the whole frame by one origin. The shift happens in the input's
        own precision (float64 input stays float64 until after it), so large coordinates (UTM, say) keep
        theirs; a float32 difference of float32 values is the float64 one rounded once, so nothing is lost.
        """
        if not len(positions):
            return None
        if self.spec.neighbour_radius > 0:
            return positions[:, -1:]  # (n, 1, 2)
        if self.spec.translation_invariant:
            return positions[:, -1].mean(0, dtype=np.float64).astype(positions.dtype)
        return None

    def _feed(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None):
        """The session's inputs for validated positions, and the origin to add back to its output."""
        spec = self.spec
        origin = self._origin(positions)
        feed = {INPUT_NAME: (positions if origin is None else positions - origin).astype(np.float32, copy=False)}
        if self._takes_context:
            feed[CONTEXT_NAME] = self._no_context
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
        return self._feed(self._prepare(positions)[0])[0]

    def _infer(self, positions: np.ndarray, frame_index: Optional[np.ndarray] = None,
               session: Optional[_CheckedSession] = None) -> np.ndarray:
        """One onnxruntime call on validated positions (frames tagged by `frame_index` for models with a radius), or
        one call per row block; on `session` (one call, no blocks) where given."""
        spec = self.spec
        if positions.shape[0] == 0:
            return np.zeros((0, spec.t_out, 2), positions.dtype)
        feed, origin = self._feed(positions, frame_index)
        blocks = None
        if session is None and self._pool is not None and len(positions) >= SPLIT_MIN:
            blocks = self._block_feeds(feed) if self._takes_context else self._frame_blocks(feed, frame_index)
        if blocks:
            future = self._run_blocks(blocks)
        else:
            future = (session or self._session).run([OUTPUT_NAME], feed)[0]
        if not np.isfinite(future).all():
            raise ModelError(f"model file {str(self.path)!r} returned non-finite output for this frame; are the "
                             f"positions in the model's units ({spec.units}) and of a sane magnitude?")
        if positions.dtype != future.dtype:
            future = future.astype(positions.dtype)
        if origin is not None:
            future += origin  # the output is ours: shifted back in place
        return future

    def _block_feeds(self, feed: Dict[str, np.ndarray]) -> List[Dict[str, np.ndarray]]:
        """One frame's session inputs as `self._blocks` consecutive row blocks, each with the rest of the frame as its
        context subjects, so that every GIN sum still sees the whole frame."""
        positions = feed[INPUT_NAME]
        bounds = _block_bounds(len(positions), self._blocks)
        return [{INPUT_NAME: positions[lo:hi], CONTEXT_NAME: np.concatenate([positions[:lo], positions[hi:]])}
                for lo, hi in zip(bounds, bounds[1:])]

    def _frame_blocks(self, feed: Dict[str, np.ndarray],
                      frame_index: Optional[np.ndarray]) -> Optional[List[Dict[str, np.ndarray]]]:
        """Many frames' inputs (a model with a radius, frames in order) as groups of consecutive whole frames, about
        equal in rows: a neighbour list never leaves its frame, so each group is complete with its own rows."""
        steps = None if frame_index is None else np.diff(frame_index)
        if steps is None or not steps.any() or (steps < 0).any():  # one frame, or frames out of order
            return None
        starts = np.flatnonzero(steps) + 1  # where a frame begins
        n, k = len(frame_index), self._blocks
        cuts = np.unique(starts[np.minimum(np.searchsorted(starts, n * np.arange(1, k) / k), len(starts) - 1)])
        bounds = [0, *cuts.tolist(), n]
        return [{name: np.where(value[lo:hi] >= 0, value[lo:hi] - lo, -1) if name == NEIGHBOURS_NAME else value[lo:hi]
                 for name, value in feed.items()} for lo, hi in zip(bounds, bounds[1:])]

    def _on_threads(self, work: Callable[[Any, "_CheckedSession"], Any], items: Sequence[Any]) -> List[Any]:
        """[work(item, session) for each item] at once: the first on the calling thread and its session, the others
        on the pool, each on a session of its own (at most `self._blocks` items). Every one finishes (or fails)
        before this returns; the first failure is raised."""
        pending = [self._pool.submit(work, item, session) for item, session in zip(items[1:], self._block_sessions)]
        try:
            first = work(items[0], self._session)
        finally:
            errors = [p.exception() for p in pending]
        for error in errors:
            if error is not None:
                raise error
        return [first] + [p.result() for p in pending]

    def _run_blocks(self, blocks: List[Dict[str, np.ndarray]]) -> np.ndarray:
        """Consecutive row blocks of one call at once; their outputs in order."""
        return np.concatenate(self._on_threads(lambda block, session: session.run([OUTPUT_NAME], block)[0], blocks))

    def _prepare(self, positions: Any, where: str = ""):
        """Validated, screened (n, t_in, 2) array of one frame, and its track ids (None for an array);
        `where` prefixes every message (which frame of several)."""
        if type(positions) is not np.ndarray and isinstance(positions, Mapping):
            ids = list(positions)
            # labels formatted only for an error message (a key's __repr__ may fail, and costs time)
            arrays = [self._validate(positions[i], _Label(i, where), single=True) for i in ids]
            frame = np.concatenate(arrays) if arrays else np.zeros((0, self.spec.t_in, 2), np.float32)
        else:
            ids, frame = None, self._validate(positions, f"{where}positions")
        try:
            self._screen(frame, ids, f"{where}positions")
            check_real_positions(frame, f"{where}positions")  # finite by now: within +-COORD_LIMIT
        except InputError as e:
            if not where or str(e).startswith(where):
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
        self._check_count(len(frame))
        return self._by_id(self._infer(frame), ids)

    def _check_count(self, n: int) -> None:
        if n > self.max_subjects:
            raise InputError(f"{n} subjects in one call exceed this predictor's limit of {self.max_subjects} "
                             "(Predictor(max_subjects=...))")

    def predict_frames(self, frames: Sequence[Union[np.ndarray, Mapping[Hashable, Any]]]) -> List[Any]:
        """Many independent frames at once: one result per frame, each equal to what `predict(frame)` returns to
        float32 rounding (not bit for bit: the frames share one onnxruntime call, whose kernels may group rows
        differently; measured up to ~1e-6 m).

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
        self._check_count(sum(len(frame) for frame in arrays))
        if self.spec.neighbour_radius > 0:  # neighbour lists never cross frames: one call for all
            futures = self._run_frames(arrays)
        else:  # a fully connected graph per frame: one call per frame
            futures = self._infer_each(arrays)
        return [self._by_id(future, ids) for future, (_, ids) in zip(futures, prepared)]

    def _infer_each(self, arrays: List[np.ndarray]) -> List[np.ndarray]:
        """One call per frame; with threads > 1 the frames are dealt round the threads, each thread with its own
        session, every frame predicted whole (so exactly as one thread predicts it)."""
        if self._pool is None or len(arrays) < 2:
            return [self._infer(array) for array in arrays]
        k = self._blocks
        parts = self._on_threads(lambda b, session: [self._infer(a, session=session) for a in arrays[b::k]], range(k))
        out: List[np.ndarray] = [None] * len(arrays)  # type: ignore[list-item]
        for b, part in enumerate(parts):
            out[b::k] = part
        return out

    def _run_frames(self, prepared: List[np.ndarray]) -> List[np.ndarray]:
        """Frames of a model with a radius: one call for all (the neighbour lists never cross frames; with threads > 1
        in groups of frames, `_frame_blocks`)."""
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


def _block_bounds(n: int, k: int) -> List[int]:
    """Row bounds of k blocks of a frame of n: the calling thread's first block BLOCK_LEAD rows longer per other
    block, since the pool's threads start that much later (their wake-up); a rule of n and k alone, so that a
    frame is always split alike (the blocks' sums run in a fixed order: the same input, the same output)."""
    lead = min(BLOCK_LEAD * (k - 1), n // 2)
    first = (n + lead) // k
    rest = [first + (n - first) * b // (k - 1) for b in range(k)]
    return [0] + rest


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
