"""Request limits, strict JSON parsing and error answers of the HTTP service (`pishgu_edge.serve`).

Everything here is plain Python (no Ray): the body is read against a size cap and a deadline, parsed
by a JSON reader that refuses what the standard one lets through silently (duplicate keys, ids that
cannot be written back as UTF-8, nesting too deep), and every answer, errors included, is JSON.
"""
import asyncio
import contextlib
import hmac
import json
import os
import re
from typing import Any, AsyncIterator, Dict, List, Mapping, Optional, Tuple

import numpy as np

from .errors import InputError, PishguError

try:  # the `serve` extra's encoder: about 18x the standard library's floats/s on /streams answers
    import orjson
except ImportError:  # pragma: no cover - the standard library serves alike, slower
    orjson = None

#: Largest request body (bytes): a 20,000-subject frame of 8 steps is about 6 MB of JSON.
MAX_BODY_BYTES = 8 * 2 ** 20
#: Bytes of request bodies one replica parses and answers at once: two bodies of the largest size (their parsed JSON
#: takes about 10x their bytes). Beyond it a request gets 503 + Retry-After (benchmarks/replica_memory.py).
MAX_INFLIGHT_BYTES = 16 * 2 ** 20
#: Seconds a client has to send its whole body; a slower one gets 408 and frees its slot.
BODY_TIMEOUT_S = 5.0
#: Frames in one ``{"frames": [...]}`` request and cameras in one ``/streams`` request.
MAX_FRAMES = 1024
MAX_CAMERAS = 1024
#: Bodies larger than this are parsed on a worker thread, not on the replica's event loop.
PARSE_INLINE_BYTES = 64 * 1024
#: ``/predict`` bodies larger than this (about 900 subjects of 8 steps) are answered whole by the replica's large
#: worker, a process of their own: read, parse, predict and write there, so no replica or batch waits on them.
LARGE_BODY_BYTES = 256 * 1024
#: Seconds a client is told to wait (Retry-After) before retrying a 503.
RETRY_AFTER_S = 1
#: Header of one-frame /predict answers: the size of the batch the frame ran in.
BATCH_SIZE_HEADER = "x-pishgu-batch-size"
#: Environment variable that holds the HTTP API's bearer token (optional).
TOKEN_ENV = "PISHGU_API_TOKEN"


class RequestError(InputError):
    """A request the service refuses, with the HTTP status that says why (400, 401, 408, 413, ...)."""

    def __init__(self, message: str, status: int = 400, headers: Optional[Mapping[str, str]] = None) -> None:
        super().__init__(message)
        self.status = status
        self.headers = dict(headers or {})


class ServiceUnavailable(PishguError):
    """The service cannot answer this request now (a part of it was lost and is restarting): 503, retry."""

    status = 503


def _unique_keys(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    """object_pairs_hook: a JSON object whose keys repeat, or cannot be encoded as UTF-8, is refused."""
    out: Dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise RequestError(f"duplicate key {json.dumps(key)} in a JSON object (each id once)")
        try:
            key.encode("utf-8")
        except UnicodeEncodeError:
            raise RequestError(f"key {json.dumps(key)} is not valid Unicode (a lone surrogate)") from None
        out[key] = value
    return out


_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"')
_MISSING = object()  # what _fast_parse cannot vouch for


def _objects_and_keys(document: Any) -> Tuple[int, int]:
    """How many objects are reachable from `document` through objects alone, and how many keys they hold
    (lists are not walked: a positions frame holds thousands of them and no object)."""
    objects = keys = 0
    stack = [document] if type(document) is dict else []
    while stack:
        value = stack.pop()
        objects += 1
        keys += len(value)
        stack.extend(v for v in value.values() if type(v) is dict)
    return objects, keys


def _fast_parse(body: bytes) -> Any:
    """orjson's reading of `body`, where the text shows that it lost nothing: as many objects found (through
    objects) and as many keys kept as the text has '{' and ':' outside its strings, so a repeated key (orjson
    keeps the last) or an object inside a list (not counted) sends the body to the strict reader. _MISSING where
    it cannot tell, or orjson refuses (NaN, huge integers, lone surrogates, deep nesting, another encoding):
    the strict reader decides and words it."""
    if orjson is None:
        return _MISSING
    try:
        document = orjson.loads(body)
    except orjson.JSONDecodeError:
        return _MISSING
    counts = _objects_and_keys(document)
    if counts == (body.count(b"{"), body.count(b":")):  # no '{' or ':' in any string: the text's own
        return document
    structure = _STRINGS.sub(b"", body)  # strings out: what is left of ':' and '{' is the document's own
    if counts == (structure.count(b"{"), structure.count(b":")):
        return document
    return _MISSING


def parse_json(body: bytes) -> Any:
    """The decoded body; RequestError (400) for anything but one strict JSON document. A large body (a positions
    frame, a gateway's cameras) is read by orjson (a third to half the time of the standard reader); anything it
    cannot vouch for by the strict reader."""
    if len(body) > PARSE_INLINE_BYTES:
        document = _fast_parse(body)
        if document is not _MISSING:
            return document
    try:
        return json.loads(body, object_pairs_hook=_unique_keys)
    except RequestError:
        raise
    except RecursionError:
        raise RequestError("the request body is nested too deeply") from None
    except ValueError as e:  # also UnicodeDecodeError: bytes that are not UTF-8
        raise RequestError(f"the request body is not JSON ({e})") from None


class BodyBudget:
    """The request-body bytes a replica holds, against its `limit`. Requests `hold` their share for as long as they
    are being answered (the event loop is the only user: no lock)."""

    def __init__(self, limit: int = MAX_INFLIGHT_BYTES) -> None:
        self.limit, self.used = int(limit), 0

    @contextlib.contextmanager
    def hold(self):
        share = _Share(self)
        try:
            yield share
        finally:
            self.used -= share.bytes


class _Share:
    def __init__(self, budget: BodyBudget) -> None:
        self.budget, self.bytes = budget, 0

    def take(self, n: int) -> None:
        budget = self.budget
        if budget.used + n > budget.limit:
            raise RequestError(f"this replica already holds {budget.used} bytes of request bodies, its limit is "
                               f"{budget.limit}: retry", 503)
        budget.used += n
        self.bytes += n


async def read_body(request: Any, max_bytes: int = MAX_BODY_BYTES, timeout_s: float = BODY_TIMEOUT_S,
                    share: Optional[_Share] = None) -> bytes:
    """The body of a Starlette request, refused with 413 past `max_bytes` (before reading, when
    Content-Length says so), with 408 when it takes longer than `timeout_s` to arrive, and with 503 when
    the replica's `BodyBudget` (`share` of it) is spent: what arrives is counted as it arrives."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise RequestError(f"Content-Length {declared!r} is not a number") from None
        if size > max_bytes:
            raise RequestError(f"the body of {size} bytes exceeds the limit of {max_bytes} bytes", 413)

    async def collect(chunks: AsyncIterator[bytes]) -> bytes:
        parts, total = [], 0
        async for chunk in chunks:
            total += len(chunk)
            if total > max_bytes:
                raise RequestError(f"the body exceeds the limit of {max_bytes} bytes", 413)
            if share is not None:
                share.take(len(chunk))
            parts.append(chunk)
        return b"".join(parts)

    try:
        return await asyncio.wait_for(collect(request.stream()), timeout_s)
    except asyncio.TimeoutError:
        raise RequestError(f"the body did not arrive within {timeout_s:g} s", 408) from None


async def parse_read_body(body: bytes) -> Any:
    """`parse_json` of a body read: inline when small, on a worker thread when large."""
    if len(body) <= PARSE_INLINE_BYTES:
        return parse_json(body)
    # a large document takes tens of milliseconds to parse: not on the loop that serves everyone
    return await asyncio.get_running_loop().run_in_executor(None, parse_json, body)


def api_token(token: Optional[str] = None) -> Optional[str]:
    """The bearer token the API requires: `token`, else the PISHGU_API_TOKEN variable, else None (open)."""
    token = os.environ.get(TOKEN_ENV) if token is None else token
    if token is not None and (not token or len(token) < 16 or not token.isprintable() or " " in token):
        raise PishguError(f"an API token must be at least 16 printable characters without spaces ({TOKEN_ENV})")
    return token or None


def check_token(headers: Mapping[str, str], token: Optional[str]) -> None:
    """RequestError 401 unless the request carries ``Authorization: Bearer <token>`` (when one is set)."""
    if token is None:
        return
    given = headers.get("authorization", "")
    scheme, _, value = given.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
        raise RequestError("missing or wrong bearer token (Authorization: Bearer ...)", 401,
                           {"WWW-Authenticate": "Bearer"})


def error_status(error: BaseException) -> int:
    """HTTP status of a failure: the caller's input 400 (or the RequestError's own), what the model made of it
    422, no memory 503 (retry later, elsewhere), anything else 500."""
    if isinstance(error, (RequestError, ServiceUnavailable)):
        return error.status
    if isinstance(error, InputError):
        return 400
    if isinstance(error, PishguError):
        return 422
    if isinstance(error, MemoryError):
        return 503
    return 500


def error_text(error: BaseException) -> str:
    if isinstance(error, PishguError):
        return str(error)
    return f"internal error ({type(error).__name__}: {str(error)[:200]})"


def _array_as_list(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def to_json_bytes(payload: Any) -> bytes:
    """Compact JSON of an answer (finite numbers only: what the model returns is checked finite; numpy arrays
    as nested lists, float32 in its shortest round-trip form: half the bytes of float64's); orjson where
    installed, and the standard library, which escapes what orjson refuses (a lone surrogate in an id, a
    non-string key, an integer beyond 64 bits), for the rest."""
    if orjson is not None:
        try:
            return orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
        except (TypeError, orjson.JSONEncodeError):
            pass
    return json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_array_as_list).encode()


def error_answer(error: BaseException) -> Tuple[int, Dict[str, Any], Dict[str, str]]:
    """(status, JSON payload, headers) of a failure: its message, and Retry-After on a 503."""
    headers = dict(getattr(error, "headers", None) or {})
    status = error_status(error)
    if status == 503:
        headers["Retry-After"] = str(RETRY_AFTER_S)
    return status, {"error": error_text(error)}, headers


def as_frame(frame: Any, t_in: int) -> Any:
    """A request's frame as the Predictor takes it: an empty positions list as a (0, t_in, 2) frame."""
    return np.zeros((0, t_in, 2)) if isinstance(frame, list) and not frame else frame


def _future_json(result: Any) -> Any:
    """A prediction as the answer writes it: a tracks answer keyed by the ids as strings."""
    if isinstance(result, Mapping):
        return {str(track_id): future for track_id, future in result.items()}
    return result


def predict_payload(model: str, result: Any, many: bool) -> Dict[str, Any]:
    """The answer of a ``POST /predict``: one frame's future, or (`many`) every frame's."""
    if many:
        return {"model": model, "futures": [_future_json(future) for future in result]}
    return {"model": model, "future": _future_json(result)}


def count_subjects(frame: Any) -> int:
    """A frame's subjects: its length (an array, a list of tracks, {id: track}); 0 for what has none (not a frame:
    the Predictor says so)."""
    try:
        return len(frame)
    except TypeError:
        return 0


def check_subjects(frames: List[Any], limit: int) -> int:
    """The subjects of a request's frames; RequestError beyond `limit`."""
    total = sum(count_subjects(frame) for frame in frames)
    if total > limit:
        raise RequestError(f"{total} subjects in one request exceed the limit of {limit}")
    return total


def frames_of(request: Any, t_in: int) -> Tuple[List[Any], bool]:
    """The frames of a ``POST /predict`` document and whether it was the many-frames form:
    ``{"positions": [...]}`` or ``{"tracks": {...}}`` (one frame) or ``{"frames": [frame, ...]}`` with each
    frame a list of subjects (positions) or an object {id: track} (tracks)."""
    keys = {"positions", "tracks", "frames"}
    if not isinstance(request, dict) or len(keys & set(request)) != 1 or len(request) != 1:
        raise RequestError('expected a JSON object with one key, "positions": [[[x, y], ...], ...] (subjects of '
                           f'{t_in} positions, oldest first), "tracks": {{id: [[x, y], ...]}} or "frames": '
                           '[frame, ...] (each frame a positions list or a tracks object)')
    if "frames" in request:
        frames = request["frames"]
        if not isinstance(frames, list):
            raise RequestError(f'"frames" must be a list of frames, got {type(frames).__name__}')
        if len(frames) > MAX_FRAMES:
            raise RequestError(f"{len(frames)} frames in one request exceed the limit of {MAX_FRAMES}")
        for k, frame in enumerate(frames):
            if not isinstance(frame, (list, dict)):
                raise RequestError(f"frame {k} must be a list of subjects or an object {{id: track}}, got "
                                   f"{type(frame).__name__}")
        return frames, True
    if "tracks" in request:
        if not isinstance(request["tracks"], dict):
            raise RequestError(f'"tracks" must be an object {{id: [[x, y], ...]}}, got '
                               f'{type(request["tracks"]).__name__}')
        return [request["tracks"]], False
    if not isinstance(request["positions"], list):
        raise RequestError(f'"positions" must be a list of subjects, got {type(request["positions"]).__name__}')
    return [request["positions"]], False
