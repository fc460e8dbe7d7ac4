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


# ---- pooled streams: the one-pass lane for usual updates (pishgu_edge.stream_batch) ----------------------------
class Extrapolating:
    """A stand-in model whose every row depends on its own window only (a batched onnxruntime run need not be
    bit-stable across batch shapes): so the two lanes' results are compared bit for bit."""

    def predict_frames(self, frames, errors="raise"):
        return [self.predict(f) for f in frames]

    def predict(self, frame):
        frame = np.asarray(frame, dtype=np.float32)
        step = (frame[:, -1:] - frame[:, :1]) / np.float32(frame.shape[1] - 1)
        return frame[:, -1:] + np.arange(1, 13, dtype=np.float32)[None, :, None] * step


def camera_updates(rng, cameras, rounds):
    """Per round, the updates of the cameras that send one: mostly usual (2.5 Hz on the grid, the same walkers),
    with new and vanishing tracks, faster cameras, off-grid and repeated times, gaps, jumps, bad values."""
    clock = {c: 10.0 for c in range(cameras)}
    rate = {c: [0.4, 0.4, 0.4, 0.4, 0.2, 0.1][c % 6] for c in range(cameras)}
    walkers = {c: {f"p{i}": (rng.uniform(-20, 20, 2), rng.uniform(-1.5, 1.5, 2)) for i in range(6)}
               for c in range(cameras)}
    for _ in range(rounds):
        out = {}
        for c in range(cameras):
            if rng.random() < 0.1:
                continue
            roll = rng.random()
            step = rate[c] * (rng.integers(2, 5) if roll < 0.03 else 1)  # a gap now and then
            jitter = rng.uniform(-0.03, 0.03) if roll > 0.97 else 0.0  # this update off the grid
            t = clock[c] + step + jitter if roll < 0.995 else clock[c]  # a repeated time: refused
            clock[c] += step if roll < 0.995 else 0.0
            people = walkers[c]
            if rng.random() < 0.05:
                people[f"n{rng.integers(1000)}"] = (rng.uniform(-20, 20, 2), rng.uniform(-1.5, 1.5, 2))
            if rng.random() < 0.05 and len(people) > 1:
                people.pop(sorted(people)[0])
            detections = {}
            for tid, (start, velocity) in people.items():
                if rng.random() < 0.01:
                    continue  # missed this frame
                xy = start + velocity * (t - 10.0) + rng.normal(0, 0.03, 2)
                detections[tid] = [float(xy[0]), float(xy[1])]
            if detections and rng.random() < 0.02:
                tid = next(iter(detections))
                detections[tid] = [detections[tid][0] + 40.0, detections[tid][1]]  # a jump: restarted
            if detections and rng.random() < 0.01:
                detections[next(iter(detections))] = [float("nan"), 0.0]  # refused
            if detections and rng.random() < 0.01:
                detections[next(iter(detections))] = [True, 0.0]  # refused
            if rng.random() < 0.01:
                detections = {}
            out[c] = (t, detections)
        yield out


def state(streams):
    """The streams' snapshots, less the identity of each cached result object."""
    return [dict(snap, cache=snap["cache"] and snap["cache"][:2]) for snap in (s.snapshot() for s in streams)]


def same_result(a, b):
    if isinstance(a, Exception) or isinstance(b, Exception):
        return type(a) is type(b) and str(a) == str(b)
    return (a.ids == b.ids and a.time == b.time and a.restarted == b.restarted
            and np.array_equal(a.times, b.times) and np.array_equal(a.positions, b.positions)
            and np.array_equal(a.observed, b.observed) and np.array_equal(a.coasting, b.coasting))


# Stream options of the 12 cameras, by camera number mod len(): one pool may mix them (same t_in, t_out, retime,
# fit_span > 0 or not)
MIXED = [{}, {"min_history": 3, "pad": "repeat"}, {"min_history": 2}, {"max_speed": None},
         {"timeout": 0.5, "max_gap": 1.0}, {"origin": 9.6}]


@pytest.mark.parametrize("seed, options", [(0, [{}]), (1, [{}]), (2, [{}]), (3, MIXED), (4, MIXED),
                                           (5, [{"fit_span": 0.0}, {"fit_span": 0.0, "min_history": 4}])],
                         ids=["default-0", "default-1", "default-2", "mixed-3", "mixed-4", "no-fit-5"])
def test_pooled_streams_equal_plain_ones_bit_for_bit(predictor, seed, options, monkeypatch):
    from pishgu_edge import stream_batch, stream_group
    from pishgu_edge.tracks import SlotPool

    lanes = {"usual": 0}
    original = stream_batch.usual_updates

    def counted(pool, entries):
        done, waiting, rest = original(pool, entries)
        lanes["usual"] += len(done) + len(waiting)
        return done, waiting, rest

    monkeypatch.setattr(stream_group, "usual_updates", counted)
    cameras, model = 12, Extrapolating()
    pool = SlotPool()
    kinds = [dict({"max_speed": 3.0, "max_tracks": 8}, **options[c % len(options)]) for c in range(cameras)]
    pooled = [predictor.stream(pool=pool, **kind) for kind in kinds]
    plain = [predictor.stream(**kind) for kind in kinds]
    total = 0
    for k, round_ in enumerate(camera_updates(np.random.default_rng(seed), cameras, 150)):
        order = sorted(round_)
        got = update_together(model, [(pooled[c], *round_[c]) for c in order])
        want = update_together(model, [(plain[c], *round_[c]) for c in order])
        total += len(order)
        for c, a, b in zip(order, got, want):
            assert same_result(a, b), (k, c, a, b)
        if k % 10 == 0:
            assert state(pooled) == state(plain), k
        if k == 75:  # a reset hands the rows back; the next stream to grow reuses them
            pooled[3].reset()
            plain[3].reset()
    assert state(pooled) == state(plain)
    assert 0.25 * total < lanes["usual"] < 0.9 * total  # both lanes were exercised
    assert pool.rows >= sum(s.capacity for s in pooled)


def test_pooled_streams_with_the_real_model_and_one_by_one(predictor):
    from pishgu_edge.tracks import SlotPool

    pool = SlotPool()
    pooled = [predictor.stream(pool=pool) for _ in range(40)]  # the pool grows (and re-binds) along the way
    alone = [predictor.stream() for _ in range(40)]
    for frame in range(0, 60, 4):  # 2.5 Hz: the usual lane
        t = frame / 10.0
        got = update_together(predictor, [(s, t, walkers(c, frame, n=1 + c % 7)) for c, s in enumerate(pooled)])
        for c, (s, result) in enumerate(zip(alone, got)):
            want = s.update(t, walkers(c, frame, n=1 + c % 7))
            assert result.ids == want.ids and result.time == want.time
            np.testing.assert_allclose(result.positions, want.positions, rtol=0, atol=1e-5)
    assert state(pooled) == state(alone)


def test_a_pool_takes_streams_of_one_shape_only(predictor):
    from pishgu_edge.tracks import SlotPool, TrackStream

    pool = SlotPool()
    predictor.stream(pool=pool).update(0.0, {"a": (0.0, 0.0)})
    with pytest.raises(InputError, match="share t_in, t_out, retime"):
        predictor.stream(pool=pool, retime=True)
    with pytest.raises(InputError, match="pool must be a SlotPool"):
        TrackStream(predictor.predict, 8, 12, 2.5, pool="shared")


def test_a_pool_under_churn_keeps_ranges_apart_and_reuses_them(predictor):
    """Streams growing and being reset in random order: every live stream's rows stay its own (its state equals a
    plain twin's), freed ranges are merged and reused, and the pool stays near what the live streams hold."""
    from pishgu_edge.tracks import SlotPool

    rng = np.random.default_rng(5)
    pool = SlotPool()
    pooled = [predictor.stream(pool=pool, max_tracks=64) for _ in range(10)]
    plain = [predictor.stream(max_tracks=64) for _ in range(10)]
    peak = 0
    for step in range(300):
        c = int(rng.integers(10))
        if rng.random() < 0.15:
            pooled[c].reset()
            plain[c].reset()
            continue
        t = 0.4 * step
        detections = {f"p{i}": (float(i), 0.5 * t) for i in range(int(rng.integers(1, 64)))}
        a, b = pooled[c].update(t, detections), plain[c].update(t, detections)
        assert a.ids == b.ids and np.array_equal(a.positions, b.positions)
        ranges = sorted((s._state.base, s._state.cap) for s in pooled if s._state.cap)
        assert all(b0 + n0 <= b1 for (b0, n0), (b1, _) in zip(ranges, ranges[1:]))  # disjoint
        assert all(b0 + n0 < b1 for (b0, n0), (b1, _) in zip(pool.free, pool.free[1:]))  # sorted, merged
        live = sum(n for _, n in ranges)
        peak = max(peak, live)
        assert pool.top <= 2 * peak
    assert state(pooled) == state(plain)


def test_pooled_predictions_are_checked_per_stream_as_plain_ones(predictor):
    """The usual lane checks all well-formed predictions at once (`stream_batch.accept_together`): a non-finite
    row, a wrong shape, another dtype or an exception still fail (or pass) only their own stream, worded as a plain
    stream words them, and every result owns its read-only predictions."""
    from pishgu_edge.tracks import SlotPool

    class Faulty(Extrapolating):
        faults = False

        def predict_frames(self, frames, errors="raise"):
            out = [self.predict(f) for f in frames]
            if self.faults:
                out[1] = out[1].copy()
                out[1][0, 3, 0] = np.nan  # one row of one camera
                out[2] = out[2][:, :5]  # a wrong shape
                out[3] = out[3].astype(np.float64)  # readable: accepted as float32
                out[4] = ModelError("model exploded")
            return out

    pool, model = SlotPool(), Faulty()
    pooled = [predictor.stream(pool=pool) for _ in range(6)]
    plain = [predictor.stream() for _ in range(6)]
    for frame in range(0, 80, 4):  # 2.5 Hz: the usual lane
        t = frame / 10.0
        updates = [walkers(c, frame, n=2 + c) for c in range(6)]
        model.faults = frame >= 60
        got = update_together(model, [(s, t, d) for s, d in zip(pooled, updates)])
        want = update_together(model, [(s, t, d) for s, d in zip(plain, updates)])
        for a, b in zip(got, want):
            assert same_result(a, b), (frame, a, b)
    assert "non-finite positions for 1 of 3 tracks" in str(got[1]) and "shape (4, 5, 2)" in str(got[2])
    assert "model exploded" in str(got[4]) and all(isinstance(got[c], ModelError) for c in (1, 2, 4))
    fine = [got[c] for c in (0, 3, 5)]
    assert all(r.positions.dtype == np.float32 and not r.positions.flags.writeable for r in fine)
    assert not any(np.shares_memory(a.positions, b.positions) for a in fine for b in fine if a is not b)
    assert state(pooled) == state(plain)
