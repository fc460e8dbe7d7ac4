"""A replica's peak memory under a flood of the largest bodies, with and without its body budget.

    python benchmarks/replica_memory.py [--attackers 64] [--seconds 10] [--budgets-mib 64 16 1048576] [--json out.json]

One local Ray instance (loopback, token auth as `pishgu-edge serve` sets it), one `pishgu_edge.serve` replica of
`eth`, deployed once per `--budgets-mib` value of `max_inflight_bytes` (the last one: the budget out of the way).
`--attackers` clients post bodies just under `max_body_bytes` (8 MiB of valid JSON: a frame of too many subjects,
refused with 400 after parsing, so every body is read and parsed) back to back for `--seconds`, while 4 normal
clients post one 8-pedestrian frame each. Prints per configuration: the replica's peak RSS (VmHWM of its process)
before and during the attack, the attackers' statuses and the normal clients' p99.
"""
from __future__ import annotations

import argparse
import http.client
import json
import os
import socket
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def processes(marker: bytes) -> list:
    """PIDs of the processes whose command line holds `marker` (Ray names its actors' processes)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if marker in Path(f"/proc/{entry}/cmdline").read_bytes():
                    pids.append(int(entry))
            except OSError:
                continue
    return sorted(pids)


def replica_pids() -> list:
    return processes(b"ServeReplica:pishgu")


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_threads(threads: list, stop: threading.Event, seconds: float) -> None:
    """Start `threads`, let them run for `seconds`, set `stop` and wait for them (at most 90 s each)."""
    for thread in threads:
        thread.start()
    time.sleep(seconds)
    stop.set()
    for thread in threads:
        thread.join(90)


def report(result: dict, path) -> None:
    """A benchmark's result on stdout, and as JSON at `path` (if given)."""
    print(json.dumps(result, indent=1))
    if path is not None:
        Path(path).write_text(json.dumps(result, indent=2) + "\n")


def post_loop(port: int, body: bytes, stop: threading.Event, statuses: Counter, latencies: list) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            conn.request("POST", "/predict", body, {"Content-Type": "application/json"})
            response = conn.getresponse()
            response.read()
            statuses[response.status] += 1
        except (OSError, http.client.HTTPException):
            statuses["connection error"] += 1
            conn.close()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        latencies.append(time.perf_counter() - t0)


def attack(port: int, attackers: int, seconds: float, big: bytes, small: bytes) -> dict:
    stop = threading.Event()
    bad, good = Counter(), Counter()
    bad_lat, good_lat = [], []
    threads = [threading.Thread(target=post_loop, args=(port, big, stop, bad, bad_lat)) for _ in range(attackers)]
    threads += [threading.Thread(target=post_loop, args=(port, small, stop, good, good_lat)) for _ in range(4)]
    run_threads(threads, stop, seconds)
    return {"attacker_statuses": dict(bad), "normal_statuses": dict(good),
            "normal_p99_ms": round(1000 * float(np.percentile(good_lat, 99)), 1) if good_lat else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--attackers", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--budgets-mib", type=float, nargs="+", default=[64, 16, 2 ** 20],
                    help="max_inflight_bytes to compare, MiB (2**20 MiB: the budget out of the way)")
    ap.add_argument("--json")
    args = ap.parse_args()
    from pishgu_edge.cli.serve import local_ray_environment
    from pishgu_edge.serve_proxy import MAX_PER_CLIENT_ENV

    local_ray_environment(os.environ)
    # the replica's own bound is what is measured: the 64 posting clients share 127.0.0.1, so the proxy's
    # per-client limit (which would refuse most of them first) is off here
    os.environ[MAX_PER_CLIENT_ENV] = "0"
    import ray
    from ray import serve

    from pishgu_edge.serve import build
    from pishgu_edge.serve_limits import MAX_BODY_BYTES, MAX_INFLIGHT_BYTES  # noqa: F401

    subject = [[1.0 + 0.4 * k, 2.0] for k in range(8)]
    per = len(json.dumps(subject)) + 2
    big = json.dumps({"positions": [subject] * ((MAX_BODY_BYTES - 64) // per)}).encode()
    small = json.dumps({"positions": [subject] * 8}).encode()
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = {"body_bytes": len(big), "attackers": args.attackers, "seconds": args.seconds}
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port, "request_timeout_s": 60})
        for budget in args.budgets_mib:
            name = f"budget {budget:g} MiB" + (" (default)" if budget * 2 ** 20 == MAX_INFLIGHT_BYTES else "")
            serve.run(build("eth", replicas=1, num_cpus=0.5, max_inflight_bytes=int(budget * 2 ** 20)), name="pishgu",
                      route_prefix="/")
            time.sleep(2)
            (pid,) = replica_pids()
            before = peak_rss_mb(pid)
            row = attack(port, args.attackers, args.seconds, big, small)
            row.update(peak_rss_before_mb=round(before, 1), peak_rss_during_mb=round(peak_rss_mb(pid), 1))
            out[name] = row
            print(name, json.dumps(row), flush=True)
            serve.delete("pishgu")
            time.sleep(3)
    finally:
        serve.shutdown()
        ray.shutdown()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
