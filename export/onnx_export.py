"""Export a Pishgu module to the ONNX contract: positions (n, T_in, 2) -> future (n, T_out, 2), absolute.

The graph is written by hand, one function per block of `Pishgu.forward` (export/model.py), in the
same order and under the same names: `to_frame`, `interaction_term`, `encode`, `first_conv`, `cbam`,
`pair_conv`, `head`; `blocks` chains them and `tests/test_onnx.py` checks each block's output against
its torch method. A model change is one edit in model.py and the matching edit here.

Where a graph block does more or less than the method of the same name, and why:

- `to_frame` returns the linear map into the frame (`FrameView.pre`) instead of applying it: its consumers fold it.
- `encode` (torch: `features` + `encode`) ends at the GIN's last activation; the reshape to (n, T_in, 2) and the
  step displacements (`step_displacements`) fold into `first_conv`'s patch product.
- the last `cbam` returns (gated, gate): the last spatial gate scales the head's outputs, not the 256 channels.
- `head` (torch: `head` + `kinematic_base` + `cumsum` + `from_frame`) is one block: the cumulative sum, the
  kinematic base and the way back to world axes are fixed products.

Channels-last like the module; on top of it, what the graph folds: every consumer of the frame
change is linear, so it folds into their weights; the steps and the GIN's activation share the first
conv's patch product; CBAM's spatial attention is a banded matrix with BatchNorm folded in; the
cumulative sum, the constant-velocity residual and the last position are fixed products. A traced
`torch.onnx.export` of the same module is slower in onnxruntime (`benchmarks/README.md`).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from pishgu_edge.card import CONTEXT_NAME, INPUT_NAME, NEIGHBOURS_NAME, OFFSETS_NAME, OUTPUT_NAME, ModelSpec
from pishgu_edge.metrics import TURN_TINY, is_linear, turn_steps
from pishgu_edge.predictor import graph_feed

from .model import CBAM, INTERACTION_TINY, NOISE_TINY, Pishgu, PishguConfig, conv_rows, noise_measure_map

OPSET = 18
POOL_FLOOR = -1e9  # added to padded neighbours' features before a max: below any real feature


class _Graph:
    """Collects nodes and constant initializers with unique names."""

    def __init__(self):
        self.nodes, self.inits, self.count, self.cache = [], [], 0, {}

    def const(self, array, name="c"):
        """An initializer holding `array` (each distinct constant stored once)."""
        array = np.asarray(array)
        if array.dtype.kind in "iu":
            array = array.astype(np.int64)
        else:
            # Flush subnormals: the authors' checkpoints hold weights like 1e-43 (decayed to nothing),
            # and a CPU multiplying by subnormals runs ~50x slower for no change in the result.
            array = array.astype(np.float32)
            array[np.abs(array) < np.finfo(np.float32).tiny] = 0.0
        key = (array.dtype.str, array.shape, array.tobytes())
        if key not in self.cache:
            self.count += 1
            self.cache[key] = f"{name}_{self.count}"
            self.inits.append(numpy_helper.from_array(array, self.cache[key]))
        return self.cache[key]

    def op(self, op_type, *inputs, name=None, **attrs):
        self.count += 1
        out = f"{name or op_type.lower()}_{self.count}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    def matmul(self, x, weight, bias=None, name="mm"):
        y = self.op("MatMul", x, self.const(weight, name + "_w"), name=name)
        return y if bias is None else self.op("Add", y, self.const(bias, name + "_b"))

    def gemm(self, x, weight, bias=None, c=None, act=None, name="gemm", **act_attrs):
        """x (2-D) @ weight + (bias or c), then an optional activation (onnxruntime fuses it into the Gemm)."""
        if bias is not None and c is not None:
            raise ValueError("a Gemm adds one C: fold the bias into c")
        inputs = [x, self.const(weight, name + "_w")]
        if bias is not None:
            inputs.append(self.const(bias, name + "_b"))
        elif c is not None:
            inputs.append(c)
        y = self.op("Gemm", *inputs, name=name)
        return y if act is None else self.op(act, y, **act_attrs)

    def rows(self, x, start, stop):
        """x[:, start:stop] along axis 1."""
        return self.op("Slice", x, self.const([start]), self.const([stop]), self.const([1]))

    def reshape(self, x, shape):
        return self.op("Reshape", x, self.const(shape))


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def cbam(g: _Graph, x: str, cbam: CBAM, rows: int, channels: int, keep_rows: int):
    """CBAM on a channels-last map x (n * rows, channels); returns (n, keep_rows, channels), or for
    one row the channel-gated map (n, C) and the spatial gate (n, 1) apart.

    No reduction over a middle axis and no Concat: the channel gate's mean over rows is a product of
    the flattened map with W1 / rows stacked `rows` times; the spatial gate reduces over the last
    axis only (max and sum), then applies the (BatchNorm-folded) band matrix as products. Rows beyond
    `keep_rows` (never read by the next convolution) get no spatial gate and are dropped.
    """
    mlp = cbam.ChannelGate.mlp
    w1, b1, w2, b2 = _np(mlp[1].weight), _np(mlp[1].bias), _np(mlp[3].weight), _np(mlp[3].bias)
    conv, bn = cbam.SpatialGate.spatial.conv, cbam.SpatialGate.spatial.bn
    kernel = _np(conv.weight)[0, :, :, 3]  # (2, 7): [max, mean] x kernel rows; one-column maps see column 3
    scale = _np(bn.weight)[0] / np.sqrt(_np(bn.running_var)[0] + bn.eps)
    shift = _np(bn.bias)[0] - _np(bn.running_mean)[0] * scale
    half = kernel.shape[1] // 2
    band = np.zeros((2, rows, rows))  # ([max, mean], input row, output row)
    for out_row in range(rows):
        for in_row in range(max(0, out_row - half), min(rows, out_row + half + 1)):
            band[:, in_row, out_row] = kernel[:, in_row - out_row + half] * scale
    # Channel gate: MLP(avg) + MLP(max) = W2 (relu(W1 avg + b1) + relu(W1 max + b1)) + 2 b2.
    if rows == 1:  # avg = max = x
        hidden = g.gemm(x, w1.T, b1, act="Relu")
        gated = g.op("Mul", x, g.gemm(hidden, 2 * w2.T, 2 * b2, act="Sigmoid"))  # (n, C)
        peak = g.op("ReduceMax", gated, g.const([1]), keepdims=1)  # (n, 1)
    else:
        x3 = g.reshape(x, [-1, rows, channels])
        flat = g.reshape(x, [-1, rows * channels])
        h_avg = g.gemm(flat, np.tile(w1.T / rows, (rows, 1)), b1, act="Relu")
        h_max = g.gemm(g.op("ReduceMax", x3, g.const([1]), keepdims=0), w1.T, b1, act="Relu")
        gate = g.gemm(h_max, w2.T, c=g.gemm(h_avg, w2.T, 2 * b2), act="Sigmoid")  # (n, C)
        gated = g.op("Mul", x3, g.op("Unsqueeze", gate, g.const([1])))  # (n, rows, C)
        peak = g.op("ReduceMax", gated, g.const([2]), keepdims=0)  # (n, rows)
    # Spatial gate: a 7x7 conv over [max, mean] of one-column maps is a banded rows x rows product.
    if rows > 1:  # a sum over the last axis, then the band (faster than one product with few columns)
        sums = g.op("ReduceSum", gated, g.const([2]), keepdims=0)  # (n, rows)
        mean_part = g.gemm(sums, band[1][:, :keep_rows] / channels, np.full(keep_rows, shift))
    else:
        mean_part = g.gemm(gated, np.full((channels, 1), band[1][0, 0] / channels), np.full(1, shift))
    spatial = g.gemm(peak, band[0][:, :keep_rows], c=mean_part, act="Sigmoid")  # (n, keep_rows)
    if rows == 1:
        return gated, spatial  # the caller scales the next product's output instead
    if keep_rows < rows:
        gated = g.rows(gated, 0, keep_rows)
    return g.op("Mul", gated, g.op("Unsqueeze", spatial, g.const([2])))  # (n, keep_rows, C): pair_conv reshapes it


@dataclass
class FrameView:
    """The graph's form of `Pishgu.to_frame`: the coordinates the network sees are `src @ pre`.

    Every consumer of those coordinates is linear, so `pre` (a constant) is folded into its weights
    and only the heading frame computes anything (`axes`: each subject's unit heading, (n, 2)).
    """

    flat: str  # the input, (n, 2 T_in): x0, y0, x1, y1, ...
    src: str
    pre: np.ndarray
    axes: Optional[str]  # unit heading (n, 2)
    neighbours: Optional["NeighbourView"] = None
    axes_out: Optional[str] = None  # offsets (network frame) -> world: the axes times the frame's scale


@dataclass
class NeighbourView:
    """The `neighbours` input of a model with a radius: gather indices and a validity mask."""

    index: str  # (n, K) int64, padding (-1) replaced by 0
    valid: str  # (n, K) float: 1 for a real neighbour


def neighbour_view(g: _Graph) -> NeighbourView:
    valid = g.op("Cast", g.op("GreaterOrEqual", NEIGHBOURS_NAME, g.const(np.array(0))), to=TensorProto.FLOAT)
    return NeighbourView(g.op("Max", NEIGHBOURS_NAME, g.const(np.array(0))), valid)


def neighbour_sum(g: _Graph, x: str, width: int, k_max: int) -> str:
    """sum over each subject's neighbours of the rows of x (n, width) -> (n, width): x gets a zero row last, which
    padding (-1) gathers; the lists' transpose gathers (K, n, width), so that the sum over K is one (1, K) product."""
    padded = g.op("Concat", x, g.const(np.zeros((1, width)), "zero_row"), axis=0)
    listed = g.op("Gather", padded, g.op("Transpose", NEIGHBOURS_NAME, perm=[1, 0]), axis=0)  # (K, n, width)
    summed = g.op("MatMul", g.const(np.ones((1, k_max))), g.reshape(listed, [k_max, -1]))
    return g.reshape(summed, [-1, width])


def _track_maps(t: int, t_out: int) -> dict:
    """Fixed linear maps on a flattened track (2 T_in values) and on flattened future steps."""
    eye = np.eye(2 * t)
    last = np.zeros((2 * t, 2 * t))  # flat @ last: the last position at every step
    swap = np.zeros((2 * t, 2 * t))  # (x, y) -> (y, -x) per step
    diff = np.zeros((2 * t, 2 * t))  # step displacements, zero first step
    for step in range(t):
        last[2 * (t - 1):, 2 * step: 2 * step + 2] = np.eye(2)
        swap[2 * step + 1, 2 * step], swap[2 * step, 2 * step + 1] = 1.0, -1.0
        if step:
            for k in range(2):
                diff[2 * step + k, 2 * step + k], diff[2 * (step - 1) + k, 2 * step + k] = 1.0, -1.0
    to_end = np.zeros((2 * t, 2 * t_out))  # flat @ to_end: the last observed position at every future step
    for k in range(t_out):
        to_end[2 * (t - 1):, 2 * k: 2 * k + 2] = np.eye(2)
    return {"eye": eye, "last": last, "swap": swap, "diff": diff, "to_end": to_end}


def velocity_map(t: int, steps: int) -> np.ndarray:
    """(2 T_in, 2): flat track @ this = `model.velocity` over `steps` steps."""
    m = np.zeros((2 * t, 2))
    m[2 * (t - 1):] += np.eye(2) / steps
    m[2 * (t - 1 - steps): 2 * (t - steps)] -= np.eye(2) / steps
    return m


def earlier_velocity_map(t: int, steps: int) -> np.ndarray:
    """(2 T_in, 2): flat track @ this = the mean velocity over the `steps` steps before the last `steps`."""
    return 2 * velocity_map(t, 2 * steps) - velocity_map(t, steps)


def acceleration_map(t: int, steps: int) -> np.ndarray:
    """(2 T_in, 2): flat track @ this = `model.acceleration` over `steps` steps."""
    return velocity_map(t, steps) - earlier_velocity_map(t, steps)


def to_frame(g: _Graph, model: Pishgu, source: str = INPUT_NAME) -> FrameView:
    """`Pishgu.to_frame` of the graph input `source` (the positions, or the context subjects)."""
    c, t = model.config, model.config.t_in
    maps = _track_maps(t, c.t_out)
    eye, rel = maps["eye"], maps["eye"] - maps["last"]
    flat = g.reshape(source, [-1, 2 * t])
    nb = neighbour_view(g) if c.neighbour_radius and source == INPUT_NAME else None
    if c.frame == "absolute":
        return FrameView(flat, flat, eye, None, nb)
    if c.frame == "last":
        return FrameView(flat, flat, rel, None, nb)
    # u = v / |v| with v the velocity (+x where still); local = (rel . u, rel . left) with left = (-uy, ux):
    # local_x = rel_x ux + rel_y uy, local_y = rel_y ux - rel_x uy, i.e. rel * ux + (rel @ swap) * uy.
    v = g.op("MatMul", flat, g.const(velocity_map(t, c.velocity_steps), "velocity"))  # (n, 2)
    speed = g.op("Sqrt", g.op("ReduceSumSquare", v, g.const([1]), keepdims=1))
    tiny = g.const(np.array(1e-6))
    axes = g.op("Where", g.op("Greater", speed, tiny), g.op("Div", v, g.op("Max", speed, tiny)),
                g.const(np.array([[1.0, 0.0]])))  # (n, 2): ux, uy
    axes_in, axes_out = axes, axes
    if c.speed_floor:  # the frame's unit is the subject's own last step (at least speed_floor)
        scale = g.op("Max", speed, g.const(np.array(c.speed_floor)))
        axes_in, axes_out = g.op("Div", axes, scale), g.op("Mul", axes, scale)
    spread = np.zeros((2, 4 * t))
    spread[0, : 2 * t], spread[1, 2 * t:] = 1.0, 1.0
    both = g.op("MatMul", flat, g.const(np.concatenate([rel, rel @ maps["swap"]], 1), "rel"))  # (n, 4T)
    src = g.op("Mul", both, g.op("MatMul", axes_in, g.const(spread, "spread")))
    return FrameView(flat, src, np.concatenate([eye, eye]), axes, nb, axes_out)  # local = sum of the two halves


def noise_term(g: _Graph, model: Pishgu, frame: FrameView, into: np.ndarray) -> str:
    """`Pishgu.noise_term` times the linear map `into` (folded into its layer): the RMS of each track's residual
    about its least-squares line or of its scaled third differences (one product of the flat track), averaged over
    the subject and its listed neighbours (a masked gather-sum) or over the frame, then log and one affine map."""
    t = model.config.t_in
    residual = g.op("MatMul", frame.flat, g.const(noise_measure_map(t, model.config.noise_measure), "noise_measure"))
    q = g.op("Sqrt", g.op("ReduceMean", g.op("Mul", residual, residual), g.const([1]), keepdims=1))  # (n, 1)
    if frame.neighbours is not None:
        nb = frame.neighbours
        count = g.op("ReduceSum", nb.valid, g.const([1]), keepdims=1)  # (n, 1)
        listed = neighbour_sum(g, q, 1, model.config.max_neighbours)  # (n, 1)
        mean = g.op("Div", g.op("Add", q, listed), g.op("Add", count, g.const(np.array(1.0))))
    else:
        mean = g.op("ReduceMean", q, g.const([0]), keepdims=1)  # (1, 1): one frame, broadcast below
    level = g.op("Log", g.op("Add", mean, g.const(np.array(NOISE_TINY))))
    weight, bias = _np(model.noise_in.weight).T, _np(model.noise_in.bias)  # (1, 2 T), (2 T,)
    return g.gemm(level, weight @ into, bias @ into, name="noise_in")


def interaction_term(g: _Graph, model: Pishgu, frame: FrameView, into: np.ndarray) -> str:
    """`Pishgu.interaction_term` dense over the frame, times the linear map `into` (folded into its last layer).

    phi's first layer on r_ij = R_i (pv_j - pv_i), pv = [last position / range, last step x scale] and
    R_i the rotation into i's heading frame, is linear, so it splits into a part of j seen along i's
    axes and a part of i alone: W R_i pv_j = ux_i (pv_j @ Wa) + uy_i (pv_j @ Wb). With P = [Wa; Wb]
    applied to every pv_j, (n, 2) axes @ (2, H n) builds all n^2 H pre-activations in one product,
    minus q_i = (its own j = i term) - bias. Weights exp(-d_ij / range) (from (n, n) offsets) with
    the diagonal zeroed (1 - EyeLike); the sum over j is a batched (n, H, n) x (n, n, 1) product.
    n = 1 has no neighbour: a zero sum.
    """
    c = model.config
    if frame.neighbours is not None:
        return _interaction_lists(g, model, frame, into)
    t, leaky, rng, hid = c.t_in, c.negative_slope, c.interaction_range, c.interaction
    x_flat, axes = frame.flat, frame.axes
    sel = np.zeros((2 * t, 4))  # x_flat @ sel = pv
    sel[2 * (t - 1):, :2] = np.eye(2) / rng
    sel[:, 2:] = velocity_map(t, c.velocity_steps) * c.interaction_step_scale
    w_phi = _np(model.inter_phi.weight).T  # (4, H) on local [px, py, vx, vy]
    # local = (d . u, d . left), left = (-uy, ux): x-parts ux dx + uy dy, y-parts ux dy - uy dx.
    w_a = np.zeros((4, hid))  # coefficient of ux
    w_b = np.zeros((4, hid))  # coefficient of uy
    for k in (0, 2):  # x then y of position (k = 0) and of step (k = 2)
        w_a[k], w_a[k + 1] = w_phi[k], w_phi[k + 1]
        w_b[k], w_b[k + 1] = -w_phi[k + 1], w_phi[k]
    ab = g.op("MatMul", x_flat, g.const(sel @ np.concatenate([w_a, w_b], 1), "pair_ab"))  # (n, 2H): A | B
    spread = np.zeros((2, 2 * hid))
    spread[0, :hid], spread[1, hid:] = 1.0, 1.0
    own = g.gemm(g.op("Mul", ab, g.op("MatMul", axes, g.const(spread, "spread"))),
                 np.concatenate([np.eye(hid), np.eye(hid)]), -_np(model.inter_phi.bias), name="pair_own")  # (n, H)
    # (n, H, n) layout: the per-(i, h) subtraction then broadcasts over rows of n, which onnxruntime
    # runs far faster than over (n, n, H) with spans of H.
    p = g.reshape(g.op("Transpose", g.reshape(ab, [-1, 2, hid]), perm=[1, 2, 0]), [2, -1])  # (2, H n)
    pre = g.op("Reshape", g.op("MatMul", axes, p), g.const([0, hid, -1]))  # (n, H, n)
    phi = g.op("LeakyRelu", g.op("Sub", pre, g.op("Unsqueeze", own, g.const([2]))), alpha=leaky)
    # Distances from 2-D (n, n) differences of x and y (broadcast (1, n) - (n, 1)).
    dsq = None
    for k in range(2):
        col = g.op("MatMul", x_flat, g.const(sel[:, k: k + 1], "pair_pos"))  # (n, 1)
        dk = g.op("Sub", g.op("Transpose", col, perm=[1, 0]), col)  # (n, n): p_j - p_i
        sq = g.op("Mul", dk, dk)
        dsq = sq if dsq is None else g.op("Add", dsq, sq)
    dist = g.op("Sqrt", g.op("Add", dsq, g.const(np.array(INTERACTION_TINY / rng ** 2))))
    off_diag = g.op("Sub", g.const(np.array(1.0)), g.op("EyeLike", dsq))
    weight = g.op("Mul", g.op("Exp", g.op("Neg", dist)), off_diag)  # (n, n)
    agg = g.reshape(g.op("MatMul", phi, g.op("Unsqueeze", weight, g.const([2]))), [-1, hid])  # (n, H, 1)
    mid = g.gemm(agg, _np(model.inter_mid.weight).T, _np(model.inter_mid.bias), act="LeakyRelu", alpha=leaky)
    w_out, b_out = _np(model.inter_out.weight).T, _np(model.inter_out.bias)
    return g.gemm(mid, w_out @ into, b_out @ into, name="inter_out")


def _interaction_lists(g: _Graph, model: Pishgu, frame: FrameView, into: np.ndarray) -> str:
    """`interaction_term` over the neighbour lists: (n, K, .) tensors, linear in n.

    onnxruntime broadcasts slowly when the repeated span is short (one per (i, k) pair or per subject row), so
    nothing here broadcasts over K: what each pair needs of its subject is tiled across K by one product of the
    flat track, and what each pair scales by (its weight, lane window, padding) enters phi's one product as
    columns. phi's weighting folds in because the leaky ReLU is positively homogeneous, leaky(z) w = leaky(z w)
    for w >= 0: phi's input is (x, 1) w, and padded pairs get one more column driving them far below any feature.
    """
    c = model.config
    t, leaky, rng, k_max, hid = c.t_in, c.negative_slope, c.interaction_range, c.max_neighbours, c.interaction
    nb = frame.neighbours
    # Per subject: [step (, acceleration)] x scale and a constant 1; gathered for j, minus i's tiled over K.
    maps = [velocity_map(t, c.velocity_steps)] + ([acceleration_map(t, c.velocity_steps)] if c.interaction_accel
                                                  else [])
    table_w = np.concatenate(maps + [np.zeros((2 * t, 1))], 1) * c.interaction_step_scale  # (2 T, q)
    q = table_w.shape[1]
    table_b = np.zeros(q)
    table_b[-1] = 1.0
    table = g.gemm(frame.flat, table_w, table_b, name="pair_table")  # (n, q)
    own = g.op("Reshape", g.op("MatMul", frame.flat, g.const(np.tile(table_w, (1, k_max)), "pair_own")),
               g.const([0, k_max, q]))  # (n, K, q): i's own row, constant column 0
    rel = g.op("Sub", g.op("Gather", table, nb.index, axis=0), own)  # (n, K, q): [j - i (2 each), 1]
    # d = [offset / range, relative vectors, 1] (width + 1) and its per-vector swap (y, -x); then
    # local = d ux + swap(d) uy, the vectors in i's heading frame (the 1 kept by its own factor). The offsets come in
    # exact (the runtime's, from float64), never from differences of absolute positions in float32.
    width = 2 + q - 1
    d_of_off, d_of_rel = np.zeros((2, width + 1)), np.zeros((q, width + 1))
    d_of_off[:, :2] = np.eye(2) / rng
    d_of_rel[:, 2:] = np.eye(q)
    swap = np.zeros((width + 1, width + 1))
    for v in range(0, width, 2):
        swap[v + 1, v], swap[v, v + 1] = 1.0, -1.0
    both = g.op("Add",
                g.op("MatMul", OFFSETS_NAME, g.const(np.concatenate([d_of_off, d_of_off @ swap], 1), "pair_off")),
                g.op("MatMul", rel, g.const(np.concatenate([d_of_rel, d_of_rel @ swap], 1), "pair_rel")))
    factor_w = np.zeros((2, 2 * (width + 1)))  # axes @ this + factor_b: [ux .. ux, 1, uy .. uy, 0]
    factor_w[0, :width], factor_w[1, width + 1: 2 * width + 1] = 1.0, 1.0
    factor_b = np.zeros(2 * (width + 1))
    factor_b[width] = 1.0
    factors = g.op("Reshape", g.gemm(frame.axes, np.tile(factor_w, (1, k_max)), np.tile(factor_b, k_max),
                                     name="pair_axes"), g.const([0, k_max, 2 * (width + 1)]))
    rotated = g.op("Mul", both, factors)  # (n, K, 2 (width + 1)); local_ext = rotated @ [I; I] = [local, 1]
    halves = np.concatenate([np.eye(width + 1), np.eye(width + 1)])
    # phi's input columns: [local, (g, g local,) 1 (bias), (padding)] = this product x the pair's scales
    lane, pooled_max = bool(c.interaction_lane), c.interaction_pool == "max"
    n_in = (2 * width + 1 if lane else width) + 1 + pooled_max
    cols = np.zeros((width + 1, n_in))
    cols[:width, :width] = np.eye(width)
    cols[width, width:] = 1.0  # the 1s: g and the bias (and padding) columns
    if lane:
        cols[:width, width + 1: 2 * width + 1] = np.eye(width)
        cols[width, width + 1: 2 * width + 1] = 0.0
    unscaled = g.op("MatMul", rotated, g.const(halves @ cols, "pair_cols"))  # (n, K, n_in): phi input before scaling
    valid = nb.valid
    dsq = g.op("Squeeze", g.op("MatMul", g.op("Mul", OFFSETS_NAME, OFFSETS_NAME), g.const(np.ones((2, 1)))),
               g.const([2]))  # (n, K): |p_j - p_i|^2
    dist = g.op("Sqrt", g.op("Add", dsq, g.const(np.array(INTERACTION_TINY))))
    weight = g.op("Mul", g.op("Exp", g.op("Mul", dist, g.const(np.array(-1.0 / rng)))), valid)  # (n, K), 0 padding
    scales, scale_cols = [weight], [np.r_[np.ones(width), 0.0, np.zeros(n_in - width - 1)]]
    if lane:  # g = max(0, 1 - |lateral offset| / lane); column 1 of local = lateral / range
        lateral = g.op("Squeeze", g.op("MatMul", rotated, g.const(halves[:, 1:2], "pair_lateral")), g.const([2]))
        gate = g.op("Relu", g.op("Sub", g.const(np.array(1.0)),
                                 g.op("Mul", g.op("Abs", lateral), g.const(np.array(rng / c.interaction_lane)))))
        scales.append(g.op("Mul", weight, gate))
        gated = np.zeros(n_in)
        gated[width: 2 * width + 1] = 1.0
        scale_cols.append(gated)
    bias_col = 2 * width + 1 if lane else width
    scale_cols[0][bias_col] = 1.0  # the bias scales with the weight too
    if pooled_max:  # padding: leaky(PAD) lands at POOL_FLOOR, below any feature; real pairs get exactly 0 here
        pad = POOL_FLOOR / leaky if leaky > 0 else POOL_FLOOR
        scales.append(g.op("Mul", g.op("Sub", g.const(np.array(1.0)), valid), g.const(np.array(pad))))
        scale_cols.append(np.eye(n_in)[n_in - 1])
    stacked = g.op("Reshape", g.op("Concat", *[g.op("Unsqueeze", s_, g.const([0])) for s_ in scales], axis=0),
                   g.const([len(scales), -1]))  # (s, n K)
    scale = g.op("Gemm", stacked, g.const(np.stack(scale_cols), "pair_scale"), transA=1)  # (n K, n_in)
    w_phi = _np(model.inter_phi.weight).T  # (inputs, H)
    w_in = np.concatenate([w_phi, _np(model.inter_phi.bias)[None]] + ([np.ones((1, hid))] if pooled_max else []))
    phi = g.gemm(g.op("Mul", g.reshape(unscaled, [-1, n_in]), scale), w_in, act="LeakyRelu", name="phi", alpha=leaky)
    phi = g.reshape(phi, [-1, k_max, hid])  # (n, K, H), already weighted
    if pooled_max:  # a subject with no listed neighbour gets 0
        agg = g.op("Mul", g.op("ReduceMax", phi, g.const([1]), keepdims=0),
                   g.op("ReduceMax", valid, g.const([1]), keepdims=1))  # (n, H)
    else:
        agg = g.op("ReduceSum", phi, g.const([1]), keepdims=0)
    mid = g.gemm(agg, _np(model.inter_mid.weight).T, _np(model.inter_mid.bias), act="LeakyRelu", alpha=leaky)
    w_out, b_out = _np(model.inter_out.weight).T, _np(model.inter_out.bias)
    return g.gemm(mid, w_out @ into, b_out @ into, name="inter_out")


def encode(g: _Graph, model: Pishgu, frame: FrameView, context: Optional[FrameView] = None) -> str:
    """`Pishgu.encode` up to its last activation: (n, 4 T_in) = [MLP0 | MLP1] of the GIN.

    `Pishgu.encode` = leaky(MLP0 + MLP1 (+ interaction)); `first_conv` adds and activates them, fused
    into its patch product. fc on [x, steps(x)] is one product (the steps are a fixed map of x);
    MLP0's and MLP1's first layers are one product, and MLP1 sees (frame sum - self), linear, so
    z = f @ [W0, -W1] + (sum over the frame of f) @ [0, W1] + b. Context subjects (`Pishgu.context_sum`) add
    their features to the frame sum.
    """
    c, t, leaky = model.config, model.config.t_in, model.config.negative_slope
    diff = _track_maps(t, c.t_out)["diff"]
    w_fc = _np(model.fc.weight)
    w_eff = w_fc[:, : 2 * t].T + diff @ w_fc[:, 2 * t:].T
    def features(view: FrameView) -> str:
        return g.gemm(view.src, view.pre @ w_eff, _np(model.fc.bias), act="LeakyRelu", alpha=leaky)

    f = features(frame)
    gin = model.conv1
    w0, w1 = _np(gin.nn.l1.weight).T * (1 + _np(gin.eps)[0]), _np(gin.nn2.l1.weight).T
    biases = np.concatenate([_np(gin.nn.l1.bias), _np(gin.nn2.l1.bias)])
    if frame.neighbours is not None:  # MLP1 sees the sum over each subject's neighbour list
        # MLP1's first layer is linear: project every subject's features first, then sum half as many columns
        summed = neighbour_sum(g, g.op("MatMul", f, g.const(w1, "gin_w1")), w1.shape[1], c.max_neighbours)  # (n, 4T)
        spread = np.concatenate([np.zeros((w1.shape[1], w0.shape[1])), np.eye(w1.shape[1])], 1)
        z = g.gemm(f, np.concatenate([w0, np.zeros_like(w1)], 1), c=g.gemm(summed, spread, biases), act="LeakyRelu",
                   alpha=leaky)
    else:
        total = g.op("ReduceSum", f, g.const([0]), keepdims=1)  # (1, 8T)
        if context is not None:  # (m, T_in, 2), m >= 0: a sum over no rows is 0
            total = g.op("Add", total, g.op("ReduceSum", features(context), g.const([0]), keepdims=1))
        shared = g.gemm(total, np.concatenate([np.zeros_like(w0), w1], 1), biases)
        z = g.gemm(f, np.concatenate([w0, -w1], 1), c=shared, act="LeakyRelu", alpha=leaky)
    d_hidden, d_out = w0.shape[1], gin.nn.l2.weight.shape[0]  # d_out = 2T
    block = np.zeros((2 * d_hidden, 2 * d_out))
    block[:d_hidden, :d_out] = _np(gin.nn.l2.weight).T
    block[d_hidden:, d_out:] = _np(gin.nn2.l2.weight).T
    return g.gemm(z, block, np.concatenate([_np(gin.nn.l2.bias), _np(gin.nn2.l2.bias)]), act="LeakyRelu",
                  alpha=leaky)


def first_conv(g: _Graph, model: Pishgu, frame: FrameView, z: str) -> str:
    """`Pishgu.first_conv` (with `encode`'s sum and activation, and the interaction term): (n * h1, 64).

    Output row r of the 2x2/s2 conv on the map [steps, GIN] (2, T, 2) sees flat entries 4r..4r+3 of both
    channels. One product builds every row's patch, 12 numbers: the steps twice (as s and -s, so that the
    shared leaky ReLU, there for the GIN sum, leaves them recoverable: leaky(s) - leaky(-s) = (1 + slope) s)
    and the GIN sum MLP0 + MLP1 (+ the interaction term).
    """
    c, t, leaky = model.config, model.config.t_in, model.config.negative_slope
    h1 = conv_rows(t)[0]
    d_out = 2 * t
    steps_map = frame.pre @ _track_maps(t, c.t_out)["diff"]
    patch_src = np.zeros((frame.pre.shape[0], 12 * h1))
    patch_gin = np.zeros((2 * d_out, 12 * h1))
    patch_extra = np.zeros((d_out, 12 * h1))
    for r in range(h1):
        for j in range(4):
            patch_src[:, 12 * r + j] = steps_map[:, 4 * r + j]
            patch_src[:, 12 * r + 4 + j] = -steps_map[:, 4 * r + j]
            patch_gin[4 * r + j, 12 * r + 8 + j] = patch_gin[d_out + 4 * r + j, 12 * r + 8 + j] = 1.0
            patch_extra[4 * r + j, 12 * r + 8 + j] = 1.0
    patch_c = g.op("MatMul", frame.src, g.const(patch_src, "patch_src"))
    if c.interaction:  # the neighbour term joins the GIN sum (columns 12 r + 8 + j) before its activation
        patch_c = g.op("Add", patch_c, interaction_term(g, model, frame, patch_extra))
    if c.noise_context:  # and so does the noise-level term
        patch_c = g.op("Add", patch_c, noise_term(g, model, frame, patch_extra))
    patches = g.gemm(z, patch_gin, c=patch_c, act="LeakyRelu", alpha=leaky)  # (n, 12 h1)
    pm = 1.0 + leaky
    w_a = _np(model.conv2Da.weight).reshape(64, 8).T  # (channel, kh, kw) x 64
    w_a = np.concatenate([w_a[:4] / pm, -w_a[:4] / pm, w_a[4:]])
    return g.gemm(g.reshape(patches, [-1, 12]), w_a, _np(model.conv2Da.bias), act="LeakyRelu", alpha=leaky)


def pair_conv(g: _Graph, x: str, conv: torch.nn.Conv2d, leaky: float) -> str:
    """`Pishgu.pair_conv`: a (2, 1) stride-2 conv on a channels-last map (n, 2 rows_out, c_in), one product."""
    c_in = conv.weight.shape[1]
    weight = _np(conv.weight)[:, :, :, 0].transpose(2, 1, 0).reshape(2 * c_in, -1)  # (kh, c_in) x c_out
    return g.gemm(g.reshape(x, [-1, 2 * c_in]), weight, _np(conv.bias), act="LeakyRelu", alpha=leaky)


def head(g: _Graph, model: Pishgu, frame: FrameView, gated: str, spatial: str) -> str:
    """`Pishgu.head`, the constant-velocity residual, the cumulative sum and `Pishgu.from_frame`: (n, 2 T_out).

    The 1x1 conv to 2 T_out steps, then the cumulative sum as an upper-triangular product (folded into
    the conv when there is no activation between them), the constant-velocity residual ((k + 1) * last
    step, linear in the input) and the last position (both folded into one product). The last spatial
    gate is one number per subject, s: conv_d(gated * s) = s * (gated @ W) + b, so without an output
    activation the scaling happens on the 2 T_out outputs instead of the 256 channels (with one, on the
    channels, so that the bias and the activation fuse into the product).
    """
    c, t, leaky = model.config, model.config.t_in, model.config.negative_slope
    n_out = 2 * c.t_out
    maps = _track_maps(t, c.t_out)
    src, pre, x_flat, to_end = frame.src, frame.pre, frame.flat, maps["to_end"]
    scale = c.residual_scale  # shrinkage towards constant velocity, folded into the 1x1 conv
    w_d, b_d = _np(model.conv2Dd.weight)[:, :, 0, 0].T * scale, _np(model.conv2Dd.bias) * scale
    cumsum = np.zeros((n_out, n_out))
    for i in range(n_out):
        cumsum[i, i % 2::2][i // 2:] = 1.0
    cv_base = c.cv_residual and not c.kinematic_choice  # a kinematic choice brings its own base (kinematic_base)
    ramp = np.zeros((2 * t, n_out))  # flat (network frame) @ ramp: constant velocity over velocity_steps
    if cv_base:
        for k in range(c.t_out):
            ramp[:, 2 * k: 2 * k + 2] = (k + 1) * velocity_map(t, c.velocity_steps)
    if c.output_activation:  # gate the 256 inputs, so that the bias and the activation fuse into the product
        steps = g.gemm(g.op("Mul", gated, spatial), w_d, b_d, act="LeakyRelu", name="conv_d", alpha=leaky)
    else:  # the cumulative sum folds into the conv
        offsets = g.op("Mul", g.op("MatMul", gated, g.const(w_d @ cumsum, "conv_d")), spatial)
        b_off = b_d @ cumsum
    base = kinematic_base(g, model, frame, g.op("Mul", gated, spatial)) if c.kinematic_choice else None
    if frame.axes is None:  # offsets are in world axes: future = offsets + last position (src is x_flat)
        if c.output_activation:
            future = g.gemm(steps, cumsum, c=g.op("MatMul", x_flat, g.const(pre @ ramp + to_end, "to_end")))
        else:
            future = g.op("Add", offsets, g.gemm(x_flat, pre @ ramp + to_end, b_off, name="to_end"))
        return future if base is None else g.op("Add", future, base)
    if c.output_activation:
        offsets = g.op("MatMul", steps, g.const(cumsum, "cumsum"))
        if cv_base:
            offsets = g.op("Add", offsets, g.op("MatMul", src, g.const(pre @ ramp, "cv")))
    elif cv_base:
        offsets = g.op("Add", offsets, g.gemm(src, pre @ ramp, b_off, name="cv"))
    else:
        offsets = g.op("Add", offsets, g.const(b_off, "conv_d_b"))
    if base is not None:
        offsets = g.op("Add", offsets, base)
    # Offsets (local) -> world: world = o ux + (o @ swap_out) uy + last position.
    swap_out = np.zeros((n_out, n_out))  # (ox, oy) -> (-oy, ox)
    for k in range(c.t_out):
        swap_out[2 * k + 1, 2 * k] = -1.0
        swap_out[2 * k, 2 * k + 1] = 1.0
    along, across = np.zeros((2, n_out)), np.zeros((2, n_out))
    along[0], across[1] = 1.0, 1.0  # axes_out @ these: ux (uy) on every column
    rotated = g.op("Add", g.op("Mul", offsets, g.op("MatMul", frame.axes_out, g.const(along, "ux_out"))),
                   g.op("Mul", g.op("MatMul", offsets, g.const(swap_out, "rot")),
                        g.op("MatMul", frame.axes_out, g.const(across, "uy_out"))))  # (n, n_out)
    return g.op("Add", rotated, g.op("MatMul", x_flat, g.const(to_end, "to_end")))


def kinematic_base(g: _Graph, model: Pishgu, frame: FrameView, features: str) -> str:
    """`Pishgu.kinematic_base` with a kinematic choice: (n, 2 T_out) offsets in the network frame.

    The linear candidates (CV-k, CA-k) are never built: each is a low-rank map of the coordinates, so the weights
    scale its few factors and one product takes them all to the future; the constant-turn-rate ones come from
    `turning_candidate` and add their weighted offsets."""
    c = model.config
    maps = _np(model.kinematics)  # (C linear, T_out, T_in)
    # the linear candidates come first, then the turning ones; the choice layer's rows follow that order
    order = [i for i, n in enumerate(c.choices) if is_linear(n)] + [i for i, n in enumerate(c.choices)
                                                                    if not is_linear(n)]
    n_choices, separate = len(c.choices), c.kinematic_axes == "separate"
    # the weights' columns: (candidate's place in `order`, axis: None for both), and the choice layer's rows
    columns, rows = [(p, None if not separate else 0) for p in range(n_choices)], list(order)
    per_axis = [slice(0, n_choices)]
    if separate:  # the across mix over kinematic_across, in the same order
        across = [p for p, i in enumerate(order) if c.choices[i] in c.across_choices]
        columns += [(p, 1) for p in across]
        rows += [n_choices + c.across_choices.index(c.choices[order[p]]) for p in across]
        per_axis.append(slice(n_choices, len(rows)))
    w, b = _np(model.choice.weight)[rows], _np(model.choice.bias)[rows]
    weights = [g.op("Softmax", g.gemm(features, w[part].T, b[part], name="choice"), axis=-1) for part in per_axis]
    weights = weights[0] if len(weights) == 1 else g.op("Concat", *weights, axis=1)  # (n, columns)
    n_lin = len(maps)
    mix = None
    if n_lin:  # sum_c w_c (src @ M_c), each map of rank r_c <= 3 (CV, CA) as M_c = E_c A_c: the weights scale the
        # src @ E_c (2 r_c columns each), one product maps them all to the future: small same-shape products only
        lows, highs = [], []
        for m in maps:  # m (T_out, T_in) = (U S) V^T to float64 precision
            u, sv, vt = np.linalg.svd(m)
            r = int((sv > sv[0] * 1e-12).sum())
            lows.append(frame.pre @ np.kron(vt[:r].T, np.eye(2)))  # (src width, 2 r)
            highs.append(np.kron((u[:, :r] * sv[:r]).T, np.eye(2)))  # (2 r, 2 T_out)
        # src @ E_c's columns are (factor, coordinate) pairs: a weight scales all of them, or per axis its own
        starts = np.cumsum([0] + [low.shape[1] for low in lows])
        w_tile = np.zeros((len(columns), starts[-1]))
        for col, (p, axis) in enumerate(columns):
            if p < n_lin:
                w_tile[col, starts[p] + (axis or 0): starts[p + 1]: 1 if axis is None else 2] = 1.0
        scaled = g.op("Mul", g.op("MatMul", frame.src, g.const(np.concatenate(lows, 1), "kinematics_in")),
                      g.op("MatMul", weights, g.const(w_tile, "choice_tile")))
        mix = g.op("MatMul", scaled, g.const(np.concatenate(highs), "kinematics_out"))
    for m, k in enumerate(c.turn_steps, start=n_lin):  # (n, 1) weight (per axis: (n, 2 T_out)) x candidate
        if separate:  # its along weight on the x columns, its across weight (if any) on the y columns
            pick = np.zeros((len(columns), 2 * c.t_out))
            for col, (p, axis) in enumerate(columns):
                if p == m:
                    pick[col, axis::2] = 1.0
            weight = g.op("MatMul", weights, g.const(pick, "turn_weight"))
        else:
            weight = g.rows(weights, m, m + 1)
        part = g.op("Mul", weight, turning_candidate(g, frame, k, c.t_in, c.t_out))
        mix = part if mix is None else g.op("Add", mix, part)
    return mix


def turning_candidate(g: _Graph, frame: FrameView, k: int, t: int, t_out: int) -> str:
    """`pishgu_edge.metrics.constant_turn_rate` over k steps on the network frame's flat track, as offsets from the
    last position: (n, 2 T_out)."""
    # the mean velocity over the last k steps, and over the k before them
    velocities = np.concatenate([velocity_map(t, k), earlier_velocity_map(t, k)], 1)  # (2 T_in, 4)
    rb = g.op("MatMul", frame.src, g.const(frame.pre @ velocities, "turn_velocities"))  # (n, 4)
    recent = g.op("Slice", rb, g.const([0]), g.const([2]), g.const([1]))
    before = g.op("Slice", rb, g.const([2]), g.const([4]), g.const([1]))
    left = g.op("MatMul", recent, g.const(np.array([[0.0, 1.0], [-1.0, 0.0]]), "to_left"))  # (-ry, rx)
    cross = g.op("Neg", g.op("ReduceSum", g.op("Mul", before, left), g.const([1]), keepdims=1))  # (n, 1)
    dot = g.op("ReduceSum", g.op("Mul", before, recent), g.const([1]), keepdims=1)
    norms = g.op("Sqrt", g.op("Mul", g.op("ReduceSumSquare", before, g.const([1]), keepdims=1),
                              g.op("ReduceSumSquare", recent, g.const([1]), keepdims=1)))
    half = g.op("Atan", g.op("Div", cross, g.op("Add", g.op("Add", norms, dot), g.const(np.array(TURN_TINY)))))
    angle = g.op("MatMul", half, g.const(2.0 / k * turn_steps(t_out, k)[None], "turn_steps"))  # (n, T_out)
    cumsum = np.triu(np.ones((t_out, t_out)))
    twice = np.kron(np.eye(t_out), np.ones((1, 2)))  # (T_out, 2 T_out): each step's value on its x and y
    spread = np.tile(np.eye(2), (1, t_out))  # (2, 2 T_out): a vector's x on every x column, y on every y
    along = g.op("MatMul", g.op("Cos", angle), g.const(cumsum @ twice, "turn_along"))
    across = g.op("MatMul", g.op("Sin", angle), g.const(cumsum @ twice, "turn_across"))
    return g.op("Add", g.op("Mul", along, g.op("MatMul", recent, g.const(spread, "spread_recent"))),
                g.op("Mul", across, g.op("MatMul", left, g.const(spread, "spread_left"))))


def blend(g: _Graph, model: Pishgu, frame: FrameView, future: str) -> str:
    """`Pishgu.blend` on the flat future (n, 2 T_out): the baseline is one linear map of the flat track, so the mix
    is one product added to the scaled future."""
    c = model.config
    if not c.blend_baseline:
        return future
    maps = _track_maps(c.t_in, c.t_out)
    relative = np.kron(_np(model.blend_map).T, np.eye(2))  # (2 T_in, 2 T_out) on the track minus its last position
    baseline = (maps["eye"] - maps["last"]) @ relative + maps["to_end"]
    return g.gemm(frame.flat, c.blend_weight * baseline,
                  c=g.op("Mul", future, g.const(np.array(1.0 - c.blend_weight), "keep")), name="blend")


def _model(g: _Graph, config: PishguConfig, outputs: dict) -> onnx.ModelProto:
    """A model of the nodes in `g` with input `positions` and the named float outputs {name: tensor}."""
    shapes = {OUTPUT_NAME: ["n", config.t_out, 2]}
    for name, tensor in outputs.items():
        if tensor != name:
            g.nodes.append(helper.make_node("Identity", [tensor], [name], name=f"out_{name}"))
    inputs = [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["n", config.t_in, 2])]
    if config.takes_context:
        inputs.append(helper.make_tensor_value_info(CONTEXT_NAME, TensorProto.FLOAT, ["m", config.t_in, 2]))
    if config.neighbour_radius:
        inputs.append(helper.make_tensor_value_info(NEIGHBOURS_NAME, TensorProto.INT64, ["n", config.max_neighbours]))
        if config.interaction:
            inputs.append(helper.make_tensor_value_info(OFFSETS_NAME, TensorProto.FLOAT,
                                                        ["n", config.max_neighbours, 2]))
    graph = helper.make_graph(
        g.nodes, f"pishgu_{config.frame}_{config.t_in}_{config.t_out}", inputs,
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, shapes.get(name)) for name in outputs],
        g.inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="pishgu-edge")
    proto.ir_version = 8  # readable by onnxruntime >= 1.14
    return proto


def blocks(model: Pishgu) -> tuple[_Graph, dict]:
    """Every block of `Pishgu.forward` in order; returns the graph and each block's output tensor."""
    model = model.eval()
    c = model.config
    _, h2, h3 = conv_rows(c.t_in)
    leaky = c.negative_slope
    g = _Graph()
    out = {"frame": to_frame(g, model)}
    out["context"] = to_frame(g, model, CONTEXT_NAME) if c.takes_context else None
    out["encode"] = encode(g, model, out["frame"], out["context"])
    out["first_conv"] = first_conv(g, model, out["frame"], out["encode"])
    out["cbam1"] = cbam(g, out["first_conv"], model.cbam1, conv_rows(c.t_in)[0], 64, 2 * h2)
    out["conv2"] = pair_conv(g, out["cbam1"], model.conv2Db, leaky)
    out["cbam2"] = cbam(g, out["conv2"], model.cbam2, h2, 128, 2 * h3)
    out["conv3"] = pair_conv(g, out["cbam2"], model.conv2Dc, leaky)
    out["cbam3"] = cbam(g, out["conv3"], model.cbam3, h3, 256, 1)  # (gated, gate)
    out["future"] = blend(g, model, out["frame"], head(g, model, out["frame"], *out["cbam3"]))
    return g, out


def build_graph(model: Pishgu) -> onnx.ModelProto:
    """The channels-last ONNX graph of `model` (eval mode), without metadata."""
    g, out = blocks(model)
    g.nodes.append(helper.make_node("Reshape", [out["future"], g.const([-1, model.config.t_out, 2])],
                                    [OUTPUT_NAME], name="future"))
    return _model(g, model.config, {OUTPUT_NAME: OUTPUT_NAME})


def graph_card(config: PishguConfig, spec: ModelSpec) -> ModelSpec:
    """`spec` with the facts the graph fixes (locality radius and list length, translation invariance)."""
    return dataclasses.replace(spec, neighbour_radius=config.neighbour_radius,
                               max_neighbours=config.max_neighbours if config.neighbour_radius else 0,
                               translation_invariant=config.frame != "absolute")


def attach_card(proto: onnx.ModelProto, spec: ModelSpec) -> onnx.ModelProto:
    del proto.metadata_props[:]
    for key, value in spec.to_metadata().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = spec.summary()
    return proto


def graph_inputs(config: PishguConfig, positions: np.ndarray, context: Optional[np.ndarray] = None) -> dict:
    """The graph's inputs for one frame of raw positions (what torch sees too): `pishgu_edge.predictor.graph_feed`,
    with no context subjects by default where the graph takes them."""
    if config.takes_context and context is None:
        context = np.zeros((0,) + positions.shape[1:], np.float32)
    return graph_feed(positions, config.neighbour_radius, config.max_neighbours, bool(config.interaction),
                      context if config.takes_context else None)


def compare(model: Pishgu, proto: onnx.ModelProto, sizes=(1, 2, 3, 17, 158, 248, 1024), seed: int = 0,
            scale: float = 10.0) -> dict:
    """Max abs / relative difference between onnxruntime and torch over frames of `sizes` subjects (for graphs
    that take context subjects: the frame predicted in two blocks, each with the other as its context).

    Also `rounding`: the worst ratio of onnxruntime's error to torch float32's own error, both
    against torch in float64. Near 1 means the graph is as exact as the framework itself, which is
    the fair test where a model's output is sensitive to float32 summation order.
    """
    import copy

    import onnxruntime as ort

    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    exact = copy.deepcopy(model).double().eval()
    rng = np.random.default_rng(seed)
    t = model.config.t_in
    worst = {"abs": 0.0, "rel": 0.0, "rounding": 0.0}
    for n in sizes:
        start = rng.normal(0, scale, (n, 1, 2))
        walk = np.cumsum(rng.normal(0, 0.1 * scale, (n, t, 2)), axis=1)
        positions = (start + walk).astype(np.float32)
        feed = graph_inputs(model.config, positions)
        lists = torch.from_numpy(feed[NEIGHBOURS_NAME]) if NEIGHBOURS_NAME in feed else None
        with torch.no_grad():
            expected = model(torch.from_numpy(positions), neighbours=lists).numpy()
            reference = exact(torch.from_numpy(positions).double(), neighbours=lists).numpy()
        got = session.run([OUTPUT_NAME], feed)[0]
        if got.shape != expected.shape:
            raise AssertionError(f"n={n}: onnx gives {got.shape}, torch {expected.shape}")
        if model.config.takes_context and n > 1:  # the frame in two blocks, each with the other as context
            h = n // 2
            got = np.concatenate([session.run([OUTPUT_NAME], graph_inputs(model.config, a, b))[0]
                                  for a, b in ((positions[:h], positions[h:]), (positions[h:], positions[:h]))])
        err = float(np.abs(got - expected).max())
        magnitude = max(1.0, float(np.abs(expected).max()))
        worst[n] = err
        worst["abs"] = max(worst["abs"], err)
        worst["rel"] = max(worst["rel"], err / magnitude)
        floor = max(float(np.abs(expected - reference).max()), 1e-6 * magnitude)
        worst["rounding"] = max(worst["rounding"], float(np.abs(got - reference).max()) / floor)
    return worst


def export(model: Pishgu, spec: ModelSpec, path: str | Path, check_sizes=(1, 2, 3, 17, 158, 248, 1024),
           tolerance: float = 1e-4) -> dict:
    """Build, attach the card, run the full checker, compare with torch, write `path`.

    The card's graph facts (locality radius and list length, translation invariance) are set from the
    model's config, so a card cannot disagree with its graph.
    """
    proto = attach_card(build_graph(model), graph_card(model.config, spec))
    onnx.checker.check_model(proto, full_check=True)
    diff = compare(model, proto, check_sizes)
    if diff["rel"] > tolerance and diff["rounding"] > 4.0:  # beyond float32 rounding of torch itself
        raise AssertionError(f"onnx and torch differ by {diff['rel']:.2e} (relative) > {tolerance}, "
                             f"{diff['rounding']:.1f}x torch float32's own rounding error: {json.dumps(diff)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))
    return diff
