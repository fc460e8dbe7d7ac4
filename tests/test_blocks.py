"""threads > 1: a frame predicted in row blocks on several cores, each block with the rest as context subjects,
frames in groups; and the input screening on frames small and large."""
import threading

import numpy as np
import pytest

from pishgu_edge import InputError, ModelError, Predictor
from pishgu_edge.domains import model_domain
from pishgu_edge.parallel import SPLIT_MIN, block_bounds
from pishgu_edge.timing import synthetic_frames


def _frame(p, n, seed=0):
    return synthetic_frames(model_domain(p.spec), [n], np.random.default_rng(seed))[0]


@pytest.fixture(scope="module")
def ngsim():
    return {threads: Predictor("ngsim-paper", threads=threads) for threads in (1, 2, 3)}


def test_block_bounds_cover_the_frame_and_depend_on_n_and_k_only():
    for n in (SPLIT_MIN, 158, 1001, 4096):
        for k in (2, 3, 4):
            bounds = block_bounds(n, k)
            assert bounds[0] == 0 and bounds[-1] == n and len(bounds) == k + 1
            sizes = np.diff(bounds)
            assert (sizes > 0).all() and sizes[0] >= sizes[1:].max()  # the calling thread's block leads
            assert bounds == block_bounds(n, k)


@pytest.mark.parametrize("n", [SPLIT_MIN - 1, SPLIT_MIN, 158, 700])
def test_blocks_give_the_whole_frames_prediction(ngsim, n):
    x = _frame(ngsim[1], n, n)
    want = ngsim[1].predict(x)
    scale = max(1.0, float(np.abs(want).max()))
    for threads in (2, 3):
        got = ngsim[threads].predict(x)
        assert got.shape == want.shape and np.abs(got - want).max() <= 1e-5 * scale
        assert np.array_equal(got, ngsim[threads].predict(x))  # a fixed split: the same input, the same output
    frames = ngsim[2].predict_frames([x, x[: n // 2]])
    assert np.abs(frames[0] - want).max() <= 1e-5 * scale


def test_concurrent_calls_on_a_block_predictor(ngsim):
    frames = [_frame(ngsim[1], 150 + 7 * k, k) for k in range(6)]
    want = [ngsim[1].predict(x) for x in frames]
    errors = []

    def work(k):
        try:
            for _ in range(10):
                got = ngsim[2].predict(frames[k])
                assert np.abs(got - want[k]).max() <= 1e-5 * max(1.0, float(np.abs(want[k]).max()))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    workers = [threading.Thread(target=work, args=(k,)) for k in range(len(frames))]
    for w in workers:
        w.start()
    for w in workers:
        w.join(60)
    assert not errors and not any(w.is_alive() for w in workers)


def test_a_failing_block_is_a_model_error_and_the_predictor_recovers(ngsim, monkeypatch):
    p = ngsim[2]
    x = _frame(p, 200)

    def broken(*args):
        raise ModelError("block failed")

    monkeypatch.setattr(p._threads.sessions[1], "run", broken)
    with pytest.raises(ModelError, match="block failed"):
        p.predict(x)
    monkeypatch.undo()
    assert np.allclose(p.predict(x), ngsim[1].predict(x), atol=1e-3)


@pytest.mark.parametrize("name", ["us101", "vehicle", "eth"])
def test_models_with_a_radius_thread_predict_frames_by_groups_of_frames(name, monkeypatch):
    one, two = Predictor(name), Predictor(name, threads=2)
    x = _frame(one, 200)
    assert np.array_equal(two.predict(x), one.predict(x))  # one frame: one call on one core
    sizes = [9, 30, 0, 41, 12, 60, 7]
    frames = [_frame(one, n, n) for n in sizes]
    want = one.predict_frames(frames)
    got = two.predict_frames(frames)
    for a, b, n in zip(got, want, sizes):
        assert a.shape == (n, one.spec.t_out, 2) and np.array_equal(a, b)  # the same lists, the same rows: exactly
    group = two._threads.sessions[1]
    monkeypatch.setattr(group, "run", lambda *args: (_ for _ in ()).throw(ModelError("group failed")))
    with pytest.raises(ModelError, match="group failed"):
        two.predict_frames(frames)


def test_context_subjects_are_the_rest_of_the_frame_through_the_raw_session(ngsim):
    p = ngsim[1]
    x = p.session_inputs(_frame(p, 40))["positions"]
    whole = p.session.run(None, {"positions": x, "context": x[:0]})[0]
    part = p.session.run(None, {"positions": x[:10], "context": x[10:]})[0]
    assert np.allclose(part, whole[:10], atol=1e-4)
    alone = p.session.run(None, {"positions": x[:10], "context": x[:0]})[0]
    assert not np.allclose(alone, whole[:10], atol=1e-3)  # the context matters


# ---- screening: frames of one subject to many decide alike ------------------------------------------------
@pytest.mark.parametrize("n", [1, 4, 5, 40])
@pytest.mark.parametrize("value,dtype,match", [
    (np.nan, np.float32, "NaN/inf"), (np.inf, np.float32, "NaN/inf"), (-np.inf, np.float32, "NaN/inf"),
    (np.nan, np.float64, "NaN/inf"), (1e39, np.float64, "beyond float32"),
])
def test_non_finite_values_are_named(n, value, dtype, match):
    p = Predictor("zara1-paper")
    x = np.cumsum(np.random.default_rng(n).normal(0, 0.3, (n, 8, 2)), 1).astype(dtype)
    x[n - 1, 3, 1] = value
    with pytest.raises(InputError, match=match) as info:
        p.predict(x)
    assert f"[{n - 1}]" in str(info.value)
    with pytest.raises(InputError, match=rf"positions\['last'\].*{match}"):
        p.predict({**{k: x[k] for k in range(n - 1)}, "last": x[n - 1]})


@pytest.mark.parametrize("n", [1, 3, 5, 40])
def test_speed_check(n):
    p = Predictor("zara1-paper")
    slow = np.cumsum(np.full((n, 8, 2), 0.5), 1)  # 0.5 m per step at 2.5 Hz: 1.25 m/s
    assert p.predict(slow.astype(np.float32)).shape == (n, 12, 2)
    with pytest.raises(InputError, match="median speed"):
        p.predict((slow * 100).astype(np.float32))  # centimetres
    one_fast = slow.copy()
    one_fast[0] *= 100
    if n >= 3:  # a single fast subject among slow ones: the median is fine
        assert p.predict(one_fast.astype(np.float32)).shape == (n, 12, 2)
    else:
        with pytest.raises(InputError, match="median speed"):
            p.predict(one_fast.astype(np.float32))


def test_screening_stays_quiet_about_the_values_it_rejects():
    import warnings

    p = Predictor("zara1-paper")
    for n in (2, 40):
        x = np.zeros((n, 8, 2), np.float32)
        x[0, 0] = [np.inf, -np.inf]
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no RuntimeWarning from arithmetic on the rejected values
            with pytest.raises(InputError):
                p.predict(x)


def test_predict_frames_deals_frames_round_the_threads(ngsim, monkeypatch):
    frames = [_frame(ngsim[1], n, n) for n in (3, 40, 0, 17, 200, 1)]
    want = ngsim[1].predict_frames(frames)
    for threads in (2, 3):
        got = ngsim[threads].predict_frames(frames)
        assert len(got) == len(want)
        for a, b, n in zip(got, want, (3, 40, 0, 17, 200, 1)):
            assert a.shape == (n, 25, 2) and np.array_equal(a, b)  # each frame whole, on one session: exactly
    tracks = [{f"car{i}": row for i, row in enumerate(frame)} for frame in frames[:3]]
    by_id = ngsim[2].predict_frames(tracks)
    assert list(by_id[1]) == [f"car{i}" for i in range(40)] and np.array_equal(by_id[1]["car7"], want[1][7])

    def broken(*args):
        raise ModelError("thread failed")

    monkeypatch.setattr(ngsim[2]._threads.sessions[1], "run", broken)
    with pytest.raises(ModelError, match="thread failed"):
        ngsim[2].predict_frames(frames)
