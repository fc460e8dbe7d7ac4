"""The torch model: faithful to the authors' release, one frame never sees another."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")
from export.checkpoints import PAPER_CHECKPOINTS, load_paper_checkpoint  # noqa: E402
from export.model import Pishgu, PishguConfig, count_parameters  # noqa: E402


@pytest.mark.parametrize("t_in,t_out,expected", [(8, 12, 107_905), (15, 25, 132_759)])
def test_parameter_counts(t_in, t_out, expected):
    assert count_parameters(Pishgu(PishguConfig.paper(t_in, t_out))) == expected
    assert count_parameters(Pishgu(PishguConfig.edge(t_in, t_out))) == expected  # same network, other frame


@pytest.mark.parametrize("name", PAPER_CHECKPOINTS)
def test_paper_checkpoints_reproduce_authors_outputs(shared, name):
    model = load_paper_checkpoint(shared / "reference" / "official_checkpoints" / f"{name}.pt")
    ref = np.load(shared / "reference" / "official_outputs.npz")
    sizes = sorted(int(k.split("/n")[1].split("/")[0]) for k in ref.files if k.startswith(f"{name}/") and
                   k.endswith("/future"))
    assert sizes == [1, 2, 5, 17, 64, 158]
    for n in sizes:
        with torch.no_grad():
            got = model(torch.from_numpy(ref[f"{name}/n{n}/positions"])).numpy()
        want = ref[f"{name}/n{n}/future"]
        assert np.abs(got - want).max() <= 1e-5 * max(1.0, np.abs(want).max()), (name, n)


def _random_model(seed=0, **config):
    torch.manual_seed(seed)
    return Pishgu(PishguConfig(**config)).eval()


def test_frames_in_a_batch_stay_separate():
    model = _random_model(frame="heading", cv_residual=True)
    rng = np.random.default_rng(0)
    a, b = (torch.from_numpy(rng.normal(size=(k, 8, 2)).astype(np.float32).cumsum(1)) for k in (3, 5))
    with torch.no_grad():
        joint = model(torch.cat([a, b]), torch.tensor([0] * 3 + [1] * 5), 2)
        alone = torch.cat([model(a), model(b)])
        mixed = model(torch.cat([a, b]))  # one frame of 8: neighbours matter
    assert torch.allclose(joint, alone, atol=1e-5)
    assert (mixed - alone).abs().max() > 1e-5


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 12), seed=st.integers(0, 2**16),
       frame=st.sampled_from(["absolute", "last", "heading", "heading+interaction", "heading+local"]))
def test_permuting_subjects_permutes_predictions(n, seed, frame):
    if frame == "heading+local":
        model = _random_model(frame="heading", interaction=16, interaction_range=3.0, neighbour_radius=4.0,
                              max_neighbours=3)
    elif frame == "heading+interaction":
        model = _random_model(frame="heading", interaction=16, interaction_range=3.0)
    else:
        model = _random_model(frame=frame)
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.normal(0, 3, (n, 8, 2)).astype(np.float32).cumsum(1))
    perm = torch.from_numpy(rng.permutation(n))
    with torch.no_grad():
        assert torch.allclose(model(x)[perm], model(x[perm]), atol=1e-4)


@pytest.mark.parametrize("interaction,radius,floor", [(0, 0.0, 0.0), (16, 0.0, 0.0), (16, 4.0, 0.0), (16, 4.0, 0.1)])
def test_heading_frame_is_rotation_equivariant(interaction, radius, floor):
    model = _random_model(frame="heading", cv_residual=True, output_activation=False, interaction=interaction,
                          interaction_range=3.0, neighbour_radius=radius, speed_floor=floor)
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.normal(0, 1, (6, 8, 2)).astype(np.float32).cumsum(1))
    angle = 0.7
    rot = torch.tensor([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]], dtype=torch.float32)
    with torch.no_grad():
        assert torch.allclose(model(x @ rot.T), model(x) @ rot.T, atol=1e-4)


def test_interaction_frames_in_a_batch_stay_separate_and_count_parameters():
    model = _random_model(frame="heading", cv_residual=True, interaction=16, interaction_range=3.0)
    rng = np.random.default_rng(0)
    a, b = (torch.from_numpy(rng.normal(size=(k, 8, 2)).astype(np.float32).cumsum(1)) for k in (3, 5))
    both = torch.cat([b, a])  # frames interleaved out of order: pairs still stay within a frame
    index = torch.tensor([1] * 5 + [0] * 3)
    with torch.no_grad():
        joint = model(both, index, 2)
        assert torch.allclose(joint[5:], model(a), atol=1e-5) and torch.allclose(joint[:5], model(b), atol=1e-5)
        assert (model(both)[5:] - model(a)).abs().max() > 1e-5  # one frame: the neighbours matter
    base = count_parameters(Pishgu(PishguConfig.edge(15, 25)))
    h = 32
    assert count_parameters(Pishgu(PishguConfig(15, 25, frame="heading", interaction=h))) == \
        base + 5 * h + h * h + h + h * 30 + 30 <= 150_000


@pytest.mark.parametrize("interaction,pool,lane,accel", [(0, "sum", 0.0, False), (16, "sum", 0.0, False),
                                                         (16, "max", 0.0, False), (16, "max", 1.0, False),
                                                         (16, "max", 1.0, True)])
def test_a_subject_beyond_the_radius_changes_no_prediction(interaction, pool, lane, accel):
    radius = 5.0
    model = _random_model(frame="heading", cv_residual=True, output_activation=False, interaction=interaction,
                          interaction_range=3.0, neighbour_radius=radius, max_neighbours=8, interaction_pool=pool,
                          interaction_lane=lane, interaction_accel=accel)
    rng = np.random.default_rng(2)
    crowd = rng.uniform(0, 6, (6, 1, 2)) + np.cumsum(rng.normal(0, 0.3, (6, 8, 2)), 1)
    last = crowd[:, -1]
    far_point = last.mean(0) + np.array([60.0, 0.0])
    loner = far_point + np.cumsum(rng.normal(0, 0.3, (1, 8, 2)), 1)
    loner += far_point - loner[:, -1]  # ends exactly at far_point
    assert np.linalg.norm(last - far_point, axis=1).min() > radius
    model = model.double()  # float64: float32 products may round differently for another n
    x = torch.from_numpy(crowd)
    with torch.no_grad():
        alone = model(x)
        together = model(torch.cat([x, torch.from_numpy(loner)]))[:6]
        near = x[:1] + 1.0  # a seventh subject among them does change predictions
        moved = model(torch.cat([x, near]))[:6]
    assert (together - alone).abs().max() < 1e-9
    assert (moved - alone).abs().max() > 1e-7  # float64 rounding is ~1e-15


@pytest.mark.parametrize("config", [PishguConfig.paper(8, 12), PishguConfig.paper(15, 25),
                                    PishguConfig(frame="heading", output_activation=True)])
def test_context_subjects_give_the_whole_frames_prediction_in_parts(config):
    torch.manual_seed(0)
    model = Pishgu(config).eval()
    x = torch.from_numpy(np.cumsum(np.random.default_rng(1).normal(0, 0.5, (11, config.t_in, 2)), 1).astype(np.float32))
    with torch.no_grad():
        model.conv1.nn2.l1.weight.mul_(20.0)  # an untrained GIN barely looks at the others: make it
        whole = model(x)
        parts = torch.cat([model(x[:4], context=x[4:]), model(x[4:], context=x[:4])])
        alone = model(x[:4])
    assert torch.allclose(parts, whole, atol=1e-5)
    assert not torch.allclose(alone, whole[:4], atol=1e-4)  # the context is what makes the difference
    assert config.takes_context


def test_context_needs_the_fully_connected_gin():
    model = Pishgu(PishguConfig.edge(8, 12, neighbour_radius=5.0)).eval()
    assert not model.config.takes_context and not PishguConfig.edge(8, 12, interaction=8).takes_context
    x = torch.zeros(3, 8, 2)
    with pytest.raises(ValueError, match="context"):
        model(x, context=x)


def test_a_max_pooled_interaction_term_counts_a_neighbour_once():
    """A sum counts a duplicated neighbour twice; a per-channel max sees the one neighbour it singles out."""
    rng = np.random.default_rng(4)
    x = torch.from_numpy(np.cumsum(rng.normal(0, 0.3, (3, 15, 2)), 1) + np.array([[[0.0, 0.0]], [[3.0, 1.0]],
                                                                                [[3.0, 1.0]]]))
    x[2] = x[1]  # subject 2 is an exact copy of subject 1
    once, twice = torch.tensor([[1, -1], [0, -1], [0, -1]]), torch.tensor([[1, 2], [0, 2], [0, 1]])
    terms = {}
    for pool in ("sum", "max"):
        model = _random_model(t_in=15, t_out=25, frame="heading", cv_residual=True, interaction=16,
                              interaction_range=10.0, neighbour_radius=30.0, interaction_pool=pool).double()
        with torch.no_grad():
            terms[pool] = [model.interaction_term(x, neighbours=nb)[0] for nb in (once, twice)]
    assert torch.allclose(terms["max"][0], terms["max"][1], atol=1e-12)
    assert (terms["sum"][0] - terms["sum"][1]).abs().max() > 1e-4
    with pytest.raises(ValueError, match="max needs neighbour_radius"):
        PishguConfig.edge(8, 12, interaction=8, interaction_pool="max")


def test_the_lane_window_sees_the_car_ahead_and_not_the_car_beside():
    """With only phi's lane-gated inputs kept, a car 3 m to the side adds nothing; one 10 m ahead in the lane does."""
    model = _random_model(t_in=15, t_out=25, frame="heading", cv_residual=True, interaction=16, interaction_range=30.0,
                          interaction_pool="max", interaction_lane=1.8, neighbour_radius=100.0).double()
    with torch.no_grad():
        model.inter_phi.weight[:, :4] = 0.0  # the ungated inputs and the bias off: phi = gate-only part
        model.inter_phi.bias.zero_()
    steps = torch.arange(15, dtype=torch.float64)[:, None] * torch.tensor([1.5, 0.0], dtype=torch.float64)
    ego = steps  # driving along +x at 15 m/s
    beside, ahead = ego + torch.tensor([0.0, 3.0], dtype=torch.float64), ego + torch.tensor([10.0, 0.2],
                                                                                         dtype=torch.float64)
    alone = torch.tensor([[-1]])
    with torch.no_grad():
        term = {name: model.interaction_term(torch.stack([ego, other]), neighbours=torch.tensor([[1], [0]]))[0]
                for name, other in (("beside", beside), ("ahead", ahead))}
        none = model.interaction_term(ego[None], neighbours=alone)[0]
    assert torch.allclose(term["beside"], none, atol=1e-12)
    assert (term["ahead"] - none).abs().max() > 1e-4
    with pytest.raises(ValueError, match="interaction_lane"):
        PishguConfig.edge(15, 25, interaction=8, interaction_lane=1.8)


def test_the_acceleration_input_sees_the_leader_brake():
    """Two leaders at the same spot and speed now, one braking over the window: only with interaction_accel does
    the neighbour term tell them apart."""
    t = torch.arange(15, dtype=torch.float64)[:, None]
    ego = t * torch.tensor([1.5, 0.0], dtype=torch.float64)
    steady = ego + torch.tensor([20.0, 0.0], dtype=torch.float64)
    braking = steady.clone()
    s = t[:, 0] - 14
    braking[:, 0] = steady[-1, 0] + 1.5 * s - 0.02 * (s * s + s)  # the same last position and last step
    lists = torch.tensor([[1], [0]])
    terms = {}
    for accel in (False, True):
        model = _random_model(t_in=15, t_out=25, frame="heading", cv_residual=True, interaction=16,
                              interaction_range=30.0, interaction_pool="max", interaction_accel=accel,
                              velocity_steps=1, neighbour_radius=100.0).double()
        with torch.no_grad():
            terms[accel] = [model.interaction_term(torch.stack([ego, lead]), neighbours=lists)[0]
                            for lead in (steady, braking)]
    assert torch.allclose(terms[False][0], terms[False][1], atol=1e-12)
    assert (terms[True][0] - terms[True][1]).abs().max() > 1e-4
    with pytest.raises(ValueError, match="interaction_accel"):
        PishguConfig.edge(15, 25, interaction=8, interaction_accel=True)


def test_the_jerk_noise_measure_ignores_constant_acceleration_and_reads_white_noise():
    from export.model import noise_measure_map

    t = np.arange(15, dtype=np.float64)
    rng = np.random.default_rng(0)
    for measure, clean_level in (("jerk", 0.0), ("line", None)):
        m = noise_measure_map(15, measure)
        accelerating = np.stack([3.0 * t + 0.05 * t ** 2, -1.0 + 0.02 * t ** 2], 1).reshape(1, -1)

        def rms(flat, m=m):
            return float(np.sqrt(np.mean(np.square(flat @ m), axis=1)).mean())

        if clean_level is not None:
            assert rms(accelerating) == pytest.approx(clean_level, abs=1e-12)  # any constant acceleration: 0
        else:
            assert rms(accelerating) > 0.01  # the line's residual reads the acceleration as noise
        noisy = accelerating + rng.normal(0, 0.05, (4000, 30))
        if measure == "jerk":
            assert rms(noisy) == pytest.approx(0.05, rel=0.03)  # white noise of sigma: RMS sigma
    with pytest.raises(ValueError, match="noise_measure"):
        PishguConfig.edge(8, 12, noise_context=True, noise_measure="median")
