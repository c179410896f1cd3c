"""What ``rtcorr server add-site|add-station|add-viewer`` do, callable from Python."""

from __future__ import annotations

import datetime
import shutil
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import insert, select, update

from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.queue import enqueue_site
from rtcorr.app.monitor.server.schema import images, naive_utc, now, sites, stations, viewers
from rtcorr.app.monitor.server.sites import SiteConfig
from rtcorr.app.monitor.server.tokens import hash_token, new_token
from rtcorr.core.errors import InvalidInputError

__all__ = [
    "AdminError",
    "SiteChange",
    "add_station",
    "add_viewer",
    "check_name",
    "put_site",
    "store_reference",
]

_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


class AdminError(InvalidInputError):
    """A name taken or unknown, or a name with characters a URL or a file cannot hold."""


def check_name(name: str, what: str) -> str:
    """Return `name` if it may name a site, station or viewer: 1-64 of ``[A-Za-z0-9_.-]``."""
    if not 1 <= len(name) <= 64 or not set(name) <= _NAME_CHARS:
        raise AdminError(f"{what} name {name[:80]!r}: 1 to 64 letters, digits, '_', '-' or '.'")
    return name


@dataclass(frozen=True)
class SiteChange:
    """What `put_site` did: created the site, or changed its config and queued re-analysis."""

    site_id: int
    version: int
    created: bool
    queued: int


def put_site(
    context: ServerContext, name: str, config: SiteConfig, reference_image_id: int | None = None
) -> SiteChange:
    """Create a site, or change its config: every image is then analysed again.

    Parameters
    ----------
    reference_image_id : int, optional
        The image the site's images are measured against (``--reference``); by default
        the first image received.
    """
    check_name(name, "site")
    with context.db.begin() as connection:
        row = connection.execute(
            select(sites.c.id, sites.c.version, sites.c.config, sites.c.reference_image_id).where(
                sites.c.name == name
            )
        ).first()
        if row is None:
            site_id = connection.execute(
                insert(sites).values(
                    name=name,
                    config=config.text,
                    version=1,
                    reference_image_id=reference_image_id,
                    created_at=now(),
                )
            ).inserted_primary_key[0]
            return SiteChange(site_id, 1, True, 0)
        reference = row.reference_image_id if reference_image_id is None else reference_image_id
        if row.config == config.text and reference == row.reference_image_id:
            return SiteChange(row.id, row.version, False, 0)
        version = row.version + 1
        connection.execute(
            update(sites)
            .where(sites.c.id == row.id)
            .values(config=config.text, version=version, reference_image_id=reference)
        )
        queued = enqueue_site(connection, row.id, version)
    return SiteChange(row.id, version, False, queued)


def _site_id(context: ServerContext, site: str) -> int:
    with context.db.begin() as connection:
        site_id = connection.execute(select(sites.c.id).where(sites.c.name == site)).scalar()
    if site_id is None:
        raise AdminError(f"no site is called {site!r}: add it first (rtcorr server add-site)")
    return int(site_id)


def add_station(context: ServerContext, name: str, site: str) -> str:
    """Add a station writing to `site`; return its token (only its hash is kept).

    Raises
    ------
    AdminError
        For an unknown site or a station name already taken.
    """
    check_name(name, "station")
    site_id = _site_id(context, site)
    token = new_token()
    with context.db.begin() as connection:
        if connection.execute(select(stations.c.id).where(stations.c.name == name)).first():
            raise AdminError(f"a station is already called {name!r}")
        connection.execute(
            insert(stations).values(
                name=name, site_id=site_id, token_hash=hash_token(token), created_at=now()
            )
        )
    return token


def add_viewer(context: ServerContext, name: str) -> str:
    """Add a reader of the dashboard and the API; return its token (only its hash is kept)."""
    check_name(name, "viewer")
    token = new_token()
    with context.db.begin() as connection:
        if connection.execute(select(viewers.c.id).where(viewers.c.name == name)).first():
            raise AdminError(f"a viewer is already called {name!r}")
        connection.execute(
            insert(viewers).values(name=name, token_hash=hash_token(token), created_at=now())
        )
    return token


def store_reference(
    context: ServerContext, site: str, path: Path, captured_at: datetime.datetime
) -> int:
    """Store an image file as one of a site's images, uploaded by no station; return its id.

    The file is checked as an upload is (`~rtcorr.app.monitor.server.ingest.check_image`);
    an image the site holds already (the same bytes) is that image.
    """
    from rtcorr.app.monitor.server.ingest import check_image
    from rtcorr.app.monitor.server.store import sha256_of

    site_id = _site_id(context, site)
    path = Path(path)
    sha256 = sha256_of(path)
    with context.db.begin() as connection:
        known = connection.execute(
            select(images.c.id).where(images.c.site_id == site_id, images.c.sha256 == sha256)
        ).scalar()
    if known is not None:
        return int(known)
    width, height, suffix = check_image(path, context.limits)
    copy = context.uploads_dir / f"reference-{sha256}"
    shutil.copyfile(path, copy)
    context.store.put(copy, sha256, suffix)
    with context.db.begin() as connection:
        image_id = connection.execute(
            insert(images).values(
                site_id=site_id,
                station_id=None,
                sha256=sha256,
                captured_at=naive_utc(captured_at),
                received_at=now(),
                filename=path.name[:255],
                width=width,
                height=height,
                flag=None,
            )
        ).inserted_primary_key[0]
    return int(image_id)
