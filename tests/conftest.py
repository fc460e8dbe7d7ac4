from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared() -> Path:
    """../shared beside the checkout; tests that need it skip when it is absent."""
    if not (SHARED / "README.md").is_file():
        pytest.skip(f"../shared not found at {SHARED}: shared data and checkpoints unavailable")
    return SHARED


@pytest.fixture
def no_matplotlib(monkeypatch):
    """Make `import matplotlib` fail, as on a runtime-only install."""
    import builtins

    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)


@pytest.fixture(scope="session")
def pyproject() -> dict:
    """The checkout's pyproject.toml, parsed."""
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        tomllib = pytest.importorskip("tomli")
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)
