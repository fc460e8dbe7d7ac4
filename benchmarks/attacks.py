"""The service under each attack of issue 19, with normal clients measuring what they get meanwhile.

    python benchmarks/attacks.py [--seconds 10] [--normal-clients 4] [--json out.json]

One local Ray instance (loopback, token auth, as `pishgu-edge serve` starts it), the pishgu service with its
default limits and 2 replicas of `eth`. Throughout, `--normal-clients` keep-alive clients each post one
8-pedestrian frame every 50 ms (about 80 requests/s together, well under what the service answers). One phase
per attack, `--seconds` each, in this order:

- ``none``: no attack (the reference);
- ``slow_clients``: 70 connections announce ``Content-Length: 100000`` and send one byte a second, reconnecting
  whenever the service answers;
- ``huge_body``: 4 clients announce a 500 MB body and send as fast as the service reads;
- ``huge_frame``: 2 clients post a frame of 1M subjects (about 110 MB; bodies are capped) and 2 a frame of
  20,001 subjects (under the body cap, over the subject cap);
- ``largest_allowed_frame``: 2 clients post frames of 20,000 subjects (the most one request may hold) back to back;
- ``hostile_json``: 4 clients cycle 1,000-deep nesting, a ``"\\ud800"`` track id, duplicate keys and NaN;
- ``many_connections``: 500 connections post normal frames back to back;
- ``kill_replica``: one replica's process gets SIGKILL a second into the phase.

The normal clients connect from 127.0.0.1 and every attacker from 127.0.0.2 (``--attackers-from``), as two
hosts would: the proxy's per-client limit (`pishgu_edge.serve_proxy`) tells them apart by address.

Per phase: the normal clients' statuses and latency percentiles (every answer, 503s included), what the
attackers got, whether any answer was not JSON, and each replica's and model worker's peak RSS. A frame whose
predicting fails with MemoryError cannot be provoked from outside; tests/test_serve_exposed.py covers it.
Localhost only; stops by itself.
"""
from __future__ import annotations

import argparse
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from replica_memory import peak_rss_mb, processes, report, run_threads  # noqa: E402

TOKEN_HEADER: dict = {}
PACE_S = 0.05


def exchange(connection: http.client.HTTPConnection, body: bytes, path: str = "/predict") -> tuple:
    """(status, is the answer JSON) of one POST; raises OSError / HTTPException when the connection fails."""
    connection.request("POST", path, body, {"Content-Type": "application/json", **TOKEN_HEADER})
    response = connection.getresponse()
    raw = response.read()
    try:
        json.loads(raw)
        return response.status, True
    except ValueError:
        return response.status, False


class Tally:
    """Statuses, latencies and non-JSON answers of one group of clients, for one phase."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.statuses: Counter = Counter()
        self.latencies: list = []
        self.not_json = 0

    def add(self, status: Any, seconds: float, is_json: bool = True) -> None:
        with self.lock:
            self.statuses[status] += 1
            self.latencies.append(seconds)
            self.not_json += not is_json

    def summary(self) -> dict:
        ms = np.asarray(self.latencies) * 1000
        out = {"statuses": {str(k): v for k, v in sorted(self.statuses.items(), key=str)}, "not_json": self.not_json}
        if ms.size:
            out.update(p50_ms=round(float(np.percentile(ms, 50)), 1), p99_ms=round(float(np.percentile(ms, 99)), 1),
                       max_ms=round(float(ms.max()), 1))
        return out


def post_loop(port: int, body: bytes, stop: threading.Event, tally: Tally, pace: float = 0.0,
              source: str = "127.0.0.1") -> None:
    """Back-to-back POSTs (every `pace` s at most) from the loopback address `source` (127.0.0.0/8 is all ours:
    another address stands for another host)."""
    def connect() -> http.client.HTTPConnection:
        return http.client.HTTPConnection("127.0.0.1", port, timeout=60, source_address=(source, 0))

    connection = connect()
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            status, is_json = exchange(connection, body)
        except (OSError, http.client.HTTPException) as e:
            status, is_json = f"connection error ({type(e).__name__})", True
            connection.close()
            connection = connect()
        elapsed = time.perf_counter() - t0
        tally.add(status, elapsed, is_json)
        if pace:
            stop.wait(max(0.0, pace - elapsed))
    connection.close()


def raw_status(sock: socket.socket) -> Any:
    """The status code of whatever the service answered on `sock` (None: closed without an answer)."""
    sock.settimeout(30)
    data = b""
    try:
        while b"\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
    except OSError:
        pass
    parts = data.split(b" ", 2)
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None


def announce(port: int, length: int, source: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=30, source_address=(source, 0))
    token = "".join(f"{k}: {v}\r\n" for k, v in TOKEN_HEADER.items())
    sock.sendall(f"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n{token}"
                 f"Content-Length: {length}\r\n\r\n".encode())
    return sock


def slow_client(port: int, stop: threading.Event, tally: Tally, source: str) -> None:
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            sock = announce(port, 100_000, source)
            sock.settimeout(1.0)
            status = None
            while not stop.is_set():
                try:
                    sock.sendall(b" ")
                    head = sock.recv(64)  # anything back: the service answered (408 expected)
                    parts = head.split(b" ", 2)
                    status = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else "closed"
                    break
                except socket.timeout:
                    continue
            sock.close()
        except OSError as e:
            status = f"connection error ({type(e).__name__})"
        if status is not None:
            tally.add(status, time.perf_counter() - t0)


def huge_body(port: int, stop: threading.Event, tally: Tally, source: str) -> None:
    block = b" " * (1 << 20)
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            sock = announce(port, 500_000_000, source)
            sock.settimeout(5.0)
            try:
                for _ in range(500):
                    sock.sendall(block)
            except OSError:
                pass  # the service stopped reading: its answer is waiting
            status = raw_status(sock)
            sock.close()
        except OSError as e:
            status = f"connection error ({type(e).__name__})"
        tally.add(status, time.perf_counter() - t0)


def hostile_bodies() -> list:
    walker = [[1.0 + 0.4 * k, 2.0] for k in range(8)]
    return [b'{"positions": ' + b"[" * 1000 + b"]" * 1000 + b"}",
            b'{"tracks": {"\\ud800": ' + json.dumps(walker).encode() + b"}}",
            b'{"tracks": {"1": ' + json.dumps(walker).encode() + b', "1": ' + json.dumps(walker).encode() + b"}}",
            b'{"positions": [[[NaN, 1.0]' + b", [1.0, 1.0]" * 7 + b"]]}"]


def hostile_loop(port: int, stop: threading.Event, tally: Tally, source: str) -> None:
    bodies = hostile_bodies()

    def connect() -> http.client.HTTPConnection:
        return http.client.HTTPConnection("127.0.0.1", port, timeout=60, source_address=(source, 0))

    connection = connect()
    k = 0
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            status, is_json = exchange(connection, bodies[k % len(bodies)])
        except (OSError, http.client.HTTPException) as e:
            status, is_json = f"connection error ({type(e).__name__})", True
            connection.close()
            connection = connect()
        tally.add(status, time.perf_counter() - t0, is_json)
        k += 1
    connection.close()


def frame_body(subjects: int) -> bytes:
    rng = np.random.default_rng(subjects)
    start = rng.uniform(-500, 500, (subjects, 1, 2))
    walk = start + np.arange(8)[None, :, None] * rng.uniform(-0.5, 0.5, (subjects, 1, 2))
    return json.dumps({"positions": np.round(walk, 2).tolist()}).encode()


def run_phase(name: str, port: int, seconds: float, normal_body: bytes, normal_clients: int,
              attackers_from: str = "127.0.0.2") -> dict:
    stop = threading.Event()
    normal, attackers = Tally(), Tally()
    threads = [threading.Thread(target=post_loop, args=(port, normal_body, stop, normal, PACE_S), daemon=True)
               for _ in range(normal_clients)]

    def many(target, count, *extra):
        return [threading.Thread(target=target, args=(port, *extra, stop, attackers),
                                 kwargs={"source": attackers_from}, daemon=True) for _ in range(count)]

    killed = None
    if name == "slow_clients":
        threads += many(slow_client, 70)
    elif name == "huge_body":
        threads += many(huge_body, 4)
    elif name == "huge_frame":
        threads += many(post_loop, 2, frame_body(1_000_000)) + many(post_loop, 2, frame_body(20_001))
    elif name == "largest_allowed_frame":
        threads += many(post_loop, 2, frame_body(20_000))
    elif name == "hostile_json":
        threads += many(hostile_loop, 4)
    flood = None
    if name == "many_connections":  # in a process of its own: 500 threads here would starve the normal clients' GIL
        flood = subprocess.Popen([sys.executable, __file__, "--flood", str(port), str(seconds),
                                  TOKEN_HEADER["Authorization"], attackers_from], stdout=subprocess.PIPE, text=True)
    for thread in threads:
        thread.start()
    if name == "kill_replica":
        time.sleep(1.0)
        killed = processes(b"ServeReplica:pishgu")[0]
        os.kill(killed, signal.SIGKILL)
        time.sleep(seconds - 1.0)
    else:
        time.sleep(seconds)
    stop.set()
    for thread in threads:
        thread.join(90)
    row = {"normal": normal.summary(),
           "attackers": json.loads(flood.communicate(timeout=120)[0]) if flood else attackers.summary()}
    if killed is not None:
        row["killed_pid"] = killed
    row["replica_peak_rss_mb"] = [round(peak_rss_mb(p), 1) for p in processes(b"ServeReplica:pishgu")]
    row["worker_peak_rss_mb"] = [round(peak_rss_mb(p), 1) for p in processes(b"ModelWorker")]
    row["large_worker_peak_rss_mb"] = [round(peak_rss_mb(p), 1) for p in processes(b"LargeWorker")]
    return row


PHASES = ("none", "slow_clients", "huge_body", "huge_frame", "largest_allowed_frame", "hostile_json",
          "many_connections", "kill_replica")


def flood(port: int, seconds: float, authorization: str, source: str, connections: int = 500) -> None:
    """The many-connections attack, run as its own process from address `source`: prints the attackers' tally
    as JSON."""
    TOKEN_HEADER["Authorization"] = authorization
    stop, tally = threading.Event(), Tally()
    threads = [threading.Thread(target=post_loop, args=(port, frame_body(8), stop, tally, 0.0, source), daemon=True)
               for _ in range(connections)]
    run_threads(threads, stop, seconds)
    print(json.dumps(tally.summary()))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--flood"]:
        flood(int(argv[1]), float(argv[2]), argv[3], argv[4])
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--normal-clients", type=int, default=4)
    parser.add_argument("--phases", nargs="+", choices=PHASES, default=list(PHASES))
    parser.add_argument("--max-ongoing", type=int, help="the deployment's max_ongoing_requests (default: build's)")
    parser.add_argument("--max-queued", type=int, help="the deployment's max_queued_requests (default: build's)")
    parser.add_argument("--attackers-from", default="127.0.0.2", metavar="ADDRESS",
                        help="loopback address of every attacker (default 127.0.0.2: another host than the normal "
                             "clients' 127.0.0.1; give 127.0.0.1 for attackers the service cannot tell apart)")
    parser.add_argument("--json", type=Path, metavar="PATH")
    args = parser.parse_args(argv)
    if not (2 <= args.seconds <= 60 and 1 <= args.normal_clients <= 32):
        parser.error("a bounded run: --seconds 2..60, --normal-clients 1..32")

    from pishgu_edge.cli.serve import local_ray_environment

    local_ray_environment(os.environ)
    import ray
    from ray import serve

    from pishgu_edge.serve import build
    from pishgu_edge.timing import cpu_model

    api_token = "attacks-benchmark-token"
    TOKEN_HEADER["Authorization"] = f"Bearer {api_token}"
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = {"cpu": cpu_model(), "ray": ray.__version__, "seconds": args.seconds, "attackers_from": args.attackers_from,
           "normal_clients": args.normal_clients, "pace_ms": PACE_S * 1000,
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    cwd=ROOT).stdout.strip(), "phases": {}}
    normal_body = frame_body(8)
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port, "request_timeout_s": 30})
        chosen = (("max_ongoing_requests", args.max_ongoing), ("max_queued_requests", args.max_queued))
        limits = {k: v for k, v in chosen if v is not None}
        res.update(limits)
        serve.run(build("eth", replicas=2, num_cpus=0.25, api_token=api_token, **limits), name="pishgu",
                  route_prefix="/")
        time.sleep(2)
        for name in args.phases:
            row = run_phase(name, port, args.seconds, normal_body, args.normal_clients, args.attackers_from)
            res["phases"][name] = row
            print(name, json.dumps(row), flush=True)
            time.sleep(3)  # let a killed replica come back and queues drain before the next phase
    finally:
        serve.shutdown()
        ray.shutdown()
    report(res, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
