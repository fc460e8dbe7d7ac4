"""Server-side camera streams for `pishgu_edge.serve`: ``POST /streams`` and ``handle.streams.remote(...)``.

A camera (or a gateway for many) sends detections, not histories::

    {"cameras": {camera_id: {"time": t, "detections": {track_id: [x, y], ...}}, ...}}

and gets, per camera, what `TrackStream.update` returns: ``{"time", "times", "predictions": {track_id:
[[x, y], ...]}, "coasting": [...], "restarted": [...], "new_stream": bool}`` (or ``{"error", "status"}``
for that camera alone).

Ownership: cameras are hashed (CRC-32 of the id) onto a fixed number of shards; each shard is one named Ray
actor (`CameraShard`) that alone holds the `TrackStream` of each of its cameras, so every update of a camera
reaches the one place that has its state, whichever replica took the request. The updates of all the cameras
of one request that land on one shard are predicted together, one `Predictor.predict_frames` call.

Lost state is announced, never mixed: a camera whose stream this request had to create (first contact, the
shard actor restarted or was re-created after its owner died, the camera was evicted as idle) answers
``"new_stream": true``; its tracks start from scratch. Bounds (per shard actor): `max_cameras` cameras,
`max_tracks` live tracks per camera, cameras unseen for `idle_s` seconds evicted.
"""
import asyncio
import collections
import hashlib
import json
import math
import numbers
import time
import uuid
import zlib
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .errors import PishguError
from .predictor import Predictor
from .serve_limits import MAX_CAMERAS, RequestError, error_status, error_text, orjson, to_json_bytes
from .stream_group import update_together
from .tracks import SlotPool, TrackStream

DEFAULT_SHARDS = 2
DEFAULT_MAX_CAMERAS = 4096  # per shard actor
DEFAULT_MAX_TRACKS = 256  # per camera
DEFAULT_IDLE_S = 60.0
# How long a replica keeps retrying a shard that is restarting before answering its cameras 503.
_SHARD_RETRY_S = 10.0


def shard_of(camera_id: str, shards: int) -> int:
    """The shard of a camera: stable across processes and restarts (not Python's salted hash)."""
    return zlib.crc32(camera_id.encode("utf-8")) % shards


def parse_cameras(request: Any, max_subjects: int) -> Dict[str, Tuple[float, Dict[str, Any]]]:
    """``{camera_id: (time, detections)}`` of a ``/streams`` document; RequestError for the request as a whole
    (a camera's own detections are checked by its stream, which answers for that camera alone)."""
    if not isinstance(request, dict) or set(request) != {"cameras"} or not isinstance(request["cameras"], dict):
        raise RequestError('expected {"cameras": {camera_id: {"time": t, "detections": {track_id: [x, y]}}}}')
    cameras = request["cameras"]
    if len(cameras) > MAX_CAMERAS:
        raise RequestError(f"{len(cameras)} cameras in one request exceed the limit of {MAX_CAMERAS}")
    out, total = {}, 0
    for camera_id, update in cameras.items():
        if not isinstance(update, dict) or set(update) != {"time", "detections"}:
            raise RequestError(f'camera {json.dumps(camera_id)}: expected {{"time": t, "detections": {{...}}}}')
        t, detections = update["time"], update["detections"]
        if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t):
            raise RequestError(f"camera {json.dumps(camera_id)}: time must be a finite number (seconds)")
        if not isinstance(detections, dict):
            raise RequestError(f'camera {json.dumps(camera_id)}: "detections" must be an object {{track_id: [x, y]}}')
        total += len(detections)
        out[str(camera_id)] = (float(t), detections)
    if total > max_subjects:
        raise RequestError(f"{total} detections in one request exceed the limit of {max_subjects}")
    return out


def stream_answer(result: Any, new_stream: bool, ids: Optional[List[str]] = None) -> Dict[str, Any]:
    """The answer of a `StreamResult` (`ids`: its ids as strings, where the caller has them): JSON-ready but for
    ``times`` and each prediction, numpy arrays that `to_json_bytes` writes as lists (orjson writes them without a
    Python list in between)."""
    ids = [str(i) for i in result.ids] if ids is None else ids
    return {"time": result.time, "times": result.times,
            "predictions": dict(zip(ids, np.ascontiguousarray(result.positions))),
            "coasting": _coasting(ids, result.coasting), "restarted": [str(i) for i in result.restarted],
            "new_stream": new_stream}


def _coasting(ids: List[str], coasting: np.ndarray) -> List[str]:
    """The ids of the coasting tracks (none, but for ``retime`` streams)."""
    return [i for i, c in zip(ids, coasting.tolist()) if c] if coasting.any() else []


class _Camera:
    __slots__ = ("stream", "seen", "_ids", "_keys")

    def __init__(self, stream_options: Mapping[str, Any], predictor: Predictor, pool: SlotPool) -> None:
        spec = predictor.spec  # the shard drives the updates (update_together); predict_fn serves a lone update
        self.stream = TrackStream(predictor.predict, spec.t_in, spec.t_out, spec.fps, pool=pool, **stream_options)
        self.seen = 0.0
        self._ids: Tuple[Any, List[str]] = ((), [])
        self._keys: Tuple[Any, List[bytes]] = ((), [])

    def ids_as_text(self, ids: Tuple[Any, ...]) -> List[str]:
        """A result's ids as the answer's strings; a stream hands back the same tuple while its tracks stay."""
        if ids is not self._ids[0]:
            self._ids = (ids, [str(i) for i in ids])
        return self._ids[1]

    def ids_as_keys(self, ids: Tuple[Any, ...]) -> List[bytes]:
        """The same as JSON object keys (``"id":``); orjson's errors (a lone surrogate) propagate."""
        if ids is not self._keys[0]:
            self._keys = (ids, [orjson.dumps(i) + b":" for i in self.ids_as_text(ids)])
        return self._keys[1]


def encode_answers(items: Sequence[Tuple[_Camera, Any, bool]]) -> List[bytes]:
    """Per (camera, StreamResult, new_stream), the bytes ``to_json_bytes(stream_answer(...))`` writes, faster:
    orjson writes a camera's predictions as one array (it spends more on each small array than on its floats, and
    the answer's object holds one array per track) and the answer is assembled around them; cameras at one grid
    instant share their ``times``. A camera whose answer orjson refuses (a lone surrogate in an id) is written as
    `to_json_bytes` writes it."""
    if orjson is None:
        return [to_json_bytes(stream_answer(r, new, camera.ids_as_text(r.ids))) for camera, r, new in items]
    numpy = orjson.OPT_SERIALIZE_NUMPY
    times: Dict[bytes, bytes] = {}
    out = []
    for camera, r, new in items:
        try:
            keys = camera.ids_as_keys(r.ids)
            rows = orjson.dumps(r.positions, option=numpy)[3:-3].split(b"]],[[") if keys else []  # floats: no brackets
            raw = r.times.tobytes()
            if raw not in times:
                times[raw] = orjson.dumps(r.times, option=numpy)
            out.append(b'{"time":%s,"times":%s,"predictions":{%s},"coasting":%s,"restarted":%s,"new_stream":%s}' % (
                orjson.dumps(r.time), times[raw], b",".join([k + b"[[" + row + b"]]" for k, row in zip(keys, rows)]),
                orjson.dumps(_coasting(camera.ids_as_text(r.ids), r.coasting)),
                orjson.dumps([str(i) for i in r.restarted]), b"true" if new else b"false"))
        except (TypeError, orjson.JSONEncodeError):
            out.append(to_json_bytes(stream_answer(r, new, camera.ids_as_text(r.ids))))
    return out


class CameraShard:
    """The streams of one shard's cameras and the Predictor that serves them (a Ray actor in the service;
    a plain object in tests). `update` is called by one request at a time (the actor runs its calls in order)."""

    def __init__(self, model: str, threads: int = 1, max_speed: Optional[float] = None,
                 max_subjects: int = 20_000, max_cameras: int = DEFAULT_MAX_CAMERAS,
                 max_tracks: int = DEFAULT_MAX_TRACKS, idle_s: float = DEFAULT_IDLE_S) -> None:
        self.predictor = Predictor(model, threads=threads, max_speed=max_speed, max_subjects=max_subjects)
        self.max_cameras, self.idle_s = max_cameras, idle_s
        self._stream_options = {"max_tracks": max_tracks, "max_speed": self.predictor.max_speed}
        self._cameras: "collections.OrderedDict[str, _Camera]" = collections.OrderedDict()  # least recent first
        self._pool = SlotPool()  # every camera's tracks in one set of arrays: usual updates in one pass
        self.incarnation = uuid.uuid4().hex[:12]  # tells a restarted shard from the one before

    def stats(self) -> Dict[str, Any]:
        return {"cameras": len(self._cameras), "incarnation": self.incarnation,
                "tracks": sum(len(c.stream) for c in self._cameras.values())}

    def _evict_idle(self, now: float) -> None:
        while self._cameras:
            camera = next(iter(self._cameras.values()))
            if camera.seen >= now - self.idle_s:
                break
            self._cameras.popitem(last=False)
            camera.stream.reset()  # its rows back to the pool

    def update(self, cameras: Mapping[str, Tuple[float, Mapping[str, Any]]], encoded: bool = False) -> Dict[str, Any]:
        """Per camera, its answer; `encoded`: as JSON bytes, which cross to the replica in a few µs where the
        arrays of the answers would take milliseconds of Ray serialisation."""
        now = time.monotonic()
        self._evict_idle(now)
        answers: Dict[str, Dict[str, Any]] = {}
        work: List[Tuple[str, _Camera, bool, float, Mapping[str, Any]]] = []
        for camera_id, (t, detections) in cameras.items():
            camera = self._cameras.get(camera_id)
            new = camera is None
            if new:
                if len(self._cameras) >= self.max_cameras:
                    answers[camera_id] = {"error": f"this shard already holds {self.max_cameras} cameras; retry "
                                          "later (idle cameras are evicted)", "status": 503}
                    continue
                camera = self._cameras[camera_id] = _Camera(self._stream_options, self.predictor, self._pool)
            camera.seen = now
            self._cameras.move_to_end(camera_id)
            work.append((camera_id, camera, new, t, detections))
        results = update_together(self.predictor, [(camera.stream, t, d) for _, camera, _, t, d in work])
        done: List[Tuple[str, _Camera, Any, bool]] = []
        for (camera_id, camera, new, _, _), result in zip(work, results):
            if isinstance(result, Exception):  # this camera's answer; the others go on
                answers[camera_id] = {"error": error_text(result), "status": error_status(result), "new_stream": new}
            else:
                answers[camera_id] = None  # (its place in the request's order)
                done.append((camera_id, camera, result, new))
        if encoded:
            written = dict(zip([c for c, _, _, _ in done], encode_answers([(cam, r, new) for _, cam, r, new in done])))
            return {camera_id: written[camera_id] if answer is None else to_json_bytes(answer)
                    for camera_id, answer in answers.items()}
        for camera_id, camera, result, new in done:
            answers[camera_id] = stream_answer(result, new, camera.ids_as_text(result.ids))
        return answers


def _options_digest(options: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()[:10]


class ShardRouter:
    """In each replica: sends each camera's update to the actor of its shard (created on first use, named,
    so that every replica finds the same one), all shards at once, and merges their answers."""

    def __init__(self, prefix: str, shards: int, shard_options: Mapping[str, Any]) -> None:
        import ray

        if isinstance(shards, bool) or not isinstance(shards, int) or shards < 1:
            raise PishguError(f"stream_shards must be an integer >= 1, got {shards!r}")
        self._ray = ray
        self.shards = shards
        self._options = dict(shard_options)
        self._prefix = f"pishgu-streams:{prefix}:{_options_digest(self._options)}"
        self._actor_class = ray.remote(CameraShard)
        self._actors: Dict[int, Any] = {}

    def _actor(self, shard: int) -> Any:
        actor = self._actors.get(shard)
        if actor is None:
            # owned by the replica that creates it: if that replica dies, so does the shard, and the next
            # call re-creates it (its cameras are told: new_stream); restarts cover the actor's own death
            actor = self._actor_class.options(
                name=f"{self._prefix}:{shard}", get_if_exists=True, max_restarts=-1, max_task_retries=0,
                num_cpus=0, max_concurrency=1, scheduling_strategy="SPREAD").remote(**self._options)
            self._actors[shard] = actor
        return actor

    async def _call(self, shard: int, cameras: Dict[str, Any], encoded: bool) -> Dict[str, Any]:
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError

        deadline = time.monotonic() + _SHARD_RETRY_S
        while True:
            try:
                return await self._actor(shard).update.remote(cameras, encoded)
            except (ActorDiedError, ActorUnavailableError, RayActorError) as e:
                if isinstance(e, ActorDiedError) or not isinstance(e, ActorUnavailableError):
                    self._actors.pop(shard, None)  # gone for good: the next try creates it anew
                if time.monotonic() > deadline:
                    message = f"the stream shard of these cameras is unavailable ({type(e).__name__}); retry"
                    answer = {"error": message, "status": 503}
                    return dict.fromkeys(cameras, to_json_bytes(answer) if encoded else answer)
                await asyncio.sleep(0.2)

    async def update(self, cameras: Mapping[str, Tuple[float, Mapping[str, Any]]],
                     encoded: bool = False) -> Dict[str, Any]:
        """Per camera, in the request's order, its answer (`encoded`: as JSON bytes, see `CameraShard.update`)."""
        parts: Dict[int, Dict[str, Any]] = {}
        for camera_id, update in cameras.items():
            parts.setdefault(shard_of(camera_id, self.shards), {})[camera_id] = update
        answers: Dict[str, Dict[str, Any]] = {}
        for part in await asyncio.gather(*(self._call(shard, part, encoded) for shard, part in parts.items())):
            answers.update(part)
        return {camera_id: answers[camera_id] for camera_id in cameras}

    def stats(self) -> List[Dict[str, Any]]:
        return self._ray.get([self._actor(shard).stats.remote() for shard in range(self.shards)], timeout=30)


def check_stream_options(max_cameras: Any, max_tracks: Any, idle_s: Any) -> None:
    for name, value in (("stream_max_cameras", max_cameras), ("stream_max_tracks", max_tracks)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise PishguError(f"{name} must be an integer >= 1, got {value!r}")
    if isinstance(idle_s, bool) or not isinstance(idle_s, (int, float)) or not 0 < idle_s < math.inf:
        raise PishguError(f"stream_idle_s must be a number of seconds > 0, got {idle_s!r}")


__all__ = ["CameraShard", "ShardRouter", "encode_answers", "parse_cameras", "shard_of", "stream_answer",
           "DEFAULT_SHARDS", "DEFAULT_MAX_CAMERAS", "DEFAULT_MAX_TRACKS", "DEFAULT_IDLE_S"]
