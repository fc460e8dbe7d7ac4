"""Export a Pishgu module to the ONNX contract: positions (n, T_in, 2) -> future (n, T_out, 2), absolute.

The graph is written by hand, channels-last, instead of traced: every feature map after the first
convolution is one column wide, so each stride-2 convolution is one matrix product over pairs of
rows, the 7x7 spatial attention is a banded H x H matrix (BatchNorm folded in), and the frame
transform, displacements and cumulative sum are small fixed products. Same function as the torch
module (checked by `compare`), a few times faster in onnxruntime than a traced NCHW export.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from pishgu_edge.card import INPUT_NAME, OUTPUT_NAME, ModelSpec

from .model import CBAM, Pishgu, conv_rows

OPSET = 18


class _Graph:
    """Collects nodes and constant initializers with unique names."""

    def __init__(self):
        self.nodes, self.inits, self.count = [], [], 0

    def const(self, array, name="c"):
        self.count += 1
        name = f"{name}_{self.count}"
        array = np.asarray(array)
        if array.dtype.kind in "iu":
            array = array.astype(np.int64)
        else:
            # Flush subnormals: the authors' checkpoints hold weights like 1e-43 (decayed to nothing),
            # and a CPU multiplying by subnormals runs ~50x slower for no change in the result.
            array = array.astype(np.float32)
            array[np.abs(array) < np.finfo(np.float32).tiny] = 0.0
        self.inits.append(numpy_helper.from_array(array, name))
        return name

    def op(self, op_type, *inputs, name=None, **attrs):
        self.count += 1
        out = f"{name or op_type.lower()}_{self.count}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    def matmul(self, x, weight, bias=None, name="mm"):
        y = self.op("MatMul", x, self.const(weight, name + "_w"), name=name)
        return y if bias is None else self.op("Add", y, self.const(bias, name + "_b"))

    def rows(self, x, start, stop):
        """x[:, start:stop] along axis 1."""
        return self.op("Slice", x, self.const([start]), self.const([stop]), self.const([1]))

    def reshape(self, x, shape):
        return self.op("Reshape", x, self.const(shape))


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _cbam(g: _Graph, x: str, cbam: CBAM, rows: int, channels: int) -> str:
    """CBAM on a channels-last map x (n * rows, channels); returns the same layout.

    Products stay 2-D: onnxruntime runs a 3-D MatMul with a small batch dimension as many tiny ones.
    """
    mlp = cbam.ChannelGate.mlp
    w1, b1, w2, b2 = _np(mlp[1].weight), _np(mlp[1].bias), _np(mlp[3].weight), _np(mlp[3].bias)
    # Channel gate: the shared MLP's second layer is linear, so MLP(avg) + MLP(max) =
    # W2 (relu(W1 avg + b1) + relu(W1 max + b1)) + 2 b2.
    if rows == 1:  # avg = max = x
        hidden = g.op("Relu", g.matmul(x, w1.T, b1, "cg_w1"))
        gate = g.op("Sigmoid", g.matmul(hidden, 2 * w2.T, 2 * b2, "cg_w2"))
        x = g.op("Mul", x, gate)
    else:
        x3 = g.reshape(x, [-1, rows, channels])
        axis1 = g.const([1])
        # The mean is a sum with 1/rows folded into its copy of W1.
        pooled = g.op("Concat", g.op("ReduceSum", x3, axis1, keepdims=0), g.op("ReduceMax", x3, axis1, keepdims=0),
                      axis=1)  # (n, 2C): [sum, max]
        both = np.zeros((2 * channels, 2 * w1.shape[0]))
        both[:channels, : w1.shape[0]] = w1.T / rows
        both[channels:, w1.shape[0]:] = w1.T
        hidden = g.op("Relu", g.matmul(pooled, both, np.concatenate([b1, b1]), "cg_w1"))
        gate = g.op("Sigmoid", g.matmul(hidden, np.concatenate([w2.T, w2.T]), 2 * b2, "cg_w2"))  # (n, C)
        x = g.reshape(g.op("Mul", x3, g.op("Unsqueeze", gate, axis1)), [-1, channels])
    # Spatial gate: a 7x7 conv over [max, mean] of one-column maps only sees its middle column,
    # so it is a banded (rows x rows) product per subject, with BatchNorm folded in.
    conv, bn = cbam.SpatialGate.spatial.conv, cbam.SpatialGate.spatial.bn
    kernel = _np(conv.weight)[0, :, :, 3]  # (2, 7): [max, mean] x kernel rows
    scale = _np(bn.weight)[0] / np.sqrt(_np(bn.running_var)[0] + bn.eps)
    shift = _np(bn.bias)[0] - _np(bn.running_mean)[0] * scale
    half = kernel.shape[1] // 2
    band = np.zeros((rows, 2, rows))  # (input row, [max, sum], output row)
    for out_row in range(rows):
        for in_row in range(max(0, out_row - half), min(rows, out_row + half + 1)):
            band[in_row, 0, out_row] = kernel[0, in_row - out_row + half] * scale
            band[in_row, 1, out_row] = kernel[1, in_row - out_row + half] * scale / channels
    last_axis = g.const([1])
    pooled = g.op("Concat", g.op("ReduceMax", x, last_axis, keepdims=1), g.op("ReduceSum", x, last_axis, keepdims=1),
                  axis=1)  # (n * rows, 2)
    spatial = g.op("Sigmoid", g.matmul(g.reshape(pooled, [-1, 2 * rows]), band.reshape(2 * rows, rows),
                                       np.full(rows, shift), "sg"))  # (n, rows)
    return g.op("Mul", x, g.reshape(spatial, [-1, 1]))


def _conv_pairs(g: _Graph, x: str, conv: torch.nn.Conv2d, rows_in: int, rows_out: int, leaky: float) -> str:
    """A (2, 1) stride-2 conv on a channels-last map (n * rows_in, c_in): one product over pairs of rows."""
    c_in = conv.weight.shape[1]
    if 2 * rows_out != rows_in:  # an odd last row is never read
        x = g.reshape(g.rows(g.reshape(x, [-1, rows_in, c_in]), 0, 2 * rows_out), [-1, c_in])
    pairs = g.reshape(x, [-1, 2 * c_in])  # row r holds input rows 2r, 2r+1
    weight = _np(conv.weight)[:, :, :, 0].transpose(2, 1, 0).reshape(2 * c_in, -1)  # (kh, c_in) x c_out
    return g.op("LeakyRelu", g.matmul(pairs, weight, _np(conv.bias), "conv"), alpha=leaky)


def build_graph(model: Pishgu) -> onnx.ModelProto:
    """The channels-last ONNX graph of `model` (eval mode), without metadata."""
    model = model.eval()
    c = model.config
    t, leaky = c.t_in, c.negative_slope
    h1, h2, h3 = conv_rows(t)
    g = _Graph()
    pos = INPUT_NAME

    # Coordinates the network sees.
    last = g.rows(pos, t - 1, t)  # (n, 1, 2)
    axes = None
    if c.frame == "absolute":
        x = pos
    else:
        x = g.op("Sub", pos, last)
        if c.frame == "heading":
            v = g.op("Sub", last, g.rows(pos, t - 2, t - 1))  # (n, 1, 2) last step
            speed = g.op("Sqrt", g.op("ReduceSumSquare", v, g.const([2]), keepdims=1))
            tiny = g.const(np.array(1e-6))
            u = g.op("Where", g.op("Greater", speed, tiny), g.op("Div", v, g.op("Max", speed, tiny)),
                     g.const(np.array([[[1.0, 0.0]]])))
            left = g.matmul(u, np.array([[0.0, 1.0], [-1.0, 0.0]]), name="left")  # (-uy, ux)
            axes = g.op("Concat", u, left, axis=1)  # (n, 2, 2): rows u, left
            x = g.op("MatMul", x, g.op("Transpose", axes, perm=[0, 2, 1]))
    x_flat = g.reshape(x, [-1, 2 * t])

    # Step displacements (zero first step) as a fixed (2T, 2T) difference matrix.
    diff = np.zeros((2 * t, 2 * t))
    for step in range(1, t):
        for k in range(2):
            diff[2 * step + k, 2 * step + k] = 1.0
            diff[2 * (step - 1) + k, 2 * step + k] = -1.0

    # fc on [x, steps(x)] folds into one product on x.
    w_fc = _np(model.fc.weight)
    w_eff = w_fc[:, : 2 * t].T + diff @ w_fc[:, 2 * t:].T
    f = g.op("LeakyRelu", g.matmul(x_flat, w_eff, _np(model.fc.bias), "fc"), alpha=leaky)

    # GIN: first layers of MLP0 and MLP1 in one product; the neighbour sum of MLP1's half is
    # (sum over the frame - self), linear so taken after the product: G*sign + S*mask.
    gin = model.conv1
    w0, w1 = _np(gin.nn.l1.weight) * (1 + _np(gin.eps)[0]), _np(gin.nn2.l1.weight)
    d_hidden = w0.shape[0]
    both = g.op("MatMul", f, g.const(np.concatenate([w0.T, w1.T], 1), "gin_w1"))
    total = g.op("ReduceSum", both, g.const([0]), keepdims=1)
    sign = np.concatenate([np.ones(d_hidden), -np.ones(d_hidden)])
    mask = np.concatenate([np.zeros(d_hidden), np.ones(d_hidden)])
    bias = np.concatenate([_np(gin.nn.l1.bias), _np(gin.nn2.l1.bias)])
    shared = g.op("Add", g.op("Mul", total, g.const(mask, "gin_mask")), g.const(bias, "gin_b1"))
    z = g.op("LeakyRelu", g.op("Add", g.op("Mul", both, g.const(sign, "gin_sign")), shared), alpha=leaky)
    d_out = gin.nn.l2.weight.shape[0]
    block = np.zeros((2 * d_hidden, 2 * d_out))
    block[:d_hidden, :d_out] = _np(gin.nn.l2.weight).T
    block[d_hidden:, d_out:] = _np(gin.nn2.l2.weight).T
    z = g.op("LeakyRelu", g.matmul(z, block, np.concatenate([_np(gin.nn.l2.bias), _np(gin.nn2.l2.bias)]), "gin_l2"),
             alpha=leaky)
    gin_out = g.op("LeakyRelu", g.op("ReduceSum", g.reshape(z, [-1, 2, d_out]), g.const([1]), keepdims=0),
                   alpha=leaky)  # (n, 2T)

    # First conv (2x2, stride 2) on the map [steps, GIN] (2, T, 2): row r of the output sees rows
    # 2r, 2r+1 of both channels, 8 numbers ordered (channel, row, column) like the kernel.
    steps_rows = g.matmul(x_flat, diff[:, : 4 * h1], name="steps")  # (n, 4 h1): steps of rows < 2 h1
    gin_rows = gin_out if 2 * h1 == t else g.op("Slice", gin_out, g.const([0]), g.const([4 * h1]), g.const([1]))
    patches = g.op("Concat", g.reshape(steps_rows, [-1, 4]), g.reshape(gin_rows, [-1, 4]), axis=1)  # (n h1, 8)
    w_a = _np(model.conv2Da.weight).reshape(64, 8).T
    m = g.op("LeakyRelu", g.matmul(patches, w_a, _np(model.conv2Da.bias), "conv_a"), alpha=leaky)
    m = _cbam(g, m, model.cbam1, h1, 64)
    m = _cbam(g, _conv_pairs(g, m, model.conv2Db, h1, h2, leaky), model.cbam2, h2, 128)
    m = _cbam(g, _conv_pairs(g, m, model.conv2Dc, h2, h3, leaky), model.cbam3, h3, 256)

    # 1x1 conv to 2*T_out steps, then the cumulative sum as an upper-triangular product (folded into
    # the conv when there is no activation between them).
    w_d, b_d = _np(model.conv2Dd.weight)[:, :, 0, 0].T, _np(model.conv2Dd.bias)
    n_out = 2 * c.t_out
    cumsum = np.zeros((n_out, n_out))
    for i in range(n_out):
        cumsum[i, i % 2::2][i // 2:] = 1.0
    m = g.reshape(m, [-1, 256])
    if c.output_activation:
        steps = g.op("LeakyRelu", g.matmul(m, w_d, b_d, "conv_d"), alpha=leaky)
        offsets = g.op("MatMul", steps, g.const(cumsum, "cumsum"))
    else:
        offsets = g.matmul(m, w_d @ cumsum, b_d @ cumsum, "conv_d")
    if c.cv_residual:  # + (k + 1) * last step
        ramp = np.zeros((2 * t, n_out))
        for k in range(c.t_out):
            ramp[2 * (t - 1): 2 * t, 2 * k: 2 * k + 2] += (k + 1) * np.eye(2)
            ramp[2 * (t - 2): 2 * (t - 1), 2 * k: 2 * k + 2] -= (k + 1) * np.eye(2)
        offsets = g.op("Add", offsets, g.op("MatMul", x_flat, g.const(ramp, "cv")))
    offsets = g.reshape(offsets, [-1, c.t_out, 2])
    if axes is not None:
        offsets = g.op("MatMul", offsets, axes)  # back to world axes
    g.nodes.append(helper.make_node("Add", [offsets, last], [OUTPUT_NAME], name="future"))

    graph = helper.make_graph(
        g.nodes, f"pishgu_{c.frame}_{c.t_in}_{c.t_out}",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["n", c.t_in, 2])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["n", c.t_out, 2])],
        g.inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="pishgu-edge")
    proto.ir_version = 8  # readable by onnxruntime >= 1.14
    return proto


def attach_card(proto: onnx.ModelProto, spec: ModelSpec) -> onnx.ModelProto:
    del proto.metadata_props[:]
    for key, value in spec.to_metadata().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = spec.summary()
    return proto


def compare(model: Pishgu, proto: onnx.ModelProto, sizes=(1, 2, 3, 17, 158, 248, 1024), seed: int = 0,
            scale: float = 10.0) -> dict:
    """Max abs / relative difference between onnxruntime and torch over frames of `sizes` subjects."""
    import onnxruntime as ort

    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    t = model.config.t_in
    worst = {"abs": 0.0, "rel": 0.0}
    for n in sizes:
        start = rng.normal(0, scale, (n, 1, 2))
        walk = np.cumsum(rng.normal(0, 0.1 * scale, (n, t, 2)), axis=1)
        positions = (start + walk).astype(np.float32)
        with torch.no_grad():
            expected = model(torch.from_numpy(positions)).numpy()
        got = session.run([OUTPUT_NAME], {INPUT_NAME: positions})[0]
        if got.shape != expected.shape:
            raise AssertionError(f"n={n}: onnx gives {got.shape}, torch {expected.shape}")
        err = float(np.abs(got - expected).max())
        worst[n] = err
        worst["abs"] = max(worst["abs"], err)
        worst["rel"] = max(worst["rel"], err / max(1.0, float(np.abs(expected).max())))
    return worst


def export(model: Pishgu, spec: ModelSpec, path: str | Path, check_sizes=(1, 2, 3, 17, 158, 248, 1024),
           tolerance: float = 1e-4) -> dict:
    """Build, attach the card, run the full checker, compare with torch, write `path`."""
    proto = attach_card(build_graph(model), spec)
    onnx.checker.check_model(proto, full_check=True)
    diff = compare(model, proto, check_sizes)
    if diff["rel"] > tolerance:
        raise AssertionError(f"onnx and torch differ by {diff['rel']:.2e} (relative) > {tolerance}: {json.dumps(diff)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))
    return diff
