"""The samples a model is trained and scored on: windows of observed and true future positions, grouped
into scenes (one scene is one graph: every subject kept in one window of one file or scenario).

Built by `pishgu_edge.datasets`; shared by training (``export``) and ``pishgu-edge eval``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, NamedTuple, Sequence, Tuple

import numpy as np

from .errors import DataError

__all__ = ["Windows", "Scene", "concat_windows", "index_ranges"]


class Scene(NamedTuple):
    """One scene (one graph) of a :class:`Windows`."""

    index: int
    source: str
    first_frame: int
    track: np.ndarray  # int64 (n,)
    obs: np.ndarray  # float32 (n, T_in, 2)
    fut: np.ndarray  # float32 (n, T_out, 2)


@dataclass(frozen=True, eq=False)
class Windows:
    """Samples grouped into scenes.

    ``obs`` float32 (N, T_in, 2) observed positions, oldest first; ``fut`` float32 (N, T_out, 2)
    true future positions; ``scene`` int64 (N,) scene index of each sample (non-decreasing);
    ``scene_starts`` int64 (S+1,) so that scene ``s`` is ``scene_starts[s]:scene_starts[s+1]``;
    ``track`` int64 (N,) track id of each sample; ``scene_source`` (S,) the file or scenario each
    scene comes from and ``scene_frame`` int64 (S,) the frame id (or time step) of its first
    observed step.
    """

    obs: np.ndarray
    fut: np.ndarray
    scene: np.ndarray
    scene_starts: np.ndarray
    track: np.ndarray
    scene_source: Tuple[str, ...]
    scene_frame: np.ndarray

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        if self.obs.ndim != 3 or self.obs.shape[2] != 2 or self.fut.ndim != 3 \
                or self.fut.shape[2] != 2 or self.fut.shape[0] != n:
            raise DataError(f"Windows: obs {self.obs.shape} / fut {self.fut.shape} are not "
                            "(N, T_in, 2) / (N, T_out, 2)")
        s = len(self.scene_source)
        if self.scene.shape != (n,) or self.track.shape != (n,) \
                or self.scene_starts.shape != (s + 1,) or self.scene_frame.shape != (s,):
            raise DataError(f"Windows: inconsistent scene arrays for {n} samples / {s} scenes")
        if s and (self.scene_starts[0] != 0 or self.scene_starts[-1] != n
                  or np.any(np.diff(self.scene_starts) <= 0)):
            raise DataError("Windows: scene_starts must rise strictly from 0 to N")
        if not s and n:
            raise DataError("Windows: samples without scenes")

    # ---- sizes ----
    @property
    def n_samples(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_scenes(self) -> int:
        return len(self.scene_source)

    @property
    def t_in(self) -> int:
        return int(self.obs.shape[1])

    @property
    def t_out(self) -> int:
        return int(self.fut.shape[1])

    def __len__(self) -> int:
        return self.n_samples

    def scene_sizes(self) -> np.ndarray:
        """Subjects per scene, int64 (S,)."""
        return np.diff(self.scene_starts)

    # ---- access ----
    def scene_slice(self, i: int) -> slice:
        if not -self.n_scenes <= i < self.n_scenes:
            raise IndexError(f"scene {i} out of range for {self.n_scenes} scenes")
        i %= self.n_scenes
        return slice(int(self.scene_starts[i]), int(self.scene_starts[i + 1]))

    def get_scene(self, i: int) -> Scene:
        sl = self.scene_slice(i)
        i %= self.n_scenes
        return Scene(i, self.scene_source[i], int(self.scene_frame[i]), self.track[sl],
                     self.obs[sl], self.fut[sl])

    def scenes(self) -> Iterator[Scene]:
        """Iterate over the scenes in order."""
        for i in range(self.n_scenes):
            yield self.get_scene(i)

    def __iter__(self) -> Iterator[Scene]:
        return self.scenes()

    def take_scenes(self, indices: Sequence[int]) -> "Windows":
        """A new Windows holding the given scenes (in the given order), re-indexed from 0."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_scenes):
            raise IndexError(f"scene indices out of range for {self.n_scenes} scenes")
        sizes = self.scene_sizes()[idx]
        rows = index_ranges(self.scene_starts[idx], sizes)
        return Windows(
            obs=self.obs[rows], fut=self.fut[rows],
            scene=np.repeat(np.arange(idx.size, dtype=np.int64), sizes),
            scene_starts=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            track=self.track[rows],
            scene_source=tuple(self.scene_source[i] for i in idx),
            scene_frame=self.scene_frame[idx])

    @staticmethod
    def empty(t_in: int, t_out: int) -> "Windows":
        return Windows(obs=np.zeros((0, t_in, 2), np.float32), fut=np.zeros((0, t_out, 2), np.float32),
                       scene=np.zeros(0, np.int64), scene_starts=np.zeros(1, np.int64),
                       track=np.zeros(0, np.int64), scene_source=(),
                       scene_frame=np.zeros(0, np.int64))


def concat_windows(parts: Sequence[Windows]) -> Windows:
    """Concatenate several :class:`Windows` (same T_in / T_out); scenes are re-indexed in order."""
    parts = list(parts)
    if not parts:
        raise DataError("concat_windows: nothing to concatenate")
    t_in, t_out = parts[0].t_in, parts[0].t_out
    for w in parts[1:]:
        if (w.t_in, w.t_out) != (t_in, t_out):
            raise DataError(f"concat_windows: horizons differ ({t_in}/{t_out} vs {w.t_in}/{w.t_out})")
    if len(parts) == 1:
        return parts[0]
    scene_off = np.cumsum([0] + [w.n_scenes for w in parts[:-1]])
    sample_off = np.cumsum([0] + [w.n_samples for w in parts[:-1]])
    return Windows(
        obs=np.concatenate([w.obs for w in parts]),
        fut=np.concatenate([w.fut for w in parts]),
        scene=np.concatenate([w.scene + o for w, o in zip(parts, scene_off)]).astype(np.int64),
        scene_starts=np.concatenate(
            [[0]] + [w.scene_starts[1:] + o for w, o in zip(parts, sample_off)]).astype(np.int64),
        track=np.concatenate([w.track for w in parts]).astype(np.int64),
        scene_source=tuple(s for w in parts for s in w.scene_source),
        scene_frame=np.concatenate([w.scene_frame for w in parts]).astype(np.int64))


def index_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + l) for each (s, l), vectorised."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.cumsum(lengths) - lengths
    return np.repeat(np.asarray(starts, np.int64) - offs, lengths) + np.arange(total, dtype=np.int64)
