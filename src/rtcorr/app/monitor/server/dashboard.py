"""The dashboard: one static page over the read API (`~rtcorr.app.monitor.server.routes`).

The page and its assets are the only things served without a token: they hold no data.
The page asks for a viewer's token once per browser session (kept in
``sessionStorage``) and sends it as ``Authorization: Bearer`` with every ``fetch``;
images and downloads are fetched the same way and shown or saved through ``blob:``
URLs, so no token ever sits in an address. Plain JavaScript with no build step, and no
inline script (the Content-Security-Policy of `~rtcorr.app.web.security` allows scripts
from the server alone); Plotly.js comes from the installed ``plotly`` package, as for
``rtcorr gui``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.web.routes_pages import plotly_js

__all__ = ["ASSETS", "STATIC", "router"]

#: The page's files.
STATIC = Path(__file__).parent / "static"
#: What ``/static/NAME`` serves, with its media type: these files and no other.
ASSETS = {
    "dashboard.js": "text/javascript; charset=utf-8",
    "dashboard.css": "text/css; charset=utf-8",
}


def router(context: ServerContext) -> APIRouter:
    """Return the routes of the page (``/``), its assets and Plotly.js (``/static/...``).

    Parameters
    ----------
    context : ServerContext
        Unused: the page reads everything through the API, with the viewer's token.
    """
    del context
    pages = APIRouter(include_in_schema=False)

    @pages.get("/")
    async def page() -> FileResponse:
        # no-cache: a new version of the server serves its new page at once.
        return FileResponse(
            STATIC / "dashboard.html",
            media_type="text/html; charset=utf-8",
            headers={"Cache-Control": "no-cache"},
        )

    @pages.get("/static/plotly.min.js")
    async def plotly() -> FileResponse:
        return FileResponse(plotly_js(), media_type="text/javascript; charset=utf-8")

    @pages.get("/static/{name}")
    async def asset(name: str) -> FileResponse:
        # A fixed list, never a path joined from the request: nothing else can be read.
        if name not in ASSETS:
            raise HTTPException(404, detail=f"no such file: /static/{name[:80]}")
        return FileResponse(
            STATIC / name, media_type=ASSETS[name], headers={"Cache-Control": "no-cache"}
        )

    return pages
