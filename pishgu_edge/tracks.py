"""Streaming layer: per-track histories at the model's frame rate, one prediction call per frame.

A tracker hands :class:`TrackStream` its detections frame by frame, at the camera's rate,
with tracks appearing, vanishing and skipping frames. The stream keeps, for every live
track, a bounded ring buffer of positions *resampled by time* onto the model's grid, and
on every update returns the predicted future of every track that is present in the
current model frame and has enough history -- all of them from ONE ``predict_fn`` call
(the Pishgu network is a GNN over all the subjects of a frame).

Semantics
---------
Grid
    One global grid for all tracks: ``g_k = origin + k / fps`` (``origin`` defaults to
    the first accepted timestamp). A shared grid puts every subject of a prediction at
    the same instant, as the model's graph assumes. A detection that falls within
    ``1e-4`` grid steps of a grid point counts as *on* it (float slack: ``k * 0.4`` is
    rarely exactly representable).
Resampling
    A track's sample at grid point ``g_k`` is the linear interpolation, in time, between
    its two detections around ``g_k`` (exactly the detection when one lies on ``g_k``).
    So a 30 FPS camera feeding a 2.5 FPS model is resampled by time, not by counting
    frames, and a track fed exactly on the grid gets exactly its detections as history.
Gaps
    Interpolation bridges gaps between consecutive detections of up to ``max_gap``
    seconds (missed frames, short occlusions). A longer gap *restarts* the track: its
    history is discarded and it is rebuilt from the new detection, under the same id.
Prediction instant
    Each update predicts at the last grid point ``g_K <= timestamp``. A track takes part
    when it has a sample at ``g_K`` (it was detected at or after ``g_K``, or across it)
    and at least ``min_history`` samples. Its window is its samples at
    ``g_{K-t_in+1} .. g_K``; the predicted points are at ``g_K + j / fps``, j = 1..t_out.
    Tracks missing from the current model frame are absent from the result (they rejoin
    once seen again within ``max_gap``). Consequence ("streaming equals batch"): a track
    fed on the grid step by step yields ``predict_fn`` of its last ``t_in`` positions.
    Between grid points the ready set rarely changes, so ``predict_fn`` runs only when it
    does (typically once per model frame: 2.5 times a second for a 2.5 FPS model fed at
    30 FPS); otherwise the previous, identical, result object is returned.
New tracks
    By default (``min_history=None`` -> ``t_in``) a track is predicted once it has a
    full ``t_in``-sample window. With ``min_history=m < t_in`` it is predicted from ``m``
    samples on, the window padded at the front: ``pad="velocity"`` extrapolates backwards
    at the mean velocity of the available samples (repeats the sample when ``m == 1``);
    ``pad="repeat"`` repeats the oldest sample (the subject "stood still" before).
    ``StreamResult.observed`` tells how many real samples each window holds.
Implausible jumps
    With ``max_speed`` (units per second; ``Predictor.stream`` passes the model's bound for its
    kind of subject: 15 m/s pedestrians, 100 m/s vehicles), a detection whose next grid sample
    would lie farther than ``max_speed / fps`` from the track's previous sample (or whose
    segment from the previous detection implies more than ``max_speed``) *restarts* that track,
    as a long gap does: a tracker's id switch or a 1 km glitch never enters a window, and the
    other tracks are predicted as usual. ``StreamResult.restarted`` names the tracks restarted so
    by that update, ``TrackStream.speed_restarts`` counts them all. Measured on the model's grid,
    the gate ignores detection jitter at high camera rates. When more than half of the (two or
    more) tracks measured at one update are too fast again right after such a restart, the input
    is in the wrong units or at the wrong rate rather than glitching: the update restarts them and
    raises ModelError ("accepted, no prediction"), as it does at every model step until the input
    is fixed. (One jump, or two tracks swapping ids once, never raises.)
Fresh results at the camera's rate (``retime=True``)
    By default a result holds predictions made at the last grid point, up to one model step
    (0.4 s at 2.5 Hz) old. With ``retime=True`` every update returns each track's last predicted
    path re-timed to the update's own timestamp: ``time`` is the timestamp, ``times`` are
    ``time + j / fps``, positions are interpolated linearly in time along the path from the
    track's last window sample through its predicted points (extrapolated along the last
    predicted step beyond the horizon). Tracks missing from the current model frame (occluded)
    *coast* along their last prediction while their last detection is at most ``max_gap`` old;
    ``StreamResult.coasting`` marks them and ``StreamResult.age`` gives, per track, the seconds
    from the instant its prediction was made to ``time``. ``predict_fn`` still runs only when the
    ready set changes.
Eviction and bounds
    A track unseen for more than ``timeout`` seconds (default ``max_gap``: after that its
    history could not be continued anyway) is dropped on the next update, so memory
    depends on the tracks alive within ``timeout``, not on how many ids ever passed.
    ``max_tracks`` is a hard bound on live tracks: when new ids would exceed it, the
    least recently seen tracks *not in the current update* are dropped to make room; an
    update that alone holds more than ``max_tracks`` ids is rejected. Buffers grow by
    doubling up to what the live tracks need, never beyond ``max_tracks`` rows.
Errors
    Every input problem (timestamp not a finite real, not strictly after the previous
    accepted one, or more than 2**50 model steps from the origin; detections of the
    wrong type, shape or dtype; NaN/inf or absurd coordinates (``|x| > COORD_LIMIT``);
    unhashable, NaN or duplicate ids; more than ``max_tracks`` ids in one update)
    raises :class:`~pishgu_edge.errors.InputError` naming what was wrong and what was
    expected, and leaves the stream exactly as it was: everything is validated before
    anything is changed. A ``predict_fn`` that raises (any Exception, even an InputError
    of its own, e.g. a speed check), or returns the wrong shape or non-finite values,
    makes the update raise :class:`~pishgu_edge.errors.ModelError` (the original chained
    as ``__cause__``): the (valid) detections of that update are kept and the next update
    predicts afresh. So InputError always means "rejected, nothing changed" and
    ModelError "accepted, but no prediction". Accepted calls never return NaN.
Threads
    ``update``, ``update_arrays`` and the inspection methods are serialized by an
    internal lock, so one stream may be fed from several threads; ``predict_fn`` is
    called with the lock held (never concurrently from one stream) and must not call
    back into the stream. Timestamps must still increase in the order the calls take
    the lock; racing callers get InputError for out-of-order frames, never corruption.
"""
from __future__ import annotations

import math
import numbers
import threading
from typing import Any, Callable, Dict, Hashable, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .checks import COORD_LIMIT, check_ids, check_number, check_xy, detections_to_arrays
from .errors import InputError, ModelError, show

__all__ = ["TrackStream", "StreamResult", "COORD_LIMIT"]

_SNAP = 1e-4  # grid steps: a detection this close to a grid point counts as on it
_NO_SAMPLE = -(2 ** 62)  # _last_k of a track without samples (and of a free slot)
_MAX_STEPS = float(2 ** 50)  # |timestamp - origin| * fps beyond this is refused
_PADS = ("velocity", "repeat")

PredictFn = Callable[[np.ndarray], Any]


class StreamResult:
    """The predictions of one update: a small, read-only struct of arrays.

    Attributes
        time: the grid instant the windows end at (``g_K``, seconds, <= the update's
            timestamp).
        ids: tuple of the n predicted track ids, in no particular order.
        times: float64 ``(t_out,)``, the instants of the predicted points,
            ``time + j / fps`` for j = 1..t_out (shared by all tracks: one grid).
        positions: float32 ``(n, t_out, 2)``, read-only, row i for ``ids[i]``.
        observed: int64 ``(n,)``, real (not padded) samples in each window (``t_in``
            unless ``min_history < t_in``).
        coasting: bool ``(n,)``, True for a track missing from the current model frame whose
            last prediction is carried on (``retime=True`` only; all False otherwise).
        age: float64 ``(n,)``, seconds from the instant each track's prediction was made to
            ``time`` (0 unless ``retime=True``).
        restarted: tuple of the track ids this update restarted because a detection implied
            an implausible speed (``max_speed``); usually empty.

    Also a read-only mapping ``track_id -> positions (t_out, 2)``: ``len(r)``,
    ``id in r``, ``r[id]``, ``r.get(id)``, ``iter(r)`` (the ids), ``r.items()``.
    """

    __slots__ = ("time", "ids", "times", "positions", "observed", "coasting", "age", "restarted", "_index")

    def __init__(self, time: float, ids: Tuple[Hashable, ...], times: np.ndarray,
                 positions: np.ndarray, observed: np.ndarray, coasting: Optional[np.ndarray] = None,
                 age: Optional[np.ndarray] = None, restarted: Tuple[Hashable, ...] = ()) -> None:
        n = len(ids)
        coasting = np.zeros(n, dtype=bool) if coasting is None else coasting
        age = np.zeros(n) if age is None else age
        for name, value in (("time", time), ("ids", ids), ("times", times), ("positions", positions),
                            ("observed", observed), ("coasting", coasting), ("age", age),
                            ("restarted", restarted), ("_index", None)):
            object.__setattr__(self, name, value)
        for arr in (times, positions, observed, coasting, age):
            arr.setflags(write=False)  # (not .flags.writeable = ...: that drifts memory in numpy 2.x)

    def _with_restarted(self, restarted: Tuple[Hashable, ...]) -> "StreamResult":
        """The same predictions (shared, read-only arrays) naming this update's restarted tracks."""
        return StreamResult(self.time, self.ids, self.times, self.positions, self.observed, self.coasting,
                            self.age, restarted)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("StreamResult is read-only")

    def _lookup(self) -> Dict[Hashable, int]:
        index = self._index
        if index is None:
            index = {tid: i for i, tid in enumerate(self.ids)}
            object.__setattr__(self, "_index", index)
        return index

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self.ids)

    def __contains__(self, track_id: object) -> bool:
        try:
            return track_id in self._lookup()
        except TypeError:  # unhashable: certainly not an id
            return False

    def __getitem__(self, track_id: Hashable) -> np.ndarray:
        return self.positions[self._lookup()[track_id]]

    def get(self, track_id: Hashable, default: Any = None) -> Any:
        i = self._lookup().get(track_id) if track_id in self else None
        return default if i is None else self.positions[i]

    def items(self) -> Iterator[Tuple[Hashable, np.ndarray]]:
        return zip(self.ids, self.positions)

    def as_dict(self) -> Dict[Hashable, np.ndarray]:
        return dict(self.items())

    def __repr__(self) -> str:
        return "StreamResult(time=%r, n=%d, t_out=%d, coasting=%d, restarted=%d)" % (
            self.time, len(self.ids), self.times.shape[0], int(self.coasting.sum()), len(self.restarted))


class TrackStream:
    """Feed detections frame by frame; get one batched prediction per model frame.

    Args
        predict_fn: ``windows float32 (n, t_in, 2) -> (n, t_out, 2)`` absolute future
            positions at the model's rate (e.g. ``Predictor.predict``). Called with all
            ready tracks at once, n >= 1.
        t_in, t_out: the model's observed and predicted lengths (samples).
        fps: the model's frame rate (samples per second); grid period ``1 / fps``.
        max_gap: seconds; a gap between a track's detections up to this is interpolated,
            a longer one restarts the track. Default ``3 / fps`` (two missed model frames).
        timeout: seconds unseen after which a track is dropped. Default ``max_gap``.
        min_history: samples a track needs before it is predicted, 1..t_in. Default
            (None) ``t_in``: wait for a full window.
        pad: how a window shorter than t_in is completed: ``"velocity"`` (default;
            constant-velocity back-extrapolation) or ``"repeat"`` (oldest sample repeated).
        max_tracks: hard bound on live tracks (default 10000); see the module notes.
        origin: time of grid point 0 (seconds); default the first accepted timestamp.
        max_speed: units per second; a track whose detections imply more restarts (see
            "Implausible jumps" in the module notes). None or ``inf`` (default): no gate.
        retime: return every track's last prediction re-timed to each update's timestamp and
            coast occluded tracks (see "Fresh results at the camera's rate").

    Timestamps are seconds (any float clock: video time, ``time.monotonic()``, epoch).
    See the module docstring for the full semantics.
    """

    def __init__(self, predict_fn: PredictFn, t_in: int, t_out: int, fps: float, *,
                 max_gap: Optional[float] = None, timeout: Optional[float] = None,
                 min_history: Optional[int] = None, pad: str = "velocity",
                 max_tracks: int = 10000, origin: Optional[float] = None,
                 max_speed: Optional[float] = None, retime: bool = False) -> None:
        if not callable(predict_fn):
            raise InputError("predict_fn must be callable (windows (n, t_in, 2) -> (n, t_out, 2)), got %s"
                             % type(predict_fn).__name__)
        for name, value in (("t_in", t_in), ("t_out", t_out), ("max_tracks", max_tracks)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise InputError("%s must be a positive integer, got %s" % (name, show(value)))
        fps = check_number(fps, "fps")
        if fps <= 0:
            raise InputError("fps must be > 0 (the model's frame rate), got %r" % fps)
        max_gap = 3.0 / fps if max_gap is None else check_number(max_gap, "max_gap")
        if max_gap <= 0:
            raise InputError("max_gap must be > 0 seconds, got %r" % max_gap)
        timeout = max_gap if timeout is None else check_number(timeout, "timeout")
        if timeout <= 0:
            raise InputError("timeout must be > 0 seconds, got %r" % timeout)
        if min_history is None:
            min_history = t_in
        if isinstance(min_history, bool) or not isinstance(min_history, numbers.Integral) \
                or not 1 <= min_history <= t_in:
            raise InputError("min_history must be an integer in 1..t_in=%d, got %s" % (t_in, show(min_history)))
        if pad not in _PADS:
            raise InputError("pad must be one of %s, got %s" % (_PADS, show(pad)))
        if max_speed is not None:
            if isinstance(max_speed, (bool, np.bool_)) or not isinstance(max_speed, numbers.Real) \
                    or not float(max_speed) > 0:
                raise InputError("max_speed must be a number > 0 (units per second) or None, got %s"
                                 % show(max_speed))
            max_speed = float(max_speed)
        if not isinstance(retime, (bool, np.bool_)):
            raise InputError("retime must be True or False, got %s" % show(retime))
        self.max_speed = None if max_speed is None or max_speed == math.inf else max_speed
        self.retime = bool(retime)
        # the gate compares distances per grid step with this
        self._max_step = None if self.max_speed is None else self.max_speed / fps
        self._predict_fn = predict_fn
        self.t_in, self.t_out, self.fps = int(t_in), int(t_out), fps
        self.max_gap, self.timeout, self.max_tracks = max_gap, timeout, int(max_tracks)
        self.min_history, self.pad = int(min_history), pad
        self._origin_option = None if origin is None else check_number(origin, "origin")
        self._lock = threading.Lock()
        self._ring = np.arange(self.t_in)
        self._steps = np.arange(1, self.t_out + 1, dtype=np.float64)
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._origin: Optional[float] = self._origin_option
        self._last_t: Optional[float] = None
        self._ids: Dict[Hashable, int] = {}  # track id -> slot
        self._cap = 0
        self._slot_id: List[Any] = []
        self._free: List[int] = []
        self._last_u = np.zeros(0)  # grid units of the last detection; +inf when free
        self._last_p = np.zeros((0, 2))
        self._last_k = np.zeros(0, dtype=np.int64)  # grid index of the newest sample
        self._hlen = np.zeros(0, dtype=np.int64)  # contiguous samples ending at _last_k (<= t_in)
        self._jumped = np.zeros(0, dtype=bool)  # restarted by the speed gate, no plausible step since
        self._serial = np.zeros(0, dtype=np.int64)  # changes whenever a slot's history restarts
        self._hist = np.zeros((0, self.t_in, 2))  # ring: sample k at [k % t_in]
        self._next_serial = 0
        self._speed_restarts = 0
        # retime: each slot's last prediction (grid index, serial, observed, window end + path)
        self._pred_k = np.zeros(0, dtype=np.int64)
        self._pred_serial = np.zeros(0, dtype=np.int64)
        self._pred_obs = np.zeros(0, dtype=np.int64)
        self._pred_path = np.zeros((0, self.t_out + 1, 2))
        self._cache: Optional[Tuple[int, np.ndarray, StreamResult]] = None
        self._cache_ids: Optional[Tuple[np.ndarray, Tuple[Hashable, ...]]] = None

    def _grow(self, need: int) -> None:
        old = self._cap
        new = min(self.max_tracks, max(16, 2 * old, need))
        extra = new - old

        def pad(arr: np.ndarray, fill: Any) -> np.ndarray:
            more = np.full((extra,) + arr.shape[1:], fill, dtype=arr.dtype)
            return np.concatenate([arr, more])

        self._last_u = pad(self._last_u, np.inf)
        self._last_p = pad(self._last_p, 0.0)
        self._last_k = pad(self._last_k, _NO_SAMPLE)
        self._hlen = pad(self._hlen, 0)
        self._jumped = pad(self._jumped, False)
        self._serial = pad(self._serial, -1)
        self._hist = pad(self._hist, 0.0)
        if self.retime:
            self._pred_k = pad(self._pred_k, _NO_SAMPLE)
            self._pred_serial = pad(self._pred_serial, -1)
            self._pred_obs = pad(self._pred_obs, 0)
            self._pred_path = pad(self._pred_path, 0.0)
        self._slot_id.extend([None] * extra)
        self._free.extend(range(new - 1, old - 1, -1))  # pop() hands out low slots first
        self._cap = new

    def _evict(self, slots: Sequence[int]) -> None:
        for s in slots:
            s = int(s)
            del self._ids[self._slot_id[s]]
            self._slot_id[s] = None
            self._free.append(s)
        if len(slots):
            idx = np.asarray(slots, dtype=np.intp)
            self._last_u[idx] = np.inf
            self._last_k[idx] = _NO_SAMPLE
            self._hlen[idx] = 0
            self._jumped[idx] = False
            self._serial[idx] = -1
            if self.retime:
                self._pred_k[idx] = _NO_SAMPLE

    # ---------------------------------------------------------------- updates
    def update(self, timestamp: float, detections: Mapping[Hashable, Tuple[float, float]]) -> StreamResult:
        """Add one frame's detections ``{track_id: (x, y)}`` taken at ``timestamp`` (seconds).

        Returns the :class:`StreamResult` at the last grid point <= timestamp.
        Raises InputError (state unchanged) for any malformed input.
        """
        t = check_number(timestamp, "timestamp")
        ids, xy = detections_to_arrays(detections)
        ids = check_ids(ids)
        xy = check_xy(xy, ids)
        with self._lock:
            return self._update(t, ids, xy)

    def update_arrays(self, timestamp: float, ids: Sequence[Hashable], xy: Any) -> StreamResult:
        """Array form of :meth:`update`: ``ids`` (n,) distinct hashable ids, ``xy`` (n, 2) positions."""
        t = check_number(timestamp, "timestamp")
        ids = check_ids(ids)
        xy = check_xy(xy, ids)
        with self._lock:
            return self._update(t, ids, xy)

    def _update(self, t: float, ids: List[Hashable], xy: np.ndarray) -> StreamResult:
        # -------- the last checks that need the state; nothing is changed before them
        if self._last_t is not None and not t > self._last_t:
            raise InputError("timestamp %r is not after the previous update's %r; timestamps must strictly "
                             "increase" % (t, self._last_t))
        n = len(ids)
        if n > self.max_tracks:
            raise InputError("update holds %d track ids, more than max_tracks=%d" % (n, self.max_tracks))
        origin = t if self._origin is None else self._origin
        u = (t - origin) * self.fps
        if not abs(u) <= _MAX_STEPS:  # grid indices must stay exact (and fit int64)
            raise InputError("timestamp %r is too far from the grid origin %r: at most %g model steps (%g s) "
                             "apart" % (t, origin, _MAX_STEPS, _MAX_STEPS / self.fps))

        # -------- mutation
        self._origin = origin
        self._last_t = t
        on_grid = abs(u - round(u)) <= _SNAP
        if on_grid:
            u = float(round(u))
        K = math.floor(u)

        # drop tracks unseen for more than timeout
        cap = self._cap
        if cap:
            stale = np.flatnonzero(self._last_u[:cap] < u - self.timeout * self.fps - _SNAP)
            if stale.size:
                self._evict(stale)

        get = self._ids.get
        slots = [get(tid, -1) for tid in ids]
        new_pos = [i for i, s in enumerate(slots) if s < 0]
        overflow = len(self._ids) + len(new_pos) - self.max_tracks
        if overflow > 0:  # drop the least recently seen tracks not in this update
            live = np.zeros(self._cap, dtype=bool)
            live[[s for s in self._ids.values()]] = True
            live[[s for s in slots if s >= 0]] = False
            cand = np.flatnonzero(live)
            order = np.argsort(self._last_u[cand], kind="stable")[:overflow]
            self._evict(cand[order])
        if new_pos:
            if len(self._free) < len(new_pos):
                self._grow(self._cap + len(new_pos) - len(self._free))
            for i in new_pos:
                s = self._free.pop()
                slots[i] = s
                self._ids[ids[i]] = s
                self._slot_id[s] = ids[i]

        restarted: Tuple[Hashable, ...] = ()
        if n:
            jumped, repeated, measured = self._ingest(np.asarray(slots, dtype=np.intp), xy, u, K, on_grid,
                                                      new_pos)
            if jumped.size:
                restarted = tuple([ids[i] for i in jumped.tolist()])
                self._speed_restarts += len(restarted)
                if measured.size >= 2 and 2 * repeated > measured.size:  # most tracks, step after step: units
                    raise ModelError(
                        "%d of the %d tracks measured at t=%r move faster than max_speed=%g units/s at every step "
                        "(median speed %.3g): wrong units or frame rate? (they were restarted, the detections kept; "
                        "a larger max_speed (--max-speed on the command line), or inf, accepts them)"
                        % (repeated, measured.size, t, self.max_speed, float(np.median(measured)) * self.fps))
        result = self._predict(K)
        if self.retime:
            result = self._retimed(u, K, t)
        return result._with_restarted(restarted) if restarted else result

    def _implausible(self, C: np.ndarray, lu: np.ndarray, P: np.ndarray, u: float,
                     K: int) -> Tuple[np.ndarray, np.ndarray]:
        """Per continuing track (slots C, last detections at grid units lu, new positions P): whether its
        new grid samples would step farther than max_speed / fps (from its previous sample, or along the
        segment from its previous detection), and the step it implies (NaN where nothing was measured)."""
        out = np.zeros(C.size, dtype=bool)
        step = np.full(C.size, np.nan)
        ncross = K - np.floor(lu).astype(np.int64)
        idx = np.flatnonzero(ncross > 0)  # no new sample yet: checked when the grid is crossed
        if not idx.size:
            return out, step
        C, lu, P, nc = C[idx], lu[idx], P[idx], ncross[idx]
        lp = self._last_p[C]
        denom = u - lu  # > 0: a grid point lies in (lu, u]
        seg = np.sqrt(np.square(P - lp).sum(1)) / denom  # distance per grid step along the segment
        bad = (nc >= 2) & (seg > self._max_step)
        first = lp + ((K - nc + 1 - lu) / denom)[:, None] * (P - lp)  # the first new sample
        prev_k = K - nc
        has_prev = (self._hlen[C] > 0) & (self._last_k[C] == prev_k)
        link = np.sqrt(np.square(first - self._hist[C, prev_k % self.t_in]).sum(1))
        bad |= has_prev & (link > self._max_step)
        out[idx] = bad
        measured = has_prev | (nc >= 2)
        step[idx[measured]] = np.maximum(np.where(has_prev, link, 0.0), np.where(nc >= 2, seg, 0.0))[measured]
        return out, step

    def _ingest(self, S: np.ndarray, P: np.ndarray, u: float, K: int, on_grid: bool,
                new_pos: List[int]) -> Tuple[np.ndarray, int, np.ndarray]:
        """Add detections P of slots S; returns the positions (in S) of the tracks the speed gate restarted,
        how many of them it had restarted at their previous step already, and the steps (per grid step) of
        the tracks it measured."""
        t_in = self.t_in
        lu = self._last_u[S]
        fresh = (u - lu) > self.max_gap * self.fps + _SNAP  # gap too long: restart
        if new_pos:
            fresh[new_pos] = True
        jumped = np.zeros(0, dtype=np.intp)
        repeated, measured = 0, np.zeros(0)
        if self._max_step is not None:
            self._jumped[S[fresh]] = False  # new or after a long gap: a fresh start
            cont = np.flatnonzero(~fresh)
            if cont.size:
                bad, steps = self._implausible(S[cont], lu[cont], P[cont], u, K)
                jumped = cont[bad]
                fresh[jumped] = True
                seen = ~np.isnan(steps)
                measured = steps[seen]
                repeated = int(self._jumped[S[jumped]].sum())  # too fast again right after a restart
                self._jumped[S[cont[seen & ~bad]]] = False
                self._jumped[S[jumped]] = True
        C, luc, pc = S, lu, P
        if fresh.any():
            F = S[fresh]
            self._serial[F] = np.arange(self._next_serial, self._next_serial + F.size)
            self._next_serial += F.size
            if on_grid:
                self._hist[F, K % t_in] = P[fresh]
                self._last_k[F] = K
                self._hlen[F] = 1
            else:
                self._last_k[F] = _NO_SAMPLE
                self._hlen[F] = 0
            keep = ~fresh
            C, luc, pc = S[keep], lu[keep], P[keep]
        if C.size:
            ncross = K - np.floor(luc).astype(np.int64)  # grid points in (last detection, now]
            top = int(ncross.max())
            if top > 0:
                lpc = self._last_p[C]
                denom = u - luc
                denom[denom <= 0] = 1.0  # only where ncross == 0 (unused)
                if top == 1 and int(ncross.min()) == 1:  # the common case: one grid point each
                    w = ((K - luc) / denom)[:, None]
                    self._hist[C, K % t_in] = (1.0 - w) * lpc + w * pc
                    self._hlen[C] = np.minimum(t_in, self._hlen[C] + 1)
                    self._last_k[C] = K
                else:
                    for j in range(min(t_in, top)):
                        m = ncross > j
                        w = ((K - j - luc[m]) / denom[m])[:, None]
                        self._hist[C[m], (K - j) % t_in] = (1.0 - w) * lpc[m] + w * pc[m]
                    has = ncross > 0
                    H = C[has]
                    self._hlen[H] = np.minimum(t_in, self._hlen[H] + ncross[has])
                    self._last_k[H] = K
        self._last_u[S] = u
        self._last_p[S] = P
        return jumped, repeated, measured

    def _predict(self, K: int) -> StreamResult:
        cap = self._cap
        mask = self._last_k[:cap] == K  # a sample at K implies _hlen >= 1
        if self.min_history > 1:
            mask &= self._hlen[:cap] >= self.min_history
        ready = np.flatnonzero(mask)
        serials = self._serial[ready]
        cache = self._cache
        if cache is not None and cache[0] == K and np.array_equal(cache[1], serials):
            return cache[2]
        self._cache = None
        time = self._origin + K / self.fps
        times = self._origin + (K + self._steps) / self.fps
        r = ready.size
        if r == 0:
            result = StreamResult(time, (), times, np.zeros((0, self.t_out, 2), np.float32),
                                  np.zeros(0, np.int64))
            self._cache = (K, serials, result)
            return result
        t_in = self.t_in
        windows = self._hist[ready[:, None], ((K - t_in + 1 + self._ring) % t_in)[None, :]]
        observed = self._hlen[ready].copy()
        short = observed < t_in
        if short.any():
            for h in np.unique(observed[short]).tolist():
                rows = np.flatnonzero(observed == h)
                first = windows[rows, t_in - h]
                if self.pad == "velocity" and h >= 2:
                    vel = (windows[rows, t_in - 1] - first) / (h - 1)
                else:
                    vel = np.zeros_like(first)
                back = np.arange(t_in - h, 0, -1, dtype=np.float64)
                windows[rows, : t_in - h] = first[:, None, :] - back[None, :, None] * vel[:, None, :]
        windows32 = np.ascontiguousarray(windows, dtype=np.float32)
        try:
            out = self._predict_fn(windows32)
        except Exception as exc:  # never an InputError from here: that would claim "state unchanged"
            raise ModelError("predict_fn failed on a frame of %d tracks (%s: %s); this update's detections "
                             "were kept" % (r, type(exc).__name__, exc)) from exc
        try:
            out = np.asarray(out)
        except Exception:
            out = None
        if out is None or out.shape != (r, self.t_out, 2) or out.dtype.kind not in "iuf":
            raise ModelError("predict_fn returned %s for %d windows; expected a real (%d, %d, 2) array"
                             % ("an unreadable value" if out is None else "shape %s dtype %s"
                                % (out.shape, out.dtype), r, r, self.t_out))
        positions = np.array(out, dtype=np.float32)  # own copy: results may be cached
        if not np.isfinite(positions).all():
            bad = ~np.isfinite(positions).all(axis=(1, 2))
            raise ModelError("predict_fn returned non-finite positions for %d of %d tracks (e.g. %s)"
                             % (int(bad.sum()), r, show(self._slot_id[int(ready[np.flatnonzero(bad)[0]])])))
        if self.retime:
            self._pred_k[ready] = K
            self._pred_serial[ready] = serials
            self._pred_obs[ready] = observed
            self._pred_path[ready, 0] = windows[:, -1]
            self._pred_path[ready, 1:] = positions
        prev = self._cache_ids
        if prev is not None and np.array_equal(prev[0], serials):
            ids = prev[1]  # the same tracks as last frame (the usual case): reuse the tuple
        else:
            # tuple(list), not tuple(generator): the latter grows by realloc, which strands one
            # tuple per update in CPython's per-size free lists (bounded, but it reads as a leak)
            ids = tuple([self._slot_id[s] for s in ready.tolist()])
            self._cache_ids = (serials, ids)
        result = StreamResult(time, ids, times, positions, observed)
        self._cache = (K, serials, result)
        return result

    def _retimed(self, u: float, K: int, t: float) -> StreamResult:
        """Every track's last prediction re-timed to the update's timestamp ``t`` (grid units u);
        tracks not predicted at K coast while their last detection is within max_gap."""
        cap = self._cap
        times = t + self._steps / self.fps
        sel = (self._pred_k[:cap] != _NO_SAMPLE) & (self._pred_serial[:cap] == self._serial[:cap]) \
            & (self._last_u[:cap] >= u - self.max_gap * self.fps - _SNAP)
        slots = np.flatnonzero(sel)
        if not slots.size:
            return StreamResult(t, (), times, np.zeros((0, self.t_out, 2), np.float32), np.zeros(0, np.int64))
        k = self._pred_k[slots]
        q = (u - k)[:, None] + self._steps[None, :]  # (m, t_out): instants in grid steps after each prediction
        i = np.minimum(np.floor(q).astype(np.int64), self.t_out - 1)  # beyond the horizon: the last step
        path = self._pred_path[slots]
        rows = np.arange(slots.size)[:, None]
        a, b = path[rows, i], path[rows, i + 1]
        positions = (a + (q - i)[:, :, None] * (b - a)).astype(np.float32)
        ids = tuple([self._slot_id[s] for s in slots.tolist()])
        return StreamResult(t, ids, times, positions, self._pred_obs[slots].copy(), coasting=k != K,
                            age=(u - k) / self.fps)

    # ------------------------------------------------------------- inspection
    def __len__(self) -> int:
        """Number of live tracks."""
        with self._lock:
            return len(self._ids)

    def __contains__(self, track_id: object) -> bool:
        with self._lock:
            try:
                return track_id in self._ids
            except TypeError:
                return False

    @property
    def track_ids(self) -> List[Hashable]:
        with self._lock:
            return list(self._ids)

    @property
    def speed_restarts(self) -> int:
        """Tracks restarted so far because a detection implied more than ``max_speed``."""
        return self._speed_restarts

    @property
    def capacity(self) -> int:
        """Rows allocated for track buffers (grows by doubling, never beyond max_tracks)."""
        return self._cap

    def history(self, track_id: Hashable) -> Tuple[np.ndarray, np.ndarray]:
        """The resampled grid history of a live track: (times (h,), positions float64 (h, 2)),
        oldest first, h <= t_in. Raises InputError for an unknown id."""
        with self._lock:
            try:
                s = self._ids.get(track_id)
            except TypeError:
                s = None
            if s is None:
                raise InputError("no live track with id %s" % show(track_id))
            h = int(self._hlen[s])
            k = int(self._last_k[s])
            grid = np.arange(k - h + 1, k + 1)
            return self._origin + grid / self.fps, self._hist[s, grid % self.t_in].copy()

    def snapshot(self) -> Dict[str, Any]:
        """A plain, comparable (==) copy of the whole logical state, for tests and debugging."""
        with self._lock:
            tracks = {}
            for tid, s in self._ids.items():
                h, k = int(self._hlen[s]), int(self._last_k[s])
                samples = self._hist[s, np.arange(k - h + 1, k + 1) % self.t_in] if h else np.zeros((0, 2))
                tracks[tid] = (float(self._last_u[s]), tuple(self._last_p[s].tolist()), k, h,
                               int(self._serial[s]), tuple(map(tuple, samples.tolist())), bool(self._jumped[s]))
                if self.retime:
                    tracks[tid] += (int(self._pred_k[s]), int(self._pred_serial[s]), int(self._pred_obs[s]),
                                    tuple(self._pred_path[s].ravel().tolist()))
            cache = None
            if self._cache is not None:
                cache = (self._cache[0], tuple(self._cache[1].tolist()), id(self._cache[2]))
            return {"origin": self._origin, "last_t": self._last_t, "tracks": tracks,
                    "next_serial": self._next_serial, "cap": self._cap, "free": sorted(self._free),
                    "cache": cache, "speed_restarts": self._speed_restarts}

    def reset(self) -> None:
        """Forget every track and the grid origin (as if newly constructed)."""
        with self._lock:
            self._reset()
