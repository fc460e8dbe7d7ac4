"""Many streams' updates predicted together: one `Predictor.predict_frames` call for all of them.

A site gateway or the service's camera shards update many `TrackStream`s at once; predicting each camera's ready
tracks alone would cost one model call per camera. `update_together` runs every update up to the windows it needs
(`TrackStream.updating`), predicts all of them in one call and hands each stream its own part back.
"""
import contextlib
from typing import Any, Callable, Dict, Generator, List, Mapping, Sequence, Tuple

import numpy as np

from .stream_batch import Waiting, accept_together, or_error, usual_updates
from .stream_result import StreamResult

__all__ = ["update_together", "run_update", "UpdateSteps"]

# An update in steps: yields the windows to predict, is sent the predictions, returns the StreamResult.
UpdateSteps = Generator[np.ndarray, Any, StreamResult]


def run_update(steps: UpdateSteps, predict_fn: Callable[[np.ndarray], Any]) -> StreamResult:
    """Drive one update's steps (`TrackStream.updating`) with `predict_fn`."""
    try:
        windows = next(steps)
    except StopIteration as done:  # nothing ready, or the same ready set as before
        return done.value
    try:
        out = predict_fn(windows)
    except Exception as exc:  # noqa: BLE001 - the stream words it as a ModelError
        out = exc
    try:
        steps.send(out)
    except StopIteration as done:
        return done.value
    raise RuntimeError("a stream update asks for one prediction")  # pragma: no cover


def update_together(predictor: Any, updates: Sequence[Tuple[Any, float, Mapping[Any, Any]]]) -> List[Any]:
    """Per ``(stream, timestamp, detections)`` (distinct streams), what ``stream.update(timestamp, detections)``
    returns, with the windows of all of them predicted by one ``predictor.predict_frames`` call (each frame checked
    alone: one that fails fails only its own update). A failing update's place holds its exception (InputError:
    that stream unchanged; ModelError: its detections kept, no prediction), the others are unaffected. The usual
    updates of streams that share a `SlotPool` are applied in one pass (`pishgu_edge.stream_batch`)."""
    out: List[Any] = [None] * len(updates)
    pools: Dict[int, Tuple[Any, List[Tuple[int, Any, Any, Any]]]] = {}
    for k, (stream, timestamp, detections) in enumerate(updates):
        pool = getattr(stream, "pool", None)
        if pool is not None:
            pools.setdefault(id(pool), (pool, []))[1].append((k, stream, timestamp, detections))
    pending: List[Tuple[int, UpdateSteps, Any]] = []
    waiting: List[Waiting] = []
    with contextlib.ExitStack() as held:  # the pools' locks, from the pass to the last prediction accepted
        one_by_one = set(range(len(updates)))
        for pool, entries in pools.values():
            held.enter_context(pool.lock)
            done, ready, rest = usual_updates(pool, entries)
            for k, result in done:
                out[k] = result
            waiting += ready
            one_by_one -= {k for k, _, _, _ in entries} - set(rest)
        try:
            for k in sorted(one_by_one):
                stream, timestamp, detections = updates[k]
                try:
                    steps = stream.updating(timestamp, detections)
                    pending.append((k, steps, next(steps)))
                except StopIteration as done:  # nothing to predict
                    out[k] = done.value
                except Exception as e:  # noqa: BLE001 - this update's answer; the others go on
                    out[k] = e
            if pending or waiting:
                futures = _predict_all(predictor, [windows for _, _, windows in pending] + [w.frame for w in waiting])
                for (k, steps, _), future in zip(pending, futures):
                    out[k] = _finish(steps, future)
                pending = []
                for w, result in zip(waiting, accept_together(waiting, futures[len(futures) - len(waiting):])):
                    out[w.position] = result
        finally:
            for _, steps, _ in pending:  # unwinding after an error of predict_frames itself: unlock the streams
                steps.close()
    return out


def _predict_all(predictor: Any, frames: List[Any]) -> List[Any]:
    try:
        return predictor.predict_frames(frames, errors="return")
    except Exception:  # noqa: BLE001 - the combined call failed (MemoryError, say): each frame alone
        return [or_error(predictor.predict, frame) for frame in frames]


def _finish(steps: UpdateSteps, future: Any) -> Any:
    try:
        steps.send(future)
    except StopIteration as done:
        return done.value
    except Exception as e:  # noqa: BLE001 - a ModelError of this stream
        return e
    steps.close()  # pragma: no cover - a stream update predicts once
    raise RuntimeError("a stream update asks for one prediction")  # pragma: no cover

