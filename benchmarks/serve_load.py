"""Ray Serve under load: simulated cameras against the `pishgu_edge.serve` deployment, batched vs batching off.

    python benchmarks/serve_load.py [--model eth] [--cameras 32] [--subjects 8] [--seconds 5]
                                    [--replicas 1 2] [--max-batch-size 32] [--via http handle] [--json out.json]

Starts a local Ray instance of its own (``--num-cpus``, default 2; 100 MB object store; no
dashboard) and Serve's HTTP proxy on a free port of 127.0.0.1. For each replica count, the
deployment runs batched (``--max-batch-size``, ``--batch-wait-ms``) and with batching off
(max_batch_size 1), the same deployment otherwise; ``--cameras`` threads each send ETH-sized frames
(``--subjects`` pedestrians, `pishgu_edge.timing.synthetic_frames`) back to back for ``--seconds``
(closed loop, one frame per request, every request with a timeout): over HTTP
(`load_generator.http_load`, ``POST /predict``) and/or through a Python handle
(``handle.predict.remote(frame)``). Reported: frames per second answered, p50/p99 latency, the
mean batch size and the batched / batching-off throughput ratio. Localhost only; stops by itself.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def handle_load(handle, frames, cameras: int, seconds: float, timeout: float = 10.0) -> dict:
    """Like `http_load`'s summary, through a DeploymentHandle from `cameras` threads (no batch sizes)."""
    latencies, failures = [], [0]
    lock = threading.Lock()
    deadline = time.perf_counter() + seconds

    def camera(c: int) -> None:
        i = c
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            try:
                handle.predict.remote(frames[i % len(frames)]).result(timeout_s=timeout)
            except Exception:  # noqa: BLE001 - counted, the load goes on
                with lock:
                    failures[0] += 1
                continue
            finally:
                i += cameras
            with lock:
                latencies.append(time.perf_counter() - t0)

    threads = [threading.Thread(target=camera, args=(c,), daemon=True) for c in range(cameras)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(seconds + timeout + 5.0)
    elapsed = time.perf_counter() - start
    ms = np.asarray(latencies) * 1000.0
    return {"ok": len(ms), "failed": failures[0], "seconds": round(elapsed, 3),
            "frames_per_s": round(len(ms) / elapsed, 1),
            "p50_ms": round(float(np.percentile(ms, 50)), 2) if len(ms) else None,
            "p99_ms": round(float(np.percentile(ms, 99)), 2) if len(ms) else None, "mean_batch_size": None}


def measure(model="eth", cameras=32, subjects=8, seconds=5.0, replicas=(1,), max_batch_size=32, batch_wait_ms=5.0,
            via=("http",), num_cpus=2, seed=0) -> dict:
    from pishgu_edge.cli.serve import local_ray_environment
    from pishgu_edge.serve_proxy import DEFAULT_MAX_PER_CLIENT, MAX_PER_CLIENT_ENV

    local_ray_environment(os.environ)  # before Ray is imported, as `pishgu-edge serve`: loopback, token auth, the
    # proxy middlewares; all the simulated cameras share 127.0.0.1: the per-client limit lets each have its request
    os.environ.setdefault(MAX_PER_CLIENT_ENV, str(max(DEFAULT_MAX_PER_CLIENT, cameras)))
    import ray
    from load_generator import http_load
    from ray import serve

    from pishgu_edge.domains import get_domain
    from pishgu_edge.registry import resolve
    from pishgu_edge.serve import build
    from pishgu_edge.timing import cpu_model, synthetic_frames

    resolve(model)
    ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, object_store_memory=100 * 2**20,
             log_to_driver=False)
    rows = []
    try:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        handle = None
        for n in replicas:
            for size in (max_batch_size, 1):
                app = build(model, replicas=n, max_batch_size=size, batch_wait_ms=batch_wait_ms if size > 1 else 0.0,
                            num_cpus=min(1.0, num_cpus / (2.0 * n)), max_ongoing_requests=max(2 * max_batch_size, 64))
                handle = serve.run(app, name="pishgu", route_prefix="/")
                spec = handle.card.remote().result(timeout_s=30)
                frames = synthetic_frames(get_domain(spec["domain"]), [subjects] * 64, np.random.default_rng(seed))
                url = f"http://127.0.0.1:{port}/predict"
                for path in via:
                    if path == "http":
                        http_load(url, frames, cameras, 0.5)  # warm-up
                        summary = http_load(url, frames, cameras, seconds, max_requests=1_000_000).summary()
                        summary.pop("batch_sizes")
                    else:
                        handle_load(handle, frames, cameras, 0.5)
                        summary = handle_load(handle, frames, cameras, seconds)
                    rows.append(dict(via=path, replicas=n, max_batch_size=size, **summary))
                    print(f"{path}, {n} replica(s), max_batch_size {size}: {json.dumps(summary)}", file=sys.stderr)
    finally:
        serve.shutdown()
        ray.shutdown()
    return {"model": model, "cameras": cameras, "subjects": subjects, "seconds": seconds, "num_cpus": num_cpus,
            "batch_wait_ms": batch_wait_ms, "cpu": cpu_model(), "ray": ray.__version__, "rows": rows}


def markdown(res: dict) -> str:
    lines = [f"{res['cameras']} cameras, {res['subjects']} subjects per frame, model {res['model']}, "
             f"{res['seconds']:g} s per row, one local Ray instance with {res['num_cpus']} CPUs "
             f"(Ray {res['ray']}).", "",
             "| via | replicas | max batch | frames/s | p50 ms | p99 ms | mean batch | failed | batched / off |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    off = {(r["via"], r["replicas"]): r["frames_per_s"] for r in res["rows"] if r["max_batch_size"] == 1}
    for r in res["rows"]:
        ratio = f"{r['frames_per_s'] / off[(r['via'], r['replicas'])]:.2f}x" if r["max_batch_size"] > 1 else ""
        batch = "" if r["mean_batch_size"] is None else f"{r['mean_batch_size']:.1f}"
        lines.append(f"| {r['via']} | {r['replicas']} | {r['max_batch_size']} | {r['frames_per_s']:,.0f} "
                     f"| {r['p50_ms']} | {r['p99_ms']} | {batch} | {r['failed']} | {ratio} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="eth")
    parser.add_argument("--cameras", type=int, default=32)
    parser.add_argument("--subjects", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--replicas", type=int, nargs="+", default=[1])
    parser.add_argument("--max-batch-size", type=int, default=32)
    parser.add_argument("--batch-wait-ms", type=float, default=5.0)
    parser.add_argument("--via", nargs="+", choices=("http", "handle"), default=["http"])
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance (default 2)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON")
    args = parser.parse_args(argv)
    if not (1 <= args.cameras <= 256 and 0 < args.seconds <= 60):
        parser.error("--cameras must be in 1..256 and --seconds in (0, 60]: a bounded load")
    res = measure(args.model, args.cameras, args.subjects, args.seconds, args.replicas, args.max_batch_size,
                  args.batch_wait_ms, args.via, args.num_cpus)
    print(markdown(res))
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
