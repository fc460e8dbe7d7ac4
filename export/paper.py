"""`python -m export import-paper`: the authors' seven checkpoints -> bundled `<split>-paper.onnx` files."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import onnx

from pishgu_edge.card import ModelSpec
from pishgu_edge.datasets import sgan_windows
from pishgu_edge.domains import ETH_UCY_SPLITS, get_domain
from pishgu_edge.evaluate import evaluate
from pishgu_edge.predictor import Predictor
from pishgu_edge.registry import MODELS_DIR

from .checkpoints import PAPER_CHECKPOINTS, load_paper_checkpoint
from .model import count_parameters
from .onnx_export import attach_card, export

SOURCE = ("weights released by the Pishgu authors (Noghre, Katariya et al., ICCPS 2023), "
          "file {file}; imported onto pishgu-edge's faithful module and exported by `python -m export import-paper`")
LICENCE = "Apache-2.0 (the authors' weights; see NOTICE)"
COORDINATES = {
    "eth_ucy": "ETH/UCY world frame of the Social-GAN release, metres; the network sees absolute coordinates, "
               "so it is only valid in that frame",
    "virat": "ActEV/VIRAT image pixels (high-angle camera), as in the authors' data; absolute coordinates",
    "ngsim": "NGSIM as preprocessed for CS-LSTM (local road frame); 10 Hz, 1.5 s -> 2.5 s; useless in any other "
             "frame (on CommonRoad US-101: ADE 16.7 m over all 27 scenarios, 6,136 windows; 13.8 m on the 5 test "
             "scenarios, 1,208 windows)",
}


def paper_spec(name: str, file: str, parameters: int) -> ModelSpec:
    domain = get_domain(name)
    kind = "ngsim" if name == "ngsim" else "virat" if name == "virat" else "eth_ucy"
    return ModelSpec(
        name=f"{name}-paper", domain=name, t_in=domain.t_in, t_out=domain.t_out, fps=domain.fps,
        units=domain.units, coordinates=COORDINATES[kind], source=SOURCE.format(file=file), licence=LICENCE,
        parameters=parameters, variant="paper",
        data={"eth_ucy": f"ETH/UCY leave-one-out, tested on {name}", "virat": "ActEV/VIRAT",
              "ngsim": "NGSIM (CS-LSTM preprocessing)"}[kind],
        split=name if kind == "eth_ucy" else "",
        notes="faithful to the release: absolute coordinates, zero first step, leaky ReLU on the output")


def measure_into_card(path: Path, eth_ucy: Path) -> dict:
    """Score the written file on its ETH/UCY test split (what we ship is what we measure); store it in its card."""
    predictor = Predictor(path)
    spec = predictor.spec
    result = evaluate(predictor.predict, sgan_windows(eth_ucy / spec.split / "test"), spec.domain)
    metrics = {"test": {k: result[k] for k in ("ade", "fde", "samples", "scenes")}}
    proto = onnx.load(str(path))
    onnx.save(attach_card(proto, dataclasses.replace(spec, metrics=metrics)), str(path))
    return metrics["test"]


def import_paper(checkpoints: Path, out: Path = MODELS_DIR, eth_ucy: Path | None = None) -> dict:
    """Export every checkpoint found in `checkpoints`; returns {name: parity report (+ test metrics)}.

    With `eth_ucy` (the Social-GAN data folder), the ETH/UCY models' test ADE/FDE go into their cards.
    """
    reports = {}
    for name in PAPER_CHECKPOINTS:
        path = checkpoints / f"{name}.pt"
        model = load_paper_checkpoint(path)
        spec = paper_spec(name, path.name, count_parameters(model))
        target = out / f"{spec.name}.onnx"
        reports[spec.name] = export(model, spec, target)
        if eth_ucy is not None and name in ETH_UCY_SPLITS:
            reports[spec.name]["test"] = measure_into_card(target, eth_ucy)
    return reports


def add_cli(sub) -> None:
    parser = sub.add_parser("import-paper", help="export the authors' checkpoints as bundled -paper models")
    parser.add_argument("--checkpoints", type=Path, default=Path("../shared/reference/official_checkpoints"))
    parser.add_argument("--out", type=Path, default=MODELS_DIR)
    parser.add_argument("--eth-ucy", type=Path, default=Path("../shared/data/eth_ucy"),
                        help="Social-GAN data folder: measure the ETH/UCY models' test ADE/FDE into their cards")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    eth_ucy = args.eth_ucy if args.eth_ucy.is_dir() else None
    for name, report in import_paper(args.checkpoints, args.out, eth_ucy).items():
        test = report.get("test")
        score = f"; test ADE/FDE {test['ade']:.4f}/{test['fde']:.4f}" if test else ""
        print(f"{name}: onnxruntime vs torch max abs {report['abs']:.2e}, relative {report['rel']:.2e}{score}")
    return 0
