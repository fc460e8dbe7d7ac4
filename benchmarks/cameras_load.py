"""Many cameras against `pishgu_edge.serve`, with a no-op Ray Serve endpoint as the ceiling in the same run.

    python benchmarks/cameras_load.py [--cameras 1000] [--pedestrians 10] [--gateways 4] [--seconds 60]
                                      [--replicas 2] [--clients 32] [--json out.json]

One local Ray instance (loopback, token auth), two applications: ``/noop`` (parse the JSON body, answer
``{}``) and the pishgu service at ``/``. Rows, each for ``--phase-seconds``:

1. requests/s of the no-op endpoint and of ``/predict`` with one 8-pedestrian frame per request, ``--clients``
   keep-alive clients back to back (the ratio is the issue's first target);
2. frames/s of ``{"frames": [64 frames of 8]}`` against the one-frame rate;
3. simulated cameras: pedestrians walking at 1-1.6 m/s, seen at 2.5 Hz, each gateway sending its share of
   the cameras' detections to ``POST /streams`` every 0.4 s (open loop) for ``--seconds``: latency, camera
   updates/s, lost updates (an error or a missing camera) and wrong ones (every 20th camera's predictions
   replayed afterwards through a local `TrackStream` and compared to 1e-5 m).

Localhost only; stops by itself.
"""
from __future__ import annotations

import argparse
import gc
import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

try:  # the serve extra's: with the standard library the gateways' own JSON takes a core of this machine
    import orjson

    json_loads = orjson.loads

    def json_dumps(document) -> bytes:
        return orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)
except ImportError:
    json_loads = json.loads

    def json_dumps(document) -> bytes:
        return json.dumps(document, default=lambda a: a.tolist()).encode()

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from replica_memory import report  # noqa: E402

PERIOD = 0.4  # 2.5 Hz


def closed_loop(port: int, path: str, body: bytes, clients: int, seconds: float) -> dict:
    """`clients` keep-alive connections posting `body` back to back: answers/s and latency."""
    latencies, failures = [], [0]
    lock = threading.Lock()
    deadline = time.perf_counter() + seconds

    def client() -> None:
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            try:
                connection.request("POST", path, body, {"Content-Type": "application/json"})
                response = connection.getresponse()
                response.read()
                ok = response.status == 200
            except (OSError, http.client.HTTPException):
                connection.close()
                connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                ok = False
            with lock:
                if ok:
                    latencies.append(time.perf_counter() - t0)
                else:
                    failures[0] += 1
        connection.close()

    threads = [threading.Thread(target=client, daemon=True) for _ in range(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(seconds + 60)
    elapsed = time.perf_counter() - start
    ms = np.asarray(latencies) * 1000
    return {"requests_per_s": round(len(ms) / elapsed, 1), "failed": failures[0],
            "p50_ms": round(float(np.percentile(ms, 50)), 1), "p99_ms": round(float(np.percentile(ms, 99)), 1)}


def walkers(cameras: int, pedestrians: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-20, 20, (cameras, pedestrians, 2))
    angle = rng.uniform(0, 2 * np.pi, (cameras, pedestrians))
    velocity = np.stack([np.cos(angle), np.sin(angle)], -1) * rng.uniform(1.0, 1.6, (cameras, pedestrians))[..., None]
    return start, velocity


def camera_load(port: int, cameras: int, pedestrians: int, gateways: int, seconds: float,
                stagger: bool = False) -> tuple:
    """Open loop: each gateway posts its cameras' detections every PERIOD s, all at the same instants (the worst
    case: every camera's update arrives in one burst) or, with `stagger`, gateway g at g / gateways of a period
    later (independent sites). Returns the summary and, for every 20th camera, [(t, detections, answer)] for the
    check."""
    start, velocity = walkers(cameras, pedestrians)
    names = [f"cam-{c}" for c in range(cameras)]
    people = [f"p{p}" for p in range(pedestrians)]
    latencies, lost, late, thread_cpu = [], [0], [0], [0.0]
    kept = {c: [] for c in range(0, cameras, 20)}
    lock = threading.Lock()
    steps = int(seconds / PERIOD)

    def bodies(g: int) -> list:
        """Gateway g's requests, built before the phase: real gateways run on their own machines, so their JSON
        work must not take this host's cores from the service under test."""
        mine = list(range(g, cameras, gateways))
        out = []
        for k in range(steps):
            t = 1000.0 + k * PERIOD
            xy = start[mine] + velocity[mine] * (k * PERIOD)
            detections = {names[c]: dict(zip(people, xy[i])) for i, c in enumerate(mine)}  # rows: numpy (2,)
            body = json_dumps({"cameras": {c: {"time": t, "detections": d} for c, d in detections.items()}})
            out.append((t, mine, detections, body))
        return out

    def gateway(g: int, requests: list, answers: list) -> None:
        cpu0 = time.thread_time()
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        for k, (_, _, _, body) in enumerate(requests):
            wait = origin + (k + (g / gateways if stagger else 0.0)) * PERIOD - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                with lock:
                    late[0] += 1
            t0 = time.perf_counter()
            try:
                connection.request("POST", "/streams", body, {"Content-Type": "application/json"})
                response = connection.getresponse()
                raw = response.read()
                answers.append(raw if response.status == 200 else None)
            except (OSError, http.client.HTTPException):
                connection.close()
                connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                answers.append(None)
            latency = time.perf_counter() - t0
            with lock:
                latencies.append(latency)
        connection.close()
        with lock:
            thread_cpu[0] += time.thread_time() - cpu0

    def tally(requests: list, answers: list) -> None:
        """After the phase: each answer parsed, lost cameras counted, every 20th camera kept for the check."""
        for (t, mine, detections, _), raw in zip(requests, answers):
            try:
                cameras_answered = json_loads(raw)["cameras"] if raw is not None else {}
            except (ValueError, KeyError):
                cameras_answered = {}
            lost[0] += sum(1 for c in mine if "error" in cameras_answered.get(names[c], {"error": "missing"}))
            for c in mine:
                if c in kept:
                    kept[c].append((t, detections[names[c]], cameras_answered.get(names[c])))

    requests = [bodies(g) for g in range(gateways)]
    answers: list = [[] for _ in range(gateways)]
    origin = time.perf_counter() + 1.0
    threads = [threading.Thread(target=gateway, args=(g, requests[g], answers[g]), daemon=True)
               for g in range(gateways)]
    # The bodies built above are a million Python objects, which every full collection walks: with the
    # collector on, the gateways would spend more CPU in it than in sending (a bounded run makes no cycles)
    gc.disable()
    try:
        before, t0 = cpu_seconds(), time.perf_counter()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(seconds + 120)
        after, wall = cpu_seconds(), time.perf_counter() - t0
        for g in range(gateways):
            tally(requests[g], answers[g])
    finally:
        gc.enable()
    ms = np.asarray(latencies) * 1000
    updates = steps * cameras
    return {"cameras": cameras, "pedestrians": pedestrians, "gateways": gateways, "staggered": stagger,
            "seconds": seconds,
            "camera_updates_per_s": round(cameras / PERIOD, 1), "requests": len(ms), "late_sends": late[0],
            "p50_ms": round(float(np.percentile(ms, 50)), 1), "p99_ms": round(float(np.percentile(ms, 99)), 1),
            "lost_updates": lost[0], "updates": updates,
            "gateway_threads_cores": round(thread_cpu[0] / (steps * PERIOD), 2),
            # cores busy per kind of process while the gateways send: where a 2-core budget goes
            "cores_used": {k: round((after[k] - before.get(k, 0.0)) / wall, 2) for k in sorted(after)
                           if after[k] - before.get(k, 0.0) > 0.01 * wall}}, kept


def cpu_seconds() -> dict:
    """CPU seconds used so far per kind of process (Ray actors by their name, this load generator as
    "gateways"), read from /proc (Linux); {} elsewhere."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out: dict = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            name = (stat.parent / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        except OSError:
            continue
        pid = int(stat.parent.name)
        kind = "gateways" if pid == os.getpid() else name.split("ray::", 1)[1].split(" ")[0] if "ray::" in name \
            else "ray (raylet, gcs, ...)" if "ray" in name else None
        if kind:
            out[kind] = out.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def check(kept: dict, model: str) -> dict:
    """Every kept camera replayed through a local stream; worst difference and updates that differ."""
    from pishgu_edge import Predictor

    predictor = Predictor(model)
    worst, wrong, compared = 0.0, 0, 0
    for rows in kept.values():
        stream = predictor.stream(max_tracks=256)
        for t, detections, answer in rows:
            result = stream.update(t, detections)
            if answer is None or "error" in answer:
                stream = predictor.stream(max_tracks=256)  # lost: the server restarts it too (new_stream)
                continue
            if answer["new_stream"] and compared:
                stream = predictor.stream(max_tracks=256)
                result = stream.update(t, detections)
            compared += 1
            if sorted(answer["predictions"]) != sorted(result.ids):
                wrong += 1
                continue
            for track_id, future in answer["predictions"].items():
                worst = max(worst, float(np.abs(np.asarray(future) - result[track_id]).max()))
    return {"checked_updates": compared, "wrong_updates": wrong, "max_abs_diff_m": worst}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="eth")
    parser.add_argument("--cameras", type=int, default=1000)
    parser.add_argument("--pedestrians", type=int, default=10)
    parser.add_argument("--gateways", type=int, default=4)
    parser.add_argument("--stagger", action="store_true",
                        help="gateways send a fraction of a period apart (default: all at once, one burst)")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--phase-seconds", type=float, default=8.0)
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--shards", type=int, help="camera stream shards (default: one per replica)")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--num-cpus", type=int, default=2)
    parser.add_argument("--json", type=Path, metavar="PATH")
    args = parser.parse_args(argv)
    if not (1 <= args.cameras <= 4000 and 0 < args.seconds <= 120 and 1 <= args.clients <= 256):
        parser.error("a bounded load: --cameras 1..4000, --seconds (0, 120], --clients 1..256")

    from pishgu_edge.cli.serve import local_ray_environment

    local_ray_environment(os.environ)
    import ray
    from ray import serve
    from starlette.responses import Response

    from pishgu_edge import Predictor, get_domain
    from pishgu_edge.serve import build
    from pishgu_edge.timing import cpu_model, synthetic_frames

    @serve.deployment(name="noop", max_ongoing_requests=64)
    class NoOp:
        async def __call__(self, request):
            json.loads(await request.body())
            return Response(b"{}", media_type="application/json")

    ray.init(address="local", num_cpus=args.num_cpus, include_dashboard=False, object_store_memory=200 * 2**20,
             log_to_driver=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = {"model": args.model, "cpu": cpu_model(), "ray": ray.__version__, "num_cpus": args.num_cpus,
           "replicas": args.replicas, "shards": args.shards or args.replicas, "clients": args.clients,
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    cwd=ROOT).stdout.strip()}
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port, "request_timeout_s": 30})
        serve.run(NoOp.options(num_replicas=args.replicas, ray_actor_options={"num_cpus": 0.25}).bind(),
                  name="noop", route_prefix="/noop")
        serve.run(build(args.model, replicas=args.replicas, num_cpus=0.25, stream_shards=args.shards or args.replicas,
                        max_ongoing_requests=128), name="pishgu", route_prefix="/")
        spec = Predictor(args.model).spec
        frames = synthetic_frames(get_domain(spec.domain), [8] * 64, np.random.default_rng(0))
        one = json.dumps({"positions": frames[0].tolist()}).encode()
        many = json.dumps({"frames": [f.tolist() for f in frames]}).encode()
        closed_loop(port, "/noop", one, args.clients, 1.0)  # warm-up
        closed_loop(port, "/predict", one, args.clients, 1.0)
        res["noop"] = closed_loop(port, "/noop", one, args.clients, args.phase_seconds)
        res["predict_one_frame"] = closed_loop(port, "/predict", one, args.clients, args.phase_seconds)
        res["predict_64_frames"] = closed_loop(port, "/predict", many, max(1, args.clients // 4), args.phase_seconds)
        res["ratio_predict_to_noop"] = round(res["predict_one_frame"]["requests_per_s"]
                                             / res["noop"]["requests_per_s"], 2)
        res["frames_per_s_64_vs_1"] = round(64 * res["predict_64_frames"]["requests_per_s"]
                                            / res["predict_one_frame"]["requests_per_s"], 1)
        print(json.dumps(res, indent=1), file=sys.stderr)
        summary, kept = camera_load(port, args.cameras, args.pedestrians, args.gateways, args.seconds, args.stagger)
        res["cameras"] = summary
    finally:
        serve.shutdown()
        ray.shutdown()
    res["cameras"].update(check(kept, args.model))
    report(res, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
