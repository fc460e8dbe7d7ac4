"""The `pishgu-edge` command: info | predict | eval | bench."""
import argparse
import json
import math
import sys
from typing import List, Optional

from . import __version__
from .errors import PishguError


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _info(args: argparse.Namespace) -> int:
    from .domains import DOMAINS
    from .predictor import list_models
    from .registry import MODELS_DIR, default_model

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pishgu-edge", description=__doc__)
    parser.add_argument("--version", action="version", version=f"pishgu-edge {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="list the bundled models and their cards")
    info.add_argument("--json", action="store_true", help="print the cards as JSON")
    info.add_argument("-v", "--verbose", action="store_true", help="print every card field")
    info.set_defaults(func=_info)
    for module in _command_modules():
        module.add_cli(sub)
    return parser


def _command_modules():
    # Imported here, not at the top: they import this module's argument types.
    from . import bench, evaluate, predict_cli

    return [predict_cli, evaluate, bench]


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PishguError as e:
        print(f"pishgu-edge {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
