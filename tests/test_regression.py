"""benchmarks/regression.py: passes against a baseline measured just before, fails on an injected 3x slowdown."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnx")  # the reference workload is built with onnx.helper
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "regression.py"
sys.path.insert(0, str(SCRIPT.parent))
import regression  # noqa: E402


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), "--rounds", "7", "--repeat", "3", *args], capture_output=True,
                          text=True, timeout=120)


def test_regression_check_passes_then_fails_on_injected_slowdown(tmp_path):
    baseline = tmp_path / "baseline.json"
    made = _run("--baseline", str(baseline), "--update-baseline")
    assert made.returncode == 0, made.stderr
    data = json.loads(baseline.read_text())
    assert data["tolerance"] == 0.3 and set(data["cases"]) == {"ngsim-paper@158", "eth-paper@3", "vehicle@158"}
    assert list(data["hosts"]) == [regression.cpu_signature()]
    same = _run("--baseline", str(baseline))
    assert same.returncode == 0, same.stdout + same.stderr
    assert "passed" in same.stdout
    slow = _run("--baseline", str(baseline), "--slowdown", "3")
    assert slow.returncode == 1, slow.stdout + slow.stderr
    assert "FAIL" in slow.stdout


def test_committed_baseline_is_well_formed():
    data = json.loads((SCRIPT.parent / "latency_baseline.json").read_text())
    assert 0 < data["tolerance"] < 1 and "--update-baseline" in data["how"]
    for cases in [data["cases"]] + [h["cases"] for h in data.get("hosts", {}).values()]:
        for case in ("ngsim-paper@158", "eth-paper@3", "vehicle@158"):
            assert cases[case]["ratio"] > 0


def test_cpu_signature_names_family_and_model(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
                    "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 99\nmodel\t\t: 9\n")
    assert regression.cpu_signature(str(info)).endswith("(cpu family 26, model 2)")
    assert "(cpu family" not in regression.cpu_signature(str(tmp_path / "missing"))  # the model name alone


def test_baseline_is_this_cpus_else_the_highest_known():
    data = {"cases": {"a@1": {"ratio": 2.0}, "b@1": {"ratio": 5.0}},
            "hosts": {"X (cpu family 1, model 1)": {"cases": {"a@1": {"ratio": 3.0}, "b@1": {"ratio": 4.0}}}}}
    own, where = regression.baseline_for(data, "X (cpu family 1, model 1)")
    assert own == {"a@1": {"ratio": 3.0}, "b@1": {"ratio": 4.0}} and "this CPU" in where
    other, where = regression.baseline_for(data, "Y (cpu family 2, model 7)")
    assert other == {"a@1": {"ratio": 3.0}, "b@1": {"ratio": 5.0}} and "no baseline for this CPU" in where
    assert regression.baseline_for({"cases": {"a@1": {"ratio": 2.0}}}, "Z")[0] == {"a@1": {"ratio": 2.0}}


def test_missing_baseline_is_an_error(tmp_path):
    res = _run("--baseline", str(tmp_path / "none.json"), "--rounds", "1")
    assert res.returncode == 2 and "--update-baseline" in res.stderr
