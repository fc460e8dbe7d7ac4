"""Cheap static checks of the Jetson files: Dockerfile.jetson, jetson/, .ci/arm_checks.sh.

Nothing here builds an image or starts qemu (.ci/arm_checks.sh does that).
"""
import ast
import importlib.util
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile.jetson"
SCRIPTS = [ROOT / "jetson" / "check_wheels.sh", ROOT / "jetson" / "qemu_smoke.sh", ROOT / ".ci" / "arm_checks.sh"]


def _instructions():
    """Dockerfile instructions as (KEYWORD, argument) with line continuations joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, arg = line.partition(" ")
            out.append((key.upper(), arg.strip()))
    return out


def test_dockerfile_is_arm64_only():
    froms = [arg for key, arg in _instructions() if key == "FROM"]
    assert froms, "no FROM"
    assert all(arg.startswith("--platform=linux/arm64 ") for arg in froms), froms


def test_dockerfile_entrypoint_and_default_command(pyproject):
    ins = _instructions()
    entry = [json.loads(arg) for key, arg in ins if key == "ENTRYPOINT"]
    cmd = [json.loads(arg) for key, arg in ins if key == "CMD"]
    assert entry[-1] == ["pishgu-edge"]
    assert cmd[-1] == ["bench", "--domain", "ngsim"]
    assert "pishgu-edge" in pyproject["project"]["scripts"]


def test_dockerfile_installs_runtime_dependencies_only(pyproject):
    runs = " ".join(arg for key, arg in _instructions() if key == "RUN")
    assert "--only-binary=:all:" in runs
    for word in ("torch", "onnxruntime-gpu", "cuda", "[train]", "[dev]", "requirements"):
        assert word not in runs.lower(), word
    deps = " ".join(pyproject["project"]["dependencies"])
    assert "numpy" in deps and "onnxruntime" in deps


def _copied_sources():
    """Build-context sources of the COPY instructions (not COPY --from=stage), trailing / dropped."""
    out = []
    for key, arg in _instructions():
        words = arg.split()
        if key == "COPY" and not any(w.startswith("--from") for w in words):
            out += [w.rstrip("/") for w in words if not w.startswith("--")][:-1]
    return out


def test_dockerfile_copies_the_runtime_only(pyproject):
    """The image is built from pyproject.toml, the README and the runtime package: nothing of the
    training side (export/), tests or benchmarks, and no COPY of the whole context."""
    packages = pyproject["tool"]["setuptools"]["packages"]
    assert {p.split(".")[0] for p in packages} == {"pishgu_edge"}, packages
    need = {"pyproject.toml", pyproject["project"]["readme"], "pishgu_edge"}
    assert sorted(_copied_sources()) == sorted(need)
    for path in need:
        assert (ROOT / path).exists(), path


def test_default_command_is_a_valid_invocation():
    """The image's CMD parses with the real command line and its domain has a bundled model."""
    from pishgu_edge.cli import build_parser
    from pishgu_edge.registry import bundled_models, default_model

    cmd = [json.loads(arg) for key, arg in _instructions() if key == "CMD"][-1]
    args = build_parser().parse_args(cmd)
    assert args.command == "bench" and default_model(args.domain) in bundled_models()


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_shell_scripts_parse(script):
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("no bash")
    subprocess.run([bash, "-n", str(script)], check=True)
    assert script.read_text().startswith("#!/usr/bin/env bash\n")


def test_arm_checks_bounds_both_scripts_in_time():
    text = (ROOT / ".ci" / "arm_checks.sh").read_text()
    for name in ("check_wheels.sh", "qemu_smoke.sh"):
        assert re.search(r"timeout .*jetson/" + re.escape(name), text), name


def test_smoke_script_is_python38_and_deterministic():
    path = ROOT / "jetson" / "smoke.py"
    ast.parse(path.read_text(), feature_version=(3, 8))
    spec = importlib.util.spec_from_file_location("jetson_smoke", path)
    smoke = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(smoke)
    a, b = smoke.make_input(), smoke.make_input()
    assert a.shape == (smoke.N_MAX, 8, 2) and smoke.N_MAX >= max(smoke.BATCHES) and str(a.dtype) == "float32"
    assert (a == b).all()
