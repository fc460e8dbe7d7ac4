"""Streaming: per-track histories at the model's frame rate, one prediction call per model frame.

A tracker hands `TrackStream` its detections frame by frame, at the camera's rate, with tracks appearing,
vanishing and skipping frames. Every live track keeps a ring buffer of positions resampled by time onto one
grid shared by all tracks (``g_k = origin + k / fps``); each update predicts, in ONE ``predict_fn`` call,
every track present at the last grid point with enough history. A long gap or an implausible jump restarts a
track; unseen tracks are dropped after ``timeout``. InputError always means "rejected, nothing changed",
ModelError "accepted, but no prediction". docs/streaming.md gives the full semantics (grid, resampling, gaps,
padding, the speed gate, ``retime``, eviction, errors, threads).
"""
from __future__ import annotations

import math
import threading
from typing import Any, Callable, Dict, Hashable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .checks import check_ids, check_number, check_stream_options, check_xy, detections_to_arrays
from .errors import InputError, ModelError, show
from .history_fit import fit_correction
from .speed_gate import implausible
from .stream_group import UpdateSteps, run_update
from .stream_result import StreamResult, retimed
from .track_state import KEPT_DETECTIONS, MAX_STEPS, NO_SAMPLE, SNAP, SlotPool, TrackSlots, pad_short

__all__ = ["TrackStream", "StreamResult", "SlotPool"]


def same_serials(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two int64 serial arrays are equal (a byte compare: a tenth of np.array_equal's cost on the few
    tracks of a camera)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


PredictFn = Callable[[np.ndarray], Any]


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
        max_tracks: hard bound on live tracks (default 10000); see docs/streaming.md.
        origin: time of grid point 0 (seconds); default the first accepted timestamp.
        max_speed: units per second; a track whose detections imply more restarts (see
            "Implausible jumps" in docs/streaming.md). None or ``inf`` (default): no gate.
        retime: return every track's last prediction re-timed to each update's timestamp and
            coast occluded tracks, never past the prediction's horizon (see "Fresh results at the
            camera's rate" in docs/streaming.md).
        fit_span: seconds, 0..2 / fps (default 1 / fps): each sample is the least-squares line through
            the detections of the last ``fit_span`` (a fast camera's jitter averaged); 0: interpolation
            between the two around the grid point ("Resampling" in docs/streaming.md).
        pool: a `SlotPool` shared by many streams (same t_in, t_out, retime, fit): their tracks live in one
            set of arrays and they share one lock, so `stream_group.update_together` updates their usual
            updates in one pass; results are identical either way.

    Timestamps are seconds (any float clock: video time, ``time.monotonic()``, epoch).
    docs/streaming.md gives the full semantics.
    """

    def __init__(self, predict_fn: PredictFn, t_in: int, t_out: int, fps: float, *,
                 max_gap: Optional[float] = None, timeout: Optional[float] = None,
                 min_history: Optional[int] = None, pad: str = "velocity",
                 max_tracks: int = 10000, origin: Optional[float] = None,
                 max_speed: Optional[float] = None, retime: bool = False,
                 fit_span: Optional[float] = None, pool: Optional[SlotPool] = None) -> None:
        fps, max_gap, timeout, min_history, max_speed, fit_span = check_stream_options(
            predict_fn, t_in, t_out, fps, max_gap, timeout, min_history, pad, max_tracks, max_speed, retime,
            fit_span)
        self.fit_span = fit_span
        self._fit_u = fit_span * fps  # the fit's window in grid steps (0: interpolation only)
        self.max_speed = None if max_speed is None or max_speed == math.inf else max_speed
        self.retime = bool(retime)
        # the gate compares distances per grid step with this
        self._max_step = None if self.max_speed is None else self.max_speed / fps
        self._predict_fn = predict_fn
        self.t_in, self.t_out, self.fps = int(t_in), int(t_out), fps
        self.max_gap, self.timeout, self.max_tracks = max_gap, timeout, int(max_tracks)
        self.min_history, self.pad = int(min_history), pad
        self._origin_option = None if origin is None else check_number(origin, "origin")
        if pool is not None and not isinstance(pool, SlotPool):
            raise InputError("pool must be a SlotPool, got %s" % type(pool).__name__)
        self.pool = pool
        self._lock = threading.Lock() if pool is None else pool.lock
        self._ring = np.arange(self.t_in)
        self._steps = np.arange(1, self.t_out + 1, dtype=np.float64)
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._origin: Optional[float] = self._origin_option
        self._last_t: Optional[float] = None
        self._ring_u = -math.inf  # grid units of the newest detection in any track's ring
        if getattr(self, "_state", None) is not None:
            self._state.release()
        self._state = TrackSlots(self.t_in, self.t_out, self.retime, self.max_tracks, fit=self._fit_u > 0,
                                 pool=self.pool)
        self._next_serial = 0
        self._speed_restarts = 0
        self._cache: Optional[Tuple[int, np.ndarray, StreamResult]] = None
        self._cache_ids: Optional[Tuple[np.ndarray, Tuple[Hashable, ...]]] = None

    # ---------------------------------------------------------------- updates
    def update(self, timestamp: float, detections: Mapping[Hashable, Tuple[float, float]]) -> StreamResult:
        """Add one frame's detections ``{track_id: (x, y)}`` taken at ``timestamp`` (seconds).

        Returns the :class:`StreamResult` at the last grid point <= timestamp.
        Raises InputError (state unchanged) for any malformed input.
        """
        return run_update(self.updating(timestamp, detections), self._predict_fn)

    def update_arrays(self, timestamp: float, ids: Sequence[Hashable], xy: Any) -> StreamResult:
        """Array form of :meth:`update`: ``ids`` (n,) distinct hashable ids, ``xy`` (n, 2) positions."""
        t = check_number(timestamp, "timestamp")
        ids = check_ids(ids)
        return run_update(self._locked(t, ids, check_xy(xy, ids)), self._predict_fn)

    def updating(self, timestamp: float, detections: Mapping[Hashable, Tuple[float, float]]) -> UpdateSteps:
        """:meth:`update` in steps, for predicting many streams' updates in one call (`run_update`,
        `pishgu_edge.stream_group`): checks the input now (InputError), then gives a generator that yields
        the float32 windows to predict (at most once; not at all when nothing is ready), takes the
        predictions (or the exception that predicting raised) by ``send`` and returns the StreamResult.
        The stream stays locked from the first step to the last (close the generator to give it up)."""
        t = check_number(timestamp, "timestamp")
        ids, xy = detections_to_arrays(detections)
        ids = check_ids(ids)
        return self._locked(t, ids, check_xy(xy, ids))

    def _locked(self, t: float, ids: List[Hashable], xy: np.ndarray) -> UpdateSteps:
        with self._lock:
            return (yield from self._update(t, ids, xy))

    def _update(self, t: float, ids: List[Hashable], xy: np.ndarray) -> UpdateSteps:
        # -------- the last checks that need the state; nothing is changed before them
        if self._last_t is not None and not t > self._last_t:
            raise InputError("timestamp %r is not after the previous update's %r; timestamps must strictly "
                             "increase" % (t, self._last_t))
        n = len(ids)
        if n > self.max_tracks:
            raise InputError("update holds %d track ids, more than max_tracks=%d" % (n, self.max_tracks))
        origin = t if self._origin is None else self._origin
        u = (t - origin) * self.fps
        if not abs(u) <= MAX_STEPS:  # grid indices must stay exact (and fit int64)
            raise InputError("timestamp %r is too far from the grid origin %r: at most %g model steps (%g s) "
                             "apart" % (t, origin, MAX_STEPS, MAX_STEPS / self.fps))

        # -------- mutation
        self._origin = origin
        self._last_t = t
        on_grid = abs(u - round(u)) <= SNAP
        if on_grid:
            u = float(round(u))
        K = math.floor(u)

        # drop tracks unseen for more than timeout
        cap = self._state.cap
        if cap:
            stale = np.flatnonzero(self._state.last_u[:cap] < u - self.timeout * self.fps - SNAP)
            if stale.size:
                self._state.evict(stale)

        get = self._state.ids.get
        slots = [get(tid, -1) for tid in ids]
        new_pos = [i for i, s in enumerate(slots) if s < 0]
        overflow = len(self._state.ids) + len(new_pos) - self.max_tracks
        if overflow > 0:  # drop the least recently seen tracks not in this update
            live = np.zeros(self._state.cap, dtype=bool)
            live[[s for s in self._state.ids.values()]] = True
            live[[s for s in slots if s >= 0]] = False
            cand = np.flatnonzero(live)
            order = np.argsort(self._state.last_u[cand], kind="stable")[:overflow]
            self._state.evict(cand[order])
        if new_pos:
            if len(self._state.free) < len(new_pos):
                self._state.grow(self._state.cap + len(new_pos) - len(self._state.free))
            for i in new_pos:
                s = self._state.free.pop()
                slots[i] = s
                self._state.ids[ids[i]] = s
                self._state.slot_id[s] = ids[i]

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
        result = yield from self._predict(K)
        if self.retime:
            result = retimed(self._state, t, u, K, self.fps, self.t_out, self.max_gap * self.fps, SNAP)
        return result.with_restarted(restarted) if restarted else result

    def _ingest(self, S: np.ndarray, P: np.ndarray, u: float, K: int, on_grid: bool,
                new_pos: List[int]) -> Tuple[np.ndarray, int, np.ndarray]:
        """Add detections P of slots S; returns the positions (in S) of the tracks the speed gate restarted,
        how many of them it had restarted at their previous step already, and the steps (per grid step) of
        the tracks it measured."""
        t_in = self.t_in
        lu = self._state.last_u[S]
        fresh = (u - lu) > self.max_gap * self.fps + SNAP  # gap too long: restart
        if new_pos:
            fresh[new_pos] = True
        fit = self._fit_corrections(S, lu, P, u, K, fresh) if self._fit_u > 0 else None
        jumped = np.zeros(0, dtype=np.intp)
        repeated, measured = 0, np.zeros(0)
        if self._max_step is not None:
            self._state.jumped[S[fresh]] = False  # new or after a long gap: a fresh start
            cont = np.flatnonzero(~fresh)
            if cont.size:
                bad, steps = implausible(self._state, S[cont], lu[cont], P[cont], u, K,
                                         None if fit is None else fit[cont], self._max_step)
                jumped = cont[bad]
                fresh[jumped] = True
                seen = ~np.isnan(steps)
                measured = steps[seen]
                repeated = int(self._state.jumped[S[jumped]].sum())  # too fast again right after a restart
                self._state.jumped[S[cont[seen & ~bad]]] = False
                self._state.jumped[S[jumped]] = True
        C, luc, pc = S, lu, P
        if fresh.any():
            F = S[fresh]
            self._state.serial[F] = np.arange(self._next_serial, self._next_serial + F.size)
            self._next_serial += F.size
            if on_grid:
                self._state.hist[F, K % t_in] = P[fresh]
                self._state.last_k[F] = K
                self._state.hlen[F] = 1
            else:
                self._state.last_k[F] = NO_SAMPLE
                self._state.hlen[F] = 0
            if self._fit_u > 0:  # a restarted history fits nothing from before
                self._state.det_u[F] = -np.inf
            keep = ~fresh
            C, luc, pc = S[keep], lu[keep], P[keep]
            fit = None if fit is None else fit[keep]
        if C.size:
            ncross = K - np.floor(luc).astype(np.int64)  # grid points in (last detection, now]
            top = int(ncross.max())
            if top > 0:
                lpc = self._state.last_p[C]
                denom = u - luc
                denom[denom <= 0] = 1.0  # only where ncross == 0 (unused)
                if top == 1 and int(ncross.min()) == 1:  # the common case: one grid point each
                    w = ((K - luc) / denom)[:, None]
                    sample = (1.0 - w) * lpc + w * pc
                    self._state.hist[C, K % t_in] = sample if fit is None else sample + fit
                    self._state.hlen[C] = np.minimum(t_in, self._state.hlen[C] + 1)
                    self._state.last_k[C] = K
                else:
                    for j in range(min(t_in, top)):
                        m = ncross > j
                        w = ((K - j - luc[m]) / denom[m])[:, None]
                        sample = (1.0 - w) * lpc[m] + w * pc[m]
                        if fit is not None and j == 0:
                            sample += fit[m]
                        self._state.hist[C[m], (K - j) % t_in] = sample
                    has = ncross > 0
                    H = C[has]
                    self._state.hlen[H] = np.minimum(t_in, self._state.hlen[H] + ncross[has])
                    self._state.last_k[H] = K
        self._state.last_u[S] = u
        self._state.last_p[S] = P
        if self._fit_u > 0:
            at = self._state.det_next[S] % KEPT_DETECTIONS
            self._state.det_u[S, at] = u
            self._state.det_p[S, at] = P
            self._state.det_next[S] += 1
            self._ring_u = u
        return jumped, repeated, measured

    def _fit_corrections(self, S: np.ndarray, lu: np.ndarray, P: np.ndarray, u: float, K: int,
                         fresh: np.ndarray) -> Optional[np.ndarray]:
        """Per detection of slots S, what the history fit adds to the interpolated sample at K: computed once
        for the gate and the history, only for continuing tracks whose last detection is in the step before K
        (one grid point crossed); 0 elsewhere (across a gap the sample stays the interpolation). None when no
        kept detection lies in the window (a camera at the model's rate: the current one alone has residual 0)
        or no track crosses a grid point (most camera frames)."""
        if not self._ring_u - K > SNAP - self._fit_u:
            return None
        cont = np.flatnonzero(~fresh)
        one = cont[K - np.floor(lu[cont]).astype(np.int64) == 1]
        if not one.size:
            return None
        C = S[one]
        fit = np.zeros((S.size, 2))
        fit[one] = fit_correction(self._state.det_u[C], self._state.det_p[C], K, lu[one], self._state.last_p[C],
                                  u, P[one], self._fit_u, SNAP)
        return fit

    def _predict(self, K: int) -> UpdateSteps:
        cap = self._state.cap
        mask = self._state.last_k[:cap] == K  # a sample at K implies _hlen >= 1
        if self.min_history > 1:
            mask &= self._state.hlen[:cap] >= self.min_history
        ready = np.flatnonzero(mask)
        serials = self._state.serial[ready]
        cache = self._cache
        if cache is not None and cache[0] == K and same_serials(cache[1], serials):
            return cache[2]
        self._cache = None
        time = self._origin + K / self.fps
        times = self._origin + (K + self._steps) / self.fps
        if ready.size == 0:
            return self._nothing_ready(K, serials, time, times)
        t_in = self.t_in
        windows = self._state.hist[ready[:, None], ((K - t_in + 1 + self._ring) % t_in)[None, :]]
        observed = self._state.hlen[ready].copy()
        pad_short(windows, observed, self.pad)
        out = yield np.ascontiguousarray(windows, dtype=np.float32)
        return self._accept(K, ready, serials, windows, observed, out, time, times)

    def _nothing_ready(self, K: int, serials: np.ndarray, time: float, times: np.ndarray) -> StreamResult:
        result = StreamResult(time, (), times, np.zeros((0, self.t_out, 2), np.float32), np.zeros(0, np.int64))
        self._cache = (K, serials, result)
        return result

    def _accept(self, K: int, ready: np.ndarray, serials: np.ndarray, windows: np.ndarray, observed: np.ndarray,
                out: Any, time: float, times: np.ndarray) -> StreamResult:
        """The result of the predictions `out` (or the exception predicting raised) for the windows of the slots
        `ready`; ModelError for anything but a finite (r, t_out, 2) array."""
        r = ready.size
        if isinstance(out, BaseException):  # never an InputError from here: that would claim "state unchanged"
            raise ModelError("predict_fn failed on a frame of %d tracks (%s: %s); this update's detections "
                             "were kept" % (r, type(out).__name__, out)) from out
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
                             % (int(bad.sum()), r, show(self._state.slot_id[int(ready[np.flatnonzero(bad)[0]])])))
        return self._accepted(K, ready, serials, windows, observed, positions, time, times)

    def _accepted(self, K: int, ready: np.ndarray, serials: np.ndarray, windows: np.ndarray, observed: np.ndarray,
                  positions: np.ndarray, time: float, times: np.ndarray) -> StreamResult:
        """The result of checked predictions: `positions`, float32 (r, t_out, 2), finite, this stream's own."""
        if self.retime:
            self._state.pred_k[ready] = K
            self._state.pred_serial[ready] = serials
            self._state.pred_obs[ready] = observed
            self._state.pred_path[ready, 0] = windows[:, -1]
            self._state.pred_path[ready, 1:] = positions
        prev = self._cache_ids
        if prev is not None and same_serials(prev[0], serials):
            ids = prev[1]  # the same tracks as last frame (the usual case): reuse the tuple
        else:
            # tuple(list), not tuple(generator): the latter grows by realloc, which strands one
            # tuple per update in CPython's per-size free lists (bounded, but it reads as a leak)
            ids = tuple([self._state.slot_id[s] for s in ready.tolist()])
            self._cache_ids = (serials, ids)
        result = StreamResult(time, ids, times, positions, observed)
        self._cache = (K, serials, result)
        return result

    # ------------------------------------------------------------- inspection
    def __len__(self) -> int:
        """Number of live tracks."""
        with self._lock:
            return len(self._state.ids)

    def __contains__(self, track_id: object) -> bool:
        with self._lock:
            try:
                return track_id in self._state.ids
            except TypeError:
                return False

    @property
    def track_ids(self) -> List[Hashable]:
        with self._lock:
            return list(self._state.ids)

    @property
    def speed_restarts(self) -> int:
        """Tracks restarted so far because a detection implied more than ``max_speed``."""
        return self._speed_restarts

    @property
    def capacity(self) -> int:
        """Rows allocated for track buffers (grows by doubling, never beyond max_tracks)."""
        return self._state.cap

    def history(self, track_id: Hashable) -> Tuple[np.ndarray, np.ndarray]:
        """The resampled grid history of a live track: (times (h,), positions float64 (h, 2)),
        oldest first, h <= t_in. Raises InputError for an unknown id."""
        with self._lock:
            try:
                s = self._state.ids.get(track_id)
            except TypeError:
                s = None
            if s is None:
                raise InputError("no live track with id %s" % show(track_id))
            h = int(self._state.hlen[s])
            k = int(self._state.last_k[s])
            grid = np.arange(k - h + 1, k + 1)
            return self._origin + grid / self.fps, self._state.hist[s, grid % self.t_in].copy()

    def snapshot(self) -> Dict[str, Any]:
        """A plain, comparable (==) copy of the whole logical state, for tests and debugging."""
        with self._lock:
            tracks = {}
            st = self._state
            for tid, s in st.ids.items():
                h, k = int(st.hlen[s]), int(st.last_k[s])
                samples = st.hist[s, np.arange(k - h + 1, k + 1) % self.t_in] if h else np.zeros((0, 2))
                tracks[tid] = (float(st.last_u[s]), tuple(st.last_p[s].tolist()), k, h,
                               int(st.serial[s]), tuple(map(tuple, samples.tolist())), bool(st.jumped[s]))
                if self.retime:
                    tracks[tid] += (int(st.pred_k[s]), int(st.pred_serial[s]), int(st.pred_obs[s]),
                                    tuple(st.pred_path[s].ravel().tolist()))
            cache = None
            if self._cache is not None:
                cache = (self._cache[0], tuple(self._cache[1].tolist()), id(self._cache[2]))
            return {"origin": self._origin, "last_t": self._last_t, "tracks": tracks,
                    "next_serial": self._next_serial, "cap": self._state.cap, "free": sorted(self._state.free),
                    "cache": cache, "speed_restarts": self._speed_restarts}

    def reset(self) -> None:
        """Forget every track and the grid origin (as if newly constructed)."""
        with self._lock:
            self._reset()
