"""The `pishgu-edge` command: info | predict | eval | bench."""
import argparse
import sys
from typing import List, Optional

from .. import __version__
from ..errors import PishguError
from . import bench, eval, info, predict, serve

__all__ = ["build_parser", "main"]

COMMANDS = (info, predict, eval, bench, serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pishgu-edge", description=__doc__)
    parser.add_argument("--version", action="version", version=f"pishgu-edge {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_cli(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PishguError as e:
        print(f"pishgu-edge {args.command}: error: {e}", file=sys.stderr)
        return 2
