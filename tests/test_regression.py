"""benchmarks/regression.py: passes against a baseline measured just before, fails on an injected 3x slowdown."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnx")  # the reference workload is built with onnx.helper
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "regression.py"


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), "--rounds", "7", *args], capture_output=True, text=True,
                          timeout=120)


def test_regression_check_passes_then_fails_on_injected_slowdown(tmp_path):
    baseline = tmp_path / "baseline.json"
    made = _run("--baseline", str(baseline), "--update-baseline")
    assert made.returncode == 0, made.stderr
    data = json.loads(baseline.read_text())
    assert data["tolerance"] == 0.3 and set(data["cases"]) == {"ngsim-paper@158", "eth-paper@3", "vehicle@158"}
    same = _run("--baseline", str(baseline))
    assert same.returncode == 0, same.stdout + same.stderr
    assert "passed" in same.stdout
    slow = _run("--baseline", str(baseline), "--slowdown", "3")
    assert slow.returncode == 1, slow.stdout + slow.stderr
    assert "FAIL" in slow.stdout


def test_committed_baseline_is_well_formed():
    data = json.loads((SCRIPT.parent / "latency_baseline.json").read_text())
    assert 0 < data["tolerance"] < 1 and "--update-baseline" in data["how"]
    for case in ("ngsim-paper@158", "eth-paper@3", "vehicle@158"):
        assert data["cases"][case]["ratio"] > 0


def test_missing_baseline_is_an_error(tmp_path):
    res = _run("--baseline", str(tmp_path / "none.json"), "--rounds", "1")
    assert res.returncode == 2 and "--update-baseline" in res.stderr
