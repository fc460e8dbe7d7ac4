"""The vehicle LODO tables in the README and docs/results.md are the figures of the JSON the table command wrote
(benchmarks/results/robust_<recipe>.json): a rerun that changes the JSON, or an edit of the prose, shows up here."""
import importlib.util
import json
import re
import statistics
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPE = "vBV"  # the protocol's choice (benchmarks/ablation.md), shipped as `vehicle`


def _figures():
    return json.loads((ROOT / "benchmarks" / "results" / f"robust_{RECIPE}.json").read_text())


def _changes(cell):
    base = cell["baselines"][cell["best"]]
    ade = statistics.mean(r["ade"] for r in cell["runs"]) / base["ade"] - 1
    fde = statistics.mean(r["fde"] for r in cell["runs"]) / base["fde"] - 1
    return f"{ade * 100:+.1f} % / {fde * 100:+.1f} %"


def test_the_readme_vehicle_table_is_the_json():
    readme = (ROOT / "README.md").read_text()
    assert f"--prefix {RECIPE}-" in readme
    out = _figures()
    assert sorted(out["sets"]) == ["lankershim", "openacc", "peachtree", "us101"]
    for held, entry in out["sets"].items():
        assert all(len(cell["runs"]) == 3 for cell in entry["sigma"].values()), "three seeds per cell"
        row = next(line for line in readme.splitlines() if re.match(rf"\| {held}\b", line))
        cells = [c.strip().strip("*") for c in row.strip("|").split("|")[1:]]
        assert cells == [_changes(entry["sigma"][s]) for s in ("0.0", "0.03", "0.1")], held


def test_the_results_page_table_is_the_json():
    pytest.importorskip("torch", reason="experiments/robust_lodo.py imports the training side")
    spec = importlib.util.spec_from_file_location("robust_lodo", ROOT / "experiments" / "robust_lodo.py")
    lodo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lodo)
    page = (ROOT / "docs" / "results.md").read_text()
    table = page.split("<!-- robust-vehicle:begin -->\n", 1)[1].split("<!-- robust-vehicle:end -->", 1)[0]
    assert table.strip() == lodo.markdown(_figures()).strip()
    assert f"--prefix {RECIPE}-" in page


def test_the_bundled_vehicle_card_carries_the_choices_lodo_figures():
    """`vehicle` is the protocol's choice trained on all sources: its card holds the recipe's held-out figures per
    source and noise level (mean over seeds, the best baseline beside them), and the US-101 test figures."""
    from pishgu_edge import Predictor

    card = Predictor("vehicle").spec
    lodo, out = card.metrics["lodo"], _figures()
    assert lodo["recipe"] == RECIPE
    assert all(flag in card.train_command for flag in ("--noise-measure jerk", "--ema-epochs 18", "--split all"))
    for held, entry in out["sets"].items():
        for sigma, cell in entry["sigma"].items():
            got = lodo["sets"][held]["sigma"][sigma]
            assert got["ade"] == pytest.approx(statistics.mean(r["ade"] for r in cell["runs"]))
            assert got["best_baseline"]["name"] == cell["best"] and got["seeds"] == [0, 1, 2]
    assert card.metrics["test"]["samples"] == 1208 and card.metrics["test"]["ade"] < card.metrics["cv_test"]["ade"]
