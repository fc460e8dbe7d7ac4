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
serve_config.yaml). ``benchmarks/load_generator.py`` is a load generator of simulated cameras for a running service.

``import pishgu_edge`` never imports Ray; this module does, and says how to install it.
"""
import dataclasses
import json
from typing import Any, Dict, List, Mapping, Optional, Tuple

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

__all__ = ["PishguDeployment", "build", "app_builder", "BATCH_SIZE_HEADER"]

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
        # Each frame checked alone: a bad one gets its own error, the others are still predicted together.
        results = self.predictor.predict_frames(frames, errors="return")
        return [(None, r, n) if isinstance(r, PishguError) else (r, None, n) for r in results]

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
