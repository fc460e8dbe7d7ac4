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


def _pyproject():
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        tomllib = pytest.importorskip("tomli")
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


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


def test_dockerfile_entrypoint_and_default_command():
    ins = _instructions()
    entry = [json.loads(arg) for key, arg in ins if key == "ENTRYPOINT"]
    cmd = [json.loads(arg) for key, arg in ins if key == "CMD"]
    assert entry[-1] == ["pishgu-edge"]
    assert cmd[-1] == ["bench", "--domain", "ngsim"]
    assert "pishgu-edge" in _pyproject()["project"]["scripts"]


def test_dockerfile_installs_runtime_dependencies_only():
    runs = " ".join(arg for key, arg in _instructions() if key == "RUN")
    assert "--only-binary=:all:" in runs
    for word in ("torch", "onnxruntime-gpu", "cuda", "[train]", "[dev]", "requirements"):
        assert word not in runs.lower(), word
    deps = " ".join(_pyproject()["project"]["dependencies"])
    assert "numpy" in deps and "onnxruntime" in deps


def test_dockerfile_copies_what_the_build_needs():
    copied = " ".join(arg for key, arg in _instructions() if key == "COPY" and "--from" not in arg)
    proj = _pyproject()
    need = ["pyproject.toml"]
    readme = proj["project"].get("readme")
    if isinstance(readme, str):
        need.append(readme)
    need += proj.get("tool", {}).get("setuptools", {}).get("packages", ["pishgu_edge"])
    for path in need:
        assert re.search(r"(^|\s)" + re.escape(path) + r"(\s|/|$)", copied), f"{path} is not COPYed"
        assert (ROOT / path).exists(), path


def test_default_command_domain_exists():
    from pishgu_edge.domains import DOMAINS

    assert "ngsim" in DOMAINS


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
    assert a.shape == (max(smoke.BATCHES), 8, 2) and str(a.dtype) == "float32"
    assert (a == b).all()
