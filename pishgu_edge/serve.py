"""Many cameras, one model: a Ray Serve deployment of `Predictor` (the optional extra ``serve``).

Each replica holds one `Predictor`; concurrent one-frame requests are merged by ``@serve.batch`` into one
`Predictor.predict_frames` call, run on a worker thread (never on the replica's event loop). Ways in:

- HTTP JSON: ``POST /predict`` with ``{"positions": [[[x, y], ...], ...]}`` (n subjects of t_in
  positions, oldest first) or ``{"tracks": {id: [[x, y], ...], ...}}`` answers
  ``{"model": name, "future": ...}``, the future in the shape of the request (a list of n tracks of
  t_out positions, or an object by track id); ``{"frames": [frame, ...]}`` (each frame a positions list
  or a tracks object) answers ``{"model": name, "futures": [...]}`` from one `predict_frames` call.
  ``POST /streams`` takes detections of many cameras and keeps their `TrackStream` state on the server
  (`pishgu_edge.serve_streams`). ``GET /healthz`` and ``GET /model`` (the model card). Each one-frame
  ``/predict`` answer carries the size of the batch it ran in, in the header ``x-pishgu-batch-size``.
- Every answer is JSON, errors included: ``{"error": message}`` with 400 (bad input: the `InputError`
  message; also duplicate keys, ids that are not valid Unicode, nesting too deep, too many subjects),
  401 (a bearer token is set and missing), 408 (the body came too slowly), 413 (the body is too big),
  422 (the model's output failed its checks), 500/503 (a failure of that request alone, e.g. out of
  memory: 503). Limits: `pishgu_edge.serve_limits`; the security notes are in docs/serving.md.
- A Python handle: ``handle = serve.run(build("eth"))``, then ``handle.predict.remote(frame).result()``
  returns what ``Predictor.predict(frame)`` returns, to float32 rounding (the frame runs in a batch,
  `Predictor.predict_frames`; an `InputError` is raised the same way); ``handle.predict_many.remote(frames)``
  what ``Predictor.predict_frames(frames)`` returns; ``handle.streams.remote({camera: (t, detections)})``
  the per-camera stream answers; ``handle.card.remote().result()`` the card as a dict.

`build` makes the application (local runs, tests, the CLI); `app_builder` is the same for
``serve deploy`` / KubeRay configs (``import_path: pishgu_edge.serve:app_builder``, see
serve_config.yaml). `http_load` is a load generator of simulated cameras for a running service.

``import pishgu_edge`` never imports Ray; this module does, and says how to install it.
"""
import asyncio
import dataclasses
import http.client
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple
from urllib.parse import urlsplit

import numpy as np

from . import serve_limits as limits
from . import serve_streams as streams
from .errors import PishguError
from .predictor import Predictor
from .registry import resolve

try:
    from ray import serve
    from ray.serve.config import BackpressureConfig
    from starlette.requests import Request
    from starlette.responses import Response
except ImportError as e:
    raise PishguError(f"pishgu_edge.serve needs Ray Serve ({e}): pip install 'pishgu-edge[serve]' "
                      "(or pip install 'ray[serve]')") from None

__all__ = ["PishguDeployment", "build", "app_builder", "BATCH_SIZE_HEADER", "http_load", "LoadResult"]

DEFAULT_MODEL = "eth"
DEFAULT_MAX_BATCH_SIZE = 32
DEFAULT_BATCH_WAIT_MS = 5.0
# Subjects per request: far above a camera's frame, far below what would stall a replica's batch.
MAX_SUBJECTS = 20_000
# Requests waiting at each proxy when every replica is busy; beyond them: 503 with Retry-After. Small on
# purpose: a request that would wait seconds is better told to come back (the p99 stays bounded).
DEFAULT_MAX_QUEUED = 64
RETRY_AFTER_S = 1.0
BATCH_SIZE_HEADER = "x-pishgu-batch-size"

# One frame's outcome inside a batch: (result, error, batch size); exactly one of result and error is set.
_Outcome = Tuple[Any, Optional[BaseException], int]


def _as_frame(frame: Any, t_in: int) -> Any:
    return np.zeros((0, t_in, 2)) if isinstance(frame, list) and not frame else frame


def _to_json(result: Any) -> Any:
    if isinstance(result, Mapping):
        return {str(track_id): future.tolist() for track_id, future in result.items()}
    return result.tolist()


def _answer(payload: Any, status: int = 200, headers: Optional[Mapping[str, str]] = None) -> Response:
    return Response(limits.to_json_bytes(payload), status_code=status, headers=dict(headers or {}),
                    media_type="application/json")


def _error(error: BaseException) -> Response:
    headers = getattr(error, "headers", None) or {}
    status = limits.error_status(error)
    if status == 503:
        headers = dict(headers, **{"Retry-After": str(int(RETRY_AFTER_S))})
    return _answer({"error": limits.error_text(error)}, status, headers)


@serve.deployment(name="pishgu")
class PishguDeployment:
    """One `Predictor` per replica; ``user_config`` ``{"max_batch_size": B, "batch_wait_ms": W}``
    sets the batching (B = 1: batching off) without restarting the replica."""

    def __init__(self, model: str = DEFAULT_MODEL, threads: int = 1, max_speed: Optional[float] = None,
                 api_token: Optional[str] = None, request_limits: Optional[Mapping[str, Any]] = None,
                 stream_options: Optional[Mapping[str, Any]] = None):
        self.predictor = Predictor(model, threads=threads, max_speed=max_speed, max_subjects=MAX_SUBJECTS)
        self.spec = self.predictor.spec
        self._card = json.loads(json.dumps(dataclasses.asdict(self.spec), default=str))
        self._token = api_token
        request_limits = dict(request_limits or {})
        self._max_body = int(request_limits.get("max_body_bytes", limits.MAX_BODY_BYTES))
        self._body_timeout = float(request_limits.get("body_timeout_s", limits.BODY_TIMEOUT_S))
        # one model thread: batches run in arrival order, and the event loop stays free for I/O
        self._model_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="model")
        options = dict(stream_options or {})
        shards = options.pop("shards", streams.DEFAULT_SHARDS)
        context = serve.get_replica_context()
        prefix = context.app_name if context is not None else "local"
        self._streams = streams.ShardRouter(prefix, shards, dict(
            options, model=model, threads=threads, max_speed=max_speed, max_subjects=MAX_SUBJECTS))

    def reconfigure(self, config: Mapping[str, Any]) -> None:
        size, wait = _batch_options(config.get("max_batch_size", DEFAULT_MAX_BATCH_SIZE),
                                    config.get("batch_wait_ms", DEFAULT_BATCH_WAIT_MS))
        self._predict_batch.set_max_batch_size(size)
        self._predict_batch.set_batch_wait_timeout_s(wait / 1000.0)

    async def _on_model_thread(self, work, *args):
        return await asyncio.get_running_loop().run_in_executor(self._model_thread, work, *args)

    def _outcomes(self, frames: List[Any]) -> List[_Outcome]:
        n = len(frames)
        try:
            return [(future, None, n) for future in self.predictor.predict_frames(frames)]
        except Exception:  # noqa: BLE001 - one frame's failure, whatever its kind, must fail that frame alone
            pass
        outcomes: List[_Outcome] = []
        for frame in frames:
            try:
                outcomes.append((self.predictor.predict(frame), None, n))
            except Exception as e:  # noqa: BLE001 - answered to its own request (400/422/500/503)
                outcomes.append((None, e, n))
        return outcomes

    @serve.batch(max_batch_size=DEFAULT_MAX_BATCH_SIZE, batch_wait_timeout_s=DEFAULT_BATCH_WAIT_MS / 1000.0)
    async def _predict_batch(self, frames: List[Any]) -> List[_Outcome]:
        return await self._on_model_thread(self._outcomes, frames)

    async def predict(self, frame: Any) -> Any:
        """What ``Predictor.predict(frame)`` returns, to float32 rounding: computed in a batch with concurrent
        requests (`Predictor.predict_frames`)."""
        result, error, _ = await self._predict_batch(frame)
        if error is not None:
            raise error
        return result

    async def predict_many(self, frames: Sequence[Any]) -> List[Any]:
        """What ``Predictor.predict_frames(frames)`` returns (one call for all the frames)."""
        return await self._on_model_thread(self.predictor.predict_frames, list(frames))

    async def streams(self, cameras: Mapping[Any, Tuple[float, Mapping[Any, Any]]]) -> Dict[str, Dict[str, Any]]:
        """Per camera, the JSON-ready answer of its server-side stream (see `pishgu_edge.serve_streams`)."""
        document = {"cameras": {str(c): {"time": t, "detections": d} for c, (t, d) in cameras.items()}}
        return await self._streams.update(streams.parse_cameras(document, MAX_SUBJECTS))

    def stream_stats(self) -> List[Dict[str, Any]]:
        """Per shard actor: its cameras, live tracks and incarnation."""
        return self._streams.stats()

    def card(self) -> Dict[str, Any]:
        """The model card (`ModelSpec` fields) as a JSON-ready dict."""
        return self._card

    async def __call__(self, request: Request) -> Response:
        path = request.url.path
        root = request.scope.get("root_path", "")
        if root and root != "/" and path.startswith(root):
            path = path[len(root):]
        path = "/" + path.strip("/")
        routes = {"/predict": "POST", "/streams": "POST", "/healthz": "GET", "/model": "GET"}
        if path not in routes:
            return _answer({"error": f"no route {path}; try POST /predict, POST /streams, GET /healthz, "
                                     "GET /model"}, 404)
        if request.method != routes[path]:
            return _answer({"error": f"{path} takes {routes[path]}"}, 405)
        if path == "/healthz":  # open: load balancers probe it without credentials
            return _answer({"status": "ok", "model": self.spec.name})
        try:
            limits.check_token(request.headers, self._token)
            if path == "/model":
                return _answer(self._card)
            document = await limits.parse_body(request, self._max_body, self._body_timeout)
            if path == "/streams":
                cameras = streams.parse_cameras(document, MAX_SUBJECTS)
                return _answer({"model": self.spec.name, "cameras": await self._streams.update(cameras)})
            frames, many = limits.frames_of(document, self.spec.t_in)
            limits.check_subjects(frames, MAX_SUBJECTS)
            frames = [_as_frame(frame, self.spec.t_in) for frame in frames]
            if many:
                futures = await self._on_model_thread(self.predictor.predict_frames, frames)
                return _answer({"model": self.spec.name, "futures": [_to_json(f) for f in futures]})
            result, error, size = await self._predict_batch(frames[0])
            if error is not None:
                return _error(error)
            return _answer({"model": self.spec.name, "future": _to_json(result)},
                           headers={BATCH_SIZE_HEADER: str(size)})
        except Exception as e:  # noqa: BLE001 - every failure of this request is answered as JSON
            return _error(e)


def _batch_options(max_batch_size: Any, batch_wait_ms: Any) -> Tuple[int, float]:
    try:
        size, wait = int(max_batch_size), float(batch_wait_ms)
    except (TypeError, ValueError):
        size, wait = 0, -1.0
    if size < 1 or size != float(max_batch_size) or not 0 <= wait < 10_000:
        raise PishguError(f"max_batch_size must be an integer >= 1 and batch_wait_ms in [0, 10000), got "
                          f"{max_batch_size!r} and {batch_wait_ms!r}")
    return size, wait


def build(model: str = DEFAULT_MODEL, replicas: int = 1, max_batch_size: int = DEFAULT_MAX_BATCH_SIZE,
          batch_wait_ms: float = DEFAULT_BATCH_WAIT_MS, threads: int = 1, num_cpus: float = 1.0,
          max_ongoing_requests: Optional[int] = None, max_speed: Optional[float] = None,
          max_queued_requests: int = DEFAULT_MAX_QUEUED, api_token: Optional[str] = None,
          max_body_bytes: int = limits.MAX_BODY_BYTES, body_timeout_s: float = limits.BODY_TIMEOUT_S,
          stream_shards: int = streams.DEFAULT_SHARDS, stream_max_cameras: int = streams.DEFAULT_MAX_CAMERAS,
          stream_max_tracks: int = streams.DEFAULT_MAX_TRACKS, stream_idle_s: float = streams.DEFAULT_IDLE_S,
          **options: Any):
    """The Serve application: `replicas` replicas of `model`, each with `threads` onnxruntime threads
    and `num_cpus` Ray CPUs, batching up to `max_batch_size` requests waiting at most `batch_wait_ms`
    (max_batch_size=1: batching off). `max_ongoing_requests` per replica defaults to twice the batch
    size (at least 64: room for a few slow clients besides the batch); beyond them up to
    `max_queued_requests` wait at each proxy, and further requests get 503 with ``Retry-After``.
    `api_token` (default: the PISHGU_API_TOKEN environment variable of the process that builds; none: open)
    makes every route but /healthz require ``Authorization: Bearer <token>``. Bodies over `max_body_bytes`
    get 413, bodies slower than `body_timeout_s` 408. Camera streams (``/streams``): `stream_shards` shard
    actors, each holding at most `stream_max_cameras` cameras of at most `stream_max_tracks` live tracks,
    cameras unseen for `stream_idle_s` seconds evicted. Further keywords are Serve deployment options
    (``health_check_period_s=1.0``, ``logging_config={...}``, ...)."""
    resolve(model)  # an unknown model fails here, not in replicas that Serve would retry
    size, wait = _batch_options(max_batch_size, batch_wait_ms)
    for name, value in (("replicas", replicas), ("threads", threads), ("max_body_bytes", max_body_bytes),
                        ("stream_shards", stream_shards), ("max_queued_requests", max_queued_requests)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise PishguError(f"{name} must be an integer >= 1, got {value!r}")
    if not 0 < float(body_timeout_s) <= 600:
        raise PishguError(f"body_timeout_s must be in (0, 600] seconds, got {body_timeout_s!r}")
    streams.check_stream_options(stream_max_cameras, stream_max_tracks, stream_idle_s)
    ongoing = max(2 * size, 64) if max_ongoing_requests is None else int(max_ongoing_requests)
    if ongoing < size:
        raise PishguError(f"max_ongoing_requests ({ongoing}) must be >= max_batch_size ({size})")
    settings = {"num_replicas": replicas, "max_ongoing_requests": ongoing,
                "max_queued_requests": max_queued_requests,
                "backpressure_config": BackpressureConfig(status_code=503, retry_after_s=RETRY_AFTER_S),
                "user_config": {"max_batch_size": size, "batch_wait_ms": wait},
                "ray_actor_options": {"num_cpus": float(num_cpus)}}
    request_limits = {"max_body_bytes": max_body_bytes, "body_timeout_s": float(body_timeout_s)}
    stream_options = {"shards": stream_shards, "max_cameras": stream_max_cameras, "max_tracks": stream_max_tracks,
                      "idle_s": float(stream_idle_s)}
    return PishguDeployment.options(**dict(settings, **options)).bind(
        model, threads, max_speed, limits.api_token(api_token), request_limits, stream_options)


_BUILD_ARGS = {"model": str, "replicas": int, "max_batch_size": int, "batch_wait_ms": float, "threads": int,
               "num_cpus": float, "max_ongoing_requests": int, "max_speed": float, "max_queued_requests": int,
               "max_body_bytes": int, "body_timeout_s": float, "stream_shards": int, "stream_max_cameras": int,
               "stream_max_tracks": int, "stream_idle_s": float}


def app_builder(args: Dict[str, Any]):
    """Application builder for ``serve run`` / ``serve deploy`` configs: `args` are `build`'s keywords
    (strings are converted), e.g. ``{"model": "eth", "replicas": 4, "max_batch_size": 32}``. The API token
    is never an argument here (configs are shown by Ray's dashboard and CLI): set PISHGU_API_TOKEN in the
    environment of the process that builds (e.g. the config's ``runtime_env.env_vars`` from a secret)."""
    unknown = sorted(set(args) - set(_BUILD_ARGS))
    if unknown:
        raise PishguError(f"unknown argument(s) {unknown}; expected some of {sorted(_BUILD_ARGS)}")
    try:
        kwargs = {key: _BUILD_ARGS[key](value) for key, value in args.items()}
    except (TypeError, ValueError) as e:
        raise PishguError(f"bad argument in {dict(args)}: {e}") from None
    return build(**kwargs)


# --------------------------------------------------------------------------------------------
# Load generator
# --------------------------------------------------------------------------------------------
class LoadResult(NamedTuple):
    """What `http_load` measured: per request (in order of completion) the camera, the frame index,
    when it was sent (seconds from the start), the HTTP status (0: no answer: connection error or
    timeout), the latency in seconds, the batch size from the answer's header (0 if none), the body
    (if kept) and the error text (if any)."""

    seconds: float
    camera: np.ndarray
    frame: np.ndarray
    sent: np.ndarray
    status: np.ndarray
    latency: np.ndarray
    batch_size: np.ndarray
    bodies: List[Optional[bytes]]
    errors: List[str]

    @property
    def ok(self) -> np.ndarray:
        return self.status == 200

    def summary(self) -> Dict[str, Any]:
        """Frames per second answered with 200, p50/p99 latency (ms) of those, and the batch sizes seen
        (``{size: requests}``, and the request-weighted mean)."""
        ok = self.ok
        latency = self.latency[ok] * 1000.0
        sizes, counts = np.unique(self.batch_size[ok], return_counts=True)
        return {
            "requests": int(len(self.status)), "ok": int(ok.sum()), "failed": int((~ok).sum()),
            "seconds": round(self.seconds, 3), "frames_per_s": round(float(ok.sum()) / self.seconds, 1),
            "p50_ms": round(float(np.percentile(latency, 50)), 2) if len(latency) else None,
            "p99_ms": round(float(np.percentile(latency, 99)), 2) if len(latency) else None,
            "batch_sizes": {int(s): int(c) for s, c in zip(sizes, counts)},
            "mean_batch_size": round(float(self.batch_size[ok].mean()), 2) if ok.any() else None,
        }


def request_body(frame: Any) -> bytes:
    """The ``POST /predict`` body of a frame: an (n, t_in, 2) array or a {track_id: (t_in, 2)} mapping."""
    if isinstance(frame, Mapping):
        return json.dumps({"tracks": {str(k): np.asarray(v).tolist() for k, v in frame.items()}}).encode()
    return json.dumps({"positions": np.asarray(frame).tolist()}).encode()


def http_load(url: str, frames: Sequence[Any], cameras: int, seconds: float, timeout: float = 10.0,
              max_requests: int = 1_000_000, keep_bodies: bool = False,
              during: Optional[Any] = None) -> LoadResult:
    """`cameras` threads, each on its own keep-alive connection, send frames to ``POST url`` back to back
    (closed loop) for `seconds` (at most `max_requests` in all); camera c sends frames c, c + cameras, ...
    of `frames` cycled. Every request has a `timeout`; a failed one is recorded and the camera reconnects.
    `during` (a callable) runs in the calling thread once the cameras have started."""
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise PishguError(f"expected an http://host:port/path URL, got {url!r}")
    path = parts.path or "/"
    bodies = [request_body(f) for f in frames]
    records: List[Tuple[int, int, float, int, float, int, Optional[bytes], str]] = []
    lock = threading.Lock()
    count = [0]
    start = time.perf_counter()
    deadline = start + seconds

    def camera(c: int) -> None:
        connection = None
        i = c
        while time.perf_counter() < deadline:
            with lock:
                if count[0] >= max_requests:
                    break
                count[0] += 1
            k = i % len(bodies)
            i += cameras
            t0 = time.perf_counter()
            status, size, body, error = 0, 0, None, ""
            try:
                if connection is None:
                    connection = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=timeout)
                connection.request("POST", path, bodies[k], {"Content-Type": "application/json"})
                response = connection.getresponse()
                data = response.read()
                status, size = response.status, int(response.getheader(BATCH_SIZE_HEADER) or 0)
                body = data if keep_bodies or status != 200 else None
                if status != 200:
                    error = data[:300].decode("utf-8", "replace")
            except (OSError, http.client.HTTPException) as e:
                error = f"{type(e).__name__}: {e}"
                if connection is not None:
                    connection.close()
                connection = None
            latency = time.perf_counter() - t0
            with lock:
                records.append((c, k, t0 - start, status, latency, size, body, error))
            if status == 0:
                time.sleep(0.05)  # no answer: do not spin on a dead connection
        if connection is not None:
            connection.close()

    threads = [threading.Thread(target=camera, args=(c,), daemon=True) for c in range(cameras)]
    for thread in threads:
        thread.start()
    if during is not None:
        during()
    for thread in threads:
        thread.join(seconds + timeout + 5.0)
    elapsed = time.perf_counter() - start
    with lock:
        rows = list(records)
    return LoadResult(
        seconds=elapsed,
        camera=np.array([r[0] for r in rows], dtype=np.int64),
        frame=np.array([r[1] for r in rows], dtype=np.int64),
        sent=np.array([r[2] for r in rows], dtype=np.float64),
        status=np.array([r[3] for r in rows], dtype=np.int64),
        latency=np.array([r[4] for r in rows], dtype=np.float64),
        batch_size=np.array([r[5] for r in rows], dtype=np.int64),
        bodies=[r[6] for r in rows],
        errors=[r[7] for r in rows],
    )
