"""The persistent job queue: images to analyse, in the database, surviving ``kill -9``.

A job is an (image, site version) pair, unique: enqueuing it twice is one job. A worker
claims the oldest pending job (`claim`): on PostgreSQL with ``SELECT … FOR UPDATE SKIP
LOCKED``, so several processes take distinct jobs without waiting on one another; on
SQLite the claim is one ``UPDATE … WHERE state = 'pending'`` in a write transaction, which
SQLite serialises. The result is written and the job marked done in one transaction
(`finish`), and results are unique per (image, version): an analysis cut short is done
again, never twice. A job left ``running`` by a dead worker is pending again after its
lease (`recover`; at start, every job of the workers of this process's past lives).
"""

from __future__ import annotations

import datetime
import os
import socket
import uuid
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, and_, func, insert, select, update
from sqlalchemy.exc import IntegrityError

from rtcorr.app.monitor.server.database import Database
from rtcorr.app.monitor.server.schema import images, jobs, now, results, sites

__all__ = [
    "LEASE_S",
    "MAX_ATTEMPTS",
    "Job",
    "claim",
    "claim_many",
    "enqueue",
    "enqueue_site",
    "fail",
    "finish",
    "pending",
    "recover",
    "worker_name",
]

#: Seconds after which a running job whose worker said nothing is taken to be abandoned.
LEASE_S = 600.0
#: Analyses of a job that raised before it is failed for good (its error kept).
MAX_ATTEMPTS = 3


@dataclass(frozen=True)
class Job:
    """A claimed job: the image to analyse under a site version."""

    id: int
    image_id: int
    version: int
    site_id: int
    attempts: int


def worker_name() -> str:
    """Return a name unique to this worker: host, process, and a random part."""
    return f"{socket.gethostname()[:60]}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def enqueue(connection: Connection, image_id: int, version: int) -> bool:
    """Queue an image for analysis under a version; False when it is queued already."""
    try:
        with connection.begin_nested():
            connection.execute(
                insert(jobs).values(image_id=image_id, version=version, state="pending", attempts=0)
            )
    except IntegrityError:
        return False
    return True


def enqueue_site(connection: Connection, site_id: int, version: int) -> int:
    """Queue every image of a site under a (new) version; return how many were queued."""
    queued = 0
    for (image_id,) in connection.execute(
        select(images.c.id).where(images.c.site_id == site_id).order_by(images.c.id)
    ):
        queued += enqueue(connection, image_id, version)
    return queued


def claim(db: Database, worker: str) -> Job | None:
    """Take the oldest pending job of a site's current version; None when there is none.

    Jobs of a version that is no longer its site's (the config changed again) are left
    pending and never claimed: their results would be read by no one.
    """
    taken = claim_many(db, worker, 1)
    return taken[0] if taken else None


def claim_many(db: Database, worker: str, most: int) -> list[Job]:
    """Take up to `most` of the oldest pending jobs at once (`claim`), in one transaction.

    A worker that takes a few at a time spends one write transaction on them instead of
    one each; those it has not finished when it dies are taken back like any other.
    """
    current = and_(
        jobs.c.state == "pending",
        images.c.id == jobs.c.image_id,
        sites.c.id == images.c.site_id,
        sites.c.version == jobs.c.version,
    )
    candidates = (
        select(jobs.c.id, jobs.c.image_id, jobs.c.version, images.c.site_id, jobs.c.attempts)
        .select_from(jobs.join(images, images.c.id == jobs.c.image_id).join(sites))
        .where(current)
        .order_by(jobs.c.id)
        .limit(most)
    )
    if db.is_postgresql:
        candidates = candidates.with_for_update(skip_locked=True, of=jobs)
    with db.begin() as connection:
        rows = {row.id: row for row in connection.execute(candidates)}
        if not rows:
            return []
        taken = connection.execute(
            update(jobs)
            .where(jobs.c.id.in_(rows), jobs.c.state == "pending")
            .values(state="running", worker=worker, claimed_at=now(), attempts=jobs.c.attempts + 1)
            .returning(jobs.c.id)
        ).scalars()
        ids = sorted(taken)
    return [
        Job(job, rows[job].image_id, rows[job].version, rows[job].site_id, rows[job].attempts + 1)
        for job in ids
    ]


def finish(db: Database, job: Job, row: dict[str, Any]) -> bool:
    """Store a job's result and mark it done, in one transaction.

    Returns False, storing nothing, when the job is no longer this worker's to finish
    (recovered after its lease and done by another); the result of an (image, version)
    is stored once whatever happens.
    """
    with db.begin() as connection:
        done = connection.execute(
            update(jobs)
            .where(jobs.c.id == job.id, jobs.c.state == "running")
            .values(state="done", error=None)
        )
        if done.rowcount != 1:
            return False
        connection.execute(
            insert(results).values(
                image_id=job.image_id, version=job.version, row=row, analysed_at=now()
            )
        )
    return True


def fail(db: Database, job: Job, error: str) -> None:
    """Record a job's error: pending again below `MAX_ATTEMPTS` analyses, else failed."""
    state = "failed" if job.attempts >= MAX_ATTEMPTS else "pending"
    with db.begin() as connection:
        connection.execute(
            update(jobs)
            .where(jobs.c.id == job.id, jobs.c.state == "running")
            .values(state=state, error=error[:2000], worker=None)
        )


def recover(db: Database, lease_s: float = LEASE_S, *, all_running: bool = False) -> int:
    """Put back the jobs of dead workers; return how many.

    Parameters
    ----------
    lease_s : float
        A running job claimed longer ago than this is taken back.
    all_running : bool
        Take back every running job: at the start of the only process that works the
        queue (SQLite), whose last life left them.
    """
    stale = jobs.c.claimed_at < now() - datetime.timedelta(seconds=lease_s)
    with db.begin() as connection:
        taken = connection.execute(
            update(jobs)
            .where(jobs.c.state == "running", *(() if all_running else (stale,)))
            .values(state="pending", worker=None)
        )
    return int(taken.rowcount)


def pending(connection: Connection, site_id: int | None = None) -> int:
    """Return the jobs of the sites' current versions still to analyse (or running)."""
    query = (
        select(func.count())
        .select_from(jobs.join(images, images.c.id == jobs.c.image_id).join(sites))
        .where(jobs.c.state.in_(("pending", "running")), sites.c.version == jobs.c.version)
    )
    if site_id is not None:
        query = query.where(sites.c.id == site_id)
    return int(connection.execute(query).scalar_one())
