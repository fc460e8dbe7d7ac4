"""Timing support shared by ``pishgu-edge bench`` and ``benchmarks/``: frames of realistic size and
one timing loop.

Frames
------
:func:`frame_sizes` draws each frame's subject count from a Poisson distribution with the domain's
mean subjects per frame (the paper's Tables 1 and 4, ``Domain.frame_subjects``: NGSIM 158, UCY 8,
ETH 3, VIRAT 5), clipped to [1, the domain's maximum]. :func:`synthetic_frames` fills them with
random walks at plausible speeds in the model's units and frame rate (pedestrians about 1.3 m/s,
vehicles about 15 m/s along a road, VIRAT about 20 px/s), spread over a scene of plausible size,
so that `Predictor`'s speed check passes and the numbers the network sees look like real ones.

Timing
------
:func:`time_calls` times a function call by call, in wall time and in the calling thread's CPU
time (with one onnxruntime thread the call runs on the caller, and CPU time does not count the
time other processes held the core: compare it with wall time on a shared machine).
:func:`interleaved` times several functions in alternating short bursts, so that machine noise
hits them alike, and gives per function the median time per call of every round.
"""
import platform
import sys
import time
from typing import Any, Callable, Dict, Hashable, List, Mapping, NamedTuple, Optional, Sequence, Union

import numpy as np

from .datasets import load_windows
from .domains import Domain
from .errors import DataError, PishguError

try:
    import resource
except ImportError:  # not on Windows
    resource = None

__all__ = ["frame_sizes", "synthetic_frames", "Timing", "time_calls", "interleaved", "cpu_model", "cpu_signature",
           "peak_rss_mb", "data_frames", "percentiles", "time_frames", "frame_summary", "measure_predictor"]

# Typical speed (units per second) and scene size (units) of synthetic subjects.
_SPEED = {("vehicles", "m"): 15.0, ("pedestrians", "m"): 1.3, ("pedestrians", "px"): 20.0}
_SCENE = {("vehicles", "m"): 600.0, ("pedestrians", "m"): 20.0, ("pedestrians", "px"): 1000.0}


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
def frame_sizes(domain: Domain, count: int, rng: np.random.Generator, subjects: Optional[int] = None) -> List[int]:
    """`count` subject counts: fixed `subjects`, else Poisson(mean) clipped to [1, max] of the domain."""
    if subjects is not None:
        return [int(subjects)] * count
    mean, most = domain.frame_subjects
    if mean < 1:
        raise PishguError(f"domain {domain.name!r} has no subjects-per-frame statistics; pass --subjects N")
    return np.clip(rng.poisson(mean, count), 1, max(most, 1)).astype(int).tolist()


def synthetic_frames(domain: Domain, sizes: Sequence[int], rng: np.random.Generator) -> List[np.ndarray]:
    """One float32 (n, t_in, 2) frame per entry of `sizes`: random walks at plausible speeds."""
    kind = (domain.subjects, domain.units)
    speed = _SPEED.get(kind, 1.3)
    scene = _SCENE.get(kind, 20.0)
    dt = 1.0 / domain.fps
    frames = []
    for n in sizes:
        if domain.subjects == "vehicles":  # along a road (+y), a few lanes wide
            start = np.stack([rng.uniform(0, 20, n), rng.uniform(0, scene, n)], -1)
            heading = np.full(n, np.pi / 2) + rng.normal(0, 0.02, n)
            v0 = np.clip(rng.normal(speed, 0.25 * speed, n), 0.2 * speed, None)
        else:
            start = rng.uniform(0, scene, (n, 2))
            heading = rng.uniform(-np.pi, np.pi, n)
            v0 = np.clip(rng.normal(speed, 0.3 * speed, n), 0.0, None)
        velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * v0[:, None]  # (n, 2)
        # Velocity drifts as a random walk (5% of the speed per step).
        drift = np.cumsum(rng.normal(0, 0.05 * speed, (n, domain.t_in, 2)), axis=1)
        steps = (velocity[:, None, :] + drift) * dt
        steps[:, 0] = 0.0
        frames.append((start[:, None, :] + np.cumsum(steps, axis=1)).astype(np.float32))
    return frames


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------
class Timing(NamedTuple):
    """Seconds, float64 arrays: per call (:func:`time_calls`) or per round (:func:`interleaved`);
    ``wall`` the wall-clock time, ``cpu`` the calling thread's CPU time."""

    wall: np.ndarray
    cpu: np.ndarray


def _args(items: Optional[Sequence[Any]], i: int) -> tuple:
    return () if items is None else (items[i % len(items)],)


def time_calls(fn: Callable[..., Any], items: Optional[Sequence[Any]] = None, calls: Optional[int] = None,
               seconds: Optional[float] = None, warmup: int = 0, start: int = 0,
               on_call: Optional[Callable[[], Any]] = None) -> Timing:
    """Call ``fn(item)`` on `items` cycled (``fn()`` without items): `warmup` calls untimed (items
    0, 1, ...), then timed one call at a time from item `start` on, until `calls` calls are done or
    `seconds` have passed (at least 3 calls then); either may be None, not both. ``on_call`` runs
    after each timed call, outside the timing (a progress bar)."""
    if calls is None and seconds is None:
        raise ValueError("time_calls: give calls or seconds")
    for i in range(warmup):
        fn(*_args(items, i))
    wall, cpu = [], []
    clock, cpu_clock = time.perf_counter, time.thread_time
    deadline = None if seconds is None else clock() + seconds
    i = 0
    while (calls is None or i < calls) and (deadline is None or clock() < deadline or i < 3):
        args = _args(items, start + i)
        c0, t0 = cpu_clock(), clock()
        fn(*args)
        wall.append(clock() - t0)
        cpu.append(cpu_clock() - c0)
        i += 1
        if on_call is not None:
            on_call()
    return Timing(np.asarray(wall, dtype=np.float64), np.asarray(cpu, dtype=np.float64))


def interleaved(fns: Mapping[Hashable, Callable[..., Any]], rounds: int, calls: Union[int, Mapping[Hashable, int]],
                items: Optional[Sequence[Any]] = None, warmup: int = 0) -> Dict[Hashable, Timing]:
    """Time every function of `fns` for a burst of `calls` calls (one count, or one per function)
    per round, `rounds` rounds, after `warmup` untimed calls each. Every function sees the same
    `items` (cycled, as in :func:`time_calls`, continuing from round to round). Returns per function
    the median wall and CPU time per call of each round (one entry per round): compare functions
    round by round (the median of per-round ratios) to cancel machine noise."""
    count = calls if isinstance(calls, Mapping) else {name: calls for name in fns}
    for fn in fns.values():
        time_calls(fn, items, calls=0, warmup=warmup)
    wall: Dict[Hashable, List[float]] = {name: [] for name in fns}
    cpu: Dict[Hashable, List[float]] = {name: [] for name in fns}
    for r in range(rounds):
        for name, fn in fns.items():
            t = time_calls(fn, items, calls=count[name], start=r * count[name])
            wall[name].append(float(np.median(t.wall)))
            cpu[name].append(float(np.median(t.cpu)))
    return {name: Timing(np.asarray(wall[name]), np.asarray(cpu[name])) for name in fns}


# --------------------------------------------------------------------------------------------
# The machine
# --------------------------------------------------------------------------------------------
def _cpuinfo(keys: Sequence[str], path: str = "/proc/cpuinfo") -> Dict[str, str]:
    """The first value of each of `keys` (lower case) in /proc/cpuinfo; none where it is not there."""
    found: Dict[str, str] = {}
    try:
        with open(path) as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in keys and key not in found:
                    found[key] = value.strip()
    except OSError:
        pass
    return found


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name, as far as the platform tells."""
    return (_cpuinfo(("model name",), cpuinfo).get("model name") or platform.processor() or platform.machine()
            or "unknown")


def cpu_signature(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The model name with the family and model numbers where /proc/cpuinfo gives them: two CPU generations that
    share a name ("AMD EPYC" in a VM) differ there (the latency guard keeps one baseline per signature)."""
    fields = _cpuinfo(("cpu family", "model"), cpuinfo)
    numbers = ", ".join(f"{k} {fields[k]}" for k in ("cpu family", "model") if k in fields)
    return f"{cpu_model(cpuinfo)} ({numbers})" if numbers else cpu_model(cpuinfo)


def peak_rss_mb() -> Optional[float]:
    """This process's peak resident memory in MB (None where the platform does not say)."""
    if resource is None:
        return None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)  # bytes on macOS, KiB elsewhere


# ---- what pishgu-edge bench measures -----------------------------------------------------------------
def data_frames(path: str, domain: Domain, limit: int = 100_000) -> List[np.ndarray]:
    """The scenes of a data file (Social-GAN text or folder, US-101 CSV, vehicle CSV or folder) as frames."""
    windows = load_windows(path, domain, split="all" if domain.name in ("us101", "ngsim", "vehicle") else "test")
    frames = [scene.obs for _, scene in zip(range(limit), windows.scenes())]
    if not frames:
        raise DataError(f"{path}: no scenes with {domain.t_in} + {domain.t_out} steps to replay")
    return frames


def percentiles(ms: np.ndarray) -> Dict[str, float]:
    return {"p50": float(np.percentile(ms, 50)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "mean": float(ms.mean()), "min": float(ms.min())}


def time_frames(fn, frames: Sequence[np.ndarray], max_frames: Optional[int], seconds: Optional[float],
                warmup: int = 10, progress: bool = False, desc: str = "frames") -> Dict[str, Any]:
    """Call fn(frame) on `frames` (cycled): `warmup` untimed, then timed until `max_frames` calls or
    `seconds` (either may be None, not both). Returns the per-call times (ms) and subject counts."""
    bar = None
    if progress:
        try:
            from tqdm import tqdm  # optional: a progress bar on long runs

            bar = tqdm(total=max_frames, desc=desc, unit="frame", leave=False, file=sys.stderr)
        except ImportError:
            bar = None
    t = time_calls(fn, frames, max_frames, seconds, warmup, on_call=None if bar is None else bar.update)
    if bar is not None:
        bar.close()
    sizes = [frames[i % len(frames)].shape[0] for i in range(len(t.wall))]
    return {"ms": t.wall * 1e3, "cpu_ms": t.cpu * 1e3, "subjects": np.asarray(sizes)}


def frame_summary(result: Dict[str, Any]) -> Dict[str, Any]:
    ms, subjects = result["ms"], result["subjects"]
    total_s = float(ms.sum()) / 1e3
    return {"frame_ms": percentiles(ms), "per_sample_ms": float(ms.sum() / max(int(subjects.sum()), 1)),
            "fps": float(len(ms) / total_s) if total_s > 0 else float("inf"), "frames": int(len(ms))}

def measure_predictor(predictor: Any, frames: Sequence[np.ndarray], max_frames: Optional[int],
                      seconds: Optional[float], warmup: int = 10, progress: bool = False,
                      per_sample: bool = False) -> Dict[str, Any]:
    """What ``pishgu-edge bench`` measures of a `Predictor`: one `predict` call per frame (`time_frames`), the
    raw onnxruntime session on the same frames (its inputs prepared outside the timing), the calling thread's
    CPU time per frame, and with `per_sample` the paper's protocol (one subject per call)."""
    batched = time_frames(predictor.predict, frames, max_frames, seconds, warmup, progress, "batched")
    used = [frames[i % len(frames)] for i in range(min(len(batched["ms"]), len(frames)))]
    session = predictor.session  # the raw onnxruntime call, for what Predictor's checks cost
    feed_of = {id(f): predictor.session_inputs(f) for f in used}  # prepared outside the timing
    raw = time_frames(lambda f: session.run(None, feed_of[id(f)]), used, len(batched["ms"]), seconds, warmup)
    subjects = batched["subjects"]
    result = dict(frame_summary(batched), subjects_per_frame=float(subjects.mean()), subjects_min=int(subjects.min()),
                  subjects_max=int(subjects.max()), session_frame_ms=frame_summary(raw)["frame_ms"],
                  # CPU time of the calling thread per frame: with one thread, what the frame costs without the
                  # time other processes held the core (a noisy shared machine inflates wall time, not this).
                  frame_cpu_ms=percentiles(batched["cpu_ms"]))
    if per_sample:
        count = max(3, min(len(batched["ms"]), 200))

        def one_by_one(frame):
            for i in range(frame.shape[0]):
                predictor.predict(frame[i: i + 1])

        single = frame_summary(time_frames(one_by_one, used or frames, count, seconds, min(warmup, 3),
                                           progress, "per-sample"))
        result["per_sample_protocol"] = {
            "frame_ms": single["frame_ms"], "per_sample_ms": single["per_sample_ms"], "fps": single["fps"],
            "frames": single["frames"],
            "batched_speedup": single["frame_ms"]["mean"] / result["frame_ms"]["mean"],
        }
    return result
