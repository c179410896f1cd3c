"""Alembic's environment: the connection comes from `rtcorr.app.monitor.server.database`.

Alembic runs this file when it migrates; imported otherwise (a test importing every
module), it does nothing: Alembic's context has a config only while Alembic runs it.
"""

from __future__ import annotations

from alembic import context

from rtcorr.app.monitor.server.schema import metadata


def run() -> None:
    """Run the migrations on the connection `Database.migrate` hands over."""
    connection = context.config.attributes["connection"]
    context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


if hasattr(context, "config"):
    run()
