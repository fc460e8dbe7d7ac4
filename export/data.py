"""Training batches: whole scenes per step, with a frame index, and scene-level augmentation.

A batch holds several scenes (graphs) stacked along the subject axis; ``frame_index`` (n,) long
says which scene each subject belongs to, so the model's GIN never mixes scenes. Scenes are
shuffled (never split) with a caller-owned ``torch.Generator``, so a seed fixes the order.

Augmentation (:class:`Augment`) transforms WHOLE scenes (every subject of a scene together, its
observed and future positions alike) with torch ops on the batch:

* rotation by a uniform angle in [0, 2 pi) about the scene's centre (mean last observed position),
* reflection (y -> -y before the rotation) with probability 1/2,
* optional isotropic scale (uniform in [1 - s, 1 + s]) about the same centre,
* optional translation (normal, sigma metres per axis),
* optional time smoothing of each scene's whole window (observed and future steps, a Gaussian of a random
  width in [0, smooth] steps per scene), so sources annotated with different smoothing look alike,
* optional time reversal of whole scenes (observed and future steps read backwards, with a probability), so that
  a source's typical speed changes (slowing down towards signals) are not learnt as a rule of all roads,
* optional stretch along a scene's road axis (distances along it times (1 + stretch)^u, u uniform in [-1, 1],
  offsets across it kept), so speeds and gaps beyond the training roads' own keep their time gaps and lanes,
* optional bend (a scene's road axis laid onto a circular arc of a curvature uniform in [-bend, bend] 1/m, every
  subject with it: distances along the axis kept at the axis, lateral offsets kept), so straight roads teach curves;
  ``bend_accel`` bounds it by the lateral acceleration of the scene's fastest track (curvature times speed squared),
  as road design bounds a curve's radius by the speed driven on it, so fast roads do not learn hard turns,
* optional observation noise (observed steps only; targets clean): sigma per coordinate, or a level drawn
  per scene uniformly in [0, noise_max] so one model sees clean and tracker-like inputs (``noise_share``: the
  probability that a scene is noisy at all); ``noise_corr`` mixes in temporally correlated jitter (an AR(1) series of
  that coefficient, the same marginal sigma).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np
import torch

from pishgu_edge.datasets import Windows

__all__ = ["Batch", "SceneBatcher", "Augment", "bend_onto_arc", "full_batch"]


@dataclass
class Batch:
    obs: torch.Tensor  # (n, T_in, 2) float32, absolute
    fut: torch.Tensor  # (n, T_out, 2) float32, absolute
    frame_index: torch.Tensor  # (n,) long, 0..n_frames-1
    n_frames: int


def _ranges(starts: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """cat(arange(s, s + l) for s, l), vectorised."""
    total = int(lengths.sum())
    offs = torch.cumsum(lengths, 0) - lengths
    return torch.repeat_interleave(starts - offs, lengths) + torch.arange(total)


class SceneBatcher:
    """Iterate over ``windows`` in batches of ``batch_scenes`` whole scenes.

    ``shuffle`` permutes the scenes each pass with ``generator`` (the only source of randomness);
    the last, smaller batch is kept. ``max_subjects`` (optional) closes a batch early once it holds
    that many subjects, so one huge scene never makes a giant step.
    """

    def __init__(self, windows: Windows, batch_scenes: int = 64, shuffle: bool = True,
                 generator: Optional[torch.Generator] = None, max_subjects: Optional[int] = None):
        if batch_scenes < 1:
            raise ValueError(f"batch_scenes must be >= 1, got {batch_scenes}")
        if windows.n_scenes == 0:
            raise ValueError("no scenes to batch")
        self.obs = torch.from_numpy(np.ascontiguousarray(windows.obs, dtype=np.float32))
        self.fut = torch.from_numpy(np.ascontiguousarray(windows.fut, dtype=np.float32))
        starts = torch.from_numpy(np.asarray(windows.scene_starts, dtype=np.int64))
        self.starts, self.sizes = starts[:-1], starts[1:] - starts[:-1]
        self.batch_scenes, self.shuffle = int(batch_scenes), bool(shuffle)
        self.generator, self.max_subjects = generator, max_subjects
        self.n_scenes = windows.n_scenes

    def _groups(self, order: torch.Tensor):
        if self.max_subjects is None:
            yield from torch.split(order, self.batch_scenes)
            return
        group, count = [], 0
        for s in order.tolist():
            n = int(self.sizes[s])
            if group and (len(group) >= self.batch_scenes or count + n > self.max_subjects):
                yield torch.tensor(group, dtype=torch.long)
                group, count = [], 0
            group.append(s)
            count += n
        if group:
            yield torch.tensor(group, dtype=torch.long)

    def __len__(self) -> int:
        if self.max_subjects is None:
            return math.ceil(self.n_scenes / self.batch_scenes)
        return sum(1 for _ in self._groups(torch.arange(self.n_scenes)))

    def batch_of(self, scenes: torch.Tensor) -> Batch:
        sizes = self.sizes[scenes]
        rows = _ranges(self.starts[scenes], sizes)
        frame_index = torch.repeat_interleave(torch.arange(len(scenes)), sizes)
        return Batch(self.obs[rows], self.fut[rows], frame_index, int(len(scenes)))

    def __iter__(self) -> Iterator[Batch]:
        if self.shuffle:
            order = torch.randperm(self.n_scenes, generator=self.generator)
        else:
            order = torch.arange(self.n_scenes)
        for group in self._groups(order):
            yield self.batch_of(group)


def full_batch(windows: Windows) -> Batch:
    """All scenes of ``windows`` as one batch, in order (for evaluation in eval mode)."""
    b = SceneBatcher(windows, batch_scenes=max(1, windows.n_scenes), shuffle=False)
    return b.batch_of(torch.arange(b.n_scenes))


@dataclass(frozen=True)
class Augment:
    """Scene-level random transforms; see the module docstring. All off = identity."""

    rotate: bool = True
    reflect: bool = True
    scale: float = 0.0  # scale factor uniform in [1 - scale, 1 + scale]
    translate: float = 0.0  # sigma of a normal shift per axis
    noise: float = 0.0  # sigma of per-coordinate noise on observed positions
    noise_max: float = 0.0  # per scene, a noise sigma uniform in [0, noise_max] (added to ``noise``)
    noise_corr: float = 0.0  # AR(1) coefficient of the noise along time (0 = white)
    noise_share: float = 1.0  # the probability that a scene gets the noise at all (the rest stay clean)
    smooth: float = 0.0  # per scene, a Gaussian time smoothing of width uniform in [0, smooth] steps
    bend: float = 0.0  # per scene, the road laid onto an arc of curvature uniform in [-bend, bend] (1/m)
    bend_share: float = 1.0  # the probability that a scene is bent at all (the rest keep their straight roads)
    bend_accel: float = 0.0  # the bend's curvature range scaled down to at most this over the fastest speed squared
    #                          (position units per step squared; 0 = off)
    reverse: float = 0.0  # per scene, the probability that its whole window is read backwards in time
    stretch: float = 0.0  # per scene, distances along the road x (1 + stretch)^u, u uniform in [-1, 1]

    @property
    def active(self) -> bool:
        return (self.rotate or self.reflect or self.scale > 0 or self.translate > 0 or self.noise > 0
                or self.noise_max > 0 or self.smooth > 0 or self.bend > 0 or self.reverse > 0 or self.stretch > 0)

    def __call__(self, batch: Batch, generator: Optional[torch.Generator] = None) -> Batch:
        if not self.active:
            return batch
        g, s, dtype = generator, batch.n_frames, batch.obs.dtype
        # One 2x2 matrix per scene: rotation @ reflection, times scale.
        theta = torch.rand(s, generator=g, dtype=dtype) * (2 * math.pi) if self.rotate \
            else torch.zeros(s, dtype=dtype)
        flip = (torch.rand(s, generator=g, dtype=dtype) < 0.5).to(dtype) if self.reflect \
            else torch.zeros(s, dtype=dtype)
        sign = 1.0 - 2.0 * flip  # -1: reflect y before rotating
        c, sn = torch.cos(theta), torch.sin(theta)
        m = torch.stack([torch.stack([c, -sn * sign], -1), torch.stack([sn, c * sign], -1)], -2)
        if self.scale > 0:
            k = 1.0 + (torch.rand(s, generator=g, dtype=dtype) * 2 - 1) * self.scale
            m = m * k[:, None, None]
        shift = torch.randn(s, 2, generator=g, dtype=dtype) * self.translate if self.translate > 0 \
            else torch.zeros(s, 2, dtype=dtype)
        fi = batch.frame_index
        # Scene centre: mean last observed position of its subjects.
        counts = torch.zeros(s, dtype=dtype).index_add_(0, fi, torch.ones(len(fi), dtype=dtype))
        centre = torch.zeros(s, 2, dtype=dtype).index_add_(0, fi, batch.obs[:, -1]) / counts[:, None]
        mi, ci, ti = m[fi], centre[fi][:, None], (centre + shift)[fi][:, None]

        def apply(p):  # p (n, T, 2); row vectors: p' = (p - c) M^T + c + shift
            return torch.einsum("ntj,nij->nti", p - ci, mi) + ti

        obs, fut, n_obs = batch.obs, batch.fut, batch.obs.shape[1]
        if self.reverse > 0:  # first: everything after sees the reversed scene as any other
            backwards = (torch.rand(s, generator=g, dtype=dtype) < self.reverse)[fi]
            whole = torch.cat([obs, fut], 1)
            whole = torch.where(backwards[:, None, None], whole.flip(1), whole)
            obs, fut = whole[:, :n_obs], whole[:, n_obs:]
        if self.stretch > 0:  # before the bend and the rotation, along the scene's straight road
            factor = (1 + self.stretch) ** (torch.rand(s, generator=g, dtype=dtype) * 2 - 1)
            whole = stretch_along(torch.cat([obs, fut], 1), centre[fi], road_axis(obs, fut, fi, s)[fi], factor[fi])
            obs, fut = whole[:, :n_obs], whole[:, n_obs:]
        if self.bend > 0:  # before the rotation: the arc's axis is the scene's own direction of travel
            curvature = (torch.rand(s, generator=g, dtype=dtype) * 2 - 1) * self.bend
            if self.bend_share < 1:  # drawn only then, so recipes without it keep their random stream
                curvature = curvature * (torch.rand(s, generator=g, dtype=dtype) < self.bend_share).to(dtype)
            if self.bend_accel > 0:  # scales the draw (draws nothing), so the random stream is the one without it
                speed = (fut[:, -1] - obs[:, 0]).norm(dim=-1) / (obs.shape[1] + fut.shape[1] - 1)  # per step
                fastest = torch.zeros(s, dtype=dtype).scatter_reduce(0, fi, speed, "amax")
                curvature = curvature * (self.bend_accel / (self.bend * fastest ** 2).clamp_min(1e-30)).clamp(max=1)
            axis = road_axis(obs, fut, fi, s)
            whole = bend_onto_arc(torch.cat([obs, fut], 1), centre[fi], axis[fi], curvature[fi])
            obs, fut = whole[:, :n_obs], whole[:, n_obs:]
        obs, fut = apply(obs), apply(fut)
        if self.smooth > 0:
            width = torch.rand(s, generator=g, dtype=dtype)[fi] * self.smooth
            whole = smooth_in_time(torch.cat([obs, fut], 1), width, math.ceil(3 * self.smooth))
            obs, fut = whole[:, :n_obs], whole[:, n_obs:]
        if self.noise > 0 or self.noise_max > 0:
            sigma = self.noise + torch.rand(s, generator=g, dtype=dtype)[fi] * self.noise_max
            if self.noise_share < 1:  # drawn only then, so recipes without it keep their random stream
                sigma = sigma * (torch.rand(s, generator=g, dtype=dtype) < self.noise_share).to(dtype)[fi]
            obs = obs + jitter(obs.shape, self.noise_corr, g, dtype) * sigma[:, None, None]
        return Batch(obs, fut, fi, s)


def road_axis(obs: torch.Tensor, fut: torch.Tensor, frame_index: torch.Tensor, n_frames: int) -> torch.Tensor:
    """Each scene's road direction (n_frames,) in radians, up to sign: the mean of its tracks' directions of travel
    (first observed to last future position) as doubled angles weighted by distance, so opposite lanes agree."""
    travel = fut[:, -1] - obs[:, 0]
    doubled = torch.atan2(2 * travel[:, 0] * travel[:, 1], travel[:, 0] ** 2 - travel[:, 1] ** 2)
    weight, zeros = travel.norm(dim=1), torch.zeros(n_frames, dtype=obs.dtype)
    return 0.5 * torch.atan2(zeros.index_add(0, frame_index, weight * torch.sin(doubled)),
                             zeros.index_add(0, frame_index, weight * torch.cos(doubled)))


def stretch_along(p: torch.Tensor, centre: torch.Tensor, axis: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Each track of p (n, T, 2) with its offset from `centre` (n, 2) along the road `axis` (n,) radians times
    `factor` (n,), the offset across unchanged: speeds, accelerations and gaps along the road scale together
    (the same time gaps at another speed), lanes keep their width."""
    u = torch.stack([torch.cos(axis), torch.sin(axis)], -1)[:, None]  # (n, 1, 2)
    along = ((p - centre[:, None]) * u).sum(-1, keepdim=True)
    return p + (factor[:, None, None] - 1) * along * u


def bend_onto_arc(p: torch.Tensor, centre: torch.Tensor, axis: torch.Tensor, curvature: torch.Tensor) -> torch.Tensor:
    """Each track of p (n, T, 2) in the frame of its scene (`centre` (n, 2), road `axis` (n,) radians) with the
    axis laid onto a circle of `curvature` (n,) 1/m (> 0 bends left, 0 leaves it unchanged): a point `a` along the
    axis and `b` across it goes to arc length `a` on the circle of radius 1/curvature - b about the same centre."""
    c, s = torch.cos(axis)[:, None], torch.sin(axis)[:, None]
    d = p - centre[:, None]
    a, b = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    k = curvature[:, None]
    angle = k * a
    # sin(ka)/k and (1 - cos(ka))/k through sinc, exact and finite at k = 0
    along = (1 - k * b) * a * torch.sinc(angle / math.pi)
    across = b * torch.cos(angle) + 0.5 * k * a * a * torch.sinc(angle / (2 * math.pi)) ** 2
    return torch.stack([along * c - across * s, along * s + across * c], -1) + centre[:, None]


def smooth_in_time(p: torch.Tensor, width: torch.Tensor, half: int) -> torch.Tensor:
    """Each track of p (n, T, 2) smoothed by a Gaussian of its own ``width`` (n,) steps (0 = unchanged).

    The ends are padded by point reflection (2 p[0] - p[k]), so a straight, steady track is unchanged and
    no end is pulled towards the middle."""
    left = 2 * p[:, :1] - p[:, 1:half + 1].flip(1)
    right = 2 * p[:, -1:] - p[:, -half - 1:-1].flip(1)
    padded = torch.cat([left, p, right], 1)
    offsets = torch.arange(-half, half + 1, dtype=p.dtype)
    weights = torch.exp(-0.5 * (offsets[None] / width.clamp_min(1e-3)[:, None]) ** 2)
    weights = weights / weights.sum(1, keepdim=True)  # width 0: all weight on the middle tap
    t = p.shape[1]
    windows = padded.unfold(1, 2 * half + 1, 1)[:, :t]  # (n, T, 2, taps)
    return (windows * weights[:, None, None, :]).sum(-1)


def jitter(shape, corr: float, generator, dtype) -> torch.Tensor:
    """Standard normal noise of ``shape`` (n, T, 2), AR(1)-correlated along T with coefficient ``corr``."""
    white = torch.randn(shape, generator=generator, dtype=dtype)
    if not corr:
        return white
    out = [white[:, 0]]
    keep = math.sqrt(1 - corr * corr)  # the stationary sigma stays 1
    for t in range(1, shape[1]):
        out.append(corr * out[-1] + keep * white[:, t])
    return torch.stack(out, 1)
