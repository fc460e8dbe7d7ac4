"""The one way the commands get matplotlib (an optional dependency: ``pip install 'pishgu-edge[plot]'``)."""
from ..errors import PishguError


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend; PishguError when matplotlib is not
    installed. Call it before long work, so that ``--plot`` fails early."""
    try:
        import matplotlib  # optional: only --plot needs it
    except ImportError:
        raise PishguError("--plot needs matplotlib, an optional dependency: pip install matplotlib") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
