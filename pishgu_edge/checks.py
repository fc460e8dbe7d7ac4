"""Input checks shared by the entry points (one contract, one wording)."""
from typing import Any

import numpy as np

from .errors import InputError
from .tracks import COORD_LIMIT


def check_real_positions(positions: Any, name: str = "positions") -> None:
    """InputError unless `positions` holds real numbers within +-COORD_LIMIT (the streams' and readers' bound).

    Refused: any bool element (``True`` inside a float list would silently become 1.0), complex numbers,
    and finite values beyond +-COORD_LIMIT (NaN/inf are left to the caller's finiteness check, which names
    the subject). An ndarray costs a dtype test and one reduction; nested sequences are also walked for
    bools, since numpy turns mixed ``[True, 0.5]`` into floats.
    """
    if isinstance(positions, np.ndarray):
        array = positions
    else:
        if _holds_bool(positions):
            raise InputError(f"{name} must be real numbers (int or float), got a bool")
        try:
            array = np.asarray(positions)
        except Exception:  # ragged and the like: the caller's own conversion reports it
            return
    if array.dtype.kind == "b" or array.dtype.kind == "c":
        raise InputError(f"{name} must be real numbers (int or float), got dtype {array.dtype}")
    if array.dtype.kind not in "iuf" or not array.size:
        return
    if array.max() > COORD_LIMIT or array.min() < -COORD_LIMIT:  # two reductions, no temporaries; NaN passes
        with np.errstate(invalid="ignore"):
            at = np.unravel_index(int(np.argmax(np.abs(array.astype(np.float64)) > COORD_LIMIT)), array.shape)
        raise InputError(f"{name} holds {float(array[at]):g} at index {list(map(int, at))}; coordinates must lie "
                         f"within +-{COORD_LIMIT:g}")


def _holds_bool(value: Any) -> bool:
    """Whether a (nested) list or tuple holds a Python or numpy bool anywhere."""
    if isinstance(value, (bool, np.bool_)):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind == "b"
    if isinstance(value, (list, tuple)):
        return any(_holds_bool(v) for v in value)
    return False
