"""Packaging: the wheel holds the runtime package alone (with its models), one version source, and a
runtime-only dev install collects every test module (torch tests skip)."""
import ast
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import pishgu_edge

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "pishgu_edge" / "models"
TRAINING = ("torch", "onnx", "export")  # what a runtime-only install lacks


def _checkout_files():
    """The files a fresh clone would hold (tracked, or untracked and not ignored), as they are now."""
    if shutil.which("git") is None:
        pytest.skip("no git")
    res = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True)
    if res.returncode != 0:
        pytest.skip("not a git checkout")
    return [p for p in res.stdout.decode().split("\0") if p and (ROOT / p).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    """The wheel `pip wheel` builds from a copy of the checkout, export/ included, with numpy,
    onnxruntime and torch unimportable (the version must be read without them)."""
    pytest.importorskip("setuptools")
    tmp = tmp_path_factory.mktemp("wheel")
    src, out, blockers = tmp / "src", tmp / "out", tmp / "blockers"
    for rel in _checkout_files():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, src / rel)
    blockers.mkdir()
    for name in ("numpy", "onnxruntime", "torch"):
        (blockers / f"{name}.py").write_text(f"raise ImportError('the build imported {name}')\n")
    env = dict(os.environ, PYTHONPATH=str(blockers))
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                          "--no-cache-dir", "-q", "-w", str(out)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    (path,) = out.glob("pishgu_edge-*.whl")
    with zipfile.ZipFile(path) as whl:
        yield whl


def test_wheel_holds_the_runtime_package_only(wheel):
    names = wheel.namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert top == {"pishgu_edge"}
    (top_level,) = [n for n in names if n.endswith(".dist-info/top_level.txt")]
    assert wheel.read(top_level).decode().split() == ["pishgu_edge"]
    sources = {p.relative_to(ROOT).as_posix() for p in (ROOT / "pishgu_edge").rglob("*.py")
               if "__pycache__" not in p.parts}
    assert sources <= set(names), sorted(sources - set(names))  # every subpackage is listed in pyproject


def test_wheel_bundles_the_models(wheel):
    names = set(wheel.namelist())
    models = {f"pishgu_edge/models/{p.name}" for p in MODELS.glob("*.onnx")}
    assert models and {n for n in names if n.endswith(".onnx")} == models
    assert {"pishgu_edge/models/NOTICE", "pishgu_edge/models/LICENSE-pishgu-weights"} <= names


def test_one_version_source(wheel, pyproject):
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "pishgu_edge.__version__"}
    (meta,) = [n for n in wheel.namelist() if n.endswith(".dist-info/METADATA")]
    assert f"Version: {pishgu_edge.__version__}\n" in wheel.read(meta).decode()


def test_dev_extra_is_runtime_only(pyproject):
    extras = pyproject["project"]["optional-dependencies"]
    names = {key: {re.match(r"[A-Za-z0-9_.-]+", d).group(0).lower() for d in deps} for key, deps in extras.items()}
    assert not names["dev"] & set(TRAINING) and "torch" in names["train"]


@pytest.mark.parametrize("path", sorted((ROOT / "tests").glob("test_*.py")), ids=lambda p: p.name)
def test_training_imports_skip_without_torch(path):
    """A test module imports torch / onnx only through pytest.importorskip, and export/ (which
    imports torch) only after importorskip("torch"): collection never fails on a runtime install."""
    skipped = set()
    for node in ast.parse(path.read_text()).body:
        for call in ast.walk(node):
            if (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute)
                    and call.func.attr == "importorskip" and call.args and isinstance(call.args[0], ast.Constant)):
                skipped.add(call.args[0].value)
        if isinstance(node, ast.Import):
            modules = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            modules = [node.module or ""]
        else:
            continue
        for module in modules:
            root = module.split(".")[0]
            assert root not in ("torch", "onnx"), f"line {node.lineno}: import {module}: use pytest.importorskip"
            assert root != "export" or "torch" in skipped, \
                f"line {node.lineno}: import {module} before pytest.importorskip('torch')"
