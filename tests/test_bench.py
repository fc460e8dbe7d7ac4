"""`pishgu-edge bench`: runs quickly with few frames, writes the JSON fields, rejects bad options clearly."""
import json

import numpy as np
import pytest

from pishgu_edge import Predictor, get_domain
from pishgu_edge.cli import main
from pishgu_edge.cli.bench import PAPER_TABLE4, TABLE4_ROW
from pishgu_edge.registry import default_model
from pishgu_edge.timing import frame_sizes, synthetic_frames

FIELDS = {"domain", "model", "subjects_per_frame", "frames", "threads", "provider", "frame_ms", "per_sample_ms", "fps"}


def _bench(tmp_path, *options):
    out = tmp_path / "bench.json"
    assert main(["bench", *options, "--frames", "5", "--warmup", "1", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_bench_writes_the_json_fields(tmp_path, capsys):
    res = _bench(tmp_path, "--domain", "ngsim", "--per-sample")
    assert FIELDS <= set(res)
    assert set(res["frame_ms"]) >= {"p50", "p90", "p99", "mean"}
    # `ngsim` means the best own vehicle model: the authors' weights only work in their CS-LSTM frame.
    assert res["domain"] == "ngsim" and res["model"] == default_model("ngsim") != "ngsim-paper" and res["frames"] == 5
    assert res["threads"] == 1 and res["provider"] == "CPUExecutionProvider"
    assert 1 <= res["subjects_min"] <= res["subjects_per_frame"] <= res["subjects_max"] <= 248
    assert res["frame_ms"]["p50"] > 0 and res["fps"] > 0 and res["per_sample_ms"] > 0
    assert res["per_sample_protocol"]["frames"] >= 3 and res["paper_table4"]["row"] == "NGSIM"
    text = capsys.readouterr().out
    assert "p50" in text and "FPS" in text and "Table 4" in text and "one subject per call" in text


@pytest.mark.parametrize("domain", ["eth", "univ", "virat"])
def test_bench_every_domain_with_fixed_subjects_and_threads(tmp_path, domain):
    res = _bench(tmp_path, "--domain", domain, "--subjects", "7", "--threads", "2")
    assert res["domain"] == domain and res["subjects_per_frame"] == 7 and res["threads"] == 2


def test_bench_model_path_and_data_replay(tmp_path, shared):
    model = Predictor("zara1-paper").path
    res = _bench(tmp_path, "--model", str(model), "--data", str(shared / "data" / "eth_ucy" / "zara1" / "test"))
    assert res["model"] == "zara1-paper" and res["frames_source"]["mode"] == "data"
    assert 2 <= res["subjects_min"] and res["subjects_max"] <= 14


def test_synthetic_frames_are_plausible():
    rng = np.random.default_rng(0)
    for name in ("ngsim", "eth", "virat"):
        domain = get_domain(name)
        sizes = frame_sizes(domain, 200, rng)
        mean, most = domain.frame_subjects
        assert 1 <= min(sizes) and max(sizes) <= most and abs(np.mean(sizes) - mean) < 0.2 * mean + 1
        frames = synthetic_frames(domain, sizes[:5], rng)
        predictor = Predictor(name if name != "ngsim" else "ngsim-paper")
        for frame in frames:  # passes the Predictor's checks (speed in the model's units)
            assert frame.dtype == np.float32 and frame.shape[1:] == (domain.t_in, 2)
            assert np.isfinite(predictor.predict(frame)).all()


@pytest.mark.parametrize("domain", sorted(TABLE4_ROW))
def test_table4_row_agrees_with_the_domain_statistics(domain):
    """Table 4's samples per frame and the domain's mean subjects per frame (which the synthetic
    frames are drawn with) are the paper's figures from two places: they must agree."""
    assert PAPER_TABLE4[TABLE4_ROW[domain]]["samples_per_frame"] == get_domain(domain).frame_subjects[0]


@pytest.mark.parametrize("options,message", [
    (["--subjects", "0"], "positive integer"),
    (["--frames", "-3"], "positive integer"),
    (["--seconds", "0"], "positive number"),
    (["--threads", "x"], "positive integer"),
    (["--domain", "mars"], "invalid choice"),
])
def test_bad_options_are_usage_errors(capsys, options, message):
    with pytest.raises(SystemExit) as e:
        main(["bench", *options])
    assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("options,message", [
    (["--model", "no-such-model"], "unknown model"),
    (["--model", "missing.onnx"], "does not exist"),
    (["--subjects", "3", "--data", "x.txt"], "exclude each other"),
    (["--data", "/no/such/file.txt"], "does not exist"),
    (["--model", "eth-paper", "--domain", "ngsim"], "does not match"),
    (["--warmup", "-1"], "--warmup"),
])
def test_bad_values_are_clear_errors(capsys, options, message):
    assert main(["bench", *options, "--frames", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pishgu-edge bench: error:") and message in err
