"""Many cameras, one model: a Ray Serve deployment of `Predictor` (the optional extra ``serve``).

Each replica holds one `Predictor`; concurrent requests (one frame each) are merged by
``@serve.batch`` into one `Predictor.predict_frames` call. Two ways in:

- HTTP JSON: ``POST /predict`` with ``{"positions": [[[x, y], ...], ...]}`` (n subjects of t_in
  positions, oldest first) or ``{"tracks": {id: [[x, y], ...], ...}}`` answers
  ``{"model": name, "future": ...}``, the future in the shape of the request (a list of n tracks of
  t_out positions, or an object by track id). A bad request gets HTTP 400 ``{"error": message}``
  (the `InputError` message) and the replica goes on serving. ``GET /healthz`` and ``GET /model``
  (the model card). Each ``/predict`` answer carries the size of the batch it ran in, in the header
  ``x-pishgu-batch-size``.
- A Python handle: ``handle = serve.run(build("eth"))``, then ``handle.predict.remote(frame).result()``
  returns what ``Predictor.predict(frame)`` returns, to float32 rounding (the frame runs in a batch,
  `Predictor.predict_frames`; an `InputError` is raised the same way);
  ``handle.card.remote().result()`` the card as a dict.

`build` makes the application (local runs, tests, the CLI); `app_builder` is the same for
``serve deploy`` / KubeRay configs (``import_path: pishgu_edge.serve:app_builder``, see
serve_config.yaml). `http_load` is a load generator of simulated cameras for a running service.

``import pishgu_edge`` never imports Ray; this module does, and says how to install it.
"""
import dataclasses
import http.client
import json
import threading
import time
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple
from urllib.parse import urlsplit

import numpy as np

from .errors import InputError, PishguError
from .predictor import Predictor
from .registry import resolve

try:
    from ray import serve
    from starlette.requests import Request
    from starlette.responses import JSONResponse
except ImportError as e:
    raise PishguError(f"pishgu_edge.serve needs Ray Serve ({e}): pip install 'pishgu-edge[serve]' "
                      "(or pip install 'ray[serve]')") from None

__all__ = ["PishguDeployment", "build", "app_builder", "BATCH_SIZE_HEADER", "http_load", "LoadResult"]

DEFAULT_MODEL = "eth"
DEFAULT_MAX_BATCH_SIZE = 32
DEFAULT_BATCH_WAIT_MS = 5.0
# Subjects per request: far above a camera's frame, far below what would stall a replica's batch (a batch
# beyond it in total is run frame by frame, each frame within it).
MAX_SUBJECTS = 20_000
BATCH_SIZE_HEADER = "x-pishgu-batch-size"

# One frame's outcome inside a batch: (result, error, batch size); exactly one of result and error is set.
_Outcome = Tuple[Any, Optional[PishguError], int]


def _parse_request(body: bytes, t_in: int) -> Any:
    """The frame of a ``POST /predict`` body: a nested list or a {track_id: track} dict (InputError if neither)."""
    try:
        request = json.loads(body)
    except ValueError as e:
        raise InputError(f"the request body is not JSON ({e})") from None
    if not isinstance(request, dict) or len({"positions", "tracks"} & set(request)) != 1:
        raise InputError('expected a JSON object with one key, "positions": [[[x, y], ...], ...] (subjects of '
                         f'{t_in} positions, oldest first) or "tracks": {{id: [[x, y], ...]}}')
    if "tracks" in request:
        tracks = request["tracks"]
        if not isinstance(tracks, dict):
            raise InputError(f'"tracks" must be an object {{id: [[x, y], ...]}}, got {type(tracks).__name__}')
        return tracks
    positions = request["positions"]
    if not isinstance(positions, list):
        raise InputError(f'"positions" must be a list of subjects, got {type(positions).__name__}')
    return positions if positions else np.zeros((0, t_in, 2))


def _to_json(result: Any) -> Any:
    if isinstance(result, Mapping):
        return {str(track_id): future.tolist() for track_id, future in result.items()}
    return result.tolist()


@serve.deployment(name="pishgu")
class PishguDeployment:
    """One `Predictor` per replica; ``user_config`` ``{"max_batch_size": B, "batch_wait_ms": W}``
    sets the batching (B = 1: batching off) without restarting the replica."""

    def __init__(self, model: str = DEFAULT_MODEL, threads: int = 1, max_speed: Optional[float] = None):
        self.predictor = Predictor(model, threads=threads, max_speed=max_speed, max_subjects=MAX_SUBJECTS)
        self.spec = self.predictor.spec
        self._card = json.loads(json.dumps(dataclasses.asdict(self.spec), default=str))

    def reconfigure(self, config: Mapping[str, Any]) -> None:
        size, wait = _batch_options(config.get("max_batch_size", DEFAULT_MAX_BATCH_SIZE),
                                    config.get("batch_wait_ms", DEFAULT_BATCH_WAIT_MS))
        self._predict_batch.set_max_batch_size(size)
        self._predict_batch.set_batch_wait_timeout_s(wait / 1000.0)

    @serve.batch(max_batch_size=DEFAULT_MAX_BATCH_SIZE, batch_wait_timeout_s=DEFAULT_BATCH_WAIT_MS / 1000.0)
    async def _predict_batch(self, frames: List[Any]) -> List[_Outcome]:
        n = len(frames)
        try:
            return [(future, None, n) for future in self.predictor.predict_frames(frames)]
        except PishguError:  # bad input, or a model failing on one frame (non-finite output)
            pass
        # A bad frame fails predict_frames for all: run them one by one so that only it fails.
        outcomes: List[_Outcome] = []
        for frame in frames:
            try:
                outcomes.append((self.predictor.predict(frame), None, n))
            except PishguError as e:
                outcomes.append((None, e, n))
        return outcomes

    async def predict(self, frame: Any) -> Any:
        """What ``Predictor.predict(frame)`` returns, to float32 rounding: computed in a batch with concurrent
        requests (`Predictor.predict_frames`)."""
        result, error, _ = await self._predict_batch(frame)
        if error is not None:
            raise error
        return result

    def card(self) -> Dict[str, Any]:
        """The model card (`ModelSpec` fields) as a JSON-ready dict."""
        return self._card

    async def __call__(self, request: Request) -> JSONResponse:
        path = request.url.path
        root = request.scope.get("root_path", "")
        if root and root != "/" and path.startswith(root):
            path = path[len(root):]
        path = "/" + path.strip("/")
        routes = {"/predict": "POST", "/healthz": "GET", "/model": "GET"}
        if path not in routes:
            return JSONResponse({"error": f"no route {path}; try POST /predict, GET /healthz, GET /model"},
                                status_code=404)
        if request.method != routes[path]:
            return JSONResponse({"error": f"{path} takes {routes[path]}"}, status_code=405)
        if path == "/healthz":
            return JSONResponse({"status": "ok", "model": self.spec.name})
        if path == "/model":
            return JSONResponse(self._card)
        try:
            frame = _parse_request(await request.body(), self.spec.t_in)
        except InputError as e:
            return JSONResponse({"error": str(e)}, status_code=400)
        result, error, size = await self._predict_batch(frame)
        if error is not None:  # the caller's input (400), or what the model made of it (422)
            return JSONResponse({"error": str(error)}, status_code=400 if isinstance(error, InputError) else 422)
        return JSONResponse({"model": self.spec.name, "future": _to_json(result)},
                            headers={BATCH_SIZE_HEADER: str(size)})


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
          max_ongoing_requests: Optional[int] = None, max_speed: Optional[float] = None, **options: Any):
    """The Serve application: `replicas` replicas of `model`, each with `threads` onnxruntime threads
    and `num_cpus` Ray CPUs, batching up to `max_batch_size` requests waiting at most `batch_wait_ms`
    (max_batch_size=1: batching off). `max_ongoing_requests` per replica defaults to twice the batch
    size (at least 16), so that the next batch gathers while one runs. Further keywords are Serve
    deployment options (``health_check_period_s=1.0``, ``logging_config={...}``, ...)."""
    resolve(model)  # an unknown model fails here, not in replicas that Serve would retry
    size, wait = _batch_options(max_batch_size, batch_wait_ms)
    for name, value in (("replicas", replicas), ("threads", threads)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise PishguError(f"{name} must be an integer >= 1, got {value!r}")
    ongoing = max(2 * size, 16) if max_ongoing_requests is None else int(max_ongoing_requests)
    if ongoing < size:
        raise PishguError(f"max_ongoing_requests ({ongoing}) must be >= max_batch_size ({size})")
    settings = {"num_replicas": replicas, "max_ongoing_requests": ongoing,
                "user_config": {"max_batch_size": size, "batch_wait_ms": wait},
                "ray_actor_options": {"num_cpus": float(num_cpus)}}
    return PishguDeployment.options(**dict(settings, **options)).bind(model, threads, max_speed)


_BUILD_ARGS = {"model": str, "replicas": int, "max_batch_size": int, "batch_wait_ms": float, "threads": int,
               "num_cpus": float, "max_ongoing_requests": int, "max_speed": float}


def app_builder(args: Dict[str, Any]):
    """Application builder for ``serve run`` / ``serve deploy`` configs: `args` are `build`'s keywords
    (strings are converted), e.g. ``{"model": "eth", "replicas": 4, "max_batch_size": 32}``."""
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
