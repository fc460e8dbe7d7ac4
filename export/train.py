"""`python -m export train`: train a Pishgu model on ETH/UCY (one leave-one-out split) or US-101.

Seeded and reproducible (one seed -> one result on a given machine and thread count), a tqdm bar
with loss and validation ADE, best-on-validation checkpointing, resumable (``--resume`` picks up
``last.pt`` of the run folder: model, optimizer, scheduler, RNG, epoch, history), and at the end
the best-validation checkpoint is exported to ONNX with a model card whose ``metrics`` hold the
validation and test ADE/FDE measured through the exported file by ``Predictor`` and
``pishgu_edge.evaluate`` (one call per scene, exactly as ``pishgu-edge eval`` scores it).

Validation is the split's ``val/`` folder for ETH/UCY and the validation scenarios for US-101;
test numbers are measured and reported, never used to choose anything. Data and run folders are
flags, relative to the working directory (defaults ``../shared/data`` and ``runs/``).

Python API (used by the tests): :class:`TrainOptions`, :func:`fit`, :func:`export_model`,
:func:`load_data`.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import shlex
import sys
import time
import typing
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from pishgu_edge.card import ModelSpec
from pishgu_edge.datasets import sgan_windows, us101_windows, vehicle_windows
from pishgu_edge.domains import ETH_UCY_SPLITS, EXTRA_PEDESTRIAN_SETS, EXTRA_VEHICLE_SETS, Domain, get_domain
from pishgu_edge.evaluate import cv_predict_fn, evaluate, noisy_windows, score
from pishgu_edge.predictor import Predictor
from pishgu_edge.windows import Windows, concat_windows

from .data import Augment, SceneBatcher
from .model import Pishgu, PishguConfig, count_parameters, field_help

DEFAULT_DATA = Path("../shared/data")  # relative to the working directory: run from the checkout
DEFAULT_RUNS = Path("runs")
US101_CSV = "ngsim_us101_commonroad/us101_scenarios.csv"
LOSSES = ("l2", "l2sum", "l2final", "mse", "smoothl1")
SCHEDULES = ("none", "cosine", "onecycle", "step")
MAX_PARAMETERS = 150_000
SPEED_BIN = 2.0  # width of --speed-balance's bins, in the domain's units per second
SPEED_WEIGHT_CAP = 10.0  # no window weighs more than this many average windows (a bin of a few windows)
VEHICLE_ROADS = ("us101",) + EXTRA_VEHICLE_SETS  # what the general vehicle model's LODO holds out
# Per-domain defaults of the CLI (the shipped recipe): US-101 has ~10x fewer scenes per epoch.
DOMAIN_DEFAULTS = {"eth_ucy": {"epochs": 60, "batch_scenes": 64},
                   "us101": {"epochs": 100, "batch_scenes": 8},
                   "pedestrian": {"epochs": 60, "batch_scenes": 64},
                   "vehicle": {"epochs": 100, "batch_scenes": 8}}


# --------------------------------------------------------------------------------------------
# Options: one frozen dataclass holding the model's config; the CLI flags are generated from both
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainOptions:
    # The network (t_in and t_out are replaced by the domain's); its fields are flags too (--frame, ...).
    model: PishguConfig = field(default_factory=PishguConfig.edge)
    epochs: int = field(default=60, metadata=field_help("passes over the training scenes", per_domain=True))
    lr: float = field(default=3e-3, metadata=field_help("peak learning rate (AdamW)"))
    batch_scenes: int = field(default=64, metadata=field_help("scenes per step", per_domain=True))
    seed: int = field(default=0, metadata=field_help("seed of initialisation, shuffling and augmentation"))
    augment: str = field(default="rotate,reflect", metadata=field_help(
        "scene-level augmentation: comma list of rotate, reflect, or none"))
    aug_scale: float = field(default=0.0, metadata=field_help("random scale 1 +- S"))
    aug_translate: float = field(default=0.0, metadata=field_help("random shift sigma"))
    aug_noise: float = field(default=0.0, metadata=field_help("input noise sigma"))
    aug_noise_max: float = field(default=0.0, metadata=field_help(
        "per scene, extra input noise of a sigma drawn uniformly in [0, this] (clean and tracker-like inputs)"))
    aug_noise_share: float = field(default=1.0, metadata=field_help(
        "the probability that a scene gets the input noise at all (the others stay clean, as annotations are)"))
    aug_noise_corr: float = field(default=0.0, metadata=field_help(
        "AR(1) coefficient of the input noise along time (0 = white; jitter that lasts a few steps)"))
    aug_smooth: float = field(default=0.0, metadata=field_help(
        "per scene, Gaussian time smoothing of the whole window, width uniform in [0, this] steps"))
    aug_bend: float = field(default=0.0, metadata=field_help(
        "per scene, the road laid onto an arc of curvature uniform in [-this, this] 1/m (curves from straight roads)"))
    aug_bend_share: float = field(default=1.0, metadata=field_help(
        "the probability that a scene is bent by --aug-bend (the others keep their straight roads)"))
    aug_bend_accel: float = field(default=0.0, metadata=field_help(
        "m/s^2: per scene, the bend's curvature range scaled down so that its fastest track turns at most this "
        "hard (curvature x speed^2), as curves are built for the speeds driven on them (0 = off)"))
    aug_reverse: float = field(default=0.0, metadata=field_help(
        "per scene, the probability of reading its whole window backwards in time (one source's speed changes, "
        "e.g. slowing down towards signals, not learnt as a rule)"))
    aug_stretch: float = field(default=0.0, metadata=field_help(
        "per scene, distances along the road times (1 + this)^u, u uniform in [-1, 1]: speeds and gaps beyond the "
        "training roads' own, lanes unchanged"))
    val_noise: float = field(default=0.0, metadata=field_help(
        "pick the best epoch on validation inputs with seeded Gaussian noise of this sigma (noise seed 0); "
        "the exported card's figures stay clean"))
    loss: str = field(default="l2", metadata=field_help(
        "l2: mean L2 displacement (ADE); l2sum: summed over steps; l2final: ADE + the last step's (FDE); mse; "
        "smoothl1", choices=LOSSES))
    huber_beta: float = field(default=0.1, metadata=field_help("beta of smoothl1"))
    weight_decay: float = field(default=0.0, metadata=field_help("AdamW decoupled decay"))
    schedule: str = field(default="cosine", metadata=field_help("learning-rate schedule", choices=SCHEDULES))
    warmup_epochs: int = field(default=0, metadata=field_help("linear warm-up epochs"))
    clip: float = field(default=1.0, metadata=field_help("gradient norm clip (0 = off)"))
    ema: float = field(default=0.0, metadata=field_help(
        "exponential moving average of weights per step (0 = off); validated and exported"))
    base_loss: float = field(default=0.0, metadata=field_help(
        "weight of a second loss on the kinematic base alone (the prediction without its residual), so the "
        "kinematic choice itself learns the best baseline for each window's noise rather than leaving it to the "
        "residual (0 = off; needs --kinematic-choice)"))
    ema_epochs: float = field(default=0.0, metadata=field_help(
        "the same average with its horizon in epochs: per-step decay 1 - 1 / (this x steps per epoch), so "
        "training sets of any size average the same share of their schedule (0 = off; not with --ema)"))
    speed_balance: float = field(default=0.0, metadata=field_help(
        "weight each training window by (share of its recorded speed's 2 m/s bin)^-this, mean 1, at most "
        f"{SPEED_WEIGHT_CAP:g}: speeds that the training sources hold few of count as much as common ones "
        "(0 = off, 1 = every speed bin weighs the same)"))
    threads: int = field(default=1, metadata=field_help("torch threads", reproduce=False))

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.epochs < 1 or self.batch_scenes < 1 or not self.lr > 0 or self.threads < 1:
            raise ValueError("epochs, batch_scenes and threads must be >= 1 and lr > 0")
        for name in ("aug_reverse", "aug_bend_share", "aug_noise_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} is a probability in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.aug_bend_accel < math.inf:
            raise ValueError(f"aug_bend_accel must be a finite value >= 0, got {self.aug_bend_accel}")
        if not 0 <= self.aug_stretch < math.inf:
            raise ValueError(f"aug_stretch must be a finite value >= 0, got {self.aug_stretch}")
        if not 0 <= self.val_noise < math.inf:
            raise ValueError(f"val_noise must be a finite sigma >= 0, got {self.val_noise}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if not 0 <= self.base_loss < math.inf or (self.base_loss > 0 and not self.model.kinematic_choice):
            raise ValueError(f"base_loss must be finite, >= 0 and needs a kinematic_choice, got {self.base_loss}")
        if not 0 <= self.speed_balance < math.inf:
            raise ValueError(f"speed_balance must be a finite value >= 0, got {self.speed_balance}")
        if not 0 <= self.ema_epochs < math.inf or (self.ema_epochs > 0 and self.ema > 0):
            raise ValueError(f"ema_epochs must be a finite value >= 0, and not given with ema, got {self.ema_epochs}")
        self.augmenter()

    def model_config(self, t_in: int, t_out: int) -> PishguConfig:
        return replace(self.model, t_in=t_in, t_out=t_out)

    def augmenter(self, fps: float = 1.0) -> Augment:
        """The scene augmentation; `fps` turns --aug-bend-accel (m/s^2) into the per-step units it works in."""
        parts = {p.strip() for p in self.augment.split(",") if p.strip()} - {"none"}
        unknown = parts - {"rotate", "reflect"}
        if unknown:
            raise ValueError(f"augment: unknown part(s) {sorted(unknown)}; use rotate, reflect or none")
        return Augment(rotate="rotate" in parts, reflect="reflect" in parts, scale=self.aug_scale,
                       translate=self.aug_translate, noise=self.aug_noise, noise_max=self.aug_noise_max,
                       noise_corr=self.aug_noise_corr, noise_share=self.aug_noise_share, smooth=self.aug_smooth,
                       bend=self.aug_bend, bend_share=self.aug_bend_share, reverse=self.aug_reverse,
                       stretch=self.aug_stretch, bend_accel=self.aug_bend_accel / fps ** 2)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
def subsample_scenes(w: Windows, max_scenes: Optional[int]) -> Windows:
    """At most ``max_scenes`` scenes, evenly spread over ``w`` (all when None)."""
    if not max_scenes or w.n_scenes <= max_scenes:
        return w
    idx = np.unique(np.linspace(0, w.n_scenes - 1, max_scenes).round().astype(np.int64))
    return w.take_scenes(idx)


def eth_ucy_files(data_root: Path, part: str) -> List[Path]:
    """Every distinct ETH/UCY scene file of `part` ("train" or "val": `<scene>_train.txt`, all five scenes)."""
    seen: Dict[str, Path] = {}
    for split in ETH_UCY_SPLITS:
        for f in sorted((data_root / "eth_ucy" / split / part).glob("*.txt")):
            seen.setdefault(f.name, f)
    if not seen:
        raise ValueError(f"no ETH/UCY {part} files under {data_root / 'eth_ucy'}")
    return [seen[k] for k in sorted(seen)]


def _sgan_union(paths: List[Path], dom: Domain) -> Windows:
    return concat_windows([sgan_windows(p, dom.t_in, dom.t_out) for p in paths])


def _eth_ucy(root: Path, split: Optional[str]) -> Tuple[Domain, Dict[str, Windows], str]:
    if split not in ETH_UCY_SPLITS:
        raise ValueError(f"--split must be one of {ETH_UCY_SPLITS} for eth_ucy, got {split!r}")
    dom = get_domain(split)
    sets = {p: sgan_windows(root / "eth_ucy" / split / p, dom.t_in, dom.t_out) for p in ("train", "val", "test")}
    return dom, sets, (f"ETH/UCY (Social-GAN release) leave-one-out split {split}: train on eth_ucy/{split}/train, "
                       f"select on eth_ucy/{split}/val, test on eth_ucy/{split}/test")


def _us101(root: Path, split: Optional[str]) -> Tuple[Domain, Dict[str, Windows], str]:
    dom = get_domain("us101")
    sets = {p: us101_windows(root / US101_CSV, split=p, t_in=dom.t_in, t_out=dom.t_out)
            for p in ("train", "val", "test")}
    return dom, sets, ("NGSIM US-101 as converted by CommonRoad (us101_scenarios.csv), split by scenario: 18 train, "
                       "4 val (US101-6/18/25/29), 5 test (US101-4/10/13/21/27) scenarios; 15 -> 25 steps at 10 Hz, "
                       "windows every 5 steps")


def _pedestrian(root: Path, split: Optional[str]) -> Tuple[Domain, Dict[str, Windows], str]:
    """Train on every ETH/UCY scene's _train file plus the extra sets, select on the ETH/UCY _val files; a held-out
    extra set (leave-one-data-set-out) is the test set; with none held out there is no test of record."""
    if split not in (None, "all") + EXTRA_PEDESTRIAN_SETS:
        raise ValueError(f"--split must be all or a held-out set of {EXTRA_PEDESTRIAN_SETS}, got {split!r}")
    dom = get_domain("pedestrian")
    held = None if split in (None, "all") else split
    kept = [s for s in EXTRA_PEDESTRIAN_SETS if s != held]
    extra = [root / "extra" / "pedestrian" / s for s in kept]
    sets = {"train": _sgan_union(eth_ucy_files(root, "train") + extra, dom),
            "val": _sgan_union(eth_ucy_files(root, "val"), dom)}
    if held:
        sets["test"] = sgan_windows(root / "extra" / "pedestrian" / held, dom.t_in, dom.t_out)
    return dom, sets, ("general pedestrian model: train on every ETH/UCY scene's _train file + extra/pedestrian/"
                       f"{{{','.join(kept)}}}, select on the ETH/UCY _val files"
                       + (f", test on the held-out data set extra/pedestrian/{held}" if held else ""))


# openacc has ~26k platoon scenes, 6x the other three roads together: its training part is thinned to this many
# scenes, evenly over its files, so it weighs about as much as US-101; a held-out openacc is scored whole.
OPENACC_TRAIN_SCENES = 700
OPENACC_VAL_SCENES = 100
# openacc's two tracks (file names say which): the circular dynamic platform (constant curvature, seen in the past
# window) and the handling course (straights into curves that the past window cannot show).
OPENACC_FILES = ("all", "dynamic", "handling")
CIRCLE_FIT_MAX = 1.5  # m: rms distance of a scene's points from its fitted circle, beyond which it is not unrolled


def unroll_circles(w: Windows, share: float, max_residual: float = CIRCLE_FIT_MAX) -> Tuple[Windows, int]:
    """`w` with a `share` of its scenes (evenly spread) laid straight: each chosen scene's points, past and future,
    get a least-squares circle (centre c, radius R) and go to (R (angle - the scene's mean angle), R - distance
    from c), so that driving round the circle becomes driving along a straight road, at the same speeds and gaps,
    with the same wobble across it (an orientation-preserving map; distances along are exact at radius R). Scenes
    whose points lie farther than `max_residual` (rms) from their circle stay as they are. Returns the windows
    and how many scenes were unrolled."""
    if share <= 0:
        return w, 0
    obs, fut = w.obs.astype(np.float64), w.fut.astype(np.float64)
    picked = np.floor((np.arange(w.n_scenes) + 1) * share) > np.floor(np.arange(w.n_scenes) * share)
    done = 0
    for i in np.flatnonzero(picked):
        rows = w.scene_slice(int(i))
        points = np.concatenate([obs[rows], fut[rows]], 1)  # (n, T, 2)
        flat = points.reshape(-1, 2)
        mean = flat.mean(0)
        q = flat - mean  # fitted in centred coordinates: the solve stays well conditioned far from the origin
        a = np.c_[q, np.ones(len(q))]
        (d, e, f), *_ = np.linalg.lstsq(a, -(q ** 2).sum(1), rcond=None)
        centre = -0.5 * np.array([d, e])
        radius_sq = centre @ centre - f
        if not radius_sq > 0:
            continue
        radius = np.sqrt(radius_sq)
        offset = points - (centre + mean)
        distance = np.linalg.norm(offset, axis=-1)
        if np.sqrt(np.mean((distance - radius) ** 2)) > max_residual:
            continue
        angle = np.arctan2(offset[..., 1], offset[..., 0])
        reference = np.arctan2(*(q.mean(0) - centre)[::-1])
        angle = (angle - reference + np.pi) % (2 * np.pi) - np.pi  # within half a turn of the scene's middle
        straight = np.stack([radius * angle, radius - distance], -1)
        obs[rows], fut[rows] = straight[:, :w.obs.shape[1]], straight[:, w.obs.shape[1]:]
        done += 1
    return replace(w, obs=obs.astype(w.obs.dtype), fut=fut.astype(w.fut.dtype)), done


def _road_parts(root: Path, road: str, dom: Domain, openacc_scenes: int = OPENACC_TRAIN_SCENES,
                openacc_files: str = "all", openacc_unroll: float = 0.0) -> Dict[str, Windows]:
    """A vehicle source's "train" and "val" parts (for the folds that train on it) and "all" (held out).

    US-101: its train / val scenarios (held out: both; its test scenarios are never used here). The arterials:
    every file but the last / the last. openacc: every 10th file (of those `openacc_files` keeps: all, or one
    track's) validates; both parts thinned (above), a share `openacc_unroll` of the circular platform's scenes laid
    straight (`unroll_circles`); held out, it is scored whole and as recorded, whatever these options."""
    if road == "us101":
        part = {p: us101_windows(root / US101_CSV, split=p, t_in=dom.t_in, t_out=dom.t_out) for p in ("train", "val")}
        return {**part, "all": concat_windows([part["train"], part["val"]])}
    files = sorted((root / "extra" / "vehicle" / road).glob("*.csv"))
    if not files:
        raise ValueError(f"no vehicle CSVs under {root / 'extra' / 'vehicle' / road}")
    windows = [vehicle_windows(f, dom.t_in, dom.t_out) for f in files]
    if road == "openacc":
        kept = [unroll_circles(w, openacc_unroll)[0] if "_dynamic_" in f.name else w
                for f, w in zip(files, windows) if openacc_files == "all" or f"_{openacc_files}_" in f.name]
        val = [i % 10 == 9 for i in range(len(kept))]
        parts = {"train": subsample_scenes(concat_windows([w for w, v in zip(kept, val) if not v]), openacc_scenes),
                 "val": subsample_scenes(concat_windows([w for w, v in zip(kept, val) if v]), OPENACC_VAL_SCENES)}
    else:
        parts = {"train": concat_windows(windows[:-1]), "val": windows[-1]}
    return {**parts, "all": concat_windows(windows)}


def _vehicle(root: Path, split: Optional[str], openacc_scenes: Optional[int] = None, openacc_files: str = "all",
             openacc_unroll: float = 0.0) -> Tuple[Domain, Dict[str, Windows], str]:
    """Leave-one-road-out over VEHICLE_ROADS; with none held out the US-101 test scenarios are the test set.
    `openacc_scenes`: openacc's training part thinned to this many scenes (default OPENACC_TRAIN_SCENES);
    `openacc_files`: which of its tracks it trains on (OPENACC_FILES); `openacc_unroll`: the share of its circular
    platform's training scenes laid straight."""
    openacc_scenes = openacc_scenes or OPENACC_TRAIN_SCENES
    if openacc_files not in OPENACC_FILES:
        raise ValueError(f"openacc_files must be one of {OPENACC_FILES}, got {openacc_files!r}")
    if not 0 <= openacc_unroll <= 1:
        raise ValueError(f"openacc_unroll is a share in [0, 1], got {openacc_unroll}")
    if split not in (None, "all") + VEHICLE_ROADS:
        raise ValueError(f"--split must be all or a held-out road of {VEHICLE_ROADS}, got {split!r}")
    dom = get_domain("vehicle")
    held = None if split in (None, "all") else split
    kept = [r for r in VEHICLE_ROADS if r != held]
    parts = {r: _road_parts(root, r, dom, openacc_scenes, openacc_files, openacc_unroll) for r in kept}
    sets = {p: concat_windows([parts[r][p] for r in kept]) for p in ("train", "val")}
    sets["test"] = (_road_parts(root, held, dom)["all"] if held else
                    us101_windows(root / US101_CSV, split="test", t_in=dom.t_in, t_out=dom.t_out))
    return dom, sets, (f"general vehicle model: train and select on {', '.join(kept)} (US-101: train / val scenarios; "
                       "arterials: all files but the last / the last; openacc"
                       + ("" if openacc_files == "all" else f" ({openacc_files} track files only)")
                       + (f" (a share {openacc_unroll:g} of the circular platform's scenes laid straight)"
                          if openacc_unroll else "")
                       + ": 9 in 10 files / the rest, thinned to "
                       f"{openacc_scenes} / {OPENACC_VAL_SCENES} scenes), test on "
                       + (f"the held-out road {held} (whole; US-101: its train + val scenarios)" if held
                          else "the US-101 test scenarios"))


DATASETS = {"eth_ucy": _eth_ucy, "us101": _us101, "pedestrian": _pedestrian, "vehicle": _vehicle}


def load_data(domain: str, split: Optional[str], data_root: Path = DEFAULT_DATA,
              max_scenes: Optional[int] = None, openacc_scenes: Optional[int] = None,
              openacc_files: Optional[str] = None, openacc_unroll: Optional[float] = None
              ) -> Tuple[Domain, Dict[str, Windows], str]:
    """(Domain, {"train", "val", "test": Windows}, description of the data) of a domain in :data:`DATASETS`."""
    if domain not in DATASETS:
        raise ValueError(f"domain must be one of {tuple(DATASETS)}, got {domain!r}")
    extra = {k: v for k, v in (("openacc_scenes", openacc_scenes), ("openacc_files", openacc_files),
                               ("openacc_unroll", openacc_unroll)) if v is not None}
    if extra and domain != "vehicle":
        raise ValueError(f"{', '.join(extra)} is an option of the vehicle domain only, not of {domain!r}")
    dom, sets, desc = DATASETS[domain](Path(data_root), split, **extra)
    return dom, {k: subsample_scenes(v, max_scenes) for k, v in sets.items()}, desc


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def recorded_speed(obs: torch.Tensor, fps: float) -> torch.Tensor:
    """(n,) mean speed over the observed window, in units per second (the recording's, before augmentation)."""
    return (obs[:, -1] - obs[:, 0]).norm(dim=-1) * (fps / (obs.shape[1] - 1))


class SpeedWeights:
    """Per-window loss weights (share of the window's speed bin)^-power over a training set, mean 1 there, capped."""

    def __init__(self, train_w: Windows, fps: float, power: float):
        self.fps = fps
        bins = self._bins(recorded_speed(torch.from_numpy(np.asarray(train_w.obs, np.float32)), fps))
        counts = torch.bincount(bins).double()
        raw = (counts / counts.sum()).clamp_min(1e-12) ** -power
        w = raw[bins]
        for _ in range(3):  # normalise to mean 1 and cap; a few rounds settle both
            raw = raw / w.mean()
            raw = raw.clamp_max(SPEED_WEIGHT_CAP)
            w = raw[bins]
        self.per_bin = raw.float()

    def _bins(self, speed: torch.Tensor) -> torch.Tensor:
        return (speed / SPEED_BIN).floor().long().clamp_min(0)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        bins = self._bins(recorded_speed(obs, self.fps)).clamp_max(len(self.per_bin) - 1)
        return self.per_bin[bins]


def loss_fn(pred: torch.Tensor, true: torch.Tensor, kind: str, beta: float = 0.1,
            weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The training loss; `weight` (n,) weighs each subject's share (mean 1 over the training set)."""
    if kind in ("l2", "l2sum", "l2final"):
        per_step = torch.sqrt(((pred - true) ** 2).sum(-1) + 1e-9)  # (n, T)
    elif kind == "mse":
        per_step = ((pred - true) ** 2).sum(-1)
    elif kind == "smoothl1":
        per_step = F.smooth_l1_loss(pred, true, beta=beta, reduction="none").sum(-1)
    else:
        raise ValueError(kind)
    if weight is None:
        if kind == "l2final":  # the horizon's end weighs as much as the whole path
            return per_step.mean() + per_step[:, -1].mean()
        return per_step.sum(1).mean() if kind == "l2sum" else per_step.mean()
    per_subject = per_step.sum(1) if kind == "l2sum" else per_step.mean(1)
    if kind == "l2final":
        per_subject = per_subject + per_step[:, -1]
    return (per_subject * weight).mean()


@torch.no_grad()
def predict_torch(model: Pishgu, w: Windows, chunk_scenes: int = 512) -> np.ndarray:
    """Eval-mode predictions for all samples of ``w`` (scenes batched with a frame index)."""
    was = model.training
    model.eval()
    out = []
    batcher = SceneBatcher(w, batch_scenes=chunk_scenes, shuffle=False)
    for b in batcher:
        out.append(model(b.obs, b.frame_index, b.n_frames).numpy())
    model.train(was)
    return np.concatenate(out).astype(np.float32)


def _scheduler(opt, o: TrainOptions, steps_per_epoch: int):
    """Stepped once per optimizer step."""
    total = o.epochs * steps_per_epoch
    warm = o.warmup_epochs * steps_per_epoch
    if o.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=o.lr, total_steps=total, pct_start=0.3)

    def factor(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        if o.schedule == "none":
            return 1.0
        t = (step - warm) / max(1, total - warm)
        if o.schedule == "cosine":
            return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))
        return 0.1 ** int(t * 3)  # "step": three equal stages, x0.1 each

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


@dataclass
class FitResult:
    model: Pishgu  # the best-validation weights, eval mode
    best_epoch: int
    best_val: Dict[str, Any]
    history: List[Dict[str, Any]]
    seconds: float
    run_dir: Path


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def fit(o: TrainOptions, train_w: Windows, val_w: Windows, dom: Domain, run_dir: Path,
        resume: bool = False, progress: bool = True, log=print,
        stop_after: Optional[int] = None) -> FitResult:
    """Train, validating every epoch; keeps ``run_dir/last.pt`` and ``run_dir/best.pt``.

    ``stop_after`` ends this call after that many epochs in total (the schedule still spans
    ``o.epochs``), as an interruption would; ``resume=True`` continues from ``last.pt``.
    """
    torch.set_num_threads(max(1, int(o.threads)))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(o.seed)
    gen = torch.Generator().manual_seed(o.seed + 1)
    model = Pishgu(o.model_config(dom.t_in, dom.t_out))
    n_par = count_parameters(model)
    if n_par > MAX_PARAMETERS:
        raise ValueError(f"{n_par} parameters > {MAX_PARAMETERS}")
    opt = torch.optim.AdamW(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
    batcher = SceneBatcher(train_w, o.batch_scenes, shuffle=True, generator=gen)
    decay = o.ema
    if o.ema_epochs > 0:  # a horizon of ema_epochs epochs of this training set's steps
        decay = max(0.0, 1 - 1 / (o.ema_epochs * len(batcher)))
    ema = copy.deepcopy(model).eval() if o.ema > 0 or o.ema_epochs > 0 else None
    sched = _scheduler(opt, o, len(batcher))
    aug = o.augmenter(dom.fps)
    speed_weights = SpeedWeights(train_w, dom.fps, o.speed_balance) if o.speed_balance > 0 else None
    # Selecting on noisy inputs favours the epochs that cope with a tracker, not those that fit clean labels.
    judged_val = noisy_windows(val_w, o.val_noise, seed=0) if o.val_noise > 0 else val_w
    start_epoch, history = 0, []
    best: Dict[str, Any] = {"ade": math.inf}
    best_epoch = -1
    elapsed = 0.0
    last = run_dir / "last.pt"
    if not (resume and last.exists()):
        (run_dir / "history.jsonl").unlink(missing_ok=True)
    if resume and last.exists():
        ck = torch.load(last, map_location="cpu", weights_only=True)
        if ck["options"] != asdict(o):
            diff = {k: (ck["options"].get(k), v) for k, v in asdict(o).items() if ck["options"].get(k) != v}
            log(f"warning: resuming with changed options (checkpoint, now): {diff}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        if ema is not None and ck.get("ema") is not None:
            ema.load_state_dict(ck["ema"])
        start_epoch, history = ck["epoch"] + 1, ck["history"]
        best, best_epoch, elapsed = ck["best_val"], ck["best_epoch"], ck["seconds"]
        log(f"resumed from {last} at epoch {start_epoch}")
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=o.epochs, initial=start_epoch, desc=f"train {dom.name}", unit="ep",
                   dynamic_ncols=True, file=sys.stderr)
    model.train()
    for epoch in range(start_epoch, o.epochs if stop_after is None else min(o.epochs, stop_after)):
        t0 = time.perf_counter()
        total, count = 0.0, 0
        for b in batcher:
            weight = None if speed_weights is None else speed_weights(b.obs)  # the recorded speed, not augmented
            b = aug(b, gen)
            if o.base_loss > 0:
                pred, base = model(b.obs, b.frame_index, b.n_frames, with_base=True)
                loss = (loss_fn(pred, b.fut, o.loss, o.huber_beta, weight)
                        + o.base_loss * loss_fn(base, b.fut, o.loss, o.huber_beta, weight))
            else:
                pred = model(b.obs, b.frame_index, b.n_frames)
                loss = loss_fn(pred, b.fut, o.loss, o.huber_beta, weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if o.clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), o.clip)
            opt.step()
            sched.step()
            if ema is not None:
                with torch.no_grad():
                    for pe, pm in zip(ema.state_dict().values(), model.state_dict().values()):
                        if pe.dtype.is_floating_point:
                            pe.mul_(decay).add_(pm.detach(), alpha=1 - decay)
                        else:
                            pe.copy_(pm)
            total += loss.item() * len(b.obs)
            count += len(b.obs)
        judged = ema if ema is not None else model
        val = score(predict_torch(judged, judged_val), judged_val, dom)
        elapsed += time.perf_counter() - t0
        row = {"epoch": epoch, "loss": total / max(1, count), "val_ade": val["ade"],
               "val_fde": val["fde"], "lr": opt.param_groups[0]["lr"], "seconds": elapsed}
        history.append(row)
        improved = val["ade"] < best["ade"]
        if improved:
            best, best_epoch = val, epoch
            _save(run_dir / "best.pt", {"model": judged.state_dict(), "config": judged.config.to_dict(),
                                        "epoch": epoch, "val": val, "options": asdict(o)})
        _save(last, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "generator": gen.get_state(),
                     "torch_rng": torch.get_rng_state(), "ema": None if ema is None else ema.state_dict(),
                     "epoch": epoch, "history": history, "best_val": best, "best_epoch": best_epoch,
                     "seconds": elapsed, "options": asdict(o), "config": model.config.to_dict()})
        with open(run_dir / "history.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(row) + "\n")
        if bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.4f}", val_ade=f"{val['ade']:.4f}",
                            best=f"{best['ade']:.4f}@{best_epoch}")
            bar.update(1)
    if bar is not None:
        bar.close()
    ck = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=True)
    best_model = Pishgu(PishguConfig(**ck["config"]))
    best_model.load_state_dict(ck["model"])
    return FitResult(best_model.eval(), ck["epoch"], ck["val"], history, elapsed, run_dir)


# --------------------------------------------------------------------------------------------
# Export and scoring through onnxruntime
# --------------------------------------------------------------------------------------------
def export_model(model: Pishgu, spec: ModelSpec, out: Path, sets: Dict[str, Windows], dom: Domain,
                 extra_metrics: Optional[Dict[str, Any]] = None, threads: int = 1) -> ModelSpec:
    """Export ``model`` to ``out``, score val and test through the file with ``Predictor``, rewrite its card."""
    import onnx

    from .onnx_export import attach_card, export, graph_card

    out = Path(out)
    export(model, spec, out)
    predictor = Predictor(out, threads=threads)
    metrics: Dict[str, Any] = dict(extra_metrics or {})
    for part in ("val", "test"):
        if part in sets and sets[part].n_samples:
            metrics[part] = evaluate(predictor.predict, sets[part], dom)
            metrics[f"cv_{part}"] = evaluate(cv_predict_fn(dom.t_out), sets[part], dom)
    metrics["measured_with"] = "the exported ONNX file through pishgu_edge.Predictor (CPU), one call per scene"
    spec = replace(graph_card(model.config, spec), metrics=metrics)
    proto = onnx.load(str(out))
    onnx.save(attach_card(proto, spec), str(out))
    return spec


def coordinates_text(frame: str, dataset: str) -> str:
    if frame == "heading":
        return (f"{dataset}; any frame works: the model is rotation- and translation-invariant by "
                "construction (each subject is seen in its own heading frame)")
    if frame == "last":
        return f"{dataset}; translation-invariant (offsets from each subject's last position)"
    return f"{dataset}, absolute coordinates as in the training data"


def make_spec(o: TrainOptions, model: Pishgu, dom: Domain, domain_arg: str, split: Optional[str],
              data_desc: str, command: str, name: str, variant: str) -> ModelSpec:
    if domain_arg == "eth_ucy":
        dataset, src = "ETH/UCY world frame, metres", f"ETH/UCY (Social-GAN release), leave-one-out split {split}"
    elif domain_arg in ("pedestrian", "vehicle"):
        dataset = "bird's-eye ground plane, metres"
        src = ("ETH/UCY training files and the extra pedestrian sets" if domain_arg == "pedestrian" else
               "NGSIM US-101 train scenarios (CommonRoad), the NGSIM Lankershim and Peachtree arterials and the "
               "OpenACC test-track platoons")
        src += f" except {split} (held out)" if split not in (None, "all") else ""
    else:
        dataset = "CommonRoad US-101 local frame, metres"
        src = "NGSIM US-101 (CommonRoad conversion), train scenarios"
    return ModelSpec(
        name=name, domain=dom.name, t_in=dom.t_in, t_out=dom.t_out, fps=dom.fps, units=dom.units,
        coordinates=coordinates_text(o.model.frame, dataset),
        source=f"trained by pishgu-edge on {src}; architecture after Pishgu (Noghre, Katariya et al., "
               "ICCPS 2023)",
        licence="Apache-2.0", parameters=count_parameters(model), variant=variant, data=data_desc,
        split=split or ("all" if domain_arg in ("pedestrian", "vehicle") else "us101 scenario split (train/val/test)"),
        train_command=command,
        notes=("options: " + json.dumps(asdict(o), sort_keys=True)))


# --------------------------------------------------------------------------------------------
# CLI: one flag per field of TrainOptions and of its PishguConfig
# --------------------------------------------------------------------------------------------
def _bool(s: str) -> bool:
    v = str(s).strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _option_fields() -> List[Tuple[type, Any]]:
    """(owner class, field) for every option with a flag: the training fields, then the model's."""
    out = [(TrainOptions, f) for f in fields(TrainOptions) if f.name != "model"]
    return out + [(PishguConfig, f) for f in fields(PishguConfig) if f.metadata.get("cli", True)]


def _flag(f) -> str:
    return "--" + f.name.replace("_", "-")


def add_cli(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("train", help="train a Pishgu model and export it to ONNX",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domain", required=True, choices=list(DATASETS))
    p.add_argument("--split", choices=[*ETH_UCY_SPLITS, "all", *EXTRA_PEDESTRIAN_SETS, *VEHICLE_ROADS],
                   help="eth_ucy: the leave-one-out split; pedestrian / vehicle: the data set held out (or all)")
    p.add_argument("--data-root", default=str(DEFAULT_DATA), help="folder holding eth_ucy/ and "
                   "ngsim_us101_commonroad/ (default ../shared/data, relative to the working directory)")
    defaults = TrainOptions()
    for owner, f in _option_fields():
        kind = typing.get_type_hints(owner)[f.name]
        default = getattr(defaults.model if owner is PishguConfig else defaults, f.name)
        per_domain = f.metadata.get("per_domain")
        shown = ", ".join(f"{d[f.name]} ({k})" for k, d in DOMAIN_DEFAULTS.items()) if per_domain else default
        p.add_argument(_flag(f), type=_bool if kind is bool else kind, default=None, choices=f.metadata.get("choices"),
                       metavar="BOOL" if kind is bool else None, help=f"{f.metadata.get('help', '')} (default {shown})")
    add_export_settings(p)
    p.add_argument("--max-scenes", type=int, help="use at most N scenes of each part (tiny runs)")
    p.add_argument("--openacc-scenes", type=int, help=f"vehicle domain: openacc's training part thinned to N scenes "
                                                       f"(default {OPENACC_TRAIN_SCENES})")
    p.add_argument("--openacc-files", choices=OPENACC_FILES, help="vehicle domain: the openacc tracks it trains on "
                   "(dynamic: the circular platform; handling: the course of straights and curves; default all); "
                   "a held-out openacc is scored whole")
    p.add_argument("--openacc-unroll", type=float, metavar="SHARE", help="vehicle domain: this share of openacc's "
                   "circular-platform training scenes laid straight (fast steady driving on a straight road, from "
                   "real cars; default 0); a held-out openacc is scored as recorded")
    p.add_argument("--run-dir", help="checkpoints and history (default runs/<name>_s<seed>)")
    p.add_argument("--out", help="ONNX file to write (default <run-dir>/<name>.onnx)")
    p.add_argument("--name", help="model name (default the split, or us101)")
    p.add_argument("--variant", default="edge", help="variant name for the card (default edge)")
    p.add_argument("--resume", action="store_true", help="continue from <run-dir>/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", help="also write the final metrics as JSON here")
    p.set_defaults(func=run)
    return p


def options_from_args(args: argparse.Namespace) -> TrainOptions:
    """Flags given win, then the domain's defaults, then the dataclasses' own."""
    given = {f.name: getattr(args, f.name) for _, f in _option_fields() if getattr(args, f.name, None) is not None}
    for k, v in DOMAIN_DEFAULTS.get(args.domain, {}).items():
        given.setdefault(k, v)
    model_names = {f.name for f in fields(PishguConfig)}
    model = replace(TrainOptions().model, **{k: v for k, v in given.items() if k in model_names})
    return TrainOptions(model=model, **{k: v for k, v in given.items() if k not in model_names})


def blend_option(text: str) -> Tuple[str, float]:
    """``--blend BASELINE:W`` -> (baseline, weight); the names and range are checked by PishguConfig."""
    name, _, weight = text.partition(":")
    try:
        return name.strip(), float(weight)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected BASELINE:WEIGHT such as cv7:0.2, got {text!r}") from None


def exported_config(config: PishguConfig, shrink: Optional[float] = None,
                    blend: Optional[Tuple[str, float]] = None) -> PishguConfig:
    """The config a trained model is exported with: the residual scaled by `shrink`, the output mixed with
    `blend` (baseline, weight); the training itself never sees either."""
    if shrink is not None:
        config = replace(config, residual_scale=shrink)
    if blend is not None:
        config = replace(config, blend_baseline=blend[0], blend_weight=blend[1])
    return config


def add_export_settings(p: argparse.ArgumentParser) -> None:
    """The flags of exported_config's keywords (``train``'s, and what `export_settings` reads back)."""
    p.add_argument("--shrink", type=float, metavar="ALPHA",
                   help="export with the learned residual over constant velocity scaled by ALPHA in [0, 1] (chosen "
                        "on held-out data sets by experiments/shrink.py; folded into the last layer)")
    p.add_argument("--blend", type=blend_option, metavar="BASELINE:W",
                   help="export with the output mixed with a baseline: (1 - W) network + W BASELINE, e.g. cv7:0.2 "
                        "(chosen on held-out data sets by experiments/blend.py; one product, no parameters)")


def export_settings(command: str) -> dict:
    """exported_config's keywords as a recorded training command (a card's train_command) gives them."""
    p = argparse.ArgumentParser(add_help=False)
    add_export_settings(p)
    known, _ = p.parse_known_args(shlex.split(command))
    return {"shrink": known.shrink, "blend": known.blend}


def command_of(args: argparse.Namespace) -> str:
    """The canonical command line that reproduces this run (every training option explicit)."""
    parts = ["python", "-m", "export", "train", "--domain", args.domain]
    if args.split:
        parts += ["--split", args.split]
    o = options_from_args(args)
    for owner, f in _option_fields():
        if f.metadata.get("reproduce", True):
            parts += [_flag(f), str(getattr(o.model if owner is PishguConfig else o, f.name))]
    if args.shrink is not None:
        parts += ["--shrink", str(args.shrink)]
    if args.blend is not None:
        parts += ["--blend", f"{args.blend[0]}:{args.blend[1]}"]
    if args.max_scenes:
        parts += ["--max-scenes", str(args.max_scenes)]
    if args.openacc_scenes:
        parts += ["--openacc-scenes", str(args.openacc_scenes)]
    if args.openacc_files not in (None, "all"):
        parts += ["--openacc-files", args.openacc_files]
    if args.openacc_unroll:
        parts += ["--openacc-unroll", str(args.openacc_unroll)]
    return " ".join(shlex.quote(p) for p in parts)


def run(args: argparse.Namespace) -> int:
    if args.domain == "eth_ucy" and not args.split:
        print("python -m export train: error: --domain eth_ucy needs --split", file=sys.stderr)
        return 2
    try:
        o = options_from_args(args)
        exported_config(o.model, args.shrink, args.blend)  # the config's own checks, before the data is read
    except ValueError as e:
        print(f"python -m export train: error: {e}", file=sys.stderr)
        return 2
    name = args.name or {"eth_ucy": args.split, "us101": "us101", "pedestrian": f"pedestrian-{args.split or 'all'}",
                         "vehicle": f"vehicle-{args.split or 'all'}"}[args.domain]
    run_dir = Path(args.run_dir) if args.run_dir else DEFAULT_RUNS / f"{name}_s{o.seed}"
    out = Path(args.out) if args.out else run_dir / f"{name}.onnx"
    if args.openacc_scenes is not None and (args.domain != "vehicle" or args.openacc_scenes < 1):
        print("python -m export train: error: --openacc-scenes takes a positive count, with --domain vehicle only",
              file=sys.stderr)
        return 2
    for flag in ("openacc_files", "openacc_unroll"):
        if getattr(args, flag) is not None and args.domain != "vehicle":
            print(f"python -m export train: error: --{flag.replace('_', '-')} is an option of --domain vehicle only",
                  file=sys.stderr)
            return 2
    try:
        dom, sets, desc = load_data(args.domain, args.split, Path(args.data_root), args.max_scenes,
                                    args.openacc_scenes, args.openacc_files, args.openacc_unroll)
    except ValueError as e:
        print(f"python -m export train: error: {e}", file=sys.stderr)
        return 2
    try:  # what depends on the domain's t_in (a blend baseline's window), checked before training, not after
        Pishgu(exported_config(o.model_config(dom.t_in, dom.t_out), args.shrink, args.blend))
    except ValueError as e:
        print(f"python -m export train: error: {e}", file=sys.stderr)
        return 2
    print(f"{name}: " + ", ".join(f"{part} {w.n_samples} samples / {w.n_scenes} scenes" for part, w in sets.items()),
          file=sys.stderr)
    res = fit(o, sets["train"], sets["val"], dom, run_dir, resume=args.resume,
              progress=not args.no_progress, log=lambda m: print(m, file=sys.stderr))
    command = command_of(args)
    model = res.model
    if args.shrink is not None or args.blend is not None:  # the same weights, scaled or mixed at export
        model = Pishgu(exported_config(model.config, args.shrink, args.blend))
        model.load_state_dict(res.model.state_dict())
        model.eval()
    spec = make_spec(o, model, dom, args.domain, args.split, desc, command, name, args.variant)
    extra = {"best_epoch": res.best_epoch, "epochs": o.epochs, "train_seconds": round(res.seconds, 1),
             "threads": o.threads, "seed": o.seed}
    spec = export_model(model, spec, out, sets, dom, extra, threads=1)
    m = spec.metrics
    summary = {"name": name, "out": str(out), "best_epoch": res.best_epoch,
               "train_seconds": round(res.seconds, 1), "parameters": spec.parameters, "command": command,
               **{k: m[k] for k in ("val", "test", "cv_val", "cv_test") if k in m}}
    line = f"{name}: best epoch {res.best_epoch}"
    for part in ("val", "test"):
        if part in m:
            line += (f", {part} ADE/FDE {m[part]['ade']:.4f}/{m[part]['fde']:.4f} "
                     f"(CV {m['cv_' + part]['ade']:.4f}/{m['cv_' + part]['fde']:.4f})")
    line += f", {res.seconds:.0f} s -> {out}"
    print(line)
    with open(run_dir / "result.json", "w", encoding="utf-8") as fh:
        json.dump(summary, fh, indent=2)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    return 0
