"""Many cameras, one model: a Ray Serve deployment of `Predictor` (the optional extra ``serve``).

Each replica runs its model in worker actors of its own (`pishgu_edge.serve_worker`: a lost worker is answered as
a JSON 503, not as Ray's plain-text 500); concurrent one-frame requests are merged by ``@serve.batch`` into one
`Predictor.predict_frames` call there, never on the replica's event loop, and large requests go whole to a second
worker process, so that no small request waits on them. Ways in:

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
serve_config.yaml). ``benchmarks/load_generator.py`` is a load generator of simulated cameras for a running service.

``import pishgu_edge`` never imports Ray; this module does, and says how to install it.
"""
import dataclasses
import json
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from . import serve_limits as limits
from . import serve_streams as streams
from .checks import FrameChecks
from .errors import InputError, PishguError
from .registry import resolve
from .serve_worker import Outcome, WorkerLink

try:
    from ray import serve
    from ray.serve.config import BackpressureConfig
    from starlette.requests import Request
    from starlette.responses import Response
except ImportError as e:
    raise PishguError(f"pishgu_edge.serve needs Ray Serve ({e}): pip install 'pishgu-edge[serve]' "
                      "(or pip install 'ray[serve]')") from None

__all__ = ["PishguDeployment", "build", "app_builder", "BATCH_SIZE_HEADER"]

DEFAULT_MODEL = "eth"
DEFAULT_MAX_BATCH_SIZE = 32
DEFAULT_BATCH_WAIT_MS = 5.0
# Subjects per request: far above a camera's frame, far below what would stall a replica's batch.
MAX_SUBJECTS = 20_000
# Requests of more subjects than this run in the replica's large worker (its own process), one at a time, beside
# the batches of small ones (a 20,000-subject frame takes about a second of model time here); so do /predict
# bodies past limits.LARGE_BODY_BYTES, whole.
LARGE_REQUEST_SUBJECTS = 1_000
# Requests waiting at each proxy when every replica is busy; beyond them: 503 with Retry-After. Small on
# purpose: a request that would wait seconds is better told to come back (the p99 stays bounded).
DEFAULT_MAX_QUEUED = 64
RETRY_AFTER_S = float(limits.RETRY_AFTER_S)
BATCH_SIZE_HEADER = limits.BATCH_SIZE_HEADER


def _subjects(frames: Sequence[Any]) -> int:
    """Subjects of a handle call's frames, for choosing the worker."""
    return sum(map(limits.count_subjects, frames))


def _answer(payload: Any, status: int = 200, headers: Optional[Mapping[str, str]] = None) -> Response:
    return _raw_answer(limits.to_json_bytes(payload), status, headers)


def _raw_answer(body: bytes, status: int = 200, headers: Optional[Mapping[str, str]] = None) -> Response:
    return Response(body, status_code=status, headers=dict(headers or {}),
                    media_type="application/json")


def _error(error: BaseException) -> Response:
    status, payload, headers = limits.error_answer(error)
    return _answer(payload, status, headers)


@serve.deployment(name="pishgu")
class PishguDeployment:
    """One `Predictor` per replica (in its worker actor); ``user_config`` ``{"max_batch_size": B, "batch_wait_ms": W}``
    sets the batching (B = 1: batching off) without restarting the replica."""

    def __init__(self, model: str = DEFAULT_MODEL, threads: int = 1, max_speed: Optional[float] = None,
                 api_token: Optional[str] = None, request_limits: Optional[Mapping[str, Any]] = None,
                 stream_options: Optional[Mapping[str, Any]] = None):
        # the model runs in a worker actor: batches in arrival order, the event loop free for I/O, and a lost
        # worker answered as a JSON 503 by this replica
        self._worker = WorkerLink(model, threads, max_speed, MAX_SUBJECTS)
        self.spec = self._worker.spec
        self._frame_checks = FrameChecks(self.spec)  # only its array conversion: the worker checks the values
        self._card = json.loads(json.dumps(dataclasses.asdict(self.spec), default=str))
        self._token = api_token
        request_limits = dict(request_limits or {})
        self._max_body = int(request_limits.get("max_body_bytes", limits.MAX_BODY_BYTES))
        self._body_timeout = float(request_limits.get("body_timeout_s", limits.BODY_TIMEOUT_S))
        self._bodies = limits.BodyBudget(request_limits.get("max_inflight_bytes", limits.MAX_INFLIGHT_BYTES))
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

    @serve.batch(max_batch_size=DEFAULT_MAX_BATCH_SIZE, batch_wait_timeout_s=DEFAULT_BATCH_WAIT_MS / 1000.0)
    async def _predict_batch(self, frames: List[Any]) -> List[Outcome]:
        return await self._worker.outcomes(frames)

    async def predict(self, frame: Any) -> Any:
        """What ``Predictor.predict(frame)`` returns, to float32 rounding: computed in a batch with concurrent
        requests (`Predictor.predict_frames`)."""
        if _subjects([frame]) > LARGE_REQUEST_SUBJECTS:
            (result, error, _), = await self._worker.outcomes([frame], large=True)
        else:
            result, error, _ = await self._predict_batch(frame)
        if error is not None:
            raise error
        return result

    async def predict_many(self, frames: Sequence[Any]) -> List[Any]:
        """What ``Predictor.predict_frames(frames)`` returns (one call for all the frames)."""
        frames = list(frames)
        return await self._worker.predict_frames(frames, large=_subjects(frames) > LARGE_REQUEST_SUBJECTS)

    async def streams(self, cameras: Mapping[Any, Tuple[float, Mapping[Any, Any]]]) -> Dict[str, Dict[str, Any]]:
        """Per camera, the answer of its server-side stream (see `pishgu_edge.serve_streams`; times and predictions
        as numpy arrays)."""
        document = {"cameras": {str(c): {"time": t, "detections": d} for c, (t, d) in cameras.items()}}
        return await self._streams.update(streams.parse_cameras(document, MAX_SUBJECTS))

    def stream_stats(self) -> List[Dict[str, Any]]:
        """Per shard actor: its cameras, live tracks and incarnation."""
        return self._streams.stats()

    def card(self) -> Dict[str, Any]:
        """The model card (`ModelSpec` fields) as a JSON-ready dict."""
        return self._card

    def _as_array(self, frame: Any) -> Any:
        """A positions list as the array the worker's Predictor would make of it (the same checks: a bool, a ragged
        list, a wrong shape are refused alike); anything else, or a list those checks refuse, as it is, for the
        worker to answer in its own words."""
        if not isinstance(frame, list):
            return frame
        try:
            return self._frame_checks.array(frame)
        except InputError:
            return frame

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
        with self._bodies.hold() as share:  # the body and what is parsed from it live until the answer
            return await self._answer_request(request, path, share)

    async def _answer_request(self, request: Request, path: str, share: Any) -> Response:
        try:
            limits.check_token(request.headers, self._token)
            if path == "/model":
                return _answer(self._card)
            body = await limits.read_body(request, self._max_body, self._body_timeout, share)
            if path == "/predict" and len(body) > limits.LARGE_BODY_BYTES:  # read, predicted, written elsewhere
                status, answer, headers = await self._worker.answer_body(body)
                return _raw_answer(answer, status, headers)
            document = await limits.parse_read_body(body)
            if path == "/streams":
                answers = await self._streams.update(streams.parse_cameras(document, MAX_SUBJECTS), encoded=True)
                return _raw_answer(b'{"model":%s,"cameras":{%s}}' % (limits.to_json_bytes(self.spec.name), b",".join(
                    limits.to_json_bytes(camera_id) + b":" + answer for camera_id, answer in answers.items())))
            frames, many = limits.frames_of(document, self.spec.t_in)
            large = limits.check_subjects(frames, MAX_SUBJECTS) > LARGE_REQUEST_SUBJECTS
            frames = [limits.as_frame(frame, self.spec.t_in) for frame in frames]
            if large:  # nested lists cost the worker more to unpickle than to predict: send arrays
                frames = [self._as_array(frame) for frame in frames]
            if many:
                futures = await self._worker.predict_frames(frames, large=large)
                return _answer(limits.predict_payload(self.spec.name, futures, True))
            if large:  # the large worker, unbatched: small requests do not wait behind it
                (result, error, size), = await self._worker.outcomes(frames, large=True)
            else:
                result, error, size = await self._predict_batch(frames[0])
            if error is not None:
                return _error(error)
            return _answer(limits.predict_payload(self.spec.name, result, False),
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
          max_inflight_bytes: int = limits.MAX_INFLIGHT_BYTES, stream_shards: int = streams.DEFAULT_SHARDS,
          stream_max_cameras: int = streams.DEFAULT_MAX_CAMERAS,
          stream_max_tracks: int = streams.DEFAULT_MAX_TRACKS, stream_idle_s: float = streams.DEFAULT_IDLE_S,
          **options: Any):
    """The Serve application: `replicas` replicas of `model`, each with `threads` onnxruntime threads
    and `num_cpus` Ray CPUs, batching up to `max_batch_size` requests waiting at most `batch_wait_ms`
    (max_batch_size=1: batching off). `max_ongoing_requests` per replica defaults to twice the batch
    size (at least 64: room for a few slow clients besides the batch); beyond them up to
    `max_queued_requests` wait at each proxy, and further requests get 503 with ``Retry-After``.
    `api_token` (default: the PISHGU_API_TOKEN environment variable of the process that builds; none: open)
    makes every route but /healthz require ``Authorization: Bearer <token>``. Bodies over `max_body_bytes`
    get 413, bodies slower than `body_timeout_s` 408; a replica holds at most `max_inflight_bytes` of request
    bodies at once (beyond: 503 + Retry-After). Camera streams (``/streams``): `stream_shards` shard
    actors, each holding at most `stream_max_cameras` cameras of at most `stream_max_tracks` live tracks,
    cameras unseen for `stream_idle_s` seconds evicted. Further keywords are Serve deployment options
    (``health_check_period_s=1.0``, ``logging_config={...}``, ...)."""
    resolve(model)  # an unknown model fails here, not in replicas that Serve would retry
    size, wait = _batch_options(max_batch_size, batch_wait_ms)
    for name, value in (("replicas", replicas), ("threads", threads), ("max_body_bytes", max_body_bytes),
                        ("max_inflight_bytes", max_inflight_bytes),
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
    if max_inflight_bytes < max_body_bytes:
        raise PishguError(f"max_inflight_bytes ({max_inflight_bytes}) must be >= max_body_bytes ({max_body_bytes})")
    request_limits = {"max_body_bytes": max_body_bytes, "body_timeout_s": float(body_timeout_s),
                      "max_inflight_bytes": max_inflight_bytes}
    stream_options = {"shards": stream_shards, "max_cameras": stream_max_cameras, "max_tracks": stream_max_tracks,
                      "idle_s": float(stream_idle_s)}
    return PishguDeployment.options(**dict(settings, **options)).bind(
        model, threads, max_speed, limits.api_token(api_token), request_limits, stream_options)


_BUILD_ARGS = {"model": str, "replicas": int, "max_batch_size": int, "batch_wait_ms": float, "threads": int,
               "num_cpus": float, "max_ongoing_requests": int, "max_speed": float, "max_queued_requests": int,
               "max_body_bytes": int, "body_timeout_s": float, "max_inflight_bytes": int, "stream_shards": int,
               "stream_max_cameras": int,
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
