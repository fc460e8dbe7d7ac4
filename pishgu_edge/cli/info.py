"""``pishgu-edge info``: the bundled models and their cards."""
import argparse
import json

from .. import __version__
from ..domains import DOMAINS
from ..errors import PishguError
from ..predictor import list_models
from ..registry import MODELS_DIR, default_model


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``info`` on an argparse subparsers object."""
    p = subparsers.add_parser("info", help="list the bundled models and their cards")
    p.add_argument("--json", action="store_true", help="print the cards as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="print every card field")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    specs = list_models()
    if args.json:
        print(json.dumps({name: dict(vars(spec)) for name, spec in specs.items()}, indent=2, default=str))
        return 0
    print(f"pishgu-edge {__version__}: {len(specs)} bundled models in {MODELS_DIR}")
    for spec in specs.values():
        test = spec.metrics.get("test", {}) if isinstance(spec.metrics, dict) else {}
        score = f"  test ADE/FDE {test['ade']:.3f}/{test['fde']:.3f} {spec.units}" if "ade" in test else ""
        print(f"  {spec.summary()}{score}")
        if args.verbose:
            for key in ("coordinates", "source", "licence", "data", "split", "train_command", "notes"):
                if getattr(spec, key):
                    print(f"      {key}: {getattr(spec, key)}")
    defaults = []
    for domain in DOMAINS:
        try:
            defaults.append(f"{domain} -> {default_model(domain)}")
        except PishguError:
            pass
    print("domain defaults: " + ", ".join(defaults))
    return 0
