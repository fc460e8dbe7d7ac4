"""Bundled models: names -> files, each domain's default, and reading a model's card."""
import os
from pathlib import Path
from typing import Dict, List, Union

from .domains import DOMAINS
from .errors import ModelError

MODELS_DIR = Path(__file__).resolve().parent / "models"
PAPER_SUFFIX = "-paper"
PathLike = Union[str, "os.PathLike[str]"]


def bundled_models() -> Dict[str, Path]:
    """Every bundled model by name (file stem), sorted."""
    return {p.stem: p for p in sorted(MODELS_DIR.glob("*.onnx"))}


def default_model(domain: str) -> str:
    """A domain's default: the project's own model when bundled, else the authors'."""
    models = bundled_models()
    if domain in models:
        return domain
    if domain + PAPER_SUFFIX in models:
        return domain + PAPER_SUFFIX
    raise ModelError(f"no bundled model for domain {domain!r}; bundled: {sorted(models)}")


def resolve(model: PathLike) -> Path:
    """A bundled model name, a domain name or a path to an .onnx file -> the file."""
    if isinstance(model, os.PathLike):
        model = os.fspath(model)
    if not isinstance(model, str) or not model:
        raise ModelError(f"model must be a bundled name or a path to an .onnx file, got {model!r}")
    models = bundled_models()
    if model in models:
        return models[model]
    if model in DOMAINS:
        return models[default_model(model)]
    path = Path(model).expanduser()
    if path.suffix == ".onnx" or os.sep in model or path.exists():
        if not path.is_file():
            raise ModelError(f"model file {str(path)!r} does not exist")
        return path
    names: List[str] = sorted(set(models) | {d for d in DOMAINS if d in models or d + PAPER_SUFFIX in models})
    raise ModelError(f"unknown model {model!r}: expected a path to an .onnx file or one of {names}")
