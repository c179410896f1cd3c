"""Who may do what: a station writes to its own site, a viewer reads, nobody else anything.

Both carry ``Authorization: Bearer TOKEN``; the dashboard page keeps the viewer's token
in the browser's session storage and sends it the same way (no cookie: another site's
page can make the browser send a cookie, never a header). Tokens are compared by their
SHA-256 in one indexed lookup, so the time taken says nothing of how much of a token was
right.
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import HTTPException, Request
from sqlalchemy import select

from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.schema import sites, stations, viewers
from rtcorr.app.monitor.server.tokens import hash_token

__all__ = ["Station", "Viewer", "bearer", "station_of", "viewer_of"]


@dataclass(frozen=True)
class Station:
    """An authenticated station and the site it writes to."""

    id: int
    name: str
    site_id: int
    site: str


@dataclass(frozen=True)
class Viewer:
    """An authenticated reader."""

    id: int
    name: str


def _unauthorised(why: str) -> HTTPException:
    return HTTPException(status_code=401, detail=why, headers={"WWW-Authenticate": "Bearer"})


def bearer(request: Request) -> str:
    """Return the request's bearer token.

    Raises
    ------
    HTTPException
        401 when there is none.
    """
    given = request.headers.get("authorization", "")
    scheme, _, token = given.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise _unauthorised("a token is required: send 'Authorization: Bearer TOKEN'")
    if len(token) > 512:
        raise _unauthorised("the token is wrong")
    return token


def station_of(context: ServerContext, request: Request) -> Station:
    """Return the station whose token the request carries.

    Raises
    ------
    HTTPException
        401 without a token or with one that is no station's.
    """
    digest = hash_token(bearer(request))
    with context.db.read() as connection:
        row = connection.execute(
            select(stations.c.id, stations.c.name, stations.c.site_id, sites.c.name.label("site"))
            .join(sites, sites.c.id == stations.c.site_id)
            .where(stations.c.token_hash == digest)
        ).first()
    if row is None:
        raise _unauthorised("the token is wrong: it is no station's")
    return Station(row.id, row.name, row.site_id, row.site)


def viewer_of(context: ServerContext, request: Request) -> Viewer:
    """Return the viewer whose token the request carries.

    Raises
    ------
    HTTPException
        401 without a token or with one that is no viewer's (a station's token reads
        nothing).
    """
    digest = hash_token(bearer(request))
    with context.db.read() as connection:
        row = connection.execute(
            select(viewers.c.id, viewers.c.name).where(viewers.c.token_hash == digest)
        ).first()
    if row is None:
        raise _unauthorised("the token is wrong: it is no viewer's (rtcorr server add-viewer)")
    return Viewer(row.id, row.name)
