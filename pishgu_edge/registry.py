"""Bundled models: names -> files, each domain's default, and reading a model's card."""
import os
import stat
from pathlib import Path
from typing import Dict, List, Union

from .domains import DOMAINS
from .errors import ModelError

MODELS_DIR = Path(__file__).resolve().parent / "models"
#: A single-file ONNX model is one protobuf message, and protobuf caps those at 2 GiB: anything larger
#: cannot be a valid model (external-data models, which could be larger, are not supported).
MAX_MODEL_BYTES = 2 ** 31
PAPER_SUFFIX = "-paper"
PathLike = Union[str, "os.PathLike[str]"]


def bundled_models() -> Dict[str, Path]:
    """Every bundled model by name (file stem), sorted."""
    return {p.stem: p for p in sorted(MODELS_DIR.glob("*.onnx"))}


# Where a domain's default is not the model of its own name: the best general model first. The
# authors' NGSIM weights only work in their CS-LSTM frame, so `ngsim` means our vehicle models too
# (`ngsim-paper` by name). `us101` keeps its own model: on US-101's clean test scenarios it beats the
# general `vehicle` model, which is the one to use behind a tracker or on another road (README).
PREFERRED = {"ngsim": ("vehicle", "us101"), "us101": ("us101",), "vehicle": ("vehicle", "us101"),
             "pedestrian": ("pedestrian",)}


def default_model(domain: str) -> str:
    """A domain's default: its preferred bundled model, else the project's own, else the authors'."""
    models = bundled_models()
    for name in PREFERRED.get(domain, ()) + (domain, domain + PAPER_SUFFIX):
        if name in models:
            return name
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
        _check_kind(path)
        return path
    names: List[str] = sorted(set(models) | {d for d in DOMAINS if d in models or d + PAPER_SUFFIX in models})
    raise ModelError(f"unknown model {model!r}: expected a path to an .onnx file or one of {names}")


def _check_kind(path: Path) -> None:
    where = f"model file {str(path)!r}"
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ModelError(f"{where} does not exist") from None
    except OSError as e:
        raise ModelError(f"{where} cannot be read: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ModelError(f"{where} is a directory; expected an .onnx file")
    if not stat.S_ISREG(st.st_mode):
        raise ModelError(f"{where} is not a regular file (a device, pipe or socket); expected an .onnx file")


def read_model(path: PathLike) -> bytes:
    """The bytes of a model file, after checking what it is: ModelError (naming the file) for a missing
    file, a directory, a device or pipe, an empty file, or one over :data:`MAX_MODEL_BYTES` (which cannot
    be a valid single-file ONNX model), all before reading it; never more than the limit is read."""
    path = Path(path)
    where = f"model file {str(path)!r}"
    _check_kind(path)
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size  # the file opened, not what the name pointed to before
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise ModelError(f"{where} is not a regular file; expected an .onnx file")
            if size > MAX_MODEL_BYTES:
                raise ModelError(f"{where} is {size:,} bytes; a single-file ONNX model is at most "
                                 f"{MAX_MODEL_BYTES:,} bytes (the protobuf limit), so this is no valid model")
            if size == 0:
                raise ModelError(f"{where} is empty; expected an .onnx file")
            data = fh.read(MAX_MODEL_BYTES + 1)
    except OSError as e:
        raise ModelError(f"{where} cannot be read: {e.strerror or e}") from None
    except MemoryError:
        raise ModelError(f"{where}: not enough memory to read its {size:,} bytes") from None
    if len(data) > MAX_MODEL_BYTES:
        raise ModelError(f"{where} grew beyond {MAX_MODEL_BYTES:,} bytes while being read; no valid model")
    return data
