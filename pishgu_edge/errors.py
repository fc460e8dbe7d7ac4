"""Errors a caller can cause. All derive from ``PishguError``, itself a ``ValueError``."""


class PishguError(ValueError):
    """Base class: the caller gave something the runtime cannot use."""


class InputError(PishguError):
    """Positions, detections or timestamps that are malformed (shape, dtype, NaN, order)."""


class ModelError(PishguError):
    """A model name or file that cannot be loaded or does not follow the ONNX contract."""


class DataError(PishguError):
    """A data file (Social-GAN text, MOT tracker output, US-101 CSV) that cannot be read."""


def show(obj: object, limit: int = 60) -> str:
    """repr() for error messages: never raises, never floods."""
    try:
        text = repr(obj)
    except Exception:  # a hostile __repr__ must not hide the real error
        text = "<%s object>" % type(obj).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
