"""The HTTP and WebSocket face of the live measurement app: `create_app`, `serve`.

Everything the page does goes through the REST API below (OpenAPI at
``/openapi.json``) and one WebSocket, so a script can drive a
measurement without the page. A refused request gets a 4xx answer whose ``detail`` says
what was wrong: 404 for an unknown id, 409 when the state forbids it (starting twice,
editing while measuring), 422 for a bad value, 401 without the token.

WebSocket ``/ws``
    The server pushes, to each page, binary preview frames (at most `PREVIEW_RATE` a
    second and only when the frame changed: `~rtcorr.app.web.controller.PREVIEW_HEADER`
    then 8-bit pixels) and, about `STATUS_RATE` times a second, two JSON messages:
    ``{"type": "status", "version", "source", "measurement", "focus"}`` and
    ``{"type": "samples", "reset", ...}`` with the samples measured since the last one
    (`Controller.samples`; ``reset`` is true for a new measurement, whose history comes
    first). The page sends ``{"type": "view", "x0", "y0", "x1", "y1", "width",
    "height", "fps"}`` to choose the region of the frame it shows, the size of its canvas
    and, optionally, the live view's frames per second (at most `PREVIEW_RATE`: a page on
    the measuring machine draws in the CPU the measurement needs).

Authentication
    Bound to the loopback, `LiveServer` needs no token unless one is given (``rtcorr gui``
    makes one); on any other address it always does, and makes one when none is given.
    With a token, every request and the WebSocket must carry it: ``Authorization: Bearer
    TOKEN``, or ``?token=TOKEN`` once (the answer sets a cookie that carries it from then
    on; the page itself is then loaded again without it in the address).

Other sites
    In every mode, `~rtcorr.app.web.security.SiteGuard` answers 400 to a ``Host`` the
    server does not serve (DNS rebinding), 403 to a request or WebSocket from another
    site's page (``Origin``), 415 to a state-changing request whose body is not JSON, and
    adds a strict Content-Security-Policy and ``X-Frame-Options: DENY`` (docs/gui.md,
    Security).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import os
import socket
import threading
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from http.cookies import SimpleCookie
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import parse_qs, parse_qsl, urlencode

try:
    from fastapi import FastAPI, Query, Request, WebSocket, WebSocketDisconnect
    from fastapi.concurrency import run_in_threadpool
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response
    from fastapi.staticfiles import StaticFiles
    from pydantic import BaseModel, ConfigDict, Field
    from starlette.exceptions import HTTPException as StarletteHTTPException
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError(
        "rtcorr gui needs FastAPI and uvicorn: install the 'web' extra, pip install 'rtcorr[web]'"
    ) from error

from rtcorr.app.web import limits
from rtcorr.app.web.controller import (
    MAX_RATE,
    PROJECT_PATTERN,
    Controller,
    GuiError,
    InvalidRequestError,
    View,
)
from rtcorr.app.web.limits import BodyLimit, MessageError, problems, read_message
from rtcorr.app.web.security import (
    SiteGuard,
    allowed_hosts,
    check_token,
    is_loopback,
    new_token,
)
from rtcorr.core.errors import RtcorrError
from rtcorr.io.config import (
    MAX_NAME,
    MAX_PER_MM,
    MAX_SUBSET,
    MAX_UPSAMPLE,
    MIN_PER_MM,
    MIN_SUBSET,
    NAME_PATTERN,
)

__all__ = [
    "COOKIE",
    "PREVIEW_RATE",
    "STATUS_RATE",
    "LiveServer",
    "create_app",
    "is_loopback",
    "serve",
]

log = logging.getLogger("rtcorr.gui")

STATIC = Path(__file__).parent / "static"
#: Most preview frames a second per page.
PREVIEW_RATE = 15.0
#: Status and sample messages a second per page.
STATUS_RATE = 5.0
#: The cookie that carries the token after ``?token=``.
COOKIE = "rtcorr_token"
#: Samples sent to a page that connects during a measurement.
HISTORY = 2000

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
App = Callable[[Scope, Receive, Send], Awaitable[None]]


# -- request bodies -------------------------------------------------------------------
#
# Strict: a number is a JSON number ("320" and true are refused), a flag a JSON boolean,
# unknown fields are refused, and every number is finite and within the limits of the
# configuration (rtcorr.io.config), the same limits as a TOML file and the command line.


class _Body(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


#: A position, px: finite (where in the frame is the controller's check).
Px = Annotated[float, Field(allow_inf_nan=False, ge=-1e9, le=1e9)]
#: A point's or extensometer's name (NAME_PATTERN, as in a config file).
Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=MAX_NAME)]
#: A point's id, as the API gives it (``pt1``...).
Id = Annotated[str, Field(min_length=1, max_length=64)]


class XY(_Body):
    """A position on the frame, px (x: column, y: row)."""

    x: Px
    y: Px


class PointIn(_Body):
    """A point to place."""

    x: Px = Field(description="Column, px.")
    y: Px = Field(description="Row, px.")
    name: Name | None = Field(None, description="Its name in results.csv; p1, p2... by default.")


class PointPatch(_Body):
    """Changes to a point; what is left out (or null) is kept."""

    name: Name | None = None
    x: Px | None = None
    y: Px | None = None


class ExtensometerIn(_Body):
    """An extensometer to place: each end a point id, or a position for a new point."""

    a: Id | XY
    b: Id | XY
    name: Name | None = Field(None, description="e1, e2... by default.")


class ExtensometerPatch(_Body):
    """A new name for an extensometer."""

    name: Name


class ReferenceIn(_Body):
    """The point on a stationary background, or null for none."""

    point: Id | None


class ScaleIn(_Body):
    """The scale: two points and their known distance (thesis "Get scale"), or px/mm as is.

    Give ``a``, ``b`` and ``length_mm``, or ``px_per_mm``; give nothing to remove it.
    """

    a: XY | None = None
    b: XY | None = None
    length_mm: Annotated[float, Field(allow_inf_nan=False, gt=0, le=1e9)] | None = None
    px_per_mm: Annotated[float, Field(ge=MIN_PER_MM, le=MAX_PER_MM)] | None = None


class SettingsPatch(_Body):
    """Settings to change; what is left out is kept. ``rate: null`` measures every frame."""

    subset: Annotated[int, Field(ge=MIN_SUBSET, le=MAX_SUBSET, description="N, px.")] = None  # type: ignore[assignment]
    upsample: Annotated[
        int, Field(ge=1, le=MAX_UPSAMPLE, description="κ: results on a 1/κ px grid.")
    ] = None  # type: ignore[assignment]
    mode: Literal["small", "large"] = None  # type: ignore[assignment]
    rate: Annotated[float, Field(gt=0, le=MAX_RATE, description="Sampling rate, Hz.")] | None = (
        Field(None, description="Sampling rate, Hz; null: every frame.")
    )
    save_frames: bool = None  # type: ignore[assignment]
    project: Annotated[str, Field(pattern=PROJECT_PATTERN, max_length=64)] = None  # type: ignore[assignment]


class FocusIn(_Body):
    """The focus meter's region [x0, y0, x1, y1] px, or null for the whole frame."""

    roi: Annotated[list[Px], Field(min_length=4, max_length=4)] | None


class Problem(BaseModel):
    """A refusal: what was wrong, as text, or the list of a request's problems.

    The list (``loc``, ``msg``, ``type``, ``input`` shortened) is for a request that does not
    fit its schema.
    """

    detail: str | list[dict[str, Any]]


def _problem(description: str) -> dict[str, Any]:
    return {"model": Problem, "description": description}


#: What any route may answer besides its own: documented on every route.
_REFUSALS: dict[int | str, dict[str, Any]] = {
    400: _problem("A Host the server does not serve, or a malformed request."),
    401: _problem("Without the token (when the server has one)."),
    403: _problem("A request from another site's page (Origin)."),
    413: _problem("A request body over the limit (1 MiB; 4 MiB for a config)."),
    415: _problem("A body that is not JSON (TOML for PUT /api/config)."),
    422: _problem("A value that is not valid."),
}
_NOT_FOUND = {404: _problem("An unknown id, measurement or file.")}


def _links(what: str, parameter: str, operations: tuple[str, ...]) -> dict[int | str, Any]:
    """Return the 201 answer of a route that makes a gauge: its id links to those taking it."""
    return {
        201: {
            "description": f"The {what} placed.",
            "links": {
                name: {"operationId": name, "parameters": {parameter: "$response.body#/id"}}
                for name in operations
            },
        }
    }


_CONFLICT = {409: _problem("The state forbids it now: measuring, or not measuring.")}


# -- the token guard ------------------------------------------------------------------


class TokenGuard:
    """ASGI middleware: refuse every request and WebSocket that lacks the token.

    Parameters
    ----------
    app : ASGI app
        The app guarded.
    token : str
        The token: ``Authorization: Bearer``, ``?token=`` (then a cookie) or the cookie.
    """

    def __init__(self, app: App, token: str) -> None:
        self.app = app
        self.token = check_token(token)

    def _given(self, scope: Scope) -> tuple[str | None, bool]:
        headers = {key.lower(): value for key, value in scope.get("headers", [])}
        auth = headers.get(b"authorization", b"").decode("latin-1")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip(), False
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if "token" in query:
            return query["token"][0], True
        cookie = SimpleCookie()
        with contextlib.suppress(Exception):
            cookie.load(headers.get(b"cookie", b"").decode("latin-1"))
        if COOKIE in cookie:
            return cookie[COOKIE].value, False
        return None, False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on with the right token, refuse it otherwise."""
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        given, from_query = self._given(scope)
        if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
            why = "a token is required" if given is None else "the token is wrong"
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008, "reason": why})
                return
            body = json.dumps(
                {
                    "detail": f"{why}: send 'Authorization: Bearer TOKEN' or open the page "
                    "with ?token=TOKEN (the token rtcorr gui printed at start)"
                }
            ).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 401,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"www-authenticate", b"Bearer"),
                        (b"content-length", str(len(body)).encode()),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        if not (from_query and scope["type"] == "http"):
            await self.app(scope, receive, send)
            return
        # Behind a TLS proxy, uvicorn takes the scheme from its X-Forwarded-Proto.
        secure = "; Secure" if scope.get("scheme") == "https" else ""
        cookie = (f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict{secure}").encode()
        if scope.get("method") in ("GET", "HEAD") and scope.get("path") == "/":
            # The page's first load: the cookie carries the token from now on, and the
            # address bar and the history keep the address without it.
            rest = [
                (key, value)
                for key, value in parse_qsl(scope.get("query_string", b"").decode("latin-1"))
                if key != "token"
            ]
            location = "/" + (f"?{urlencode(rest)}" if rest else "")
            await send(
                {
                    "type": "http.response.start",
                    "status": 303,
                    "headers": [
                        (b"location", location.encode()),
                        (b"set-cookie", cookie),
                        (b"cache-control", b"no-store"),
                        (b"content-length", b"0"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": b""})
            return

        async def send_with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), (b"set-cookie", cookie)]
            await send(message)

        await self.app(scope, receive, send_with_cookie)


# -- the app --------------------------------------------------------------------------


def _plotly_js() -> Path:
    try:
        path = Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))
    except ModuleNotFoundError:
        raise GuiError(
            "the live plots need plotly.js from the 'plotly' package: install the 'web' "
            "extra, pip install 'rtcorr[web]'"
        ) from None
    return path


def create_app(
    controller: Controller,
    token: str | None = None,
    *,
    hosts: Iterable[str] | None = None,
    any_ip: bool = False,
) -> FastAPI:
    """Build the FastAPI app of the live measurement app around a controller.

    Parameters
    ----------
    controller : Controller
        The state and threads; the app neither starts nor closes it.
    token : str, optional
        When given (at least 16 characters), every request and the WebSocket must carry it.
    hosts : iterable of str, optional
        The host names served (``Host``); the loopback's by default (`allowed_hosts`).
    any_ip : bool, optional
        Serve any IP address in ``Host`` (an address other than the loopback), not only
        loopback addresses.

    Returns
    -------
    FastAPI
        The app, behind the site guard (`~rtcorr.app.web.security.SiteGuard`: Host,
        Origin and media-type checks, security headers) and the token guard when there
        is a token.

    Raises
    ------
    GuiError
        For a token under 16 characters.
    """
    if token is not None:
        check_token(token)
    app = FastAPI(
        # FastAPI's /docs and /redoc pages load their scripts from a CDN: not here.
        docs_url=None,
        redoc_url=None,
        title="rtcorr live measurement",
        version=_version(),
        description=(
            "The API behind `rtcorr gui`: place points and extensometers on the live "
            "frame, set the scale and the settings, start and stop a measurement, read "
            "its samples and download its files. The page uses this API and the "
            "WebSocket /ws only (see docs/gui.md)."
        ),
        responses=_REFUSALS,
    )

    @app.exception_handler(GuiError)
    async def refused(request: Request, error: GuiError) -> JSONResponse:
        return JSONResponse({"detail": _detail(error)}, status_code=error.status)

    @app.exception_handler(RtcorrError)
    async def invalid(request: Request, error: RtcorrError) -> JSONResponse:
        return JSONResponse({"detail": _detail(error)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_refused(request: Request, error: StarletteHTTPException) -> Response:
        headers = dict(error.headers or {})
        if error.status_code == 405:
            # Starlette's Allow names the methods of one route; a path has a route per
            # method here: all of them.
            headers["Allow"] = ", ".join(_methods(app, request.url.path))
        return JSONResponse(
            {"detail": error.detail}, status_code=error.status_code, headers=headers
        )

    @app.exception_handler(RequestValidationError)
    async def unfit(request: Request, error: RequestValidationError) -> JSONResponse:
        # FastAPI's own answer echoes the whole input (a 100 MB name, a 100 MB answer).
        return JSONResponse({"detail": problems(error.errors())}, status_code=422)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    async def plotly() -> FileResponse:
        return FileResponse(_plotly_js(), media_type="text/javascript")

    # -- state and source
    #
    # Routes that call the controller are plain functions: FastAPI runs them in its thread
    # pool, so that a slow one (a large config, a frame's focus) never holds up the event
    # loop, which serves every page's WebSocket.

    @app.get("/api/state", tags=["state"])
    def get_state() -> dict[str, Any]:
        """Get the whole set-up: settings, gauges, reference, scale, source, measurement."""
        return controller.state()

    @app.get("/api/source", tags=["state"])
    def get_source() -> dict[str, Any]:
        """Get the source and the camera status: model, exposure, frame rate, chip temperature."""
        return controller.source_info()

    @app.get(
        "/api/preview",
        tags=["state"],
        response_class=Response,
        responses={
            200: {
                "content": {
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
                },
                "description": "The preview message.",
            },
            503: _problem("No frame yet."),
        },
    )
    async def get_preview(
        x0: Annotated[float, Query(allow_inf_nan=False, ge=-1e9, le=1e9)] = 0,
        y0: Annotated[float, Query(allow_inf_nan=False, ge=-1e9, le=1e9)] = 0,
        x1: Annotated[float, Query(allow_inf_nan=False, ge=-1e9, le=1e9)] = 1e9,
        y1: Annotated[float, Query(allow_inf_nan=False, ge=-1e9, le=1e9)] = 1e9,
        width: Annotated[int, Query(ge=1, le=16384)] = 960,
        height: Annotated[int, Query(ge=1, le=16384)] = 720,
    ) -> Response:
        """Get the live frame as the WebSocket sends it: a 28-byte header, then 8-bit pixels."""
        data = await asyncio.to_thread(controller.preview, View(x0, y0, x1, y1, width, height))
        if data is None:
            return JSONResponse({"detail": "no frame yet"}, status_code=503)
        return Response(data, media_type="application/octet-stream")

    # -- points

    @app.get("/api/points", tags=["gauges"])
    def list_points() -> list[dict[str, Any]]:
        """List the points: id, name, x, y (px)."""
        return controller.points()

    @app.post(
        "/api/points",
        tags=["gauges"],
        status_code=201,
        responses=_CONFLICT
        | _links("point", "point_id", ("update_point", "delete_point", "point_quality")),
    )
    def add_point(body: PointIn) -> dict[str, Any]:
        """Place a tracked point; its N × N subset must fit in the frame."""
        return controller.add_point(body.x, body.y, body.name)

    @app.patch(
        "/api/points/{point_id}",
        tags=["gauges"],
        responses=_NOT_FOUND | _CONFLICT,
        operation_id="update_point",
    )
    def update_point(point_id: str, body: PointPatch) -> dict[str, Any]:
        """Rename or move a point."""
        return controller.update_point(point_id, name=body.name, x=body.x, y=body.y)

    @app.delete(
        "/api/points/{point_id}",
        tags=["gauges"],
        responses=_NOT_FOUND | _CONFLICT,
        operation_id="delete_point",
    )
    def delete_point(point_id: str) -> dict[str, Any]:
        """Delete a point and the extensometers that end at it; says which went."""
        return controller.delete_point(point_id)

    @app.get(
        "/api/points/{point_id}/quality",
        tags=["set-up"],
        responses=_NOT_FOUND | _CONFLICT | {503: _problem("No frame yet.")},
        operation_id="point_quality",
    )
    async def point_quality(point_id: str) -> dict[str, Any]:
        """Assess the pattern of the point's subset: MIG, entropy, uniqueness, noise floor."""
        return await asyncio.to_thread(controller.quality, point_id)

    # -- extensometers

    @app.get("/api/extensometers", tags=["gauges"])
    def list_extensometers() -> list[dict[str, Any]]:
        """List the extensometers: id, name, a, b (point ids), length_px."""
        return controller.extensometers()

    @app.post(
        "/api/extensometers",
        tags=["gauges"],
        status_code=201,
        responses=_NOT_FOUND
        | _CONFLICT
        | _links("extensometer", "gauge_id", ("update_extensometer", "delete_extensometer")),
    )
    def add_extensometer(body: ExtensometerIn) -> dict[str, Any]:
        """Place an extensometer between two points (ids, or positions for new points)."""
        ends = [e if isinstance(e, str) else (e.x, e.y) for e in (body.a, body.b)]
        return controller.add_extensometer(ends[0], ends[1], body.name)

    @app.patch(
        "/api/extensometers/{gauge_id}",
        tags=["gauges"],
        responses=_NOT_FOUND | _CONFLICT,
        operation_id="update_extensometer",
    )
    def update_extensometer(gauge_id: str, body: ExtensometerPatch) -> dict[str, Any]:
        """Rename an extensometer."""
        return controller.update_extensometer(gauge_id, name=body.name)

    @app.delete(
        "/api/extensometers/{gauge_id}",
        tags=["gauges"],
        responses=_NOT_FOUND | _CONFLICT,
        operation_id="delete_extensometer",
    )
    def delete_extensometer(gauge_id: str) -> dict[str, Any]:
        """Delete an extensometer; its points stay."""
        return controller.delete_extensometer(gauge_id)

    @app.put("/api/reference", tags=["gauges"], responses=_NOT_FOUND | _CONFLICT)
    def set_reference(body: ReferenceIn) -> dict[str, Any]:
        """Mark a point as the stationary reference (its motion is subtracted), or none."""
        return controller.set_reference(body.point)

    @app.put("/api/scale", tags=["gauges"], responses=_CONFLICT)
    def set_scale(body: ScaleIn) -> dict[str, Any]:
        """Set the scale from two points and their distance in mm, or as px/mm; or remove it."""
        return controller.set_scale(
            px_per_mm=body.px_per_mm,
            a=None if body.a is None else (body.a.x, body.a.y),
            b=None if body.b is None else (body.b.x, body.b.y),
            length_mm=body.length_mm,
        )

    # -- settings and config

    @app.get("/api/settings", tags=["settings"])
    def get_settings() -> dict[str, Any]:
        """N, κ, mode, sampling rate (null: every frame), saving frames, project."""
        return controller.settings.as_dict()

    @app.patch("/api/settings", tags=["settings"], responses=_CONFLICT)
    def update_settings(body: SettingsPatch) -> dict[str, Any]:
        """Change some settings; a new N must fit every point."""
        changes = {name: getattr(body, name) for name in body.model_fields_set}
        for name in ("subset", "upsample", "mode", "save_frames", "project"):
            if name in changes and changes[name] is None:
                raise InvalidRequestError(f"{name} cannot be null")
        return controller.update_settings(**changes)

    @app.get(
        "/api/config",
        tags=["settings"],
        response_class=Response,
        responses={
            200: {
                "content": {"application/toml": {"schema": {"type": "string"}}},
                "description": "The config, TOML.",
            }
        },
    )
    def get_config(download: bool = False) -> PlainTextResponse:
        """Get the set-up as the TOML config of DESIGN.md, which `rtcorr measure --config` reads."""
        headers = {"Content-Disposition": 'attachment; filename="rtcorr.toml"'} if download else {}
        return PlainTextResponse(
            controller.config_toml(), media_type="application/toml", headers=headers
        )

    @app.put(
        "/api/config",
        tags=["settings"],
        responses=_CONFLICT,
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/toml": {"schema": {"type": "string"}},
                    "text/plain": {"schema": {"type": "string"}},
                },
            }
        },
    )
    async def put_config(request: Request) -> dict[str, Any]:
        """Load a TOML config: replaces points, extensometers, scale, N, κ and mode."""
        raw = await request.body()  # at most limits.MAX_CONFIG_BODY (BodyLimit)
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise InvalidRequestError("the config must be UTF-8 TOML text") from None
        # Parsing and checking 1,000 points takes a while: not on the event loop.
        return await run_in_threadpool(controller.load_toml, text)

    # -- set-up aids

    @app.get("/api/focus", tags=["set-up"])
    async def get_focus() -> dict[str, Any]:
        """Read the focus meter: mean intensity gradient of the frame or region (eq. 6.1)."""
        return await asyncio.to_thread(controller.focus)

    @app.put("/api/focus", tags=["set-up"], responses={503: _problem("No frame yet.")})
    def set_focus(body: FocusIn) -> dict[str, Any]:
        """Measure the focus on a region [x0, y0, x1, y1] px, or on the whole frame (null)."""
        controller.set_focus_region(body.roi)
        return controller.focus(refresh=True)

    # -- measurement

    @app.get("/api/measurement", tags=["measurement"])
    def get_measurement() -> dict[str, Any]:
        """Get the current or last measurement: state, frames, rate, dropped, lag, folder."""
        return controller.measurement_status()

    @app.post(
        "/api/measurement/start",
        tags=["measurement"],
        status_code=201,
        responses=_CONFLICT | {503: _problem("No frame yet.")},
    )
    async def start() -> dict[str, Any]:
        """START: measure the live frames into a new folder of the project."""
        return await asyncio.to_thread(controller.start_measurement)

    @app.post(
        "/api/measurement/stop",
        tags=["measurement"],
        responses=_CONFLICT
        | {
            200: {"description": "Stopped: its folder is complete (`status` says how it ended)."},
            202: {"description": "Stopped, its folder still being closed (`state` closing)."},
        },
    )
    async def stop() -> JSONResponse:
        """STOP: end the measurement; 200 once its folder is complete, 202 while it closes.

        A measurement stopped at once after START still has its first frame measured.
        """
        status = await asyncio.to_thread(controller.stop_measurement)
        return JSONResponse(status, status_code=200 if status["state"] == "idle" else 202)

    @app.get("/api/measurement/samples", tags=["measurement"])
    def get_samples(
        since: Annotated[int, Query(ge=0, le=2**53)] = 0,
        most: Annotated[int, Query(ge=1, le=limits.HISTORY_VALUES)] = 300,
    ) -> dict[str, Any]:
        """Get the samples after the first `since`, thinned to `most` (the live plots' data).

        Fewer when there are many gauges: at most `HISTORY_VALUES` numbers in all.
        """
        return controller.samples(since, most=most, values=limits.HISTORY_VALUES)

    # -- results

    @app.get("/api/measurements", tags=["results"])
    def list_measurements() -> list[dict[str, Any]]:
        """List the project's measurements, newest first."""
        return controller.measurements()

    @app.get(
        "/api/measurements/{name}/{file}",
        tags=["results"],
        response_model=None,
        responses=_NOT_FOUND
        | {
            200: {
                "content": {
                    "text/csv": {"schema": {"type": "string"}},
                    "application/json": {"schema": {"type": "object"}},
                    "application/toml": {"schema": {"type": "string"}},
                },
                "description": "results.csv, meta.json or config.toml.",
            }
        },
    )
    def measurement_file(name: str, file: str) -> Response:
        """Download results.csv, meta.json or config.toml of a measurement."""
        found = controller.measurement_file(name, file)
        disposition = {"Content-Disposition": f'attachment; filename="{name}_{file}"'}
        if isinstance(found, str):
            return PlainTextResponse(found, media_type="application/toml", headers=disposition)
        media = "text/csv" if file.endswith(".csv") else "application/json"
        return FileResponse(found, media_type=media, headers=disposition)

    # -- the live channel

    clients: set[WebSocket] = set()

    @app.websocket("/ws")
    async def live(websocket: WebSocket) -> None:
        await websocket.accept()
        if len(clients) >= limits.MAX_CLIENTS:
            await websocket.close(
                1013, f"{limits.MAX_CLIENTS} pages are open, the most served: close one"
            )
            return
        clients.add(websocket)
        client: dict[str, Any] = {"view": View(), "frame": None, "fps": PREVIEW_RATE}
        closing: list[tuple[int, str]] = []

        async def send(data: bytes | str) -> None:
            # A page that does not read would hold its messages in memory for ever (and
            # keep the keep-alive ping from being sent): it is dropped.
            sent = (
                websocket.send_bytes(data) if isinstance(data, bytes) else websocket.send_text(data)
            )
            await asyncio.wait_for(sent, limits.SEND_TIMEOUT)

        async def listen() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                try:
                    view = read_message(message)
                except MessageError as error:
                    if error.code is not None:
                        closing.append((error.code, error.detail))
                        return
                    await send(json.dumps({"type": "error", "detail": error.detail}))
                    continue
                client["view"] = View(view.x0, view.y0, view.x1, view.y1, view.width, view.height)
                client["frame"] = None
                # A slower live view leaves a small machine's CPU to the measurement.
                if view.fps is not None:
                    client["fps"] = min(view.fps, PREVIEW_RATE)

        listener = asyncio.create_task(listen())
        number, since = 0, 0
        tick = 0
        try:
            while not listener.done():
                # Each tick costs this process CPU and takes the GIL from the thread
                # that hands the measurement its frames; on a small machine that CPU is
                # the measurement's too (docs/gui.md, Speed): the loop ticks no faster
                # than the page's live view, or the status, needs. Previews go every
                # `frames`th tick, status and samples every `every`th.
                frames = max(1, round(STATUS_RATE / client["fps"]))
                rate = client["fps"] * frames
                every = max(1, round(rate / STATUS_RATE))
                # A strided view runs inline: a thread hop per tick would cost more than
                # it does. The status (the focus reads a frame) and the samples (up to
                # HISTORY_VALUES numbers as JSON) are made in a thread.
                data = None
                # A new view (zoom, pan, resize) is drawn at the next tick.
                if tick % frames == 0 or client["frame"] is None:
                    data = controller.preview(client["view"], since=client["frame"])
                if data is not None:
                    client["frame"] = int.from_bytes(data[4:8], "little")
                    await send(data)
                if tick % every == 0:
                    await send(await asyncio.to_thread(_status_text, controller))
                # Samples are polled at every tick, so the first of a measurement is
                # plotted at once; later ones go in batches at the status rate.
                current, count = controller.progress()
                reset = current != number
                if reset or (count > since and (since == 0 or tick % every == 0)):
                    if reset:
                        number, since = current, 0
                    since, text = await asyncio.to_thread(
                        _samples_text, controller, since, HISTORY if since == 0 else 60, reset
                    )
                    await send(text)
                tick += 1
                await asyncio.sleep(1.0 / rate)
            if closing:
                code, reason = closing[0]
                await asyncio.wait_for(websocket.close(code, _reason(reason)), limits.SEND_TIMEOUT)
        except TimeoutError:
            log.warning("a page that did not read for %g s was dropped", limits.SEND_TIMEOUT)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            clients.discard(websocket)
            listener.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await listener

    # A body over its limit is answered 413 before a route reads it.
    app.add_middleware(BodyLimit)
    if token is not None:
        app.add_middleware(TokenGuard, token=token)
    # Added last, so outermost: a request from another site is refused before the token
    # is looked at, and every answer, a refusal included, carries the security headers.
    app.add_middleware(
        SiteGuard, hosts=allowed_hosts("127.0.0.1") if hosts is None else hosts, any_ip=any_ip
    )
    return app


def _status(controller: Controller) -> dict[str, Any]:
    return {
        "type": "status",
        "version": controller.version,
        "source": controller.source_info(),
        "measurement": controller.measurement_status(),
        "focus": controller.focus(),
    }


def _status_text(controller: Controller) -> str:
    return json.dumps(_status(controller))


def _samples_text(controller: Controller, since: int, most: int, reset: bool) -> tuple[int, str]:
    """Return ``(count, JSON)``: the samples message after the first `since`."""
    batch = controller.samples(since, most=most, values=limits.HISTORY_VALUES)
    batch.update(type="samples", reset=reset)
    return batch["count"], json.dumps(batch)


def _methods(app: FastAPI, path: str) -> list[str]:
    """Return the methods the app's routes take at `path` (HEAD with GET)."""
    methods: set[str] = set()
    for route in app.router.routes:
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(path) and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)


def _reason(text: str) -> str:
    """Return `text` cut to the 123 bytes of UTF-8 a close frame's reason may hold."""
    data = text.encode()
    return text if len(data) <= 123 else data[:120].decode(errors="ignore") + "…"


def _detail(error: Exception, most: int = 1000) -> str:
    """Return an error's message for an answer, cut to `most` characters."""
    text = str(error)
    return text if len(text) <= most else text[: most - 1] + "…"


def _version() -> str:
    from rtcorr._version import __version__

    return __version__


class LiveServer:
    """The app served by uvicorn: in the foreground (`run`) or in a thread (`start`, `stop`).

    Parameters
    ----------
    controller : Controller
        Started by the caller.
    host, port : str, int
        Where to listen; port 0 takes any free port (`url` says which).
    token : str, optional
        Required on every request when given (at least 16 characters). Off the
        loopback one is always required: when none is given, one is made (`token`).
    certfile, keyfile : path, optional
        Serve HTTPS (and WSS) with this certificate chain and private key (PEM); the
        key may be in `certfile`. The token's cookie is then ``Secure``.
    allow_hosts : iterable of str, optional
        More host names to answer to (``Host``), beside the loopback's and, off the
        loopback, the machine's: a reverse proxy's public name, a DNS alias.

    Raises
    ------
    GuiError
        When the address cannot be listened on, the token is too short, or the
        certificate or key is not a readable file.

    Examples
    --------
    >>> import tempfile, httpx
    >>> from rtcorr.app.web.controller import Controller
    >>> with Controller("synthetic:?size=320x240", out=tempfile.mkdtemp()) as controller:
    ...     with LiveServer(controller, port=0) as server:
    ...         httpx.get(server.url + "api/settings").json()["subset"]
    64
    """

    def __init__(
        self,
        controller: Controller,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        token: str | None = None,
        certfile: str | os.PathLike[str] | None = None,
        keyfile: str | os.PathLike[str] | None = None,
        allow_hosts: Iterable[str] = (),
    ) -> None:
        import uvicorn

        if token is not None:
            check_token(token)
        elif not is_loopback(host):
            token = new_token()
        #: The token every request must carry (None: none, on the loopback only).
        self.token = token
        if keyfile is not None and certfile is None:
            raise GuiError("a TLS key (--keyfile) needs its certificate (--certfile)")
        if certfile is not None:
            _check_tls(certfile, keyfile)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._socket = socket.socket(family, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._socket.bind((host, port))
        except OSError as error:
            self._socket.close()
            raise GuiError(
                f"cannot listen on {host}:{port} ({error.strerror}); choose another --port, "
                "or --port 0 for any free one"
            ) from None
        self.port = int(self._socket.getsockname()[1])
        shown = f"[{host}]" if ":" in host else host
        scheme = "https" if certfile is not None else "http"
        #: The server's address, without the token (for scripts: ``Authorization: Bearer``).
        self.base_url = f"{scheme}://{shown}:{self.port}/"
        #: The page's address, with ``?token=`` when there is a token.
        self.url = self.base_url + (f"?token={token}" if token else "")
        app = create_app(
            controller,
            token,
            hosts=allowed_hosts(host, allow_hosts),
            any_ip=not is_loopback(host),
        )
        config = uvicorn.Config(
            app,
            ssl_certfile=None if certfile is None else os.fspath(certfile),
            ssl_keyfile=None if keyfile is None else os.fspath(keyfile),
            log_level="warning",
            lifespan="off",
            ws_ping_interval=limits.PING_INTERVAL,
            ws_ping_timeout=limits.PING_TIMEOUT,
            ws_max_size=limits.MAX_MESSAGE,
            # Deflating every preview (speckle hardly compresses) would cost the server
            # several ms of CPU per frame and the browser as much to inflate it.
            ws_per_message_deflate=False,
        )
        self._server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None

    def run(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Serve until Ctrl-C (or `stop`); `on_ready` is called with `url` once listening."""
        if on_ready is not None:
            original = self._server.startup

            async def startup(sockets: list[socket.socket] | None = None) -> None:
                await original(sockets=sockets)
                on_ready(self.url)

            self._server.startup = startup  # type: ignore[method-assign]
        try:
            self._server.run(sockets=[self._socket])
        finally:
            self._socket.close()

    def start(self, timeout: float = 10.0) -> LiveServer:
        """Serve in a background thread; return once listening."""
        ready = threading.Event()
        self._thread = threading.Thread(
            target=self.run, args=(lambda _: ready.set(),), name="rtcorr-web", daemon=True
        )
        self._thread.start()
        if not ready.wait(timeout):
            raise GuiError(f"the web server did not start within {timeout:g} s")
        return self

    def stop(self) -> None:
        """Stop serving (the open WebSockets are closed) and wait for the thread."""
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _check_tls(certfile: str | os.PathLike[str], keyfile: str | os.PathLike[str] | None) -> None:
    """Raise `GuiError` unless the certificate and key load (as uvicorn will load them)."""
    import ssl

    for what, path in (("certificate", certfile), ("key", keyfile)):
        if path is not None and not Path(path).is_file():
            raise GuiError(f"the TLS {what} {os.fspath(path)!r} is not a file")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(certfile, keyfile)
    except (OSError, ssl.SSLError) as error:
        raise GuiError(
            f"cannot use the TLS certificate {os.fspath(certfile)!r}"
            + ("" if keyfile is None else f" and key {os.fspath(keyfile)!r}")
            + f": {error}"
        ) from None


def serve(
    controller: Controller,
    *,
    host: str = "127.0.0.1",
    port: int = 8765,
    token: str | None = None,
    certfile: str | os.PathLike[str] | None = None,
    keyfile: str | os.PathLike[str] | None = None,
    allow_hosts: Iterable[str] = (),
    on_ready: Callable[[str], None] | None = None,
) -> None:
    """Serve the app with uvicorn in the foreground until Ctrl-C; `port` 0 takes any free port.

    Parameters
    ----------
    controller : Controller
        Started by the caller.
    host, port : str, int
        Where to listen.
    token : str, optional
        Required on every request when given; off the loopback one is made when none is.
    certfile, keyfile, allow_hosts
        As `LiveServer`'s: HTTPS, and more host names to answer to.
    on_ready : callable, optional
        Called with the page's URL (with ``?token=`` when there is one) once listening.
    """
    LiveServer(
        controller,
        host=host,
        port=port,
        token=token,
        certfile=certfile,
        keyfile=keyfile,
        allow_hosts=allow_hosts,
    ).run(on_ready)
