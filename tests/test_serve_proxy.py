"""The middlewares that run in Ray Serve's HTTP proxy (`pishgu_edge.serve_proxy`), driven as plain ASGI apps.

The real proxy loading them is tested in tests/test_serve_exposed.py (per-client limit, JSON for Ray's own
answers) and by the attacks benchmark.
"""
import asyncio
import json

import pytest

from pishgu_edge import serve_proxy
from pishgu_edge.serve_proxy import ClientLimit, JsonErrors


def scope(client="10.0.0.1", headers=()):
    return {"type": "http", "method": "POST", "path": "/predict", "client": (client, 5000), "headers": list(headers)}


async def collect(app, request_scope):
    sent = []

    async def receive():
        return {"type": "http.request", "body": b"{}", "more_body": False}

    async def send(message):
        sent.append(message)

    await app(request_scope, receive, send)
    return sent


def answer(sent):
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], {k.decode().lower(): v.decode() for k, v in start["headers"]}, body


def plain(status, text, more=False):
    """An ASGI app that answers like Ray's proxy does on its own: plain text, optionally in two chunks."""
    async def app(request_scope, receive, send):
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"text/plain; charset=utf-8"), (b"x-request-id", b"abc"),
                                (b"transfer-encoding", b"chunked")]})
        if more:
            await send({"type": "http.response.body", "body": text[:5].encode(), "more_body": True})
            await send({"type": "http.response.body", "body": text[5:].encode()})
        else:
            await send({"type": "http.response.body", "body": text.encode()})
    return app


def test_plain_text_500_becomes_json_503_to_retry_and_other_errors_json_with_their_status():
    status, headers, body = answer(asyncio.run(collect(JsonErrors(plain(500, "Internal Server Error", True)),
                                                       scope())))
    assert status == 503 and headers["retry-after"] == "1" and headers["content-type"] == "application/json"
    assert "Internal Server Error" in json.loads(body)["error"] and headers["x-request-id"] == "abc"
    assert int(headers["content-length"]) == len(body) and "transfer-encoding" not in headers
    status, headers, body = answer(asyncio.run(collect(JsonErrors(plain(408, "Request timed out")), scope())))
    assert status == 408 and json.loads(body) == {"error": "Request timed out"} and "retry-after" not in headers


def test_json_answers_and_successes_pass_untouched():
    async def ours(request_scope, receive, send):
        await send({"type": "http.response.start", "status": 500, "headers": [(b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": b'{"error": "internal error (X: y)"}'})
    assert answer(asyncio.run(collect(JsonErrors(ours), scope())))[0] == 500
    status, _, body = answer(asyncio.run(collect(JsonErrors(plain(200, "fine")), scope())))
    assert (status, body) == (200, b"fine")


def test_a_client_past_its_limit_waits_then_gets_json_429_others_pass(monkeypatch):
    monkeypatch.setattr(serve_proxy, "REFUSAL_PAUSE_S", 0.05)
    release = None

    async def slow(request_scope, receive, send):
        await release.wait()
        await plain(200, "ok")(request_scope, receive, send)

    async def run():
        nonlocal release
        release = asyncio.Event()
        app = ClientLimit(slow, limit=2)
        held = [asyncio.ensure_future(collect(app, scope("10.0.0.1"))) for _ in range(2)]
        await asyncio.sleep(0.01)
        assert app.in_flight == {"10.0.0.1": 2}
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        refused = await collect(app, scope("10.0.0.1"))
        waited = loop.time() - t0
        other = asyncio.ensure_future(collect(app, scope("10.0.0.2")))  # another client is not refused
        await asyncio.sleep(0.01)
        assert app.in_flight == {"10.0.0.1": 2, "10.0.0.2": 1}
        release.set()
        done = await asyncio.gather(*held, other)
        assert app.in_flight == {}  # every count returned, none left behind
        return refused, waited, done

    refused, waited, done = asyncio.run(run())
    status, headers, body = answer(refused)
    assert status == 429 and headers["retry-after"] == "1" and "limit is 2" in json.loads(body)["error"]
    assert waited >= 0.04
    assert [answer(sent)[0] for sent in done] == [200, 200, 200]


def test_the_client_header_keys_the_limit_behind_a_reverse_proxy_and_0_turns_it_off(monkeypatch):
    app = ClientLimit(plain(200, "ok"), limit=1, header="X-Forwarded-For")
    assert app.client(scope("10.0.0.9", [(b"x-forwarded-for", b"203.0.113.7, 10.0.0.9")])) == "203.0.113.7"
    assert app.client(scope("10.0.0.9")) == "10.0.0.9"  # no header: the address
    off = ClientLimit(plain(200, "ok"), limit=0)
    assert answer(asyncio.run(collect(off, scope())))[0] == 200 and off.in_flight == {}
    monkeypatch.setenv(serve_proxy.MAX_PER_CLIENT_ENV, "many")
    with pytest.raises(ValueError, match="PISHGU_MAX_REQUESTS_PER_CLIENT='many' is not a whole number"):
        serve_proxy.proxy_middlewares()


def test_the_callback_gives_ray_its_middlewares_outermost_last(monkeypatch):
    pytest.importorskip("starlette")
    monkeypatch.setenv(serve_proxy.MAX_PER_CLIENT_ENV, "7")
    monkeypatch.setenv(serve_proxy.CLIENT_HEADER_ENV, "X-Real-IP")
    inner, outer = serve_proxy.proxy_middlewares()
    assert inner.cls is JsonErrors and outer.cls is ClientLimit
    assert outer.kwargs == {"limit": 7, "header": "X-Real-IP"}


def test_a_request_stops_counting_once_answered_not_when_the_proxy_is_done_with_it():
    """Ray's proxy logs and counts after the answer has left; by then the client may have sent its next request
    on the same connection, which must not find its previous one still counted."""
    async def run():
        after_answer = asyncio.Event()
        seen = []

        async def answers_then_lingers(request_scope, receive, send):
            await plain(200, "ok")(request_scope, receive, send)
            seen.append(dict(app.in_flight))
            if len(seen) == 1:
                await after_answer.wait()

        app = ClientLimit(answers_then_lingers, limit=1)
        task = asyncio.ensure_future(collect(app, scope()))
        await asyncio.sleep(0.01)
        second = await asyncio.wait_for(collect(app, scope()), 0.5)  # the next request, while the first lingers
        after_answer.set()
        first = await task
        return seen, app.in_flight, first, second

    seen, left, first, second = asyncio.run(run())
    assert seen[0] == {} and left == {}
    assert answer(first)[0] == 200 and answer(second)[0] == 200


def test_an_exception_out_of_the_proxy_before_any_answer_is_a_json_503():
    async def lost(request_scope, receive, send):
        raise RuntimeError("replica died")

    status, headers, body = answer(asyncio.run(collect(JsonErrors(lost), scope())))
    assert status == 503 and headers["retry-after"] == "1" and "RuntimeError: replica died" in json.loads(body)["error"]

    async def midway(request_scope, receive, send):
        await send({"type": "http.response.start", "status": 200, "headers": []})
        raise RuntimeError("after the start")

    with pytest.raises(RuntimeError, match="after the start"):  # uvicorn closes the connection: nothing to rewrite
        asyncio.run(collect(JsonErrors(midway), scope()))


def test_no_answer_at_all_is_a_json_503():
    """What Ray 2.61's proxy does with a request whose replica died: it returns without sending anything."""
    async def silent(request_scope, receive, send):
        return None

    status, headers, body = answer(asyncio.run(collect(JsonErrors(silent), scope())))
    assert status == 503 and headers["retry-after"] == "1" and "no answer from its replica" in json.loads(body)["error"]
