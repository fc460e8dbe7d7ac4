import argparse
import json
import types

import numpy as np
import pytest
from shared_figures import CV_TEST as CV_TABLE

from pishgu_edge.datasets import sgan_windows, us101_windows
from pishgu_edge.domains import get_domain
from pishgu_edge.errors import InputError, ModelError
from pishgu_edge.evaluate import add_cli, cv_predict_fn, evaluate, predict_windows, run, score
from pishgu_edge.metrics import constant_velocity


def _parser():
    p = argparse.ArgumentParser(prog="pishgu-edge")
    add_cli(p.add_subparsers(dest="command"))
    return p


def _toy_sgan(tmp_path):
    d = tmp_path / "hotel" / "test"
    d.mkdir(parents=True)
    lines = [f"{f * 10}\t{i}\t{f * 0.3 * i:.2f}\t{(f % 3) * 0.1 + i:.2f}\n" for f in range(26) for i in (1, 2, 3)]
    (d / "toy.txt").write_text("".join(lines))
    return d


@pytest.mark.parametrize("split", sorted(CV_TABLE))
def test_cv_reproduces_eth_ucy_table(shared, split):
    w = sgan_windows(shared / "data" / "eth_ucy" / split / "test")
    res = evaluate(cv_predict_fn(12), w, split)
    assert set(res) == {"samples", "scenes", "ade", "fde"}
    assert (round(res["ade"], 4), round(res["fde"], 4)) == CV_TABLE[split]


def test_cv_us101_rmse(shared):
    w = us101_windows(shared / "data" / "ngsim_us101_commonroad" / "us101_scenarios.csv", split="all")
    res = evaluate(cv_predict_fn(25), w, get_domain("us101"))
    assert res["samples"] == 6136 and res["rmse_seconds"] == [0.5, 1.0, 1.5, 2.0, 2.5]
    np.testing.assert_allclose([res["ade"], res["fde"]], [0.807, 1.906], atol=0.002)
    np.testing.assert_allclose(res["rmse"], [0.282, 0.706, 1.207, 1.783, 2.439], atol=0.002)


def test_one_call_per_scene(tmp_path):
    w = sgan_windows(_toy_sgan(tmp_path))
    calls = []

    def fn(obs):
        calls.append(obs.shape[0])
        assert obs.dtype == np.float32 and obs.shape[1:] == (8, 2)
        return constant_velocity(obs, 12)

    pred = predict_windows(fn, w)
    assert calls == list(w.scene_sizes()) and len(calls) == w.n_scenes == 7
    np.testing.assert_array_equal(pred, constant_velocity(w.obs, 12))
    res = score(pred, w, rmse_seconds=[2.0, 4.8], fps=2.5)
    assert len(res["rmse"]) == 2
    with pytest.raises(ModelError, match="returned shape"):
        predict_windows(lambda obs: obs, w)
    with pytest.raises(InputError, match="frame rate"):
        score(pred, w, rmse_seconds=[1.0])


def test_cli_baseline(tmp_path, capsys):
    d = _toy_sgan(tmp_path)
    out = tmp_path / "r.json"
    png = tmp_path / "p.png"
    args = _parser().parse_args(["eval", "--baseline", "cv", "--data", str(d), "--json", str(out),
                                 "--plot", str(png), "--plot-scenes", "3"])
    assert args.func is run
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "ADE" in text and "hotel" in text
    res = json.loads(out.read_text())
    w = sgan_windows(d)
    direct = evaluate(cv_predict_fn(12), w)
    assert res["model"] == "cv" and res["data"] == str(d) and res["domain"] == "hotel"
    assert (res["samples"], res["scenes"]) == (w.n_samples, w.n_scenes)
    assert res["ade"] == pytest.approx(direct["ade"]) and res["fde"] == pytest.approx(direct["fde"])
    assert "rmse" not in res
    assert png.stat().st_size > 1000


def test_cli_baseline_us101(shared, tmp_path):
    out = tmp_path / "r.json"
    csv_p = shared / "data" / "ngsim_us101_commonroad" / "us101_scenarios.csv"
    args = _parser().parse_args(["eval", "--baseline", "cv", "--data", str(csv_p), "--split", "all",
                                 "--json", str(out)])
    assert run(args) == 0
    res = json.loads(out.read_text())
    assert res["samples"] == 6136 and res["domain"] == "us101" and res["split"] == "all"
    np.testing.assert_allclose(res["rmse"], [0.282, 0.706, 1.207, 1.783, 2.439], atol=0.002)


@pytest.mark.parametrize("argv, match", [
    (["eval", "--data", "X"], "either --model"),
    (["eval", "--data", "X", "--baseline", "cv", "--model", "m"], "either --model"),
    (["eval", "--data", "/nonexistent/x.txt", "--baseline", "cv"], "no such file"),
])
def test_cli_errors(argv, match, capsys):
    assert run(_parser().parse_args(argv)) == 2
    assert match in capsys.readouterr().err


def test_cli_plot_without_matplotlib(tmp_path, no_matplotlib, capsys):
    args = _parser().parse_args(["eval", "--baseline", "cv", "--data", str(_toy_sgan(tmp_path)),
                                 "--plot", str(tmp_path / "p.png")])
    assert run(args) == 2
    assert "pip install matplotlib" in capsys.readouterr().err


def test_cli_model(tmp_path, monkeypatch, capsys):
    predictor = pytest.importorskip("pishgu_edge.predictor")
    made = {}

    class FakePredictor:
        def __init__(self, model, threads=1):
            made.update(model=model, threads=threads)
            self.spec = types.SimpleNamespace(name="fake", domain="zara1", t_in=8, t_out=12, fps=2.5, units="m")

        def predict(self, positions):
            return constant_velocity(positions, 12) + 1.0

    monkeypatch.setattr(predictor, "Predictor", FakePredictor)
    d = _toy_sgan(tmp_path)
    out = tmp_path / "r.json"
    args = _parser().parse_args(["eval", "--model", "fake.onnx", "--data", str(d), "--json", str(out),
                                 "--threads", "2"])
    assert run(args) == 0
    assert made == {"model": "fake.onnx", "threads": 2}
    res = json.loads(out.read_text())
    assert res["model"] == "fake.onnx" and res["domain"] == "zara1"
    w = sgan_windows(d)
    want = evaluate(lambda o: constant_velocity(o, 12) + 1.0, w)
    assert res["ade"] == pytest.approx(want["ade"])
    # --domain must agree with the model's horizons
    args = _parser().parse_args(["eval", "--model", "fake.onnx", "--data", str(d), "--domain", "us101"])
    assert run(args) == 2
    assert "does not match" in capsys.readouterr().err


def test_cli_bundled_model(shared, tmp_path):
    """A real bundled model, once the predictor and the models exist."""
    predictor = pytest.importorskip("pishgu_edge.predictor")
    from pishgu_edge.errors import PishguError

    try:
        predictor.Predictor("eth")
    except PishguError as e:
        pytest.skip(f"no bundled 'eth' model: {e}")
    out = tmp_path / "r.json"
    args = _parser().parse_args(["eval", "--model", "eth", "--data",
                                 str(shared / "data" / "eth_ucy" / "eth" / "test"), "--json", str(out)])
    assert run(args) == 0
    res = json.loads(out.read_text())
    assert (res["samples"], res["scenes"]) == (181, 70)
    assert np.isfinite(res["ade"]) and res["ade"] < 3.0
