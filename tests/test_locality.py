"""Bounded neighbourhoods and large coordinates through the runtime, on real exported ONNX files."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
from export.model import Pishgu, PishguConfig  # noqa: E402
from export.onnx_export import export  # noqa: E402
from pishgu_edge import ModelSpec, Predictor  # noqa: E402

RADIUS = 5.0


@pytest.fixture(scope="module")
def local_model(tmp_path_factory):
    torch.manual_seed(0)
    config = PishguConfig.edge(8, 12, interaction=16, interaction_range=3.0, interaction_step_scale=5.0,
                               neighbour_radius=RADIUS, max_neighbours=6, speed_floor=0.1)
    model = Pishgu(config).eval()
    with torch.no_grad():  # strong enough neighbour terms that a leak would show
        for layer in (model.inter_phi, model.inter_out, model.conv1.nn2.l1):
            layer.weight.mul_(3.0)
    spec = ModelSpec(name="local", domain="pedestrian", t_in=8, t_out=12, fps=2.5, units="m", coordinates="any",
                     source="tests", licence="Apache-2.0", parameters=0)
    path = tmp_path_factory.mktemp("local") / "local.onnx"
    export(model, spec, path, check_sizes=(1, 2, 17, 300))
    return Predictor(path)


def walkers(rng, n, spread, t=8):
    start = rng.uniform(0, spread, (n, 1, 2))
    return start + np.cumsum(rng.normal(0.3, 0.15, (n, t, 2)), 1)


def test_card_says_what_the_graph_needs(local_model):
    spec = local_model.spec
    assert (spec.neighbour_radius, spec.max_neighbours, spec.translation_invariant) == (RADIUS, 6, True)


def test_subjects_beyond_the_radius_change_no_prediction(local_model):
    rng = np.random.default_rng(0)
    crowd = walkers(rng, 5, 4.0)
    far = crowd[:, -1].mean(0) + rng.uniform(-3, 3, (50, 2)) + np.array([5000.0, 0.0])  # 50 subjects 5 km away
    others = walkers(rng, 50, 1.0)
    others += (far - others[:, -1])[:, None]
    alone = local_model.predict(crowd)
    together = local_model.predict(np.concatenate([crowd, others]))[:5]
    assert np.abs(together - alone).max() < 1e-6
    near = crowd[:1] + np.array([1.0, 0.5])  # one more subject among them does change predictions
    assert np.abs(local_model.predict(np.concatenate([crowd, near]))[:5] - alone).max() > 1e-4


def test_utm_sized_offsets_keep_the_prediction(local_model):
    rng = np.random.default_rng(1)
    crowd = walkers(rng, 7, 6.0)
    offset = np.array([4.5e6, 5e5])
    here = local_model.predict(crowd)
    there = local_model.predict(crowd + offset)  # float64 in: the origin is removed in float64
    assert there.dtype == np.float64
    assert np.abs((there - offset) - here).max() < 1e-3


def test_many_frames_in_one_call_equal_one_call_each(local_model):
    rng = np.random.default_rng(2)
    frames = [walkers(rng, n, 5.0) + 100.0 * k for k, n in enumerate([3, 1, 0, 8, 2])]
    frames.append({"a": walkers(rng, 1, 3.0)[0], 7: walkers(rng, 1, 3.0)[0]})
    joint = local_model.predict_frames(frames)
    for frame, got in zip(frames, joint):
        want = local_model.predict(frame)
        if isinstance(frame, dict):
            assert set(got) == set(want) and all(np.abs(got[k] - want[k]).max() < 1e-6 for k in want)
        else:
            assert got.shape == want.shape and np.abs(got - want).max() < 1e-6 if len(want) else got.shape == (0, 12, 2)


def test_a_large_crowd_runs_in_linear_memory(local_model):
    rng = np.random.default_rng(3)
    crowd = walkers(rng, 5000, 300.0)  # 5,000 pedestrians over 300 m x 300 m: no n x n buffer anywhere
    future = local_model.predict(crowd)
    assert future.shape == (5000, 12, 2) and np.isfinite(future).all()
