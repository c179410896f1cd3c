"""The monitoring server as one ASGI app: uploads, the read API, the dashboard, the workers.

`create_app` mounts the tus upload routes (stations), the REST API and the dashboard
(viewers) behind `~rtcorr.app.web.security.SiteGuard` (Host and Origin checks, security
headers), and runs the analysis worker and the alert service beside them for the app's
lifetime.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Iterable
from typing import Any

import anyio.to_thread
from fastapi import FastAPI

from rtcorr.app.monitor.server import alerts, dashboard, routes, uploads
from rtcorr.app.monitor.server.analysis import Analyser
from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.queue import recover
from rtcorr.app.monitor.server.worker import Worker
from rtcorr.app.web.security import SiteGuard, allowed_hosts, is_loopback

__all__ = ["REQUEST_THREADS", "create_app"]

#: Threads that serve the requests' blocking work.
REQUEST_THREADS = 8


def _bodies(method: str, path: str) -> tuple[str, ...] | None:
    if path.startswith("/api/v1/uploads"):
        # tus: a PATCH carries the bytes; creation (POST) and termination carry none.
        return ("application/offset+octet-stream",)
    return None


def create_app(
    context: ServerContext,
    *,
    host: str = "127.0.0.1",
    allow_hosts: Iterable[str] = (),
    workers: int = 1,
    background: bool = True,
) -> Any:
    """Return the server's ASGI app.

    Parameters
    ----------
    context : ServerContext
        The data folder, database, store and limits.
    host : str
        The address bound: which ``Host`` headers are served (`allowed_hosts`).
    allow_hosts : iterable of str
        More host names served (a reverse proxy's).
    workers : int
        Analysis threads in this process (0: none, another process analyses).
    background : bool
        Run the workers and the alert service (False: the routes only, for tests of them).
    """

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # Request threads: hashing, decoding and the database. SQLite takes one writer at
        # a time and the interpreter one thread: more threads than this only contend.
        anyio.to_thread.current_default_thread_limiter().total_tokens = REQUEST_THREADS
        running: list[Any] = []
        if background:
            # Jobs a killed server left running: all of them where this is the only process
            # at the queue (SQLite), those past their lease where others may be (PostgreSQL).
            recover(context.db, all_running=not context.db.is_postgresql)
            service = alerts.AlertService(context).start()
            running.append(service)
            analyser = Analyser(context)
            for _ in range(workers):
                running.append(Worker(context, analyser, on_result=service.notify).start())
        try:
            yield
        finally:
            for part in reversed(running):
                part.stop()

    app = FastAPI(
        title="rtcorr monitoring server",
        version="1",
        summary="Station uploads (tus 1.0), measured series, health and alerts.",
        lifespan=lifespan,
        # Nothing is readable without a token: the schema is served by the API itself,
        # behind the viewer's token (routes.py), and there is no public /docs page.
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
    )
    app.state.context = context
    app.include_router(uploads.router(context))
    app.include_router(routes.router(context))
    app.include_router(dashboard.router(context))
    return SiteGuard(
        app,
        allowed_hosts(host, allow_hosts),
        any_ip=not is_loopback(host),
        bodies=_bodies,
        program="rtcorr server serve",
    )
