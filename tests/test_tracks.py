"""TrackStream: resampling, gaps, eviction, bounds, bad input, threads. Fast, numpy stand-ins only."""
import math
import threading
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pishgu_edge.checks import COORD_LIMIT
from pishgu_edge.errors import InputError, ModelError, PishguError
from pishgu_edge.tracks import StreamResult, TrackStream

T_IN, T_OUT, FPS = 8, 12, 2.5
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def stand_in(windows):
    """Deterministic, nonlinear, mixes all rows of the frame (like a GNN), and exactly
    independent of row order (max is), so equality checks are meaningful."""
    w = np.asarray(windows, dtype=np.float64)
    assert w.ndim == 3 and w.shape[1:] == (T_IN, 2)
    vel = w[:, -1] - w[:, -2]
    bend = 0.1 * np.sin(w.sum(axis=1))  # (n, 2), nonlinear in the whole window
    crowd = 0.01 * np.tanh(w[:, -1].max(axis=0))  # (2,), shared by the frame
    steps = np.arange(1, T_OUT + 1)[None, :, None]
    out = w[:, -1:, :] + steps * (vel + bend + crowd)[:, None, :]
    return out.astype(np.float32)


class Counting:
    def __init__(self, fn=stand_in):
        self.fn, self.calls, self.sizes = fn, 0, []

    def __call__(self, windows):
        assert windows.dtype == np.float32 and windows.flags.c_contiguous
        self.calls += 1
        self.sizes.append(len(windows))
        return self.fn(windows)


def make(predict=stand_in, **kw):
    return TrackStream(predict, T_IN, T_OUT, FPS, **kw)


def cv_truth(window):
    """What stand_in gives for a batch made of this window alone."""
    return stand_in(np.asarray(window, np.float32)[None])[0]


# ------------------------------------------------------------------ streaming equals batch
coords = st.floats(-1000, 1000, allow_nan=False, width=32)


@FAST
@given(data=st.data(), n_tracks=st.integers(1, 5), steps=st.integers(1, 24),
       fps=st.sampled_from([2.5, 10.0, 3.0, 7.0]), origin=st.sampled_from([0.0, 17.3, 1.7e9]))
def test_streaming_equals_batch(data, n_tracks, steps, fps, origin):
    """Tracks fed on the grid, step by step: each update's predictions are predict_fn on the
    stacked windows of the ready tracks (one call per frame)."""
    starts = [data.draw(st.integers(0, steps - 1)) for _ in range(n_tracks)]
    paths = [np.array(data.draw(st.lists(st.tuples(coords, coords), min_size=steps, max_size=steps)),
                      dtype=np.float32) for _ in range(n_tracks)]
    fn = Counting()
    stream = TrackStream(fn, T_IN, T_OUT, fps, origin=origin)
    for k in range(steps):
        present = [i for i in range(n_tracks) if starts[i] <= k]
        ids = ["t%d" % i for i in present]
        xy = np.array([paths[i][k] for i in present]).reshape(-1, 2)
        calls_before = fn.calls
        res = stream.update_arrays(origin + k / fps, ids, xy)
        ready = [i for i in present if k - starts[i] + 1 >= T_IN]
        assert sorted(res.ids) == sorted("t%d" % i for i in ready)
        assert math.isclose(res.time, origin + k / fps, rel_tol=0, abs_tol=1e-6)
        if ready:
            assert fn.calls == calls_before + 1 and fn.sizes[-1] == len(ready)
            windows = np.stack([paths[i][k - T_IN + 1: k + 1] for i in ready])
            expect = stand_in(windows)
            for row, i in enumerate(ready):
                np.testing.assert_array_equal(res["t%d" % i], expect[row])
            np.testing.assert_allclose(res.times, origin + (k + np.arange(1, T_OUT + 1)) / fps,
                                       rtol=0, atol=1e-6)
            assert (res.observed == T_IN).all()
        else:
            assert fn.calls == calls_before and len(res) == 0


@settings(max_examples=15, deadline=None)
@given(x0=coords, y0=coords, vx=st.floats(-3, 3), vy=st.floats(-3, 3),
       first_frame=st.integers(0, 40), drops=st.sets(st.integers(0, 300), max_size=60))
def test_30fps_camera_into_2_5fps_model_linear(x0, y0, vx, vy, first_frame, drops):
    """Linear motion seen by a 30 FPS camera with dropped frames: the 2.5 FPS history is the
    true positions at grid times, so predictions match predict_fn on the true window."""
    cam = 30.0
    stream = make(origin=0.0)
    seen = 0
    for f in range(first_frame, first_frame + 300):
        t = f / cam
        if f in drops:
            res = stream.update(t, {})
        else:
            res = stream.update(t, {"car": (x0 + vx * t, y0 + vy * t)})
        assert np.isfinite(res.positions).all()
        if "car" in res:
            seen += 1
            K = round(res.time * FPS)
            grid_t = (K - T_IN + 1 + np.arange(T_IN)) / FPS
            truth = np.stack([x0 + vx * grid_t, y0 + vy * grid_t], axis=1)
            np.testing.assert_allclose(res["car"], cv_truth(truth), atol=2e-3, rtol=1e-5)
            assert res.time <= t + 1e-9 and t - res.time < 1 / FPS
    assert seen > 0


class Oracle:
    """Slow, exact (fractions) restatement of the documented semantics for a 30 FPS camera
    (frame f at f / 30 s) and a 2.5 FPS grid anchored at 0: grid units u = f / 12."""

    def __init__(self, max_gap_u, timeout_u, min_history):
        self.max_gap_u, self.timeout_u, self.min_history = max_gap_u, timeout_u, min_history
        self.tracks = {}  # id -> [(u, xy)] detections since the last (re)start

    def update(self, f, dets):
        u = Fraction(f, 12)
        self.tracks = {i: d for i, d in self.tracks.items() if d[-1][0] >= u - self.timeout_u}
        for tid, xy in dets.items():
            d = self.tracks.get(tid)
            if d is None or u - d[-1][0] > self.max_gap_u:
                self.tracks[tid] = d = []
            d.append((u, np.asarray(xy, dtype=np.float64)))
        K = math.floor(u)
        return K, {tid: self.samples(d) for tid, d in self.tracks.items()}

    @staticmethod
    def samples(d):
        out = []
        for k in range(math.ceil(d[0][0]), math.floor(d[-1][0]) + 1):
            for (ua, pa), (ub, pb) in zip(d, d[1:] + [d[-1]]):
                if ua == k:
                    out.append(pa)
                    break
                if ua < k < ub:
                    w = float((k - ua) / (ub - ua))
                    out.append((1 - w) * pa + w * pb)
                    break
        return k if out else None, np.array(out[-T_IN:]).reshape(-1, 2)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), max_gap=st.sampled_from([0.4, 1.0, 1.2]),
       timeout=st.sampled_from([0.5, 1.2, 3.0]), min_history=st.integers(1, T_IN))
def test_matches_exact_oracle_on_random_tracks(seed, max_gap, timeout, min_history):
    """Random tracks that appear, skip frames, vanish and return, through a 30 FPS camera:
    histories, ready sets and predictions equal an exact restatement of the semantics."""
    rng = np.random.default_rng(seed)
    oracle = Oracle(Fraction(str(max_gap)) * Fraction(5, 2), Fraction(str(timeout)) * Fraction(5, 2), min_history)
    stream = make(max_gap=max_gap, timeout=timeout, min_history=min_history, origin=0.0, fit_span=0.0)
    f = 0
    for _ in range(60):
        f += int(rng.choice([1, 1, 2, 5, 12, 13, 30]))
        dets = {tid: tuple(rng.normal(size=2) * 10) for tid in range(6) if rng.random() < 0.6}
        res = stream.update(f / 30, dets)
        K, tracks = oracle.update(f, dets)
        assert sorted(stream.track_ids) == sorted(tracks)
        ready = []
        for tid, (last_k, hist) in tracks.items():
            got = stream.history(tid)[1]
            np.testing.assert_allclose(got, hist, rtol=1e-12, atol=1e-9)
            if last_k == K and len(hist) >= min_history:
                ready.append(tid)
        assert sorted(res.ids) == sorted(ready)
        if ready:
            windows = []
            for tid in ready:
                hist = tracks[tid][1]
                assert res.observed[res.ids.index(tid)] == len(hist)
                h = len(hist)
                vel = (hist[-1] - hist[0]) / (h - 1) if h > 1 else np.zeros(2)
                back = hist[0] - np.arange(T_IN - h, 0, -1)[:, None] * vel  # velocity padding
                windows.append(np.concatenate([back, hist]))
            expect = stand_in(np.array(windows, dtype=np.float32))
            for row, tid in enumerate(ready):
                np.testing.assert_allclose(res[tid], expect[row], rtol=1e-5, atol=1e-4)


class FitOracle(Oracle):
    """The same, with the default history fit: a sample whose grid point is the only one between the
    detections around it is the least-squares line through those two and every detection of the model step
    before it, evaluated at the grid point; across a gap (more grid points between them) the interpolation."""

    @staticmethod
    def samples(d):
        out = []
        for k in range(math.ceil(d[0][0]), math.floor(d[-1][0]) + 1):
            for i, (ua, pa) in enumerate(d):
                if ua == k and i == 0:  # a track starting on the grid
                    out.append(pa)
                    break
                if ua < k <= d[i + 1][0] if i + 1 < len(d) else False:
                    ub, pb = d[i + 1]
                    if math.floor(ub) - math.floor(ua) == 1:
                        fit = [(u, p) for u, p in d[: i + 2] if u > k - 1 or u == ua]
                        t = np.array([float(u - k) for u, _ in fit])
                        p = np.array([p for _, p in fit])
                        out.append(p[0] if len(fit) == 1 else np.polyfit(t, p, 1)[1])
                    else:
                        w = float((k - ua) / (ub - ua))
                        out.append((1 - w) * pa + w * pb)
                    break
        return k if out else None, np.array(out[-T_IN:]).reshape(-1, 2)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), max_gap=st.sampled_from([0.4, 1.0, 1.2]))
def test_history_fit_matches_least_squares_oracle(seed, max_gap):
    """Tracks through a 30 FPS camera with dropped frames and restarts: every history sample is the documented
    least-squares fit (a restatement with np.polyfit on exact frame times)."""
    rng = np.random.default_rng(seed)
    oracle = FitOracle(Fraction(str(max_gap)) * Fraction(5, 2), Fraction(str(max_gap)) * Fraction(5, 2), 1)
    stream = make(max_gap=max_gap, min_history=1, origin=0.0)
    f, fitted = 0, 0
    for _ in range(120):
        f += int(rng.choice([1, 1, 1, 1, 2, 3, 13, 30]))
        dets = {tid: tuple(rng.normal(size=2) * 10) for tid in range(4) if rng.random() < 0.8}
        stream.update(f / 30, dets)
        _, tracks = oracle.update(f, dets)
        assert sorted(stream.track_ids) == sorted(tracks)
        for tid, (_, hist) in tracks.items():
            np.testing.assert_allclose(stream.history(tid)[1], hist, rtol=1e-9, atol=1e-9)
            fitted += len(hist)
    assert fitted > 0


def test_history_fit_averages_camera_jitter_and_keeps_grid_detections():
    """White jitter of 10 cm on a 30 FPS camera: the fitted history is at most 0.75x as far from the truth
    as the interpolated one (expected about 0.55x for 12 detections per step); fed on the grid, both give
    the detections themselves, bit for bit."""
    rng = np.random.default_rng(0)
    truth = lambda t: np.array([1.3 * t, 0.4 * t + 0.05 * t * t])  # noqa: E731
    errors = {}
    for span in (0.0, 1 / FPS):
        stream = make(origin=0.0, fit_span=span)
        noise = np.random.default_rng(1)
        for f in range(30 * 12):
            stream.update(f / 30, {"a": tuple(truth(f / 30) + noise.normal(0, 0.1, 2))})
        times, hist = stream.history("a")
        errors[span] = np.linalg.norm(hist - np.stack([truth(t) for t in times]), axis=1).mean()
    assert errors[1 / FPS] <= 0.75 * errors[0.0], errors
    grid = rng.normal(size=(20, 2)) * 10
    stream = make(origin=0.0)
    for k, xy in enumerate(grid):
        stream.update(k / FPS, {"a": tuple(xy)})
    np.testing.assert_array_equal(stream.history("a")[1], grid[-T_IN:])


@pytest.mark.parametrize("seed", range(5))
def test_speed_gate_one_crossing_path_equals_the_general_one(seed):
    """The gate's path for a frame where every track crosses exactly one grid point gives the same bits as the
    general path (forced here by one more track that crosses none, whose own answer is 'nothing measured')."""
    from pishgu_edge.speed_gate import implausible
    from pishgu_edge.track_state import TrackSlots

    rng = np.random.default_rng(seed)
    n, K = 40, 17
    state = TrackSlots(T_IN, T_OUT, False, 64)
    state.grow(n + 1)
    state.last_p[:] = rng.normal(0, 5, (n + 1, 2))
    state.hist[:] = rng.normal(0, 5, (n + 1, T_IN, 2))
    state.hlen[:] = rng.integers(0, 3, n + 1)
    state.last_k[:] = K - 1 - rng.integers(0, 2, n + 1)
    u = K + rng.uniform(0, 0.9)
    lu = K - rng.uniform(0.01, 0.99, n + 1)
    lu[n] = K + 0.5 * (u - K)  # the extra track: its last detection lies between K and u, no grid point since
    P = state.last_p + rng.normal(0, 1.5, (n + 1, 2))
    fit = rng.normal(0, 0.05, (n + 1, 2))
    C = np.arange(n + 1)
    for f in (None, fit):
        fast = implausible(state, C[:n], lu[:n], P[:n], u, K, None if f is None else f[:n].copy(), 1.0)
        general = implausible(state, C, lu, P, u, K, None if f is None else f.copy(), 1.0)
        np.testing.assert_array_equal(fast[0], general[0][:n])
        np.testing.assert_array_equal(fast[1], general[1][:n])
        assert not general[0][n] and np.isnan(general[1][n])
        assert fast[0].any() and not fast[0].all() and np.isnan(fast[1]).any()  # both outcomes exercised


def test_fit_span_is_checked():
    for bad in (-0.1, 2.5 / FPS, math.nan, "1"):
        with pytest.raises(InputError, match="fit_span"):
            make(fit_span=bad)


# ------------------------------------------------------------------ order of detections
@FAST
@given(data=st.data(), n=st.integers(1, 12))
def test_order_of_detections_does_not_matter(data, n):
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    ids = list(range(n))
    a, b = make(), make()
    for k in range(T_IN + 4):
        xy = rng.normal(size=(n, 2)) * 10
        keep = rng.random(n) > 0.2
        sel = [i for i in ids if keep[i]]
        perm = rng.permutation(len(sel))
        ra = a.update(k / FPS, {i: tuple(xy[i]) for i in sel})
        rb = b.update_arrays(k / FPS, [sel[p] for p in perm], xy[[sel[p] for p in perm]])
        assert set(ra.ids) == set(rb.ids)
        for tid in ra.ids:
            np.testing.assert_array_equal(ra[tid], rb[tid])


# ------------------------------------------------------------------ fuzz: bad input never hurts
class Unhashable:
    __hash__ = None


BAD_KINDS = ["nan", "inf_xy", "big", "shape", "dtype_str", "dtype_bool", "dup", "back", "repeat",
             "ts_nan", "ts_inf", "ts_str", "ts_bool", "unhashable", "nan_id", "not_mapping",
             "too_many", "ids_2d", "ragged", "ids_str", "ts_huge_int", "ts_far"]


def _bad_call(stream, kind, t, rng):
    ok_ids, ok_xy = [1, 2], rng.normal(size=(2, 2))
    if kind == "nan":
        stream.update(t, {1: (float("nan"), 0.0)})
    elif kind == "inf_xy":
        stream.update_arrays(t, ok_ids, np.array([[0.0, np.inf], [1, 1]]))
    elif kind == "big":
        stream.update(t, {1: (COORD_LIMIT * 2, 0.0)})
    elif kind == "shape":
        stream.update_arrays(t, ok_ids, np.zeros((2, 3)))
    elif kind == "dtype_str":
        stream.update(t, {1: ("1.0", "2.0")})
    elif kind == "dtype_bool":
        stream.update_arrays(t, ok_ids, np.ones((2, 2), dtype=bool))
    elif kind == "dup":
        stream.update_arrays(t, [5, 5], ok_xy)
    elif kind == "back":
        stream.update(t - 10.0, {1: (0.0, 0.0)})
    elif kind == "repeat":
        stream.update(stream.snapshot()["last_t"], {1: (0.0, 0.0)})
    elif kind == "ts_nan":
        stream.update(float("nan"), {})
    elif kind == "ts_inf":
        stream.update(float("inf"), {1: (0.0, 0.0)})
    elif kind == "ts_str":
        stream.update("12.0", {})
    elif kind == "ts_bool":
        stream.update(True, {})
    elif kind == "unhashable":
        stream.update_arrays(t, [1, [2]], ok_xy)
    elif kind == "nan_id":
        stream.update_arrays(t, [1, float("nan")], ok_xy)
    elif kind == "not_mapping":
        stream.update(t, [(1, 2)])
    elif kind == "too_many":
        m = stream.max_tracks + 1
        stream.update_arrays(t, list(range(m)), np.zeros((m, 2)))
    elif kind == "ids_2d":
        stream.update_arrays(t, np.zeros((2, 1)), ok_xy)
    elif kind == "ragged":
        stream.update(t, {1: (1.0, 2.0), 2: (1.0,)})
    elif kind == "ids_str":
        stream.update_arrays(t, "ab", ok_xy)
    elif kind == "ts_huge_int":
        stream.update(10 ** 400, {})
    elif kind == "ts_far":  # finite, but the grid index would not fit int64
        stream.update(1e300, {1: (0.0, 0.0)})


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_random_valid_and_invalid_updates(data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    stream = make(max_tracks=6, min_history=data.draw(st.integers(1, T_IN)),
                  pad=data.draw(st.sampled_from(["velocity", "repeat"])),
                  max_gap=data.draw(st.sampled_from([0.3, 0.8, 2.0])),
                  timeout=data.draw(st.sampled_from([0.5, 1.5, 5.0])))
    t = 0.0
    stream.update(t, {})  # "back" and "repeat" need a previous timestamp
    ids_pool = [0, 1, 2, "a", ("t", 3), None, 7.5, frozenset([1]), b"x", 10 ** 30]
    for _ in range(data.draw(st.integers(1, 40))):
        if data.draw(st.booleans()):
            kind = data.draw(st.sampled_from(BAD_KINDS))
            before = stream.snapshot()
            with pytest.raises(InputError):
                _bad_call(stream, kind, t + 1.0, rng)
            assert stream.snapshot() == before, kind
        else:
            t += float(data.draw(st.sampled_from([1 / 30, 0.1, 0.4, 0.4, 0.8, 1.3, 3.0])))
            k = data.draw(st.integers(0, len(ids_pool)))
            chosen = list(rng.choice(len(ids_pool), size=k, replace=False))
            ids = [ids_pool[i] for i in chosen]
            xy = rng.normal(size=(k, 2)) * 50
            try:
                res = stream.update_arrays(t, ids, xy) if data.draw(st.booleans()) else \
                    stream.update(t, dict(zip(ids, map(tuple, xy))))
            except PishguError as exc:  # only max_tracks may refuse a valid-looking frame
                assert k > stream.max_tracks, exc
                continue
            assert isinstance(res, StreamResult)
            assert np.isfinite(res.positions).all() and res.positions.shape == (len(res), T_OUT, 2)
            assert set(res.ids) <= set(stream.track_ids)  # seen in this model frame, maybe earlier
            assert len(stream) <= stream.max_tracks and stream.capacity <= stream.max_tracks


def test_rejected_update_leaves_state_exactly_and_next_update_works():
    s = make(min_history=2)
    for k in range(5):
        s.update(k / FPS, {"a": (k, 0.0), "b": (0.0, k)})
    before = s.snapshot()
    hist = s.history("a")
    with pytest.raises(InputError, match="not finite"):
        s.update(5 / FPS, {"a": (5.0, 0.0), "b": (float("nan"), 1.0)})
    with pytest.raises(InputError, match="strictly increase"):
        s.update(1.0, {"a": (5.0, 0.0)})
    with pytest.raises(InputError, match="duplicate track id 'a'"):
        s.update_arrays(5 / FPS, ["a", "a"], [[1, 2], [3, 4]])
    with pytest.raises(InputError, match="unhashable"):
        s.update_arrays(5 / FPS, ["a", {"b": 1}], [[1, 2], [3, 4]])
    with pytest.raises(InputError, match=r"shape \(n, 2\) = \(1, 2\)"):
        s.update_arrays(5 / FPS, ["a"], [[1, 2, 3]])
    with pytest.raises(InputError, match="detection of track 'b'"):
        s.update(5 / FPS, {"a": (1, 2), "b": 3})
    assert s.snapshot() == before
    np.testing.assert_array_equal(s.history("a")[1], hist[1])
    r = s.update(5 / FPS, {"a": (5.0, 0.0), "b": (0.0, 5.0)})
    assert set(r.ids) == {"a", "b"}


# ------------------------------------------------------------------ gaps, restarts, eviction
def test_gap_is_interpolated_and_long_gap_restarts():
    s = make(max_gap=1.0, timeout=10.0, origin=0.0, min_history=1)
    s.update(0.0, {"p": (0.0, 0.0)})
    s.update(0.4, {"p": (1.0, 2.0)})
    s.update(1.2, {"p": (3.0, 6.0)})  # 0.8 s gap: sample at 0.8 interpolated
    times, pos = s.history("p")
    np.testing.assert_allclose(times, [0.0, 0.4, 0.8, 1.2])
    np.testing.assert_allclose(pos, [[0, 0], [1, 2], [2, 4], [3, 6]])
    s.update(2.6, {"p": (9.0, 9.0)})  # 1.4 s > max_gap: restart from this detection
    assert len(s.history("p")[0]) == 0  # 2.6 is off the grid (2.4, 2.8): no sample yet
    s.update(3.0, {"p": (11.0, 9.0)})  # grid point 2.8 interpolated between 2.6 and 3.0
    times, pos = s.history("p")
    np.testing.assert_allclose(times, [2.8])
    np.testing.assert_allclose(pos, [[10.0, 9.0]])


def test_off_grid_camera_resampled_by_time():
    s = make(origin=0.0, min_history=1)
    s.update(0.1, {1: (1.0, 0.0)})
    s.update(0.3, {1: (3.0, 0.0)})
    s.update(0.5, {1: (5.0, 0.0)})  # grid point 0.4 lies between 0.3 and 0.5 -> x = 4
    times, pos = s.history(1)
    np.testing.assert_allclose(times, [0.4])
    np.testing.assert_allclose(pos, [[4.0, 0.0]])


def test_timeout_eviction_and_boundary():
    s = make(max_gap=1.0, timeout=1.0, origin=0.0)
    s.update(0.0, {"gone": (0, 0), "stay": (0, 0)})
    s.update(1.0, {"stay": (1, 1)})  # "gone" unseen for exactly timeout: kept
    assert "gone" in s
    s.update(1.2, {"stay": (1, 1)})  # now 1.2 s: dropped
    assert "gone" not in s and "stay" in s and len(s) == 1


def test_missing_track_absent_then_rejoins_with_interpolated_history():
    s = make(max_gap=1.0)
    for k in range(T_IN):
        r = s.update(k / FPS, {"a": (k, 0.0), "b": (k, 1.0)})
    assert set(r.ids) == {"a", "b"}
    r = s.update(T_IN / FPS, {"a": (T_IN, 0.0)})
    assert set(r.ids) == {"a"}
    r = s.update((T_IN + 1) / FPS, {"a": (T_IN + 1, 0.0), "b": (T_IN + 1, 1.0)})
    assert set(r.ids) == {"a", "b"}
    np.testing.assert_allclose(s.history("b")[1][:, 0], np.arange(2, T_IN + 2))


# ------------------------------------------------------------------ bounds and memory
def test_max_tracks_drops_least_recently_seen_not_in_update():
    s = make(max_tracks=4, timeout=100.0, max_gap=100.0)
    s.update(0.0, {1: (0, 0), 2: (0, 0)})
    s.update(0.4, {3: (0, 0), 4: (0, 0)})
    s.update(0.8, {2: (0, 0), 5: (0, 0), 6: (0, 0)})  # needs 2 rooms: 1 then 3 (oldest) go
    assert sorted(s.track_ids) == [2, 4, 5, 6]
    assert s.capacity <= 4
    before = s.snapshot()
    with pytest.raises(InputError, match="max_tracks=4"):
        s.update_arrays(1.2, list(range(10, 15)), np.zeros((5, 2)))
    assert s.snapshot() == before


def test_memory_bounded_under_churn():
    s = make(timeout=1.0, max_gap=1.0, max_tracks=1000)
    rng = np.random.default_rng(0)
    next_id, live = 0, []
    caps = []
    for k in range(1500):
        if rng.random() < 0.3 or len(live) < 20:
            live.append(next_id)
            next_id += 1
        if len(live) > 20:
            live.pop(int(rng.integers(len(live))))
        s.update_arrays(k / FPS, live, rng.normal(size=(len(live), 2)))
        caps.append(s.capacity)
    assert next_id > 400
    assert len(s) <= 20 + 3 * 3  # live tracks + those inside the timeout
    assert max(caps) <= 64 and caps[-1] == caps[300]


def test_tens_of_thousands_of_ids():
    n = 30000
    fn = Counting()
    s = make(fn, max_tracks=40000, min_history=1)
    ids = ["id%d" % i for i in range(n)]
    xy = np.random.default_rng(1).normal(size=(n, 2))
    r1 = s.update_arrays(0.0, ids, xy)
    r2 = s.update_arrays(0.4, np.arange(n), xy)  # a second, disjoint id set (ints)
    assert len(s) == 40000 and "id0" not in s and 0 in s  # 20000 oldest (not in update) dropped
    assert len(r1) == n and len(r2) == n and fn.calls == 2
    assert s.capacity <= 40000


def test_ids_of_any_hashable_type():
    s = make(min_history=1)
    ids = [None, ("a", 1), frozenset({2}), "s", b"b", 3, 2.5, True]
    r = s.update_arrays(0.0, ids, np.zeros((len(ids), 2)))
    assert set(r.ids) == set(ids)
    r = s.update_arrays(0.4, np.array([3, 4]), np.ones((2, 2)))  # numpy ints match Python ints
    assert 3 in r and 4 in r and all(type(i) is int for i in r.ids)
    assert len(s) == len(ids) + 1


# ------------------------------------------------------------------ new-track policy
def test_early_prediction_padding():
    fn = Counting()
    s = make(fn, min_history=3, pad="velocity")
    r = s.update(0.0, {"a": (0.0, 0.0)})
    r = s.update(0.4, {"a": (1.0, 0.5)})
    assert len(r) == 0 and fn.calls == 0
    r = s.update(0.8, {"a": (2.0, 1.0)})
    assert r.observed.tolist() == [3]
    truth = np.stack([np.arange(-5, 3), 0.5 * np.arange(-5, 3)], axis=1)  # back-extrapolated line
    np.testing.assert_array_equal(r["a"], cv_truth(truth))
    rep = make(min_history=2, pad="repeat")
    rep.update(0.0, {"a": (0.0, 0.0)})
    r = rep.update(0.4, {"a": (1.0, 0.5)})
    np.testing.assert_array_equal(r["a"], cv_truth([[0, 0]] * 7 + [[1.0, 0.5]]))


# ------------------------------------------------------------------ one call per frame, caching
def test_one_predict_call_per_model_frame_at_30fps():
    fn = Counting()
    s = make(fn)
    results = []
    for f in range(30 * 8):
        results.append(s.update(f / 30, {i: (f / 30 * i, 1.0) for i in range(3)}))
    grid_points_with_window = int(8 * FPS) - T_IN + 1
    assert fn.calls == grid_points_with_window and set(fn.sizes) == {3}
    assert results[-1] is results[-2]  # same grid cell: cached, identical object
    # a track joining inside the cell changes the graph: predicted again, all together
    for k in range(T_IN):
        s.update(8.0 + k / FPS + 1e-3, {i: (i, 1.0) for i in range(3)})
    calls = fn.calls
    s.update(8.0 + T_IN / FPS + 0.01, {0: (0, 1.0), 1: (1, 1.0)})
    s.update(8.0 + T_IN / FPS + 0.05, {2: (2, 1.0)})
    assert fn.calls == calls + 2 and fn.sizes[-1] == 3


def test_result_is_read_only_mapping():
    s = make(min_history=1)
    r = s.update(0.0, {"a": (1.0, 2.0)})
    assert isinstance(r, StreamResult) and len(r) == 1 and list(r) == ["a"]
    assert r.get("zzz") is None and [] not in r
    with pytest.raises(ValueError):
        r.positions[0, 0, 0] = 5.0
    with pytest.raises(AttributeError):
        r.ids = ()
    assert r.positions.dtype == np.float32 and r.times.shape == (T_OUT,)
    s.reset()
    assert len(s) == 0 and s.snapshot()["origin"] is None
    assert "a" in s.update(-5.0, {"a": (0.0, 0.0)})  # a fresh grid: earlier timestamps are fine now


# ------------------------------------------------------------------ predict_fn misbehaving
def test_bad_predict_fn_output_raises_model_error_and_recovers():
    mode = {"m": "shape"}

    def flaky(w):
        if mode["m"] == "shape":
            return np.zeros((len(w), T_OUT))
        if mode["m"] == "nan":
            out = stand_in(w)
            out[0, 0, 0] = np.nan
            return out
        if mode["m"] == "raise":
            raise RuntimeError("model down")
        if mode["m"] == "input":  # e.g. Predictor's speed check: must not read as "rejected"
            raise InputError("median speed too high")
        return stand_in(w)

    s = make(flaky, min_history=1)
    with pytest.raises(ModelError, match="shape"):
        s.update(0.0, {"a": (0, 0)})
    assert "a" in s  # the valid detection was kept
    mode["m"] = "nan"
    with pytest.raises(ModelError, match="non-finite"):
        s.update(0.4, {"a": (1, 0)})
    mode["m"] = "raise"
    with pytest.raises(ModelError, match="model down") as info:
        s.update(0.8, {"a": (2, 0)})
    assert isinstance(info.value.__cause__, RuntimeError)
    mode["m"] = "input"
    with pytest.raises(ModelError, match="median speed"):
        s.update(0.85, {"a": (2.1, 0)})
    assert s.history("a")[1][-1].tolist() == [2.0, 0.0]  # the detections were kept
    mode["m"] = "ok"
    r = s.update(0.9, {"a": (2.2, 0)})  # same cell as 0.8: recomputed, not a stale cache
    assert "a" in r and np.isfinite(r.positions).all()


def test_constructor_validation():
    for kw in [dict(t_in=0), dict(fps=0.0), dict(fps=float("nan")), dict(max_gap=-1.0),
               dict(timeout=0.0), dict(min_history=0), dict(min_history=T_IN + 1), dict(pad="zero"),
               dict(max_tracks=0), dict(origin=float("inf")), dict(t_out=True)]:
        args = dict(t_in=T_IN, t_out=T_OUT, fps=FPS)
        args.update(kw)
        with pytest.raises(InputError):
            TrackStream(stand_in, args.pop("t_in"), args.pop("t_out"), args.pop("fps"), **args)
    with pytest.raises(InputError, match="callable"):
        TrackStream(None, T_IN, T_OUT, FPS)


# ------------------------------------------------------------------ threads
def test_concurrent_updates_are_serialized():
    active = {"n": 0, "max": 0}
    guard = threading.Lock()

    def slow(w):
        with guard:
            active["n"] += 1
            active["max"] = max(active["max"], active["n"])
        out = stand_in(w)
        with guard:
            active["n"] -= 1
        return out

    s = make(slow, min_history=1)
    clock = iter(range(10 ** 6))
    clock_lock = threading.Lock()
    errors, accepted = [], []

    def worker(wid):
        rng = np.random.default_rng(wid)
        for _ in range(150):
            with clock_lock:
                t = next(clock) / 10.0
            try:
                r = s.update_arrays(t, [wid, 100 + wid], rng.normal(size=(2, 2)))
                assert np.isfinite(r.positions).all()
                accepted.append(t)
            except InputError as exc:  # a later timestamp won the lock first: legit refusal
                assert "strictly increase" in str(exc)
            except Exception as exc:  # anything else is a bug
                errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors and active["max"] == 1 and len(accepted) > 0
    snap = s.snapshot()
    assert snap["last_t"] == max(accepted)
    assert len(snap["tracks"]) == len(s) <= 8


# ------------------------------------------------------------------ short soak
def test_short_soak_with_churn():
    fn = Counting()
    s = make(fn, max_tracks=64)
    rng = np.random.default_rng(7)
    live = {i: rng.normal(size=2) * 5 for i in range(20)}
    vel = {i: rng.normal(size=2) for i in live}
    next_id = 20
    t = 0.0
    for step in range(3000):
        t += 1 / 10.0 + rng.uniform(-0.02, 0.02)  # jittery 10 FPS camera
        for tid in list(live):
            if rng.random() < 0.01:
                del live[tid], vel[tid]
                live[next_id], vel[next_id] = rng.normal(size=2) * 5, rng.normal(size=2)
                next_id += 1
        for tid in live:
            live[tid] = live[tid] + vel[tid] * 0.1
        shown = {tid: tuple(p) for tid, p in live.items() if rng.random() > 0.05}
        if step % 97 == 0:
            with pytest.raises(InputError):
                s.update(t, {**shown, "bad": (np.nan, 0)})
        r = s.update(t, shown)
        assert np.isfinite(r.positions).all()
    assert next_id > 400 and len(s) <= 64 and s.capacity <= 64
    assert fn.calls > 0.9 * 3000 * FPS / 10


# ------------------------------------------------------------------ with the real model, when built
def test_streaming_equals_batch_with_real_model():
    try:
        from pishgu_edge import Predictor

        model = Predictor("eth-paper")
    except Exception as exc:  # the runtime or its bundled model is not available in this checkout
        pytest.skip("real model unavailable: %s" % exc)
    spec = model.spec
    stream = model.stream()
    rng = np.random.default_rng(3)
    start = rng.normal(size=(4, 2)) * 3
    vel = rng.normal(size=(4, 2))
    paths = start[:, None, :] + vel[:, None, :] * (np.arange(spec.t_in + 3) / spec.fps)[None, :, None]
    for k in range(spec.t_in + 3):
        res = stream.update_arrays(k / spec.fps, ["p%d" % i for i in range(4)], paths[:, k])
    assert len(res) == 4
    rows = [int(tid[1:]) for tid in res.ids]
    windows = paths[rows, -spec.t_in:].astype(np.float32)
    np.testing.assert_allclose(res.positions, model.predict(windows), rtol=1e-6, atol=1e-5)


# ------------------------------------------------------------------ the per-track speed gate (issue 10, defect 1)
def _walkers(frame, jump_at=None, n=2):
    """n pedestrians at 30 FPS, 1.2 m/s; from frame `jump_at` on, track 'a' is reported 1 km away
    (a tracker's id switch)."""
    t = frame / 30.0
    out = {"a": (1.2 * t, 0.0), "b": (5.0, 1.2 * t), "c": (2.0 - 1.2 * t, 3.0)}
    out = {k: out[k] for k in "abc"[:n]}
    if jump_at is not None and frame >= jump_at:
        out["a"] = (1000.0 + 1.2 * t, 0.0)
    return out


def test_one_jumping_track_restarts_alone_the_other_is_predicted_with_the_real_model():
    """Two tracks at 30 FPS, 'a' jumps 1 km: 'b' keeps its predictions at every model step, 'a' is
    restarted (named in the result, counted) and predicted again from its new place once its window
    is full. Before: every update raised ModelError from then on."""
    from pishgu_edge import Predictor

    stream = Predictor("zara1").stream()
    assert stream.max_speed == 15.0  # the model's kind: pedestrians
    jump, restarted_at = 150, []
    for frame in range(30 * 12):
        result = stream.update(frame / 30.0, _walkers(frame, jump))
        if result.restarted:
            restarted_at.append((frame, result.restarted))
        if frame >= 100 and abs(frame / 30.0 * 2.5 - round(frame / 30.0 * 2.5)) < 1e-6:
            assert "b" in result  # every model step: one bad track never blanks the frame
    # frame 150 lies between grid points (every 12 frames): the gate acts at the next one, frame 156
    assert restarted_at == [(156, ("a",))] and stream.speed_restarts == 1
    assert "a" in result and result["a"][0][0] > 990  # predicted from where it is now, not from a mix
    assert abs(float(result["b"][-1][1]) - 1.2 * (result.times[-1])) < 2.0


def test_a_jump_among_three_never_enters_a_window():
    """With 3 tracks the jump used to be interpolated as motion; now every window the model sees
    moves at a plausible speed."""
    seen = []

    def fn(windows):
        seen.append(np.abs(np.diff(windows, axis=1)).max())
        return stand_in(windows)

    s = make(fn, max_speed=15.0)
    for frame in range(30 * 10):
        r = s.update(frame / 30.0, _walkers(frame, 100, n=3))
    assert max(seen) <= 15.0 / FPS + 1e-4 and s.speed_restarts == 1
    assert set(r.ids) == {"a", "b", "c"} and r["a"][0][0] > 990


def test_gate_ignores_high_rate_jitter_and_is_off_by_default():
    rng = np.random.default_rng(0)
    gated, plain = make(max_speed=15.0), make()
    for frame in range(30 * 8):
        t = frame / 30.0
        det = {i: (1.4 * t + rng.normal(0, 0.3), i * 3.0 + rng.normal(0, 0.3)) for i in range(4)}
        gated.update(t, det)
        plain.update(t, _walkers(frame, 60))
    assert gated.speed_restarts == 0 and plain.speed_restarts == 0 and plain.max_speed is None


def test_most_tracks_too_fast_is_a_units_error():
    """Pixels (or centimetres) into a metres model: not a glitch of one track but of all of them."""
    s = make(max_speed=15.0)
    with pytest.raises(ModelError, match=r"3 of the 3 tracks.*median speed.*wrong units"):
        for k in range(10):
            s.update(k / FPS, {i: (100.0 * k, 40.0 * i) for i in range(3)})
    assert s.speed_restarts == 6  # restarted once quietly, then again: accepted, not rejected
    assert k == 2


def test_two_tracks_swapping_ids_once_are_restarted_without_an_error():
    s = make(max_speed=15.0, min_history=1)
    for k in range(12):
        a, b = (0.5 * k, 0.0), (300.0, 0.5 * k)
        r = s.update(k / FPS, {"a": b, "b": a} if k >= 6 else {"a": a, "b": b})  # the tracker swaps them at k = 6
        assert set(r.ids) == {"a", "b"}
        assert r.restarted == (("a", "b") if k == 6 else ())
    assert s.speed_restarts == 2


def test_gate_also_catches_a_jump_across_several_grid_steps():
    s = make(max_speed=15.0, max_gap=2.0, min_history=1)
    for k in range(4):
        s.update(k / FPS, {"a": (k * 0.5, 0.0)})
    r = s.update(7 / FPS, {"a": (500.0, 0.0)})  # three missed steps, then 500 m away
    assert r.restarted == ("a",) and s.history("a")[1].tolist() == [[500.0, 0.0]]
    s2 = make(max_speed=15.0, max_gap=2.0, min_history=1)
    for k in range(4):
        s2.update(k / FPS, {"a": (k * 0.5, 0.0)})
    assert s2.update(7 / FPS, {"a": (3.5, 0.0)}).restarted == ()  # bridged: 1.25 m per step


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "15", True])
def test_max_speed_and_retime_validation(bad):
    with pytest.raises(InputError, match="max_speed"):
        make(max_speed=bad)
    with pytest.raises(InputError, match="retime"):
        make(retime="yes")


# ------------------------------------------------------------------ fresh results at the camera's rate
def _line(t, i):
    return (1.0 + 1.1 * t + 0.1 * np.sin(t), 2.0 * i - 0.7 * t)


def test_retimed_results_at_grid_points_equal_the_plain_ones_and_slide_between():
    plain, fresh = make(), make(retime=True)
    for frame in range(30 * 6):
        t = frame / 30.0
        det = {i: _line(t, i) for i in range(3)}
        a, b = plain.update(t, det), fresh.update(t, det)
        assert b.time == t and np.allclose(b.times, t + np.arange(1, T_OUT + 1) / FPS)
        if not len(a):
            continue
        assert sorted(b.ids) == sorted(a.ids) and not b.coasting.any()
        age = t - a.time
        np.testing.assert_allclose(b.age, age, atol=1e-9)
        for tid in a.ids:
            # the plain path with the window's last sample in front, sampled at t + j / fps
            path = np.vstack([plain.history(tid)[1][-1], a[tid]]).astype(np.float64)
            grid = a.time + np.arange(T_OUT + 1) / FPS
            q = np.minimum((b.times - a.time) * FPS, T_OUT)  # past the horizon: its last point, held
            i = np.minimum(np.floor(q).astype(int), T_OUT - 1)
            want = path[i] + (q - i)[:, None] * (path[i + 1] - path[i])
            np.testing.assert_allclose(b[tid], want, atol=1e-4)
            if age < 1e-9:
                np.testing.assert_allclose(b[tid], a[tid], atol=1e-5)
            assert grid[0] == a.time


def test_occluded_track_coasts_for_max_gap_then_leaves():
    fn = Counting()
    s = make(fn, retime=True, max_gap=1.0, timeout=5.0)
    last_seen = None
    for frame in range(30 * 8):
        t = frame / 30.0
        det = {i: _line(t, i) for i in range(2)}
        if t >= 5.0:
            del det[1]
        else:
            last_seen = t
        r = s.update(t, det)
        if t < 5.0 and len(r) == 2:
            before = r
        if 5.0 <= t:
            coasting = dict(zip(r.ids, r.coasting.tolist()))
            if math.floor(t * FPS + 1e-9) == math.floor(last_seen * FPS):  # still in the model frame at 4.8 s
                assert coasting == {0: False, 1: False}
            elif t - last_seen <= 1.0 - 1e-9:
                assert coasting == {0: False, 1: True}
                assert r.age[r.ids.index(1)] > r.age[r.ids.index(0)] - 1e-12
            elif t - last_seen > 1.0 + 1e-6:
                assert coasting == {0: False}
    assert before.coasting.tolist() == [False, False]
    assert fn.calls <= 8 * FPS + 3  # still about one model call per model step


def test_restarted_track_does_not_coast_on_its_old_prediction():
    s = make(retime=True, max_speed=15.0, max_gap=1.0)
    for frame in range(30 * 5):
        s.update(frame / 30.0, _walkers(frame, n=3))
    r = s.update(5.2, {**_walkers(156, n=3), "a": (900.0, 0.0)})  # on the next grid point
    assert r.restarted == ("a",) and "a" not in r and {"b", "c"} <= set(r)


def test_rejected_updates_leave_a_retiming_gated_stream_unchanged():
    s = make(retime=True, max_speed=15.0, min_history=2)
    for k in range(30):
        s.update(k / 30.0, {"a": (k / 30.0, 0.0), "b": (0.0, k / 30.0)})
    before = s.snapshot()
    with pytest.raises(InputError):
        s.update(31 / 30.0, {"a": (np.nan, 0.0), "b": (500.0, 0.0)})
    with pytest.raises(InputError):
        s.update(0.5, {"a": (900.0, 0.0)})
    assert s.snapshot() == before
