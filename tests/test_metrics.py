import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pishgu_edge.errors import InputError
from pishgu_edge.metrics import ade, constant_velocity, displacement, fde, horizon_step, rmse_at


def test_ade_fde_known_values():
    true = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[0, :, 0] = [3, 0, 6]  # errors 3, 0, 6
    pred[1, :, 1] = [0, 4, 8]  # errors 0, 4, 8
    assert ade(pred, true) == pytest.approx(21 / 6)
    assert fde(pred, true) == pytest.approx(7.0)
    pred[1, 2] = [3, 4]
    assert fde(pred, true) == pytest.approx(5.5)
    np.testing.assert_allclose(displacement(pred, true), [[3, 0, 6], [0, 4, 5]])
    # one subject, (T, 2)
    assert ade(pred[0], true[0]) == pytest.approx(3.0)
    assert isinstance(ade(pred, true), float)


def test_rmse_at():
    t = np.zeros((2, 25, 2), np.float32)
    p = np.zeros_like(t)
    p[0, 4] = [3, 4]  # 5 m at step 5 = 0.5 s
    p[1, 4] = [0, 1]
    p[:, 24, 0] = 2.0
    assert rmse_at(p, t, 10.0, 0.5) == pytest.approx(np.sqrt((25 + 1) / 2))
    assert rmse_at(p, t, 10.0, [0.5, 1.0, 2.5]) == pytest.approx([np.sqrt(13), 0.0, 2.0])
    assert horizon_step(10.0, 2.5, 25) == 24 and horizon_step(2.5, 4.8, 12) == 11
    for bad in (0.0, 0.05, 2.6, 0.45):
        with pytest.raises(InputError, match="horizon"):
            rmse_at(p, t, 10.0, bad)
    with pytest.raises(InputError, match="fps"):
        rmse_at(p, t, 0.0, 0.5)


@pytest.mark.parametrize("pred, true, match", [
    (np.zeros((2, 3, 2)), np.zeros((2, 4, 2)), "differs"),
    (np.zeros((2, 3, 3)), np.zeros((2, 3, 3)), r"\(N, T, 2\)"),
    (np.zeros((2,)), np.zeros((2,)), r"\(N, T, 2\)"),
    (np.zeros((0, 3, 2)), np.zeros((0, 3, 2)), "no samples"),
    (np.full((1, 3, 2), np.nan), np.zeros((1, 3, 2)), "pred holds NaN"),
    (np.zeros((1, 3, 2)), np.full((1, 3, 2), np.inf), "true holds NaN"),
])
def test_metric_validation(pred, true, match):
    for fn in (ade, fde):
        with pytest.raises(InputError, match=match):
            fn(pred, true)
    with pytest.raises(InputError, match=match):
        rmse_at(pred, true, 2.5, 0.4)


def test_constant_velocity():
    obs = np.array([[[0, 0], [1, 2], [2, 4]], [[5, 5], [5, 5], [5, 5]]], np.float32)
    cv = constant_velocity(obs, 3)
    assert cv.dtype == np.float32 and cv.shape == (2, 3, 2)
    np.testing.assert_allclose(cv[0], [[3, 6], [4, 8], [5, 10]])
    np.testing.assert_allclose(cv[1], 5.0)
    assert constant_velocity(obs.astype(np.float64), 1).dtype == np.float64
    assert constant_velocity(obs[0], 2).shape == (2, 2)
    for bad in (np.zeros((2, 1, 2)), np.zeros((2, 3, 3)), np.zeros(4)):
        with pytest.raises(InputError, match="T_in >= 2"):
            constant_velocity(bad, 3)
    for t_out in (0, -1, 2.5, True):
        with pytest.raises(InputError, match="t_out"):
            constant_velocity(obs, t_out)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 5), st.integers(2, 6), st.just(2)),
                  elements=st.floats(-100, 100)),
       st.floats(-3, 3), st.floats(-3, 3), st.integers(1, 8))
def test_cv_exact_on_linear_motion(start, vx, vy, t_out):
    # a subject moving at constant velocity is predicted exactly; metrics are >= 0, FDE of a
    # shifted prediction equals the shift
    t_in = start.shape[1]
    v = np.array([vx, vy])
    k = np.arange(t_in + t_out)[:, None]
    track = start[:, :1, :] + k * v
    pred = constant_velocity(track[:, :t_in], t_out)
    np.testing.assert_allclose(pred, track[:, t_in:], atol=1e-9)
    assert ade(pred, track[:, t_in:]) == pytest.approx(0.0, abs=1e-6)
    assert fde(pred + np.array([3.0, 4.0]), track[:, t_in:]) == pytest.approx(5.0)


def _track(t_in: int, accel: float = 0.0):
    t = np.arange(t_in + 25, dtype=np.float64)
    return np.stack([1.5 * t + 0.5 * accel * t * t, -0.5 * t], -1)[None]


def test_baselines_are_exact_on_their_own_motion():
    from pishgu_edge.metrics import baseline_names, baseline_predict, constant_acceleration

    line, curve = _track(15), _track(15, accel=0.2)
    for name in baseline_names(15):
        np.testing.assert_allclose(baseline_predict(name, line[:, :15], 25), line[:, 15:], atol=1e-9)
    np.testing.assert_allclose(constant_acceleration(curve[:, :15], 25, 4), curve[:, 15:], atol=1e-9)
    assert np.abs(constant_velocity(curve[:, :15], 25, 4) - curve[:, 15:]).max() > 1.0
    # CV over k steps is the mean velocity of the last k steps from the last position
    obs = np.array([[[0, 0], [1, 0], [3, 0], [4, 0], [8, 0]]], np.float32)
    np.testing.assert_allclose(constant_velocity(obs, 1, 4)[0, 0], [10.0, 0.0])
    np.testing.assert_allclose(constant_velocity(obs, 1)[0, 0], [12.0, 0.0])
    assert baseline_names(8) == ("cv1", "cv2", "cv4", "cv7", "ca2", "ca3")
    assert baseline_names(15) == ("cv1", "cv2", "cv4", "cv8", "ca2", "ca3", "ca4", "ca7")


@pytest.mark.parametrize("k,turn", [(2, 0.08), (4, -0.05), (7, 0.02)])
def test_constant_turn_rate_follows_a_circle_and_a_line(k, turn):
    from pishgu_edge.metrics import baseline_predict, constant_turn_rate

    angle = turn * np.arange(15 + 25)
    radius = 1.2 / abs(turn)  # 1.2 m per step along the circle
    circle = (radius * np.stack([np.sin(np.abs(angle)), np.sign(turn) * (1 - np.cos(angle))], -1))[None]
    pred = constant_turn_rate(circle[:, :15], 25, k)
    cv = constant_velocity(circle[:, :15], 25, 1)
    # exact but for the chords' length (k sin(w / 2) / sin(k w / 2) - 1 < 0.3 %)
    assert np.abs(pred - circle[:, 15:]).max() < 0.003 * 1.2 * 25 < 0.1 * np.abs(cv - circle[:, 15:]).max()
    line = _track(15)
    np.testing.assert_allclose(baseline_predict(f"ct{k}", line[:, :15], 25), line[:, 15:], atol=1e-9)
    np.testing.assert_array_equal(constant_turn_rate(np.zeros((3, 15, 2), np.float32), 25, k), 0.0)
    with pytest.raises(InputError, match=f"2 x {k}"):
        constant_turn_rate(np.zeros((1, 2 * k, 2)), 25, k)


@pytest.mark.parametrize("name", ["ca", "cv0", "cvx", "best", "cv\u0663", "", "ca-1", "ct", "ct0"])
def test_unknown_baselines_are_refused(name):
    from pishgu_edge.metrics import baseline_predict

    with pytest.raises(InputError, match="unknown baseline"):
        baseline_predict(name, np.zeros((1, 8, 2)), 12)


def test_baseline_needs_enough_history():
    from pishgu_edge.metrics import baseline_predict

    with pytest.raises(InputError, match="T_in >= 9"):
        baseline_predict("cv8", np.zeros((1, 8, 2)), 12)
    with pytest.raises(InputError, match="2 x 4"):
        baseline_predict("ca4", np.zeros((1, 8, 2)), 12)


def test_noise_is_seeded_and_leaves_the_input_alone():
    from pishgu_edge.metrics import add_noise

    obs = np.zeros((50, 8, 2), np.float32)
    a, b, c = add_noise(obs, 0.1, 3), add_noise(obs, 0.1, 3), add_noise(obs, 0.1, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not obs.any()
    assert a.dtype == np.float32 and abs(a.std() - 0.1) < 0.01
    assert add_noise(obs, 0.0) is obs
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(InputError, match="sigma"):
            add_noise(obs, bad)
