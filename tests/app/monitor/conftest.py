"""Fixtures of the monitoring server's tests: a real server on loopback, a synthetic site.

``monitor`` starts `rtcorr.app.monitor.server.app.create_app` under uvicorn in a thread,
on a free port of 127.0.0.1, over a fresh data folder (SQLite); ``monitor_on(url)`` does
the same over a database URL (PostgreSQL). The site ``bridge`` has the points of `SITE`,
a station ``cam1`` and a viewer ``engineer``, whose tokens the fixture holds.
"""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from rtcorr.app.monitor.scene import SITE_CONFIG

pytest.importorskip("sqlalchemy", reason="the monitoring server needs the 'server' extra")
pytest.importorskip("alembic", reason="the monitoring server needs the 'server' extra")
pytest.importorskip("uvicorn", reason="the monitoring server needs the 'server' extra")

#: The synthetic site: a stationary point for camera motion, two points on the moving
#: part, an extensometer between them.
SITE = SITE_CONFIG + "\n[monitoring]\nevery_hours = 1\n"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@dataclass
class Monitor:
    """A running server: its URL, its context, the tokens of its station and viewer."""

    url: str
    context: Any
    station_token: str
    viewer_token: str
    _server: Any = field(repr=False)
    _thread: threading.Thread = field(repr=False)

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=30)

    def station_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.station_token}", "Tus-Resumable": "1.0.0"}

    def viewer_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.viewer_token}"}


def start_monitor(
    data: Path,
    url: str | None = None,
    *,
    site: str = SITE,
    background: bool = True,
    limits: Any = None,
) -> Monitor:
    """Start a server over `data` (and the database `url`), with the site ``bridge``."""
    import uvicorn

    from rtcorr.app.monitor.server.admin import add_station, add_viewer, put_site
    from rtcorr.app.monitor.server.app import create_app
    from rtcorr.app.monitor.server.context import ServerContext
    from rtcorr.app.monitor.server.sites import parse_site_config

    context = ServerContext.open(data, url, limits)
    put_site(context, "bridge", parse_site_config(site))
    station = add_station(context, "cam1", "bridge")
    viewer = add_viewer(context, "engineer")
    port = free_port()
    config = uvicorn.Config(
        create_app(context, background=background),
        host="127.0.0.1",
        port=port,
        log_level="warning",
        lifespan="on",
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the monitoring server did not start")
        time.sleep(0.02)
    return Monitor(f"http://127.0.0.1:{port}", context, station, viewer, server, thread)


@pytest.fixture
def monitor(tmp_path: Path) -> Iterator[Monitor]:
    """A running server over a fresh SQLite data folder, analysing in the background."""
    running = start_monitor(tmp_path / "data")
    try:
        yield running
    finally:
        running.stop()
        running.context.db.close()


def _starter(folder: Callable[[], Path]) -> Iterator[Callable[..., Monitor]]:
    started: list[Monitor] = []

    def start(url: str | None = None, **options: Any) -> Monitor:
        running = start_monitor(folder(), url, **options)
        started.append(running)
        return running

    try:
        yield start
    finally:
        for running in started:
            running.stop()
            running.context.db.close()


@pytest.fixture
def monitor_on(tmp_path: Path) -> Iterator[Callable[..., Monitor]]:
    """Start servers over given database URLs (``monitor_on(url, **options)``)."""
    count = itertools.count()
    yield from _starter(lambda: tmp_path / f"data{next(count)}")


@pytest.fixture(scope="module")
def monitor_for_module(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., Monitor]]:
    """Start servers that serve a whole module (starting one costs more than most tests)."""
    yield from _starter(lambda: tmp_path_factory.mktemp("data"))
