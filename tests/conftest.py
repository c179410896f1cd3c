"""Fixtures shared by the whole suite: where the real recordings live."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
SHARED_DATA = REPOSITORY.parent / "shared" / "data"


def _require(path: Path, what: str) -> Path:
    if path.exists():
        return path
    message = (
        f"{what} not found at {path}: put the shared recordings (see ../shared/data/README.md) "
        "beside the repository"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real third-party recordings with ground truth."""
    return _require(SHARED_DATA, "../shared/data")


@pytest.fixture(scope="session")
def dic_challenge(shared_data: Path) -> Path:
    """DIC Challenge 2.0 Sample 15: Reference.tif, 8 deformed images, command.csv."""
    return _require(shared_data / "dic_challenge_15", "DIC Challenge sample 15")
