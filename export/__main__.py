"""`python -m export train | import-paper | bundle`: the training side's command line."""
import argparse
import sys

from . import bundle, paper, train


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m export", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    train.add_cli(sub)
    paper.add_cli(sub)
    bundle.add_cli(sub)
    args = parser.parse_args(argv)
    return args.func(args) or 0


if __name__ == "__main__":
    sys.exit(main())
