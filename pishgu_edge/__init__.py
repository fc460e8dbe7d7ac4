"""pishgu-edge: real-time path prediction (Pishgu, ICCPS 2023) on edge CPUs with numpy + onnxruntime.

``Predictor``, ``load`` and ``list_models`` (the onnxruntime side) load on first access (PEP 562), so
that ``import pishgu_edge.metrics`` (or datasets, domains, card, errors, evaluate, tracks) stays
numpy-only.
"""
from typing import Any, List

from .card import ModelSpec
from .domains import DOMAINS, Domain, get_domain
from .errors import DataError, InputError, ModelError, PishguError

__version__ = "0.1.0"
__all__ = ["Predictor", "load", "list_models", "ModelSpec", "Domain", "DOMAINS", "get_domain",
           "PishguError", "InputError", "ModelError", "DataError", "__version__"]
_FROM_PREDICTOR = ("Predictor", "load", "list_models")


def __getattr__(name: str) -> Any:
    if name in _FROM_PREDICTOR:
        from . import predictor  # imports onnxruntime: only here, on first use

        return getattr(predictor, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_FROM_PREDICTOR))
