"""Scene windows from data files: the one construction of training (``export``), ``pishgu-edge eval`` and the
experiments, so that every part of the project counts samples the same way.

* Social-GAN text (ETH/UCY) -> :func:`sgan_windows` (the Social-GAN loader's construction, see there).
* NGSIM US-101 as converted by CommonRoad (one CSV, 27 scenarios) -> :func:`us101_windows`.
* NGSIM urban-arterial vehicle CSVs (``scenario,frame,id,x,y``, one file per scene) -> :func:`vehicle_windows`
  (the US-101 window rule).

:func:`load_windows` picks the construction by the data's format (`pishgu_edge.formats.detect_kind`). The
samples of one scene are contiguous in a :class:`~pishgu_edge.windows.Windows`, scenes in reading order.
"""
from __future__ import annotations

from typing import Callable, Optional, Tuple, Union

import numpy as np

from .domains import Domain, get_domain
from .errors import DataError
from .formats import LABELLED_KINDS, check_rate_units, default_domain, detect_kind, files_of
from .readers import PathLike, ScenarioRows, TrackRows, check_duplicates, read_sgan, read_us101, read_vehicle_csv
from .windows import Windows, concat_windows, index_ranges

__all__ = ["Windows", "concat_windows", "windows_from_rows", "sgan_windows", "us101_windows", "vehicle_windows",
           "load_windows", "US101_SPLITS", "US101_VAL", "US101_TEST", "us101_split_of"]


def _window_core(fidx: np.ndarray, track: np.ndarray, xy: np.ndarray, length: int, stride: int,
                 min_subjects: int):
    """Windows over integer frame indices ``fidx`` (consecutive = differ by 1).

    A window starts at every index ``s`` with ``s % stride == 0``; a track is a subject of it when
    it has a row at every index ``s .. s+length-1``; a window is kept when it has at least
    ``min_subjects`` subjects. Returns (starts (S,), scene sizes (S,), track (N,), xy (N, length, 2))
    with subjects of one window contiguous and ordered by track id. Rows must be unique per
    (track, fidx).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
             np.zeros((0, length, 2), np.float64))
    if fidx.size == 0:
        return empty
    order = np.lexsort((fidx, track))
    f, t = fidx[order], track[order]
    # runs of rows with the same track at consecutive frame indices
    brk = np.flatnonzero((t[1:] != t[:-1]) | (f[1:] != f[:-1] + 1)) + 1
    run_row = np.concatenate([[0], brk]).astype(np.int64)
    run_len = np.diff(np.concatenate([run_row, [f.size]])).astype(np.int64)
    run_f0 = f[run_row]
    # first aligned start >= run_f0, last possible start = run_f0 + run_len - length
    first = -(-run_f0 // stride) * stride
    last = run_f0 + run_len - length
    n_starts = np.where(last >= first, (last - first) // stride + 1, 0)
    keep = n_starts > 0
    if not keep.any():
        return empty
    run_row, run_f0, first, n_starts = run_row[keep], run_f0[keep], first[keep], n_starts[keep]
    k = index_ranges(np.zeros(n_starts.size, np.int64), n_starts)  # 0..n-1 within each run
    start = np.repeat(first, n_starts) + k * stride
    row0 = np.repeat(run_row, n_starts) + (start - np.repeat(run_f0, n_starts))
    tid = t[row0]
    o = np.lexsort((tid, start))
    start, row0, tid = start[o], row0[o], tid[o]
    uniq, first_i, counts = np.unique(start, return_index=True, return_counts=True)
    ok = counts >= min_subjects
    sel = index_ranges(first_i[ok], counts[ok])
    rows = order[row0[sel][:, None] + np.arange(length)]
    return uniq[ok], counts[ok], tid[sel], xy[rows]


def _make_windows(parts, t_in: int, t_out: int) -> Windows:
    """parts: iterable of (source, scene first frames (S,), sizes (S,), track (N,), xy (N, L, 2))."""
    obs, fut, track, sizes, sources, frames = [], [], [], [], [], []
    for source, first_frames, counts, tid, xy in parts:
        if counts.size == 0:
            continue
        xy = xy.astype(np.float32)
        obs.append(xy[:, :t_in])
        fut.append(xy[:, t_in:])
        track.append(tid)
        sizes.append(counts)
        frames.append(first_frames)
        sources.extend([source] * counts.size)
    if not sizes:
        return Windows.empty(t_in, t_out)
    sz = np.concatenate(sizes).astype(np.int64)
    return Windows(
        obs=np.ascontiguousarray(np.concatenate(obs)), fut=np.ascontiguousarray(np.concatenate(fut)),
        scene=np.repeat(np.arange(sz.size, dtype=np.int64), sz),
        scene_starts=np.concatenate([[0], np.cumsum(sz)]).astype(np.int64),
        track=np.concatenate(track).astype(np.int64), scene_source=tuple(sources),
        scene_frame=np.concatenate(frames).astype(np.int64))


def _check_horizons(t_in: int, t_out: int, stride: int, min_subjects: int) -> None:
    for name, v in (("t_in", t_in), ("t_out", t_out), ("stride", stride),
                    ("min_subjects", min_subjects)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise DataError(f"{name} must be a positive integer, got {v!r}")


def windows_from_rows(rows: TrackRows, t_in: int = 8, t_out: int = 12, stride: int = 1,
                      min_subjects: int = 2, decimals: Optional[int] = None) -> Windows:
    """Scene windows from per-row tracks, the Social-GAN way.

    Frames are the distinct frame ids of ``rows`` in sorted order (consecutive = neighbours in
    that order, never arithmetic on ids); windows of ``t_in + t_out`` consecutive frames start at
    every ``stride``-th of them from the first; a track is kept if it has a row in every frame of
    the window; a window is kept if it keeps at least ``min_subjects`` tracks (ordered by id).
    ``decimals`` rounds coordinates (Social-GAN: 4) before the float32 cast.
    """
    _check_horizons(t_in, t_out, stride, min_subjects)
    check_duplicates(rows)
    uniq_frames = np.unique(rows.frame)
    fidx = np.searchsorted(uniq_frames, rows.frame).astype(np.int64)
    xy = rows.xy if decimals is None else np.round(rows.xy, decimals)
    starts, counts, tid, wxy = _window_core(fidx, rows.track, xy, t_in + t_out, stride, min_subjects)
    return _make_windows([(rows.source, uniq_frames[starts], counts, tid, wxy)], t_in, t_out)


def sgan_windows(path: PathLike, t_in: int = 8, t_out: int = 12) -> Windows:
    """Windows of a Social-GAN text file, or of every ``*.txt`` of a folder in sorted name order.

    The paper's construction (Social-GAN's ``TrajectoryDataset``, skip 1, min_ped 1), per file:
    windows of ``t_in + t_out`` consecutive distinct frame ids (sorted), stride 1 frame; a
    pedestrian is kept only if present in all frames of the window; a window is kept only if it
    keeps more than one pedestrian; coordinates rounded to 4 decimals. Pedestrians of a window
    are ordered by id and form one scene.

    Social-GAN tests presence by a pedestrian's first and last frame in the window only (a gap
    inside would crash its loader); here a gap simply drops the pedestrian from that window. A
    pedestrian twice in one frame is a DataError. The standard ETH/UCY files have neither.
    """
    parts = []
    for f in files_of(path, ".txt", "Social-GAN"):
        rows = read_sgan(f)
        w = windows_from_rows(rows, t_in, t_out, stride=1, min_subjects=2, decimals=4)
        parts.append(w)
    return concat_windows(parts) if parts else Windows.empty(t_in, t_out)


# Split by scenario (never by window). Fixed lists, spread over the recording; every other
# scenario is train. With the default windows (15 -> 25 steps, stride 5) they hold 1208 test
# (19.7 %), 615 val (10.0 %) and 4313 train (70.3 %) of the 6,136 samples.
US101_TEST: Tuple[str, ...] = (
    "USA_US101-4_1_T-1", "USA_US101-10_1_T-1", "USA_US101-13_1_T-1", "USA_US101-21_1_T-1",
    "USA_US101-27_1_T-1",
)
US101_VAL: Tuple[str, ...] = (
    "USA_US101-6_1_T-1", "USA_US101-18_1_T-1", "USA_US101-25_1_T-1", "USA_US101-29_1_T-1",
)
US101_SPLITS = ("train", "val", "test", "all")


def us101_split_of(scenario: str) -> str:
    """'test', 'val' or 'train' for a scenario name (unknown scenarios are train)."""
    if scenario in US101_TEST:
        return "test"
    if scenario in US101_VAL:
        return "val"
    return "train"


def _scenario_parts(rows: ScenarioRows, length: int, stride: int, source: Optional[str] = None,
                    keep: Callable[[str], bool] = lambda name: True) -> list:
    """The vehicle window rule, per scenario (in sorted name order): windows of ``length``
    consecutive time steps (consecutive = step + 1, a missing step is a gap) starting at the
    scenario's first time step and every ``stride`` steps after; vehicles present at all steps of a
    window are its subjects (ordered by id); windows with >= 2 vehicles are kept. Parts for
    :func:`_make_windows`, named ``source`` (default: the scenario name)."""
    parts = []
    bounds = np.searchsorted(rows.scenario, np.arange(len(rows.scenarios) + 1))
    for i, name in enumerate(rows.scenarios):
        if not keep(name):
            continue
        sl = slice(int(bounds[i]), int(bounds[i + 1]))
        ts = rows.time_step[sl]
        t0 = int(ts.min())
        starts, counts, tid, wxy = _window_core(ts - t0, rows.obstacle[sl], rows.xy[sl], length, stride, 2)
        parts.append((name if source is None else source, starts + t0, counts, tid, wxy))
    return parts


def us101_windows(csv_path: PathLike, split: str = "all", t_in: int = 15, t_out: int = 25,
                  stride: int = 5) -> Windows:
    """Windows of the CommonRoad NGSIM US-101 CSV (10 Hz ``time_step``, metres).

    Per scenario (in sorted name order): windows of ``t_in + t_out`` consecutive time steps
    (consecutive = time_step + 1, a missing step is a gap) starting at the scenario's first time
    step and every ``stride`` steps after; vehicles present at all steps of a window are its
    subjects (ordered by obstacle_id); windows with >= 2 vehicles are kept. ``scene_source`` is the
    scenario name, ``scene_frame`` the window's first time step.

    ``split`` selects scenarios (names ``USA_US101-<k>_1_T-1``): "test" = :data:`US101_TEST`
    (k = 4, 10, 13, 21, 27), "val" = :data:`US101_VAL` (k = 6, 18, 25, 29), "train" = the other
    18, "all" = all 27. With the default horizons and stride that is 4313 train / 615 val /
    1208 test of 6,136 samples (70.3 / 10.0 / 19.7 %).
    """
    if split not in US101_SPLITS:
        raise DataError(f"us101_windows: split must be one of {', '.join(US101_SPLITS)}, got {split!r}")
    _check_horizons(t_in, t_out, stride, 1)
    rows = read_us101(csv_path)
    parts = _scenario_parts(rows, t_in + t_out, stride,
                            keep=lambda name: split == "all" or us101_split_of(name) == split)
    return _make_windows(parts, t_in, t_out)


def vehicle_windows(path: PathLike, t_in: int = 15, t_out: int = 25, stride: int = 5) -> Windows:
    """Windows of a vehicle CSV (:func:`read_vehicle_csv`) or of every ``*.csv`` of a folder (sorted by
    name), by the rule of :func:`us101_windows` (per scenario, stride 5 from its first frame, every
    vehicle present in all ``t_in + t_out`` frames, >= 2 vehicles). ``scene_source`` is the file."""
    _check_horizons(t_in, t_out, stride, 1)
    parts = []
    for f in files_of(path, ".csv", "vehicle CSV"):
        parts.extend(_scenario_parts(read_vehicle_csv(f), t_in + t_out, stride, source=str(f)))
    return _make_windows(parts, t_in, t_out)


def load_windows(path: PathLike, domain: Optional[Union[Domain, str]] = None,
                 split: str = "test", check: bool = True) -> Windows:
    """Windows of ``path`` for ``domain`` (a Domain or its name; default :func:`default_domain`).

    Social-GAN text file or folder -> :func:`sgan_windows` with the domain's T_in / T_out;
    US-101 CSV -> :func:`us101_windows` with the domain's T_in / T_out, stride 5 and ``split``
    (default "test"; "all" for every scenario); vehicle CSV or folder of them ->
    :func:`vehicle_windows`. ``split`` is ignored for all but the US-101 CSV (the folder is the
    split). ``check``: DataError when the data's rate or units (:data:`KIND_RATES`) differ from the
    domain's (:func:`check_rate_units`); False builds the windows anyway.
    """
    kind = detect_kind(path, LABELLED_KINDS)  # tracker output (MOT) has no ground truth at a model's rate
    if domain is None:
        domain = default_domain(path)
    elif isinstance(domain, str):
        domain = get_domain(domain)
    if check:
        check_rate_units(path, kind, domain)
    if kind == "us101":
        return us101_windows(path, split=split, t_in=domain.t_in, t_out=domain.t_out)
    if kind == "vehicle":
        return vehicle_windows(path, t_in=domain.t_in, t_out=domain.t_out)
    return sgan_windows(path, t_in=domain.t_in, t_out=domain.t_out)
