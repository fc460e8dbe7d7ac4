"""A load generator of simulated cameras for a running `pishgu_edge.serve` service (benchmarks/serve_load.py and
tests/test_serve.py use it): closed-loop HTTP clients, one keep-alive connection each, every request timed.
"""
from __future__ import annotations

import http.client
import json
import threading
import time
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple
from urllib.parse import urlsplit

import numpy as np

from pishgu_edge.errors import PishguError
from pishgu_edge.serve import BATCH_SIZE_HEADER


class LoadResult(NamedTuple):
    """What `http_load` measured: per request (in order of completion) the camera, the frame index,
    when it was sent (seconds from the start), the HTTP status (0: no answer: connection error or
    timeout), the latency in seconds, the batch size from the answer's header (0 if none), the body
    (if kept) and the error text (if any)."""

    seconds: float
    camera: np.ndarray
    frame: np.ndarray
    sent: np.ndarray
    status: np.ndarray
    latency: np.ndarray
    batch_size: np.ndarray
    bodies: List[Optional[bytes]]
    errors: List[str]

    @property
    def ok(self) -> np.ndarray:
        return self.status == 200

    def summary(self) -> Dict[str, Any]:
        """Frames per second answered with 200, p50/p99 latency (ms) of those, and the batch sizes seen
        (``{size: requests}``, and the request-weighted mean)."""
        ok = self.ok
        latency = self.latency[ok] * 1000.0
        sizes, counts = np.unique(self.batch_size[ok], return_counts=True)
        return {
            "requests": int(len(self.status)), "ok": int(ok.sum()), "failed": int((~ok).sum()),
            "seconds": round(self.seconds, 3), "frames_per_s": round(float(ok.sum()) / self.seconds, 1),
            "p50_ms": round(float(np.percentile(latency, 50)), 2) if len(latency) else None,
            "p99_ms": round(float(np.percentile(latency, 99)), 2) if len(latency) else None,
            "batch_sizes": {int(s): int(c) for s, c in zip(sizes, counts)},
            "mean_batch_size": round(float(self.batch_size[ok].mean()), 2) if ok.any() else None,
        }


def request_body(frame: Any) -> bytes:
    """The ``POST /predict`` body of a frame: an (n, t_in, 2) array or a {track_id: (t_in, 2)} mapping."""
    if isinstance(frame, Mapping):
        return json.dumps({"tracks": {str(k): np.asarray(v).tolist() for k, v in frame.items()}}).encode()
    return json.dumps({"positions": np.asarray(frame).tolist()}).encode()


def http_load(url: str, frames: Sequence[Any], cameras: int, seconds: float, timeout: float = 10.0,
              max_requests: int = 1_000_000, keep_bodies: bool = False,
              during: Optional[Any] = None) -> LoadResult:
    """`cameras` threads, each on its own keep-alive connection, send frames to ``POST url`` back to back
    (closed loop) for `seconds` (at most `max_requests` in all); camera c sends frames c, c + cameras, ...
    of `frames` cycled. Every request has a `timeout`; a failed one is recorded and the camera reconnects.
    `during` (a callable) runs in the calling thread once the cameras have started."""
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise PishguError(f"expected an http://host:port/path URL, got {url!r}")
    path = parts.path or "/"
    bodies = [request_body(f) for f in frames]
    records: List[Tuple[int, int, float, int, float, int, Optional[bytes], str]] = []
    lock = threading.Lock()
    count = [0]
    start = time.perf_counter()
    deadline = start + seconds

    def camera(c: int) -> None:
        connection = None
        i = c
        while time.perf_counter() < deadline:
            with lock:
                if count[0] >= max_requests:
                    break
                count[0] += 1
            k = i % len(bodies)
            i += cameras
            t0 = time.perf_counter()
            status, size, body, error = 0, 0, None, ""
            try:
                if connection is None:
                    connection = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=timeout)
                connection.request("POST", path, bodies[k], {"Content-Type": "application/json"})
                response = connection.getresponse()
                data = response.read()
                status, size = response.status, int(response.getheader(BATCH_SIZE_HEADER) or 0)
                body = data if keep_bodies or status != 200 else None
                if status != 200:
                    error = data[:2000].decode("utf-8", "replace")
            except (OSError, http.client.HTTPException) as e:
                error = f"{type(e).__name__}: {e}"
                if connection is not None:
                    connection.close()
                connection = None
            latency = time.perf_counter() - t0
            with lock:
                records.append((c, k, t0 - start, status, latency, size, body, error))
            if status == 0:
                time.sleep(0.05)  # no answer: do not spin on a dead connection
        if connection is not None:
            connection.close()

    threads = [threading.Thread(target=camera, args=(c,), daemon=True) for c in range(cameras)]
    for thread in threads:
        thread.start()
    if during is not None:
        during()
    for thread in threads:
        thread.join(seconds + timeout + 5.0)
    elapsed = time.perf_counter() - start
    with lock:
        rows = list(records)
    return LoadResult(
        seconds=elapsed,
        camera=np.array([r[0] for r in rows], dtype=np.int64),
        frame=np.array([r[1] for r in rows], dtype=np.int64),
        sent=np.array([r[2] for r in rows], dtype=np.float64),
        status=np.array([r[3] for r in rows], dtype=np.int64),
        latency=np.array([r[4] for r in rows], dtype=np.float64),
        batch_size=np.array([r[5] for r in rows], dtype=np.int64),
        bodies=[r[6] for r in rows],
        errors=[r[7] for r in rows],
    )
