"""Which format data is in, from its content; each format's rate and units; the files a folder holds."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from .domains import ETH_UCY_SPLITS, Domain, get_domain
from .errors import DataError
from .readers import US101_COLUMNS, VEHICLE_COLUMNS, PathLike

__all__ = ["KINDS", "KIND_NAMES", "KIND_LAYOUTS", "KIND_RATES", "LABELLED_KINDS", "TRACK_KINDS", "detect_kind",
           "default_domain", "check_rate_units", "data_files", "files_of", "FOLDER_SUFFIX"]

US101_FPS = 10.0  # time_step is 0.1 s
VEHICLE_FPS = 10.0  # frame is 0.1 s
#: What :func:`detect_kind` tells apart, and each kind's name and layout for messages.
KINDS = ("sgan", "mot", "us101", "vehicle")
KIND_NAMES = {"sgan": "Social-GAN text", "mot": "MOTChallenge tracker output", "us101": "the US-101 CSV",
              "vehicle": "a vehicle CSV"}
KIND_LAYOUTS = {"sgan": "Social-GAN text 'frame id x y'",
                "mot": "MOTChallenge 'frame, id, left, top, width, height, ...'",
                "us101": "a US-101 CSV with header " + ", ".join(US101_COLUMNS),
                "vehicle": "a vehicle CSV with header " + ", ".join(VEHICLE_COLUMNS)}
#: Each kind's sampling rate (Hz; None: the tracker's camera rate) and units, for checking data
#: against a model's card: the Social-GAN files of ../shared (ETH/UCY and the extra pedestrian sets)
#: are 2.5 FPS metres, the vehicle CSVs 10 Hz metres, MOT tracker output pixels.
KIND_RATES: Dict[str, Tuple[Optional[float], str]] = {"sgan": (2.5, "m"), "mot": (None, "px"),
                                                     "us101": (US101_FPS, "m"), "vehicle": (VEHICLE_FPS, "m")}
#: Data with ground truth at a model's rate (eval, training) and tracker output (predict).
LABELLED_KINDS = ("sgan", "us101", "vehicle")
TRACK_KINDS = ("mot", "sgan")
_SNIFF_BYTES = 1 << 16  # the sniffer reads at most this much of a line


def _first_line(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            for _ in range(1000):  # blank lines before the first row
                raw = fh.readline(_SNIFF_BYTES)
                if not raw:
                    break
                text = raw.decode("utf-8", errors="replace").lstrip("\ufeff").strip()
                if text:
                    return text
    except OSError as e:
        raise DataError(f"{path}: cannot open: {e.strerror or e}") from None
    return ""


def _numbers(fields: Sequence[str]) -> bool:
    try:
        for v in fields:
            float(v)
    except ValueError:
        return False
    return True


def _folder_kind(p: Path) -> str:
    """'sgan' for a folder of *.txt files, 'vehicle' for one of vehicle *.csv files."""
    txt = [q for q in sorted(p.iterdir()) if q.suffix == ".txt" and q.is_file()]
    csvs = [q for q in sorted(p.iterdir()) if q.suffix == ".csv" and q.is_file()]
    if txt and csvs:
        raise DataError(f"{p}: folder holds both *.txt and *.csv files; expected one kind of data "
                        "(Social-GAN *.txt or vehicle *.csv)")
    if txt:
        return "sgan"
    if csvs:
        kind = _file_kind(csvs[0], [])
        if kind != "vehicle":
            raise DataError(f"{csvs[0]}: looks like {KIND_NAMES[kind]}; a folder of CSV files must hold "
                            f"{KIND_LAYOUTS['vehicle']}")
        return kind
    raise DataError(f"{p}: folder holds no *.txt Social-GAN files and no *.csv vehicle files")


def _file_kind(p: Path, expect: Sequence[str]) -> str:
    wanted = " or ".join(KIND_LAYOUTS[k] for k in expect or KINDS)
    first = _first_line(p)
    if not first:
        raise DataError(f"{p}: empty file; expected {wanted}")
    fields = [s.strip() for s in first.split(",")]
    ws = first.split()
    if all(c in fields for c in ("scenario", "obstacle_id", "time_step")):
        return "us101"
    if all(c in fields for c in VEHICLE_COLUMNS):
        return "vehicle"
    if len(fields) >= 6 and _numbers(fields[:6]):
        return "mot"
    if len(ws) == 4 and "," not in first and _numbers(ws):
        return "sgan"
    raise DataError(f"{p}:1: unknown format; expected {wanted}, got {first[:80]!r}")


def detect_kind(path: PathLike, expect: Sequence[str] = KINDS) -> str:
    """The kind of data at ``path``, from its content: 'sgan' (a Social-GAN text file, or a folder
    of them), 'mot' (MOTChallenge tracker output: >= 6 comma-separated numbers), 'us101' (the
    CommonRoad US-101 CSV, by its header) or 'vehicle' (a vehicle CSV, by its header, or a folder
    of them). The one format sniffer of ``eval``, ``predict`` and :func:`load_windows`. A UTF-8
    byte order mark is ignored. DataError for a missing or empty file, an unknown format, or a kind
    not in ``expect`` (the kinds the caller can use, e.g. :data:`LABELLED_KINDS`)."""
    p = Path(path)
    wanted = " or ".join(KIND_LAYOUTS[k] for k in expect)
    if p.is_dir():
        kind, where = _folder_kind(p), f"{p}"
    elif p.is_file():
        kind, where = _file_kind(p, expect), f"{p}:1"
    elif p.exists():
        raise DataError(f"{p}: not a regular file or folder; expected {wanted}")
    else:
        raise DataError(f"{p}: no such file or folder")
    if kind not in expect:
        raise DataError(f"{where}: looks like {KIND_NAMES[kind]}; expected {wanted}")
    return kind


def default_domain(path: PathLike) -> Domain:
    """The domain data at ``path`` belongs to when no model says otherwise: 'us101' for the US-101
    CSV, 'vehicle' for vehicle CSVs; for Social-GAN text the ETH/UCY split named in the path (e.g.
    ``eth_ucy/zara1/test``), else 'eth' (all pedestrian domains share 8 -> 12 at 2.5 FPS)."""
    kind = detect_kind(path, LABELLED_KINDS)
    if kind in ("us101", "vehicle"):
        return get_domain(kind)
    for part in reversed(Path(path).resolve().parts):
        if part in ETH_UCY_SPLITS:
            return get_domain(part)
    return get_domain("eth")


def check_rate_units(path: PathLike, kind: str, domain: Domain) -> None:
    """DataError when data of ``kind`` (its :data:`KIND_RATES`) cannot match ``domain``'s rate and
    units: windows of 2.5 FPS data scored by a 10 Hz model span four times the time it assumes,
    metres scored in pixels mean nothing."""
    fps, units = KIND_RATES[kind]
    if (fps is not None and fps != domain.fps) or units != domain.units:
        rate = "the camera's rate" if fps is None else f"{fps:g} Hz"
        raise DataError(f"{path}: {KIND_NAMES[kind]} is sampled at {rate} in {units}; {domain.name!r} expects "
                        f"{domain.fps:g} Hz in {domain.units}, so its windows would not match the model's card "
                        "(eval --allow-mismatch, or load_windows(check=False), scores it anyway)")


#: The file suffix of each kind that comes as a folder of files.
FOLDER_SUFFIX = {"sgan": ".txt", "vehicle": ".csv"}


def data_files(path: PathLike, kind: str) -> List[Path]:
    """The files a reader of ``kind`` ('sgan' or 'vehicle') takes from ``path``: ``[path]`` for a file,
    the folder's ``*.txt`` / ``*.csv`` files in sorted name order for a folder (DataError for none)."""
    return files_of(path, FOLDER_SUFFIX[kind], KIND_NAMES[kind])


def files_of(path: PathLike, suffix: str, what: str) -> List[Path]:
    """``[path]`` for a file, the regular ``*<suffix>`` files of a folder in sorted name order."""
    p = Path(path)
    if p.is_dir():
        files = sorted(q for q in p.iterdir() if q.suffix == suffix and q.is_file())
        if not files:
            raise DataError(f"{p}: folder holds no *{suffix} {what} files")
        return files
    if p.is_file():
        return [p]
    if p.exists():
        raise DataError(f"{p}: not a regular file or folder")
    raise DataError(f"{p}: no such file or folder")
