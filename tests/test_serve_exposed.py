"""Issue 19: the service as one would expose it. Request limits and strict JSON (no Ray), server-side camera
streams (`CameraShard` alone, then through Ray), many frames per request, the bearer token, the slow-client
attack, the bounded queue, and Ray itself on loopback with token authentication.

Loopback only (127.0.0.1); every request has a timeout; every load is bounded in time.
"""
import asyncio
import http.client
import json
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pishgu_edge import InputError, Predictor, get_domain
from pishgu_edge.cli.serve import local_ray_environment
from pishgu_edge.timing import synthetic_frames

local_ray_environment(os.environ)  # before Ray is imported: token auth on, loopback only
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
MODEL = "eth"
TIMEOUT = 20.0
TOKEN = "test-token-0123456789abcdef"


def walking(cameras: int, pedestrians: int, steps: int, seed: int = 0):
    """Detections of pedestrians walking at 1-1.6 m/s, sampled at 2.5 Hz: [(t, {camera: {track: [x, y]}})]."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-20, 20, (cameras, pedestrians, 2))
    angle = rng.uniform(0, 2 * np.pi, (cameras, pedestrians))
    speed = rng.uniform(1.0, 1.6, (cameras, pedestrians))
    velocity = np.stack([np.cos(angle), np.sin(angle)], -1) * speed[..., None]
    out = []
    for k in range(steps):
        t = 100.0 + k * 0.4
        xy = start + velocity * (k * 0.4) + rng.normal(0, 0.02, start.shape)
        out.append((t, {f"cam-{c}": {f"p{p}": xy[c, p].tolist() for p in range(pedestrians)}
                        for c in range(cameras)}))
    return out


def local_streams(predictor, names):
    return {name: predictor.stream(max_tracks=256) for name in names}


def assert_same_as_local(answer, result):
    assert "error" not in answer, answer
    assert sorted(answer["predictions"]) == sorted(map(str, result.ids))
    for track_id, future in answer["predictions"].items():
        np.testing.assert_allclose(np.asarray(future), result[track_id], rtol=0, atol=1e-5)
    assert answer["time"] == pytest.approx(result.time)


@pytest.fixture(scope="module")
def predictor():
    return Predictor(MODEL)


# --------------------------------------------------------------------------------------------
# Without Ray
# --------------------------------------------------------------------------------------------
def test_strict_json_refuses_what_json_lets_through():
    from pishgu_edge.serve_limits import RequestError, frames_of, parse_json, to_json_bytes

    for body, message in ((b'{"tracks": {"1": [], "1": []}}', "duplicate key"),
                          (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
                          (b'{"tracks": {"\\ud800": []}}', "not valid Unicode"),
                          (b"\xff\xfe", "not JSON"), (b'{"a": NaN', "not JSON")):
        with pytest.raises(RequestError, match=message) as info:
            parse_json(body)
        assert info.value.status == 400
    assert json.loads(to_json_bytes({"error": "\ud800"})) == {"error": "\ud800"}  # never fails to encode
    answer = {"predictions": {"ped é": np.random.default_rng(0).normal(0, 1e3, (12, 2)).tolist()}, "time": 0.1,
              "new_stream": False, "coasting": [], 7: 2 ** 70}  # a non-string key and a big int: the fallback
    assert json.loads(to_json_bytes(answer)) == json.loads(json.dumps(answer))  # floats round-trip exactly
    # arrays are written as lists, float32 in its shortest form that parses back to the same float32, by
    # orjson and by the standard library's fallback (a lone surrogate forces it) alike
    future = np.random.default_rng(1).normal(0, 1e3, (12, 2)).astype(np.float32)
    for key in ("ped", "\ud800"):
        text = to_json_bytes({"predictions": {key: future}, "times": np.arange(3.0)})
        back = json.loads(text)
        assert np.array_equal(np.asarray(back["predictions"][key], np.float32), future)
        assert back["times"] == [0.0, 1.0, 2.0]
    assert frames_of({"frames": [[], {}]}, 8) == ([[], {}], True)
    with pytest.raises(RequestError, match="frame 1 must be"):
        frames_of({"frames": [[], 3]}, 8)


def test_large_bodies_read_fast_and_just_as_strictly():
    """Bodies past PARSE_INLINE_BYTES go through orjson: the same document as the standard reader, and every
    refusal (or NaN, which the standard reader takes) exactly as before, nested objects (camera bodies) included."""
    from pishgu_edge.serve_limits import PARSE_INLINE_BYTES, RequestError, parse_json

    rng = np.random.default_rng(9)
    frame = (rng.normal(0, 100, (2000, 8, 2))).tolist()
    body = json.dumps({"positions": frame}).encode()
    assert len(body) > PARSE_INLINE_BYTES and parse_json(body) == json.loads(body)
    pad = b" " * PARSE_INLINE_BYTES  # whitespace: the same document, now large
    tricky = b'{"positions": [[[1, 2]]], "note": "a : { b \\" : {"}' + pad
    assert parse_json(tricky) == json.loads(tricky)  # ':' and '{' inside strings are not the document's
    assert parse_json(b"[" + b"1.5, " * 20000 + b"2]") == [1.5] * 20000 + [2]
    cameras = {f"site:{c}": {"time": 1.5, "detections": {f"{c}{{{k}": [k, -k] for k in range(20)}} for c in range(300)}
    for document in (cameras, {"frames": [{"x": [1]}, {"y": {"z": [2]}}], "pad": "p" * PARSE_INLINE_BYTES}):
        body = json.dumps({"cameras": document}).encode()
        assert len(body) > PARSE_INLINE_BYTES and parse_json(body) == json.loads(body)
    for body, message in ((b'{"positions": [], "positions": [[1]]}' + pad, "duplicate key"),
                          (b'{"tracks": {"1": [], "1": []}}' + pad, "duplicate key"),
                          (b'{"tracks": {"\\ud800": []}}' + pad, "not valid Unicode"),
                          (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
                          (b'{"a": [1, 2' + pad, "not JSON"),
                          (b'{"cameras": {"c:1": {"time": 1, "detections": {"7": [0, 0], "7": [1, 1]}}}}' + pad,
                           "duplicate key"),  # deep inside, with ':' in an id
                          (b'{"frames": [{"a": 1, "a": 2}]}' + pad, "duplicate key")):  # an object in a list
        with pytest.raises(RequestError, match=message):
            parse_json(body)
    nan = parse_json(b'{"positions": [[[NaN, 1.0]]]}' + pad)  # taken, as before: the Predictor names it
    assert math.isnan(nan["positions"][0][0][0])


def test_body_limits_and_token_check():
    from pishgu_edge.serve_limits import BodyBudget, RequestError, check_token, read_body

    class Fake:
        def __init__(self, headers, chunks, delay=0.0):
            self.headers, self._chunks, self._delay = headers, chunks, delay

        async def stream(self):
            for chunk in self._chunks:
                await asyncio.sleep(self._delay)
                yield chunk

    assert asyncio.run(read_body(Fake({}, [b"ab", b"c"]), 10, 1.0)) == b"abc"
    for request, status in ((Fake({"content-length": "11"}, []), 413), (Fake({}, [b"x" * 6] * 2), 413),
                            (Fake({}, [b"x"] * 5, delay=0.1), 408), (Fake({"content-length": "x"}, []), 400)):
        with pytest.raises(RequestError) as info:
            asyncio.run(read_body(request, 10, 0.25))
        assert info.value.status == status
    # a replica's body budget: what arrives is counted, a request past the budget gets 503, a finished one
    # gives its share back (also when it failed)
    budget = BodyBudget(10)
    with budget.hold() as first:
        assert asyncio.run(read_body(Fake({}, [b"x" * 6]), 10, 1.0, first)) == b"x" * 6 and budget.used == 6
        with budget.hold() as second, pytest.raises(RequestError) as info:
            asyncio.run(read_body(Fake({}, [b"y" * 3, b"y" * 3]), 10, 1.0, second))
        assert info.value.status == 503 and "holds 9 bytes" in str(info.value) and budget.used == 6
    assert budget.used == 0
    with budget.hold() as again:
        assert asyncio.run(read_body(Fake({}, [b"z" * 10]), 10, 1.0, again)) == b"z" * 10
    assert budget.used == 0
    check_token({}, None)
    check_token({"authorization": f"Bearer {TOKEN}"}, TOKEN)
    for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": TOKEN}):
        with pytest.raises(RequestError) as info:
            check_token(headers, TOKEN)
        assert info.value.status == 401 and info.value.headers == {"WWW-Authenticate": "Bearer"}


def test_one_failing_frame_of_any_kind_fails_alone(predictor):
    """The batch runner: a MemoryError (or any exception) in one frame answers that frame only."""
    from pishgu_edge.serve_limits import error_status
    from pishgu_edge.serve_worker import ModelWorker

    class Flaky:
        spec = predictor.spec

        def predict_frames(self, frames):
            raise MemoryError("no room for the batch")

        def predict(self, frame):
            if len(frame) == 3:
                raise MemoryError("no room")
            if len(frame) == 4:
                raise KeyError("odd")
            return predictor.predict(frame)

    worker = ModelWorker.__new__(ModelWorker)
    worker.predictor = Flaky()
    frames = synthetic_frames(get_domain("pedestrian"), [2, 3, 4, 5], np.random.default_rng(1))
    outcomes = worker.outcomes(frames)
    assert [error_status(e) if e is not None else 200 for _, e, _ in outcomes] == [200, 503, 500, 200]
    np.testing.assert_array_equal(outcomes[3][0], predictor.predict(frames[3]))


def test_the_large_worker_answers_a_body_as_the_replica_would(predictor):
    """LargeWorker.answer_body (no Ray): a whole /predict body read, predicted and written in the worker, with the
    replica's reader, checks and words; any failure a JSON answer of its own status."""
    from pishgu_edge.serve_limits import RequestError, parse_json
    from pishgu_edge.serve_worker import LargeWorker

    worker = LargeWorker.__new__(LargeWorker)
    worker.predictor, worker.max_subjects = predictor, 50
    frames = synthetic_frames(get_domain("pedestrian"), [6, 3], np.random.default_rng(4))
    status, body, headers = worker.answer_body(json.dumps({"positions": frames[0].tolist()}).encode())
    answer = json.loads(body)
    assert status == 200 and answer["model"] == predictor.spec.name and headers == {"x-pishgu-batch-size": "1"}
    np.testing.assert_allclose(answer["future"], predictor.predict(frames[0]), atol=1e-5)
    status, body, _ = worker.answer_body(json.dumps(
        {"frames": [frames[1].tolist(), {"a": frames[0][0].tolist()}, []]}).encode())
    futures = json.loads(body)["futures"]
    assert status == 200 and len(futures) == 3 and futures[2] == [] and set(futures[1]) == {"a"}
    np.testing.assert_allclose(futures[0], predictor.predict(frames[1]), atol=1e-5)
    duplicate = b'{"positions": [], "positions": []}'
    with pytest.raises(RequestError) as refused:
        parse_json(duplicate)
    for bad, code, words in ((duplicate, 400, str(refused.value)),
                             (json.dumps({"positions": np.zeros((51, 8, 2)).tolist()}).encode(), 400,
                              "51 subjects in one request exceed the limit of 50"),
                             (json.dumps({"positions": (frames[0] * np.nan).tolist()}).encode(), 400, "NaN")):
        status, body, headers = worker.answer_body(bad)
        assert status == code and words in json.loads(body)["error"], (status, body)

    class OutOfMemory:
        spec = predictor.spec

        def predict_frames(self, frames, errors="raise"):
            raise MemoryError("no room")

        predict = predict_frames

    worker.predictor = OutOfMemory()
    status, body, headers = worker.answer_body(json.dumps({"positions": frames[0].tolist()}).encode())
    assert status == 503 and headers == {"Retry-After": "1"} and "MemoryError" in json.loads(body)["error"]


def test_camera_shard_equals_local_streams_and_announces_lost_state(predictor):
    from pishgu_edge.serve_limits import to_json_bytes
    from pishgu_edge.serve_streams import CameraShard

    shard = CameraShard(MODEL, max_cameras=4, idle_s=3600.0)
    updates = walking(cameras=3, pedestrians=5, steps=12)
    local = local_streams(predictor, updates[0][1])
    predicted = 0
    for k, (t, cameras) in enumerate(updates):
        answers = shard.update({c: (t, d) for c, d in cameras.items()})
        for camera, detections in cameras.items():
            assert answers[camera]["new_stream"] is (k == 0)
            assert_same_as_local(answers[camera], local[camera].update(t, detections))
            predicted += len(answers[camera]["predictions"])
    assert predicted == 3 * 5 * (12 - 7)  # full windows from the 8th step on
    # one camera's bad update fails alone; the shard is full for a 5th and 6th camera
    t = updates[-1][0] + 0.4
    answers = shard.update({"cam-0": (t - 10, {}), "cam-1": (t, {"p0": [0.0, float("nan")]}), "new-1": (t, {}),
                            "new-2": (t, {}), "cam-2": (t, {})})
    assert answers["cam-0"]["status"] == 400 and "not after" in answers["cam-0"]["error"]
    assert answers["cam-1"]["status"] == 400 and answers["new-1"]["new_stream"] is True
    assert answers["new-2"]["status"] == 503 and "4 cameras" in answers["new-2"]["error"]
    assert "error" not in answers["cam-2"]
    # idle eviction: the camera's next update starts a new stream and says so
    shard.idle_s = 1e-3
    time.sleep(0.01)
    assert shard.update({"cam-0": (t + 1.0, {})})["cam-0"]["new_stream"] is True
    assert shard.stats()["cameras"] == 1
    # the encoded answers (what crosses from a shard actor to the replica) are the same answers
    one, two = CameraShard(MODEL), CameraShard(MODEL)
    for t, cameras in updates[:-1]:
        one.update({c: (t, d) for c, d in cameras.items()})
        two.update({c: (t, d) for c, d in cameras.items()}, encoded=True)
    t, cameras = updates[-1]
    plain = one.update({c: (t, d) for c, d in cameras.items()})
    encoded = two.update({c: (t, d) for c, d in cameras.items()}, encoded=True)
    assert all(plain[c]["predictions"] for c in cameras)
    assert {c: json.loads(a) for c, a in encoded.items()} == json.loads(to_json_bytes(plain))



def test_a_shards_answers_are_written_as_one_answer_at_a_time_would_be(predictor):
    """`encode_answers` writes each camera's answer byte for byte as `to_json_bytes(stream_answer(...))` does: int and
    text ids, no prediction, coasting and restarted tracks, a camera whose tracks change, an id orjson refuses."""
    from pishgu_edge.serve_limits import to_json_bytes
    from pishgu_edge.serve_streams import _Camera, encode_answers, stream_answer
    from pishgu_edge.stream_result import StreamResult
    from pishgu_edge.tracks import SlotPool

    rng = np.random.default_rng(0)
    pool = SlotPool()
    cameras = [_Camera({}, predictor, pool) for _ in range(5)]

    def result(ids, coasting=None, restarted=(), t=1000.4):
        n = len(ids)
        return StreamResult(t, tuple(ids), t + np.arange(1, 13) / 2.5,
                            rng.uniform(-3e3, 3e3, (n, 12, 2)).astype(np.float32), np.full(n, 8), coasting=coasting,
                            age=None if coasting is None else np.zeros(n), restarted=restarted)

    for ids in (["a", 7, "c"], ["a", 7, "d", "e"]):  # the second round: one camera's tracks changed
        items = [(cameras[0], result(ids), False), (cameras[1], result([]), True),
                 (cameras[2], result(["x", "\ud800"], restarted=("x",)), False),
                 (cameras[3], result(["q", "r"], coasting=np.array([True, False])), True),
                 (cameras[4], result(["z"], t=17.25), False)]
        want = [to_json_bytes(stream_answer(r, new, camera.ids_as_text(r.ids))) for camera, r, new in items]
        assert encode_answers(items) == want
        assert json.loads(want[0])["predictions"].keys() == {str(i) for i in ids}

# --------------------------------------------------------------------------------------------
# On a Ray instance of this module's own
# --------------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def call(port, method, path, body=None, token=TOKEN, timeout=TIMEOUT, headers=None):
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        data = body if body is None or isinstance(body, bytes) else json.dumps(body).encode()
        sent = {"Content-Type": "application/json"}
        if token:
            sent["Authorization"] = f"Bearer {token}"
        connection.request(method, path, data, dict(sent, **(headers or {})))
        response = connection.getresponse()
        raw = response.read()
        headers = {k.lower(): v for k, v in response.getheaders()}
        # every answer is JSON: the deployment's, and Ray's own (backpressure 503) through the proxy middleware
        assert headers.get("content-type") == "application/json", (response.status, headers, raw[:200])
        return response.status, json.loads(raw), headers
    finally:
        connection.close()


@pytest.fixture(scope="module")
def service():
    """One replica behind a token, batches of 16, 2 s body deadline, at most 64 ongoing and 8 queued."""
    pytest.importorskip("ray")
    import ray
    from ray import serve

    from pishgu_edge.serve import build

    context = ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20,
                       log_to_driver=False, configure_logging=False)
    port = free_port()
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port, "request_timeout_s": 30})
        handle = serve.run(build(MODEL, replicas=1, max_batch_size=16, batch_wait_ms=5.0, num_cpus=0.25,
                                 api_token=TOKEN, body_timeout_s=2.0, max_ongoing_requests=64, max_queued_requests=8,
                                 stream_shards=2), name="pishgu", route_prefix="/")
        yield port, handle, context
    finally:
        serve.shutdown()
        ray.shutdown()


def test_every_answer_is_json_and_the_limits_hold(service, predictor):
    port, _, _ = service
    frame = synthetic_frames(get_domain("pedestrian"), [4], np.random.default_rng(2))[0]
    assert call(port, "GET", "/healthz", token=None)[0] == 200  # open for load balancers
    for path, method in (("/model", "GET"), ("/predict", "POST"), ("/streams", "POST")):
        status, answer, headers = call(port, method, path, {"positions": frame.tolist()}, token=None)
        assert status == 401 and "bearer token" in answer["error"] and headers["www-authenticate"] == "Bearer"
    assert call(port, "POST", "/predict", {"positions": frame.tolist()}, token="x" * 20)[0] == 401
    status, answer, _ = call(port, "POST", "/predict", {"positions": frame.tolist()})
    assert status == 200
    np.testing.assert_allclose(answer["future"], predictor.predict(frame), atol=1e-6)
    many = {"positions": [[[0.0, 0.0]] * 8] * 20_001}
    for body, status, message in (
            (b'{"tracks": {"a": [[0, 0]], "a": [[1, 1]]}}', 400, "duplicate key"),
            (b"[" * 5000 + b"]" * 5000, 400, "nested too deeply"),
            (b'{"tracks": {"\\ud800": [[0.0, 0.0]]}}', 400, "not valid Unicode"),
            (json.dumps(many).encode(), 400, "20001 subjects in one request exceed the limit of 20000"),
            (b'{"cameras": {"c": {"time": true, "detections": {}}}}', 400, "finite number")):
        got, answer, _ = call(port, "POST", "/streams" if b"cameras" in body else "/predict", body)
        assert (got, message in answer["error"]) == (status, True), answer
    # a huge Content-Length is refused before a byte of the body is read
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
    try:
        connection.putrequest("POST", "/predict")
        for key, value in (("Content-Length", str(10**9)), ("Authorization", f"Bearer {TOKEN}")):
            connection.putheader(key, value)
        connection.endheaders()
        response = connection.getresponse()
        assert response.status == 413 and "exceeds the limit" in json.loads(response.read())["error"]
    finally:
        connection.close()


def test_many_frames_per_request(service, predictor):
    port, handle, _ = service
    frames = synthetic_frames(get_domain("pedestrian"), [8] * 63 + [0], np.random.default_rng(3))
    tracks = {"a": frames[0][0], "b": frames[0][1]}
    body = {"frames": [f.tolist() for f in frames] + [{k: v.tolist() for k, v in tracks.items()}]}
    status, answer, _ = call(port, "POST", "/predict", body)
    assert status == 200 and len(answer["futures"]) == 65
    for got, frame in zip(answer["futures"], frames):
        np.testing.assert_allclose(np.asarray(got).reshape(-1, 12, 2), predictor.predict(frame), atol=1e-5)
    assert sorted(answer["futures"][-1]) == ["a", "b"]
    got = handle.predict_many.remote(frames[:5]).result(timeout_s=TIMEOUT)
    assert len(got) == 5 and all(np.allclose(g, predictor.predict(f), atol=1e-5) for g, f in zip(got, frames))
    status, answer, _ = call(port, "POST", "/predict", {"frames": [frames[0].tolist(), [[[0.0, 0.0]] * 3]]})
    assert status == 400 and answer["error"].startswith("frame 1: ")
    with pytest.raises(InputError, match="frame 1: "):
        handle.predict_many.remote([frames[0], np.zeros((2, 3, 2))]).result(timeout_s=TIMEOUT)


def test_a_large_request_does_not_hold_up_small_ones(service, predictor):
    """A 20,000-subject frame (about a second of model time) runs in the replica's large worker (its own process):
    small frames sent after it are answered while it is still computing, and both are right (the large one to
    float32 rounding)."""
    port, handle, _ = service
    dom = get_domain("pedestrian")
    large = synthetic_frames(dom, [20_000], np.random.default_rng(8))[0]
    small = synthetic_frames(dom, [8], np.random.default_rng(9))[0]
    done = {}

    def send_large():
        status, answer, _ = call(port, "POST", "/predict", {"positions": large.tolist()})
        done["large"] = (time.perf_counter(), status, answer)

    thread = threading.Thread(target=send_large)
    thread.start()
    time.sleep(0.3)  # the large body is being parsed or predicted
    small_done = []
    while thread.is_alive() and len(small_done) < 20:
        status, answer, _ = call(port, "POST", "/predict", {"positions": small.tolist()})
        assert status == 200
        np.testing.assert_allclose(answer["future"], predictor.predict(small), atol=1e-5)
        small_done.append(time.perf_counter())
    thread.join(TIMEOUT)
    finished, status, answer = done["large"]
    assert status == 200
    np.testing.assert_allclose(answer["future"], predictor.predict(large), atol=1e-4)
    print(f"\n[serve] {sum(t < finished for t in small_done)} small answers while the large frame computed")
    assert sum(t < finished for t in small_done) >= 3
    # the handle routes a large frame the same way, and answers it the same
    np.testing.assert_allclose(handle.predict.remote(large).result(timeout_s=TIMEOUT), predictor.predict(large),
                               atol=1e-4)


def test_a_large_bad_frame_is_refused_in_the_same_words_as_a_small_one(service):
    """Large position frames cross to the worker as arrays; a bool or a ragged list in one is still answered as
    the Predictor words it for a small frame with the same defect."""
    port = service[0]
    frame = synthetic_frames(get_domain("pedestrian"), [1_500], np.random.default_rng(10))[0].tolist()
    with_bool = [list(map(list, subject)) for subject in frame]
    with_bool[3][2][1] = True
    ragged = [list(subject) for subject in frame]
    ragged[5] = ragged[5][:7]
    for bad in (with_bool, ragged):
        status, answer, _ = call(port, "POST", "/predict", {"positions": bad})
        small_status, small_answer, _ = call(port, "POST", "/predict", {"positions": bad[:8]})
        same = answer["error"].replace("(1500,)", "(8,)")  # numpy's detail names the frame's own length
        assert status == small_status == 400 and same == small_answer["error"], (answer, small_answer)


def test_streams_over_http_equal_local_streams_and_shard_loss_is_announced(service, predictor):
    import ray

    port, handle, _ = service
    updates = walking(cameras=6, pedestrians=4, steps=11, seed=5)
    local = local_streams(predictor, updates[0][1])
    for k, (t, cameras) in enumerate(updates):
        body = {"cameras": {c: {"time": t, "detections": d} for c, d in cameras.items()}}
        status, answer, _ = call(port, "POST", "/streams", body)
        assert status == 200 and list(answer["cameras"]) == list(cameras)
        for camera, detections in cameras.items():
            assert answer["cameras"][camera]["new_stream"] is (k == 0)
            assert_same_as_local(answer["cameras"][camera], local[camera].update(t, detections))
    stats = handle.stream_stats.remote().result(timeout_s=TIMEOUT)
    assert sum(s["cameras"] for s in stats) == 6 and all(s["cameras"] for s in stats)  # both shards in use
    # a shard actor dies: Ray restarts it empty; its cameras are told, the other shard's are not
    shards = sorted((a["name"], a["namespace"]) for a in ray.util.list_named_actors(all_namespaces=True)
                    if a["name"].startswith("pishgu-streams:"))
    assert len(shards) == 2
    from pishgu_edge.serve_streams import shard_of

    victim = ray.get_actor(shards[0][0], namespace=shards[0][1])
    cameras_of_victim = {c for c in updates[0][1] if shards[0][0].endswith(f":{shard_of(c, 2)}")}
    ray.kill(victim, no_restart=False)
    t = updates[-1][0] + 0.4
    body = {"cameras": {c: {"time": t, "detections": updates[-1][1][c]} for c in updates[0][1]}}
    status, answer, _ = call(port, "POST", "/streams", body)
    assert status == 200
    for camera, result in answer["cameras"].items():
        assert "error" not in result, result
        assert result["new_stream"] is (camera in cameras_of_victim)
        if camera in cameras_of_victim:
            assert result["predictions"] == {}  # restarted: no window yet, never a window mixed from two states
        else:
            assert_same_as_local(result, local[camera].update(t, updates[-1][1][camera]))
    answers = handle.streams.remote({"cam-0": (t + 0.4, {"p0": [0.0, 0.0]})}).result(timeout_s=TIMEOUT)
    assert answers["cam-0"]["new_stream"] is False


def test_a_lost_model_worker_is_answered_as_json_503_and_comes_back(service, predictor):
    """kill -9 of the replica's model worker while 6 clients send frames back to back: the requests it held get a
    JSON 503 with Retry-After from the replica (never a plain-text 500), Ray restarts the worker, and the
    answers after it are right again."""
    import ray

    port, _, _ = service

    def worker_pids():  # the GCS's actor table (Ray's state API would need the dashboard)
        return [a["Pid"] for a in ray._private.state.actors().values()
                if a["ActorClassName"] == "ModelWorker" and a["State"] == "ALIVE"]

    pids = worker_pids()
    assert len(pids) == 1  # one replica, one worker
    pid = pids[0]
    frame = synthetic_frames(get_domain("pedestrian"), [8], np.random.default_rng(6))[0]
    body = {"positions": frame.tolist()}
    seen, stop = [], time.monotonic() + 5.0

    def client():
        while time.monotonic() < stop:
            status, answer, headers = call(port, "POST", "/predict", body)
            seen.append((time.monotonic(), status, answer, headers))

    threads = [threading.Thread(target=client) for _ in range(6)]
    for thread in threads:
        thread.start()
    time.sleep(1.0)
    os.kill(pid, 9)
    killed = time.monotonic()
    for thread in threads:
        thread.join(TIMEOUT + 10)
    lost = [(status, answer, headers) for _, status, answer, headers in seen if status != 200]
    print(f"\n[serve] model worker killed: {len(lost)} of {len(seen)} requests answered 503")
    assert lost, "no request was in flight when the worker died"
    for status, answer, headers in lost:
        assert status == 503 and isinstance(answer, dict) and "model worker" in answer["error"], (status, answer)
        assert headers.get("retry-after") == "1"
    for _, status, answer, _ in seen:
        if status == 200:
            np.testing.assert_allclose(answer["future"], predictor.predict(frame), rtol=0, atol=1e-5)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the restarted worker answers again
        status, answer, _ = call(port, "POST", "/predict", body)
        if status == 200:
            break
        time.sleep(0.2)
    assert status == 200, answer
    np.testing.assert_allclose(answer["future"], predictor.predict(frame), rtol=0, atol=1e-5)
    assert worker_pids() not in ([], [pid]) and max(t for t, *_ in seen) > killed


def test_a_model_the_worker_cannot_load_is_a_clear_error(service, tmp_path):
    from pishgu_edge.errors import ModelError
    from pishgu_edge.serve_worker import WorkerLink

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not an onnx model")
    with pytest.raises(ModelError, match="broken.onnx.* is not a loadable ONNX model"):
        WorkerLink(str(broken), 1, None, 100)


def test_slow_clients_do_not_hold_the_service(service):
    """20 clients announce 100 kB bodies and trickle a byte every 0.5 s while 8 clients send frames back to back
    for 6 s: the slow ones get 408 after the 2 s body deadline, the others' p99 stays well under 1 s."""
    port, _, _ = service
    frame = synthetic_frames(get_domain("pedestrian"), [8], np.random.default_rng(4))[0]
    body = json.dumps({"positions": frame.tolist()}).encode()
    stop = time.monotonic() + 6.0
    slow_status, latencies, failures = [], [], []

    def slow():
        while time.monotonic() < stop:
            with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT, source_address=("127.0.0.2", 0)) as s:
                s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n"
                          b"Authorization: Bearer " + TOKEN.encode() + b"\r\n\r\n{")
                s.settimeout(0.5)
                reply = b""
                while time.monotonic() < stop + 5 and not reply:
                    try:
                        reply = s.recv(4096)
                    except socket.timeout:
                        try:
                            s.sendall(b" ")
                        except OSError:
                            break
                slow_status.append(reply[9:12].decode() if reply else "none")

    def normal():
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
        headers = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            try:
                connection.request("POST", "/predict", body, headers)
                response = connection.getresponse()
                response.read()
                if response.status == 200:
                    latencies.append(time.perf_counter() - t0)
                else:
                    failures.append(response.status)
            except OSError as e:
                failures.append(str(e))
                connection.close()
                connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
        connection.close()

    threads = [threading.Thread(target=slow) for _ in range(20)] + [threading.Thread(target=normal) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30.0)
    p99 = float(np.percentile(latencies, 99)) * 1000
    print(f"\n[serve] slow-client attack: {len(latencies)} normal answers, p99 {p99:.0f} ms, "
          f"{len(failures)} failures; slow clients answered {sorted(set(slow_status))} ({len(slow_status)})")
    # Under the attack Ray's router sheds a few requests as its queue bound is reached in bursts (503 with
    # Retry-After; measured 8 of 709 normal requests in one CI run): a client retries those; nothing else may fail,
    # and the slow clients get their 408 (or the same 503)
    assert set(failures) <= {503} and len(failures) <= 0.05 * len(latencies), failures
    assert len(latencies) > 50 and p99 < 1000.0
    assert slow_status and set(slow_status) <= {"408", "503"} and "408" in slow_status


def hold_slots(port, count, seconds, sources=None):
    """`count` connections that announce a body and send none of it (each holds a replica slot until the
    body deadline); closed after `seconds`. They come from loopback addresses other than the test's own
    127.0.0.1 (`sources`; default as many as the proxy's per-client limit allows, 127.0.0.2 on)."""
    from pishgu_edge.serve_proxy import DEFAULT_MAX_PER_CLIENT

    sources = sources or [f"127.0.0.{2 + i // DEFAULT_MAX_PER_CLIENT}" for i in range(count)]
    sockets = []
    for i in range(count):
        s = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT, source_address=(sources[i], 0))
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\nAuthorization: Bearer "
                  + TOKEN.encode() + b"\r\n\r\n")
        sockets.append(s)
        time.sleep(0.01)  # Ray's router drops what exceeds its 8-request queue in one burst, even with free slots
    timer = threading.Timer(seconds, lambda: [s.close() for s in sockets])
    timer.start()
    timer.sockets = sockets
    return timer


def test_one_client_address_past_its_limit_gets_json_429_while_others_are_answered(service):
    """32 requests in flight from 127.0.0.9 (bodies that never come): its 33rd waits about a second for a JSON 429
    with Retry-After, refused in Ray's proxy (`pishgu_edge.serve_proxy`), while 127.0.0.1 is answered at once."""
    from pishgu_edge.serve_proxy import DEFAULT_MAX_PER_CLIENT

    port, _, _ = service
    frame = synthetic_frames(get_domain("pedestrian"), [6], np.random.default_rng(8))[0]
    timer = hold_slots(port, DEFAULT_MAX_PER_CLIENT, 3.0, ["127.0.0.9"] * DEFAULT_MAX_PER_CLIENT)
    time.sleep(0.3)
    try:
        answered, _, _ = select.select(timer.sockets, [], [], 0)
        assert not answered, f"{len(answered)} of the held requests were already answered"  # all 32 in flight
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT, source_address=("127.0.0.9", 0))
        t0 = time.perf_counter()
        connection.request("POST", "/predict", json.dumps({"positions": frame.tolist()}).encode(),
                           {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
        response = connection.getresponse()
        refused, waited = (response.status, response.getheader("retry-after"), response.getheader("content-type"),
                           json.loads(response.read())), time.perf_counter() - t0
        connection.close()
        t0 = time.perf_counter()
        status, answer, _ = call(port, "POST", "/predict", {"positions": frame.tolist()})
        other = time.perf_counter() - t0
    finally:
        timer.join()
    print(f"\n[serve] per-client limit: 429 after {waited * 1000:.0f} ms; another address answered {status} in "
          f"{other * 1000:.0f} ms")
    assert refused[:3] == (429, "1", "application/json") and "limit is 32" in refused[3]["error"], refused
    assert 0.9 <= waited < 1.0 + 2.0
    assert status == 200 and other < 1.0, answer
    assert call(port, "POST", "/predict", {"positions": frame.tolist()}, headers=None)[0] == 200


def test_a_full_service_holds_or_refuses_and_recovers(service):
    """The 64 ongoing slots held by bodies that never come: 30 more requests either wait and succeed once the
    2 s body deadline frees the slots, or get 503 with Retry-After at once (max_queued_requests); none hangs,
    none fails otherwise. (Measured with Ray 2.61: all 30 waited, about 2 s; see docs/serving.md.)"""
    port, _, _ = service
    frame = synthetic_frames(get_domain("pedestrian"), [8], np.random.default_rng(6))[0]
    timer = hold_slots(port, 64, 4.0)
    time.sleep(1.0)
    results = []

    def send():
        t0 = time.perf_counter()
        try:
            status, _, headers = call(port, "POST", "/predict", {"positions": frame.tolist()})
            results.append((status, headers.get("retry-after"), time.perf_counter() - t0))
        except (OSError, ValueError) as e:
            results.append((0, repr(e), time.perf_counter() - t0))

    threads = [threading.Thread(target=send) for _ in range(30)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60.0)
    timer.join()
    counts = {status: sum(1 for s, _, _ in results if s == status) for status in {s for s, _, _ in results}}
    print(f"\n[serve] 30 requests with every slot held: {counts}; 503 answered in at most "
          f"{max([t for s, _, t in results if s == 503] or [0]) * 1000:.0f} ms")
    assert set(counts) <= {200, 503} and counts.get(200, 0) >= 4, results
    assert all(retry == "1" and t < 1.0 for s, retry, t in results if s == 503)
    assert all(t < 2.0 + 3.0 for s, _, t in results if s == 200)  # the body deadline, and a margin
    assert call(port, "POST", "/predict", {"positions": frame.tolist()})[0] == 200


def _ray_processes() -> set:
    ours = {str(os.getpid())}
    for _ in range(3):  # Ray's processes are this process's descendants
        out = subprocess.run(["ps", "-eo", "pid=,ppid="], capture_output=True, text=True).stdout.split()
        ours |= {pid for pid, parent in zip(out[::2], out[1::2]) if parent in ours}
    return ours


def test_ray_processes_pass_shard_answers_inside_their_calls(service):
    """local_ray_environment's settings reach Ray's own processes (they read them at start)."""
    from pishgu_edge.cli.serve import INLINE_BYTES, INLINE_BYTES_ENV

    seen = 0
    for pid in _ray_processes() - {str(os.getpid())}:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                command = f.read()
            with open(f"/proc/{pid}/environ", "rb") as f:
                environ = f.read().split(b"\0")
        except OSError:  # gone meanwhile
            continue
        if b"raylet" in command or b"ServeRepli" in command or b"CameraShard" in command:
            seen += 1
            assert f"{INLINE_BYTES_ENV}={INLINE_BYTES}".encode() in environ, command[:200]
    assert seen >= 2


def test_ray_listens_on_loopback_only_and_wants_its_token(service):
    _, _, context = service
    ours = _ray_processes()
    listening = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout.splitlines()
    mine = [line.split() for line in listening if any(f"pid={pid}," in line for pid in ours)]
    # Ray Serve 2.61 binds each replica's inter-deployment gRPC server to [::]:0 in code (with Ray's token
    # interceptor on it); everything else must be on loopback
    exposed = [m for m in mine if not m[3].startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:"))]
    assert len(mine) >= 4 and all("ray::ServeRepli" in m[5] for m in exposed), exposed
    code = f"import ray; ray.init(address={context.address_info['gcs_address']!r}, log_to_driver=False)"
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN"}
    env["RAY_AUTH_TOKEN_PATH"] = "/nonexistent/pishgu-token"
    rejected = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert rejected.returncode != 0 and "token" in rejected.stderr.lower(), rejected.stderr[-2000:]
