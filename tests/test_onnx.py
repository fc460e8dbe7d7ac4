"""The ONNX contract: raw positions in, absolute futures out, same function as torch for any n."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from export.model import Pishgu, PishguConfig, count_parameters  # noqa: E402
from export.onnx_export import export  # noqa: E402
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
    return model.eval()


@pytest.mark.parametrize("config", [
    PishguConfig.paper(8, 12), PishguConfig.paper(15, 25), PishguConfig.edge(8, 12), PishguConfig.edge(15, 25),
    PishguConfig(frame="last", cv_residual=True), PishguConfig(frame="heading", output_activation=True),
    PishguConfig(t_in=15, t_out=25, frame="heading", cv_residual=True, output_activation=False, interaction=32),
    PishguConfig(frame="heading", output_activation=True, interaction=8, interaction_range=3.0,
                 interaction_step_scale=5.0),
], ids=lambda c: f"{c.frame}-{c.t_in}-cv{int(c.cv_residual)}-act{int(c.output_activation)}-int{c.interaction}")
def test_export_matches_torch_for_every_n(tmp_path, config):
    model = _trained_looking(config)
    path = tmp_path / "m.onnx"
    diff = export(model, _spec(config), path, check_sizes=SIZES)  # runs onnx.checker (full) and compare
    assert set(SIZES) <= set(diff) and diff["rel"] < 1e-4 and diff["rounding"] < 4.0
    proto = onnx.load(str(path))
    (inp,), (out,) = proto.graph.input, proto.graph.output
    assert [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim] == ["n", config.t_in, 2]
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["n", config.t_out, 2]
    # Through the runtime, as shipped: the card travels in the file.
    predictor = Predictor(path)
    assert predictor.spec.t_in == config.t_in and predictor.spec.metrics == {"test": {"ade": 1.0}}
    x = np.cumsum(np.random.default_rng(3).normal(0, 0.3, (17, config.t_in, 2)), 1).astype(np.float32)
    with torch.no_grad():
        want = model(torch.from_numpy(x)).numpy()
    assert np.allclose(predictor.predict(x), want, atol=1e-4)
    if not config.interaction:
        assert count_parameters(model) in (107_905, 132_759)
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
