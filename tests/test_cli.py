"""The package's shape: a numpy-only core that imports no command-line code, no import cycles, and
commands that share their argument types and their format sniffer."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

from pishgu_edge.cli import main
from pishgu_edge.errors import DataError
from pishgu_edge.formats import KIND_NAMES, LABELLED_KINDS, TRACK_KINDS, detect_kind

PACKAGE = Path(__file__).resolve().parents[1] / "pishgu_edge"
CORE = ("errors", "domains", "card", "registry", "checks", "predictor", "parallel", "tracks", "replay", "metrics",
        "windows", "readers", "formats", "datasets", "evaluate", "timing")
NUMPY_ONLY = [m for m in CORE if m != "predictor"]


@pytest.mark.parametrize("module", NUMPY_ONLY)
def test_core_module_does_not_load_onnxruntime(module):
    code = f"import pishgu_edge.{module}, sys; assert 'onnxruntime' not in sys.modules, sorted(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_core_loads_no_command_line_code():
    code = ("import sys; import " + ", ".join(f"pishgu_edge.{m}" for m in CORE)
            + "; print(sorted(m for m in sys.modules if m.startswith('pishgu_edge.cli') or m in ('torch', 'export')))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "[]"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports():
    """{module: (top-level imports of package modules, package imports inside functions)}."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    out = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        top, nested = set(), set()
        tree = ast.parse(path.read_text())
        inside = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) for n in ast.walk(f)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                target = f"{base}.{node.module}" if node.module else base
                found = {f"{target}.{a.name}" if f"{target}.{a.name}" in files else target for a in node.names}
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
                found = {m for m in mods if m.split(".")[0] == "pishgu_edge"}
            else:
                continue
            (nested if id(node) in inside else top).update(found)
        out[name] = (top, nested)
    return out


def test_no_import_cycles_and_no_imports_dodging_them():
    imports = _imports()
    nested = {name: found for name, (_, found) in imports.items() if found}
    # Only __getattr__'s lazy Predictor, and `pishgu-edge serve`'s Ray side (the optional extra serve).
    assert nested == {"pishgu_edge": {"pishgu_edge.predictor"}, "pishgu_edge.cli.serve": {"pishgu_edge.serve"}}
    graph = {name: top for name, (top, _) in imports.items()}

    def reach(start):
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo += graph.get(m, ())
        return seen

    for name in graph:
        assert name not in reach(name), f"{name} imports itself through a cycle"
    for name in CORE:
        assert not {m for m in reach(f"pishgu_edge.{name}") if m.startswith("pishgu_edge.cli")}, name


@pytest.mark.parametrize("command", [
    ["eval", "--baseline", "cv", "--data", "x.txt"],
    ["bench"],
    ["predict", "--model", "eth", "--input", "x.txt", "--out", "p.csv"],
])
@pytest.mark.parametrize("threads", ["0", "-1", "two"])
def test_threads_is_one_usage_checked_option(capsys, command, threads):
    with pytest.raises(SystemExit) as e:
        main([*command, "--threads", threads])
    assert e.value.code == 2 and "--threads: expected a positive integer" in capsys.readouterr().err


US101 = "scenario,obstacle_id,time_step,x_m,y_m\n" + "".join(f"S,{v},{t},{t * 1.1 + v},0\n" for t in range(3)
                                                              for v in (1, 2))
FILES = {"sgan": "0 1 1.0 2.0\n10 1 1.1 2.0\n", "mot": "1,3,10,20,4,8,0.9,-1,-1,-1\n2,3,11,20,4,8,0.9,-1,-1,-1\n",
         "us101": US101, "unknown": "hello world\n", "empty": "", "missing": None}


@pytest.mark.parametrize("name", sorted(FILES))
def test_eval_and_predict_classify_files_alike(tmp_path, capsys, name):
    """Both commands sniff with datasets.detect_kind: each accepts its kinds and rejects the others, and
    a file neither can read is rejected by both with the same reason."""
    path = tmp_path / f"{name}.txt"
    if FILES[name] is not None:
        path.write_text(FILES[name])
    try:
        kind, reason = detect_kind(path), None
    except DataError as e:
        kind, reason = None, str(e).split(";")[0]
    errors = {}
    for command, argv in (("eval", ["eval", "--baseline", "cv", "--data", str(path)]),
                          ("predict", ["predict", "--model", "zara1-paper", "--input", str(path),
                                       "--out", str(tmp_path / "p.csv")])):
        main(argv)
        errors[command] = capsys.readouterr().err
    if kind is None:
        assert reason in errors["eval"] and reason in errors["predict"]
        return
    for command, accepted in (("eval", LABELLED_KINDS), ("predict", TRACK_KINDS)):
        rejected = f"looks like {KIND_NAMES[kind]}" in errors[command]
        assert rejected == (kind not in accepted), (command, errors[command])
        assert "unknown format" not in errors[command]
