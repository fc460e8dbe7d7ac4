"""Argument types and options shared by the subcommands."""
import argparse
import math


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


def add_threads(parser: argparse.ArgumentParser) -> None:
    """The ``--threads N`` option of every subcommand that runs a model (a usage error unless N >= 1)."""
    parser.add_argument("--threads", type=positive_int, default=1, metavar="N",
                        help="cores one prediction may use (default 1): row blocks of large frames on fully "
                             "connected models, onnxruntime intra-op threads otherwise")


def speed(text: str) -> float:
    """argparse type: a speed > 0, or ``inf`` (no bound)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'inf', got {text!r}") from None
    if not value > 0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected a positive number or 'inf', got {text!r}")
    return value


def add_max_speed(parser: argparse.ArgumentParser) -> None:
    """``--max-speed V``: the fastest plausible subject, in model units per second."""
    parser.add_argument("--max-speed", type=speed, default=None, metavar="V",
                        help="fastest plausible subject in the model's units per second (default: by the model's "
                             "kind, 15 m/s pedestrians, 100 m/s vehicles); 'inf' turns the check off")
