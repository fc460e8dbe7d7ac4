"""Many streams' updates predicted in one call (`pishgu_edge.stream_group.update_together`)."""
import numpy as np
import pytest

from pishgu_edge import InputError, ModelError, Predictor
from pishgu_edge.stream_group import update_together


@pytest.fixture(scope="module")
def predictor():
    return Predictor("zara1")


def walkers(camera, frame, n=4):
    t = frame / 10.0  # a 10 FPS camera
    return {f"p{i}": (camera + 1.2 * t + i, 0.3 * i - 0.8 * t * (i % 2)) for i in range(n)}


def test_together_equals_one_by_one_and_failures_stay_alone(predictor):
    alone = [predictor.stream() for _ in range(5)]
    together = [predictor.stream() for _ in range(5)]
    calls = []
    counting = type("Counting", (), {"predict_frames": lambda self, frames, errors: calls.append(len(frames))
                                     or predictor.predict_frames(frames, errors=errors),
                                     "predict": predictor.predict})()
    for frame in range(60):
        t = frame / 10.0
        updates = [(s, t, walkers(c, frame)) for c, s in enumerate(together)]
        if frame == 40:
            updates[2] = (together[2], t, {"p0": (float("nan"), 0.0)})  # refused: that stream unchanged
        got = update_together(counting, updates)
        for c, (s, result) in enumerate(zip(alone, got)):
            if frame == 40 and c == 2:
                assert isinstance(result, InputError)
                continue
            want = s.update(t, walkers(c, frame))
            assert result.ids == want.ids and result.time == want.time
            np.testing.assert_allclose(result.positions, want.positions, rtol=0, atol=1e-5)
    assert calls and max(calls) == 5 and len(calls) <= 60  # one model call per frame for all cameras
    assert together[2].history("p0")[1].shape == alone[2].history("p0")[1].shape


def test_a_failing_prediction_fails_only_its_stream(predictor):
    class OneFails:
        def predict_frames(self, frames, errors):
            out = predictor.predict_frames(frames, errors=errors)
            out[0] = ModelError("model exploded")
            return out

    streams = [predictor.stream() for _ in range(3)]
    for frame in range(30):
        got = update_together(OneFails(), [(s, frame / 10.0, walkers(c, frame)) for c, s in enumerate(streams)])
    assert isinstance(got[0], ModelError) and "model exploded" in str(got[0])
    assert all(len(r) == 4 for r in got[1:])
    assert len(streams[0].update(3.0, walkers(0, 30))) == 4  # its lock was given back, its detections kept


def test_an_error_of_the_combined_call_unlocks_every_stream(predictor):
    class Broken:
        def predict_frames(self, frames, errors):
            raise MemoryError("no room")

        def predict(self, frame):
            raise MemoryError("no room")

    streams = [predictor.stream() for _ in range(2)]
    for frame in range(30):
        got = update_together(Broken(), [(s, frame / 10.0, walkers(c, frame)) for c, s in enumerate(streams)])
    assert all(isinstance(r, ModelError) for r in got)  # the stream words a failed prediction as a ModelError
    assert len(streams[1].update(3.0, walkers(1, 30))) == 4
