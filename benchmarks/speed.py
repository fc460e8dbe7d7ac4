"""Side-by-side speed of one network, measured in one process, as ratios.

    python benchmarks/speed.py [--subjects 158] [--threads 1 2] [--rounds 15] [--json OUT]

The authors' NGSIM checkpoint (../shared/reference/official_checkpoints/ngsim.pt, 15 -> 25 steps)
on one frame of N subjects (default 158, the paper's NGSIM mean), five ways:

* ``ours``: the bundled ``ngsim-paper.onnx`` (export/onnx_export.py's channels-last graph) through
  the public ``Predictor`` (input checks included), and ``ours (session)``: the raw onnxruntime call;
* ``straightforward``: ``torch.onnx.export`` of the NCHW module (``dynamo=False``, dynamic subject
  axis), run by onnxruntime with the same session options (including denormals-as-zero: without it
  the checkpoint's 1e-43 weights make it far slower still, shown as ``straightforward (no DAZ)``);
* ``torch eager``: ``export.model.Pishgu`` under ``torch.no_grad()``, same thread count;
* ``ours per-sample``: the paper's protocol, one ``Predictor.predict`` call per subject.

Variants are timed in interleaved rounds (each round times every variant for a short burst), so
machine noise hits them alike; the table gives the median over rounds of each variant's median
frame time and the median over rounds of the per-round ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"


def straightforward_export(model, t_in: int, path: Path) -> Path:
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(4, t_in, 2),), str(path), input_names=["positions"],
                          output_names=["future"], dynamic_axes={"positions": {0: "n"}, "future": {0: "n"}},
                          opset_version=17, dynamo=False)
    return path


def measure(threads: int, subjects: int, rounds: int, seed: int = 0) -> dict:
    import onnxruntime as ort
    import torch

    from export.checkpoints import load_paper_checkpoint
    from pishgu_edge import Predictor, get_domain
    from pishgu_edge.predictor import session_options
    from pishgu_edge.timing import interleaved, synthetic_frames

    torch.set_num_threads(threads)
    model = load_paper_checkpoint(SHARED / "reference" / "official_checkpoints" / "ngsim.pt")
    domain = get_domain("ngsim")
    rng = np.random.default_rng(seed)
    frame = synthetic_frames(domain, [subjects], rng)[0]
    ours = Predictor("ngsim-paper", threads=threads)
    session = ours.session
    with tempfile.TemporaryDirectory() as tmp:
        naive_path = straightforward_export(model, domain.t_in, Path(tmp) / "naive.onnx")
        naive = ort.InferenceSession(str(naive_path), session_options(threads), providers=["CPUExecutionProvider"])
        no_daz = session_options(threads)
        no_daz.add_session_config_entry("session.set_denormal_as_zero", "0")
        naive_slow = ort.InferenceSession(str(naive_path), no_daz, providers=["CPUExecutionProvider"])

    def torch_eager(x):
        with torch.no_grad():
            return model(torch.from_numpy(x))

    def per_sample(x):
        for i in range(x.shape[0]):
            ours.predict(x[i: i + 1])

    variants = {
        "ours": ours.predict,
        "ours (session)": lambda x: session.run(None, ours.session_inputs(x)),
        "straightforward": lambda x: naive.run(None, {"positions": x}),
        "straightforward (no DAZ)": lambda x: naive_slow.run(None, {"positions": x}),
        "torch eager": torch_eager,
        "ours per-sample": per_sample,
    }
    # Same function everywhere (the straightforward export and torch agree with ours).
    want = torch_eager(frame).numpy()
    for name in ("ours", "straightforward"):
        got = np.asarray(variants[name](frame)[0] if name != "ours" else variants[name](frame))
        assert np.abs(got - want).max() <= 1e-3 * max(1.0, np.abs(want).max()), name
    calls = {"ours per-sample": 2, "straightforward (no DAZ)": 3, "torch eager": 10}
    timed = interleaved(variants, rounds, {name: calls.get(name, 30) for name in variants}, items=[frame], warmup=3)
    per_round = {name: t.wall * 1e3 for name, t in timed.items()}
    ms = {name: float(np.median(v)) for name, v in per_round.items()}
    ratios = {name: float(np.median(v / per_round["ours"])) for name, v in per_round.items()}
    return {"threads": threads, "subjects": subjects, "rounds": rounds, "frame_ms": ms,
            "ratio_to_ours": ratios, "onnxruntime": ort.__version__, "torch": torch.__version__}


def markdown(results) -> str:
    names = list(results[0]["frame_ms"])
    head = "| variant | " + " | ".join(f"{r['threads']} thread{'s' * (r['threads'] > 1)}: ms / frame (x ours)"
                                        for r in results) + " |"
    lines = [head, "|---" * (len(results) + 1) + "|"]
    for name in names:
        cells = [f"{r['frame_ms'][name]:.3f} ({r['ratio_to_ours'][name]:.1f}x)" for r in results]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", type=int, default=158)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--json", help="write the results as JSON here")
    args = parser.parse_args(argv)
    if not (SHARED / "reference" / "official_checkpoints" / "ngsim.pt").is_file():
        print(f"speed.py needs the authors' checkpoints under {SHARED}/reference", file=sys.stderr)
        return 2
    results = [measure(t, args.subjects, args.rounds) for t in args.threads]
    print(f"NGSIM checkpoint, one frame of {args.subjects} subjects, {os.cpu_count()} CPUs, "
          f"onnxruntime {results[0]['onnxruntime']}, torch {results[0]['torch']}")
    print(markdown(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
