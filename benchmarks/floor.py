"""Frame latency against this core's own limits, all measured in one process (issue 12's ratios).

    python benchmarks/floor.py [--model ngsim-paper] [--own us101 pedestrian] [--json out.json]

- GEMM floor: onnxruntime's best fp32 GEMM rate (1 and 2 threads) over a few large one-node MatMul graphs; the model's
  floor at n subjects is its FLOP count at n (summed over the MatMul / Gemm nodes of its own graph, shapes inferred
  for that n) at that rate. The 2-thread GEMM sessions do not spin (a spinning idle pool of one session would
  take the core from the next one's).
- Fixed cost: one run of a one-node graph on a (1, T_in, 2) input.
- The model's frame time through `Predictor.predict` and through the raw session (`Predictor.session_inputs`
  prepared outside the timing) at 1, 158, 256 and 2048 subjects, with `threads=1` and `threads=2` (row blocks on
  two cores, `Predictor`'s own splitting), and onnxruntime's own intra-op threading (2 threads) for reference.
- `Predictor`'s overhead over the raw session, and its parts timed alone (input screening, screening plus the feed
  with its neighbour lists, the output check) at 1 and 158 subjects.
- The project's own models (`--own`) against the model at 158 subjects, through `Predictor`.
Ratios are medians over interleaved rounds of the per-round ratio. Prints a table, writes JSON with `--json`.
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
from pishgu_edge.card import CONTEXT_NAME, OUTPUT_NAME  # noqa: E402
from pishgu_edge.checks import FrameChecks  # noqa: E402
from pishgu_edge.domains import model_domain  # noqa: E402
from pishgu_edge.predictor import session_options  # noqa: E402
from pishgu_edge.timing import interleaved, synthetic_frames  # noqa: E402

SIZES = (1, 158, 256, 2048)
GEMM_SHAPES = ((1024, 1024, 1024), (2048, 512, 256), (512, 2048, 512))  # (M, K, N)


def _options(threads: int):
    options = session_options(threads)
    if threads > 1:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def _session(graph: onnx.GraphProto, threads: int):
    import onnxruntime as ort

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    return ort.InferenceSession(model.SerializeToString(), _options(threads), providers=["CPUExecutionProvider"])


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
    """2 x multiply-adds of every MatMul / Gemm of the graph at n subjects (shapes inferred with n fixed; an input of
    context subjects is empty, as `Predictor.predict` feeds it)."""
    model = onnx.load(str(path))
    for inp in model.graph.input:
        inp.type.tensor_type.shape.dim[0].dim_value = 0 if inp.name == CONTEXT_NAME else n
    inferred = shape_inference.infer_shapes(model)
    shapes = {v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
              for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    shapes.update({i.name: list(i.dims) for i in model.graph.initializer})
    total = 0.0
    for node in inferred.graph.node:
        if node.op_type not in ("MatMul", "Gemm"):
            continue
        a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
        if not a or not b or None in a or None in b:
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


def _ratio(t: dict, a, b) -> float:
    """Median over rounds of the per-round ratio of two interleaved timings."""
    return float(np.median(t[a].wall / t[b].wall))


def overhead_parts(p: Predictor, frames: dict, rounds: int) -> dict:
    """`Predictor`'s own work per call, each part timed alone (what `predict` adds to the session's run)."""
    checks = FrameChecks(p.spec, p.max_speed)  # the predictor's input contract, on its own
    out = {}
    for n in (1, 158):
        feed = p.session_inputs(frames[n])
        future = p.session.run([OUTPUT_NAME], feed)[0]
        fns = {"screen (checks, speed)": functools.partial(checks.frame, frames[n]),
               "screen + feed (shift, neighbour lists)": functools.partial(p.session_inputs, frames[n]),
               "output check": functools.partial(lambda y: np.logical_and.reduce(np.isfinite(y), axis=None), future)}
        t = interleaved(fns, rounds, 300 if n == 1 else 100, warmup=3)
        out[str(n)] = {k: float(np.median(v.wall)) for k, v in t.items()}
    return out


def main(argv=None) -> int:
    import onnxruntime as ort

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="ngsim-paper")
    parser.add_argument("--own", nargs="*", default=["us101", "pedestrian"],
                        help="models timed against --model at 158 subjects")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    rate = {threads: gemm_rate(threads, args.rounds) for threads in (1, 2)}
    res = {"model": args.model, "gemm_gflops": rate, "frames": {}}
    one, two = Predictor(args.model), Predictor(args.model, threads=2)
    res["fixed_cost_us"] = fixed_cost(one.spec.t_in, args.rounds) * 1e6
    domain = model_domain(one.spec)
    frames = {n: synthetic_frames(domain, [n], np.random.default_rng(n))[0] for n in SIZES}
    fns, calls = {}, {}
    for n, x in frames.items():
        feed = one.session_inputs(x)
        fns[("predict", n, 1)] = functools.partial(one.predict, x)
        fns[("session", n, 1)] = functools.partial(one.session.run, None, feed)
        fns[("predict", n, 2)] = functools.partial(two.predict, x)
        for key in (("predict", n, 1), ("session", n, 1), ("predict", n, 2)):
            calls[key] = 200 if n == 1 else 30 if n <= 256 else 5
    t = interleaved(fns, args.rounds, calls, warmup=3)
    for (kind, n, threads), timing in t.items():
        res["frames"].setdefault(str(threads), {}).setdefault(str(n), {})[kind] = float(np.median(timing.wall))
    # onnxruntime's own intra-op threads, apart (its idle pool spins and would slow whatever runs next)
    intra = ort.InferenceSession(str(one.path), _options(2), providers=["CPUExecutionProvider"])
    intra_fns = {}
    for n in (158, 2048):
        intra_fns[("intra-op 2", n)] = functools.partial(intra.run, None, one.session_inputs(frames[n]))
        intra_fns[("session", n)] = fns[("session", n, 1)]
    t_intra = interleaved(intra_fns, args.rounds, {k: 30 if k[1] == 158 else 5 for k in intra_fns}, warmup=3)
    res["intra_op_2_speedup"] = {str(n): _ratio(t_intra, ("session", n), ("intra-op 2", n)) for n in (158, 2048)}
    res["flops"] = {str(n): graph_flops(one.path, n) for n in SIZES}
    res["overhead_parts_s"] = overhead_parts(one, frames, args.rounds)
    if args.own:
        own_fns = {args.model: fns[("predict", 158, 1)]}
        for name in args.own:
            p = Predictor(name)
            own_fns[name] = functools.partial(p.predict, synthetic_frames(model_domain(p.spec), [158],
                                                                          np.random.default_rng(158))[0])
        t_own = interleaved(own_fns, args.rounds, 30, warmup=3)
        res["own_vs_model_158"] = {name: _ratio(t_own, name, args.model) for name in args.own}
    f1, f2 = res["frames"]["1"], res["frames"]["2"]
    floor_158 = res["flops"]["158"] / (rate[1] * 1e9)
    ratios = {
        "predict(158, 1 thread) / GEMM floor": f1["158"]["predict"] / floor_158,
        "session(158, 1 thread) / GEMM floor": f1["158"]["session"] / floor_158,
        "predict(1) / fixed cost of one run": f1["1"]["predict"] / (res["fixed_cost_us"] / 1e6),
        "session(1) / fixed cost of one run": f1["1"]["session"] / (res["fixed_cost_us"] / 1e6),
        "2-thread speed-up at 158 (predict)": _ratio(t, ("predict", 158, 1), ("predict", 158, 2)),
        "2-thread speed-up at 2048 (predict)": _ratio(t, ("predict", 2048, 1), ("predict", 2048, 2)),
        "onnxruntime intra-op 2-thread speed-up at 158 (session)": res["intra_op_2_speedup"]["158"],
        "GEMM's own 2-thread speed-up": rate[2] / rate[1],
        "frame(2048) / frame(256), 1 thread": _ratio(t, ("predict", 2048, 1), ("predict", 256, 1)),
        "Predictor overhead at 158 (%)": (_ratio(t, ("predict", 158, 1), ("session", 158, 1)) - 1) * 100,
        "Predictor overhead at 1 (us)": (f1["1"]["predict"] - f1["1"]["session"]) * 1e6,
    }
    for name, value in res.get("own_vs_model_158", {}).items():
        ratios[f"{name} / {args.model} at 158 (predict)"] = value
    res["ratios"] = ratios
    targets = {"predict(158, 1 thread) / GEMM floor": "<= 1.6", "predict(1) / fixed cost of one run": "<= 6",
               "2-thread speed-up at 158 (predict)": ">= 1.3", "frame(2048) / frame(256), 1 thread": "<= 8.5",
               "Predictor overhead at 158 (%)": "<= 3", "Predictor overhead at 1 (us)": "<= 5"}
    targets.update({f"{name} / {args.model} at 158 (predict)": "<= 1.3" for name in args.own})
    print(f"{args.model}: {res['flops']['158'] / 1e6:.1f} MFLOP at 158 subjects; GEMM floor rate {rate[1]:.0f} GFLOP/s "
          f"(1 thread), {rate[2]:.0f} (2 threads); fixed cost of one run {res['fixed_cost_us']:.1f} us")
    print("\n| subjects | predict 1 thread (ms) | session 1 thread | predict 2 threads |")
    print("|---:|---:|---:|---:|")
    for n in SIZES:
        print(f"| {n} | {f1[str(n)]['predict'] * 1e3:.4f} | {f1[str(n)]['session'] * 1e3:.4f} | "
              f"{f2[str(n)]['predict'] * 1e3:.4f} |")
    print("\n| Predictor's parts, timed alone (us) | 1 subject | 158 subjects |\n|---|---:|---:|")
    for part in res["overhead_parts_s"]["1"]:
        print(f"| {part} | {res['overhead_parts_s']['1'][part] * 1e6:.1f} | "
              f"{res['overhead_parts_s']['158'][part] * 1e6:.1f} |")
    print("\n| ratio | measured | target |\n|---|---:|---|")
    for name, value in ratios.items():
        print(f"| {name} | {value:.2f} | {targets.get(name, '(reference)')} |")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
