import argparse
import json
import types

import numpy as np
import pytest
from shared_figures import CV_TEST as CV_TABLE

from pishgu_edge.cli.eval import add_cli, run
from pishgu_edge.datasets import sgan_windows, us101_windows
from pishgu_edge.domains import get_domain
from pishgu_edge.errors import InputError, ModelError
from pishgu_edge.evaluate import cv_predict_fn, evaluate, predict_windows, score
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
    (["eval", "--data", "X"], "give --model"),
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


# ------------------------------------------------------------------ issue 10
def _main(argv):
    from pishgu_edge.cli import main

    return main(argv)


def test_eval_refuses_data_whose_rate_or_units_cannot_match_the_card(tmp_path, capsys):
    """us101 (10 Hz) on 2.5 FPS pedestrians used to print an ADE from 40-frame windows; virat-paper (pixels)
    on metres an ADE "in px"."""
    d = tmp_path / "hotel" / "test"
    d.mkdir(parents=True)
    (d / "toy.txt").write_text("".join(f"{f * 10}\t{i}\t{f * 0.3 * i:.2f}\t{i:.2f}\n"
                                       for f in range(45) for i in (1, 2)))
    for model, match in (("us101", "Social-GAN text is sampled at 2.5 Hz in m; 'us101' expects 10 Hz in m"),
                         ("virat-paper", "'virat' expects 2.5 Hz in px")):
        assert _main(["eval", "--model", model, "--data", str(d)]) == 2
        err = capsys.readouterr().err
        assert match in err and "--allow-mismatch" in err
    assert _main(["eval", "--model", "us101", "--data", str(d), "--allow-mismatch"]) == 0
    assert "ADE" in capsys.readouterr().out
    assert _main(["eval", "--baseline", "cv", "--domain", "us101", "--data", str(d)]) == 2
    assert "expects 10 Hz" in capsys.readouterr().err


def test_eval_and_predict_reject_absurd_values_alike(tmp_path, capsys):
    src = tmp_path / "big.txt"
    src.write_text("".join(f"{f * 10}\t{i}\t{(1e30 if (f, i) == (5, 2) else f * 0.3):.6g}\t{i}\n"
                           for f in range(25) for i in (1, 2)))
    errors = []
    for argv in (["eval", "--baseline", "cv", "--data", str(src)],
                 ["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv")]):
        assert _main(argv) == 2
        errors.append(capsys.readouterr().err.split("error: ", 1)[1])
    assert errors[0] == errors[1] and "big.txt:12: coordinate 1e+30 is beyond +-1e+09" in errors[0]


@pytest.mark.parametrize("command", ["eval", "bench"])
def test_non_utf8_data_is_a_clear_error(tmp_path, capsys, command):
    src = tmp_path / "bytes.txt"
    src.write_bytes(b"0\t1\t1.0\t2.0\n10\t1\t1.5\t2\xc3(\n")
    argv = ["eval", "--baseline", "cv", "--data", str(src)] if command == "eval" else \
        ["bench", "--model", "zara1-paper", "--data", str(src), "--frames", "1"]
    assert _main(argv) == 2
    err = capsys.readouterr().err
    assert "bytes.txt:2: byte 0xc3 at column 11 is not UTF-8" in err and "Traceback" not in err


def test_eval_on_a_folder_prints_and_saves_a_per_file_breakdown(tmp_path, capsys):
    d = tmp_path / "zara1" / "test"
    d.mkdir(parents=True)
    (d / "a.txt").write_text("".join(f"{f * 10}\t{i}\t{f * 0.3 * i:.2f}\t{(f % 3) * 0.1 + i:.2f}\n"
                                     for f in range(26) for i in (1, 2, 3)))
    (d / "b.txt").write_text("".join(f"{f * 10}\t{i}\t{f * 0.2:.2f}\t{i - f * 0.25:.2f}\n"
                                     for f in range(30) for i in (4, 5)))
    (d / "lonely.txt").write_text("".join(f"{f * 10}\t9\t{f * 0.4:.2f}\t0\n" for f in range(40)))
    out = tmp_path / "r.json"
    assert _main(["eval", "--baseline", "cv", "--data", str(d), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "per file (m):" in text and "lonely.txt" in text
    res = json.loads(out.read_text())
    files = {f["file"].rsplit("/", 1)[1]: f for f in res["files"]}
    assert list(files) == ["a.txt", "b.txt", "lonely.txt"]
    for name in ("a.txt", "b.txt"):
        alone = evaluate(cv_predict_fn(12), sgan_windows(d / name), "zara1")
        assert (files[name]["samples"], files[name]["scenes"]) == (alone["samples"], alone["scenes"])
        assert files[name]["ade"] == pytest.approx(alone["ade"]) and files[name]["fde"] == pytest.approx(alone["fde"])
    assert files["lonely.txt"] == {"file": str(d / "lonely.txt"), "samples": 0, "scenes": 0, "ade": None, "fde": None}
    assert sum(f["samples"] for f in files.values()) == res["samples"]
    assert _main(["eval", "--baseline", "cv", "--data", str(d / "a.txt"), "--json", str(out)]) == 0
    assert "files" not in json.loads(out.read_text()) and "per file" not in capsys.readouterr().out


def test_eval_explains_why_there_are_no_windows(tmp_path, capsys):
    src = tmp_path / "one.txt"
    src.write_text("".join(f"{f * 10}\t1\t{f * 0.4:.2f}\t0\n" for f in range(40)))  # one pedestrian
    assert _main(["eval", "--baseline", "cv", "--data", str(src)]) == 2
    err = capsys.readouterr().err
    assert "no windows to score" in err and "8 + 12 = 20 consecutive frames (8 s at 2.5 Hz)" in err
    assert "at least 2 subjects" in err and "a single subject" in err


def test_eval_vehicle_csvs_with_the_us101_model(tmp_path, capsys):
    d = tmp_path / "peachtree"
    d.mkdir()
    for name, n in (("p1", 3), ("p2", 2)):
        (d / f"{name}.csv").write_text("scenario,frame,id,x,y\n" + "".join(
            f"{name},{t},{v},{t * 1.1 + 3 * v:.3f},{-t * 0.5 + v:.3f}\n" for t in range(50) for v in range(n)))
    out = tmp_path / "r.json"
    assert _main(["eval", "--model", "us101", "--data", str(d), "--json", str(out)]) == 0
    capsys.readouterr()
    res = json.loads(out.read_text())
    assert res["domain"] == "us101" and res["samples"] == 3 * 3 + 3 * 2 and len(res["rmse"]) == 5
    assert [f["samples"] for f in res["files"]] == [9, 6]
    assert _main(["eval", "--baseline", "cv", "--data", str(d / "p1.csv")]) == 0
    assert "vehicle" in capsys.readouterr().out


def test_eval_the_shared_vehicle_sets(shared, tmp_path, capsys):
    base = shared / "data" / "extra" / "vehicle" / "peachtree"
    if not base.is_dir():
        pytest.skip("no ../shared/data/extra/vehicle")
    out = tmp_path / "r.json"
    assert _main(["eval", "--model", "us101", "--data", str(base), "--json", str(out)]) == 0
    capsys.readouterr()
    res = json.loads(out.read_text())
    assert len(res["files"]) == 11 and sum(f["samples"] for f in res["files"]) == res["samples"] > 500
    assert 0.2 < res["ade"] < 5.0


def test_best_baseline_is_the_lowest_and_named(tmp_path, capsys):
    from pishgu_edge.evaluate import noisy_windows, score_baselines
    from pishgu_edge.metrics import baseline_predict

    d = _toy_sgan(tmp_path)
    w = noisy_windows(sgan_windows(d), 0.05, seed=1)
    best, results = score_baselines(w, "hotel")
    assert set(results) == {"cv1", "cv2", "cv4", "cv7", "ca2", "ca3"}
    assert results[best]["ade"] == min(r["ade"] for r in results.values())
    assert results["cv4"]["ade"] == pytest.approx(score(baseline_predict("cv4", w.obs, 12), w, "hotel")["ade"])
    out = tmp_path / "r.json"
    assert _main(["eval", "--baseline", "best", "--noise", "0.05", "--seed", "1", "--data", str(d),
                  "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["model"] == f"best ({best})" and res["best_baseline"] == best
    assert res["ade"] == pytest.approx(results[best]["ade"]) and res["noise"] == 0.05 and res["seed"] == 1
    assert "<- best" in capsys.readouterr().out


def test_noise_changes_the_observations_only(tmp_path):
    from pishgu_edge.evaluate import noisy_windows

    w = sgan_windows(_toy_sgan(tmp_path))
    n = noisy_windows(w, 0.1, seed=0)
    assert np.array_equal(n.fut, w.fut) and not np.array_equal(n.obs, w.obs)
    assert np.array_equal(noisy_windows(w, 0.1, seed=0).obs, n.obs)
    assert abs(float((n.obs - w.obs).std()) - 0.1) < 0.02


def test_model_against_a_baseline_under_noise(tmp_path, capsys):
    d = _toy_sgan(tmp_path)
    out = tmp_path / "r.json"
    assert _main(["eval", "--model", "hotel", "--baseline", "cv4", "--noise", "0.05", "--data", str(d),
                  "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    from pishgu_edge import Predictor
    from pishgu_edge.evaluate import noisy_windows

    w = noisy_windows(sgan_windows(d), 0.05, seed=0)
    assert res["ade"] == pytest.approx(evaluate(Predictor("hotel").predict, w, "hotel")["ade"])
    assert res["baseline"]["name"] == "cv4"
    printed = capsys.readouterr().out
    assert "vs baseline" in printed and "sigma 0.05" in printed


@pytest.mark.parametrize("argv, match", [
    (["--baseline", "cv0"], "unknown baseline"), (["--baseline", "cv", "--noise", "-1"], "sigma"),
    (["--baseline", "cv", "--noise", "nan"], "sigma")])
def test_bad_baseline_or_noise_is_a_usage_error(argv, match, capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "--data", "x.txt", *argv])
    assert match in capsys.readouterr().err


def test_the_documented_noisy_us101_row_reproduces(shared, tmp_path):
    """docs/results.md, "Behind a tracker": us101 on the US-101 test scenarios at sigma 0.1 m against the best
    baseline (cv8), by the command the page shows."""
    out = tmp_path / "r.json"
    csv_p = shared / "data" / "ngsim_us101_commonroad" / "us101_scenarios.csv"
    assert _main(["eval", "--model", "us101", "--baseline", "best", "--noise", "0.1", "--data", str(csv_p),
                  "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["best_baseline"] == "cv8" and res["samples"] == 1208
    assert (round(res["ade"], 3), round(res["fde"], 3)) == (2.131, 3.953)
    assert (round(res["baseline"]["ade"], 3), round(res["baseline"]["fde"], 3)) == (1.077, 2.288)


def test_eval_scores_a_constant_turn_rate_baseline_by_name(tmp_path, capsys):
    """Walkers on a circle: constant turn rate predicts them, constant velocity does not."""
    d = tmp_path / "zara1" / "test"
    d.mkdir(parents=True)
    rows = []
    for i in (1, 2):
        for f in range(30):
            a = 0.15 * f + i
            rows.append(f"{f * 10}\t{i}\t{8 * np.cos(a) + 20 * i:.4f}\t{8 * np.sin(a):.4f}\n")
    (d / "circle.txt").write_text("".join(rows))
    ade = {}
    for name in ("ct2", "cv"):
        out = tmp_path / f"{name}.json"
        assert _main(["eval", "--baseline", name, "--data", str(d), "--json", str(out)]) == 0
        ade[name] = json.loads(out.read_text())["ade"]
    assert ade["ct2"] < 0.05 < 0.3 * ade["cv"]


def test_the_readmes_us101_test_rows_of_the_bundled_vehicle_models_reproduce(shared, tmp_path):
    """README, "Behind a tracker": `vehicle` and `us101` on the US-101 test scenarios at 0, 3 and 10 cm against the
    best baseline, each cell as `pishgu-edge eval --baseline best --noise SIGMA` prints it."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("| US-101 test | clean | 3 cm | 10 cm |\n", 1)[1].split("\n\n", 1)[0].splitlines()[1:]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")[1:]] for line in table}
    assert set(rows) == {"`vehicle`", "`us101`", "best baseline"}
    csv_p = shared / "data" / "ngsim_us101_commonroad" / "us101_scenarios.csv"
    for model in ("vehicle", "us101"):
        for sigma, documented, base in zip((0.0, 0.03, 0.1), rows[f"`{model}`"], rows["best baseline"]):
            out = tmp_path / f"{model}{sigma}.json"
            assert _main(["eval", "--model", model, "--baseline", "best", "--noise", str(sigma), "--data", str(csv_p),
                          "--json", str(out)]) == 0
            res = json.loads(out.read_text())
            ade, fde, b = res["ade"], res["fde"], res["baseline"]
            assert documented == (f"{ade:.3f} / {fde:.3f} ({(ade / b['ade'] - 1) * 100:+.1f} % / "
                                  f"{(fde / b['fde'] - 1) * 100:+.1f} %)"), (model, sigma)
            assert base == f"{res['best_baseline']} {b['ade']:.3f} / {b['fde']:.3f}", sigma
    assert re.search(r"`vehicle` and `ngsim`", readme)
