from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared() -> Path:
    """../shared beside the checkout; tests that need it skip when it is absent."""
    if not (SHARED / "README.md").is_file():
        pytest.skip(f"../shared not found at {SHARED}: shared data and checkpoints unavailable")
    return SHARED
