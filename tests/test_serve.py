"""`pishgu_edge.serve` on a local Ray instance of the tests' own: HTTP and handle answers equal direct
`Predictor` results, 400 on bad input with the service still answering, /healthz and /model, the
CLI, a load test (1 and 2 replicas, batching on and off) and a fault test (a replica killed under load).

Everything talks to 127.0.0.1 only; every load is bounded in time and requests, every request has a
timeout. The measured figures are printed (``pytest -s tests/test_serve.py``).
"""
import dataclasses
import http.client
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # the load generator

from pishgu_edge import InputError, Predictor, get_domain
from pishgu_edge.cli.serve import local_ray_environment
from pishgu_edge.timing import synthetic_frames

local_ray_environment(os.environ)  # before Ray is imported: token auth on, loopback only

# Ray Serve's own modules warn about their use of pydantic when imported.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
HAVE_RAY = importlib.util.find_spec("ray") is not None
NO_RAY = "ray[serve] is not installed (pip install -e '.[serve]')"
MODEL = "eth"
TIMEOUT = 20.0  # seconds, every request
# Small replicas so that rolling updates and replacements always fit the tests' 2 Ray CPUs.
OPTIONS = {"num_cpus": 0.25, "health_check_period_s": 1.0, "health_check_timeout_s": 5.0,
           "graceful_shutdown_timeout_s": 2.0, "graceful_shutdown_wait_loop_s": 0.5}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def call(port: int, method: str, path: str, body=None, timeout: float = TIMEOUT):
    """(status, JSON-decoded answer, headers) of one request to 127.0.0.1:port."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        data = body if body is None or isinstance(body, bytes) else json.dumps(body).encode()
        connection.request(method, path, data, {"Content-Type": "application/json"})
        response = connection.getresponse()
        raw = response.read()
        return response.status, json.loads(raw) if raw else None, dict(response.getheaders())
    finally:
        connection.close()


def wait_healthy(port: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if call(port, "GET", "/healthz", timeout=2.0)[0] == 200:
                return True
        except OSError:
            pass
        time.sleep(0.5)
    return False


def assert_same(got, want):
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(map(str, got)) == sorted(map(str, want))
        for key in want:
            assert_same(got[key if key in got else str(key)], want[key])
        return
    got = np.asarray(got, dtype=np.float64)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def predictor():
    return Predictor(MODEL)


@pytest.fixture(scope="module")
def frames(predictor):
    """64 ETH-sized frames of 8 pedestrians, as the load tests send them."""
    return synthetic_frames(get_domain(predictor.spec.domain), [8] * 64, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------
# Without a Ray instance
# --------------------------------------------------------------------------------------------
def test_import_pishgu_edge_leaves_ray_unimported():
    code = ("import sys, pishgu_edge, pishgu_edge.cli; pishgu_edge.Predictor('eth'); "
            "pishgu_edge.cli.build_parser().parse_args(['serve']); print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False"]


def test_missing_ray_is_a_clear_error():
    code = ("import sys; sys.modules['ray'] = None; sys.modules['ray.serve'] = None\n"
            "from pishgu_edge import PishguError\n"
            "try:\n    import pishgu_edge.serve\nexcept PishguError as e:\n    print('PishguError:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.startswith("PishguError:") and "pip install 'pishgu-edge[serve]'" in out
    code = "import sys; sys.modules['ray'] = None\nfrom pishgu_edge.cli import main; sys.exit(main(['serve']))"
    cli = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert cli.returncode == 2 and "pishgu-edge[serve]" in cli.stderr


@pytest.mark.skipif(not HAVE_RAY, reason=NO_RAY)
def test_batch_handler_fails_only_the_bad_frames(predictor, frames):
    """The batch runner itself (no Ray): a bad frame among good ones fails alone."""
    from pishgu_edge.serve_worker import ModelWorker

    worker = ModelWorker.__new__(ModelWorker)
    worker.predictor = predictor
    batch = [frames[0], np.zeros((3, 5, 2)), {"a": frames[1][0]}, frames[2] * 1000.0, frames[3]]
    outcomes = worker.outcomes(batch)
    assert [o[2] for o in outcomes] == [5] * 5
    for k in (0, 2, 4):
        assert outcomes[k][1] is None
        assert_same(outcomes[k][0], predictor.predict(batch[k]))
    assert isinstance(outcomes[1][1], InputError) and outcomes[1][0] is None
    for k in (1, 3):  # each bad frame's error is the one predict(frame) raises
        with pytest.raises(InputError) as alone:
            predictor.predict(batch[k])
        assert str(outcomes[k][1]) == str(alone.value)


def test_app_builder_checks_its_arguments():
    if not HAVE_RAY:
        pytest.skip(NO_RAY)
    from pishgu_edge import ModelError, PishguError
    from pishgu_edge.serve import app_builder

    app_builder({"model": "zara1", "replicas": "2", "max_batch_size": "16", "batch_wait_ms": "2.5"})
    for args, message in (({"modle": "eth"}, "unknown argument"), ({"replicas": "two"}, "bad argument"),
                          ({"max_batch_size": 0}, "max_batch_size"), ({"batch_wait_ms": -1}, "batch_wait_ms")):
        with pytest.raises(PishguError, match=message):
            app_builder(args)
    with pytest.raises(ModelError, match="unknown model"):
        app_builder({"model": "nope"})


@pytest.mark.skipif(not HAVE_RAY, reason=NO_RAY)
def test_serve_config_is_valid_and_builds():
    """serve_config.yaml passes Ray Serve's own schema; its import path and args build the application."""
    import importlib

    import yaml
    from ray.serve.schema import ServeDeploySchema

    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "serve_config.yaml").read_text())
    ServeDeploySchema.model_validate(config)
    (app,) = config["applications"]
    module, name = app["import_path"].split(":")
    builder = getattr(importlib.import_module(module), name)
    assert builder.__name__ == "app_builder" and set(app["args"]) >= {"model", "replicas", "max_batch_size"}
    assert type(builder(app["args"])).__name__ == "Application"


@pytest.mark.skipif(not HAVE_RAY, reason=NO_RAY)
def test_cli_serves_until_ctrl_c(predictor, frames):
    """`pishgu-edge serve` with a Ray instance of its own (before the module's one starts): answers,
    then stops on SIGINT (Ctrl-C) with exit status 0."""
    port = free_port()
    command = [sys.executable, "-m", "pishgu_edge", "serve", "--model", MODEL, "--port", str(port),
               "--replicas", "1", "--max-batch-size", "8", "--batch-wait-ms", "2"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=dict(os.environ, RAY_ADDRESS="", RAY_USAGE_STATS_ENABLED="0"))
    lines = []
    ready = threading.Event()

    def read_stdout():
        for line in process.stdout:
            lines.append(line)
            if "Ctrl-C stops" in line:
                ready.set()

    reader = threading.Thread(target=read_stdout, daemon=True)
    reader.start()
    try:
        assert ready.wait(180.0) and wait_healthy(port, 10.0), "pishgu-edge serve did not come up in 180 s"
        status, answer, headers = call(port, "POST", "/predict", {"positions": frames[0].tolist()})
        assert status == 200 and answer["model"] == MODEL and headers["x-pishgu-batch-size"] == "1"
        assert_same(answer["future"], predictor.predict(frames[0].tolist()))
    finally:
        process.send_signal(signal.SIGINT)
        try:
            err = process.communicate(timeout=60)[1]
        except subprocess.TimeoutExpired:
            process.kill()
            err = process.communicate()[1]
            pytest.fail(f"pishgu-edge serve did not stop on SIGINT within 60 s:\n{err[-3000:]}")
        reader.join(5.0)
    assert process.returncode == 0, err[-3000:]
    assert f"http://127.0.0.1:{port}/predict" in "".join(lines) and "stopping" in err


# --------------------------------------------------------------------------------------------
# On the module's Ray instance
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cluster():
    """A local Ray instance of the tests' own (2 CPUs, 100 MB object store, no dashboard) with Serve's
    HTTP proxy on a free port of 127.0.0.1; shut down at the end of the module."""
    if not HAVE_RAY:
        pytest.skip(NO_RAY)
    import ray
    from ray import serve

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # localhost only
    start = time.perf_counter()
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20,
             log_to_driver=False, configure_logging=False)
    port = free_port()
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port, "request_timeout_s": TIMEOUT})
        print(f"\n[serve] Ray and Serve up in {time.perf_counter() - start:.1f} s")
        yield port
    finally:
        serve.shutdown()
        ray.shutdown()


def deploy(**kwargs):
    """(Re)deploy the application "pishgu" at / and return its handle."""
    from ray import serve

    from pishgu_edge.serve import build

    start = time.perf_counter()
    handle = serve.run(build(MODEL, **dict(OPTIONS, **kwargs)), name="pishgu", route_prefix="/")
    print(f"\n[serve] deployed {kwargs} in {time.perf_counter() - start:.1f} s")
    return handle


@pytest.fixture(scope="module")
def service(cluster):
    """One replica, batches of up to 16 with a 20 ms wait (so that concurrent requests share batches)."""
    return cluster, deploy(replicas=1, max_batch_size=16, batch_wait_ms=20.0)


def test_http_answers_equal_direct_predictor(service, predictor, frames):
    port, _ = service
    for frame in (frames[0], frames[1][:1], frames[2][:5]):
        positions = frame.tolist()
        status, answer, headers = call(port, "POST", "/predict", {"positions": positions})
        assert status == 200 and answer["model"] == MODEL and int(headers["x-pishgu-batch-size"]) >= 1
        assert_same(answer["future"], predictor.predict(positions))
    tracks = {"7": frames[3][0].tolist(), "ped-2": frames[3][1].tolist(), "x": frames[3][2].tolist()}
    status, answer, _ = call(port, "POST", "/predict", {"tracks": tracks})
    assert status == 200 and list(answer["future"]) == ["7", "ped-2", "x"]
    assert_same(answer["future"], predictor.predict(tracks))
    assert call(port, "POST", "/predict", {"positions": []})[1]["future"] == []
    assert call(port, "POST", "/predict", {"tracks": {}})[1]["future"] == {}


def test_handle_answers_equal_direct_predictor(service, predictor, frames):
    _, handle = service
    inputs = [frames[k] for k in range(12)] + [{"a": frames[12][0], 7: frames[12][1], ("b", 2): frames[12][2]},
                                              np.zeros((0, 8, 2), np.float32), {}]
    responses = [handle.predict.remote(x) for x in inputs]  # all in flight at once: they share batches
    for x, response in zip(inputs, responses):
        got, want = response.result(timeout_s=TIMEOUT), predictor.predict(x)
        if isinstance(want, dict):
            assert list(got) == list(want) and all(np.array_equal(got[k], want[k]) for k in want)
        else:
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    with pytest.raises(InputError, match=r"shape \(3, 5, 2\)"):
        handle.predict.remote(np.zeros((3, 5, 2))).result(timeout_s=TIMEOUT)
    assert handle.card.remote().result(timeout_s=TIMEOUT)["name"] == MODEL


BAD = [
    (b"{not json", "not JSON"),
    ([1, 2], "one key"),
    ({"frame": []}, "one key"),
    ({"positions": [], "tracks": {}}, "one key"),
    ({"positions": {"a": 1}}, "must be a list"),
    ({"tracks": [[0, 0]]}, "must be an object"),
    ({"positions": [[[0.0, 0.0]] * 5]}, "has shape (1, 5, 2); expected (n, 8, 2)"),
    ({"positions": [[[0.0, 0.0]] * 8, [[0.0, 0.0]] * 7]}, "cannot be read as an array"),
    ({"positions": [[["a", "b"]] * 8]}, "dtype"),
    (b'{"positions": [[[NaN, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0],'
     b' [0.0, 0.0]]]}', "NaN"),
    ({"tracks": {"a": [[0.0, 0.0]] * 3}}, "positions['a'] has shape"),
    ({"positions": [[[100.0 * t, 0.0] for t in range(8)]]}, "median speed"),
]


def test_bad_requests_get_400_and_the_service_keeps_answering(service, predictor, frames):
    port, _ = service
    for body, message in BAD:
        status, answer, _ = call(port, "POST", "/predict", body)
        assert status == 400 and message in answer["error"], (body, answer)
        status, answer, _ = call(port, "POST", "/predict", {"positions": frames[5].tolist()})
        assert status == 200
        assert_same(answer["future"], predictor.predict(frames[5].tolist()))


def test_a_bad_request_in_a_batch_fails_alone(service, predictor, frames):
    """16 requests at once (batches of up to 16, 20 ms wait), every other one bad: the good ones get
    their own futures, in batches shared with the bad ones."""
    port, _ = service
    bodies = [{"positions": frames[k].tolist()} if k % 2 == 0 else BAD[6 + k % 6][0] for k in range(16)]
    results = [None] * 16
    barrier = threading.Barrier(16)

    def send(k):
        barrier.wait(timeout=TIMEOUT)
        results[k] = call(port, "POST", "/predict", bodies[k])

    threads = [threading.Thread(target=send, args=(k,)) for k in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(2 * TIMEOUT)
    sizes = []
    for k, (status, answer, headers) in enumerate(results):
        if k % 2 == 0:
            assert status == 200, answer
            assert_same(answer["future"], predictor.predict(frames[k].tolist()))
            sizes.append(int(headers["x-pishgu-batch-size"]))
        else:
            assert status == 400 and "error" in answer
    print(f"\n[serve] batch sizes of the good requests among bad ones: {sizes}")
    assert max(sizes) > 1


def test_healthz_model_and_unknown_routes(service, predictor):
    port, _ = service
    assert call(port, "GET", "/healthz")[:2] == (200, {"status": "ok", "model": MODEL})
    status, card, _ = call(port, "GET", "/model")
    assert status == 200 and card == json.loads(json.dumps(dataclasses.asdict(predictor.spec), default=str))
    assert card["t_in"] == 8 and card["t_out"] == 12 and card["name"] == MODEL
    assert call(port, "GET", "/nowhere")[0] == 404
    assert call(port, "GET", "/predict")[0] == 405
    assert call(port, "POST", "/healthz", {})[0] == 405


# --------------------------------------------------------------------------------------------
# Load and faults
# --------------------------------------------------------------------------------------------
CAMERAS = 32
SECONDS = 4.0


def check_answers(result, predictor, frames):
    """Every 200 answer kept in `result` equals the direct Predictor result of its frame."""
    cache = {}
    for k, status, body in zip(result.frame, result.status, result.bodies):
        if status == 200:
            if k not in cache:
                cache[k] = predictor.predict(frames[k].tolist())
            answer = json.loads(body)
            assert answer["model"] == MODEL
            assert_same(answer["future"], cache[k])


def test_load_batched_and_unbatched(cluster, predictor, frames):
    """32 cameras of 8 pedestrians for 4 s each: 1 replica, 2 replicas, 1 replica without batching."""
    from load_generator import http_load

    url = f"http://127.0.0.1:{cluster}/predict"
    summaries = {}
    for label, replicas, size in (("1 replica, batched", 1, 32), ("2 replicas, batched", 2, 32),
                                  ("1 replica, batching off", 1, 1)):
        deploy(replicas=replicas, max_batch_size=size, batch_wait_ms=5.0 if size > 1 else 0.0,
               max_ongoing_requests=64)  # the same for all: only the batching differs
        http_load(url, frames, CAMERAS, 0.5, timeout=TIMEOUT)  # warm-up
        result = http_load(url, frames, CAMERAS, SECONDS, timeout=TIMEOUT, max_requests=50_000, keep_bodies=True)
        summary = summaries[label] = result.summary()
        print(f"\n[serve] {label}: {json.dumps(summary)}")
        assert summary["failed"] == 0, result.errors[:3]
        assert summary["ok"] > CAMERAS and result.latency.max() < TIMEOUT
        check_answers(result, predictor, frames)
        if size == 1:
            assert summary["batch_sizes"] == {1: summary["ok"]}
        else:
            assert max(summary["batch_sizes"]) > 1 and max(summary["batch_sizes"]) <= size
    batched, off = summaries["1 replica, batched"], summaries["1 replica, batching off"]
    print(f"\n[serve] batched / batching off, 1 replica: {batched['frames_per_s'] / off['frames_per_s']:.2f}x "
          f"frames/s; p99 {batched['p99_ms']} ms against {off['p99_ms']} ms")


def replica_actors():
    """Names (namespace, name) of the Serve replica actors alive now."""
    import ray

    return {(a["namespace"], a["name"]) for a in ray.util.list_named_actors(all_namespaces=True)
            if a["name"].startswith("SERVE_REPLICA::")}


def running_replicas() -> int:
    from ray import serve

    app = serve.status().applications.get("pishgu")
    if app is None:
        return 0
    return sum(d.replica_states.get("RUNNING", 0) for d in app.deployments.values())


def test_a_replica_killed_under_load_is_replaced(cluster, predictor, frames):
    """Kill one of 2 replicas 2 s into 14 s of load: failures are bounded and clear, nothing hangs,
    Serve starts a replacement, requests sent after it is up succeed, every answer is right."""
    import ray
    from load_generator import http_load

    deploy(replicas=2, max_batch_size=32, batch_wait_ms=5.0)
    before = replica_actors()
    assert len(before) == 2
    events = {}

    def kill_and_wait():
        time.sleep(2.0)
        namespace, name = sorted(before)[0]
        ray.kill(ray.get_actor(name, namespace=namespace), no_restart=True)
        events["killed"] = time.perf_counter() - start
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            now = replica_actors()
            if len(now) == 2 and now != before and running_replicas() == 2:
                events["replaced"] = time.perf_counter() - start
                events["new"] = sorted(now - before)
                return
            time.sleep(0.25)

    url = f"http://127.0.0.1:{cluster}/predict"
    start = time.perf_counter()
    result = http_load(url, frames, CAMERAS, 14.0, timeout=TIMEOUT, max_requests=100_000, keep_bodies=True,
                       during=kill_and_wait)
    summary = result.summary()
    failed = [(round(float(t), 2), int(s), e[:160]) for t, s, e in zip(result.sent, result.status, result.errors)
              if s != 200]
    print(f"\n[serve] fault test: {json.dumps(summary)}; killed at {events.get('killed', 0):.1f} s, "
          f"replacement running at {events.get('replaced', float('nan')):.1f} s; {len(failed)} failed: "
          f"{failed[:5]}")
    assert "replaced" in events, "no replacement replica came up within 60 s"
    assert result.latency.max() < TIMEOUT + 1.0  # nothing hangs
    check_answers(result, predictor, frames)
    for _, status, error in failed:  # a clear error: the connection's own, or an HTTP error in JSON (Ray's
        # plain-text 500 for a request lost with the replica is rewritten as a 503 by the proxy middleware; 408: the
        # proxy's own request timeout, seen once while the machine was loaded during the fail-over)
        assert status in (0, 408, 502, 503, 504) and error, (status, error)
        if status:
            assert "error" in json.loads(error), error
    assert len(failed) <= 2 * CAMERAS  # at most the requests in flight around the kill, and a few more
    later = result.status[result.sent > events["replaced"] + 1.0]
    assert len(later) > 0 and (later == 200).all()
    for _ in range(5):
        status, answer, _ = call(cluster, "POST", "/predict", {"positions": frames[9].tolist()})
        assert status == 200
        assert_same(answer["future"], predictor.predict(frames[9].tolist()))
