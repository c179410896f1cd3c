"""The read API (``/api/v1``): sites and their state, series, images, logs, alerts.

Every route needs a viewer's token (``rtcorr server add-viewer``) as
``Authorization: Bearer TOKEN``; a station's token reads nothing. The OpenAPI schema
itself is one of these routes (``GET /api/v1/openapi.json``): the app has no public
schema or docs page, so nothing at all is readable without a token.

=======================================  ================================================
route                                    answer
=======================================  ================================================
``/sites``                               every site with its state (`SiteState`)
``/sites/{site}``                        one site's state, points, extensometers, config
``/sites/{site}/series``                 the series as JSON: columns and rows, NaN as null
``/sites/{site}/series.csv``             the same as a CSV download
``/sites/{site}/series.h5``              the same as an HDF5 download
``/sites/{site}/images/latest``          the last image captured (its bytes)
``/sites/{site}/images/{sha256}``        one image of the site (its bytes)
``/sites/{site}/logs``                   the station logs, newest first
``/sites/{site}/alerts``                 the active alerts and the alert history
``/deliveries``                          alert messages to webhooks: failed and pending first
``/openapi.json``                        this API's OpenAPI schema
=======================================  ================================================

A site's availability is the images received over the images expected: one every
``[monitoring] every_hours`` over the span from its first image's capture to now (the
first one included), at most 1.
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import json
import math
import tempfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Security
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import Connection, func, select

from rtcorr.app.monitor.server import alerts as alert_store
from rtcorr.app.monitor.server import queue
from rtcorr.app.monitor.server.auth import Viewer, viewer_of
from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.schema import (
    images,
    jobs,
    logs,
    naive_utc,
    now,
    results,
    sites,
    stations,
    utc,
)
from rtcorr.app.monitor.server.series import Series, site_series, write_csv, write_hdf5
from rtcorr.app.monitor.server.sites import SiteConfig, parse_site_config
from rtcorr.io.config import ConfigError

__all__ = [
    "MAX_LIMIT",
    "ActiveAlert",
    "AlertEvent",
    "Availability",
    "Delivery",
    "ImageCounts",
    "ImageInfo",
    "LogEntry",
    "LogInfo",
    "SeriesOut",
    "SiteAlerts",
    "SiteDetail",
    "SiteState",
    "router",
]

#: Most items of any list the API answers with.
MAX_LIMIT = 1000
_SHA256 = r"^[0-9a-f]{64}$"
#: Media types of the stored images by suffix.
_MEDIA = {
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".png": "image/png",
    ".webp": "image/webp",
    ".gif": "image/gif",
    ".bmp": "image/bmp",
    ".tif": "image/tiff",
    ".tiff": "image/tiff",
}
#: What every browser shows as it is; the others are previewed as PNG (``?preview=true``).
_SHOWN = frozenset({".jpg", ".jpeg", ".png", ".webp", ".gif"})

_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="viewer",
    description="A viewer's token: rtcorr server add-viewer NAME",
)


# Parameters shared by several routes (at module level: annotations are resolved here).
_SiteName = Annotated[str, PathParam(description="The site's name", max_length=64)]
_Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="Most items answered")]
_Since = Annotated[
    datetime.datetime | None,
    Query(description="Rows captured at or after this instant (ISO 8601; naive: UTC)"),
]
_Until = Annotated[
    datetime.datetime | None,
    Query(description="Rows captured at or before this instant (ISO 8601; naive: UTC)"),
]
_Preview = Annotated[
    bool,
    Query(description="An image a browser shows: a TIFF or 16-bit image as an 8-bit PNG"),
]
_Sha256 = Annotated[str, PathParam(pattern=_SHA256, description="64 lower-case hex digits")]

# -- Response models ------------------------------------------------------------------


class ImageInfo(BaseModel):
    """An image received from a station."""

    sha256: str = Field(description="SHA-256 of the file: its name in /images/{sha256}")
    station: str
    captured_at: datetime.datetime = Field(description="When the station took it (UTC)")
    received_at: datetime.datetime = Field(description="When the upload completed (UTC)")
    width: int
    height: int
    flag: str | None = Field(None, description="Why the image is doubtful though kept")


class LogInfo(BaseModel):
    """A station's log: its scalar values (health) and when it was written."""

    sha256: str
    station: str
    captured_at: datetime.datetime
    received_at: datetime.datetime
    values: dict[str, float | bool | None] = Field(
        description="The log's numbers and flags: battery_v, cpu_temperature_c, ..."
    )
    flag: str | None = None


class LogEntry(LogInfo):
    """A station's log with its whole document."""

    document: dict[str, Any]


class Availability(BaseModel):
    """Images received over the images expected since the site's first image."""

    every_hours: float | None = Field(description="[monitoring] every_hours; None: not said")
    since: datetime.datetime | None = Field(description="Capture of the site's first image")
    received: int
    expected: int | None = Field(description="None without every_hours or images")
    ratio: float | None = Field(description="received / expected, at most 1")


class ImageCounts(BaseModel):
    """How many images a site has and where their analysis stands (current config)."""

    received: int
    analysed: int = Field(description="With a result under the site's current config")
    pending: int = Field(description="Still to analyse (or being analysed)")
    failed: int = Field(description="Whose analysis failed for good")


class ActiveAlert(BaseModel):
    """An alert raised now."""

    model_config = ConfigDict(extra="allow")

    alert: str = Field(description="The rule's name")
    state: str = Field(description="raised")
    value: float | None = Field(description="The latest value judged; null when lost")
    captured_at: datetime.datetime | None = Field(description="Of the latest data judged")
    since: datetime.datetime | None = Field(description="When it was raised")
    note: str | None = Field(None, description="Why the value is unknown")


class AlertEvent(BaseModel):
    """A change of an alert's state."""

    model_config = ConfigDict(extra="allow")

    id: int
    alert: str
    state: str = Field(description="raised or cleared")
    value: float | None
    captured_at: datetime.datetime | None
    created_at: datetime.datetime
    message: str
    deliveries: dict[str, int] = Field(description="Its messages: pending, delivered, failed")


class Delivery(BaseModel):
    """A message of an alert event to a target (a webhook, an Apprise URL)."""

    model_config = ConfigDict(extra="allow")

    id: int
    event_id: int
    site: str
    alert: str
    event_state: str
    target: str = Field(description="Where, without its secrets (path, query, password)")
    state: str = Field(description="pending, delivered or failed")
    attempts: int
    next_try_at: datetime.datetime | None
    delivered_at: datetime.datetime | None
    last_error: str | None
    created_at: datetime.datetime | None


class SiteState(BaseModel):
    """A site and its state, as the dashboard's table shows it."""

    model_config = ConfigDict(extra="forbid")

    name: str
    version: int = Field(description="Raised by each change of the site's config")
    stations: list[str]
    last_image: ImageInfo | None
    last_log: LogInfo | None
    battery_v: float | None = Field(description="From the last log")
    cpu_temperature_c: float | None = Field(description="From the last log")
    active_alerts: list[ActiveAlert]
    availability: Availability
    images: ImageCounts
    reanalysing: bool = Field(description="Images are waiting for analysis (images.pending)")


class PointOut(BaseModel):
    """A tracked point, in reference-image pixels."""

    name: str
    x: float
    y: float


class ExtensometerOut(BaseModel):
    """An extensometer between two named points."""

    name: str
    a: str
    b: str


class SiteDetail(SiteState):
    """A site's state with what it measures and its SITE.toml."""

    points: list[PointOut]
    extensometers: list[ExtensometerOut]
    reference_point: str | None
    subset: int | None = Field(description="Subset side, px")
    px_per_mm: float | None
    unit: str = Field(description="Of displacements and extensions: mm or px")
    config: str = Field(description="The SITE.toml's text")
    config_error: str | None = Field(None, description="Why the config cannot be read")


class SeriesOut(BaseModel):
    """A site's series: one row per image in capture order (see rtcorr's series.py)."""

    site: str
    columns: list[str]
    measured: list[str] = Field(description="The columns of results.csv among `columns`")
    health: list[str] = Field(description="The health columns (station logs) among `columns`")
    rows: list[list[str | float | None]] = Field(
        description="captured_at as ISO 8601 (UTC), NaN as null"
    )


class SiteAlerts(BaseModel):
    """A site's alerts now and their history, newest first."""

    active: list[ActiveAlert]
    history: list[AlertEvent] = Field(description="Newest first")


# -- Queries --------------------------------------------------------------------------


def _site_row(connection: Connection, name: str) -> Any:
    row = connection.execute(
        select(sites.c.id, sites.c.name, sites.c.config, sites.c.version).where(
            sites.c.name == name
        )
    ).first()
    if row is None:
        raise HTTPException(404, detail=f"no site is called {name[:80]!r}")
    return row


def _config(text: str) -> tuple[SiteConfig | None, str | None]:
    try:
        return parse_site_config(text), None
    except ConfigError as error:
        # A config stored by an older version may be refused by this one: shown, not fatal.
        return None, str(error)


def _log_values(document: Any) -> dict[str, float | bool | None]:
    """Return the log's top-level numbers and flags (as the series reads them), NaN as None."""
    if not isinstance(document, dict):
        return {}
    values: dict[str, float | bool | None] = {}
    for key, value in document.items():
        if not isinstance(key, str) or len(key) > 64:
            continue
        if isinstance(value, bool):
            values[key] = value
        elif isinstance(value, int | float):
            values[key] = float(value) if math.isfinite(value) else None
    return values


def _number(values: dict[str, float | bool | None], name: str) -> float | None:
    value = values.get(name)
    return None if value is None or isinstance(value, bool) else float(value)


def _availability(
    every_hours: float | None, first: datetime.datetime | None, received: int
) -> Availability:
    since = None if first is None else utc(first)
    if every_hours is None or first is None:
        return Availability(
            every_hours=every_hours, since=since, received=received, expected=None, ratio=None
        )
    span_h = max(0.0, (now() - first).total_seconds() / 3600.0)
    # The first image counts: one image sent an instant ago is all that was expected.
    expected = math.floor(span_h / every_hours + 1e-9) + 1
    return Availability(
        every_hours=every_hours,
        since=since,
        received=received,
        expected=expected,
        ratio=min(1.0, received / expected),
    )


def _state(connection: Connection, site: Any, config: SiteConfig | None) -> dict[str, Any]:
    """Return the fields of `SiteState` for one site."""
    names = list(
        connection.execute(
            select(stations.c.name).where(stations.c.site_id == site.id).order_by(stations.c.name)
        ).scalars()
    )
    last = connection.execute(
        select(
            images.c.sha256,
            images.c.captured_at,
            images.c.received_at,
            images.c.width,
            images.c.height,
            images.c.flag,
            stations.c.name.label("station"),
        )
        .select_from(images.outerjoin(stations, stations.c.id == images.c.station_id))
        .where(images.c.site_id == site.id)
        .order_by(images.c.captured_at.desc(), images.c.id.desc())
        .limit(1)
    ).first()
    log = connection.execute(
        select(
            logs.c.sha256,
            logs.c.captured_at,
            logs.c.received_at,
            logs.c.document,
            logs.c.flag,
            stations.c.name.label("station"),
        )
        .select_from(logs.outerjoin(stations, stations.c.id == logs.c.station_id))
        .where(logs.c.site_id == site.id)
        .order_by(logs.c.captured_at.desc(), logs.c.id.desc())
        .limit(1)
    ).first()
    received, first = connection.execute(
        select(func.count(), func.min(images.c.captured_at)).where(images.c.site_id == site.id)
    ).one()
    analysed = connection.execute(
        select(func.count())
        .select_from(results.join(images, images.c.id == results.c.image_id))
        .where(images.c.site_id == site.id, results.c.version == site.version)
    ).scalar_one()
    failed = connection.execute(
        select(func.count())
        .select_from(jobs.join(images, images.c.id == jobs.c.image_id))
        .where(
            images.c.site_id == site.id,
            jobs.c.version == site.version,
            jobs.c.state == "failed",
        )
    ).scalar_one()
    waiting = queue.pending(connection, site.id)
    values = _log_values(log.document) if log is not None else {}
    return {
        "name": site.name,
        "version": site.version,
        "stations": names,
        "last_image": None
        if last is None
        else ImageInfo(
            sha256=last.sha256,
            station=last.station or "",
            captured_at=utc(last.captured_at),
            received_at=utc(last.received_at),
            width=last.width,
            height=last.height,
            flag=last.flag,
        ),
        "last_log": None
        if log is None
        else LogInfo(
            sha256=log.sha256,
            station=log.station or "",
            captured_at=utc(log.captured_at),
            received_at=utc(log.received_at),
            values=values,
            flag=log.flag,
        ),
        "battery_v": _number(values, "battery_v"),
        "cpu_temperature_c": _number(values, "cpu_temperature_c"),
        "active_alerts": alert_store.active_alerts(connection, site.id),
        "availability": _availability(
            None if config is None else config.every_hours, first, int(received)
        ),
        "images": ImageCounts(
            received=int(received), analysed=int(analysed), pending=waiting, failed=int(failed)
        ),
        "reanalysing": waiting > 0,
    }


def _json_value(value: Any) -> str | float | None:
    if isinstance(value, datetime.datetime):
        return value.astimezone(datetime.UTC).isoformat().replace("+00:00", "Z")
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bool | int):
        return float(value)
    return None if value is None else str(value)


def _between(
    series: Series, since: datetime.datetime | None, until: datetime.datetime | None
) -> Series:
    """Return the rows captured in [since, until] (a naive instant is taken as UTC)."""
    if since is None and until is None:
        return series
    low = None if since is None else utc(naive_utc(since))
    high = None if until is None else utc(naive_utc(until))
    k = series.columns.index("captured_at")
    rows = [
        row
        for row in series.rows
        if (low is None or row[k] >= low) and (high is None or row[k] <= high)
    ]
    return dataclasses.replace(series, rows=rows)


def _media_type(path: Path) -> str:
    return _MEDIA.get(path.suffix.lower(), "application/octet-stream")


def _preview(path: Path) -> bytes:
    """Return an image a browser shows (8-bit PNG): a TIFF or 16-bit image, stretched."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as image:
        if image.mode in ("I", "F") or image.mode.startswith("I;16"):
            # 16-bit or float: stretched to 8 bits over its own range (dark scenes stay visible).
            data = np.asarray(image, dtype=np.float64)
            low, high = np.nanmin(data), np.nanmax(data)
            scaled = (data - low) * (255.0 / (high - low)) if high > low else np.zeros_like(data)
            shown = Image.fromarray(np.nan_to_num(scaled).astype(np.uint8))
        elif image.mode in ("L", "RGB", "RGBA", "LA"):
            shown = image.copy()
        else:
            shown = image.convert("RGBA" if "A" in image.mode else "RGB")
    out = io.BytesIO()
    shown.save(out, format="PNG")
    return out.getvalue()


def _download(site: str, suffix: str) -> dict[str, str]:
    # Site names are [A-Za-z0-9_.-] (admin.check_name): safe in a quoted file name.
    return {
        "Content-Disposition": f'attachment; filename="{site}-series.{suffix}"',
        "Cache-Control": "no-store",
    }


# -- The router -------------------------------------------------------------------------


def router(context: ServerContext) -> APIRouter:
    """Return the read API's routes, every one behind a viewer's token.

    Parameters
    ----------
    context : ServerContext
        The server's database and image store.
    """

    def viewer(
        request: Request,
        _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
    ) -> Viewer:
        # The bearer scheme above only documents the header; viewer_of checks it (401).
        return viewer_of(context, request)

    api = APIRouter(prefix="/api/v1", tags=["read"], dependencies=[Depends(viewer)])
    responses: dict[int | str, dict[str, Any]] = {
        401: {"description": "No viewer's token"},
        404: {"description": "No such site"},
    }

    @api.get("/sites", response_model=list[SiteState], summary="Every site and its state")
    def list_sites() -> list[SiteState]:
        with context.db.read() as connection:
            rows = connection.execute(
                select(sites.c.id, sites.c.name, sites.c.config, sites.c.version).order_by(
                    sites.c.name
                )
            ).all()
            return [SiteState(**_state(connection, row, _config(row.config)[0])) for row in rows]

    @api.get(
        "/sites/{site}",
        response_model=SiteDetail,
        responses=responses,
        summary="A site's state, points, extensometers and config",
    )
    def get_site(site: _SiteName) -> SiteDetail:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            config, error = _config(row.config)
            state = _state(connection, row, config)
        measurement = None if config is None else config.measurement
        return SiteDetail(
            **state,
            points=[]
            if measurement is None
            else [PointOut(name=p.name, x=p.x, y=p.y) for p in measurement.points],
            extensometers=[]
            if measurement is None
            else [ExtensometerOut(name=e.name, a=e.a, b=e.b) for e in measurement.extensometers],
            reference_point=None if measurement is None else measurement.reference_point,
            subset=None if measurement is None else measurement.subset,
            px_per_mm=None if measurement is None else measurement.px_per_mm,
            unit="mm" if measurement is not None and measurement.px_per_mm else "px",
            config=row.config,
            config_error=error,
        )

    def series_of(
        site: str, since: datetime.datetime | None, until: datetime.datetime | None
    ) -> Series:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            try:
                series = site_series(connection, row.id)
            except ConfigError as error:
                raise HTTPException(
                    409, detail=f"the site's config cannot be read: {error}"
                ) from None
        return _between(series, since, until)

    @api.get(
        "/sites/{site}/series",
        response_model=SeriesOut,
        responses=responses,
        summary="A site's series as JSON",
    )
    def get_series(site: _SiteName, since: _Since = None, until: _Until = None) -> Response:
        series = series_of(site, since, until)
        body = {
            "site": series.site,
            "columns": list(series.columns),
            "measured": list(series.measured),
            "health": list(series.health),
            "rows": [[_json_value(value) for value in row] for row in series.rows],
        }
        # Encoded here, not through the model: a year of hourly rows is validated for nothing.
        return Response(
            json.dumps(body, allow_nan=False, separators=(",", ":")),
            media_type="application/json",
            headers={"Cache-Control": "no-store"},
        )

    @api.get(
        "/sites/{site}/series.csv",
        responses={**responses, 200: {"content": {"text/csv": {}}, "description": "CSV"}},
        response_class=Response,
        summary="A site's series as CSV (download)",
    )
    def get_series_csv(site: _SiteName, since: _Since = None, until: _Until = None) -> Response:
        series = series_of(site, since, until)
        text = io.StringIO()
        write_csv(series, text)
        return Response(
            text.getvalue(), media_type="text/csv; charset=utf-8", headers=_download(site, "csv")
        )

    @api.get(
        "/sites/{site}/series.h5",
        responses={
            **responses,
            200: {"content": {"application/x-hdf5": {}}, "description": "HDF5"},
        },
        response_class=Response,
        summary="A site's series as HDF5 (download)",
    )
    def get_series_h5(site: _SiteName, since: _Since = None, until: _Until = None) -> Response:
        series = series_of(site, since, until)
        with tempfile.TemporaryDirectory(prefix="rtcorr-export-") as folder:
            path = Path(folder) / "series.h5"
            write_hdf5(series, path)
            data = path.read_bytes()
        return Response(data, media_type="application/x-hdf5", headers=_download(site, "h5"))

    def image_response(path: Path | None, sha256: str, preview: bool, cache: str) -> Response:
        if path is None:
            raise HTTPException(404, detail=f"the file of image {sha256} is not in the store")
        headers = {"Cache-Control": cache, "X-Image-SHA256": sha256}
        if preview and path.suffix.lower() not in _SHOWN:
            return Response(_preview(path), media_type="image/png", headers=headers)
        return FileResponse(path, media_type=_media_type(path), headers=headers)

    image_responses: dict[int | str, dict[str, Any]] = {
        **responses,
        200: {"content": {"image/*": {}}, "description": "The image's bytes"},
    }

    @api.get(
        "/sites/{site}/images/latest",
        responses=image_responses,
        response_class=Response,
        summary="The site's last image captured",
    )
    def latest_image(site: _SiteName, preview: _Preview = False) -> Response:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            sha256 = connection.execute(
                select(images.c.sha256)
                .where(images.c.site_id == row.id)
                .order_by(images.c.captured_at.desc(), images.c.id.desc())
                .limit(1)
            ).scalar()
        if sha256 is None:
            raise HTTPException(404, detail=f"site {site!r} has no image yet")
        return image_response(context.store.find(sha256), sha256, preview, "no-cache")

    @api.get(
        "/sites/{site}/images/{sha256}",
        responses=image_responses,
        response_class=Response,
        summary="One image of the site, by its SHA-256",
    )
    def get_image(
        site: _SiteName,
        sha256: _Sha256,
        preview: _Preview = False,
    ) -> Response:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            known = connection.execute(
                select(images.c.id).where(images.c.site_id == row.id, images.c.sha256 == sha256)
            ).first()
        if known is None:
            # Another site's image is not this site's: the same answer as no image at all.
            raise HTTPException(404, detail=f"site {site!r} has no image {sha256}")
        # Content-addressed: the bytes under a SHA-256 never change.
        return image_response(
            context.store.find(sha256), sha256, preview, "private, max-age=31536000, immutable"
        )

    @api.get(
        "/sites/{site}/logs",
        response_model=list[LogEntry],
        responses=responses,
        summary="The site's station logs, newest first",
    )
    def get_logs(site: _SiteName, limit: _Limit = 100) -> list[LogEntry]:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            found = connection.execute(
                select(
                    logs.c.sha256,
                    logs.c.captured_at,
                    logs.c.received_at,
                    logs.c.document,
                    logs.c.flag,
                    stations.c.name.label("station"),
                )
                .select_from(logs.outerjoin(stations, stations.c.id == logs.c.station_id))
                .where(logs.c.site_id == row.id)
                .order_by(logs.c.captured_at.desc(), logs.c.id.desc())
                .limit(limit)
            ).all()
        return [
            LogEntry(
                sha256=log.sha256,
                station=log.station or "",
                captured_at=utc(log.captured_at),
                received_at=utc(log.received_at),
                values=_log_values(log.document),
                flag=log.flag,
                document=log.document if isinstance(log.document, dict) else {},
            )
            for log in found
        ]

    @api.get(
        "/sites/{site}/alerts",
        response_model=SiteAlerts,
        responses=responses,
        summary="The site's active alerts and alert history",
    )
    def get_alerts(site: _SiteName, limit: _Limit = 200) -> SiteAlerts:
        with context.db.read() as connection:
            row = _site_row(connection, site)
            active = alert_store.active_alerts(connection, row.id)
            history = alert_store.alert_history(connection, row.id, limit=limit)
        return SiteAlerts(active=active, history=history)

    @api.get(
        "/deliveries",
        response_model=list[Delivery],
        responses=responses,
        summary="Alert messages to webhooks and services: failed first, then pending",
    )
    def get_deliveries(
        limit: _Limit = 100,
        site: Annotated[str | None, Query(description="Only this site's", max_length=64)] = None,
    ) -> list[dict[str, Any]]:
        with context.db.read() as connection:
            site_id = None if site is None else _site_row(connection, site).id
            # Each state asked for apart: an old failure must not fall past the limit
            # behind newer messages delivered.
            found = [
                *alert_store.delivery_list(connection, site_id, limit, state="failed"),
                *alert_store.delivery_list(connection, site_id, limit, state="pending"),
                *(
                    d
                    for d in alert_store.delivery_list(connection, site_id, limit)
                    if d["state"] not in ("failed", "pending")
                ),
            ]
        return found[:limit]

    @api.get("/openapi.json", summary="This API's OpenAPI schema")
    def openapi(request: Request) -> JSONResponse:
        return JSONResponse(request.app.openapi())

    return api
