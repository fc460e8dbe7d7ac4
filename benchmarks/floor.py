"""Frame latency against this core's own limits, all measured in one process (issue 12's ratios).

    python benchmarks/floor.py [--model ngsim-paper] [--json out.json]

- GEMM floor: onnxruntime's best fp32 GEMM rate (1 and 2 threads) over a few large one-node MatMul graphs; the model's
  floor at n subjects is its FLOP count at n (summed over the MatMul / Gemm nodes of its own graph, shapes inferred
  for that n) at that rate.
- Fixed cost: one run of a one-node graph on a (1, T_in, 2) input.
- The model's frame time through `Predictor.predict` and through the raw session (`Predictor.session_inputs`
  prepared outside the timing) at 1, 158, 256 and 2048 subjects, 1 and 2 threads.
Prints the ratios the targets are stated in, as a table, and writes JSON with `--json`.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper, shape_inference

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge import Predictor  # noqa: E402
from pishgu_edge.domains import model_domain  # noqa: E402
from pishgu_edge.predictor import session_options  # noqa: E402
from pishgu_edge.timing import interleaved, synthetic_frames  # noqa: E402

SIZES = (1, 158, 256, 2048)
GEMM_SHAPES = ((1024, 1024, 1024), (2048, 512, 256), (512, 2048, 512))  # (M, K, N)


def _session(graph: onnx.GraphProto, threads: int):
    import onnxruntime as ort

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    return ort.InferenceSession(model.SerializeToString(), session_options(threads), providers=["CPUExecutionProvider"])


def gemm_rate(threads: int, rounds: int) -> float:
    """Best GFLOP/s of a one-node MatMul over GEMM_SHAPES."""
    rng = np.random.default_rng(0)
    fns, flops = {}, {}
    for m, k, n in GEMM_SHAPES:
        w = numpy_helper.from_array(rng.normal(size=(k, n)).astype(np.float32), "w")
        graph = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "gemm",
                                  [helper.make_tensor_value_info("x", TensorProto.FLOAT, [m, k])],
                                  [helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])], [w])
        session, x = _session(graph, threads), rng.normal(size=(m, k)).astype(np.float32)
        fns[(m, k, n)] = functools.partial(session.run, None, {"x": x})
        flops[(m, k, n)] = 2.0 * m * k * n
    t = interleaved(fns, rounds, 3, warmup=2)
    return max(flops[s] / float(np.min(t[s].wall)) for s in fns) / 1e9


def fixed_cost(t_in: int, rounds: int) -> float:
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "one",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, t_in, 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, t_in, 2])])
    session, x = _session(graph, 1), np.zeros((1, t_in, 2), np.float32)
    return float(np.median(interleaved({"one": functools.partial(session.run, None, {"x": x})}, rounds, 200,
                                       warmup=20)["one"].wall))


def graph_flops(path: Path, n: int) -> float:
    """2 x multiply-adds of every MatMul / Gemm of the graph at n subjects (shapes inferred with n fixed)."""
    model = onnx.load(str(path))
    for inp in model.graph.input:
        inp.type.tensor_type.shape.dim[0].dim_value = n
    inferred = shape_inference.infer_shapes(model)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    shapes.update({i.name: list(i.dims) for i in model.graph.initializer})
    total = 0.0
    for node in inferred.graph.node:
        if node.op_type not in ("MatMul", "Gemm"):
            continue
        a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
        if not a or not b or 0 in a or 0 in b:
            raise RuntimeError(f"{node.name}: shapes not inferred ({a}, {b})")
        if node.op_type == "Gemm":
            attrs = {x.name: x.i for x in node.attribute}
            m, k = (a[1], a[0]) if attrs.get("transA") else (a[0], a[1])
            out = b[0] if attrs.get("transB") else b[1]
            total += 2.0 * m * k * out
        else:
            batch = float(np.prod(a[:-2])) if len(a) > 2 else 1.0
            total += 2.0 * batch * a[-2] * a[-1] * b[-1]
    return total


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="ngsim-paper")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    rate = {threads: gemm_rate(threads, args.rounds) for threads in (1, 2)}
    res = {"model": args.model, "gemm_gflops": rate, "frames": {}}
    probe = Predictor(args.model)
    res["fixed_cost_us"] = fixed_cost(probe.spec.t_in, args.rounds) * 1e6
    domain = model_domain(probe.spec)
    frames = {n: synthetic_frames(domain, [n], np.random.default_rng(n))[0] for n in SIZES}
    for threads in (1, 2):
        p = Predictor(args.model, threads=threads)
        fns = {}
        for n, x in frames.items():
            feed = p.session_inputs(x)
            fns[("predict", n)] = functools.partial(p.predict, x)
            fns[("session", n)] = functools.partial(p.session.run, None, feed)
        calls = {key: (200 if key[1] == 1 else 30 if key[1] <= 256 else 5) for key in fns}
        t = interleaved(fns, args.rounds, calls, warmup=3)
        for (kind, n), timing in t.items():
            res["frames"].setdefault(str(threads), {}).setdefault(str(n), {})[kind] = float(np.median(timing.wall))
    res["flops"] = {str(n): graph_flops(probe.path, n) for n in SIZES}
    one, two = res["frames"]["1"], res["frames"]["2"]
    floor_158 = res["flops"]["158"] / (rate[1] * 1e9)
    ratios = {
        "predict(158, 1 thread) / GEMM floor": one["158"]["predict"] / floor_158,
        "session(158, 1 thread) / GEMM floor": one["158"]["session"] / floor_158,
        "predict(1) / fixed cost of one run": one["1"]["predict"] / (res["fixed_cost_us"] / 1e6),
        "2-thread speed-up at 158 (predict)": one["158"]["predict"] / two["158"]["predict"],
        "GEMM's own 2-thread speed-up": rate[2] / rate[1],
        "frame(2048) / frame(256), 1 thread": one["2048"]["predict"] / one["256"]["predict"],
        "Predictor overhead at 158 (%)": (one["158"]["predict"] / one["158"]["session"] - 1) * 100,
        "Predictor overhead at 1 (us)": (one["1"]["predict"] - one["1"]["session"]) * 1e6,
    }
    res["ratios"] = ratios
    targets = {"predict(158, 1 thread) / GEMM floor": "<= 1.6", "predict(1) / fixed cost of one run": "<= 6",
               "2-thread speed-up at 158 (predict)": ">= 1.3", "frame(2048) / frame(256), 1 thread": "<= 8.5",
               "Predictor overhead at 158 (%)": "<= 3", "Predictor overhead at 1 (us)": "<= 5"}
    print(f"{args.model}: {res['flops']['158'] / 1e6:.1f} MFLOP at 158 subjects; GEMM floor rate {rate[1]:.0f} GFLOP/s "
          f"(1 thread), {rate[2]:.0f} (2 threads); fixed cost of one run {res['fixed_cost_us']:.1f} us")
    print("\n| subjects | predict 1 thread (ms) | session 1 thread | predict 2 threads | session 2 threads |")
    print("|---:|---:|---:|---:|---:|")
    for n in SIZES:
        print(f"| {n} | {one[str(n)]['predict'] * 1e3:.4f} | {one[str(n)]['session'] * 1e3:.4f} | "
              f"{two[str(n)]['predict'] * 1e3:.4f} | {two[str(n)]['session'] * 1e3:.4f} |")
    print("\n| ratio | measured | target |\n|---|---:|---|")
    for name, value in ratios.items():
        print(f"| {name} | {value:.2f} | {targets.get(name, '(reference)')} |")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
