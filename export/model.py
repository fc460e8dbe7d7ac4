"""Pishgu (Noghre, Katariya et al., ICCPS 2023) in plain PyTorch, readable against the paper's figure.

    positions (n, T_in, 2) -> [frame] -> fc -> GIN over all subjects of a frame -> 2-channel map
    [step displacements, GIN features] (T_in x 2) -> conv 2x2/s2 (64) -> CBAM -> conv 2x1/s2 (128)
    -> CBAM -> conv 2x1/s2 (256) -> CBAM -> 1x1 conv to 2*T_out steps -> cumulative sum -> [frame]^-1

No torch_geometric: the graph is fully connected within a frame, so a subject's neighbour sum is
`sum over its frame - itself`, O(n). Batches of many frames carry a frame index (segment sums),
so one frame never sees another.

Optional (`PishguConfig.interaction` > 0, heading frame only, off by default): a neighbour term
added to the GIN output, a distance-weighted sum of features of each same-frame neighbour's last
position and step relative to the subject, in the subject's heading frame (pair lists in torch,
dense n x n in the ONNX graph). The GIN alone only sums neighbours' own-frame features, so it
never sees where a neighbour is.

`PishguConfig.paper()` is faithful to the authors' release (absolute coordinates into fc, step
displacements with a zero first step, leaky ReLU on the final output); the other options are the
project's own variant (see `PishguConfig.edge()`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

FRAMES = ("absolute", "last", "heading")


@dataclass(frozen=True)
class PishguConfig:
    t_in: int = 8
    t_out: int = 12
    # Coordinates the network sees: "absolute" (the authors'), "last" (offsets from each subject's
    # last observed position) or "heading" (those offsets rotated so the last step points along +x).
    frame: str = "absolute"
    # Predict a residual over constant velocity instead of raw steps.
    cv_residual: bool = False
    # Leaky ReLU on the network's final output (the authors' release has it; it limits backward steps).
    output_activation: bool = True
    negative_slope: float = 0.01
    # Neighbour interaction (0 = off, the paper's network): hidden width H of a term added to the
    # GIN output, extra_i = MLP2(sum_{j != i, same frame} exp(-d_ij / range) phi(r_ij)), with r_ij
    # j's last position and last step relative to i's, in i's heading frame (positions / range).
    interaction: int = 0
    interaction_range: float = 10.0
    interaction_step_scale: float = 1.0  # the relative last step enters phi times this

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        if self.t_in < 4:
            raise ValueError(f"t_in must be >= 4 for three stride-2 convolutions, got {self.t_in}")
        if self.interaction < 0 or not self.interaction_range > 0 or not self.interaction_step_scale > 0:
            raise ValueError("interaction must be >= 0, interaction_range and interaction_step_scale > 0")
        if self.interaction and self.frame != "heading":
            raise ValueError("interaction needs frame='heading' (offsets are taken in each subject's heading frame)")

    @classmethod
    def paper(cls, t_in: int = 8, t_out: int = 12) -> "PishguConfig":
        return cls(t_in=t_in, t_out=t_out)

    @classmethod
    def edge(cls, t_in: int = 8, t_out: int = 12) -> "PishguConfig":
        return cls(t_in=t_in, t_out=t_out, frame="heading", cv_residual=True, output_activation=False)

    def to_dict(self) -> dict:
        return asdict(self)


def conv_rows(t_in: int) -> tuple[int, int, int]:
    """Feature-map heights after each stride-2 convolution (no padding)."""
    h1 = (t_in - 2) // 2 + 1
    h2 = (h1 - 2) // 2 + 1
    h3 = (h2 - 2) // 2 + 1
    return h1, h2, h3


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

    def forward(self, f, frame_index=None, n_frames: int | None = None):
        if frame_index is None:  # one frame
            others = f.sum(0, keepdim=True) - f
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

    def forward(self, x):
        gate = self.mlp(x.mean((2, 3))) + self.mlp(x.amax((2, 3)))
        return x * torch.sigmoid(gate)[:, :, None, None]


class SpatialConv(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, 7, padding=3, bias=False)
        self.bn = nn.BatchNorm2d(1, eps=1e-5, momentum=0.01)

    def forward(self, x):
        return self.bn(self.conv(x))


class SpatialGate(nn.Module):
    def __init__(self):
        super().__init__()
        self.spatial = SpatialConv()

    def forward(self, x):
        pooled = torch.cat([x.amax(1, keepdim=True), x.mean(1, keepdim=True)], 1)
        return x * torch.sigmoid(self.spatial(pooled))


class CBAM(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.ChannelGate, self.SpatialGate = ChannelGate(channels), SpatialGate()

    def forward(self, x):
        return self.SpatialGate(self.ChannelGate(x))


def step_displacements(p):
    """p[t] - p[t-1] with a zero first step, as the authors' release expects."""
    return torch.cat([torch.zeros_like(p[:, :1]), p[:, 1:] - p[:, :-1]], 1)


INTERACTION_TINY = 1e-6  # m^2 under the square root of a distance (finite gradient at d = 0)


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


def heading_axes(positions, tiny: float = 1e-6):
    """Unit vector of each subject's last step (+x where it stood still) and its left normal."""
    v = positions[:, -1] - positions[:, -2]
    speed = v.norm(dim=-1, keepdim=True)
    u = torch.where(speed > tiny, v / speed.clamp_min(tiny), torch.tensor([1.0, 0.0], dtype=v.dtype))
    return u, torch.stack([-u[:, 1], u[:, 0]], -1)


class Pishgu(nn.Module):
    def __init__(self, config: PishguConfig = PishguConfig()):
        super().__init__()
        self.config = c = config
        t = c.t_in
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
            self.inter_phi = nn.Linear(4, h)
            self.inter_mid = nn.Linear(h, h)
            self.inter_out = nn.Linear(h, 2 * t)
        if conv_rows(t)[2] != 1:
            raise ValueError(f"t_in={t} leaves {conv_rows(t)[2]} rows after the convolutions; expected 1")

    def to_frame(self, positions):
        """Positions in the coordinates the network sees, plus what is needed to undo it."""
        if self.config.frame == "absolute":
            return positions, None
        last = positions[:, -1:]
        rel = positions - last
        if self.config.frame == "last":
            return rel, (last, None)
        u, left = heading_axes(positions)
        local = torch.stack([(rel * u[:, None]).sum(-1), (rel * left[:, None]).sum(-1)], -1)
        return local, (last, (u, left))

    def from_frame(self, offsets, undo, positions):
        """Future offsets from the last observed position (network frame) -> absolute positions."""
        if undo is None:
            return positions[:, -1:] + offsets
        last, axes = undo
        if axes is not None:
            u, left = axes
            offsets = offsets[..., :1] * u[:, None] + offsets[..., 1:] * left[:, None]
        return last + offsets

    def interaction_term(self, positions, frame_index=None, n_frames=None):
        """(n, 2 T_in) added to the GIN output, or None when the config has no interaction.

        sum over distinct same-frame pairs (pair lists, so many frames batch cheaply); the ONNX
        graph computes the same sum densely over one frame.
        """
        c = self.config
        if not c.interaction:
            return None
        n, slope, r = positions.shape[0], c.negative_slope, c.interaction_range
        u, left = heading_axes(positions)
        step = (positions[:, -1] - positions[:, -2]) * c.interaction_step_scale
        pv = torch.cat([positions[:, -1] / r, step], 1)  # (n, 4)
        i, j = frame_pairs(n, frame_index, n_frames)
        d = (pv[j] - pv[i]).reshape(-1, 2, 2)  # (pairs, [position, step], xy) in world axes
        ui, li = u[i][:, None], left[i][:, None]
        local = torch.stack([(d * ui).sum(-1), (d * li).sum(-1)], -1).reshape(-1, 4)
        w = torch.exp(-torch.sqrt(d[:, 0].square().sum(-1) * (r * r) + INTERACTION_TINY) / r)
        phi = F.leaky_relu(self.inter_phi(local), slope) * w[:, None]
        agg = phi.new_zeros(n, phi.shape[1]).index_add_(0, i, phi)
        return self.inter_out(F.leaky_relu(self.inter_mid(agg), slope))

    def steps(self, x, disp, frame_index=None, n_frames=None, extra=None):
        """The network proper: frame coordinates and steps (n, T_in, 2) -> future steps (n, T_out, 2).

        extra (n, 2 T_in), the interaction term, is added to the GIN output before its activation.
        """
        c, n, slope = self.config, x.shape[0], self.config.negative_slope
        f = F.leaky_relu(self.fc(torch.cat([x.reshape(n, -1), disp.reshape(n, -1)], 1)), slope)
        g = self.conv1(f, frame_index, n_frames)
        if extra is not None:
            g = g + extra
        g = F.leaky_relu(g, slope).reshape(n, c.t_in, 2)
        m = torch.stack([disp, g], 1)  # (n, 2, T_in, 2): channel 0 displacements, channel 1 GIN
        m = self.cbam1(F.leaky_relu(self.conv2Da(m), slope))
        m = self.cbam2(F.leaky_relu(self.conv2Db(m), slope))
        m = self.cbam3(F.leaky_relu(self.conv2Dc(m), slope))
        out = self.conv2Dd(m)
        if c.output_activation:
            out = F.leaky_relu(out, slope)
        return out.reshape(n, c.t_out, 2)

    def forward(self, positions, frame_index=None, n_frames: int | None = None):
        """positions (n, T_in, 2) absolute, oldest first -> absolute future positions (n, T_out, 2).

        frame_index (n,) long assigns subjects to frames when a batch holds several (n_frames of them).
        """
        x, undo = self.to_frame(positions)
        disp = step_displacements(x)
        extra = self.interaction_term(positions, frame_index, n_frames)
        steps = self.steps(x, disp, frame_index, n_frames, extra)
        if self.config.cv_residual:
            steps = steps + disp[:, -1:]
        return self.from_frame(steps.cumsum(1), undo, positions)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
