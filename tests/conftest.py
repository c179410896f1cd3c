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


CHROMIUM = Path("/usr/bin/chromium")


def _missing(message: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


#: How the browser tests start Chromium here: headless, as root, and without the
#: background connections this machine's closed network refuses.
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


@pytest.fixture(scope="session")
def chromium_args() -> list[str]:
    """The command-line flags of Chromium for the browser tests (a fresh list each time)."""
    return list(CHROMIUM_ARGS)


@pytest.fixture(scope="session")
def chromium() -> Path:
    """Debian's Chromium, driven by Playwright (never `playwright install`)."""
    if not CHROMIUM.exists():
        _missing(f"Chromium not found at {CHROMIUM}: install Debian's, apt-get install -y chromium")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _missing("the browser tests need Playwright: install the 'test' extra (playwright)")
    return CHROMIUM


@pytest.fixture(scope="session")
def web_extra() -> None:
    """The web app's libraries (the 'web' extra) and httpx for FastAPI's TestClient."""
    for module, package in (
        ("fastapi", "fastapi"),
        ("uvicorn", "uvicorn"),
        ("plotly", "plotly"),
        ("httpx2", "httpx2"),
        ("websockets", "websockets"),
    ):
        try:
            __import__(module)
        except ImportError:
            _missing(f"the web app needs {package}: install the 'web' and 'test' extras")
