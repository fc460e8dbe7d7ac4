"""threads > 1 for the models whose graph allows splitting a call: one session per thread.

Fully connected models (they take context subjects) predict a large frame in row blocks, each block
with the rest of the frame as its context, so every GIN sum still sees the whole frame. Models with a
radius predict many frames in groups of whole frames (a neighbour list never leaves its frame), and a
single frame on one core (its lists are built first, on one core, so blocks would not gain). Both give
what one session gives, to float32 rounding, and always split a call alike. docs/speed.md has the figures.
"""
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from .card import CONTEXT_NAME, INPUT_NAME, NEIGHBOURS_NAME, OUTPUT_NAME

# Frames of at least this many subjects are split (below it one call on one core is as fast: benchmarks/floor.py).
SPLIT_MIN = 128
# Rows the calling thread's first block leads by: about a pool thread's wake-up latency (the best of 0 to 32 on
# benchmarks/floor.py's frames).
BLOCK_LEAD = 16

Feed = Dict[str, np.ndarray]


class Threads:
    """`sessions` (the first is the calling thread's) run at once: one call's row blocks or frame groups
    (`run`), or many frames dealt round them (`each`)."""

    def __init__(self, sessions: Sequence[Any], takes_context: bool) -> None:
        self.sessions = list(sessions)
        self._takes_context = takes_context
        self._pool = ThreadPoolExecutor(len(self.sessions) - 1, "pishgu-block")

    def run(self, feed: Feed, frame_index: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
        """The output of one call on `feed` split across the threads; None where it is not split (too few
        rows, or a single frame of a model with a radius): the caller runs it whole."""
        if len(feed[INPUT_NAME]) < SPLIT_MIN:
            return None
        blocks = self._row_blocks(feed) if self._takes_context else self._frame_groups(feed, frame_index)
        if not blocks:
            return None
        return np.concatenate(self._at_once(lambda block, session: session.run([OUTPUT_NAME], block)[0], blocks))

    def each(self, infer: Callable[[np.ndarray, Any], np.ndarray], arrays: List[np.ndarray]) -> List[np.ndarray]:
        """[infer(array, session) ...] with the frames dealt round the threads, each frame predicted whole (so
        exactly as one thread predicts it)."""
        k = len(self.sessions)
        parts = self._at_once(lambda b, session: [infer(a, session) for a in arrays[b::k]], range(k))
        out: List[np.ndarray] = [None] * len(arrays)  # type: ignore[list-item]
        for b, part in enumerate(parts):
            out[b::k] = part
        return out

    def _row_blocks(self, feed: Feed) -> List[Feed]:
        positions = feed[INPUT_NAME]
        bounds = block_bounds(len(positions), len(self.sessions))
        return [{INPUT_NAME: positions[lo:hi], CONTEXT_NAME: np.concatenate([positions[:lo], positions[hi:]])}
                for lo, hi in zip(bounds, bounds[1:])]

    def _frame_groups(self, feed: Feed, frame_index: Optional[np.ndarray]) -> Optional[List[Feed]]:
        """Many frames' inputs (frames in order) as groups of consecutive whole frames, about equal in rows,
        each complete with its own rows (its neighbour lists renumbered from its first row)."""
        steps = None if frame_index is None else np.diff(frame_index)
        if steps is None or not steps.any() or (steps < 0).any():  # one frame, or frames out of order
            return None
        starts = np.flatnonzero(steps) + 1  # where a frame begins
        n, k = len(frame_index), len(self.sessions)
        cuts = np.unique(starts[np.minimum(np.searchsorted(starts, n * np.arange(1, k) / k), len(starts) - 1)])
        bounds = [0, *cuts.tolist(), n]
        return [{name: np.where(value[lo:hi] >= 0, value[lo:hi] - lo, -1) if name == NEIGHBOURS_NAME else value[lo:hi]
                 for name, value in feed.items()} for lo, hi in zip(bounds, bounds[1:])]

    def _at_once(self, work: Callable[[Any, Any], Any], items: Sequence[Any]) -> List[Any]:
        """[work(item, session) for each item]: the first on the calling thread, the others on the pool, each on a
        session of its own. Every one finishes (or fails) before this returns; the first failure is raised."""
        pending = [self._pool.submit(work, item, session) for item, session in zip(items[1:], self.sessions[1:])]
        try:
            first = work(items[0], self.sessions[0])
        finally:
            errors = [p.exception() for p in pending]
        for error in errors:
            if error is not None:
                raise error
        return [first] + [p.result() for p in pending]


def block_bounds(n: int, k: int) -> List[int]:
    """Row bounds of k blocks of a frame of n: the calling thread's first block BLOCK_LEAD rows longer per other
    block, since the pool's threads start that much later (their wake-up); a rule of n and k alone, so that a
    frame is always split alike (the blocks' sums run in a fixed order: the same input, the same output)."""
    lead = min(BLOCK_LEAD * (k - 1), n // 2)
    first = (n + lead) // k
    rest = [first + (n - first) * b // (k - 1) for b in range(k)]
    return [0] + rest
