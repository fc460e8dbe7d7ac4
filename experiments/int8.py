"""An int8 variant of a bundled fp32 model: speed (interleaved with fp32) and accuracy change.

    python experiments/int8.py [--models eth-paper hotel-paper ...] [--out DIR] [--mode dynamic|static]

Each Gemm with a constant weight is rewritten as MatMul + Add (onnxruntime's quantizer handles
MatMul), then quantized with ``onnxruntime.quantization``:

* ``dynamic`` (default): int8 weights (per channel), activations quantized per call (u8, one scale
  per tensor); onnxruntime runs them as DynamicQuantizeMatMul (VNNI / AMX int8 kernels where the CPU
  has them);
* ``static``: QDQ with activation scales calibrated on synthetic frames.

``--min-k`` / ``--min-n`` quantize only products with at least that many inputs / outputs
(default 128 / 64: the big convolutions; the small ones gain nothing and lose accuracy).
For every model: frame time of fp32 and int8 on the domain's frames (through ``Predictor``,
interleaved rounds), and ADE / FDE of both on the matching ETH/UCY test split (``../shared``).
Written int8 files keep the fp32 model's card, with ``-int8`` appended to the name.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"


def gemm_to_matmul(proto: onnx.ModelProto) -> onnx.ModelProto:
    """Gemm(A, W, C) with constant W, no transposes, alpha = beta = 1 -> MatMul(A, W) + C."""
    inits = {i.name for i in proto.graph.initializer}
    nodes = []
    for node in proto.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if (node.op_type != "Gemm" or node.input[1] not in inits or attrs.get("transA", 0) or attrs.get("transB", 0)
                or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0):
            nodes.append(node)
            continue
        if len(node.input) < 3 or not node.input[2]:
            nodes.append(helper.make_node("MatMul", node.input[:2], node.output, name=node.name))
        else:
            product = node.output[0] + "_mm"
            nodes.append(helper.make_node("MatMul", node.input[:2], [product], name=node.name + "_mm"))
            nodes.append(helper.make_node("Add", [product, node.input[2]], node.output, name=node.name + "_add"))
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    return proto


def big_matmuls(proto: onnx.ModelProto, min_k: int, min_n: int = 64):
    """Products with a constant (K, N) weight, K >= min_k and N >= min_n."""
    weights = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    return [n.name for n in proto.graph.node if n.op_type == "MatMul" and n.input[1] in weights
            and weights[n.input[1]].ndim == 2 and weights[n.input[1]].shape[0] >= min_k
            and weights[n.input[1]].shape[1] >= min_n]


def quantize(src: Path, dst: Path, mode: str, min_k: int, min_n: int = 64, calibration=None) -> list:
    from onnxruntime.quantization import QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.calibrate import CalibrationDataReader

    proto = gemm_to_matmul(onnx.load(str(src)))
    nodes = big_matmuls(proto, min_k, min_n)
    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "plain.onnx"
        onnx.save(proto, str(plain))
        if mode == "dynamic":
            quantize_dynamic(str(plain), str(dst), weight_type=QuantType.QInt8, per_channel=True,
                             nodes_to_quantize=nodes)
        else:
            class Reader(CalibrationDataReader):
                def __init__(self):
                    self.it = iter(calibration)

                def get_next(self):
                    frame = next(self.it, None)
                    return None if frame is None else {"positions": frame}

            quantize_static(str(plain), str(dst), Reader(), nodes_to_quantize=nodes, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    # Keep the card, renamed.
    out = onnx.load(str(dst))
    del out.metadata_props[:]
    for entry in onnx.load(str(src)).metadata_props:
        value = entry.value + "-int8" if entry.key == "pishgu.name" else entry.value
        if entry.key == "pishgu.notes":
            value = ((value + "; " if value else "")
                     + f"int8 ({mode} quantization of products with K >= {min_k}, N >= {min_n})")
        out.metadata_props.add(key=entry.key, value=value)
    onnx.save(out, str(dst))
    return nodes


def main(argv=None) -> int:
    from pishgu_edge import Predictor
    from pishgu_edge.datasets import sgan_windows
    from pishgu_edge.domains import model_domain
    from pishgu_edge.evaluate import evaluate
    from pishgu_edge.timing import frame_sizes, interleaved, synthetic_frames

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+",
                        default=["ngsim-paper", "eth-paper", "hotel-paper", "univ-paper", "zara1-paper", "zara2-paper"])
    parser.add_argument("--mode", choices=["dynamic", "static"], default="dynamic")
    parser.add_argument("--min-k", type=int, default=128)
    parser.add_argument("--min-n", type=int, default=64)
    parser.add_argument("--subjects", type=int, help="fixed subjects per frame for timing (default: domain's)")
    parser.add_argument("--out", type=Path, help="keep the int8 files here")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models:
            fp32 = Predictor(name)
            domain = model_domain(fp32.spec)
            rng = np.random.default_rng(0)
            sizes = frame_sizes(domain, 64, rng, args.subjects)
            frames = synthetic_frames(domain, sizes, rng)
            dst = (args.out or Path(tmp)) / f"{fp32.spec.name}-int8.onnx"
            dst.parent.mkdir(parents=True, exist_ok=True)
            nodes = quantize(fp32.path, dst, args.mode, args.min_k, args.min_n, calibration=frames)
            int8 = Predictor(dst)
            rounds = interleaved({"fp32": fp32.predict, "int8": int8.predict}, rounds=9, calls=20, items=frames,
                                 warmup=5)
            ms = {k: float(np.median(t.wall)) * 1e3 for k, t in rounds.items()}
            row = {"model": fp32.spec.name, "quantized_products": len(nodes), "mean_subjects": float(np.mean(sizes)),
                   "fp32_ms": ms["fp32"], "int8_ms": ms["int8"], "speedup": ms["fp32"] / ms["int8"]}
            split = fp32.spec.split or (name.split("-")[0] if name.split("-")[0] in
                                        ("eth", "hotel", "univ", "zara1", "zara2") else "")
            test = SHARED / "data" / "eth_ucy" / split / "test" if split else None
            if test is not None and test.is_dir():
                windows = sgan_windows(str(test), t_in=domain.t_in, t_out=domain.t_out)
                a, b = evaluate(fp32.predict, windows, domain), evaluate(int8.predict, windows, domain)
                row.update(split=split, fp32_ade=a["ade"], int8_ade=b["ade"], fp32_fde=a["fde"], int8_fde=b["fde"])
            results.append(row)
            acc = (f", ADE {row['fp32_ade']:.4f} -> {row['int8_ade']:.4f}, FDE {row['fp32_fde']:.4f} -> "
                   f"{row['int8_fde']:.4f} ({split} test)" if "int8_ade" in row else "")
            print(f"{row['model']}: {len(nodes)} products int8, frame ({row['mean_subjects']:.0f} subjects) "
                  f"{ms['fp32']:.4f} -> {ms['int8']:.4f} ms ({row['speedup']:.2f}x){acc}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
