"""Shared test fixtures: the real sample files in ../shared/fixtures (skipped with a reason where absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_FIXTURES = Path(os.environ.get("COLA_SHARED_FIXTURES", REPO.parent / "shared" / "fixtures"))


@pytest.fixture(scope="session")
def shared_fixtures() -> Path:
    """The folder of real sample files; tests that need it skip where it is absent."""
    if not SHARED_FIXTURES.is_dir():
        pytest.skip(f"real sample files not found at {SHARED_FIXTURES} (set COLA_SHARED_FIXTURES)")
    return SHARED_FIXTURES


def fixture_file(root: Path, relative: str) -> Path:
    path = root / relative
    if not path.exists():
        pytest.skip(f"fixture {relative} not found under {root}")
    return path


@pytest.fixture
def one_torch_thread():
    """Tiny models are fastest on one torch thread (two spin against other jobs on 2 cores); the
    process's setting is restored after the test. Modules that train use it for every test."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
