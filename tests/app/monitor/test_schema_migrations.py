"""Alembic's migrations make the tables the code reads and writes (schema.py), on both."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("alembic", reason="the monitoring server needs the 'server' extra")

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from rtcorr.app.monitor.server.database import Database
from rtcorr.app.monitor.server.schema import metadata


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request: pytest.FixtureRequest, tmp_path: Path) -> Database:
    url = request.getfixturevalue("postgres_uri") if request.param == "postgresql" else None
    db = Database(tmp_path, url)
    yield db
    db.close()


def test_the_migrations_make_the_schema_of_the_code(database: Database) -> None:
    database.migrate()
    database.migrate()  # at every start: nothing to do the second time
    with database.begin() as connection:
        context = MigrationContext.configure(connection)
        assert context.get_current_revision() == "0001"
        assert compare_metadata(context, metadata) == []
