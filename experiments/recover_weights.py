"""Recover the torch weights of a bundled own model from its ONNX file, so that today's builder can rebuild it.

    python experiments/recover_weights.py NAME_OR_PATH [...] [--out runs/recovered] [--builder-commit 633e83f]

(How `export/weights/*.pt` were made, from the files as shipped at commit 633e83f; the files shipped since are the
builder's of a later commit.)

The own models' training checkpoints (`runs/<run>/best.pt`) were not kept, only the exported files. Every weight of
the network reaches the graph through a linear fold (export/onnx_export.py), so each is read back from the initializer
it became. Which initializer is which comes from the builder that wrote the file (taken from git at
`--builder-commit`): a graph built by it from a random model with the same config has the same nodes in the same
order, and each of its constants is tagged with the builder line that made it. Folds that lose information lose only
what the function never uses, and the free choices are made neutral: fc's step half is zero (steps are a fixed map of
the positions), GIN eps 0, BatchNorm of the spatial gates the identity (its scale is in the band), kernel taps a
one-column map never meets zero.

Writes OUT/NAME/best.pt (`{"config", "model"}`, as training does) and OUT/NAME/NAME.onnx (the bundled file), after
checking that the old builder rebuilds the file's outputs from the recovered weights. Then
`python -m export bundle OUT/NAME/NAME.onnx NAME` rebuilds the graph with today's builder and checks the outputs again.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import shlex
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.model import Pishgu, PishguConfig, conv_rows  # noqa: E402
from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.domains import model_domain  # noqa: E402
from pishgu_edge.timing import synthetic_frames  # noqa: E402


def old_builder(commit: str) -> types.ModuleType:
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:export/onnx_export.py"], check=True,
                            capture_output=True, text=True).stdout
    source = source.replace("from .model import", "from export.model import")
    module = types.ModuleType(f"builder_{commit}")
    sys.modules[module.__name__] = module
    exec(compile(source, f"builder_{commit}.py", "exec"), module.__dict__)
    return module


def config_of(spec) -> PishguConfig:
    options = json.loads(spec.notes.split("options: ", 1)[1])["model"]
    words = shlex.split(spec.train_command)
    shrink = float(words[words.index("--shrink") + 1]) if "--shrink" in words else 1.0
    fields = {k: v for k, v in options.items() if k in PishguConfig.__dataclass_fields__}
    return PishguConfig(**{**fields, "t_in": spec.t_in, "t_out": spec.t_out, "residual_scale": shrink})


def tagged_template(builder, config: PishguConfig):
    """The old builder's graph of a random model with `config`; each constant tagged (function, line, name)."""
    tags, make = {}, builder._Graph.const

    def const(graph, array, name="c"):
        out = make(graph, array, name)
        caller = next(f for f in inspect.stack()[1:] if f.filename.startswith("builder_")
                      and f.function not in ("const", "gemm", "matmul", "rows", "reshape"))
        tags.setdefault(out, (caller.function, caller.lineno, name))
        return out

    builder._Graph.const = const
    try:
        torch.manual_seed(0)
        graph = builder.build_graph(Pishgu(config).eval()).graph
    finally:
        builder._Graph.const = make
    return graph, tags


def read_back(path: Path, builder, config: PishguConfig) -> dict:
    """{(function, line, name, occurrence): the file's array} for every tagged constant of the template."""
    template, tags = tagged_template(builder, config)
    proto = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i).astype(np.float64) for i in proto.graph.initializer}
    nodes = list(proto.graph.node)
    if [n.op_type for n in nodes] != [n.op_type for n in template.node]:
        raise RuntimeError(f"{path}: its nodes differ from the builder's for {config}")
    out, count = {}, {}
    for mine, theirs in zip(template.node, nodes):
        for a, b in zip(mine.input, theirs.input):
            if a in tags and b in inits:
                key = tags[a]
                k = count.get((key, a), None)
                if k is None:
                    k = count[(key, a)] = sum(1 for (kk, _) in count if kk == key)
                out[key + (k,)] = inits[b]
    return out


def recover(path: Path, builder) -> tuple[PishguConfig, dict]:
    spec = Predictor(path).spec
    config = config_of(spec)
    got = read_back(path, builder, config)
    lines = {}  # (function, name) -> sorted distinct lines, to address them by order of appearance
    for function, line, name, _ in got:
        lines.setdefault((function, name), set()).add(line)
    lines = {k: sorted(v) for k, v in lines.items()}

    def take(function, name, line_rank=0, occurrence=0):
        return got[(function, lines[(function, name)][line_rank], name, occurrence)]

    c, t = config, config.t_in
    model = Pishgu(config).eval()
    state = {k: v.clone() for k, v in model.state_dict().items()}

    def put(key, value):
        value = torch.as_tensor(np.asarray(value), dtype=state[key].dtype)
        if value.shape != state[key].shape:
            raise RuntimeError(f"{key}: recovered {tuple(value.shape)}, expected {tuple(state[key].shape)}")
        state[key] = value

    # encode: fc (pre = [I; I] for the heading frame: both halves hold w_eff), the GIN's two MLPs
    w_f = take("encode", "gemm_w", 0)
    w_eff = w_f[: 2 * t]
    if not np.allclose(w_f[2 * t:], w_eff):
        raise RuntimeError("fc: the two halves of the heading frame's weight differ")
    put("fc.weight", np.concatenate([w_eff.T, np.zeros_like(w_eff.T)], 1))
    put("fc.bias", take("encode", "gemm_b", 0))
    d_hidden = w_eff.shape[1] // 2
    others, z = take("encode", "gemm_w", 1), take("encode", "gemm_w", 2)
    put("conv1.nn2.l1.weight", others[:, d_hidden:].T)
    put("conv1.nn.l1.weight", z[:, :d_hidden].T)
    put("conv1.eps", np.zeros(1))
    biases = take("encode", "gemm_b", 1)
    put("conv1.nn.l1.bias", biases[:d_hidden])
    put("conv1.nn2.l1.bias", biases[d_hidden:])
    block, block_b = take("encode", "gemm_w", 3), take("encode", "gemm_b", 2)
    d_out = block.shape[1] // 2
    put("conv1.nn.l2.weight", block[:d_hidden, :d_out].T)
    put("conv1.nn2.l2.weight", block[d_hidden:, d_out:].T)
    put("conv1.nn.l2.bias", block_b[:d_out])
    put("conv1.nn2.l2.bias", block_b[d_out:])
    h1, h2, h3 = conv_rows(t)
    # interaction term: phi, mid as they are; out through the patch placement (rows beyond the last patch unused)
    if c.interaction:
        put("inter_phi.weight", take("_interaction_lists", "phi_w").T)
        put("inter_phi.bias", take("_interaction_lists", "phi_b"))
        put("inter_mid.weight", take("_interaction_lists", "gemm_w").T)
        put("inter_mid.bias", take("_interaction_lists", "gemm_b"))
        w_out, b_out = take("_interaction_lists", "inter_out_w"), take("_interaction_lists", "inter_out_b")
        cols = [12 * r + 8 + j for r in range(h1) for j in range(4)]
        w_full, b_full = np.zeros((w_out.shape[0], 2 * t)), np.zeros(2 * t)
        w_full[:, : 4 * h1], b_full[: 4 * h1] = w_out[:, cols], b_out[cols]
        put("inter_out.weight", w_full.T)
        put("inter_out.bias", b_full)
    # first conv: the steps' rows were carried as s and -s, divided by (1 + slope)
    w_a = take("first_conv", "gemm_w", 1)
    pm = 1.0 + c.negative_slope
    w = np.concatenate([w_a[:4] * pm, w_a[8:]])
    put("conv2Da.weight", w.T.reshape(64, 2, 2, 2))
    put("conv2Da.bias", take("first_conv", "gemm_b"))
    # CBAMs and the pair convolutions, in graph order
    for index, (name, rows, channels) in enumerate([("cbam1", h1, 64), ("cbam2", h2, 128), ("cbam3", h3, 256)]):
        gate = f"{name}.ChannelGate.mlp"
        spatial = f"{name}.SpatialGate.spatial"
        w_line, b_line = lines[("cbam", "gemm_w")], lines[("cbam", "gemm_b")]
        # builder lines, in order: rows == 1 hidden, gate; rows > 1 avg hidden, max hidden, gate; mean part (rows > 1,
        # rows == 1); the spatial product (both)
        kernel = np.zeros((2, 7))
        if rows > 1:
            w1t = got[("cbam", w_line[2], "gemm_w", index)]
            put(f"{gate}.1.weight", (w1t[:channels] * rows).T)
            put(f"{gate}.1.bias", got[("cbam", b_line[2], "gemm_b", index)])
            put(f"{gate}.3.weight", got[("cbam", w_line[4], "gemm_w", index)].T)
            put(f"{gate}.3.bias", got[("cbam", b_line[3], "gemm_b", index)] / 2)
            mean_w = got[("cbam", w_line[5], "gemm_w", index)] * channels
            shift = got[("cbam", b_line[4], "gemm_b", index)][0]
            peak_w = got[("cbam", w_line[7], "gemm_w", index)]
            for k, band in enumerate((peak_w, mean_w)):  # band[in_row, out_row] = kernel[in_row - out_row + 3]
                for in_row in range(band.shape[0]):
                    for out_row in range(band.shape[1]):
                        if abs(in_row - out_row) <= 3:
                            kernel[k, in_row - out_row + 3] = band[in_row, out_row]
        else:  # one row: the gates see only the kernel's centre
            put(f"{gate}.1.weight", got[("cbam", w_line[0], "gemm_w", 0)].T)
            put(f"{gate}.1.bias", got[("cbam", b_line[0], "gemm_b", 0)])
            put(f"{gate}.3.weight", got[("cbam", w_line[1], "gemm_w", 0)].T / 2)
            put(f"{gate}.3.bias", got[("cbam", b_line[1], "gemm_b", 0)] / 2)
            kernel[1, 3] = got[("cbam", w_line[6], "gemm_w", 0)][0, 0] * channels
            shift = got[("cbam", b_line[5], "gemm_b", 0)][0]
            kernel[0, 3] = got[("cbam", w_line[7], "gemm_w", index)][0, 0]
        weight = np.zeros((1, 2, 7, 7))
        weight[0, :, :, 3] = kernel
        put(f"{spatial}.conv.weight", weight)
        put(f"{spatial}.bn.weight", np.ones(1))
        put(f"{spatial}.bn.bias", np.full(1, shift))
        put(f"{spatial}.bn.running_mean", np.zeros(1))
        put(f"{spatial}.bn.running_var", np.full(1, 1.0 - 1e-5))
        if index < 2:
            conv = ("conv2Db", "conv2Dc")[index]
            w_pair, c_in = got[("pair_conv", lines[("pair_conv", "gemm_w")][0], "gemm_w", index)], channels
            put(f"{conv}.weight", w_pair.reshape(2, c_in, -1).transpose(2, 1, 0)[..., None])
            put(f"{conv}.bias", got[("pair_conv", lines[("pair_conv", "gemm_b")][0], "gemm_b", index)])
    # head: the 1x1 conv times the shrink, with the cumulative sum folded in
    n_out = 2 * c.t_out
    cumsum = np.zeros((n_out, n_out))
    for i in range(n_out):
        cumsum[i, i % 2::2][i // 2:] = 1.0
    inverse = np.linalg.inv(cumsum)
    w_d = take("head", "conv_d") @ inverse / c.residual_scale
    put("conv2Dd.weight", w_d.T[:, :, None, None])
    put("conv2Dd.bias", take("head", "cv_b") @ inverse / c.residual_scale)
    model.load_state_dict(state)
    return config, model.eval()


def check(path: Path, builder, config: PishguConfig, model: Pishgu, tolerance: float = 1e-5) -> float:
    """Worst relative difference between the file and the old builder's graph of the recovered model."""
    import tempfile

    old = Predictor(path)
    with tempfile.TemporaryDirectory() as tmp:
        rebuilt = Path(tmp) / "rebuilt.onnx"
        proto = builder.attach_card(builder.build_graph(model), old.spec)
        onnx.save(proto, str(rebuilt))
        new = Predictor(rebuilt)
        worst = 0.0
        for frame in synthetic_frames(model_domain(old.spec), [1, 7, 60, 158], np.random.default_rng(1)):
            a, b = old.predict(frame), new.predict(frame)
            worst = max(worst, float(np.abs(a - b).max()) / max(1.0, float(np.abs(a).max())))
    if worst > tolerance:
        raise AssertionError(f"{path}: recovered weights give outputs {worst:.2e} (relative) away from the file's")
    return worst


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="+", help="bundled model names or .onnx paths")
    parser.add_argument("--out", type=Path, default=Path("runs/recovered"))
    parser.add_argument("--builder-commit", default="633e83f", help="the commit whose builder wrote the files")
    args = parser.parse_args(argv)
    builder = old_builder(args.builder_commit)
    for model in args.names:
        path = Predictor(model).path
        name = Path(path).stem
        config, model = recover(path, builder)
        worst = check(path, builder, config, model)
        folder = args.out / name
        folder.mkdir(parents=True, exist_ok=True)
        torch.save({"config": dataclasses.asdict(dataclasses.replace(config, residual_scale=1.0)),
                    "model": model.state_dict()}, folder / "best.pt")
        (folder / f"{name}.onnx").write_bytes(Path(path).read_bytes())
        print(f"{name}: recovered; the old builder rebuilds the file's outputs to {worst:.1e} (relative) -> {folder}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
