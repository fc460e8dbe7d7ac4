"""The ONNX contract: raw positions in, absolute futures out, same function as torch for any n."""
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from export.model import Pishgu, PishguConfig, count_parameters  # noqa: E402
from export.onnx_export import build_graph, compare, export  # noqa: E402
from pishgu_edge import ModelSpec, Predictor  # noqa: E402

SIZES = (1, 2, 3, 17, 158, 248, 1024)


def _spec(config, name="test"):
    return ModelSpec(name=name, domain="zara1" if config.t_in == 8 else "us101", t_in=config.t_in,
                     t_out=config.t_out, fps=2.5 if config.t_in == 8 else 10.0, units="m", coordinates="test",
                     source="tests", licence="Apache-2.0", parameters=0, metrics={"test": {"ade": 1.0}})


def _trained_looking(config, seed=0):
    """A random model with non-trivial BatchNorm statistics, so folding them is exercised."""
    torch.manual_seed(seed)
    model = Pishgu(config)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.fill_(0.2)
            module.running_var.fill_(1.7)
            module.weight.data.fill_(1.3)
            module.bias.data.fill_(-0.1)
    with torch.no_grad():
        model.conv1.eps.fill_(0.3)
        if model.config.interaction:  # large enough that a wrong neighbour term shows
            for layer in (model.inter_phi, model.inter_mid, model.inter_out):
                layer.weight.mul_(3.0)
        if model.config.noise_context:
            model.noise_in.weight.mul_(5.0)
    return model.eval()


@pytest.mark.parametrize("config", [
    PishguConfig.paper(8, 12), PishguConfig.paper(15, 25), PishguConfig.edge(8, 12), PishguConfig.edge(15, 25),
    PishguConfig(frame="last", cv_residual=True), PishguConfig(frame="heading", output_activation=True),
    PishguConfig(t_in=15, t_out=25, frame="heading", cv_residual=True, output_activation=False, interaction=32),
    PishguConfig(frame="heading", output_activation=True, interaction=8, interaction_range=3.0,
                 interaction_step_scale=5.0),
    PishguConfig.edge(8, 12, interaction=16, interaction_range=3.0, neighbour_radius=4.0, max_neighbours=6),
    PishguConfig.edge(15, 25, neighbour_radius=30.0, max_neighbours=8),
    PishguConfig.edge(8, 12, speed_floor=0.1, interaction=8, neighbour_radius=4.0, max_neighbours=4),
    PishguConfig(frame="heading", speed_floor=0.2, output_activation=True),
    PishguConfig.edge(15, 25, velocity_steps=4, interaction=8, neighbour_radius=30.0, max_neighbours=8),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,cv8,ca4", interaction=8, speed_floor=0.2,
                      neighbour_radius=30.0, max_neighbours=8),
    PishguConfig(frame="last", cv_residual=True, velocity_steps=3, kinematic_choice="cv2,ca2"),
    PishguConfig(frame="heading", cv_residual=True, output_activation=True, velocity_steps=2,
                 kinematic_choice="cv7,ca3"),
    PishguConfig.edge(8, 12, noise_context=True),
    PishguConfig.edge(8, 12, noise_context=True, interaction=8, speed_floor=0.1, neighbour_radius=4.0,
                      max_neighbours=4),
    PishguConfig.edge(8, 12, interaction=8, speed_floor=0.1, neighbour_radius=4.0, max_neighbours=4,
                      blend_baseline="cv7", blend_weight=0.2),
    PishguConfig(t_in=15, t_out=25, blend_baseline="ca4", blend_weight=0.5),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,ct4,ca4,ct7", speed_floor=0.2),
    PishguConfig(frame="last", cv_residual=True, velocity_steps=2, kinematic_choice="ct3"),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4", interaction=8, interaction_pool="max",
                      interaction_range=3.0, noise_context=True, neighbour_radius=4.0, max_neighbours=4),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4", interaction=8, interaction_pool="max",
                      interaction_range=3.0, interaction_lane=0.5, neighbour_radius=4.0, max_neighbours=4),
    PishguConfig.edge(15, 25, velocity_steps=4, interaction=8, interaction_pool="max", interaction_range=3.0,
                      interaction_lane=0.5, interaction_accel=True, neighbour_radius=4.0, max_neighbours=4),
    PishguConfig.edge(8, 12, velocity_steps=2, interaction=8, interaction_accel=True, neighbour_radius=4.0,
                      max_neighbours=6),
    PishguConfig.edge(8, 12, interaction=8, interaction_range=3.0, interaction_lane=0.5, neighbour_radius=4.0,
                      max_neighbours=6),  # the lane window under the sum
    PishguConfig.edge(15, 25, velocity_steps=4, interaction=8, interaction_pool="max", interaction_range=3.0,
                      interaction_lane=0.5, negative_slope=0.0, neighbour_radius=4.0, max_neighbours=4),  # ReLU
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4", noise_context=True,
                      noise_measure="jerk", neighbour_radius=4.0, max_neighbours=4),
    PishguConfig.edge(8, 12, noise_context=True, noise_measure="jerk"),  # averaged over the frame
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4,ca7", kinematic_axes="separate",
                      noise_context=True, noise_measure="jerk", interaction=8, interaction_pool="max",
                      interaction_range=3.0, interaction_lane=0.5, neighbour_radius=4.0, max_neighbours=4),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,ct4,ca4,ct7", kinematic_axes="separate"),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,ct4,ca4,cv8,ct7", kinematic_axes="separate",
                      kinematic_across="ct7,cv8,cv1"),
    PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4,ca7", kinematic_axes="separate",
                      kinematic_across="cv4", noise_context=True, noise_measure="jerk"),
], ids=lambda c: f"{c.frame}-{c.t_in}-cv{int(c.cv_residual)}-act{int(c.output_activation)}-int{c.interaction}"
                 f"-r{c.neighbour_radius:g}-s{c.speed_floor:g}-v{c.velocity_steps}-k{len(c.choices)}"
                 f"-n{int(c.noise_context)}-b{c.blend_baseline}{c.blend_weight:g}-{c.interaction_pool}"
                 f"-l{c.interaction_lane:g}-a{int(c.interaction_accel)}-{c.noise_measure}-{c.kinematic_axes}"
                 f"{len(c.across_choices) if c.kinematic_axes == 'separate' else ''}")
def test_export_matches_torch_for_every_n(tmp_path, config):
    model = _trained_looking(config)
    path = tmp_path / "m.onnx"
    diff = export(model, _spec(config), path, check_sizes=SIZES)  # runs onnx.checker (full) and compare
    assert set(SIZES) <= set(diff) and diff["rel"] < 1e-4 and diff["rounding"] < 4.0
    proto = onnx.load(str(path))
    (inp, *lists), (out,) = proto.graph.input, proto.graph.output
    assert [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim] == ["n", config.t_in, 2]
    if config.neighbour_radius:
        assert [d.dim_param or d.dim_value for d in lists[0].type.tensor_type.shape.dim] == \
            ["n", config.max_neighbours]
    elif config.takes_context:  # further subjects of the frame, seen by the GIN sum, not predicted
        assert [(i.name, [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]) for i in lists] == \
            [("context", ["m", config.t_in, 2])]
    else:
        assert not lists
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["n", config.t_out, 2]
    # Through the runtime, as shipped: the card travels in the file.
    predictor = Predictor(path)
    assert predictor.spec.t_in == config.t_in and predictor.spec.metrics == {"test": {"ade": 1.0}}
    x = np.cumsum(np.random.default_rng(3).normal(0, 0.3, (17, config.t_in, 2)), 1).astype(np.float32)
    with torch.no_grad():
        want = model(torch.from_numpy(x)).numpy()
    assert np.allclose(predictor.predict(x), want, atol=1e-4)
    if not config.interaction and not config.kinematic_choice:
        extra = 2 * 2 * config.t_in if config.noise_context else 0  # noise_in: (1 -> 2 T_in), weight and bias
        assert count_parameters(model) - extra in (107_905, 132_759)
    else:
        assert count_parameters(model) <= 150_000


def test_interaction_term_matters_and_is_off_by_default():
    config = PishguConfig(t_in=15, t_out=25, frame="heading", cv_residual=True, output_activation=False,
                          interaction=32)
    model = _trained_looking(config)
    x = torch.from_numpy(np.cumsum(np.random.default_rng(4).normal(0, 1.0, (6, 15, 2)), 1).astype(np.float32))
    with torch.no_grad():
        with_term = model(x)
        model.inter_out.weight.zero_()
        model.inter_out.bias.zero_()
        without = model(x)
        plain = Pishgu(PishguConfig.edge(15, 25)).eval()
        plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("inter_")})
        assert (with_term - without).abs().max() > 1e-3
        assert torch.allclose(without, plain(x), atol=1e-5)  # a zero term is the plain network
    assert not any(k.startswith("inter_") for k in Pishgu(PishguConfig.edge(15, 25)).state_dict())
    with pytest.raises(ValueError):
        PishguConfig(frame="last", interaction=8)


# ---- one builder function per block of Pishgu.forward, each against its torch method -----------------
BLOCK_CONFIGS = [PishguConfig.paper(8, 12), PishguConfig.edge(15, 25), PishguConfig(frame="last", cv_residual=True),
                 PishguConfig(frame="heading", output_activation=True, interaction=8, interaction_range=3.0),
                 PishguConfig.edge(8, 12, interaction=8, interaction_range=3.0, neighbour_radius=5.0, max_neighbours=3,
                                   speed_floor=0.1),
                 PishguConfig.edge(8, 12, noise_context=True, neighbour_radius=5.0, max_neighbours=3),
                 PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv4,ca4,ct4", interaction=8,
                                   interaction_pool="max", interaction_range=3.0, interaction_lane=0.5,
                                   interaction_accel=True, noise_context=True, neighbour_radius=4.0, max_neighbours=4)]


@pytest.mark.parametrize("config", BLOCK_CONFIGS,
                         ids=lambda c: f"{c.frame}-{c.t_in}-int{c.interaction}-r{c.neighbour_radius:g}")
def test_every_graph_block_matches_its_torch_block(config):
    import onnxruntime as ort

    from export.model import conv_rows, step_displacements
    from export.onnx_export import _model, blocks, graph_inputs

    model = _trained_looking(config)
    g, out = blocks(model)
    gated, gate = out["cbam3"]
    tensors = {"src": out["frame"].src, "encode": out["encode"], "first_conv": out["first_conv"],
               "cbam1": out["cbam1"], "conv2": out["conv2"], "cbam2": out["cbam2"], "conv3": out["conv3"],
               "gated3": gated, "gate3": gate, "future_flat": out["future"]}
    if out["frame"].axes:
        tensors["axes"] = out["frame"].axes
    session = ort.InferenceSession(_model(g, config, tensors).SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(5)
    positions = (rng.normal(0, 4, (9, 1, 2)) + np.cumsum(rng.normal(0, 0.5, (9, config.t_in, 2)), 1)).astype(np.float32)
    feed = graph_inputs(config, positions)
    got = dict(zip(tensors, session.run(list(tensors), feed)))
    lists = torch.from_numpy(feed["neighbours"]) if "neighbours" in feed else None

    t, slope = config.t_in, config.negative_slope
    _, h2, h3 = conv_rows(t)
    p = torch.from_numpy(positions)
    with torch.no_grad():
        x, undo = model.to_frame(p)
        disp = step_displacements(x)
        extra = model.interaction_term(p, neighbours=lists)
        noise = model.noise_term(p, neighbours=lists)
        if noise is not None:
            extra = noise if extra is None else extra + noise
        g_torch = model.encode(x, disp, extra=extra, neighbours=lists)
        c1 = model.first_conv(disp, g_torch)
        b1 = model.cbam1(c1)
        c2 = model.pair_conv(b1, model.conv2Db, h2)
        b2 = model.cbam2(c2)
        c3 = model.pair_conv(b2, model.conv2Dc, h3)
        b3 = model.cbam3(c3)
        future = model(p)

    def close(a, b, what):
        b = b.numpy().reshape(a.shape)
        assert np.allclose(a, b, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(b).max())), what

    close(got["src"] @ out["frame"].pre.astype(np.float32), x.reshape(9, -1), "to_frame")
    if "axes" in got:
        u = undo[1][0]  # scaled by 1 / speed with speed_floor; the graph keeps the unit heading apart
        close(got["axes"], u / u.norm(dim=-1, keepdim=True), "to_frame heading axes")
    gin = got["encode"][:, : 2 * t] + got["encode"][:, 2 * t:]
    if extra is not None:
        gin = gin + extra.numpy()
    close(np.where(gin > 0, gin, slope * gin), g_torch, "encode")
    close(got["first_conv"], c1, "first_conv")
    close(got["cbam1"], b1[:, : 2 * h2], "cbam1 (rows the next conv reads)")
    close(got["conv2"], c2, "pair_conv 2")
    close(got["cbam2"], b2[:, : 2 * h3], "cbam2")
    close(got["conv3"], c3, "pair_conv 3")
    close(got["gated3"] * got["gate3"], b3, "cbam3 (gated map times spatial gate)")
    close(got["future_flat"], future, "head + from_frame")


def test_a_shrunk_residual_moves_the_export_towards_constant_velocity(tmp_path):
    from pishgu_edge.metrics import constant_velocity

    config = PishguConfig.edge(8, 12, interaction=8, neighbour_radius=5.0, speed_floor=0.1)
    model = _trained_looking(config)
    x = np.cumsum(np.random.default_rng(6).normal(0, 0.4, (9, 8, 2)), 1).astype(np.float32)
    outputs = {}
    for alpha in (0.0, 0.5, 1.0):
        shrunk = Pishgu(replace(config, residual_scale=alpha)).eval()
        shrunk.load_state_dict(model.state_dict())
        export(shrunk, _spec(config), tmp_path / f"a{alpha}.onnx", check_sizes=(1, 9))
        outputs[alpha] = Predictor(tmp_path / f"a{alpha}.onnx").predict(x)
    assert np.allclose(outputs[0.0], constant_velocity(x, 12), atol=1e-4)  # no residual: constant velocity
    assert np.allclose(outputs[0.5], (outputs[0.0] + outputs[1.0]) / 2, atol=1e-4)  # linear in alpha
    assert np.abs(outputs[1.0] - outputs[0.0]).max() > 1e-2


OWN_MODELS = ("us101", "vehicle", "pedestrian", "eth", "hotel", "univ", "zara1", "zara2")


@pytest.mark.parametrize("name", OWN_MODELS)
def test_bundled_own_models_rebuild_from_their_weights(tmp_path, name):
    """export/weights/NAME.pt + today's builder = the shipped file's function (bundle checks the outputs agree)."""
    from pathlib import Path

    from export.bundle import bundle
    from pishgu_edge.domains import model_domain
    from pishgu_edge.timing import synthetic_frames

    weights = Path(__file__).resolve().parents[1] / "export" / "weights" / f"{name}.pt"
    shipped = Predictor(name)
    rebuilt = Predictor(bundle(shipped.path, name, tmp_path, checkpoint=weights))
    assert rebuilt.spec == shipped.spec  # the card travels unchanged
    for frame in synthetic_frames(model_domain(shipped.spec), [3, 90], np.random.default_rng(2)):
        want = shipped.predict(frame)
        assert np.abs(rebuilt.predict(frame) - want).max() <= 1e-5 * max(1.0, float(np.abs(want).max()))


def test_the_kinematic_choice_mixes_the_runtimes_baselines():
    """With the residual at zero, a kinematic-choice model predicts a convex mix of pishgu_edge's baselines, and a
    choice layer that favours one candidate reproduces that baseline."""
    from pishgu_edge.metrics import baseline_predict

    config = PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,cv8,ca4", residual_scale=0.0)
    model = _trained_looking(config)
    torch.nn.init.zeros_(model.choice.weight)
    with torch.no_grad():
        model.choice.bias.copy_(torch.tensor([0.0, 40.0, 0.0]))  # softmax ~ (0, 1, 0)
    t = torch.arange(15, dtype=torch.float32)[:, None]
    x = torch.cat([t * 1.2 + 0.03 * t * t, 0.5 * t + torch.randn(15, 1) * 0.05], 1)[None].repeat(3, 1, 1)
    x = x + torch.randn(3, 1, 2) * 5
    want = baseline_predict("cv8", x.numpy(), 25)
    np.testing.assert_allclose(model(x).detach().numpy(), want, atol=2e-4)
    proto = build_graph(model)
    assert compare(model, proto, sizes=(1, 3))["rel"] < 1e-4


def test_separate_axes_weigh_the_baselines_along_and_across_the_heading_apart():
    """With kinematic_axes='separate' and the residual at zero, a choice layer that favours ca4 along the heading and
    ct4 across it predicts ca4's future along the 4-step heading and ct4's across it, in torch and in the graph."""
    from pishgu_edge.metrics import baseline_predict

    config = PishguConfig.edge(15, 25, velocity_steps=4, kinematic_choice="cv1,ca4,ct4", kinematic_axes="separate",
                               residual_scale=0.0)
    model = _trained_looking(config)
    assert model.choice.out_features == 6
    torch.nn.init.zeros_(model.choice.weight)
    with torch.no_grad():
        model.choice.bias.copy_(torch.tensor([0.0, 40.0, 0.0, 0.0, 0.0, 40.0]))  # along: ca4; across: ct4
    t = torch.arange(15, dtype=torch.float32)[:, None]
    x = torch.cat([t * 1.2 + 0.03 * t * t, 0.5 * t + 0.02 * t * t], 1)[None].repeat(3, 1, 1)
    x = x + torch.randn(3, 1, 2) * 5
    obs = x.numpy().astype(np.float64)
    heading = obs[:, -1] - obs[:, -5]
    u = heading / np.linalg.norm(heading, axis=1, keepdims=True)
    left = np.stack([-u[:, 1], u[:, 0]], 1)
    along = ((baseline_predict("ca4", obs, 25) - obs[:, -1:]) * u[:, None]).sum(-1, keepdims=True)
    across = ((baseline_predict("ct4", obs, 25) - obs[:, -1:]) * left[:, None]).sum(-1, keepdims=True)
    want = obs[:, -1:] + along * u[:, None] + across * left[:, None]
    got = model(x).detach().numpy()
    np.testing.assert_allclose(got, want, atol=2e-4)
    assert np.abs(got - baseline_predict("ca4", obs, 25)).max() > 0.1  # the two axes' baselines do differ here
    assert compare(model, build_graph(model), sizes=(1, 3, 158))["rel"] < 1e-4
    # kinematic_across limits the across mix: with cv1 its only baseline, the across offsets are cv1's exactly
    limited = Pishgu(replace(config, kinematic_across="cv1")).eval()
    assert limited.choice.out_features == 4
    torch.nn.init.zeros_(limited.choice.weight)
    with torch.no_grad():
        limited.choice.bias.copy_(torch.tensor([0.0, 40.0, 0.0, 0.0]))  # along: ca4; across: cv1, the only one
    want = obs[:, -1:] + along * u[:, None] + (
        (baseline_predict("cv1", obs, 25) - obs[:, -1:]) * left[:, None]).sum(-1, keepdims=True) * left[:, None]
    np.testing.assert_allclose(limited(x).detach().numpy(), want, atol=2e-4)
    for bad in ({"kinematic_choice": ""}, {"frame": "last"}, {"kinematic_axes": "both"}):
        with pytest.raises(ValueError, match="kinematic_axes"):
            replace(config, **bad)
    for bad in ({"kinematic_across": "cv8"}, {"kinematic_across": "cv1,cv1"},
                {"kinematic_across": "cv1", "kinematic_axes": "joint"}):
        with pytest.raises(ValueError, match="kinematic_across"):
            replace(config, **bad)


def test_the_blend_mixes_the_network_with_the_runtimes_baseline():
    """A blended model predicts (1 - w) x the same weights unblended + w x pishgu_edge's baseline, in torch and in
    the graph, with no parameter of its own."""
    import dataclasses

    from pishgu_edge.metrics import baseline_predict

    config = PishguConfig.edge(8, 12, interaction=8, speed_floor=0.1, neighbour_radius=4.0, max_neighbours=4)
    plain = _trained_looking(config)
    blended = Pishgu(dataclasses.replace(config, blend_baseline="cv7", blend_weight=0.3)).eval()
    blended.load_state_dict(plain.state_dict())
    x = torch.from_numpy(np.cumsum(np.random.default_rng(5).normal(0, 0.4, (9, 8, 2)), 1).astype(np.float32) + 7)
    with torch.no_grad():
        want = 0.7 * plain(x).numpy() + 0.3 * baseline_predict("cv7", x.numpy(), 12)
        np.testing.assert_allclose(blended(x).numpy(), want, atol=1e-4)
    assert count_parameters(blended) == count_parameters(plain)
    assert compare(blended, build_graph(blended), sizes=(1, 9, 158))["rel"] < 1e-4
    for bad in ({"blend_baseline": "cv7"}, {"blend_weight": 0.2}, {"blend_baseline": "cv7", "blend_weight": 1.0},
                {"blend_baseline": "xx3", "blend_weight": 0.2}):
        with pytest.raises(ValueError):
            dataclasses.replace(config, **bad)
    with pytest.raises(ValueError, match="does not fit t_in = 8"):
        Pishgu(dataclasses.replace(config, blend_baseline="cv8", blend_weight=0.2))


def test_options_that_depend_on_t_in_are_checked_with_the_model():
    with pytest.raises(ValueError, match="velocity_steps"):
        Pishgu(PishguConfig.edge(8, 12, velocity_steps=8))
    with pytest.raises(ValueError, match="does not fit"):
        Pishgu(PishguConfig.edge(8, 12, kinematic_choice="cv1,ca4"))
    for bad in ("cv1,cv1", "cv1,xx2"):
        with pytest.raises(ValueError):
            PishguConfig.edge(8, 12, kinematic_choice=bad)
    with pytest.raises(ValueError, match="cv_residual"):
        PishguConfig.paper(8, 12).__class__(kinematic_choice="cv2")


def test_the_noise_term_reads_the_noise_of_the_neighbourhood():
    """Jitter on one walker's neighbours changes its prediction through the noise term alone (not through the GIN:
    its neighbours' own features are held by zeroing the GIN's neighbour branch), and a walker beyond the radius
    is untouched; no jitter, no change."""
    torch.manual_seed(0)
    model = _trained_looking(PishguConfig.edge(8, 12, noise_context=True, neighbour_radius=3.0, max_neighbours=4))
    with torch.no_grad():
        for p in model.conv1.nn2.parameters():
            p.zero_()
    t = torch.arange(8, dtype=torch.float32)[:, None]
    walkers = torch.stack([torch.cat([0.5 * t, torch.full_like(t, y)], 1) for y in (0.0, 1.0, 2.0, 20.0)])
    jitter = walkers.clone()
    jitter[1:3] += 0.2 * torch.randn(2, 8, 2)
    with torch.no_grad():
        calm, noisy = model(walkers), model(jitter)
    assert not torch.allclose(calm[0], noisy[0], atol=1e-4)  # walker 0 hears its neighbours' noise
    assert torch.equal(calm[3], noisy[3])  # 20 m away: nothing
