"""CI latency regression check: model frame time relative to a fixed reference workload.

    python benchmarks/regression.py                    # check against benchmarks/latency_baseline.json
    python benchmarks/regression.py --update-baseline  # refresh the baseline (commit the JSON)

A raw time means nothing across machines, so each case measures a ratio: the model's frame time
divided by the time of a fixed onnxruntime reference graph timed in the same process (for the big
frame a 158 x 256 x 256 Gemm + Sigmoid + Mul + ReduceMax chain, the model's mix of products and
elementwise passes; for the small frame 60 tiny nodes, where per-call and per-node overheads rule),
one intra-op thread each, in CPU time of the calling thread (immune to preemption by other
processes, which wall time on a shared machine is not). Model and reference alternate in short
bursts (interleaved rounds) so that machine noise hits both; the figure is the median over rounds
of the per-round ratio.

Cases (see CASES): the NGSIM paper model on 158-subject frames (the paper's mean), the ETH paper
model on 3-subject frames (per-call overhead) and the default vehicle model (``bench --domain ngsim``'s)
on 158-subject frames, all through the public ``Predictor``.

Exit status 1 when a case's ratio exceeds its baseline by more than the tolerance (default 30%,
stored in the baseline), 0 otherwise; a case much faster than its baseline is reported (refresh
the baseline then). Runs in 5-10 s (`--repeat` measurements, their median per case).

The ratio still depends on the CPU for graphs of many small memory-bound nodes: the same `vehicle`
file reads 4.17 on one AMD EPYC host and 4.4-6.8 on a family-26 EPYC. So the baseline keeps one
entry per CPU (`hosts`, keyed by model name, family and model number, see `cpu_signature`); a CPU
without its own entry is compared, case by case, with the highest ratio any known CPU has, a
coarser guard that does not fail on a new kind of machine for being that machine.

``--slowdown F`` runs the model F times per timed frame: a known injected regression, used by
tests/test_regression.py to show that the check fails (F=3) and passes otherwise. ``--model``
swaps in another model file for every case.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from pishgu_edge.timing import cpu_signature  # noqa: E402  (one baseline per CPU signature)

BASELINE = ROOT / "benchmarks" / "latency_baseline.json"
# `vehicle` is what `pishgu-edge bench --domain ngsim` runs (neighbour lists, lane window, kinematic mix on top of
# the paper's network): its own case, so a slowdown of those parts shows too.
CASES = {"ngsim-paper@158": ("ngsim-paper", 158, "gemm"), "eth-paper@3": ("eth-paper", 3, "tiny"),
         "vehicle@158": ("vehicle", 158, "gemm")}
TOLERANCE = 0.30


def _session(nodes, inits, width):
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(nodes, "reference",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, width])],
                              [helper.make_tensor_value_info(nodes[-1].output[0], TensorProto.FLOAT, None)], inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    proto.ir_version = 8
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])


def reference_session(kind: str = "gemm"):
    """A fixed onnxruntime graph, one thread. "gemm": about the 158-subject model's size and mix
    (two 158 x 256 x 256 products and elementwise passes); "tiny": 60 small nodes on a 3 x 64 input,
    like a frame of a few subjects, where per-call and per-node overheads dominate."""
    from onnx import helper, numpy_helper

    rng = np.random.default_rng(0)
    if kind == "gemm":
        inits = [numpy_helper.from_array((rng.normal(0, 0.06, (256, 256))).astype(np.float32), "w1"),
                 numpy_helper.from_array((rng.normal(0, 0.06, (256, 256))).astype(np.float32), "w2"),
                 numpy_helper.from_array(np.zeros(256, np.float32), "b"),
                 numpy_helper.from_array(np.array([1], np.int64), "axis")]
        nodes = [helper.make_node("Gemm", ["x", "w1", "b"], ["h"]),
                 helper.make_node("LeakyRelu", ["h"], ["a"], alpha=0.01),
                 helper.make_node("Gemm", ["a", "w2", "b"], ["g"]),
                 helper.make_node("Sigmoid", ["g"], ["s"]),
                 helper.make_node("Mul", ["a", "s"], ["m"]),
                 helper.make_node("ReduceMax", ["m", "axis"], ["y"], keepdims=1)]
        x, width = rng.normal(size=(158, 256)).astype(np.float32), 256
    else:
        inits = [numpy_helper.from_array((rng.normal(0, 0.1, (64, 64))).astype(np.float32), "w")]
        nodes, cur = [], "x"
        for i in range(20):  # 60 nodes: MatMul, Sigmoid, Mul
            nodes += [helper.make_node("MatMul", [cur, "w"], [f"p{i}"]),
                      helper.make_node("Sigmoid", [f"p{i}"], [f"s{i}"]),
                      helper.make_node("Mul", [cur, f"s{i}"], [f"m{i}"])]
            cur = f"m{i}"
        x, width = rng.normal(size=(3, 64)).astype(np.float32), 64
    session = _session(nodes, inits, width)
    return lambda: session.run(None, {"x": x})


def measure(model_override=None, slowdown: int = 1, rounds: int = 15, calls: int = 25) -> dict:
    """Per case, model and reference in alternating bursts of `calls` calls, `rounds` rounds; the
    figure is the calling thread's CPU time (with one intra-op thread onnxruntime runs on the
    caller, and CPU time does not count the time other processes hold the core; wall time does)."""
    from pishgu_edge import Predictor
    from pishgu_edge.domains import model_domain
    from pishgu_edge.timing import interleaved, synthetic_frames

    references = {kind: reference_session(kind) for kind in {c[2] for c in CASES.values()}}
    out = {}
    for case, (model, subjects, kind) in CASES.items():
        predictor = Predictor(model_override or model, threads=1)
        frame = synthetic_frames(model_domain(predictor.spec), [subjects], np.random.default_rng(0))[0]

        def run_model(predictor=predictor, frame=frame):
            for _ in range(slowdown):
                predictor.predict(frame)

        res = interleaved({"model": run_model, "reference": references[kind]}, rounds, calls, warmup=10)
        ratios = res["model"].cpu / res["reference"].cpu
        out[case] = {"ratio": float(np.median(ratios)), "model_ms": float(np.median(res["model"].cpu)) * 1e3,
                     "reference_ms": float(np.median(res["reference"].cpu)) * 1e3,
                     "spread": float(np.percentile(ratios, 75) / np.percentile(ratios, 25))}
    return out


def _machine() -> dict:
    import onnxruntime as ort

    from pishgu_edge.timing import cpu_model

    return {"cpu": cpu_model(), "onnxruntime": ort.__version__, "python": platform.python_version()}


def baseline_for(data: dict, signature: str) -> tuple:
    """(cases, where) the check compares with: this CPU's own entry, else per case the highest ratio
    of every known entry (the top-level `cases` count as one: the first baseline, before `hosts`)."""
    hosts = data.get("hosts", {})
    if signature in hosts:
        return hosts[signature]["cases"], f"this CPU's baseline ({signature})"
    entries = [data.get("cases", {})] + [h["cases"] for h in hosts.values()]
    merged = {}
    for cases in entries:
        for case, v in cases.items():
            if case not in merged or v["ratio"] > merged[case]["ratio"]:
                merged[case] = v
    return merged, f"no baseline for this CPU ({signature}): the highest of {len(entries)} known"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", type=Path, default=BASELINE)
    parser.add_argument("--update-baseline", action="store_true", help="write the measured ratios as the baseline")
    parser.add_argument("--tolerance", type=float, help=f"allowed slowdown (default: the baseline's, else {TOLERANCE})")
    parser.add_argument("--slowdown", type=int, default=1, metavar="F", help="inject: run the model F times per frame")
    parser.add_argument("--model", help="model file or name to use for every case instead of the bundled ones")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--repeat", type=int, default=5, metavar="R",
                        help="measure R times and take each case's median (a model's time drifts over seconds on a "
                             "shared VM, which interleaving within one measurement does not cancel; default 5)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    runs = [measure(args.model, max(1, args.slowdown), args.rounds) for _ in range(max(1, args.repeat))]
    measured = {case: {key: float(np.median([r[case][key] for r in runs])) for key in runs[0][case]}
                for case in runs[0]}
    signature = cpu_signature()
    if args.update_baseline:  # this CPU's entry; the other CPUs' entries stay
        try:
            data = json.loads(args.baseline.read_text())
        except (OSError, ValueError):
            data = {}
        cases = {k: {"ratio": round(v["ratio"], 4), "model_ms": round(v["model_ms"], 4)} for k, v in measured.items()}
        entry = {"cases": cases, "machine": _machine(), "updated": time.strftime("%Y-%m-%d")}
        if args.tolerance is not None or "tolerance" not in data:
            data["tolerance"] = args.tolerance if args.tolerance is not None else TOLERANCE
        data.setdefault("cases", cases)  # a new file: its first entry is also the top-level one
        data.setdefault("hosts", {})[signature] = entry
        data["how"] = "python benchmarks/regression.py --update-baseline"
        args.baseline.write_text(json.dumps(data, indent=2) + "\n")
        for case, v in measured.items():
            print(f"{case}: ratio {v['ratio']:.3f} (model {v['model_ms']:.4f} ms, "
                  f"reference {v['reference_ms']:.4f} ms)")
        print(f"baseline for {signature} written to {args.baseline}")
        return 0
    try:
        baseline = json.loads(args.baseline.read_text())
    except (OSError, ValueError) as e:
        print(f"cannot read baseline {args.baseline}: {e}; create it with --update-baseline", file=sys.stderr)
        return 2
    tolerance = args.tolerance if args.tolerance is not None else float(baseline.get("tolerance", TOLERANCE))
    cases, where = baseline_for(baseline, signature)
    print(f"latency regression check against {where}")
    failed = []
    for case, v in measured.items():
        base = cases.get(case)
        if base is None:
            print(f"{case}: ratio {v['ratio']:.3f}, no baseline (run --update-baseline)")
            continue
        change = v["ratio"] / base["ratio"] - 1.0
        verdict = "FAIL" if change > tolerance else "ok"
        if change < -tolerance:
            verdict = "ok (much faster than the baseline: refresh it with --update-baseline)"
        print(f"{case}: ratio {v['ratio']:.3f} vs baseline {base['ratio']:.3f} ({change:+.0%}, tolerance "
              f"{tolerance:.0%}; model {v['model_ms']:.4f} ms, reference {v['reference_ms']:.4f} ms, "
              f"round spread {v['spread']:.2f}): {verdict}")
        if change > tolerance:
            failed.append(case)
    print(f"latency regression check: {'FAILED for ' + ', '.join(failed) if failed else 'passed'} "
          f"({time.perf_counter() - started:.1f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
