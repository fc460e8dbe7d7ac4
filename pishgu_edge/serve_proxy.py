"""What runs inside Ray Serve's HTTP proxy, before a request is routed to any replica (`pishgu_edge.serve`).

Two pure-ASGI middlewares, installed through Ray's proxy callback (`PROXY_CALLBACK_ENV`, which
`pishgu_edge.cli.serve.local_ray_environment` sets; on a cluster, set it where ``ray start`` runs):

- `ClientLimit`: at most ``PISHGU_MAX_REQUESTS_PER_CLIENT`` requests (default 32) in flight per client address;
  beyond, 429 with ``Retry-After``, before the body is read and after a pause of about that long (an idle
  wait: a client that retries at once would otherwise keep the proxy busy refusing it). One host opening
  hundreds of connections then takes its share of the replicas, not every queue slot ahead of everyone else.
  Behind a reverse proxy every client has the proxy's address: set ``PISHGU_CLIENT_HEADER`` to the header it
  writes the client's address into (``X-Forwarded-For``, ``X-Real-IP``), or turn the limit off with 0.
- `JsonErrors`: Ray's own answers that are not JSON (the proxy's backpressure 503, timeouts) become JSON with the
  same status, except a 500, which becomes 503 with ``Retry-After``, as does no answer at all or an exception out
  of Ray's proxy before any answer (a replica lost mid-request: Ray's proxy returns without a word, and uvicorn
  would answer a plain-text 500): our replicas answer every failure of their own in JSON, so these mean the
  request was lost with a part of the service and may be retried.
"""
import asyncio
import json
import os
from typing import Any, Awaitable, Callable, Dict, Iterable, List, Optional, Tuple

#: Ray Serve reads this variable in its proxy: an import path of a function returning Starlette middlewares.
PROXY_CALLBACK_ENV = "RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH"
PROXY_CALLBACK = "pishgu_edge.serve_proxy:proxy_middlewares"
MAX_PER_CLIENT_ENV = "PISHGU_MAX_REQUESTS_PER_CLIENT"
CLIENT_HEADER_ENV = "PISHGU_CLIENT_HEADER"
#: Requests one client address may have in flight at once: a gateway needs one, a client's keep-alive pool a few
#: dozen; well below what the replicas hold (2 x 64 at once, 64 more waiting at the proxy), so that one host's
#: share cannot put more than a few hundred milliseconds of work ahead of everyone else (benchmarks/attacks.py).
DEFAULT_MAX_PER_CLIENT = 32
RETRY_AFTER_S = 1
#: How long a refused request waits for its 429: about what Retry-After asks of a well-behaved client.
REFUSAL_PAUSE_S = 1.0

Send = Callable[[Dict[str, Any]], Awaitable[None]]
Headers = Iterable[Tuple[bytes, bytes]]


async def send_json(send: Send, status: int, message: str, headers: Headers = ()) -> None:
    body = json.dumps({"error": message}).encode()
    kept = [(k, v) for k, v in headers if k.lower() not in (b"content-type", b"content-length", b"transfer-encoding")]
    if status in (429, 503) and not any(k.lower() == b"retry-after" for k, _ in kept):
        kept.append((b"retry-after", str(RETRY_AFTER_S).encode()))
    await send({"type": "http.response.start", "status": status,
                "headers": kept + [(b"content-type", b"application/json"),
                                   (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class ClientLimit:
    """At most `limit` requests in flight per client (its address, or the first value of `header`); 0: no limit.
    The proxy's event loop is the only user of the counts: no lock."""

    def __init__(self, app: Any, limit: int = DEFAULT_MAX_PER_CLIENT, header: Optional[str] = None) -> None:
        self.app, self.limit = app, int(limit)
        self.header = header.strip().lower().encode("latin-1") if header else None
        self.in_flight: Dict[str, int] = {}

    def client(self, scope: Dict[str, Any]) -> str:
        if self.header is not None:
            for key, value in scope.get("headers", ()):
                if key == self.header:
                    return value.split(b",")[0].strip().decode("latin-1")
        address = scope.get("client")
        return str(address[0]) if address else ""

    async def __call__(self, scope: Dict[str, Any], receive: Any, send: Send) -> None:
        if scope["type"] != "http" or self.limit <= 0:
            return await self.app(scope, receive, send)
        client = self.client(scope)
        count = self.in_flight.get(client, 0)
        if count >= self.limit:
            await asyncio.sleep(REFUSAL_PAUSE_S)
            return await send_json(send, 429, f"this client already has {count} requests in flight, the limit is "
                                              f"{self.limit} ({MAX_PER_CLIENT_ENV}): retry")
        self.in_flight[client] = count + 1
        done = False

        def release() -> None:
            nonlocal done
            if not done:
                done = True
                left = self.in_flight[client] - 1
                if left:
                    self.in_flight[client] = left
                else:
                    del self.in_flight[client]

        async def send_then_release(message: Dict[str, Any]) -> None:
            # answered = no longer in flight, before the client can see the answer and send its next request
            # (Ray's proxy still logs and counts after that; a client with `limit` connections must not be refused)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                release()
            await send(message)

        try:
            await self.app(scope, receive, send_then_release)
        finally:
            release()


def _is_json(headers: Headers) -> bool:
    return any(k.lower() == b"content-type" and v.split(b";")[0].strip().lower() == b"application/json"
               for k, v in headers)


class JsonErrors:
    """Error answers that are not JSON (Ray's own) rewritten as JSON; a plain-text 500 as a 503 to retry."""

    KEEP_BYTES = 300  # of Ray's text, quoted in the JSON message

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Dict[str, Any], receive: Any, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        held: Dict[str, Any] = {}
        started: List[bool] = []

        async def rewrite(message: Dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                started.append(True)
                if message["status"] >= 400 and not _is_json(message.get("headers", ())):
                    held.update(status=message["status"], headers=list(message.get("headers", ())), text=b"")
                    return
            if message["type"] == "http.response.body" and held:
                held["text"] = (held["text"] + message.get("body", b""))[:self.KEEP_BYTES]
                if message.get("more_body", False):
                    return
                text = held["text"].decode("utf-8", "replace").strip()
                if held["status"] == 500:
                    return await send_json(send, 503, f"the request was lost with a part of the service that is "
                                                      f"restarting ({text}): retry", held["headers"])
                return await send_json(send, held["status"], text, held["headers"])
            await send(message)

        try:
            await self.app(scope, receive, rewrite)
        except Exception as e:  # uvicorn would answer a plain-text 500 for it; a cancellation passes through
            if started:
                raise  # the answer has begun: nothing to rewrite
            await send_json(send, 503, f"the request was lost with a part of the service that is restarting "
                                       f"({type(e).__name__}: {str(e)[:200]}): retry")
            return
        if not started:  # Ray's proxy gives up on a request lost with its replica without a word; uvicorn
            # would then answer a plain-text 500
            await send_json(send, 503, "the request was lost with a part of the service that is restarting "
                                       "(no answer from its replica): retry")


def proxy_middlewares() -> List[Any]:
    """Ray's proxy callback: `JsonErrors` inside, `ClientLimit` outermost (a refusal costs the least there)."""
    from starlette.middleware import Middleware

    limit = os.environ.get(MAX_PER_CLIENT_ENV, str(DEFAULT_MAX_PER_CLIENT))
    try:
        limit_value = int(limit)
    except ValueError:
        raise ValueError(f"{MAX_PER_CLIENT_ENV}={limit!r} is not a whole number (0: no limit)") from None
    return [Middleware(JsonErrors), Middleware(ClientLimit, limit=limit_value,
                                               header=os.environ.get(CLIENT_HEADER_ENV) or None)]
