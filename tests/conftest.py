"""Shared fixtures and the opt-in switch for slow tests (CUBESEG_RUN_SLOW=1)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("CUBESEG_RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow test: set CUBESEG_RUN_SLOW=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (holding the Snakefile)."""
    return REPO


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """tests/data: small real files with their provenance notes."""
    return DATA
