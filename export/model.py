"""Pishgu (Noghre, Katariya et al., ICCPS 2023) in plain PyTorch, readable against the paper's figure.

    positions (n, T_in, 2) -> [frame] -> fc -> GIN over all subjects of a frame -> 2-channel map
    [step displacements, GIN features] (T_in x 2) -> conv 2x2/s2 (64) -> CBAM -> conv 2x1/s2 (128)
    -> CBAM -> conv 2x1/s2 (256) -> CBAM -> 1x1 conv to 2*T_out steps -> cumulative sum -> [frame]^-1

One forward, channels-last. After the first convolution every feature map is one column wide, so
the maps are kept as (n, rows, channels): each stride-2 convolution is a linear layer over pairs of
rows, and CBAM's 7x7 spatial convolution meets only its middle kernel column, a banded rows x rows
product. Same function and parameters (the authors' state_dict loads strictly) as the NCHW network,
several times faster to train on a CPU; `tests/test_model.py` checks it against the authors' outputs.
`export/onnx_export.py` builds the ONNX graph block by block from the methods below.

No torch_geometric: the graph is fully connected within a frame, so a subject's neighbour sum is
`sum over its frame - itself`, O(n). Batches of many frames carry a frame index (segment sums),
so one frame never sees another.

Optional (`PishguConfig.interaction` > 0, heading frame only, off by default): a neighbour term
added to the GIN output, a distance-weighted sum of features of each same-frame neighbour's last
position and step relative to the subject, in the subject's heading frame (or their per-channel max, which can
single one neighbour out; optionally through a lane window and with the relative acceleration: the car ahead in
one's lane). The GIN alone only sums neighbours' own-frame features, so it never sees where a neighbour is.

`PishguConfig.paper()` is faithful to the authors' release (absolute coordinates into fc, step
displacements with a zero first step, leaky ReLU on the final output); the other options are the
project's own variant (see `PishguConfig.edge()`).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pishgu_edge.metrics import baseline_names, baseline_predict, constant_turn_rate, is_linear, parse_baseline
from pishgu_edge.neighbours import neighbour_lists

FRAMES = ("absolute", "last", "heading")
POOLS = ("sum", "max")
NOISE_MEASURES = ("line", "jerk")
KINEMATIC_AXES = ("joint", "separate")


def field_help(text: str, **extra) -> dict:
    """Field metadata: the help text of the generated command-line flag (export/train.py); ``cli=False`` keeps a
    field off the command line, ``per_domain`` / ``reproduce`` are read by the training CLI."""
    return {"help": text, **extra}



@dataclass(frozen=True)
class PishguConfig:
    t_in: int = field(default=8, metadata=field_help("observed steps (set by the domain)", cli=False))
    t_out: int = field(default=12, metadata=field_help("predicted steps (set by the domain)", cli=False))
    frame: str = field(default="absolute", metadata=field_help(
        "coordinates the network sees: absolute (the authors'), last (offsets from each subject's last "
        "position) or heading (those offsets rotated so the last step points along +x)", choices=FRAMES))
    cv_residual: bool = field(default=False, metadata=field_help("predict a residual over constant velocity"))
    output_activation: bool = field(default=True, metadata=field_help(
        "leaky ReLU on the final output (the authors' release has it)"))
    negative_slope: float = field(default=0.01, metadata=field_help("leaky ReLU slope"))
    # extra_i = MLP2(sum_{j != i, same frame} exp(-d_ij / range) phi(r_ij)), with r_ij j's last position
    # and last step relative to i's, in i's heading frame (positions / range).
    interaction: int = field(default=0, metadata=field_help(
        "neighbour-interaction term of hidden width H (0 = off, the paper's network); needs frame heading"))
    interaction_range: float = field(default=10.0, metadata=field_help(
        "interaction distance scale R in the model's units (weights exp(-d / R))"))
    interaction_step_scale: float = field(default=1.0, metadata=field_help(
        "factor on the relative last step fed to the interaction term"))
    # A sum blurs the car ahead into the traffic around it; a per-channel max over the listed neighbours lets
    # one neighbour (the leader, a merging car) set a feature on its own.
    interaction_pool: str = field(default="sum", metadata=field_help(
        "how the interaction term pools its weighted neighbour features: sum, or max (per channel; needs "
        "neighbour_radius)", choices=POOLS))
    # The car ahead in one's own lane is what a driver follows (the probe's leader features). A linear unit cannot
    # tell "in my lane" (|lateral offset| small) from "beside me", so phi also sees its inputs gated by a lane
    # window g = max(0, 1 - |lateral offset| / L), and g itself.
    interaction_lane: float = field(default=0.0, metadata=field_help(
        "lane half-width L in the model's units: phi also sees [g, g x its inputs], g = max(0, 1 - |lateral "
        "offset| / L) (0 = off; needs neighbour_radius)"))
    # In stop-and-go traffic a driver reacts to the leader's braking before the gap closes: phi can also see the
    # neighbour's acceleration relative to the subject's (the change between the last two velocity_steps-step
    # mean velocities, x interaction_step_scale).
    interaction_accel: bool = field(default=False, metadata=field_help(
        "phi also sees the relative acceleration in the heading frame (needs interaction and neighbour_radius)"))
    # Locality: with a radius R > 0 the GIN sum and the interaction term run over each subject's
    # max_neighbours nearest others closer than R (pishgu_edge.neighbours), so a subject farther
    # than R has exactly no influence, and cost is linear in n. 0 = the whole frame (the paper's).
    # Shrinkage towards constant velocity: the learned residual times this (1 = as trained). Chosen after
    # training on held-out data sets (experiments/shrink.py); folded into the last layer, no inference cost.
    residual_scale: float = field(default=1.0, metadata=field_help(
        "scale of the learned residual over the kinematic base (needs cv_residual; 1 = as trained; 0 trains a "
        "model that only weighs its kinematic_choice baselines)"))
    # Speed normalisation: the heading frame divided by each subject's last step length (at least
    # speed_floor units per step), so a fast and a slow walker on the same path look the same.
    speed_floor: float = field(default=0.0, metadata=field_help(
        "heading frame scaled by 1 / max(last step length, this) in units per step (0 = off)"))
    # Behind a tracker the last step is the noisiest thing in a track: the velocity that sets the heading frame,
    # the speed scale, the interaction step and the constant-velocity residual can be taken over k steps.
    velocity_steps: int = field(default=1, metadata=field_help(
        "steps over which the velocity behind the heading frame, speed scale, interaction and CV residual is "
        "measured ((p[-1] - p[-1-k]) / k; 1 = the last step)"))
    # The residual is then over a per-subject mix of kinematic predictions that the network weighs (softmax of
    # one linear layer on its last features), e.g. long-window CV for a jittery track, CA on a curve.
    kinematic_choice: str = field(default="", metadata=field_help(
        "comma list of baselines (pishgu_edge.metrics: cv<k>, ca<k>, ct<k>) whose per-subject softmax mix, chosen by "
        "the network, replaces constant velocity under the residual (needs cv_residual; empty = off)"))
    # A car's best guess along the lane (constant acceleration while it brakes) is not its best across it (it keeps
    # its lane): in the heading frame the mix can weigh the baselines separately for each axis.
    kinematic_axes: str = field(default="joint", metadata=field_help(
        "joint: one mix of kinematic_choice for both coordinates; separate: one along the heading and one across it "
        "(needs frame='heading')", choices=KINEMATIC_AXES))
    kinematic_across: str = field(default="", metadata=field_help(
        "comma list, a subset of kinematic_choice: the only baselines of the across mix (needs kinematic_axes="
        "separate; empty = all of kinematic_choice)"))
    # Behind a tracker the noise level is a property of the camera, not of one track: each subject's residual
    # about a least-squares line through its window, averaged over it and its neighbours (or its frame), tells
    # a steady walker behind a jittery tracker from a turning one behind a clean one.
    noise_context: bool = field(default=False, metadata=field_help(
        "feed log(the mean noise measure (noise_measure) over the subject and its neighbours) into the GIN output "
        "(0 = off)"))
    # A line's residual also grows with a clean track's acceleration and curvature; third differences vanish on
    # any constant-acceleration track and measure the tracker alone.
    noise_measure: str = field(default="line", metadata=field_help(
        "noise_context's per-track measure: line (RMS residual about the least-squares line) or jerk (RMS third "
        "difference / sqrt(20), the sigma of white noise; zero on any constant-acceleration track)",
        choices=NOISE_MEASURES))
    # A forecast combination, set after training (export/train.py --blend, chosen on held-out data sets by
    # experiments/blend.py): the output is (1 - w) x the network's + w x a simple baseline's. Behind a tracker the
    # network and a long-window CV err differently, and their mix beats both.
    blend_baseline: str = field(default="", metadata=field_help(
        "baseline (pishgu_edge.metrics: cv<k>, ca<k>) mixed into the output (empty = off)", cli=False))
    blend_weight: float = field(default=0.0, metadata=field_help(
        "its weight w in [0, 1): output = (1 - w) network + w baseline", cli=False))
    neighbour_radius: float = field(default=0.0, metadata=field_help(
        "neighbourhood radius R in the model's units (0 = every subject of the frame, the paper's GIN)"))
    max_neighbours: int = field(default=16, metadata=field_help("at most this many nearest neighbours within R"))

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        if self.noise_measure not in NOISE_MEASURES:
            raise ValueError(f"noise_measure must be one of {NOISE_MEASURES}, got {self.noise_measure!r}")
        if self.t_in < 4 or conv_rows(self.t_in)[2] != 1:
            raise ValueError(f"t_in={self.t_in} must leave one row after three stride-2 convolutions (4 <= t_in "
                             "<= 15 and the like)")
        if self.t_out < 1:
            raise ValueError(f"t_out must be >= 1, got {self.t_out}")
        if self.interaction < 0 or not self.interaction_range > 0 or not self.interaction_step_scale > 0:
            raise ValueError("interaction must be >= 0, interaction_range and interaction_step_scale > 0")
        if self.interaction_pool not in POOLS or (self.interaction_pool == "max" and not self.neighbour_radius):
            raise ValueError(f"interaction_pool must be one of {POOLS}; max needs neighbour_radius > 0")
        if self.interaction_lane < 0 or (self.interaction_lane and not (self.interaction and self.neighbour_radius)):
            raise ValueError("interaction_lane must be >= 0 and needs interaction and neighbour_radius")
        if self.interaction_accel and not (self.interaction and self.neighbour_radius):
            raise ValueError("interaction_accel needs interaction and neighbour_radius")
        if self.interaction and self.frame != "heading":
            raise ValueError("interaction needs frame='heading' (offsets are taken in each subject's heading frame)")
        if not 0 <= self.residual_scale <= 1 or (self.residual_scale != 1 and not self.cv_residual):
            raise ValueError("residual_scale must be in [0, 1] and needs cv_residual")
        if self.speed_floor < 0 or (self.speed_floor and self.frame != "heading"):
            raise ValueError("speed_floor must be >= 0 and needs frame='heading'")
        if self.velocity_steps < 1:
            raise ValueError(f"velocity_steps must be >= 1, got {self.velocity_steps}")
        if self.kinematic_choice:
            if not self.cv_residual or self.frame == "absolute":
                raise ValueError("kinematic_choice needs cv_residual and a relative frame (last or heading)")
            for name in self.choices:
                parse_baseline(name)  # an InputError (a ValueError) naming the bad entry
            if len(set(self.choices)) != len(self.choices):
                raise ValueError(f"kinematic_choice repeats a name: {self.kinematic_choice!r}")
        if self.kinematic_axes not in KINEMATIC_AXES:
            raise ValueError(f"kinematic_axes must be one of {KINEMATIC_AXES}, got {self.kinematic_axes!r}")
        if self.kinematic_axes == "separate" and (not self.kinematic_choice or self.frame != "heading"):
            raise ValueError("kinematic_axes='separate' needs a kinematic_choice and frame='heading' (its axes are "
                             "along and across the heading)")
        if self.kinematic_across:
            across = self.across_choices
            if self.kinematic_axes != "separate":
                raise ValueError("kinematic_across needs kinematic_axes='separate'")
            if not set(across) <= set(self.choices) or len(set(across)) != len(across):
                raise ValueError(f"kinematic_across must name distinct baselines of kinematic_choice "
                                 f"{self.choices}, got {self.kinematic_across!r}")
        if not 0 <= self.blend_weight < 1 or bool(self.blend_weight) != bool(self.blend_baseline):
            raise ValueError("blend_weight must be in [0, 1), and > 0 exactly when a blend_baseline is named")
        if self.blend_baseline:
            parse_baseline(self.blend_baseline)
        if self.neighbour_radius < 0 or self.max_neighbours < 1:
            raise ValueError("neighbour_radius must be >= 0 and max_neighbours >= 1")
        if self.neighbour_radius and self.frame == "absolute":
            raise ValueError("neighbour_radius needs a relative frame (last or heading): the runtime shifts each "
                             "track by its own last position")

    @classmethod
    def paper(cls, t_in: int = 8, t_out: int = 12) -> "PishguConfig":
        return cls(t_in=t_in, t_out=t_out)

    @classmethod
    def edge(cls, t_in: int = 8, t_out: int = 12, **options) -> "PishguConfig":
        return cls(t_in=t_in, t_out=t_out, frame="heading", cv_residual=True, output_activation=False, **options)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def choices(self) -> tuple:
        """The baselines of kinematic_choice, in order."""
        return tuple(n.strip() for n in self.kinematic_choice.split(",") if n.strip())

    @property
    def across_choices(self) -> tuple:
        """The baselines of the across mix (kinematic_axes='separate'), in order: kinematic_across, else all."""
        named = tuple(n.strip() for n in self.kinematic_across.split(",") if n.strip())
        return named or self.choices

    @property
    def turn_steps(self) -> tuple:
        """k of each constant-turn-rate baseline (ct<k>) among the choices, in order."""
        return tuple(parse_baseline(n)[1] for n in self.choices if not is_linear(n))

    @property
    def takes_context(self) -> bool:
        """Whether the network can take context subjects: others of the frame that enter every subject's GIN
        sum without being predicted (how a frame is split across threads). The fully connected GIN only: a
        subject's neighbour lists and the dense interaction term would have to reach into the context."""
        return not self.neighbour_radius and not self.interaction and not self.noise_context


def conv_rows(t_in: int) -> tuple[int, int, int]:
    """Feature-map heights after each stride-2 convolution (no padding)."""
    h1 = (t_in - 2) // 2 + 1
    h2 = (h1 - 2) // 2 + 1
    h3 = (h2 - 2) // 2 + 1
    return h1, h2, h3


def conv_linear(x, conv: nn.Conv2d):
    """A convolution applied to its flattened patches x (..., in_channels * kh * kw)."""
    return F.linear(x, conv.weight.flatten(1), conv.bias)


def row_pairs(h, rows_out: int):
    """Patches of a (2 x 1) stride-2 conv on a channels-last map (n, H, C): (n, rows_out, C * 2), (c, kh) order."""
    n, _, c = h.shape
    return h[:, :2 * rows_out].reshape(n, rows_out, 2, c).transpose(2, 3).reshape(n, rows_out, 2 * c)


def band_matrix(kernel, rows: int):
    """(k_in, rows, rows): a 1-D 'same' convolution along rows with kernel (k_in, K) as a product."""
    half = kernel.shape[1] // 2
    j = torch.arange(rows)
    offset = j[:, None] - j[None, :] + half  # input row, output row -> kernel tap
    inside = (offset >= 0) & (offset < kernel.shape[1])
    return kernel[:, offset.clamp(0, kernel.shape[1] - 1)] * inside.to(kernel.dtype)


class MLP(nn.Module):
    """Two linear layers, leaky ReLU after each (the GIN's MLP0 and MLP1)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, slope: float):
        super().__init__()
        self.l1, self.l2, self.slope = nn.Linear(d_in, d_hidden), nn.Linear(d_hidden, d_out), slope

    def forward(self, x):
        return F.leaky_relu(self.l2(F.leaky_relu(self.l1(x), self.slope)), self.slope)


class GIN(nn.Module):
    """f'_i = MLP0((1 + eps) f_i) + MLP1(sum_{j != i, same frame} f_j), eps learned."""

    def __init__(self, d: int, slope: float):
        super().__init__()
        self.eps = nn.Parameter(torch.zeros(1))
        self.nn = MLP(d, d // 2, d // 4, slope)
        self.nn2 = MLP(d, d // 2, d // 4, slope)

    def forward(self, f, frame_index=None, n_frames: int | None = None, neighbours=None, context_sum=None):
        if neighbours is not None:  # bounded neighbourhoods (n, K), -1 padded
            others = (f[neighbours.clamp_min(0)] * (neighbours >= 0)[..., None].to(f.dtype)).sum(1)
        elif frame_index is None:  # one frame, plus the features of its context subjects (not predicted)
            others = f.sum(0, keepdim=True) - f
            if context_sum is not None:
                others = others + context_sum
        else:
            totals = f.new_zeros(n_frames, f.shape[1]).index_add_(0, frame_index, f)
            others = totals[frame_index] - f
        return self.nn((1 + self.eps) * f) + self.nn2(others)


class ChannelGate(nn.Module):
    def __init__(self, channels: int, reduction: int = 16):
        super().__init__()
        hidden = channels // reduction
        # Indices 1 and 3 match the authors' state_dict (flatten, linear, relu, linear).
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels))

    def forward(self, h):  # h (n, rows, C)
        gate = self.mlp(h.mean(1)) + self.mlp(h.amax(1))
        return h * torch.sigmoid(gate)[:, None, :]


class SpatialConv(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, 7, padding=3, bias=False)
        self.bn = nn.BatchNorm2d(1, eps=1e-5, momentum=0.01)

    def forward(self, pooled):  # pooled (n, 2, rows): [max, mean] over channels of a one-column map
        n, _, rows = pooled.shape
        band = band_matrix(self.conv.weight[0, :, :, 3], rows)  # a one-column map meets kernel column 3 only
        s = (pooled.reshape(n, 2 * rows) @ band.reshape(2 * rows, rows)).reshape(n, 1, rows, 1)
        return self.bn(s).reshape(n, rows)


class SpatialGate(nn.Module):
    def __init__(self):
        super().__init__()
        self.spatial = SpatialConv()

    def forward(self, h):  # h (n, rows, C)
        pooled = torch.stack([h.amax(2), h.mean(2)], 1)
        return h * torch.sigmoid(self.spatial(pooled))[:, :, None]


class CBAM(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.ChannelGate, self.SpatialGate = ChannelGate(channels), SpatialGate()

    def forward(self, h):
        return self.SpatialGate(self.ChannelGate(h))


def step_displacements(p):
    """p[t] - p[t-1] with a zero first step, as the authors' release expects."""
    return torch.cat([torch.zeros_like(p[:, :1]), p[:, 1:] - p[:, :-1]], 1)


INTERACTION_TINY = 1e-6  # m^2 under the square root of a distance (finite gradient at d = 0)
NOISE_TINY = 1e-3  # model units added to the mean line-fit residual before its log (a perfect line: log(1e-3))


def line_residual_map(t_in: int) -> np.ndarray:
    """(2 T_in, 2 T_in): a flat track (x0, y0, x1, ...) @ this = its residual about the least-squares line through
    its T_in positions (per axis, equal time steps)."""
    design = np.stack([np.ones(t_in), np.arange(t_in, dtype=np.float64)], 1)
    residual = np.eye(t_in) - design @ np.linalg.pinv(design)  # symmetric
    return np.kron(residual, np.eye(2))


def noise_measure_map(t_in: int, measure: str = "line") -> np.ndarray:
    """(2 T_in, W): a flat track @ this = the values whose RMS is `measure`: the residual about the least-squares
    line, or the third differences scaled by 1 / sqrt(20) (white noise of sigma per coordinate: RMS sigma)."""
    if measure == "line":
        return line_residual_map(t_in)
    third = np.zeros((t_in - 3, t_in))
    for s in range(t_in - 3):
        third[s, s:s + 4] = np.array([-1.0, 3.0, -3.0, 1.0]) / math.sqrt(20.0)
    return np.kron(third.T, np.eye(2))


def frame_pairs(n: int, frame_index=None, n_frames: int | None = None):
    """(i, j) index pairs of distinct subjects in the same frame (all distinct pairs without an index)."""
    if frame_index is None:
        frame_index = torch.zeros(n, dtype=torch.long)
        n_frames = 1
    order = torch.argsort(frame_index, stable=True)
    counts = torch.bincount(frame_index, minlength=n_frames)
    starts = torch.cumsum(counts, 0) - counts  # first sorted slot of each frame
    rep = counts[frame_index[order]]  # partners (self included) of each sorted subject
    i = torch.repeat_interleave(order, rep)
    first = torch.repeat_interleave(torch.cumsum(rep, 0) - rep, rep)
    j = order[torch.repeat_interleave(starts[frame_index[order]], rep) + torch.arange(int(rep.sum())) - first]
    keep = i != j
    return i[keep], j[keep]


def velocity(positions, steps: int = 1):
    """Mean displacement per step over the last ``steps`` steps: (n, 2)."""
    return (positions[:, -1] - positions[:, -1 - steps]) / steps


def acceleration(positions, steps: int = 1):
    """The last ``steps``-step mean velocity minus the one before it: (n, 2)."""
    return velocity(positions, steps) - velocity(positions[:, :-steps], steps)


def kinematic_maps(names, t_in: int, t_out: int):
    """(C, T_out, T_in): baseline c's future offsets from the last position are maps[c] @ track (per axis), for
    a track whose last position is the origin. Read off the runtime's own baselines (they are linear in the
    track), so training and `pishgu-edge eval --baseline` mean the same thing by each name."""
    basis = np.zeros((t_in, t_in, 2))
    basis[np.arange(t_in), np.arange(t_in), 0] = 1.0
    maps = [baseline_predict(n, basis, t_out)[:, :, 0].T for n in names]
    return torch.tensor(np.stack(maps) if maps else np.zeros((0, t_out, t_in)), dtype=torch.float32)


def turning_offsets(x, k: int, t_out: int):
    """The runtime's own `constant_turn_rate` of tracks x (n, T_in, 2) as future offsets from their last position
    (n, T_out, 2). Not linear in the track, so not one of `kinematic_maps`; a candidate the network only weighs, so
    no gradient flows through it."""
    track = x.detach().cpu().double().numpy()
    offsets = constant_turn_rate(track, t_out, k) - track[:, -1:]
    return torch.from_numpy(offsets).to(dtype=x.dtype, device=x.device)


def heading_axes(positions, tiny: float = 1e-6, steps: int = 1):
    """Unit vector of each subject's velocity over ``steps`` (+x where it stood still) and its left normal."""
    v = velocity(positions, steps)
    speed = v.norm(dim=-1, keepdim=True)
    u = torch.where(speed > tiny, v / speed.clamp_min(tiny), torch.tensor([1.0, 0.0], dtype=v.dtype))
    return u, torch.stack([-u[:, 1], u[:, 0]], -1)


class Pishgu(nn.Module):
    def __init__(self, config: PishguConfig = PishguConfig()):
        super().__init__()
        self.config = c = config
        t = c.t_in
        # the options whose limits depend on t_in, which the training CLI sets after building the config
        if c.velocity_steps >= t:
            raise ValueError(f"velocity_steps must be below t_in = {t}, got {c.velocity_steps}")
        if c.blend_baseline and c.blend_baseline not in baseline_names(t):
            raise ValueError(f"blend_baseline {c.blend_baseline!r} does not fit t_in = {t}; choose from "
                             f"{baseline_names(t)}")
        turning = tuple(f"ct{k}" for k in range(1, (t + 1) // 2))  # like ca<k>, ct<k> needs 2 k < t_in
        misfits = sorted(set(c.choices) - set(baseline_names(t)) - set(turning))
        if misfits:
            raise ValueError(f"kinematic_choice {misfits} does not fit t_in = {t}; choose from {baseline_names(t)} "
                             f"or ct<k> with 2 k < {t}")
        self.fc = nn.Linear(4 * t, 8 * t)
        self.conv1 = GIN(8 * t, c.negative_slope)
        self.conv2Da = nn.Conv2d(2, 64, (2, 2), stride=2)
        self.cbam1 = CBAM(64)
        self.conv2Db = nn.Conv2d(64, 128, (2, 1), stride=2)
        self.cbam2 = CBAM(128)
        self.conv2Dc = nn.Conv2d(128, 256, (2, 1), stride=2)
        self.cbam3 = CBAM(256)
        self.conv2Dd = nn.Conv2d(256, 2 * c.t_out, 1)
        if c.interaction:
            h = c.interaction
            # checked here, not in the config: TrainOptions builds its config before it knows the data's t_in
            if c.interaction_accel and c.t_in <= 2 * c.velocity_steps:
                raise ValueError(f"interaction_accel needs t_in > 2 x velocity_steps, got {c.t_in} and "
                                 f"{c.velocity_steps}")
            width = 6 if c.interaction_accel else 4  # [offset, relative step (, relative acceleration)] x (u, left)
            self.inter_phi = nn.Linear(2 * width + 1 if c.interaction_lane else width, h)
            self.inter_mid = nn.Linear(h, h)
            self.inter_out = nn.Linear(h, 2 * t)
        if c.noise_context:
            self.noise_in = nn.Linear(1, 2 * t)
            self.register_buffer("noise_map", torch.tensor(noise_measure_map(t, c.noise_measure), dtype=torch.float32),
                                 persistent=False)
        if c.kinematic_choice:
            # one logit per baseline; with separate axes those of the along mix, then those of the across mix
            across = len(c.across_choices) if c.kinematic_axes == "separate" else 0
            self.choice = nn.Linear(256, len(c.choices) + across)
            linear = [n for n in c.choices if is_linear(n)]
            self.register_buffer("kinematics", kinematic_maps(linear, t, c.t_out), persistent=False)
        if c.blend_baseline:
            self.register_buffer("blend_map", kinematic_maps([c.blend_baseline], t, c.t_out)[0], persistent=False)

    # Each method below is one block of the ONNX graph (export/onnx_export.py builds them in this order).
    def to_frame(self, positions):
        """Positions in the coordinates the network sees, plus what is needed to undo it."""
        if self.config.frame == "absolute":
            return positions, None
        last = positions[:, -1:]
        rel = positions - last
        if self.config.frame == "last":
            return rel, (last, None)
        k = self.config.velocity_steps
        u, left = heading_axes(positions, steps=k)
        if self.config.speed_floor:  # scaled axes: the frame's unit is the subject's own speed per step
            scale = velocity(positions, k).norm(dim=-1, keepdim=True).clamp_min(self.config.speed_floor)
            u, left = u / scale, left / scale
        local = torch.stack([(rel * u[:, None]).sum(-1), (rel * left[:, None]).sum(-1)], -1)
        return local, (last, (u, left))

    def neighbour_lists(self, positions, frame_index=None):
        """(n, K) long neighbour lists of a model with a radius (computed by the runtime's code), else None."""
        c = self.config
        if not c.neighbour_radius:
            return None
        index = None if frame_index is None else frame_index.cpu().numpy()
        lists = neighbour_lists(positions[:, -1].detach().cpu().numpy(), c.neighbour_radius, c.max_neighbours, index)
        return torch.from_numpy(lists).to(positions.device)

    def noise_term(self, positions, frame_index=None, n_frames=None, neighbours=None):
        """(n, 2 T_in) added to the GIN output: a learned map of log(each subject's noise measure, the RMS of its
        residual about its least-squares line or of its scaled third differences (`noise_measure_map`), averaged over
        the subject and its listed neighbours, or over its frame); None when the config has no noise_context."""
        if not self.config.noise_context:
            return None
        n = positions.shape[0]
        q = (positions.reshape(n, -1) @ self.noise_map).square().mean(1, keepdim=True).sqrt()  # (n, 1)
        if neighbours is not None:
            valid = (neighbours >= 0).to(q.dtype)
            others = (q[neighbours.clamp_min(0), 0] * valid).sum(1, keepdim=True)
            mean = (q + others) / (1 + valid.sum(1, keepdim=True))
        elif frame_index is None:
            mean = q.mean(0, keepdim=True).expand(n, 1)
        else:
            totals = q.new_zeros(n_frames, 1).index_add_(0, frame_index, q)
            counts = torch.bincount(frame_index, minlength=n_frames).to(q.dtype)[:, None]
            mean = (totals / counts)[frame_index]
        return self.noise_in(torch.log(mean + NOISE_TINY))

    def interaction_term(self, positions, frame_index=None, n_frames=None, neighbours=None):
        """(n, 2 T_in) added to the GIN output, or None when the config has no interaction.

        A sum over distinct same-frame pairs (from the neighbour lists, or all pairs of a frame); the
        ONNX graph computes the same sum over the lists, or densely over one frame.
        """
        c = self.config
        if not c.interaction:
            return None
        n, slope, r = positions.shape[0], c.negative_slope, c.interaction_range
        u, left = heading_axes(positions, steps=c.velocity_steps)
        step = velocity(positions, c.velocity_steps) * c.interaction_step_scale
        pv = [positions[:, -1] / r, step]
        if c.interaction_accel:
            pv.append(acceleration(positions, c.velocity_steps) * c.interaction_step_scale)
        pv = torch.cat(pv, 1)  # (n, 4 or 6)
        width = pv.shape[1]
        if neighbours is not None:
            valid = neighbours >= 0
            i, j = torch.arange(n).repeat_interleave(neighbours.shape[1])[valid.reshape(-1)], neighbours[valid]
        else:
            i, j = frame_pairs(n, frame_index, n_frames)
        d = (pv[j] - pv[i]).reshape(-1, width // 2, 2)  # (pairs, [position, step (, acceleration)], xy) in world axes
        ui, li = u[i][:, None], left[i][:, None]
        local = torch.stack([(d * ui).sum(-1), (d * li).sum(-1)], -1).reshape(-1, width)
        if c.interaction_lane:  # column 1 is the lateral offset / range
            gate = F.relu(1 - local[:, 1:2].abs() * (r / c.interaction_lane))
            local = torch.cat([local, gate, gate * local], 1)
        w = torch.exp(-torch.sqrt(d[:, 0].square().sum(-1) * (r * r) + INTERACTION_TINY) / r)
        phi = F.leaky_relu(self.inter_phi(local), slope) * w[:, None]
        if c.interaction_pool == "max":  # per channel over each subject's neighbours; none listed -> 0
            agg = phi.new_zeros(n, phi.shape[1]).scatter_reduce(0, i[:, None].expand_as(phi), phi, "amax",
                                                                 include_self=False)
        else:
            agg = phi.new_zeros(n, phi.shape[1]).index_add_(0, i, phi)
        return self.inter_out(F.leaky_relu(self.inter_mid(agg), slope))

    def features(self, x, disp):
        """fc on [coordinates, steps]: (n, 8 T_in), what the GIN sums over a frame."""
        n = x.shape[0]
        return F.leaky_relu(self.fc(torch.cat([x.reshape(n, -1), disp.reshape(n, -1)], 1)), self.config.negative_slope)

    def context_sum(self, context):
        """(1, 8 T_in): the summed features of context subjects (same frame, not predicted), or None."""
        if context is None:
            return None
        if not self.config.takes_context:
            raise ValueError("context subjects need the fully connected GIN (no neighbour_radius, no interaction)")
        x, _ = self.to_frame(context)
        return self.features(x, step_displacements(x)).sum(0, keepdim=True)

    def encode(self, x, disp, frame_index=None, n_frames=None, extra=None, neighbours=None, context_sum=None):
        """fc on [coordinates, steps], the GIN over the frame (+ the interaction term): (n, T_in, 2)."""
        c, n, slope = self.config, x.shape[0], self.config.negative_slope
        g = self.conv1(self.features(x, disp), frame_index, n_frames, neighbours, context_sum)
        if extra is not None:
            g = g + extra
        return F.leaky_relu(g, slope).reshape(n, c.t_in, 2)

    def first_conv(self, disp, g):
        """conv 2x2/s2 on the 2-channel map [steps, GIN] (n, 2, T_in, 2) -> channels-last (n, h1, 64)."""
        n, h1 = disp.shape[0], conv_rows(self.config.t_in)[0]
        m = torch.stack([disp, g], 1)[:, :, :2 * h1]  # rows beyond the last full patch are never read
        patches = m.reshape(n, 2, h1, 2, 2).permute(0, 2, 1, 3, 4).reshape(n, h1, 8)  # (channel, kh, kw)
        return F.leaky_relu(conv_linear(patches, self.conv2Da), self.config.negative_slope)

    def pair_conv(self, h, conv: nn.Conv2d, rows_out: int):
        """conv 2x1/s2 on a channels-last map (n, H, C) -> (n, rows_out, C_out)."""
        return F.leaky_relu(conv_linear(row_pairs(h, rows_out), conv), self.config.negative_slope)

    def kinematic_base(self, x, h):
        """Future offsets (n, T_out, 2) the residual is added to, in the network frame: constant velocity over
        velocity_steps, or the softmax-weighted mix of the kinematic_choice baselines (weights from h (n, 1, 256))."""
        c = self.config
        if not c.kinematic_choice:
            steps = torch.arange(1, c.t_out + 1, dtype=x.dtype)[:, None]
            return steps * ((x[:, -1] - x[:, -1 - c.velocity_steps]) / c.velocity_steps)[:, None]
        logits = self.choice(h[:, 0])
        n_choices = len(c.choices)
        weights = torch.softmax(logits[:, :n_choices], -1)  # (n, C)
        linear = iter(torch.einsum("cti,nid->cntd", self.kinematics, x))
        turning = iter(turning_offsets(x, k, c.t_out) for k in c.turn_steps)
        candidates = torch.stack([next(linear if is_linear(n) else turning) for n in c.choices], 1)  # (n, C, T, 2)
        if c.kinematic_axes == "joint":
            return torch.einsum("nc,nctd->ntd", weights, candidates)
        # separate: the across weights, zero for baselines outside kinematic_across
        slots = torch.tensor([c.choices.index(n) for n in c.across_choices])
        across = torch.zeros_like(weights).index_copy(1, slots, torch.softmax(logits[:, n_choices:], -1))
        return torch.einsum("ndc,nctd->ntd", torch.stack([weights, across], 1), candidates)  # d: along, across

    def head(self, h):
        """The 1x1 conv on the last one-row map (n, 1, 256) -> future steps (n, T_out, 2)."""
        out = conv_linear(h[:, 0], self.conv2Dd) * self.config.residual_scale
        if self.config.output_activation:
            out = F.leaky_relu(out, self.config.negative_slope)
        return out.reshape(-1, self.config.t_out, 2)

    def from_frame(self, offsets, undo, positions):
        """Future offsets from the last observed position (network frame) -> absolute positions."""
        if undo is None:
            return positions[:, -1:] + offsets
        last, axes = undo
        if axes is not None:  # the inverse of the (scaled) rotation: axes / |axes|^2
            u, left = axes
            inv = 1.0 / u.square().sum(-1, keepdim=True)
            offsets = (offsets[..., :1] * u[:, None] + offsets[..., 1:] * left[:, None]) * inv[:, None]
        return last + offsets

    def forward(self, positions, frame_index=None, n_frames: int | None = None, neighbours=None, context=None,
                with_base: bool = False):
        """positions (n, T_in, 2) absolute, oldest first -> absolute future positions (n, T_out, 2).

        frame_index (n,) long assigns subjects to frames when a batch holds several (n_frames of them);
        neighbours (n, K) long, -1 padded, the lists of a model with a radius (computed when not given);
        context (m, T_in, 2): further subjects of the one frame that every subject's GIN sum sees but that
        are not predicted (`PishguConfig.takes_context`): predicting a frame in parts with the rest as
        context gives the whole frame's prediction. with_base (training only) also returns the kinematic base
        alone as absolute positions, the prediction without the residual (needs cv_residual).
        """
        _, h2, h3 = conv_rows(self.config.t_in)
        if neighbours is None:
            neighbours = self.neighbour_lists(positions, frame_index)
        x, undo = self.to_frame(positions)
        disp = step_displacements(x)
        extra = self.interaction_term(positions, frame_index, n_frames, neighbours)
        noise = self.noise_term(positions, frame_index, n_frames, neighbours)
        if noise is not None:
            extra = noise if extra is None else extra + noise
        g = self.encode(x, disp, frame_index, n_frames, extra, neighbours, self.context_sum(context))
        h = self.cbam1(self.first_conv(disp, g))
        h = self.cbam2(self.pair_conv(h, self.conv2Db, h2))
        h = self.cbam3(self.pair_conv(h, self.conv2Dc, h3))
        offsets = self.head(h).cumsum(1)
        base = self.kinematic_base(x, h) if self.config.cv_residual else None
        future = self.blend(self.from_frame(offsets if base is None else offsets + base, undo, positions), positions)
        if with_base:
            if base is None:
                raise ValueError("with_base needs a model with cv_residual")
            return future, self.from_frame(base, undo, positions)
        return future

    def blend(self, future, positions):
        """(1 - w) future + w baseline(positions), the baseline linear in the track relative to its last position."""
        c = self.config
        if not c.blend_baseline:
            return future
        last = positions[:, -1:]
        baseline = last + torch.einsum("ti,nid->ntd", self.blend_map, positions - last)
        return (1 - c.blend_weight) * future + c.blend_weight * baseline


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
