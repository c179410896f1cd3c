"""What ``rtcorr server serve|add-site|add-station|add-viewer|export`` do.

``rtcorr.app.cli`` declares the options; these functions do the work and say what they
did as lines to print, or raise `CommandError` with the message and the exit status.
Every command opens the data folder's database (``--db`` for another) and brings its
schema up to date first.
"""

from __future__ import annotations

import dataclasses
import datetime
import time
from collections.abc import Iterable
from pathlib import Path
from typing import IO

from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.core.errors import RtcorrError

__all__ = [
    "CommandError",
    "add_site",
    "add_station",
    "add_viewer",
    "export",
    "open_context",
    "serve",
    "work",
]


class CommandError(RtcorrError):
    """A command that cannot be done: its message, and the exit status (2, or 3 for a wait)."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def open_context(data: Path, db: str | None) -> ServerContext:
    """Open and migrate a server's database and store.

    Raises
    ------
    CommandError
        For a bad URL, a database that cannot be reached or a folder that cannot be written.
    """
    from rtcorr.app.monitor.server.database import DatabaseUrlError

    try:
        return ServerContext.open(data, db)
    except DatabaseUrlError as error:
        raise CommandError(str(error)) from None
    except Exception as error:  # the server unreachable, a folder not writable
        raise CommandError(f"cannot open the database: {type(error).__name__}: {error}") from None


def serve(
    data: Path,
    db: str | None,
    *,
    host: str,
    port: int,
    workers: int,
    allow_hosts: Iterable[str],
    max_upload_mb: float,
    announce: IO[str],
) -> None:
    """Run the server until interrupted; first print where it serves on `announce`."""
    import uvicorn

    from rtcorr.app.monitor.server.app import create_app

    context = open_context(data, db)
    context.limits = dataclasses.replace(
        context.limits, max_upload_bytes=int(max_upload_mb * 1024 * 1024)
    )
    names = tuple(name.lower().split(":")[0] for name in allow_hosts if name)
    app = create_app(context, host=host, allow_hosts=names, workers=workers)
    shown = f"[{host}]" if ":" in host else host
    announce.write(
        f"rtcorr server: http://{shown}:{port}/ (data {Path(data).resolve()}, database "
        f"{'PostgreSQL' if context.db.is_postgresql else 'SQLite'}, {workers} analysis "
        f"worker{'s' if workers != 1 else ''})\n"
    )
    announce.flush()
    try:
        uvicorn.run(app, host=host, port=port, log_level="warning", timeout_graceful_shutdown=10)
    finally:
        context.db.close()


def work(data: Path, db: str | None, *, workers: int, announce: IO[str]) -> None:
    """Analyse the queue in this process until interrupted (beside ``serve --workers 0``).

    Jobs a dead worker left running are taken back once their lease is over
    (`~rtcorr.app.monitor.server.queue.LEASE_S`); the alerts of the results are judged by
    the server's alert service at its next round.
    """
    import signal
    import threading

    from rtcorr.app.monitor.server.analysis import Analyser
    from rtcorr.app.monitor.server.queue import recover
    from rtcorr.app.monitor.server.worker import Worker

    context = open_context(data, db)
    stop = threading.Event()
    for name in (signal.SIGINT, signal.SIGTERM):
        signal.signal(name, lambda *_: stop.set())
    recover(context.db)
    analyser = Analyser(context)
    running = [Worker(context, analyser).start() for _ in range(workers)]
    announce.write(
        f"rtcorr server work: {workers} analysis worker{'s' if workers != 1 else ''} on "
        f"{Path(data).resolve()} ({'PostgreSQL' if context.db.is_postgresql else 'SQLite'})\n"
    )
    announce.flush()
    try:
        stop.wait()
    finally:
        for worker in running:
            worker.stop()
        context.db.close()


def _instant(text: str | None, path: Path) -> datetime.datetime:
    if text is None:
        return datetime.datetime.fromtimestamp(path.stat().st_mtime, datetime.UTC)
    try:
        instant = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise CommandError(f"--reference-captured-at {text!r} is not ISO 8601") from None
    return instant if instant.tzinfo else instant.replace(tzinfo=datetime.UTC)


def add_site(
    data: Path,
    db: str | None,
    name: str,
    config: Path,
    *,
    reference: Path | None = None,
    reference_captured_at: str | None = None,
) -> list[str]:
    """Add a site or change its config (its history is then analysed again)."""
    from rtcorr.app.monitor.server.admin import AdminError, put_site, store_reference
    from rtcorr.app.monitor.server.ingest import IngestError
    from rtcorr.app.monitor.server.sites import load_site_config
    from rtcorr.io.config import ConfigError

    try:
        site = load_site_config(config)
    except ConfigError as error:
        raise CommandError(str(error)) from None
    context = open_context(data, db)
    try:
        change = put_site(context, name, site)
        if reference is not None:
            captured = _instant(reference_captured_at, reference)
            image = store_reference(context, name, reference, captured)
            change = put_site(context, name, site, image)
    except (AdminError, IngestError, OSError) as error:
        raise CommandError(str(error)) from None
    finally:
        context.db.close()
    if change.created:
        return [f"site {name!r} added (config version {change.version})"]
    if change.queued:
        return [
            f"site {name!r}: config version {change.version}; {change.queued} images queued "
            "to be analysed again (the dashboard shows the progress)"
        ]
    return [f"site {name!r}: config version {change.version}"]


def add_station(data: Path, db: str | None, name: str, site: str) -> list[str]:
    """Add a station; its token is the last line (shown once, only its hash is kept)."""
    from rtcorr.app.monitor.server import admin

    context = open_context(data, db)
    try:
        token = admin.add_station(context, name, site)
    except admin.AdminError as error:
        raise CommandError(str(error)) from None
    finally:
        context.db.close()
    return [f"station {name!r} uploads to site {site!r}; its token (shown once):", token]


def add_viewer(data: Path, db: str | None, name: str) -> list[str]:
    """Add a reader of the dashboard and the API; its token is the last line."""
    from rtcorr.app.monitor.server import admin

    context = open_context(data, db)
    try:
        token = admin.add_viewer(context, name)
    except admin.AdminError as error:
        raise CommandError(str(error)) from None
    finally:
        context.db.close()
    return [f"viewer {name!r}; the token the dashboard asks for (shown once):", token]


def export(
    data: Path, db: str | None, site: str, out: Path | None, wait: float | None, stdout: IO[str]
) -> int:
    """Write a site's series (CSV, or HDF5 for ``.h5``); return the rows written.

    Raises
    ------
    CommandError
        For an unknown site, or (status 3) images still not analysed after `wait` s.
    """
    from sqlalchemy import select

    from rtcorr.app.monitor.server.queue import pending
    from rtcorr.app.monitor.server.schema import sites
    from rtcorr.app.monitor.server.series import site_series, write_csv, write_hdf5

    context = open_context(data, db)
    try:
        with context.db.read() as connection:
            site_id = connection.execute(select(sites.c.id).where(sites.c.name == site)).scalar()
        if site_id is None:
            raise CommandError(f"no site is called {site!r}")
        if wait is not None:
            deadline = time.monotonic() + wait
            while True:
                with context.db.read() as connection:
                    left = pending(connection, site_id)
                if left == 0:
                    break
                if time.monotonic() > deadline:
                    raise CommandError(
                        f"{left} images of {site!r} still not analysed after {wait:g} s: is "
                        "`rtcorr server serve` running on this data?",
                        status=3,
                    )
                time.sleep(0.2)
        with context.db.read() as connection:
            series = site_series(connection, site_id)
    finally:
        context.db.close()
    if out is None:
        write_csv(series, stdout)
    elif out.suffix.lower() in (".h5", ".hdf5"):
        write_hdf5(series, out)
    else:
        with open(out, "w", newline="", encoding="utf-8") as stream:
            write_csv(series, stream)
    return len(series.rows)
