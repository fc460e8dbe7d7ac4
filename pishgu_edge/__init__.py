"""pishgu-edge: real-time path prediction (Pishgu, ICCPS 2023) on edge CPUs with numpy + onnxruntime."""
from .card import ModelSpec
from .domains import DOMAINS, Domain, get_domain
from .errors import DataError, InputError, ModelError, PishguError
from .predictor import Predictor, list_models, load

__version__ = "0.1.0"
__all__ = ["Predictor", "load", "list_models", "ModelSpec", "Domain", "DOMAINS", "get_domain",
           "PishguError", "InputError", "ModelError", "DataError", "__version__"]
