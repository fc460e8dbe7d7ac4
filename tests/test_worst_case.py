"""Issue 18, worst cases: no input makes the runtime quadratic, unbounded or quietly wrong."""
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pishgu_edge.neighbours as nb
from pishgu_edge import Predictor
from pishgu_edge.errors import DataError, InputError
from pishgu_edge.geometry import Homography
from pishgu_edge.neighbours import neighbour_lists
from pishgu_edge.tracks import TrackStream


def exact_lists(xy, radius, k, frame):
    """The documented rule by brute force: the k smallest (float64 squared distance, index) within the radius."""
    xy = np.asarray(xy, np.float64)
    out = np.full((len(xy), k), -1)
    for i in range(len(xy)):
        d2 = np.square(xy - xy[i]).sum(-1)
        near = np.flatnonzero((d2 < radius * radius) & (frame == frame[i]))
        near = near[near != i]
        near = near[np.lexsort((near, d2[near]))][:k]
        out[i, :len(near)] = near
    return out


def same_sets(got, want):
    return all(set(a[a >= 0].tolist()) == set(b[b >= 0].tolist()) for a, b in zip(got, want))


# ---- 1. neighbour search: exact, ties to the lower index, O(n K) -------------------------------------------
@settings(max_examples=80, deadline=None)
@given(n=st.integers(2, 90), k=st.integers(1, 20), radius=st.floats(0.3, 6), frames=st.integers(1, 3),
       seed=st.integers(0, 2 ** 16), layout=st.sampled_from(["lattice", "clumps", "colocated", "rounded"]),
       tree=st.booleans())
def test_lists_follow_the_tie_rule_exactly(n, k, radius, frames, seed, layout, tree):
    rng = np.random.default_rng(seed)
    xy = {"lattice": lambda: rng.integers(0, 5, (n, 2)).astype(float),  # duplicates and equal distances
          "clumps": lambda: rng.integers(0, 3, (n, 2)) * 1.5 + rng.integers(0, 2, (n, 2)) * 0.25,
          "colocated": lambda: np.zeros((n, 2)),
          "rounded": lambda: rng.uniform(0, 8, (n, 2)).round(1)}[layout]()
    frame = rng.integers(0, frames, n)
    saved, nb.DENSE_MAX = nb.DENSE_MAX, (-1 if tree else 10 ** 9)
    try:
        got = neighbour_lists(xy, radius, k, frame)
    finally:
        nb.DENSE_MAX = saved
    assert same_sets(got, exact_lists(xy, radius, k, frame))


def test_a_lattice_beyond_the_dense_path_keeps_the_lower_index_of_equal_distances():
    xy = np.stack(np.meshgrid(np.arange(24.0), np.arange(24.0)), -1).reshape(-1, 2)  # 576 > DENSE_MAX
    order = np.random.default_rng(0).permutation(len(xy))
    xy = xy[order]  # index order unrelated to space
    lists = neighbour_lists(xy, 3.0, 16)  # 12 within 2, then 4 of the 8 at sqrt(5): the 4 lowest indices
    assert same_sets(lists, exact_lists(xy, 3.0, 16, np.zeros(len(xy), int)))


def test_colocated_subjects_cost_linear_memory_and_take_the_lowest_indices():
    n = 3000  # today's cell grid builds all n^2 = 9M pairs here (~300 MB); 40,000 asked for 11.9 GiB
    neighbour_lists(np.zeros((10, 2)), 10.0, 16)
    tracemalloc.start()
    try:
        lists = neighbour_lists(np.zeros((n, 2)), 10.0, 16)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, f"{peak / 1e6:.0f} MB for {n} co-located subjects"
    want = np.array([[j for j in range(17) if j != i][:16] for i in range(n)])
    assert np.array_equal(np.sort(lists, 1), want)


def test_a_dense_crowd_costs_linear_memory():
    rng = np.random.default_rng(0)
    n = 20000  # 140,000 over 300 m x 300 m, in a 113 m square: ~490 within the radius of each
    xy = rng.uniform(0, 300 * np.sqrt(n / 140000), (n, 2))
    tracemalloc.start()
    try:
        lists = neighbour_lists(xy, 10.0, 16)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 40e6, f"{peak / 1e6:.0f} MB"
    sample = rng.choice(n, 50, replace=False)
    for i in sample:
        d2 = np.square(xy - xy[i]).sum(-1)
        d2[i] = np.inf
        assert set(lists[i].tolist()) == set(np.argsort(d2, kind="stable")[:16].tolist())


# ---- 2. frame-size guard ---------------------------------------------------------------------------------
def test_max_subjects_bounds_every_call():
    from pishgu_edge.checks import MAX_SUBJECTS

    assert Predictor("eth").max_subjects == MAX_SUBJECTS == 200_000
    p = Predictor("eth", max_subjects=10)
    x = np.cumsum(np.random.default_rng(0).normal(0, 0.3, (11, 8, 2)), 1).astype(np.float32)
    assert p.predict(x[:10]).shape == (10, 12, 2)
    with pytest.raises(InputError, match="11 subjects .* limit of 10"):
        p.predict(x)
    with pytest.raises(InputError, match="16 subjects .* limit of 10"):
        p.predict_frames([x[:8], x[:8]])
    for bad in (0, -1, 2.5, True):
        with pytest.raises(Exception, match="max_subjects"):
            Predictor("eth", max_subjects=bad)


def test_the_service_uses_a_smaller_bound():
    serve = pytest.importorskip("pishgu_edge.serve")
    from pishgu_edge.checks import MAX_SUBJECTS

    assert serve.MAX_SUBJECTS < MAX_SUBJECTS
    assert "max_subjects=MAX_SUBJECTS" in open(serve.__file__).read()


# ---- 6. positions: real numbers within +-1e9 --------------------------------------------------------------
def _walk(n):
    return np.cumsum(np.random.default_rng(n).normal(0, 0.3, (n, 8, 2)), 1)


@pytest.mark.parametrize("model", ["eth", "zara1-paper"])
@pytest.mark.parametrize("case", ["bool_in_list", "numpy_bool_in_list", "complex_in_list", "far", "far_float64",
                                  "far_in_mapping", "far_in_a_frame"])
def test_positions_must_be_real_and_within_the_coordinate_limit(model, case):
    p = Predictor(model)
    x = _walk(3)
    rows = x.tolist()
    if case == "bool_in_list":
        rows[1][2][0] = True
        call, match = (lambda: p.predict(rows)), "real numbers.*bool"
    elif case == "numpy_bool_in_list":
        rows[0][0][1] = np.bool_(False)
        call, match = (lambda: p.predict(rows)), "real numbers.*bool"
    elif case == "complex_in_list":
        rows[2][5][1] = 1 + 2j
        call, match = (lambda: p.predict(rows)), "complex"
    elif case == "far":
        call, match = (lambda: p.predict(np.full((2, 8, 2), 1e38, np.float32))), r"within \+-1e\+09"
    elif case == "far_float64":
        y = x.copy()
        y[2, 7, 0] = -2e9
        call, match = (lambda: p.predict(y)), r"-2e\+09 at index \[2, 7, 0\]; coordinates must lie within \+-1e\+09"
    elif case == "far_in_mapping":
        call, match = (lambda: p.predict({"a": x[0], "b": (x[1] + 5e9).tolist()})), r"within \+-1e\+09"
    else:
        call, match = (lambda: p.predict_frames([x, x + 5e9])), r"frame 1: .*within \+-1e\+09"
    with pytest.raises(InputError, match=match):
        call()


# ---- 3. homography files: plain decimals only, complex refused ------------------------------------------
@pytest.mark.parametrize("field", ["1_0", "\uff11", "\u0663", "inf", "-Infinity", "nan", "0x10", "1e", ".", "+-1"])
def test_homography_files_take_plain_decimal_numbers_only(tmp_path, field):
    p = tmp_path / "H.txt"
    p.write_text(f"1 0 0\n0 {field} 0\n0 0 1\n", encoding="utf-8")
    with pytest.raises(DataError, match=r"H\.txt:2: .*plain decimal"):
        Homography.from_file(p)


def test_plain_decimal_forms_are_read(tmp_path):
    p = tmp_path / "H.txt"
    p.write_text("1.0 -0 +.5\n2e-3 1. 3E+2\n0 0 1\n")
    np.testing.assert_array_equal(Homography.from_file(p).matrix * 300,
                                  [[1, 0, 0.5], [2e-3, 1, 300], [0, 0, 1]])


def test_complex_homography_and_points_are_refused():
    with pytest.raises(InputError, match="complex"):
        Homography(np.eye(3) + 1j * np.eye(3))
    with pytest.raises(InputError, match="complex"):
        Homography(np.eye(3, dtype=complex))  # even with zero imaginary parts: no quiet conversion
    with pytest.raises(InputError, match="complex"):
        Homography.from_points(np.zeros((4, 2), complex), np.zeros((4, 2)))


# ---- 4. a robust from_points ------------------------------------------------------------------------------
KNOWN_H = np.array([[2.8128700e-02, 2.0091900e-03, -4.6693600e+00],
                    [8.0625700e-04, 2.5195500e-02, -5.0608800e+00],
                    [3.4555400e-04, 9.2512200e-05, 4.6255300e-01]])


def _pairs(offset, outliers=100, n=1000, seed=1):
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [640, 480], (n, 2))
    truth = Homography(KNOWN_H).to_ground(uv)
    ground = truth + rng.normal(0, 0.002, truth.shape)  # 2 mm measurement noise
    bad = rng.choice(n, outliers, replace=False)
    angle = rng.uniform(0, 2 * np.pi, outliers)
    ground[bad] += offset * np.c_[np.cos(angle), np.sin(angle)]
    inlier = np.ones(n, bool)
    inlier[bad] = False
    return uv, ground, truth, inlier


@pytest.mark.parametrize("offset", [5.0, 20.0])
def test_from_points_ignores_outliers_and_reports_them(offset):
    uv, ground, truth, inlier = _pairs(offset)
    h = Homography.from_points(uv, ground)  # 20 m: once a misleading "beyond the horizon" error
    error = np.linalg.norm(h.to_ground(uv[inlier]) - truth[inlier], axis=1)
    assert error.max() < 0.01, error.max()
    assert np.array_equal(h.fit.inliers, inlier)
    assert h.fit.residuals.shape == (1000,) and (h.fit.residuals[~inlier] > 1.0).all()
    assert (h.fit.residuals[inlier] <= h.fit.threshold).all()
    again = Homography.from_points(uv, ground)
    np.testing.assert_array_equal(again.matrix, h.matrix)  # seeded: the same points, the same answer


def test_from_points_refuses_a_fit_most_points_disagree_with():
    uv, ground, _, _ = _pairs(5.0, outliers=600)
    with pytest.raises(InputError, match=r"fits most of the points: at best \d+ of 1000"):
        Homography.from_points(uv, ground)


def test_from_points_on_exact_points_reports_zero_residuals():
    uv = np.random.default_rng(2).uniform([0, 0], [640, 480], (30, 2))
    h = Homography.from_points(uv, Homography(KNOWN_H).to_ground(uv))
    assert h.fit.inliers.all() and h.fit.residuals.max() < 1e-9
    assert Homography(KNOWN_H).fit is None


# ---- 5. coasting never runs past the predicted path -------------------------------------------------------
T_IN, T_OUT, FPS = 8, 12, 2.5


def _constant_velocity(windows):
    step = windows[:, -1] - windows[:, -2]
    return windows[:, -1:] + step[:, None] * np.arange(1, T_OUT + 1)[None, :, None]


def test_coasting_stops_at_the_prediction_horizon_and_never_extrapolates():
    stream = TrackStream(_constant_velocity, T_IN, T_OUT, FPS, retime=True, max_gap=30.0, timeout=60.0)
    last_prediction, seen_coasting = None, False
    for frame in range(30 * 20):
        t = frame / 30.0
        det = {"b": (0.0, 1.0 * t)}
        if t < 6.0:
            det["a"] = (1.0 * t, 0.0)  # 1 m/s along x, then occluded for good
        r = stream.update(t, det)
        if "a" not in r:
            assert t >= 6.0 or last_prediction is None  # not yet predicted, or dropped
            continue
        i = r.ids.index("a")
        if not r.coasting[i]:
            last_prediction = t - r.age[i]
            continue
        seen_coasting = True
        assert r.age[i] <= T_OUT / FPS + 1e-9  # within its prediction's horizon
        end = (last_prediction + T_OUT / FPS) * 1.0  # where the predicted path ends (x at 1 m/s)
        assert r["a"][:, 0].max() <= end + 1e-3  # never past it
    assert seen_coasting
    assert "a" not in r  # 14 s after its last detection, max_gap 30 s: its prediction ran out at 4.8 s


@pytest.mark.parametrize("model", ["eth", "pedestrian", "us101", "vehicle"])
def test_a_large_frame_runs_in_row_blocks_with_the_same_result(model, monkeypatch):
    """Frames beyond BLOCK_ROWS run block by block (bounded memory); each block carries its rows' neighbours, so
    every subject gets what the whole frame gives it (documented to float32 rounding: bit-equal for most models, and
    for `vehicle` up to a few coordinates in 35,000 one float32 step apart, as another batch size may sum in another
    order: two on the eleventh session's file, none on the twelfth's, measured)."""
    import pishgu_edge.predictor as predictor_module

    p = Predictor(model)
    rng = np.random.default_rng(1)
    side = 3000.0 if model in ("us101", "vehicle") else 60.0
    steps = np.arange(p.spec.t_in)[None, :, None] * rng.normal(0, 0.4, (700, 1, 2))
    x = (rng.uniform(0, side, (700, 1, 2)) + steps).astype(np.float32)
    x[:40] = x[0]  # a co-located group: its lists point outside most blocks
    whole = p.predict(x)
    frames = [x[:300], x[300:]]
    whole_frames = p.predict_frames(frames)
    monkeypatch.setattr(predictor_module, "BLOCK_ROWS", 37)
    rtol = 2.5e-7 if model == "vehicle" else 0.0  # 2 float32 steps for vehicle; the others as before
    np.testing.assert_allclose(p.predict(x), whole, rtol=rtol, atol=2e-6)
    for got, want in zip(p.predict_frames(frames), whole_frames):
        np.testing.assert_allclose(got, want, rtol=rtol, atol=2e-6)


@pytest.mark.parametrize("detection", [(True, 0.5), (0.5, np.bool_(False))])
def test_streams_refuse_bools_mixed_into_detections_like_predict(detection):
    stream = Predictor("eth").stream()
    with pytest.raises(InputError, match="real numbers .int or float., got a bool"):
        stream.update(0.0, {1: detection})
    with pytest.raises(InputError, match="real numbers .int or float., got a bool"):
        stream.update_arrays(0.0, [1], [list(detection)])
    with pytest.raises(InputError, match="real numbers .int or float., got a bool"):
        Predictor("eth").predict([[list(detection)] * 8])
