"""`Predictor.predict_frames`: one result per frame, each what `predict(frame)` gives (to float32 rounding), for
arrays, mappings, empty frames and several bundled models; errors name the frame."""
import numpy as np
import pytest

from pishgu_edge import InputError, Predictor, get_domain, list_models
from pishgu_edge.timing import synthetic_frames

# Pedestrians in metres (ETH-sized and UCY-sized frames), vehicles (15 -> 25 steps at 10 Hz), pixels.
MODELS = ("eth", "zara1", "us101", "vehicle", "virat-paper")


def assert_same(got, want, atol=1e-6):
    """`got` equals `want` (an array or a {track_id: array} mapping) to `atol`, keys and shapes included."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want)
        for key in want:
            assert_same(got[key], want[key], atol)
        return
    assert isinstance(got, np.ndarray) and got.shape == want.shape and got.dtype == want.dtype
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=atol)


def rounding(predictor):
    """1e-6, or 1e-5 for `vehicle` (the kinematic mix, the lane window and the max-pooled neighbour term on top of
    the GIN): another grouping of rows in one onnxruntime call moves its outputs by up to 1.5e-5 m, one float32 step
    of those coordinates, within 1e-5 + 1e-6 x |value| (measured on the eleventh and twelfth sessions' files; 4e-6 m
    before)."""
    return 1e-5 if predictor.spec.name == "vehicle" else 1e-6


def mixed_frames(predictor, seed=0):
    """Arrays of 1-14 subjects, float32 and float64, mappings, and empty frames of both kinds."""
    rng = np.random.default_rng(seed)
    spec = predictor.spec
    walks = synthetic_frames(get_domain(spec.domain), [3, 1, 8, 14, 5, 2, 8], rng)
    empty = np.zeros((0, spec.t_in, 2), np.float32)
    as_tracks = {"a": walks[4][0], 7: walks[4][1].tolist(), ("b", 2): walks[4][2].astype(np.float64)}
    return [walks[0], empty, walks[1], walks[2], as_tracks, {}, walks[3].astype(np.float64),
            {"only": walks[5][0]}, walks[6].tolist()]


@pytest.mark.parametrize("model", MODELS)
def test_each_frame_equals_its_own_predict(model):
    predictor = Predictor(model)
    frames = mixed_frames(predictor)
    got = predictor.predict_frames(frames)
    assert len(got) == len(frames)
    for frame, result in zip(frames, got):
        assert_same(result, predictor.predict(frame), rounding(predictor))
    assert got[1].shape == (0, predictor.spec.t_out, 2) and got[5] == {}


def test_bundled_local_models_too():
    """Models with a locality radius run all frames in one onnxruntime call: still one result per frame."""
    local = [name for name, spec in list_models().items() if spec.neighbour_radius > 0]
    if not local:
        pytest.skip("no bundled model has a locality radius (tests/test_locality.py covers an exported one)")
    for name in local:
        predictor = Predictor(name)
        frames = mixed_frames(predictor, seed=1)
        for frame, result in zip(frames, predictor.predict_frames(frames)):
            assert_same(result, predictor.predict(frame), rounding(predictor))


def test_one_frame_many_times_and_frame_order():
    predictor = Predictor("eth")
    frames = mixed_frames(predictor, seed=2)
    single = predictor.predict_frames(frames[3:4])
    assert len(single) == 1
    assert_same(single[0], predictor.predict(frames[3]))
    backwards = predictor.predict_frames(frames[::-1])
    for result, frame in zip(backwards, frames[::-1]):
        assert_same(result, predictor.predict(frame), rounding(predictor))
    repeated = predictor.predict_frames([frames[0]] * 64)
    for result in repeated:
        assert_same(result, predictor.predict(frames[0]))


def test_empty_inputs():
    predictor = Predictor("zara1")
    assert predictor.predict_frames([]) == []
    assert predictor.predict_frames(()) == []
    only_empty = predictor.predict_frames([np.zeros((0, 8, 2)), {}])
    assert only_empty[0].shape == (0, 12, 2) and only_empty[1] == {}


def test_a_bad_frame_is_named():
    predictor = Predictor("eth")
    good = mixed_frames(predictor)[0]
    with pytest.raises(InputError, match=r"frame 2: positions has shape \(3, 5, 2\)"):
        predictor.predict_frames([good, good, np.zeros((3, 5, 2)), good])
    with pytest.raises(InputError, match=r"frame 1: positions\['x'\]"):
        predictor.predict_frames([good, {"x": [[0.0, 0.0]] * 7}])
    with pytest.raises(InputError, match="frame 0: .*NaN"):
        predictor.predict_frames([np.full((2, 8, 2), np.nan)])
    with pytest.raises(InputError, match="frame 1: median speed"):
        predictor.predict_frames([good, good * 1000.0])
    with pytest.raises(InputError, match="sequence of frames"):
        predictor.predict_frames(good)
    with pytest.raises(InputError, match="sequence of frames"):
        predictor.predict_frames({"a": good[0]})


@pytest.mark.parametrize("model", ["eth", "zara1-paper"])
def test_errors_return_puts_each_bad_frames_error_in_its_place(model):
    predictor = Predictor(model)
    good = mixed_frames(predictor)[:3]
    frames = [good[0], np.zeros((3, 5, 2)), good[1], good[2] * 1000.0, good[2]]
    got = predictor.predict_frames(frames, errors="return")
    for k in (0, 2, 4):
        assert_same(got[k], predictor.predict(frames[k]))
    for k in (1, 3):
        with pytest.raises(InputError) as alone:
            predictor.predict(frames[k])
        assert isinstance(got[k], InputError) and str(got[k]) == str(alone.value)
    with pytest.raises(InputError, match="errors must be"):
        predictor.predict_frames(frames, errors="ignore")


def test_plain_float32_frames_take_one_screen_and_the_same_outcomes():
    """C-contiguous float32 frames (a stream group's windows) are screened together; when that fails each frame is
    checked alone, so the outcomes are those of predict, frame by frame, for every kind of bad frame."""
    predictor = Predictor("eth")
    good = [f.astype(np.float32) for f in mixed_frames(predictor)[:3]]
    one_fast = good[0].copy()
    one_fast[0] *= 1000.0  # one subject far too fast: its frame's median is still fine
    cases = {"all good": good,
             "NaN": [good[0], np.full((2, 8, 2), np.nan, np.float32), good[1]],
             "too fast": [good[0], good[1] * 1000.0],
             "far out": [good[0], good[1] + np.float32(2e9)],
             "one fast subject": [one_fast, good[1], good[2]]}
    for name, frames in cases.items():
        got = predictor.predict_frames(frames, errors="return")
        for frame, result in zip(frames, got):
            try:
                want = predictor.predict(frame)
            except InputError as e:
                assert isinstance(result, InputError) and str(result) == str(e), name
            else:
                np.testing.assert_allclose(result, want, rtol=0, atol=1e-5, err_msg=name)
