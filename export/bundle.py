"""`python -m export bundle RUN.onnx NAME`: ship a trained model as `pishgu_edge/models/NAME.onnx`.

The card is renamed to NAME and otherwise kept as training wrote it (measured metrics, training command).
Where the run folder holds `best.pt` (or `--checkpoint` names one: `export/weights/NAME.pt` holds the bundled own
models' weights), the graph is rebuilt from it with today's builder (the residual scale
from the card's `--shrink`), its outputs are checked against the trained file's (so the card's metrics still
hold), and the card's graph facts (locality radius, list length, translation invariance) are set from the
checkpoint's config. The result is loaded through `Predictor` to check it follows the contract.
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np
import onnx
import torch

from pishgu_edge.card import ModelSpec
from pishgu_edge.domains import model_domain
from pishgu_edge.predictor import Predictor
from pishgu_edge.registry import MODELS_DIR
from pishgu_edge.timing import synthetic_frames

from .model import Pishgu, PishguConfig
from .onnx_export import attach_card, export, graph_card
from .train import export_settings, exported_config

AGREE = 1e-5  # relative: the rebuilt graph must give the trained file's outputs to float32 rounding


def lodo_metrics(path: Path) -> dict:
    """The leave-one-data-set-out summary of `experiments/lodo_eval.py --json` for a card: per held-out set the
    mean ADE / FDE over seeds and constant velocity's."""
    res = json.loads(Path(path).read_text())
    if "sigmas" in res:  # experiments/robust_lodo.py table --json: per noise level, against the best baseline
        return _robust_lodo_metrics(res)
    sets = {held: {"ade": float(np.mean([r["ade"] for r in v["runs"]])),
                   "fde": float(np.mean([r["fde"] for r in v["runs"]])),
                   "seeds": [r["seed"] for r in v["runs"]], "cv": v["cv"]} for held, v in res["sets"].items()}
    return {"sets": sets, "recipe": res["prefix"].strip("-"), "shrink": res["shrink"],
            "measured_with": "experiments/lodo_eval.py: exported ONNX files through Predictor, one call per scene"}


def _robust_lodo_metrics(res: dict) -> dict:
    """Per held-out set and noise sigma: the mean ADE / FDE over seeds, the best baseline's name and figures, and
    last-step CV's."""
    sets = {}
    for held, entry in res["sets"].items():
        sets[held] = {"samples": entry["samples"], "sigma": {}}
        for sigma, cell in entry["sigma"].items():
            best = cell["baselines"][cell["best"]]
            sets[held]["sigma"][sigma] = {
                "ade": float(np.mean([r["ade"] for r in cell["runs"]])),
                "fde": float(np.mean([r["fde"] for r in cell["runs"]])),
                "seeds": [r["seed"] for r in cell["runs"]],
                "best_baseline": {"name": cell["best"], "ade": best["ade"], "fde": best["fde"]},
                "cv": cell["baselines"]["cv1"]}
    return {"sets": sets, "recipe": res["prefix"].strip("-"), "sigmas": res["sigmas"], "noise_seed": 0,
            "measured_with": "experiments/robust_lodo.py table: exported ONNX files through Predictor, one call per "
                             "scene, seeded Gaussian noise of sigma on the observed positions"}


def bundle(source: Path, name: str, models_dir: Path = MODELS_DIR, lodo: Optional[Path] = None,
           checkpoint: Optional[Path] = None) -> Path:
    source = Path(source)
    proto = onnx.load(str(source))
    spec = dataclasses.replace(ModelSpec.from_metadata({p.key: p.value for p in proto.metadata_props}, str(source)),
                               name=name)
    if lodo is not None:  # a general model's record of transfer, beside its test split's figures (if it has one)
        spec = dataclasses.replace(spec, metrics={**spec.metrics, "lodo": lodo_metrics(lodo)})
    target = Path(models_dir) / f"{name}.onnx"
    checkpoint = source.parent / "best.pt" if checkpoint is None else Path(checkpoint)
    if not checkpoint.exists():
        onnx.save(attach_card(proto, spec), str(target))
        Predictor(target)
        return target
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    config = exported_config(PishguConfig(**state["config"]), **export_settings(spec.train_command))
    model = Pishgu(config)
    model.load_state_dict(state["model"])
    with tempfile.TemporaryDirectory() as tmp:
        rebuilt, trained = Path(tmp) / target.name, Path(tmp) / "trained.onnx"
        export(model.eval(), graph_card(config, spec), rebuilt)
        onnx.save(attach_card(proto, graph_card(config, spec)), str(trained))  # older runs' cards lack the facts
        old, new = Predictor(trained), Predictor(rebuilt)

        for frame in synthetic_frames(model_domain(new.spec), [1, 7, 158], np.random.default_rng(0)):
            a, b = old.predict(frame), new.predict(frame)
            if np.abs(a - b).max() > AGREE * max(1.0, float(np.abs(a).max())):
                raise AssertionError(f"{name}: the rebuilt graph differs from {source} by {np.abs(a - b).max():.2e}")
        target.write_bytes(rebuilt.read_bytes())
    Predictor(target)  # loads, and follows the contract
    return target


def add_cli(sub) -> None:
    parser = sub.add_parser("bundle", help="copy a trained model into pishgu_edge/models/ under a name")
    parser.add_argument("source", type=Path, help="an exported .onnx file (a run folder's <name>.onnx)")
    parser.add_argument("name", help="the bundled name (file stem and card name)")
    parser.add_argument("--models-dir", type=Path, default=MODELS_DIR)
    parser.add_argument("--lodo", type=Path, help="experiments/lodo_eval.py or robust_lodo.py table --json output: the "
                        "card's held-out record")
    parser.add_argument("--checkpoint", type=Path, help="the weights to rebuild from (default: best.pt beside SOURCE; "
                        "export/weights/NAME.pt for the bundled own models)")
    parser.set_defaults(func=lambda args: print(bundle(args.source, args.name, args.models_dir, args.lodo,
                                                       args.checkpoint)) or 0)
