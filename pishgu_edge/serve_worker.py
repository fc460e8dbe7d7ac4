"""The model of a `pishgu_edge.serve` replica, run in Ray actors of their own (`ModelWorker`, `LargeWorker`).

The replica keeps the HTTP side (limits, parsing, answers) and hands each batch to its worker. If the worker
process dies (killed, out of memory) the requests of that batch get a JSON 503 with ``Retry-After`` from the
replica, which is still there to answer, where a replica that died itself would leave them Ray's plain-text 500;
the worker restarts by itself (Ray's actor restarts) for the next batch. The worker is owned by its replica and
goes with it.

Large requests go to a second worker, `LargeWorker`, in a process of its own (started by the replica's first
request), one at a time: the largest bodies
arrive there unparsed (`LargeWorker.answer_body`), since reading a 20,000-subject frame, making its array and
writing its answer hold a Python process for about half a second (this host); in the replica, or beside the small
batches, that would stall everyone else's requests for as long.
"""
from typing import Any, Dict, List, Optional, Tuple

from . import serve_limits as limits
from .errors import ModelError, PishguError
from .predictor import Predictor
from .serve_limits import ServiceUnavailable

# One frame's outcome inside a batch: (result, error, batch size); exactly one of result and error is set.
Outcome = Tuple[Any, Optional[BaseException], int]


class ModelWorker:
    """One `Predictor`; the actor runs its calls one at a time in arrival order. Failures come back as values,
    never as Ray's wrapped exceptions (whose text carries a remote traceback)."""

    def __init__(self, model: str, threads: int, max_speed: Optional[float], max_subjects: int) -> None:
        self.max_subjects = max_subjects
        try:  # kept, not raised: Ray would hand the replica a traceback instead of the Predictor's message
            self.predictor, self.error = Predictor(model, threads=threads, max_speed=max_speed,
                                                   max_subjects=max_subjects), None
        except Exception as e:  # noqa: BLE001 - ModelError for a bad file, MemoryError, ...
            self.predictor, self.error = None, e

    def spec(self) -> Tuple[Any, Optional[BaseException]]:
        return (None, self.error) if self.predictor is None else (self.predictor.spec, None)

    def outcomes(self, frames: List[Any]) -> List[Outcome]:
        n = len(frames)
        # Each frame checked alone: a bad one gets its own error, the others are still predicted together.
        try:
            results = self.predictor.predict_frames(frames, errors="return")
            return [(None, r, n) if isinstance(r, PishguError) else (r, None, n) for r in results]
        except Exception:  # noqa: BLE001 - a failure of the combined run, whatever its kind: each frame alone
            pass
        outcomes: List[Outcome] = []
        for frame in frames:
            try:
                outcomes.append((self.predictor.predict(frame), None, n))
            except Exception as e:  # noqa: BLE001 - answered to its own request (400/422/500/503)
                outcomes.append((None, e, n))
        return outcomes

    def predict_frames(self, frames: List[Any]) -> Tuple[Any, Optional[BaseException]]:
        try:
            return self.predictor.predict_frames(frames), None
        except Exception as e:  # noqa: BLE001 - raised again in the replica, as itself
            return None, e


class LargeWorker(ModelWorker):
    """The replica's worker for large requests (a process of its own, so its Python work holds no one else's)."""

    def answer_body(self, body: bytes) -> Tuple[int, bytes, Dict[str, str]]:
        """(status, JSON bytes, headers) of a ``POST /predict`` body, answered as the replica would answer it
        (the same reader, checks, words and statuses)."""
        try:
            if self.predictor is None:
                raise self.error
            spec = self.predictor.spec
            frames, many = limits.frames_of(limits.parse_json(body), spec.t_in)
            limits.check_subjects(frames, self.max_subjects)
            frames = [limits.as_frame(frame, spec.t_in) for frame in frames]
            if many:
                futures, error = self.predict_frames(frames)
                if error is not None:
                    raise error
                return 200, limits.to_json_bytes(limits.predict_payload(spec.name, futures, True)), {}
            (result, error, size), = self.outcomes(frames)
            if error is not None:
                raise error
            return (200, limits.to_json_bytes(limits.predict_payload(spec.name, result, False)),
                    {limits.BATCH_SIZE_HEADER: str(size)})
        except Exception as e:  # noqa: BLE001 - every failure of this request is answered as JSON
            status, payload, headers = limits.error_answer(e)
            return status, limits.to_json_bytes(payload), headers


class WorkerLink:
    """In a replica: its `ModelWorker` and `LargeWorker` actors (on the replica's own node where they can be), and
    the calls to them. A lost worker raises `ServiceUnavailable` (503) for the calls in flight; Ray restarts it
    for the next ones."""

    def __init__(self, model: str, threads: int, max_speed: Optional[float], max_subjects: int) -> None:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)

        def start(cls: type) -> Any:  # unnamed: a named actor per replica made the Serve controller busy
            return ray.remote(cls).options(max_restarts=-1, max_task_retries=0, num_cpus=0, max_concurrency=1,
                                           scheduling_strategy=here).remote(model, threads, max_speed, max_subjects)

        self._start = start
        self._actor = start(ModelWorker)
        # started by the replica's first call, not here: a replica being replaced comes up as fast as before, and
        # not by the first large request either, which would pay the process's start (about 2 s of a core here)
        self._large: Any = None
        # the model's card, read by the worker: a model that does not load fails the replica's start here, saying why
        self.spec, error = ray.get(self._actor.spec.remote(), timeout=300)
        if error is not None:
            ray.kill(self._actor, no_restart=True)
            raise error if isinstance(error, PishguError) else ModelError(
                f"the model worker could not load {model!r}: {type(error).__name__}: {str(error)[:300]}")

    async def call(self, method: str, *args: Any, large: bool = False) -> Any:
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError

        if self._large is None:  # no await before this assignment: one start, whoever comes first
            self._large = self._start(LargeWorker)
        remote = getattr(self._large if large else self._actor, method)
        try:
            return await remote.remote(*args)
        except (ActorDiedError, ActorUnavailableError, RayActorError) as e:
            raise ServiceUnavailable(f"the model worker of this replica was lost ({type(e).__name__}); "
                                     "retry") from None

    async def outcomes(self, frames: List[Any], large: bool = False) -> List[Outcome]:
        try:
            return await self.call("outcomes", frames, large=large)
        except ServiceUnavailable as e:
            return [(None, e, len(frames))] * len(frames)

    async def predict_frames(self, frames: List[Any], large: bool = False) -> List[Any]:
        result, error = await self.call("predict_frames", frames, large=large)
        if error is not None:
            raise error
        return result


    async def answer_body(self, body: bytes) -> Tuple[int, bytes, Dict[str, str]]:
        """The large worker's whole answer to a ``POST /predict`` body (see `LargeWorker.answer_body`)."""
        try:
            return await self.call("answer_body", body, large=True)
        except ServiceUnavailable as e:
            status, payload, headers = limits.error_answer(e)
            return status, limits.to_json_bytes(payload), headers


__all__ = ["ModelWorker", "LargeWorker", "WorkerLink", "Outcome"]
